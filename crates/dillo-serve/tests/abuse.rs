//! The bounded abuse test (loopback, a few seconds): while slow, lying, idle and bad-payload
//! clients hammer the service from other loopback addresses, a paced valid client keeps getting
//! answers, every abusive connection is answered or closed by the service's own limits, the
//! per-client connection cap holds, and memory stays bounded. Latencies are reported, not judged.
use std::sync::Arc;
use std::time::Duration;

use dillo_model::{EvalGroup, Prediction};
use dillo_serve::abuse::{markdown, run_abuse, AbuseConfig};
use dillo_serve::api::{Defaults, Limits, ServiceInfo};
use dillo_serve::observe::RateLimit;
use dillo_serve::{ConnectionLimits, RunningServer, ServeConfig};
use dillo_steer::{Judge, SteerError};

/// p from the chunk's first value; a millisecond per batch, like a small critic.
struct QuickJudge;

impl Judge for QuickJudge {
    fn judge(&self, _: &str, _: &[f32], c: &[Vec<f32>]) -> Result<Vec<Prediction>, SteerError> {
        Ok(c.iter()
            .map(|a| Prediction {
                positive: a[0] > 0.0,
                p_positive: (a[0] as f64 + 1.0) / 2.0,
                description: None,
            })
            .collect())
    }

    fn judge_many(
        &self,
        task: &str,
        groups: &[EvalGroup<'_>],
    ) -> Result<Vec<Vec<Prediction>>, SteerError> {
        std::thread::sleep(Duration::from_millis(1));
        groups.iter().map(|(z, c)| self.judge(task, z, c)).collect()
    }
}

#[test]
fn valid_clients_keep_being_served_while_abusers_meet_every_limit() {
    let info = ServiceInfo {
        student_id: "quick".into(),
        backbone: "none".into(),
        verdict_mode: "test".into(),
        latent_dim: 8,
        chunk_dim: 20,
        k: Some(5),
        action_dim: Some(4),
        tasks: vec!["drawer-open-v3".into()],
        describes: false,
        defaults: Defaults::default(),
        limits: Limits {
            body_timeout_ms: 1000.0,
            ..Limits::default()
        },
        ood_stats: None,
    };
    let per_ip = 32;
    let cfg = ServeConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        rate_limit: Some(RateLimit {
            per_second: 60.0,
            burst: 60.0,
        }),
        access_log: false,
        connections: ConnectionLimits {
            header_timeout: Duration::from_secs(2),
            max_connections_per_ip: per_ip,
            ..ConnectionLimits::default()
        },
        ..ServeConfig::default()
    };
    let server = RunningServer::start(Arc::new(QuickJudge), info, cfg).unwrap();
    let abuse = AbuseConfig {
        valid_clients: 1,
        valid_rate_hz: 20.0,
        phase: Duration::from_secs(3),
        slow: 10,
        idle: 60,
        lying: 10,
        bad_payload_threads: 1,
        grace: Duration::from_secs(5),
        ..AbuseConfig::default()
    };
    let r = run_abuse(server.addr, &abuse).unwrap();
    let report = markdown(&r, &abuse, "a 1 ms judge");
    eprintln!("{report}");
    for phase in [&r.baseline, &r.under_abuse] {
        assert!(phase.requests > 10, "{report}");
        assert_eq!(phase.errors, 0, "{report}");
    }
    assert_eq!(r.hung, 0, "{report}");
    assert_eq!(r.idle_held, per_ip, "{report}");
    assert_eq!(r.idle_refused, 60 - per_ip, "{report}");
    let got = |kind: &str| r.outcomes.get(kind).cloned().unwrap_or_default();
    let only = |kind: &str, allowed: &[&str]| {
        let o = got(kind);
        assert!(!o.is_empty(), "no {kind} outcome: {report}");
        assert!(
            o.keys().all(|k| allowed.contains(&k.as_str())),
            "{kind}: {o:?}\n{report}"
        );
    };
    only("slow-headers", &["closed"]);
    only("short-body", &["408"]);
    only("lying-length", &["413"]);
    only("oversized", &["413", "closed"]);
    // Bad payloads get their own error, or the rate limit's 429 once the client is over it.
    only("malformed", &["400", "429"]);
    only("non-finite", &["400", "429"]);
    only("out-of-range", &["422", "429"]);
    only("wrong-dimensions", &["400", "429"]);
    let limited: usize = [
        "malformed",
        "non-finite",
        "out-of-range",
        "wrong-dimensions",
    ]
    .iter()
    .map(|k| got(k).get("429").copied().unwrap_or(0))
    .sum();
    assert!(
        limited > 0,
        "the bad-payload client never met its rate limit: {report}"
    );
    if let (Some(before), Some(after)) = (r.rss_before_kib, r.rss_after_kib) {
        assert!(
            after < before + 256 * 1024,
            "resident memory grew from {before} to {after} KiB: {report}"
        );
    }
    server.shutdown().unwrap();
}
