//! What an operator relies on, over HTTP on loopback: request ids in headers and error bodies,
//! the Prometheus counters, the per-client rate limit with Retry-After, work dropped when its
//! client disconnects, and candidates refused as out of distribution.
use std::io::Write;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use dillo_model::{EvalGroup, Normalizer, Prediction};
use dillo_serve::api::{Defaults, Limits, ServiceInfo};
use dillo_serve::engine::SharedJudge;
use dillo_serve::observe::RateLimit;
use dillo_serve::{RunningServer, ServeConfig};
use dillo_steer::{Judge, SteerError};
use serde_json::{json, Value};

const DZ: usize = 3;
const CHUNK: usize = 4;

/// p = the chunk's first value mapped to [0, 1]; sleeps per batch; counts the groups it judged.
struct CountingJudge {
    delay: Duration,
    judged: AtomicUsize,
}

impl CountingJudge {
    fn new(delay: Duration) -> Arc<Self> {
        Arc::new(CountingJudge {
            delay,
            judged: AtomicUsize::new(0),
        })
    }
}

impl Judge for CountingJudge {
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
        std::thread::sleep(self.delay);
        self.judged.fetch_add(groups.len(), Ordering::SeqCst);
        groups.iter().map(|(z, c)| self.judge(task, z, c)).collect()
    }
}

fn info() -> ServiceInfo {
    ServiceInfo {
        student_id: "counting".into(),
        backbone: "none".into(),
        verdict_mode: "test".into(),
        latent_dim: DZ,
        chunk_dim: CHUNK,
        k: None,
        action_dim: None,
        tasks: vec!["drawer-open-v3".into()],
        describes: false,
        defaults: Defaults {
            selection: dillo_steer::Selection::ArgMax,
            ..Defaults::default()
        },
        limits: Limits::default(),
        ood_stats: None,
    }
}

fn start(judge: SharedJudge, info: ServiceInfo, rate_limit: Option<RateLimit>) -> RunningServer {
    let cfg = ServeConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        rate_limit,
        access_log: false,
        ..ServeConfig::default()
    };
    RunningServer::start(judge, info, cfg).unwrap()
}

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .build()
        .into()
}

/// POST /v1/evaluate: status, the headers asked for, JSON body.
fn post(
    url: &str,
    body: &Value,
    request_id: Option<&str>,
) -> (u16, Option<String>, Option<String>, Value) {
    let mut req = agent()
        .post(format!("{url}/v1/evaluate"))
        .header("Content-Type", "application/json");
    if let Some(id) = request_id {
        req = req.header("X-Request-Id", id);
    }
    let mut r = req.send(body.to_string().as_bytes()).unwrap();
    let header = |name: &str| {
        r.headers()
            .get(name)
            .and_then(|v| v.to_str().ok())
            .map(str::to_string)
    };
    let (id, retry) = (header("x-request-id"), header("retry-after"));
    let status = r.status().as_u16();
    let v: Value = serde_json::from_str(&r.body_mut().read_to_string().unwrap()).unwrap();
    (status, id, retry, v)
}

fn metrics(url: &str) -> String {
    agent()
        .get(format!("{url}/metrics"))
        .call()
        .unwrap()
        .body_mut()
        .read_to_string()
        .unwrap()
}

/// The value of the sample `name` (with its labels) in a Prometheus text exposition.
fn sample(text: &str, name: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.parse().ok())
        .unwrap_or_else(|| panic!("{name} not in\n{text}"))
}

fn request(latent: [f32; DZ], chunks: &[[f32; CHUNK]]) -> Value {
    json!({"latent": latent, "candidates": chunks})
}

#[test]
fn every_answer_carries_a_request_id_and_metrics_count_what_happened() {
    let server = start(CountingJudge::new(Duration::ZERO), info(), None);
    let url = server.url();
    let good = request([0.0; DZ], &[[0.2, 0.0, 0.0, 0.0], [0.6, 0.0, 0.0, 0.0]]);
    let (status, id, _, r) = post(&url, &good, Some("robot-7.step-42"));
    assert_eq!(status, 200, "{r}");
    assert_eq!(
        id.as_deref(),
        Some("robot-7.step-42"),
        "the client's id comes back"
    );
    assert_eq!(r["selected"], 1);
    let (_, made, _, _) = post(&url, &good, Some("not a plain id"));
    let made = made.expect("an id is made when the client's is unusable");
    assert!(
        made.len() == 16 && made.bytes().all(|b| b.is_ascii_hexdigit()),
        "{made}"
    );
    let bad = request([0.0; DZ], &[[5.0, 0.0, 0.0, 0.0]]);
    let (status, id, _, e) = post(&url, &bad, None);
    assert_eq!(status, 422, "{e}");
    assert_eq!(e["error"]["type"], "out_of_range");
    assert_eq!(e["error"]["request_id"].as_str(), id.as_deref(), "{e}");
    let text = metrics(&url);
    assert_eq!(
        sample(
            &text,
            "dillo_requests_total{endpoint=\"/v1/evaluate\",status=\"200\"}"
        ),
        2.0
    );
    assert_eq!(
        sample(&text, "dillo_refusals_total{type=\"out_of_range\"}"),
        1.0
    );
    assert_eq!(sample(&text, "dillo_evaluate_duration_seconds_count"), 3.0);
    assert_eq!(sample(&text, "dillo_queue_depth{lane=\"verdicts\"}"), 0.0);
    assert_eq!(sample(&text, "dillo_deadline_missed_total"), 0.0);
    // A scan of unknown paths is counted under one label, not one per path.
    for p in ["/a", "/b", "/c"] {
        agent().get(format!("{url}{p}")).call().unwrap();
    }
    let text = metrics(&url);
    assert_eq!(
        sample(
            &text,
            "dillo_requests_total{endpoint=\"other\",status=\"404\"}"
        ),
        3.0
    );
}

#[test]
fn a_client_over_its_rate_gets_429_with_retry_after_and_health_still_answers() {
    let limit = RateLimit {
        per_second: 0.5,
        burst: 2.0,
    };
    let server = start(CountingJudge::new(Duration::ZERO), info(), Some(limit));
    let url = server.url();
    let good = request([0.0; DZ], &[[0.2, 0.0, 0.0, 0.0]]);
    for _ in 0..2 {
        assert_eq!(post(&url, &good, None).0, 200);
    }
    let (status, _, retry, e) = post(&url, &good, None);
    assert_eq!(status, 429, "{e}");
    assert_eq!(e["error"]["type"], "rate_limited");
    let retry: u64 = retry.expect("Retry-After").parse().unwrap();
    assert!((1..=2).contains(&retry), "{retry}");
    let health = agent().get(format!("{url}/v1/health")).call().unwrap();
    assert_eq!(health.status().as_u16(), 200);
    assert_eq!(
        sample(
            &metrics(&url),
            "dillo_refusals_total{type=\"rate_limited\"}"
        ),
        1.0
    );
}

#[test]
fn work_is_dropped_unjudged_when_its_client_disconnects() {
    let judge = CountingJudge::new(Duration::from_millis(2000));
    let server = start(judge.clone(), info(), None);
    let url = server.url();
    let body = request([0.0; DZ], &[[0.2, 0.0, 0.0, 0.0]]).to_string();
    // The first request occupies the verdict lane for 2 s (the lane starts it at once).
    let busy = {
        let url = url.clone();
        let body: Value = serde_json::from_str(&body).unwrap();
        std::thread::spawn(move || post(&url, &body, None).0)
    };
    std::thread::sleep(Duration::from_millis(500));
    // The second waits in the queue, and its client hangs up.
    let mut gone = std::net::TcpStream::connect(server.addr).unwrap();
    write!(
        gone,
        "POST /v1/evaluate HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n\
         Content-Length: {}\r\n\r\n{body}",
        body.len()
    )
    .unwrap();
    std::thread::sleep(Duration::from_millis(150));
    drop(gone);
    assert_eq!(busy.join().unwrap(), 200);
    // A third request afterwards, so the lane has passed the abandoned job.
    let (status, ..) = post(&url, &serde_json::from_str(&body).unwrap(), None);
    assert_eq!(status, 200);
    assert_eq!(
        judge.judged.load(Ordering::SeqCst),
        2,
        "the abandoned request must not be judged"
    );
    assert_eq!(sample(&metrics(&url), "dillo_cancelled_total"), 1.0);
}

#[test]
fn candidates_far_from_the_training_inputs_are_refused_and_never_selected() {
    let stats = Normalizer {
        latent_mean: vec![0.0; DZ],
        latent_std: vec![1.0; DZ],
        chunk_mean: vec![0.0; CHUNK],
        chunk_std: vec![0.01; CHUNK],
    };
    let info = ServiceInfo {
        limits: Limits {
            max_ood_score: 20.0,
            ..Limits::default()
        },
        ..info()
    }
    .with_ood_stats(stats.clone())
    .unwrap();
    let server = start(CountingJudge::new(Duration::ZERO), info, None);
    let url = server.url();
    // Candidate 1 has the highest p but lies 100 standard deviations out: candidate 0 runs.
    let (status, _, _, r) = post(
        &url,
        &request([0.5; DZ], &[[0.0; CHUNK], [0.9, 0.9, 0.9, 0.9]]),
        None,
    );
    assert_eq!(status, 200, "{r}");
    assert_eq!(r["selected"], 0, "{r}");
    assert_eq!(r["fallback"], false);
    assert_eq!(r["candidates"][1]["out_of_distribution"], true, "{r}");
    assert_eq!(r["candidates"][0]["out_of_distribution"], false, "{r}");
    assert!(
        r["candidates"][1]["ood_score"].as_f64().unwrap() > 20.0,
        "{r}"
    );
    assert!(
        (r["latent_ood_score"].as_f64().unwrap() - 0.5).abs() < 1e-6,
        "{r}"
    );
    // A latent far out makes every candidate refused: the fallback over no verdicts.
    let (_, _, _, r) = post(
        &url,
        &request([40.0, 0.0, 0.0], &[[0.0; CHUNK], [0.001; CHUNK]]),
        None,
    );
    assert_eq!(
        (r["selected"].as_u64(), r["fallback"].as_bool()),
        (Some(0), Some(true)),
        "{r}"
    );
    assert_eq!(
        sample(&metrics(&url), "dillo_out_of_distribution_total"),
        3.0
    );
    // Statistics of other dimensions are refused when attached.
    let wrong = Normalizer::identity(DZ + 1, CHUNK);
    assert!(self::info().with_ood_stats(wrong).is_err());
}
