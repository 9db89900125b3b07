//! # dillo-serve
//!
//! Steering as a service for policies that live outside this repository (PyTorch on a robot, another
//! simulator): a client sends its latent z_t and N candidate chunks, and gets back a verdict and
//! p(Positive) per candidate, the candidate to execute under a selection rule (with the fallback when
//! none is accepted), and descriptions when asked, always within the request's deadline.
//!
//! - [`api`]: the JSON request and response types and their validation (dimensions, finite values,
//!   sizes), with errors that name the offending field.
//! - [`engine`]: two worker lanes (verdicts, descriptions) that batch the requests queued by all
//!   clients into one call of the [`dillo_steer::Judge`], grouped by task.
//! - [`server`]: the axum router (`POST /v1/evaluate`, `GET /v1/health`, `GET /v1/info`,
//!   `GET /metrics`), graceful shutdown, and a background [`server::RunningServer`] for tests and
//!   benchmarks.
//! - [`ood`]: the out-of-distribution score of a request against the judge's training statistics.
//! - [`observe`]: request ids, the access log, the Prometheus counters, the per-client rate limit.
//! - [`client`]: a small blocking Rust client, used by the load test ([`load`]) and the bounded
//!   abuse test ([`abuse`]).
//!
//! A Python client (standard library only) lives in `clients/python/dillo_client.py`.
pub mod abuse;
pub mod api;
pub mod client;
pub mod engine;
pub mod load;
pub mod observe;
pub mod ood;
pub mod server;
pub mod student;

pub use api::{EvaluateRequest, EvaluateResponse, ServiceInfo};
pub use dillo_http::ConnectionLimits;
pub use engine::{Engine, EngineConfig};
pub use server::{RunningServer, ServeConfig};

/// Errors of the service (start-up, the client, the load test).
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("{what}: {source}")]
    Io {
        what: String,
        source: std::io::Error,
    },
    #[error("{0}")]
    Invalid(String),
    #[error("HTTP {status}: {message}")]
    Http { status: u16, message: String },
    #[error("request to {url} failed: {message}")]
    Transport { url: String, message: String },
}

impl ServeError {
    pub(crate) fn io(what: impl Into<String>, source: std::io::Error) -> Self {
        ServeError::Io {
            what: what.into(),
            source,
        }
    }
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, ServeError>;
