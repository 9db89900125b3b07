//! `dillo serve`: the steering service for policies outside this repo, and the student it serves
//! (shared with `dillo bench serve`).
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::Args;
use dillo_serve::api::{Defaults, Descriptions, Limits, ServiceInfo};
use dillo_serve::engine::{EngineConfig, SharedJudge};
use dillo_serve::observe::RateLimit;
use dillo_serve::student::{critic_info, student_info, PolicyShape};
use dillo_serve::{ConnectionLimits, ServeConfig};
use dillo_steer::{Fallback, Selection};

/// Which student to serve, with which defaults and limits.
#[derive(Args, Clone)]
pub struct ServiceArgs {
    /// A shipped folder (policy + student, checksums verified before loading).
    #[arg(
        long,
        default_value = "shipped/drawer-open-v3",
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
    judge: Option<String>,
    /// Default selection rule of a request that names none: argmax, first-positive or
    /// max-p-positive. Default argmax for the critic, max-p-positive for a student.
    #[arg(long)]
    selection: Option<Selection>,
    /// Default fallback rule: first-candidate, last-refused or highest-p. Default first-candidate
    /// for the critic (argmax never falls back), highest-p for a student.
    #[arg(long)]
    fallback: Option<Fallback>,
    /// Default verdict threshold on p_positive.
    #[arg(long, default_value_t = dillo_steer::SteerConfig::default().threshold)]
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
    #[arg(long, default_value_t = dillo_serve::EngineConfig::default().max_batch_candidates)]
    max_batch_candidates: usize,
    /// Requests that may wait per lane before the service answers 429.
    #[arg(long, default_value_t = dillo_serve::EngineConfig::default().max_queue)]
    max_queue: usize,
    /// Wait this long (ms) after a request for more to batch with it (0: batch what is queued).
    #[arg(long, default_value_t = dillo_serve::EngineConfig::default().batch_window.as_secs_f64() * 1e3)]
    batch_window_ms: f64,
    /// CPU threads of the student (default $DILLO_THREADS, else 2).
    #[arg(long)]
    threads: Option<usize>,
}

/// The loaded judge, what `/v1/info` says about it, and the engine settings.
pub struct Service {
    pub judge: SharedJudge,
    pub info: ServiceInfo,
    pub engine: EngineConfig,
}

fn policy_shape(dir: &Path) -> Result<PolicyShape> {
    let meta = dillo_policy::checkpoint::read_meta(dir)
        .with_context(|| format!("reading the policy {}", dir.display()))?;
    Ok(PolicyShape {
        k: Some(meta.k),
        action_dim: Some(meta.action_dim),
        tasks: meta.tasks.clone(),
    })
}

/// Load the student named by `a` and describe it.
pub fn load_service(a: &ServiceArgs) -> Result<Service> {
    if !(0.0..=1.0).contains(&a.threshold) {
        bail!("--threshold {} is outside [0, 1]", a.threshold);
    }
    if a.deadline_ms.is_some_and(|d| !d.is_finite() || d <= 0.0)
        || !a.batch_window_ms.is_finite()
        || a.batch_window_ms < 0.0
    {
        bail!("--deadline-ms must be positive and --batch-window-ms not negative");
    }
    if !(a.max_abs_action.is_finite() && a.max_abs_action > 0.0) {
        bail!(
            "--max-abs-action {} must be a finite value > 0",
            a.max_abs_action
        );
    }
    if a.max_candidates == 0 || a.max_batch_candidates == 0 || a.max_queue == 0 {
        bail!("--max-candidates, --max-batch-candidates and --max-queue must be at least 1");
    }
    let threads = a
        .threads
        .unwrap_or_else(|| dillo_lm::load::threads_from_env(2));
    dillo_lm::set_threads(threads);
    let (student_dir, shape) = match &a.student {
        Some(s) => (
            s.clone(),
            match &a.policy {
                Some(p) => policy_shape(p)?,
                None => PolicyShape::default(),
            },
        ),
        None => {
            dillo_pipeline::manifest::verify(&a.shipped)
                .with_context(|| format!("verifying {}", a.shipped.display()))?;
            (
                a.shipped.join("student"),
                policy_shape(&a.shipped.join("policy"))?,
            )
        }
    };
    let critic_dir = a.shipped.join("critic");
    let use_critic = match a.judge.as_deref() {
        Some("critic") if a.student.is_some() => {
            bail!("--judge critic serves a shipped folder's critic: leave out --student")
        }
        Some("critic") => true,
        Some("student") => false,
        Some(other) => bail!("unknown --judge '{other}' (critic or student)"),
        None => a.student.is_none() && critic_dir.is_dir(),
    };
    let defaults = Defaults {
        threshold: a.threshold,
        selection: a.selection.unwrap_or(if use_critic {
            Selection::ArgMax
        } else {
            Selection::MaxPPositive
        }),
        fallback: a.fallback.unwrap_or(if use_critic {
            Fallback::FirstCandidate
        } else {
            Fallback::HighestP
        }),
        descriptions: Descriptions::None,
        deadline_ms: a.deadline_ms,
    };
    let limits = Limits {
        max_candidates: a.max_candidates,
        max_body_bytes: a
            .max_body_kib
            .checked_mul(1024)
            .filter(|&b| b > 0)
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "--max-body-kib {}: must be at least 1 and at most {} KiB",
                    a.max_body_kib,
                    usize::MAX / 1024
                )
            })?,
        max_abs_action: a.max_abs_action,
        body_timeout_ms: a.body_timeout_ms,
        max_ood_score: a.max_ood_score,
        ..Limits::default()
    };
    if !(limits.max_ood_score.is_finite() && limits.max_ood_score > 0.0) {
        bail!(
            "--max-ood-score {}: must be finite and > 0",
            limits.max_ood_score
        );
    }
    if !(limits.body_timeout_ms.is_finite() && limits.body_timeout_ms > 0.0) {
        bail!(
            "--body-timeout-ms {}: must be finite and > 0",
            limits.body_timeout_ms
        );
    }
    let (judge, info): (SharedJudge, ServiceInfo) = if use_critic {
        let critic = dillo_model::critic::MlpCritic::load(&critic_dir)
            .with_context(|| format!("loading the critic {}", critic_dir.display()))?;
        let info = critic_info(&critic_dir, &critic, shape, defaults, limits)?;
        (Arc::new(critic), info)
    } else {
        let student = dillo_pipeline::demo::load_saved_student(&student_dir)
            .with_context(|| format!("loading the student {}", student_dir.display()))?;
        let info = student_info(&student_dir, shape, defaults, limits)?
            .with_ood_stats(student.normalizer().clone())?;
        (Arc::new(student), info)
    };
    Ok(Service {
        judge,
        info,
        engine: EngineConfig {
            max_batch_candidates: a.max_batch_candidates,
            max_queue: a.max_queue,
            batch_window: Duration::from_secs_f64(a.batch_window_ms / 1e3),
        },
    })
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
