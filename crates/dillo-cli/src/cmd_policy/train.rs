//! `dillo policy train`: chunked SAC on one task, or ACT on all of them. Every default is the
//! configuration's own (`SacConfig`, `ActConfig`, `PolicyTrainConfig`); the two that differ by
//! algorithm are [`TrainDefaults`].
use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, ValueEnum};
use dillo_policy::act::{ActConfig, ActTrainer};
use dillo_policy::sac::{PolicyTrainConfig, SacConfig, SacTrainer};
use dillo_sim::Task;

#[derive(Clone, Copy, ValueEnum)]
pub(super) enum AlgoArg {
    /// Soft actor-critic over action chunks (one task).
    Sac,
    /// ACT-style imitation policy (all tasks).
    Act,
}

/// The settings whose default depends on the algorithm (SAC counts environment steps, ACT
/// gradient updates): each written once, here or on its config's field.
struct TrainDefaults {
    lr: f64,
    eval_every: u64,
    resume_every: u64,
}

impl AlgoArg {
    fn defaults(self) -> TrainDefaults {
        match self {
            AlgoArg::Sac => TrainDefaults {
                lr: SacConfig::default().lr,
                eval_every: PolicyTrainConfig::default().eval_every,
                resume_every: PolicyTrainConfig::default().resume_every,
            },
            AlgoArg::Act => TrainDefaults {
                lr: ActConfig::default().lr,
                eval_every: 500,
                resume_every: 500,
            },
        }
    }
}

/// `what` with both algorithms' defaults, for `--help`.
fn per_algo_help(what: &str, value: fn(&TrainDefaults) -> f64) -> String {
    format!(
        "{what} [default: SAC {}, ACT {}]",
        value(&AlgoArg::Sac.defaults()),
        value(&AlgoArg::Act.defaults())
    )
}

/// Train a policy; resumes from OUT/resume when it exists.
#[derive(Args)]
pub(super) struct TrainArgs {
    /// Algorithm.
    #[arg(long, value_enum)]
    algo: AlgoArg,
    /// Task (drawer-open-v3, soccer-v3, sweep-into-v3; the -v3 may be left out).
    #[arg(long)]
    task: Task,
    /// Output folder (checkpoints threshold-*, final, evals/, resume/, evals.jsonl).
    #[arg(long, default_value_os_t = PolicyTrainConfig::default().out)]
    out: PathBuf,
    /// Env steps to train for (SAC) / gradient updates (ACT).
    #[arg(long, default_value_t = PolicyTrainConfig::default().total_env_steps)]
    steps: u64,
    /// Seed of initialisation, exploration and sampling.
    #[arg(long, default_value_t = SacConfig::default().seed)]
    seed: u64,
    /// Chunk length k (env steps per decision).
    #[arg(long, default_value_t = SacConfig::default().k)]
    k: usize,
    /// Hidden width (= D_z for SAC).
    #[arg(long, default_value_t = SacConfig::default().hidden)]
    hidden: usize,
    /// Batch size.
    #[arg(long, default_value_t = SacConfig::default().batch_size)]
    batch: usize,
    /// Scripted-expert episodes seeding a separate replay buffer (0 = pure SAC).
    #[arg(long, default_value_t = SacConfig::default().expert_episodes)]
    expert_seed_episodes: usize,
    /// Fraction of each batch drawn from the expert buffer.
    #[arg(long, default_value_t = SacConfig::default().expert_fraction)]
    expert_fraction: f64,
    /// Std of the noise on expert actions.
    #[arg(long, default_value_t = SacConfig::default().expert_action_noise)]
    expert_action_noise: f64,
    /// Behaviour-cloning warm-start updates on the expert buffer (0 = none).
    #[arg(long, default_value_t = SacConfig::default().bc_warm_start_updates)]
    bc_warm_start: usize,
    /// Weight of a behaviour-cloning term in every SAC actor update, TD3+BC style (0 = none).
    #[arg(long, default_value_t = SacConfig::default().bc_weight)]
    bc_weight: f64,
    /// Adam learning rate (default: the algorithm's own).
    #[arg(long, help = per_algo_help("Adam learning rate", |c| c.lr))]
    lr: Option<f64>,
    /// Random-action decisions before learning.
    #[arg(long, default_value_t = SacConfig::default().warmup_decisions)]
    warmup: usize,
    /// Gradient updates per decision.
    #[arg(long, default_value_t = SacConfig::default().updates_per_decision)]
    utd: usize,
    /// Initial entropy temperature.
    #[arg(long, default_value_t = SacConfig::default().init_alpha)]
    init_alpha: f64,
    /// Evaluate every this many env steps (SAC) / updates (ACT); 0 = only the final evaluation.
    #[arg(long, help = per_algo_help(
        "Evaluate every this many env steps (SAC) / updates (ACT); 0 = only the final evaluation",
        |c| c.eval_every as f64,
    ))]
    eval_every: Option<u64>,
    /// Episodes per periodic evaluation (per task for ACT).
    #[arg(long, default_value_t = PolicyTrainConfig::default().eval_episodes)]
    eval_episodes: usize,
    /// Episodes of the final evaluation.
    #[arg(long, default_value_t = PolicyTrainConfig::default().final_eval_episodes)]
    final_eval_episodes: usize,
    /// Success thresholds that trigger a checkpoint, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = PolicyTrainConfig::default().thresholds)]
    thresholds: Vec<f64>,
    /// Write the resume state every this many env steps (SAC) / updates (ACT).
    #[arg(long, help = per_algo_help(
        "Write the resume state every this many env steps (SAC) / updates (ACT)",
        |c| c.resume_every as f64,
    ))]
    resume_every: Option<u64>,
    /// ACT: scripted-expert demonstration episodes attempted per task (successful ones kept).
    #[arg(long, default_value_t = ActConfig::default().demos_per_task)]
    act_demos: usize,
    /// CPU threads (default: env DILLO_THREADS or 2).
    #[arg(long)]
    threads: Option<usize>,
    /// Hide the progress bar.
    #[arg(long)]
    no_progress: bool,
}

pub(super) fn run(a: TrainArgs) -> Result<()> {
    let dev = dillo_policy::Device::Cpu;
    let TrainArgs {
        algo,
        task,
        out,
        steps,
        seed,
        k,
        hidden,
        batch,
        expert_seed_episodes,
        expert_fraction,
        expert_action_noise,
        bc_warm_start,
        bc_weight,
        lr,
        warmup,
        utd,
        init_alpha,
        eval_every,
        eval_episodes,
        final_eval_episodes,
        thresholds,
        resume_every,
        act_demos,
        threads,
        no_progress,
    } = a;
    let n = dillo_policy::set_threads(threads);
    let defaults = algo.defaults();
    // The run settings, shared by both algorithms (ACT counts updates in its own config and
    // leaves the environment-step budget unused).
    let tc = PolicyTrainConfig {
        out,
        total_env_steps: steps,
        eval_every: eval_every.unwrap_or(defaults.eval_every),
        eval_episodes,
        final_eval_episodes,
        thresholds,
        resume_every: resume_every.unwrap_or(defaults.resume_every),
        command: std::env::args().collect::<Vec<_>>().join(" "),
        progress: !no_progress,
        ..PolicyTrainConfig::default()
    };
    match algo {
        AlgoArg::Sac => {
            let cfg = SacConfig {
                k,
                hidden,
                batch_size: batch,
                expert_episodes: expert_seed_episodes,
                expert_fraction,
                expert_action_noise,
                bc_warm_start_updates: bc_warm_start,
                bc_weight,
                lr: lr.unwrap_or(defaults.lr),
                warmup_decisions: warmup,
                updates_per_decision: utd,
                init_alpha,
                seed,
                ..SacConfig::default()
            };
            eprintln!(
                "training SAC on {task}: k={k}, hidden={hidden}, {n} threads -> {}",
                tc.out.display()
            );
            let mut trainer = SacTrainer::new(task, cfg, &dev)?;
            let st = trainer.train(&tc)?;
            println!("final {task}: {st}");
        }
        AlgoArg::Act => {
            // ACT is multi-task: --task is ignored beyond being required by the CLI; it
            // trains on all three tasks. --steps counts gradient updates here.
            let cfg = ActConfig {
                demos_per_task: act_demos,
                action_noise: expert_action_noise,
                updates: steps as usize,
                seed,
                lr: lr.unwrap_or(defaults.lr),
                ..ActConfig::default()
            };
            eprintln!(
                "training ACT on all tasks (after {task}): {} updates, {n} threads -> {}",
                cfg.updates,
                tc.out.display()
            );
            let mut trainer = ActTrainer::new(cfg, &dev)?;
            for (t, st) in trainer.train(&tc)? {
                println!("ACT {t}: {st}");
            }
        }
    }
    Ok(())
}
