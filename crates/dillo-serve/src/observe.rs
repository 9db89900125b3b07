//! What an operator sees of the service, and the per-client request rate limit.
//!
//! - Every request gets an id: the client's `X-Request-Id` when it is a short token of letters,
//!   digits, `-`, `_` or `.`, else one made here. It goes back in the `x-request-id` header, inside
//!   every error body (`error.request_id`), and into the access log.
//! - The access log is one line per request on standard error: time (UTC), client address, method,
//!   path, status, milliseconds, request id.
//! - [`Metrics`] counts what `GET /metrics` reports in Prometheus' text format: requests by
//!   endpoint and status, the latency histogram of `POST /v1/evaluate`, refusals by error type,
//!   deadline misses, jobs cancelled because their client left, and out-of-distribution refusals.
//! - [`RateLimit`]: a token bucket per client IP address; over it, a 429 `rate_limited` with
//!   `Retry-After`.
use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;
use std::net::{IpAddr, SocketAddr};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use axum::body::{to_bytes, Body};
use axum::extract::{ConnectInfo, Request, State};
use axum::http::{HeaderName, HeaderValue};
use axum::middleware::Next;
use axum::response::Response;

use crate::{Result, ServeError};

/// The header that carries a request's id, both ways.
pub const REQUEST_ID: HeaderName = HeaderName::from_static("x-request-id");

/// Upper bounds (seconds) of the evaluate latency histogram's buckets.
const LATENCY_BUCKETS: [f64; 12] = [
    0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 5.0,
];

/// A request's id, kept in its extensions for handlers that want it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RequestId(pub String);

/// The client's id if it is a sane one (1 to 64 of `[A-Za-z0-9._-]`), else None.
fn client_id(h: Option<&HeaderValue>) -> Option<String> {
    let s = h?.to_str().ok()?;
    let ok = (1..=64).contains(&s.len())
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.'));
    ok.then(|| s.to_string())
}

/// Counters behind `GET /metrics`.
#[derive(Debug)]
pub struct Metrics {
    requests: Mutex<BTreeMap<(String, u16), u64>>,
    refusals: Mutex<BTreeMap<String, u64>>,
    latency_buckets: [AtomicU64; LATENCY_BUCKETS.len()],
    latency_count: AtomicU64,
    latency_sum_us: AtomicU64,
    /// Answers sent after their deadline with the fallback.
    pub deadline_missed: AtomicU64,
    /// Candidates refused as out of distribution.
    pub out_of_distribution: AtomicU64,
    ids: AtomicU64,
    /// Makes ids differ between runs of the service.
    id_base: u64,
}

impl Default for Metrics {
    fn default() -> Self {
        let nanos = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0);
        Metrics {
            requests: Mutex::default(),
            refusals: Mutex::default(),
            latency_buckets: Default::default(),
            latency_count: AtomicU64::new(0),
            latency_sum_us: AtomicU64::new(0),
            deadline_missed: AtomicU64::new(0),
            out_of_distribution: AtomicU64::new(0),
            ids: AtomicU64::new(0),
            id_base: nanos ^ u64::from(std::process::id()).rotate_left(40),
        }
    }
}

/// Gauges and counters the engine keeps, read when `/metrics` is asked for.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EngineGauges {
    /// Requests waiting or running in the (verdict, description) lanes.
    pub queued: (usize, usize),
    /// Jobs dropped unjudged because their client had gone.
    pub cancelled: u64,
    /// Jobs dropped unjudged because their deadline had passed.
    pub expired: u64,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Metrics {
    fn next_id(&self) -> String {
        let n = self.ids.fetch_add(1, Ordering::Relaxed);
        format!(
            "{:016x}",
            self.id_base
                .wrapping_add(n.wrapping_mul(0x9E37_79B9_7F4A_7C15))
        )
    }

    fn record(&self, endpoint: &str, status: u16, took: Duration, refusal: Option<&str>) {
        *lock(&self.requests)
            .entry((endpoint.to_string(), status))
            .or_insert(0) += 1;
        if let Some(kind) = refusal {
            *lock(&self.refusals).entry(kind.to_string()).or_insert(0) += 1;
        }
        if endpoint == "/v1/evaluate" {
            let s = took.as_secs_f64();
            for (b, &le) in self.latency_buckets.iter().zip(&LATENCY_BUCKETS) {
                if s <= le {
                    b.fetch_add(1, Ordering::Relaxed);
                }
            }
            self.latency_count.fetch_add(1, Ordering::Relaxed);
            self.latency_sum_us
                .fetch_add(took.as_micros() as u64, Ordering::Relaxed);
        }
    }

    /// Requests answered so far with `status` on `endpoint`.
    pub fn requests(&self, endpoint: &str, status: u16) -> u64 {
        lock(&self.requests)
            .get(&(endpoint.to_string(), status))
            .copied()
            .unwrap_or(0)
    }

    /// The Prometheus text exposition of every counter, with the engine's gauges.
    pub fn to_prometheus(&self, engine: EngineGauges) -> String {
        let mut out = String::new();
        family(
            &mut out,
            "dillo_requests_total",
            "counter",
            "Requests answered, by endpoint and HTTP status.",
        );
        for ((endpoint, status), n) in lock(&self.requests).iter() {
            let _ = writeln!(
                out,
                "dillo_requests_total{{endpoint=\"{endpoint}\",status=\"{status}\"}} {n}"
            );
        }
        family(
            &mut out,
            "dillo_refusals_total",
            "counter",
            "Requests refused, by error type (invalid_request, out_of_range, rate_limited, busy, ...).",
        );
        for (kind, n) in lock(&self.refusals).iter() {
            let _ = writeln!(out, "dillo_refusals_total{{type=\"{kind}\"}} {n}");
        }
        family(
            &mut out,
            "dillo_evaluate_duration_seconds",
            "histogram",
            "Time from a POST /v1/evaluate's arrival to its answer.",
        );
        for (b, le) in self.latency_buckets.iter().zip(LATENCY_BUCKETS) {
            let _ = writeln!(
                out,
                "dillo_evaluate_duration_seconds_bucket{{le=\"{le}\"}} {}",
                b.load(Ordering::Relaxed)
            );
        }
        let count = self.latency_count.load(Ordering::Relaxed);
        let _ = writeln!(
            out,
            "dillo_evaluate_duration_seconds_bucket{{le=\"+Inf\"}} {count}\n\
             dillo_evaluate_duration_seconds_sum {}\n\
             dillo_evaluate_duration_seconds_count {count}",
            self.latency_sum_us.load(Ordering::Relaxed) as f64 / 1e6
        );
        family(
            &mut out,
            "dillo_queue_depth",
            "gauge",
            "Requests waiting or running in each engine lane.",
        );
        let _ = writeln!(
            out,
            "dillo_queue_depth{{lane=\"verdicts\"}} {}\ndillo_queue_depth{{lane=\"descriptions\"}} {}",
            engine.queued.0, engine.queued.1
        );
        for (name, help, v) in [
            (
                "dillo_deadline_missed_total",
                "Answers sent at their deadline with the fallback.",
                self.deadline_missed.load(Ordering::Relaxed),
            ),
            (
                "dillo_cancelled_total",
                "Jobs dropped unjudged because their client disconnected.",
                engine.cancelled,
            ),
            (
                "dillo_expired_total",
                "Jobs dropped unjudged because their deadline passed in the queue.",
                engine.expired,
            ),
            (
                "dillo_out_of_distribution_total",
                "Candidates refused because their OOD score was over the limit.",
                self.out_of_distribution.load(Ordering::Relaxed),
            ),
        ] {
            family(&mut out, name, "counter", help);
            let _ = writeln!(out, "{name} {v}");
        }
        out
    }
}

/// The `# HELP` and `# TYPE` lines of a metric family.
fn family(out: &mut String, name: &str, kind: &str, help: &str) {
    let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}");
}

/// `2026-12-17T17:40:01.123Z` for a time since the Unix epoch.
fn utc(t: SystemTime) -> String {
    let d = t.duration_since(UNIX_EPOCH).unwrap_or_default();
    let secs = d.as_secs();
    let (days, rem) = ((secs / 86_400) as i64, secs % 86_400);
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}.{:03}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60,
        d.subsec_millis()
    )
}

/// What the observing middleware needs.
pub(crate) struct Observer {
    pub metrics: Arc<Metrics>,
    pub access_log: bool,
}

/// The endpoint label of a path: the service's own, else `other` (a scan must not grow the map).
fn endpoint_label(path: &str) -> &'static str {
    match path {
        "/v1/evaluate" => "/v1/evaluate",
        "/v1/health" => "/v1/health",
        "/v1/info" => "/v1/info",
        "/metrics" => "/metrics",
        _ => "other",
    }
}

/// Gives the request its id, then logs and counts the answer; error bodies gain the id.
pub(crate) async fn observe(
    State(obs): State<Arc<Observer>>,
    mut req: Request,
    next: Next,
) -> Response {
    let started = Instant::now();
    let id = client_id(req.headers().get(&REQUEST_ID)).unwrap_or_else(|| obs.metrics.next_id());
    req.extensions_mut().insert(RequestId(id.clone()));
    let peer = req
        .extensions()
        .get::<ConnectInfo<SocketAddr>>()
        .map(|c| c.0.ip().to_string())
        .unwrap_or_else(|| "-".into());
    let (method, path) = (req.method().clone(), req.uri().path().to_string());
    let mut res = next.run(req).await;
    let status = res.status().as_u16();
    let mut refusal = None;
    if status >= 400 {
        let (mut parts, body) = res.into_parts();
        let bytes = to_bytes(body, 1 << 16).await.unwrap_or_default();
        let body = match serde_json::from_slice::<serde_json::Value>(&bytes) {
            Ok(mut v) => {
                refusal = v["error"]["type"].as_str().map(str::to_string);
                if let Some(e) = v.get_mut("error").and_then(|e| e.as_object_mut()) {
                    e.insert("request_id".into(), serde_json::Value::String(id.clone()));
                }
                let text = serde_json::to_vec(&v).unwrap_or_else(|_| bytes.to_vec());
                parts.headers.remove(axum::http::header::CONTENT_LENGTH);
                Body::from(text)
            }
            Err(_) => Body::from(bytes),
        };
        res = Response::from_parts(parts, body);
    }
    if let Ok(v) = HeaderValue::from_str(&id) {
        res.headers_mut().insert(REQUEST_ID, v);
    }
    let took = started.elapsed();
    obs.metrics
        .record(endpoint_label(&path), status, took, refusal.as_deref());
    if obs.access_log {
        eprintln!(
            "{} {peer} {method} {path} {status} {:.2}ms id={id}",
            utc(SystemTime::now()),
            took.as_secs_f64() * 1e3
        );
    }
    res
}

/// A token bucket per client IP address: `per_second` requests on average, `burst` at once.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateLimit {
    /// Requests per second a client may make on average. Default 500: a control loop at a few
    /// hundred hertz stays under it, a flood from one address does not.
    pub per_second: f64,
    /// Requests a client may make at once after being quiet. Default 1000.
    pub burst: f64,
}

impl Default for RateLimit {
    fn default() -> Self {
        RateLimit {
            per_second: 500.0,
            burst: 1000.0,
        }
    }
}

impl RateLimit {
    /// Both finite and positive, and the burst at least one request.
    pub fn validate(&self) -> Result<()> {
        let rate_ok = self.per_second.is_finite() && self.per_second > 0.0;
        let burst_ok = self.burst.is_finite() && self.burst >= 1.0;
        if !(rate_ok && burst_ok) {
            return Err(ServeError::Invalid(format!(
                "rate limit {} requests/s with a burst of {}: both must be finite, the rate > 0 \
                 and the burst >= 1",
                self.per_second, self.burst
            )));
        }
        Ok(())
    }
}

/// Clients tracked at most; past it, the buckets of clients that have refilled are forgotten.
const MAX_TRACKED_CLIENTS: usize = 4096;

/// The buckets of every client seen recently.
pub(crate) struct RateLimiter {
    limit: RateLimit,
    buckets: Mutex<HashMap<IpAddr, (f64, Instant)>>,
}

impl RateLimiter {
    pub fn new(limit: RateLimit) -> Self {
        RateLimiter {
            limit,
            buckets: Mutex::default(),
        }
    }

    /// Take one request from `ip`'s bucket, or say in how many seconds one will be there.
    pub fn take(&self, ip: IpAddr, now: Instant) -> std::result::Result<(), u64> {
        let RateLimit { per_second, burst } = self.limit;
        let mut buckets = lock(&self.buckets);
        if buckets.len() >= MAX_TRACKED_CLIENTS && !buckets.contains_key(&ip) {
            buckets.retain(|_, (tokens, at)| {
                *tokens + now.saturating_duration_since(*at).as_secs_f64() * per_second < burst
            });
        }
        let (tokens, at) = buckets.entry(ip).or_insert((burst, now));
        *tokens =
            (*tokens + now.saturating_duration_since(*at).as_secs_f64() * per_second).min(burst);
        *at = now;
        if *tokens >= 1.0 {
            *tokens -= 1.0;
            Ok(())
        } else {
            Err(((1.0 - *tokens) / per_second).ceil().max(1.0) as u64)
        }
    }
}

/// Refuses a client over its rate with a 429 and `Retry-After` (health checks and metric scrapes
/// pass: they are cheap, and an operator must see an overloaded service).
pub(crate) async fn limit_rate(
    State(limiter): State<Arc<RateLimiter>>,
    req: Request,
    next: Next,
) -> Response {
    let exempt = matches!(req.uri().path(), "/v1/health" | "/metrics");
    let ip = req
        .extensions()
        .get::<ConnectInfo<SocketAddr>>()
        .map(|c| c.0.ip())
        .filter(|_| !exempt);
    match ip.map(|ip| limiter.take(ip, Instant::now())) {
        Some(Err(retry)) => {
            let mut r = crate::server::error_response(&crate::api::ApiError {
                status: 429,
                kind: "rate_limited",
                message: format!(
                    "over the limit of {} requests/s (burst {}) for this client: retry in {retry} s",
                    limiter.limit.per_second, limiter.limit.burst
                ),
                param: None,
            });
            r.headers_mut()
                .insert(axum::http::header::RETRY_AFTER, HeaderValue::from(retry));
            r
        }
        _ => next.run(req).await,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn client_ids_are_kept_only_when_short_and_plain() {
        let h = |s: &str| HeaderValue::from_str(s).ok();
        assert_eq!(
            client_id(h("abc-123_x.y").as_ref()),
            Some("abc-123_x.y".into())
        );
        assert_eq!(client_id(h("has space").as_ref()), None);
        assert_eq!(client_id(h(&"a".repeat(65)).as_ref()), None);
        assert_eq!(client_id(h("").as_ref()), None);
        assert_eq!(client_id(None), None);
        let m = Metrics::default();
        let (a, b) = (m.next_id(), m.next_id());
        assert_ne!(a, b);
        assert_eq!(a.len(), 16);
    }

    #[test]
    fn utc_formats_known_instants() {
        let at = |s: u64, ms: u64| UNIX_EPOCH + Duration::from_millis(s * 1000 + ms);
        assert_eq!(utc(at(0, 0)), "1970-01-01T00:00:00.000Z");
        assert_eq!(utc(at(951_782_400, 5)), "2000-02-29T00:00:00.005Z");
        assert_eq!(utc(at(1_797_528_001, 123)), "2026-12-17T17:20:01.123Z");
    }

    #[test]
    fn a_bucket_refuses_past_its_burst_refills_at_its_rate_and_keeps_clients_apart() {
        let rl = RateLimiter::new(RateLimit {
            per_second: 10.0,
            burst: 3.0,
        });
        let (a, b): (IpAddr, IpAddr) = ("10.0.0.1".parse().unwrap(), "10.0.0.2".parse().unwrap());
        let t0 = Instant::now();
        for _ in 0..3 {
            rl.take(a, t0).unwrap();
        }
        assert_eq!(rl.take(a, t0), Err(1), "the fourth at once is refused");
        rl.take(b, t0).expect("another client has its own bucket");
        rl.take(a, t0 + Duration::from_millis(150))
            .expect("a tenth of a second refills one");
        assert!(RateLimit {
            per_second: 0.0,
            burst: 1.0
        }
        .validate()
        .is_err());
        assert!(RateLimit {
            per_second: 1.0,
            burst: f64::NAN
        }
        .validate()
        .is_err());
        RateLimit::default().validate().unwrap();
    }

    #[test]
    fn the_exposition_has_every_family_and_counts_requests() {
        let m = Metrics::default();
        m.record("/v1/evaluate", 200, Duration::from_millis(3), None);
        m.record(
            "/v1/evaluate",
            422,
            Duration::from_micros(100),
            Some("out_of_range"),
        );
        let text = m.to_prometheus(EngineGauges {
            queued: (2, 0),
            cancelled: 5,
            expired: 1,
        });
        for line in [
            "dillo_requests_total{endpoint=\"/v1/evaluate\",status=\"200\"} 1",
            "dillo_refusals_total{type=\"out_of_range\"} 1",
            "dillo_evaluate_duration_seconds_bucket{le=\"0.0005\"} 1",
            "dillo_evaluate_duration_seconds_bucket{le=\"0.005\"} 2",
            "dillo_evaluate_duration_seconds_count 2",
            "dillo_queue_depth{lane=\"verdicts\"} 2",
            "dillo_cancelled_total 5",
            "dillo_expired_total 1",
            "# TYPE dillo_evaluate_duration_seconds histogram",
        ] {
            assert!(text.contains(line), "{line} missing from\n{text}");
        }
    }
}
