//! `dillo bench serve`: `dillo serve` on loopback under load (latency and throughput per client
//! count) or under abuse (slow, lying, idle and bad-payload clients beside paced valid ones).
use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;

#[derive(Args)]
pub(super) struct ServeBenchArgs {
    #[command(flatten)]
    service: crate::cmd_serve::ServiceArgs,
    /// Concurrent clients per level (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "1,4,16")]
    clients: Vec<usize>,
    /// Requests per level.
    #[arg(long, default_value_t = 200)]
    requests: usize,
    /// Time cap per level, seconds.
    #[arg(long, default_value_t = 60.0)]
    max_seconds: f64,
    /// Candidates per request.
    #[arg(long, default_value_t = 5)]
    n: usize,
    /// Descriptions per request: none, selected or all.
    #[arg(long, default_value = "none")]
    descriptions: String,
    /// Deadline per request, ms (default: none).
    #[arg(long)]
    request_deadline_ms: Option<f64>,
    /// Seed of the random inputs.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Write the settings and rows as JSON here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Instead of the load test, the bounded abuse test: paced valid clients alone, then beside
    /// slow, lying, idle and bad-payload clients from other loopback addresses; the server runs
    /// with its default limits (dillo_serve::abuse).
    #[arg(long)]
    abuse: bool,
    /// Length of each abuse-test phase (alone, then under abuse), seconds.
    #[arg(long, default_value_t = 10.0)]
    abuse_phase_s: f64,
}

pub(super) fn run_serve_bench(a: ServeBenchArgs) -> Result<()> {
    if !matches!(a.descriptions.as_str(), "none" | "selected" | "all") {
        bail!(
            "--descriptions must be none, selected or all, not '{}'",
            a.descriptions
        );
    }
    if a.clients.contains(&0)
        || a.requests == 0
        || a.n == 0
        || !a.max_seconds.is_finite()
        || a.max_seconds <= 0.0
    {
        bail!("--clients, --requests, --n and --max-seconds must be positive");
    }
    let service = crate::cmd_serve::load_service(&a.service)?;
    let what = format!(
        "student {} ({} verdicts, {}) with {} CPU threads",
        service.info.student_id,
        service.info.verdict_mode,
        service.info.backbone,
        dillo_lm::load::threads_from_env(2)
    );
    if a.abuse {
        return run_abuse_bench(&a, service, &what);
    }
    let server = dillo_serve::RunningServer::start(
        service.judge,
        service.info,
        dillo_serve::ServeConfig {
            addr: "127.0.0.1:0".parse().expect("address"),
            engine: service.engine,
            // The load test measures the service, not the limit one client address meets.
            rate_limit: None,
            access_log: false,
            ..dillo_serve::ServeConfig::default()
        },
    )?;
    let mut options = serde_json::json!({"descriptions": a.descriptions});
    if let Some(d) = a.request_deadline_ms {
        options["deadline_ms"] = serde_json::json!(d);
    }
    let cfg = dillo_serve::load::LoadConfig {
        clients: a.clients.clone(),
        requests: a.requests,
        max_duration: std::time::Duration::from_secs_f64(a.max_seconds),
        candidates: a.n,
        options,
        seed: a.seed,
    };
    eprintln!("load test on {} ...", server.url());
    let results = dillo_serve::load::run_load(&server.url(), &cfg)?;
    server.shutdown()?;
    print!("{}", dillo_serve::load::markdown(&results, &cfg, &what));
    for r in &results {
        if let Some(e) = &r.first_error {
            eprintln!("{} clients: first error: {e}", r.clients);
        }
    }
    if let Some(out) = &a.out {
        let v = serde_json::json!({"what": what, "settings": {"clients": a.clients, "requests": a.requests,
            "max_seconds": a.max_seconds, "n": a.n, "options": cfg.options, "seed": a.seed}, "rows": results});
        crate::write_json_atomically(out, &v)?;
    }
    Ok(())
}

/// `dillo bench serve --abuse`: the abuse test against the service with its default limits.
fn run_abuse_bench(
    a: &ServeBenchArgs,
    service: dillo_pipeline::service::Service,
    what: &str,
) -> Result<()> {
    if !(a.abuse_phase_s.is_finite() && a.abuse_phase_s > 0.0) {
        bail!("--abuse-phase-s {} must be finite and > 0", a.abuse_phase_s);
    }
    let server_cfg = dillo_serve::ServeConfig {
        addr: "127.0.0.1:0".parse().expect("address"),
        engine: service.engine,
        access_log: false,
        ..dillo_serve::ServeConfig::default()
    };
    let limits = server_cfg.connections;
    let server =
        dillo_serve::RunningServer::start(service.judge, service.info.clone(), server_cfg)?;
    let cfg = dillo_serve::abuse::AbuseConfig {
        candidates: a.n,
        phase: std::time::Duration::from_secs_f64(a.abuse_phase_s),
        grace: limits.header_timeout
            + std::time::Duration::from_secs_f64(service.info.limits.body_timeout_ms / 1e3)
            + std::time::Duration::from_secs(5),
        seed: a.seed,
        ..dillo_serve::abuse::AbuseConfig::default()
    };
    eprintln!(
        "abuse test on {} (two {:.0} s phases, then up to {:.0} s for the service's timeouts to close the slow connections) ...",
        server.url(),
        a.abuse_phase_s,
        cfg.grace.as_secs_f64()
    );
    let report = dillo_serve::abuse::run_abuse(server.addr, &cfg)?;
    server.shutdown()?;
    print!("{}", dillo_serve::abuse::markdown(&report, &cfg, what));
    if let Some(out) = &a.out {
        let v = serde_json::json!({"what": what, "settings": {"phase_s": a.abuse_phase_s,
            "n": a.n, "seed": a.seed, "max_connections_per_ip": limits.max_connections_per_ip,
            "header_timeout_s": limits.header_timeout.as_secs_f64()}, "report": report});
        crate::write_json_atomically(out, &v)?;
    }
    Ok(())
}
