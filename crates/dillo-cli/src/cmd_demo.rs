//! `dillo demo` (the main job) and `dillo ship` (pack checkpoints for it).
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Result};
use clap::Args;
use dillo_pipeline::commands::DilloCommand;
use dillo_pipeline::demo::scratch::ScratchBudget;
use dillo_pipeline::demo::{run_demo, DemoConfig, Progress};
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
    scratch_policy_steps: u64,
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
        dillo_pipeline::demo::scratch::from_scratch(
            &DilloCommand::current()?,
            a.task,
            &cfg.run_dir,
            &cfg.shipped,
            ScratchBudget {
                policy_steps: a.scratch_policy_steps,
                student_examples: a.scratch_student_examples,
            },
        )?;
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
    let wall_s = start.elapsed().as_secs_f64();
    println!();
    print!("{}", report.to_markdown(wall_s));
    println!("DEMO_RESULT {}", report.result_line(wall_s));
    Ok(())
}

/// `dillo ship`: pack a policy and a student checkpoint (f16, checksummed, with provenance).
#[derive(Args)]
pub struct ShipArgs {
    /// Task the policy was trained on, or the suite of a multi-task policy (`libero_object`).
    #[arg(long)]
    task: String,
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
    let task = dillo_pipeline::manifest::shipped_task(&a.task, &pmeta)?;
    let commit = dillo_pipeline::commands::git_commit();
    let student = match &a.student {
        None => None,
        Some(dir) => {
            let Some(command) = a.student_command.clone() else {
                bail!("--student needs --student-command (the command that trained it)");
            };
            Some((
                dir.clone(),
                dillo_pipeline::manifest::student_provenance(
                    dir,
                    command,
                    commit.clone(),
                    a.student_wall_s,
                )?,
            ))
        }
    };
    let req = ShipRequest {
        task: task.clone(),
        policy_dir: a.policy.clone(),
        student,
        policy: Provenance {
            command: pmeta.command.clone(),
            commit,
            data: dillo_pipeline::manifest::policy_data(&task, &pmeta),
            wall_s: pmeta.train_wall_s,
            source: a.policy.display().to_string(),
        },
    };
    let out = a
        .out
        .unwrap_or_else(|| PathBuf::from("shipped").join(&task));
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
