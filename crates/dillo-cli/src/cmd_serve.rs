//! `dillo serve`: the steering service for policies outside this repo, and the student it serves
//! (shared with `dillo bench serve`).
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::Args;
use dillo_pipeline::service::{JudgeChoice, Service, ServiceSpec};
use dillo_serve::api::Limits;
use dillo_serve::engine::EngineConfig;
use dillo_serve::observe::RateLimit;
use dillo_serve::{ConnectionLimits, ServeConfig};
use dillo_steer::{Fallback, Selection};

/// Which judge to serve, with which defaults and limits (`dillo_pipeline::service::ServiceSpec`).
#[derive(Args, Clone)]
pub struct ServiceArgs {
    /// A shipped folder (policy + student, checksums verified before loading).
    #[arg(
        long,
        default_value_os_t = ServiceSpec::default().shipped,
        conflicts_with = "student"
    )]
    shipped: PathBuf,
    /// A student checkpoint folder instead of a shipped one.
    #[arg(long)]
    student: Option<PathBuf>,
    /// The policy the student was distilled from (its k, action_dim and tasks; optional with --student).
    #[arg(long, requires = "student")]
    policy: Option<PathBuf>,
    /// The judge of a shipped folder: critic (the counterfactual critic, p = predicted q) or
    /// student. Default: the critic when the folder ships one, else the student.
    #[arg(long)]
    judge: Option<JudgeChoice>,
    /// Default selection rule of a request that names none: argmax, first-positive or
    /// max-p-positive. Default argmax for the critic, max-p-positive for a student.
    #[arg(long)]
    selection: Option<Selection>,
    /// Default fallback rule: first-candidate, last-refused or highest-p. Default first-candidate
    /// for the critic (argmax never falls back), highest-p for a student.
    #[arg(long)]
    fallback: Option<Fallback>,
    /// Default verdict threshold on p_positive.
    #[arg(long, default_value_t = ServiceSpec::default().threshold)]
    threshold: f64,
    /// Default deadline (ms) of a request that gives none (default: none).
    #[arg(long)]
    deadline_ms: Option<f64>,
    /// Most candidates per request.
    #[arg(long, default_value_t = Limits::default().max_candidates)]
    max_candidates: usize,
    /// Largest |value| of a candidate's action; a chunk outside [-bound, bound] is refused.
    #[arg(long, default_value_t = Limits::default().max_abs_action)]
    max_abs_action: f64,
    /// Largest out-of-distribution score of a candidate that may be selected (RMS z-score against
    /// the judge's training statistics; see dillo_serve::ood).
    #[arg(long, default_value_t = Limits::default().max_ood_score)]
    max_ood_score: f64,
    /// Longest wait (ms) for a request's body once its headers are in (then a 408).
    #[arg(long, default_value_t = Limits::default().body_timeout_ms)]
    body_timeout_ms: f64,
    /// Largest request body, KiB.
    #[arg(long, default_value_t = Limits::default().max_body_bytes / 1024)]
    max_body_kib: usize,
    /// Most candidates judged in one batch (requests of several clients together).
    #[arg(long, default_value_t = EngineConfig::default().max_batch_candidates)]
    max_batch_candidates: usize,
    /// Requests that may wait per lane before the service answers 429.
    #[arg(long, default_value_t = EngineConfig::default().max_queue)]
    max_queue: usize,
    /// Wait this long (ms) after a request for more to batch with it (0: batch what is queued).
    #[arg(long, default_value_t = EngineConfig::default().batch_window.as_secs_f64() * 1e3)]
    batch_window_ms: f64,
    /// CPU threads of the student (default $DILLO_THREADS, else 2).
    #[arg(long)]
    threads: Option<usize>,
    /// A student judge rounds its backbone's inputs to int8 in its int8 kernels (faster verdicts
    /// for several candidates; probabilities change by the rounding).
    #[arg(long)]
    int8_inputs: bool,
    /// A student judge folds its LoRA adapters into 8-bit copies of its weights (two matmuls less
    /// per projection; the weights move by their rounding).
    #[arg(long)]
    merge_adapters: bool,
}

impl ServiceArgs {
    /// The service these flags describe.
    fn spec(&self) -> Result<ServiceSpec> {
        if !(self.batch_window_ms.is_finite() && self.batch_window_ms >= 0.0) {
            bail!("--batch-window-ms must be a finite value >= 0");
        }
        let max_body_bytes = self
            .max_body_kib
            .checked_mul(1024)
            .filter(|&b| b > 0)
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "--max-body-kib {}: must be at least 1 and at most {} KiB",
                    self.max_body_kib,
                    usize::MAX / 1024
                )
            })?;
        Ok(ServiceSpec {
            shipped: self.shipped.clone(),
            student: self.student.clone(),
            policy: self.policy.clone(),
            judge: self.judge,
            selection: self.selection,
            fallback: self.fallback,
            threshold: self.threshold,
            deadline_ms: self.deadline_ms,
            fast: dillo_model::FastInference {
                int8_inputs: self.int8_inputs,
                merge_adapters: self.merge_adapters,
            },
            limits: Limits {
                max_candidates: self.max_candidates,
                max_body_bytes,
                max_abs_action: self.max_abs_action,
                body_timeout_ms: self.body_timeout_ms,
                max_ood_score: self.max_ood_score,
                ..Limits::default()
            },
            engine: EngineConfig {
                max_batch_candidates: self.max_batch_candidates,
                max_queue: self.max_queue,
                batch_window: Duration::from_secs_f64(self.batch_window_ms / 1e3),
            },
        })
    }
}

/// Load the judge named by `a` (`load_service` checks its settings first) with the thread count it
/// asks for.
pub fn load_service(a: &ServiceArgs) -> Result<Service> {
    let spec = a.spec()?;
    dillo_lm::set_threads(
        a.threads
            .unwrap_or_else(|| dillo_lm::load::threads_from_env(2)),
    );
    Ok(dillo_pipeline::service::load_service(&spec)?)
}

#[derive(Args)]
pub struct ServeArgs {
    #[command(flatten)]
    service: ServiceArgs,
    /// Listen address (loopback by default). Any other address needs a bearer token.
    #[arg(long, default_value = "127.0.0.1:8090")]
    addr: std::net::SocketAddr,
    /// File holding the bearer token that every request but /v1/health must carry
    /// (`Authorization: Bearer TOKEN`). Default: the DILLO_SERVE_TOKEN variable, else none
    /// (then only a loopback address is served).
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// Requests per second one client IP address may make on average (over it: 429 with
    /// Retry-After); 0 turns the limit off.
    #[arg(long, default_value_t = RateLimit::default().per_second)]
    rate_limit: f64,
    /// Requests one client may make at once after being quiet.
    #[arg(long, default_value_t = RateLimit::default().burst)]
    rate_burst: f64,
    /// Open connections at most, from all clients.
    #[arg(long, default_value_t = ConnectionLimits::default().max_connections)]
    max_connections: usize,
    /// Open connections at most from one client IP address.
    #[arg(long, default_value_t = ConnectionLimits::default().max_connections_per_ip)]
    max_connections_per_ip: usize,
    /// Longest wait (s) for a request's headers, and for the next request on an idle connection.
    #[arg(long, default_value_t = ConnectionLimits::default().header_timeout.as_secs_f64())]
    header_timeout_s: f64,
    /// No access log (one line per request on standard error).
    #[arg(long)]
    no_access_log: bool,
}

impl ServeArgs {
    /// The server settings these flags give (the judge's engine settings apart).
    fn config(&self, token: Option<String>, engine: EngineConfig) -> Result<ServeConfig> {
        if !(self.header_timeout_s.is_finite() && self.header_timeout_s > 0.0) {
            bail!(
                "--header-timeout-s {}: must be finite and > 0",
                self.header_timeout_s
            );
        }
        let cfg = ServeConfig {
            addr: self.addr,
            engine,
            token,
            rate_limit: (self.rate_limit != 0.0).then_some(RateLimit {
                per_second: self.rate_limit,
                burst: self.rate_burst,
            }),
            access_log: !self.no_access_log,
            connections: ConnectionLimits {
                max_connections: self.max_connections,
                max_connections_per_ip: self.max_connections_per_ip,
                header_timeout: Duration::from_secs_f64(self.header_timeout_s),
                ..ConnectionLimits::default()
            },
        };
        cfg.validate()?;
        Ok(cfg)
    }
}

/// The bearer token from `--token-file` or `DILLO_SERVE_TOKEN` (surrounding whitespace trimmed).
fn bearer_token(file: Option<&std::path::Path>) -> Result<Option<String>> {
    let token = match file {
        Some(f) => Some(
            std::fs::read_to_string(f)
                .with_context(|| format!("reading the token file {}", f.display()))?,
        ),
        None => std::env::var("DILLO_SERVE_TOKEN").ok(),
    };
    Ok(token.map(|t| t.trim().to_string()))
}

pub fn run(a: ServeArgs) -> Result<()> {
    let token = bearer_token(a.token_file.as_deref())?;
    // Before the judge loads: a refused address, token or limit should not wait for it.
    a.config(token.clone(), EngineConfig::default())?;
    let s = load_service(&a.service)?;
    let info = s.info.clone();
    let cfg = a.config(token, s.engine)?;
    dillo_serve::server::serve_blocking(s.judge, s.info, cfg, |addr| {
        println!(
            "dillo serve: listening on http://{addr} (student {}, {} verdicts, D_z {}, chunk {}, tasks {}); Ctrl-C stops",
            info.student_id,
            info.verdict_mode,
            info.latent_dim,
            info.chunk_dim,
            if info.tasks.is_empty() { "any".to_string() } else { info.tasks.join(", ") }
        );
        use std::io::Write;
        let _ = std::io::stdout().flush();
    })?;
    println!("dillo serve: stopped");
    Ok(())
}
