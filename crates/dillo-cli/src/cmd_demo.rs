//! `dillo demo` (the main job) and `dillo ship` (pack checkpoints for it).
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use dillo_pipeline::commands::{strings, DilloCommand};
use dillo_pipeline::demo::{run_demo, DemoConfig, DemoReport, Progress};
use dillo_pipeline::manifest::{ship, Provenance, ShipRequest};
use dillo_sim::Task;
use indicatif::{ProgressBar, ProgressStyle};

/// `dillo demo`: describe-then-act end to end on one task with the shipped checkpoints.
#[derive(Args)]
pub struct DemoArgs {
    /// Task.
    #[arg(long, default_value = "drawer-open-v3")]
    task: Task,
    /// Shipped checkpoints (default shipped/<task>).
    #[arg(long)]
    shipped: Option<PathBuf>,
    /// Run folder (default runs/demo/<task>); a second run reuses what is still valid.
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Episodes rolled out for the fresh held-out evaluation set.
    #[arg(long, default_value_t = 20)]
    eval_episodes: usize,
    /// Evaluation steps that also get a description.
    #[arg(long, default_value_t = 48)]
    described: usize,
    /// Paired episodes (base, steered and every control on each).
    #[arg(long, default_value_t = DemoConfig::new(Task::DrawerOpen).steer_episodes)]
    steer_episodes: usize,
    /// The judge that steers: critic (the shipped counterfactual critic) or student. Default: the
    /// critic when the shipped folder has one, else the student.
    #[arg(long)]
    steer_judge: Option<String>,
    /// Judge-free control arms on the same episodes (deterministic, medoid, random, gripper).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "deterministic,medoid,random"
    )]
    controls: Vec<String>,
    /// Held-out episodes labelled by the counterfactual teacher to score the critic's ranking.
    #[arg(long, default_value_t = DemoConfig::new(Task::DrawerOpen).rank_episodes)]
    rank_episodes: usize,
    /// Candidates per decision. Default: the N recorded with the shipped critic (chosen on
    /// validation variants), else the demo's default.
    #[arg(long)]
    n: Option<usize>,
    /// Resampling rounds.
    #[arg(long, default_value_t = 1)]
    rounds: usize,
    /// Selection rule: argmax (the highest p, for the critic), first-positive (the paper) or
    /// max-p-positive.
    #[arg(long, default_value = "argmax")]
    selection: String,
    /// Fallback when every candidate is refused: first-candidate (the paper), last-refused or highest-p.
    #[arg(long, default_value = "first-candidate")]
    fallback: String,
    /// MT1 seed of the demo's task variants (training data uses 42, setting choices 2042, the
    /// steering reports 1042 and 3042).
    #[arg(long, default_value_t = DemoConfig::new(Task::DrawerOpen).variant_seed)]
    variant_seed: u32,
    /// Seed of the policy's sampling.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Run every stage with the project's own commands instead of the shipped checkpoints: train
    /// the SAC policy, collect, annotate, split, train the student on a CPU budget, ship, then the demo.
    #[arg(long)]
    from_scratch: bool,
    /// Environment steps of the from-scratch SAC run.
    #[arg(long, default_value_t = 80_000)]
    scratch_policy_steps: usize,
    /// Training examples of the from-scratch student (each stage sees them once).
    #[arg(long, default_value_t = 240)]
    scratch_student_examples: usize,
}

/// indicatif bars for the demo's stages.
struct Bars {
    bar: Option<ProgressBar>,
    started: Instant,
    stage: &'static str,
}

impl Progress for Bars {
    fn start(&mut self, stage: &'static str, total: u64) {
        let bar = if total > 0 {
            ProgressBar::new(total).with_style(
                ProgressStyle::with_template(
                    "{prefix:>9} [{bar:30}] {pos}/{len} {elapsed} (eta {eta})",
                )
                .expect("valid template")
                .progress_chars("=> "),
            )
        } else {
            ProgressBar::new_spinner()
        };
        bar.set_prefix(stage);
        self.bar = Some(bar);
        self.started = Instant::now();
        self.stage = stage;
    }

    fn advance(&mut self, done: u64) {
        if let Some(b) = &self.bar {
            b.set_position(done);
        }
    }

    fn finish(&mut self, summary: &str) {
        if let Some(b) = self.bar.take() {
            b.finish_and_clear();
        }
        eprintln!(
            "{:>9} {:6.1} s  {summary}",
            self.stage,
            self.started.elapsed().as_secs_f64()
        );
    }
}

fn pct(x: f64) -> String {
    format!("{:.1} %", 100.0 * x)
}

fn opt_pct(x: Option<f64>) -> String {
    x.map(pct).unwrap_or_else(|| "n/a".into())
}

fn print_report(r: &DemoReport, wall_s: f64) {
    let s = &r.steering;
    println!();
    println!(
        "## dillo demo: {} ({} paired episodes on held-out variants, N={}, R={})",
        r.task, s.base.episodes, r.steer_config.n, r.steer_config.rounds
    );
    println!();
    println!("| metric | value |");
    println!("|---|---|");
    for (name, arm) in [("base", &s.base), ("steered", &s.steered)] {
        println!(
            "| {name} success | {} [{}, {}] ({}/{}) |",
            pct(arm.rate),
            pct(arm.wilson_lo),
            pct(arm.wilson_hi),
            arm.successes,
            arm.episodes
        );
    }
    println!(
        "| gain | {:+.1} pp; steered-only {} / base-only {}, exact McNemar p = {:.2e} |",
        100.0 * (s.steered.rate - s.base.rate),
        s.steered_only,
        s.base_only,
        s.mcnemar_p
    );
    for (name, c) in &s.controls {
        println!(
            "| control: {name} (same episodes) | {} [{}, {}]; steered beats it {} / {}, p = {:.2e} |",
            pct(c.arm.rate),
            pct(c.arm.wilson_lo),
            pct(c.arm.wilson_hi),
            c.steered_only,
            c.control_only,
            c.steered_vs_p
        );
    }
    if let Some(m) = &r.ranking {
        println!(
            "| critic ranking (held-out states vs the counterfactual teacher) | within-state AUC {:.3} over {} pairs; regret {:.3} (candidate 1: {:.3}); calibration error {:.3} |",
            m.within_state_auc, m.pairs, m.regret, m.regret_first, m.calibration_error
        );
    }
    if let Some(st) = &r.student {
        println!(
            "| verdict accuracy (vs teacher) | {} (balanced {}; majority class {}) over {} steps |",
            pct(st.verdict_acc),
            pct(st.verdict_balanced_acc),
            pct(st
                .teacher_positive_share
                .max(1.0 - st.teacher_positive_share)),
            st.eval_steps
        );
        println!(
            "| T2O (improved / reference parser) | {} / {} over {} descriptions |",
            opt_pct(st.t2o),
            opt_pct(st.t2o_reference),
            st.described_steps
        );
        println!("| T2T (vs teacher text) | {} |", opt_pct(st.t2t));
    } else {
        println!("| student | none shipped for this task: no verdict accuracy, T2O or T2T |");
    }
    println!(
        "| latency per decision (p50 / p95) | {:.2} / {:.2} ms (policy {:.2} / {:.2} ms, {} verdicts {:.2} / {:.2} ms) |",
        s.decision_ms.p50, s.decision_ms.p95, s.policy_ms.p50, s.policy_ms.p95,
        match r.steer_judge { dillo_pipeline::demo::SteerJudge::Critic => "critic", dillo_pipeline::demo::SteerJudge::Student => "student" },
        s.judge_ms.p50, s.judge_ms.p95
    );
    if let Some(st) = &r.student {
        println!(
            "| student, one candidate | verdict {:.1} ms, verdict + description {:.0} ms |",
            st.verdict_ms_mean, st.describe_ms_mean
        );
    }
    println!(
        "| steering | {} decisions, {:.2} refusals/decision, {} fallbacks, {} deadline misses |",
        s.decisions, s.refusals_per_decision, s.fallbacks, s.deadline_misses
    );
    println!();
    let examples = r
        .student
        .as_ref()
        .map(|st| st.examples.as_slice())
        .unwrap_or(&[]);
    for (i, x) in examples.iter().enumerate() {
        println!(
            "example {} (episode {}, decision {}):\n  student: [{} p={:.2}] {}\n  teacher: [{}] {}\n  T2O of the student's description vs the simulator: {}",
            i + 1,
            x.episode_id,
            x.decision_index,
            if x.positive { "Positive" } else { "Negative" },
            x.p_positive,
            x.description,
            if x.teacher_positive { "Positive" } else { "Negative" },
            x.teacher_description,
            opt_pct(x.t2o)
        );
    }
    println!();
    let times: Vec<String> = r
        .stages
        .iter()
        .map(|t| {
            format!(
                "{} {:.1} s{}",
                t.stage,
                t.seconds,
                if t.cached { " (cached)" } else { "" }
            )
        })
        .collect();
    println!("time: {} ; total {:.1} s", times.join(", "), wall_s);
    let controls: serde_json::Map<String, serde_json::Value> = s
        .controls
        .iter()
        .map(|(k, c)| (k.clone(), serde_json::json!(c.arm.rate)))
        .collect();
    let line = serde_json::json!({
        "task": r.task, "episodes": s.base.episodes, "base_sr": s.base.rate,
        "steered_sr": s.steered.rate, "p_value": s.mcnemar_p, "steer_episodes": s.base.episodes,
        "controls": controls,
        "within_state_auc": r.ranking.as_ref().map(|m| m.within_state_auc),
        "verdict_acc": r.student.as_ref().map(|st| st.verdict_acc),
        "t2o": r.student.as_ref().and_then(|st| st.t2o),
        "decision_ms_p50": s.decision_ms.p50, "wall_s": wall_s,
    });
    println!("DEMO_RESULT {line}");
}

pub fn run_demo_cmd(a: DemoArgs) -> Result<()> {
    let start = Instant::now();
    let threads = dillo_lm::load::threads_from_env(2);
    dillo_lm::set_threads(threads);
    dillo_policy::set_threads(Some(1));
    let mut cfg = DemoConfig::new(a.task);
    if let Some(s) = a.shipped.clone() {
        cfg.shipped = s;
    }
    if let Some(r) = a.run_dir.clone() {
        cfg.run_dir = r;
    }
    cfg.eval_episodes = a.eval_episodes;
    cfg.described = a.described;
    cfg.steer_episodes = a.steer_episodes;
    cfg.steer_judge = a.steer_judge.as_deref().map(str::parse).transpose()?;
    cfg.controls = a.controls.clone();
    cfg.rank_episodes = a.rank_episodes;
    cfg.seed = a.seed;
    cfg.steer.n = a.n.unwrap_or_else(|| {
        dillo_model::critic::MlpCritic::load(&cfg.shipped.join("critic"))
            .ok()
            .and_then(|c| c.steer_candidates())
            .unwrap_or(cfg.steer.n)
    });
    cfg.steer.rounds = a.rounds;
    cfg.steer.selection = a.selection.parse()?;
    cfg.steer.fallback = a.fallback.parse()?;
    cfg.variant_seed = a.variant_seed;
    // Bad settings fail now, not after the from-scratch stages.
    cfg.validate()?;
    if a.from_scratch {
        if a.shipped.is_some() {
            bail!("--from-scratch makes its own checkpoints: leave out --shipped");
        }
        if a.run_dir.is_none() {
            cfg.run_dir = PathBuf::from("runs/demo-scratch").join(a.task.name());
        }
        cfg.shipped = cfg.run_dir.join("shipped");
        from_scratch(a.task, &cfg.run_dir, &cfg.shipped, &a)?;
    }
    if !cfg
        .shipped
        .join(dillo_pipeline::manifest::MANIFEST_FILE)
        .is_file()
    {
        bail!(
            "{} has no shipped checkpoints (MANIFEST.json) for {}: give --shipped DIR, or pack your own with `dillo ship`",
            cfg.shipped.display(),
            a.task
        );
    }
    eprintln!(
        "dillo demo: {} with {} ({} threads), artifacts in {}",
        a.task,
        cfg.shipped.display(),
        threads,
        cfg.run_dir.display()
    );
    let mut bars = Bars {
        bar: None,
        started: Instant::now(),
        stage: "",
    };
    let report = run_demo(&cfg, &mut bars)?;
    print_report(&report, start.elapsed().as_secs_f64());
    Ok(())
}

/// Run one of our own subcommands as a child process (so each stage is a command a user can rerun).
/// Runs one `dillo` stage as a child process.
fn dillo(args: &[String]) -> Result<()> {
    Ok(DilloCommand::current()?.run(args)?)
}

/// Every stage of the demo's inputs, from nothing, with the project's own commands. Each command is
/// resumable or skipped when its output is complete, so a killed run continues.
fn from_scratch(
    task: Task,
    run: &std::path::Path,
    shipped: &std::path::Path,
    a: &DemoArgs,
) -> Result<()> {
    std::fs::create_dir_all(run)?;
    let r = |p: &str| run.join(p).display().to_string();
    let t0 = Instant::now();
    // 1. policy: SAC over action chunks, checkpoints when success first crosses 0.2 / 0.5 / 0.8
    if !run.join("policy/final/meta.json").is_file() {
        let args = dillo_pipeline::reproduce::sac_train_args(
            task,
            &r("policy"),
            a.scratch_policy_steps as u64,
        );
        dillo(&args)?;
    }
    let spectrum = dillo_policy::checkpoint::spectrum(&run.join("policy"))?;
    let list = spectrum
        .iter()
        .map(|p| p.display().to_string())
        .collect::<Vec<_>>()
        .join(",");
    // 2. data: the spectrum x two noise levels, annotated by the geometric teacher, split by variant
    // (collect resumes: finished shards are skipped)
    dillo(&strings(&[
        "collect",
        "--policy",
        &list,
        "--task",
        task.name(),
        "--episodes",
        "20",
        "--obs-noise",
        "0,0.05",
        "--out",
        &r("data"),
    ]))?;
    dillo(&strings(&["annotate", "--data", &r("data")]))?;
    if !run.join("data/meta/splits.json").is_file() {
        dillo(&strings(&["data", "split", &r("data")]))?;
    }
    // 3. student: the 3-stage curriculum on a CPU budget
    let toml = format!(
        "# written by `dillo demo --from-scratch`\ndata = \"{}\"\nout = \"{}\"\nbatch_size = 8\nmax_train_examples = {}\nmax_val_examples = 32\ncheckpoint_every = 10\nthreads = 0\n\n[student]\nplacement = \"prompt-first\"\nverdict = \"token-first\"\nmax_description_tokens = 48\n\n[stage1]\nepochs = 0.34\nlr = 1e-3\n[stage2]\nepochs = 1.0\nlr = 2e-4\n[stage3]\nepochs = 1.0\nlr = 2e-4\n",
        r("data"),
        r("student"),
        a.scratch_student_examples
    );
    let cfg_path = run.join("student.toml");
    dillo_data::dataset::write_atomic(&cfg_path, toml.as_bytes())?;
    if !run.join("student/student/config.json").is_file() {
        dillo(&strings(&[
            "train",
            "--config",
            &cfg_path.display().to_string(),
        ]))?;
    }
    // 4. ship the spectrum's middle checkpoint (room for steering to help) with the student
    let policy = spectrum
        .iter()
        .find(|p| p.ends_with("threshold-0.50"))
        .or_else(|| spectrum.iter().find(|p| p.ends_with("final")))
        .context("the SAC run wrote no checkpoint")?;
    dillo(&strings(&[
        "ship",
        "--task",
        task.name(),
        "--policy",
        &policy.display().to_string(),
        "--student",
        &r("student/student"),
        "--student-command",
        &format!("dillo train --config {}", cfg_path.display()),
        "--out",
        &shipped.display().to_string(),
    ]))?;
    eprintln!(
        "from scratch: policy, data and student ready in {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

/// `dillo ship`: pack a policy and a student checkpoint (f16, checksummed, with provenance).
#[derive(Args)]
pub struct ShipArgs {
    /// Task.
    #[arg(long)]
    task: Task,
    /// Policy checkpoint folder.
    #[arg(long)]
    policy: PathBuf,
    /// Student checkpoint folder (leave out for a policy-only folder that a critic joins later).
    #[arg(long)]
    student: Option<PathBuf>,
    /// The command that trained the student (recorded in the manifest; required with --student).
    #[arg(long)]
    student_command: Option<String>,
    /// Total training wall time of the student in seconds, when it ran in several resumed parts
    /// (default: the last part's, from its config.json).
    #[arg(long)]
    student_wall_s: Option<f64>,
    /// Output folder (default shipped/<task>).
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run_ship(a: ShipArgs) -> Result<()> {
    let pmeta = dillo_policy::checkpoint::read_meta(&a.policy)?;
    let commit = dillo_pipeline::commands::git_commit();
    let student = match &a.student {
        None => None,
        Some(dir) => {
            let smeta = dillo_model::Student::read_meta(dir)?;
            let sjson = &smeta.provenance;
            let Some(command) = a.student_command.clone() else {
                bail!("--student needs --student-command (the command that trained it)");
            };
            Some((
                dir.clone(),
                Provenance {
                    command,
                    commit: commit.clone(),
                    data: format!(
                        "{} (annotations {}, {} train examples)",
                        sjson["provenance"]["data"].as_str().unwrap_or_default(),
                        sjson["provenance"]["annotations"]
                            .as_str()
                            .unwrap_or_default(),
                        sjson["provenance"]["train_examples"]
                    ),
                    wall_s: a
                        .student_wall_s
                        .unwrap_or_else(|| sjson["wall_s"].as_f64().unwrap_or(f64::NAN)),
                    source: dir.display().to_string(),
                },
            ))
        }
    };
    let req = ShipRequest {
        task: a.task.name().into(),
        policy_dir: a.policy.clone(),
        student,
        policy: Provenance {
            command: pmeta.command.clone(),
            commit,
            data: format!(
                "online RL on {} ({} env steps{})",
                a.task,
                pmeta.train_env_steps,
                if pmeta.expert_seeding.is_some() {
                    ", replay seeded with scripted-expert episodes"
                } else {
                    ""
                }
            ),
            wall_s: pmeta.train_wall_s,
            source: a.policy.display().to_string(),
        },
    };
    let out = a
        .out
        .unwrap_or_else(|| PathBuf::from("shipped").join(a.task.name()));
    let m = ship(&req, &out)?;
    let bytes: u64 = m
        .files
        .keys()
        .filter_map(|f| std::fs::metadata(out.join(f)).ok())
        .map(|m| m.len())
        .sum();
    println!(
        "shipped {} files ({:.1} MB, f16) to {}",
        m.files.len(),
        bytes as f64 / 1e6,
        out.display()
    );
    Ok(())
}
