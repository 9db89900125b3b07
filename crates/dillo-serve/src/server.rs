//! The HTTP service: `POST /v1/evaluate`, `GET /v1/health`, `GET /v1/info`, `GET /metrics`.
//!
//! A request's deadline counts from the moment its body has been read and checked. When the verdicts
//! are not ready by then, the answer goes out at the deadline with every verdict null,
//! `deadline_missed: true` and the fallback rule's candidate (which, with no verdicts, is the first
//! candidate not refused as out of distribution, or the last one under `last-refused`); when the descriptions are not ready, the verdicts
//! and the selection stand and the descriptions are null.
use std::future::Future;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::{to_bytes, Body};
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use dillo_steer::{fall_back, select, Fallback};
use serde_json::json;

use crate::api::{
    ApiError, BatchInfo, CandidateVerdict, Descriptions, EvaluateRequest, EvaluateResponse,
    ServiceInfo, Timing, Verdict,
};
use crate::engine::{Busy, Candidates, Engine, EngineConfig, SharedJudge};
use crate::observe::{Metrics, Observer, RateLimit, RateLimiter};
use crate::{Result, ServeError};
use dillo_http::ConnectionLimits;

/// Server settings.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// Listen address. Default 127.0.0.1:8090.
    pub addr: SocketAddr,
    /// Batching settings.
    pub engine: EngineConfig,
    /// Bearer token every request but `GET /v1/health` must carry (`Authorization: Bearer
    /// TOKEN`; a missing or wrong one is a 401). Required to bind an address other than loopback.
    /// Default none (loopback only).
    pub token: Option<String>,
    /// Requests per client IP address (None: no limit). Default [`RateLimit::default`].
    pub rate_limit: Option<RateLimit>,
    /// One line per request on standard error (see [`crate::observe`]). Default on.
    pub access_log: bool,
    /// Timeouts and caps of the connections. Default [`ConnectionLimits::default`].
    pub connections: ConnectionLimits,
}

impl Default for ServeConfig {
    fn default() -> Self {
        ServeConfig {
            addr: "127.0.0.1:8090".parse().expect("a valid address"),
            engine: EngineConfig::default(),
            token: None,
            rate_limit: Some(RateLimit::default()),
            access_log: true,
            connections: ConnectionLimits::default(),
        }
    }
}

impl ServeConfig {
    /// Refuse to serve a non-loopback address without a token (anyone who can reach the port
    /// could steer the robot), and refuse an empty or blank token.
    pub fn validate(&self) -> Result<()> {
        if let Some(r) = &self.rate_limit {
            r.validate()?;
        }
        let c = &self.connections;
        if c.max_connections == 0 || c.max_connections_per_ip == 0 || c.header_timeout.is_zero() {
            return Err(ServeError::Invalid(
                "the connection cap, the per-client cap and the header timeout must be above 0"
                    .into(),
            ));
        }
        dillo_http::check_bind(
            self.addr,
            self.token.as_deref(),
            "--token-file, or DILLO_SERVE_TOKEN",
        )
        .map_err(ServeError::Invalid)
    }
}

/// Lets `GET /v1/health` through, and every other request only with the bearer token.
async fn require_token(
    State(token): State<Arc<String>>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let given = req
        .headers()
        .get(axum::http::header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "));
    if req.uri().path() == "/v1/health"
        || given.is_some_and(|g| dillo_http::same_secret(g.as_bytes(), token.as_bytes()))
    {
        return next.run(req).await;
    }
    let mut r = error_response(&ApiError {
        status: 401,
        kind: "unauthorized",
        message: "missing or wrong bearer token (send `Authorization: Bearer TOKEN`)".into(),
        param: None,
    });
    r.headers_mut().insert(
        axum::http::header::WWW_AUTHENTICATE,
        axum::http::HeaderValue::from_static("Bearer"),
    );
    r
}

struct AppState {
    info: ServiceInfo,
    engine: Engine,
    started: Instant,
    served: AtomicU64,
    refused: AtomicU64,
    metrics: Arc<Metrics>,
}

pub(crate) fn error_response(e: &ApiError) -> Response {
    let status = StatusCode::from_u16(e.status).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
    (status, Json(e.body())).into_response()
}

fn server_error(message: impl Into<String>) -> ApiError {
    ApiError {
        status: 500,
        kind: "server_error",
        message: message.into(),
        param: None,
    }
}

fn busy(b: Busy) -> ApiError {
    match b {
        Busy::Full => ApiError {
            status: 429,
            kind: "busy",
            message: "the service is busy: too many requests are waiting, retry later".into(),
            param: None,
        },
        Busy::Stopped => ApiError {
            status: 503,
            kind: "unavailable",
            message: "the service is shutting down".into(),
            param: None,
        },
    }
}

/// The router over `judge` (exposed for embedding into other servers). Call inside a tokio runtime.
pub fn router(judge: SharedJudge, info: ServiceInfo, cfg: &ServeConfig) -> Router {
    let metrics = Arc::new(Metrics::default());
    let state = Arc::new(AppState {
        engine: Engine::start(judge, cfg.engine.clone()),
        info,
        started: Instant::now(),
        served: AtomicU64::new(0),
        refused: AtomicU64::new(0),
        metrics: metrics.clone(),
    });
    let mut app = Router::new()
        .route("/v1/evaluate", post(evaluate).fallback(method_not_allowed))
        .route("/v1/health", get(health).fallback(method_not_allowed))
        .route("/v1/info", get(info_handler).fallback(method_not_allowed))
        .route(
            "/metrics",
            get(metrics_handler).fallback(method_not_allowed),
        )
        .fallback(not_found)
        .with_state(state);
    // Layers run outermost last-added: observe (id, log, counts), then the rate limit, then the
    // token, then the handler; so refusals of either are logged and counted too.
    if let Some(t) = &cfg.token {
        app = app.layer(axum::middleware::from_fn_with_state(
            Arc::new(t.clone()),
            require_token,
        ));
    }
    if let Some(limit) = cfg.rate_limit {
        app = app.layer(axum::middleware::from_fn_with_state(
            Arc::new(RateLimiter::new(limit)),
            crate::observe::limit_rate,
        ));
    }
    app.layer(axum::middleware::from_fn_with_state(
        Arc::new(Observer {
            metrics,
            access_log: cfg.access_log,
        }),
        crate::observe::observe,
    ))
}

async fn metrics_handler(State(st): State<Arc<AppState>>) -> Response {
    (
        [(
            axum::http::header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        st.metrics.to_prometheus(st.engine.gauges()),
    )
        .into_response()
}

async fn not_found() -> Response {
    error_response(&ApiError {
        status: 404,
        kind: "not_found",
        message:
            "unknown endpoint (this service has POST /v1/evaluate, GET /v1/health, GET /v1/info, \
             GET /metrics)"
                .into(),
        param: None,
    })
}

async fn method_not_allowed() -> Response {
    error_response(&ApiError {
        status: 405,
        kind: "method_not_allowed",
        message: "method not allowed on this endpoint".into(),
        param: None,
    })
}

async fn health(State(st): State<Arc<AppState>>) -> Response {
    let (v, d) = st.engine.queued();
    Json(json!({
        "status": "ok",
        "uptime_s": st.started.elapsed().as_secs_f64(),
        "queued": {"verdicts": v, "descriptions": d},
        "served": st.served.load(Ordering::Relaxed),
        "refused": st.refused.load(Ordering::Relaxed),
        "deadline_missed": st.metrics.deadline_missed.load(Ordering::Relaxed),
    }))
    .into_response()
}

async fn info_handler(State(st): State<Arc<AppState>>) -> Response {
    Json(&st.info).into_response()
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

async fn evaluate(
    State(st): State<Arc<AppState>>,
    headers: axum::http::HeaderMap,
    body: Body,
) -> Response {
    match evaluate_inner(&st, &headers, body).await {
        Ok(r) => {
            st.served.fetch_add(1, Ordering::Relaxed);
            if r.deadline_missed {
                st.metrics.deadline_missed.fetch_add(1, Ordering::Relaxed);
            }
            Json(r).into_response()
        }
        Err(e) => {
            st.refused.fetch_add(1, Ordering::Relaxed);
            let mut r = error_response(&e);
            if e.status == 429 {
                // A full queue drains within a batch or two.
                r.headers_mut().insert(
                    axum::http::header::RETRY_AFTER,
                    axum::http::HeaderValue::from(1u32),
                );
            }
            r
        }
    }
}

/// Wait for `rx` until `deadline`; None when the deadline passed (or the job was dropped because of it).
async fn until<T>(
    rx: tokio::sync::oneshot::Receiver<crate::engine::Reply<T>>,
    deadline: Option<Instant>,
) -> std::result::Result<Option<crate::engine::BatchOutcome<T>>, ApiError> {
    let got = match deadline {
        Some(d) => match tokio::time::timeout_at(d.into(), rx).await {
            Ok(r) => r,
            Err(_) => return Ok(None),
        },
        None => rx.await,
    };
    match got {
        Ok(Ok(outcome)) => Ok(Some(outcome)),
        Ok(Err(message)) => Err(server_error(format!("the judge failed: {message}"))),
        Err(_) if deadline.is_some_and(|d| Instant::now() >= d) => Ok(None),
        Err(_) => Err(server_error("the worker stopped before answering")),
    }
}

async fn evaluate_inner(
    st: &AppState,
    headers: &axum::http::HeaderMap,
    body: Body,
) -> std::result::Result<EvaluateResponse, ApiError> {
    let limit = st.info.limits.max_body_bytes;
    let too_large = || ApiError {
        status: 413,
        kind: "too_large",
        message: format!("request body over the limit of {limit} bytes (or unreadable)"),
        param: None,
    };
    // An announced length over the limit is refused before waiting for any of it.
    let announced = headers
        .get(axum::http::header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if announced.is_some_and(|n| n > limit as u64) {
        return Err(too_large());
    }
    let wait = Duration::from_secs_f64(st.info.limits.body_timeout_ms / 1e3);
    let bytes = tokio::time::timeout(wait, to_bytes(body, limit))
        .await
        .map_err(|_| ApiError {
            status: 408,
            kind: "timeout",
            message: format!(
                "the request body did not arrive within {} ms",
                st.info.limits.body_timeout_ms
            ),
            param: None,
        })?
        .map_err(|_| too_large())?;
    let req = EvaluateRequest::parse(&bytes, &st.info)?;
    let arrived = Instant::now();
    let deadline = req
        .options
        .deadline_ms
        .map(|d| arrived + Duration::from_secs_f64(d / 1e3));
    let opts = req.options.clone();
    let n = req.candidates.len();
    let ood = st
        .info
        .ood_stats
        .as_deref()
        .map(|stats| crate::ood::score(stats, &req.latent, &req.candidates));
    let limit = st.info.limits.max_ood_score;
    let refused: Vec<bool> = (0..n)
        .map(|i| ood.as_ref().is_some_and(|o| o.candidates[i] > limit))
        .collect();
    let flagged = refused.iter().filter(|&&r| r).count() as u64;
    st.metrics
        .out_of_distribution
        .fetch_add(flagged, Ordering::Relaxed);
    let ood_of = |i: usize| ood.as_ref().map(|o| o.candidates[i]);
    let data = Arc::new(Candidates {
        task: req.task,
        latent: req.latent,
        chunks: req.candidates,
    });
    let rx = st
        .engine
        .submit_verdicts(data.clone(), deadline)
        .map_err(busy)?;
    let Some(verdicts) = until(rx, deadline).await? else {
        // No verdicts in time: the fallback rule over no information.
        let selected = blind_choice(&refused, opts.fallback);
        return Ok(EvaluateResponse {
            student_id: st.info.student_id.clone(),
            task: data.task.clone(),
            selected,
            fallback: true,
            deadline_missed: true,
            candidates: (0..n)
                .map(|index| CandidateVerdict {
                    index,
                    verdict: None,
                    p_positive: None,
                    description: None,
                    ood_score: ood_of(index),
                    out_of_distribution: refused[index],
                })
                .collect(),
            timing_ms: Timing {
                queue: ms(arrived.elapsed()),
                verdicts: None,
                descriptions: None,
                total: ms(arrived.elapsed()),
            },
            batch: None,
            latent_ood_score: ood.as_ref().map(|o| o.latent),
        });
    };
    let p = &verdicts.value;
    let (selected, fallback) = select_in_distribution(p, &refused, &opts);
    let positive = |i: usize| p[i] >= opts.threshold;
    let which: Vec<(usize, bool)> = match opts.descriptions {
        Descriptions::None => Vec::new(),
        Descriptions::Selected => vec![(selected, positive(selected))],
        Descriptions::All => (0..n).map(|i| (i, positive(i))).collect(),
    };
    let mut texts: Vec<Option<String>> = vec![None; n];
    let mut describe_ms = None;
    let mut deadline_missed = false;
    if !which.is_empty() {
        let rx = st
            .engine
            .submit_descriptions(data.clone(), which.clone(), deadline)
            .map_err(busy)?;
        match until(rx, deadline).await? {
            Some(outcome) => {
                describe_ms = Some(ms(outcome.compute));
                for ((i, _), t) in which.iter().zip(outcome.value) {
                    texts[*i] = Some(t);
                }
            }
            None => deadline_missed = true,
        }
    }
    Ok(EvaluateResponse {
        student_id: st.info.student_id.clone(),
        task: data.task.clone(),
        selected,
        fallback,
        deadline_missed,
        candidates: p
            .iter()
            .zip(texts)
            .enumerate()
            .map(|(index, (&pp, description))| CandidateVerdict {
                index,
                verdict: Some(if pp >= opts.threshold {
                    Verdict::Positive
                } else {
                    Verdict::Negative
                }),
                p_positive: Some(pp),
                description,
                ood_score: ood_of(index),
                out_of_distribution: refused[index],
            })
            .collect(),
        timing_ms: Timing {
            queue: ms(verdicts.queued),
            verdicts: Some(ms(verdicts.compute)),
            descriptions: describe_ms,
            total: ms(arrived.elapsed()),
        },
        batch: Some(BatchInfo {
            requests: verdicts.batch_requests,
            candidates: verdicts.batch_candidates,
        }),
        latent_ood_score: ood.as_ref().map(|o| o.latent),
    })
}

/// The fallback rule's candidate without verdicts (a missed deadline, or every candidate refused):
/// the first candidate not refused as out of distribution, or the last one under `last-refused`;
/// when all are refused, the first (or last) of all.
fn blind_choice(refused: &[bool], fallback: Fallback) -> usize {
    let n = refused.len();
    let last = matches!(fallback, Fallback::LastRefused);
    let eligible = |&i: &usize| !refused[i];
    let found = if last {
        (0..n).rev().find(eligible)
    } else {
        (0..n).find(eligible)
    };
    found.unwrap_or(if last { n.saturating_sub(1) } else { 0 })
}

/// The selection rule over the candidates that are not refused as out of distribution (with
/// the fallback among them when none passes); with every candidate refused, the fallback rule
/// over no verdicts, as at a missed deadline. Returns (candidate, whether the fallback chose).
fn select_in_distribution(
    p: &[f64],
    refused: &[bool],
    opts: &crate::api::Options,
) -> (usize, bool) {
    let eligible: Vec<usize> = (0..p.len()).filter(|&i| !refused[i]).collect();
    if eligible.is_empty() {
        return (blind_choice(refused, opts.fallback), true);
    }
    let sub: Vec<f64> = eligible.iter().map(|&i| p[i]).collect();
    match select(&sub, opts.threshold, opts.selection) {
        Some(j) => (eligible[j], false),
        None => (eligible[fall_back(&sub, opts.fallback)], true),
    }
}

/// Serve until `shutdown` resolves, then finish in-flight requests and return. `on_bound` receives the
/// bound address (useful with port 0).
pub async fn serve(
    judge: SharedJudge,
    info: ServiceInfo,
    cfg: ServeConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
    on_bound: impl FnOnce(SocketAddr),
) -> Result<()> {
    cfg.validate()?;
    let (addr, limits) = (cfg.addr, cfg.connections);
    dillo_http::serve_with_limits(
        addr,
        move || router(judge, info, &cfg),
        shutdown,
        on_bound,
        limits,
    )
    .await
    .map_err(|e| ServeError::io(format!("serving on {addr}"), e))
}

/// A server on its own thread and runtime; [`RunningServer::shutdown`] stops it (dropping it does too).
pub struct RunningServer {
    /// The bound address.
    pub addr: SocketAddr,
    inner: dillo_http::BackgroundServer,
}

impl RunningServer {
    /// Start serving in the background; returns once the socket is bound.
    pub fn start(judge: SharedJudge, info: ServiceInfo, cfg: ServeConfig) -> Result<Self> {
        cfg.validate()?;
        let (addr, limits) = (cfg.addr, cfg.connections);
        let inner = dillo_http::BackgroundServer::start_with_limits(addr, limits, move || {
            router(judge, info, &cfg)
        })
        .map_err(|e| ServeError::Invalid(format!("the server failed to start: {e}")))?;
        Ok(RunningServer {
            addr: inner.addr,
            inner,
        })
    }

    /// The base URL, e.g. `http://127.0.0.1:40123`.
    pub fn url(&self) -> String {
        self.inner.url()
    }

    /// Stop accepting connections, finish in-flight requests, join the thread.
    pub fn shutdown(self) -> Result<()> {
        self.inner
            .shutdown()
            .map_err(|e| ServeError::io("stopping the server", e))
    }
}

/// Serve on a fresh runtime until Ctrl-C or SIGTERM, then shut down gracefully.
pub fn serve_blocking(
    judge: SharedJudge,
    info: ServiceInfo,
    cfg: ServeConfig,
    on_bound: impl FnOnce(SocketAddr),
) -> Result<()> {
    cfg.validate()?;
    let (addr, limits) = (cfg.addr, cfg.connections);
    dillo_http::serve_until_signal_with_limits(
        addr,
        limits,
        move || router(judge, info, &cfg),
        on_bound,
    )
    .map_err(|e| ServeError::io(format!("serving on {addr}"), e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_blind_choice_skips_refused_candidates() {
        let none = [false; 3];
        assert_eq!(blind_choice(&none, Fallback::FirstCandidate), 0);
        assert_eq!(blind_choice(&none, Fallback::HighestP), 0);
        assert_eq!(blind_choice(&none, Fallback::LastRefused), 2);
        let some = [true, false, true];
        assert_eq!(blind_choice(&some, Fallback::FirstCandidate), 1);
        assert_eq!(blind_choice(&some, Fallback::LastRefused), 1);
        let all = [true; 3];
        assert_eq!(blind_choice(&all, Fallback::FirstCandidate), 0);
        assert_eq!(blind_choice(&all, Fallback::LastRefused), 2);
    }
}
