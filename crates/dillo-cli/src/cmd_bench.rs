//! `dillo bench steer`: decision-step latency of the student judge (verdicts, + the chosen
//! candidate's description, + all descriptions; prompt cache on and off). `dillo bench train`:
//! seconds per 1,000 training examples of each stage, packed and padded. `dillo bench serve`: the
//! service under load.
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use dillo_model::{Normalizer, Student, StudentConfig};
use dillo_sim::Task;
use dillo_steer::bench::{bench_student, markdown_table, BenchCase, StudentBenchConfig};

#[derive(Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    command: BenchCommand,
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Latency of one steering decision with the student judge (real `Student::evaluate` calls on
    /// seeded random latents and chunks).
    Steer(SteerBenchArgs),
    /// Load test of `dillo serve` on loopback: latency p50/p95/p99 and throughput at several client
    /// counts (bounded request count and time per level).
    Serve(ServeBenchArgs),
    /// Training throughput: seconds per 1,000 examples of each stage's loss on a dataset's
    /// examples, the batch packed behind one prompt against padded, split into forward, backward
    /// and optimiser step.
    Train(TrainBenchArgs),
}

#[derive(Args)]
struct TrainBenchArgs {
    /// Dataset folder (annotated).
    #[arg(long)]
    data: PathBuf,
    /// Annotation set of the descriptions and verdicts.
    #[arg(long, default_value = "geometric")]
    annotations: String,
    /// Student to train from (default: a fresh token-first student on the cached Gemma-3 270M,
    /// normalised on the examples).
    #[arg(long)]
    student: Option<PathBuf>,
    /// Examples per step.
    #[arg(long, default_value_t = dillo_model::train_bench::TrainBenchConfig::default().batch)]
    batch: usize,
    /// Timed steps per case.
    #[arg(long, default_value_t = dillo_model::train_bench::TrainBenchConfig::default().steps)]
    steps: usize,
    /// CPU threads (default $DILLO_THREADS, else 2).
    #[arg(long)]
    threads: Option<usize>,
    /// Write the settings and rows as JSON here.
    #[arg(long)]
    out: Option<PathBuf>,
}

fn run_train_bench(a: TrainBenchArgs) -> Result<()> {
    let threads = a
        .threads
        .unwrap_or_else(|| dillo_lm::load::threads_from_env(2));
    dillo_lm::set_threads(threads);
    let ds = dillo_data::Dataset::open(&a.data)?;
    let examples =
        dillo_model::example::load_examples(&ds, &a.annotations, dillo_data::Split::Train)?;
    let (mut student, which) = saved_or_fresh(a.student.as_deref(), |bb| {
        let vocab = Student::description_vocab(&bb, examples.iter().map(|e| e.description.clone()));
        let s = Student::new(
            bb,
            StudentConfig::default(),
            Normalizer::fit(&examples)?,
            vocab,
        )?;
        Ok((s, "a fresh student (default config: token-first, prompt-first, LoRA r 16 on all projections)".to_string()))
    })?;
    let cfg = dillo_model::train_bench::TrainBenchConfig {
        batch: a.batch,
        steps: a.steps,
        ..Default::default()
    };
    eprintln!(
        "dillo bench train: {which}, {} train examples of {}, batch {}, {} timed steps after {} warm-up, {threads} threads",
        examples.len(),
        a.data.display(),
        cfg.batch,
        cfg.steps,
        cfg.warmup
    );
    let rows = dillo_model::train_bench::bench_train(&mut student, &examples, &cfg)?;
    print!("{}", dillo_model::train_bench::markdown(&rows));
    if let Some(out) = &a.out {
        let v = serde_json::json!({"student": which, "data": a.data, "threads": threads,
            "batch": cfg.batch, "steps": cfg.steps, "warmup": cfg.warmup, "rows": rows});
        crate::write_json_atomically(out, &v)?;
    }
    Ok(())
}

#[derive(Args)]
struct ServeBenchArgs {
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

fn run_serve_bench(a: ServeBenchArgs) -> Result<()> {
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
    service: crate::cmd_serve::Service,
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

#[derive(Args)]
struct SteerBenchArgs {
    /// Student checkpoint; without it, an untrained student on the default Gemma-3 270M backbone
    /// (D_z 256, k 5, action_dim 4, identity normaliser).
    #[arg(long)]
    student: Option<PathBuf>,
    /// Candidates per decision.
    #[arg(long, default_value_t = 5)]
    n: usize,
    /// Timed decisions per case.
    #[arg(long, default_value_t = 30)]
    iters: usize,
    /// Untimed decisions before them.
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    /// Seed of the random inputs.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Task whose prompt is used.
    #[arg(long, default_value = "drawer-open-v3")]
    task: Task,
    /// CPU threads (default $DILLO_THREADS, else 2).
    #[arg(long)]
    threads: Option<usize>,
    /// Longest description generated (tokens; also capped by the student's max_description_tokens).
    #[arg(long, default_value_t = 64)]
    max_tokens: usize,
    /// Cases: verdicts, verdicts-chosen, verdicts-all (comma-separated).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "verdicts,verdicts-chosen,verdicts-all"
    )]
    cases: Vec<String>,
    /// Prompt cache settings: on, off or both.
    #[arg(long, default_value = "both")]
    prompt_cache: String,
    /// Write the settings and rows as JSON here.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(a: BenchArgs) -> Result<()> {
    match a.command {
        BenchCommand::Steer(a) => run_steer_bench(a),
        BenchCommand::Serve(a) => run_serve_bench(a),
        BenchCommand::Train(a) => run_train_bench(a),
    }
}

/// The saved student at `dir` with its description, or `fresh` on the cached default backbone.
fn saved_or_fresh(
    dir: Option<&std::path::Path>,
    fresh: impl FnOnce(dillo_lm::Backbone) -> Result<(Student, String)>,
) -> Result<(Student, String)> {
    match dir {
        Some(dir) => Ok((
            dillo_pipeline::demo::load_saved_student(dir)
                .with_context(|| format!("loading {}", dir.display()))?,
            format!("student {}", dir.display()),
        )),
        None => fresh(
            dillo_lm::load_default(&dillo_lm::LoadOptions::default())
                .context("the default backbone (run scripts/setup-models.sh)")?,
        ),
    }
}

fn run_steer_bench(a: SteerBenchArgs) -> Result<()> {
    let threads = a
        .threads
        .unwrap_or_else(|| dillo_lm::load::threads_from_env(2));
    dillo_lm::set_threads(threads);
    dillo_policy::set_threads(Some(threads));
    let cases = a
        .cases
        .iter()
        .map(|c| match c.as_str() {
            "verdicts" => Ok(BenchCase::Verdicts),
            "verdicts-chosen" => Ok(BenchCase::VerdictsChosen),
            "verdicts-all" => Ok(BenchCase::VerdictsAll),
            other => bail!("unknown case '{other}' (verdicts, verdicts-chosen, verdicts-all)"),
        })
        .collect::<Result<Vec<_>>>()?;
    let prompt_cache = match a.prompt_cache.as_str() {
        "on" => vec![true],
        "off" => vec![false],
        "both" => vec![true, false],
        s => bail!("--prompt-cache must be on, off or both, not '{s}'"),
    };
    let (student, which) = saved_or_fresh(a.student.as_deref(), |bb| {
        {
            // A restricted vocabulary like a trained student's: the tokens of a few MetaWorld-style
            // descriptions.
            let vocab =
                Student::description_vocab(&bb, SAMPLE_DESCRIPTIONS.iter().map(|s| s.to_string()));
            let n_vocab = vocab.len();
            let s = Student::new(
                bb,
                StudentConfig::default(),
                Normalizer::identity(256, 5 * 4),
                vocab,
            )?;
            Ok((
                s,
                format!(
                    "UNTRAINED student (default config, D_z 256, k 5 x action_dim 4, identity normaliser, {n_vocab}+ token vocabulary from sample phrases)"
                ),
            ))
        }
    })?;
    let mut cfg = StudentBenchConfig {
        n: a.n,
        iters: a.iters,
        warmup: a.warmup,
        seed: a.seed,
        task: a.task,
        cases,
        prompt_cache,
        ..StudentBenchConfig::default()
    };
    cfg.options.generation.max_new_tokens = a.max_tokens;
    let bb = student.backbone();
    let max_desc = a
        .max_tokens
        .min(student.config().max_description_tokens + 1);
    let cpus = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(0);
    let settings = serde_json::json!({
        "judge": which,
        "backbone": bb.info().name,
        "backbone_source": bb.info().source,
        "dtype": format!("{:?}", bb.dtype()),
        "verdict": student.config().verdict,
        "placement": student.config().placement,
        "threads": threads,
        "cpus": cpus,
        "n": a.n,
        "iters": a.iters,
        "warmup": a.warmup,
        "seed": a.seed,
        "task": a.task.name(),
        "description_max_tokens": max_desc,
    });
    println!(
        "dillo bench steer: {which}\nbackbone {} ({}), dtype {:?}, verdict {:?}, placement {:?}; {threads} threads on {cpus} CPUs; N = {}, {} iters after {} warm-up, description max {max_desc} tokens, task {}",
        bb.info().name,
        bb.info().source,
        bb.dtype(),
        student.config().verdict,
        student.config().placement,
        a.n,
        a.iters,
        a.warmup,
        a.task.name()
    );
    let rows = bench_student(&student, &cfg, |r| {
        eprintln!(
            "  {} (prompt cache {}): p50 {:.1} ms",
            r.case.label(),
            if r.prompt_cache { "on" } else { "off" },
            r.p50_ms
        )
    })?;
    print!("{}", markdown_table(&rows));
    if let Some(out) = &a.out {
        crate::write_json_atomically(
            out,
            &serde_json::json!({"settings": settings, "rows": rows}),
        )?;
    }
    Ok(())
}

/// Phrases whose tokens make the untrained student's restricted vocabulary.
const SAMPLE_DESCRIPTIONS: [&str; 6] = [
    "The gripper moves toward the drawer handle and slows down above it.",
    "The arm pulls the handle back, and the drawer slides open a few centimetres.",
    "The end effector drifts to the left, away from the handle; the drawer does not move.",
    "The robot pushes the ball forward toward the goal but it rolls off to the right.",
    "The arm sweeps the puck across the table into the hole.",
    "The gripper stays in place and nothing changes.",
];
