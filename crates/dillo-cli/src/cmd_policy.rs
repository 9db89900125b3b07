//! `dillo policy`: train chunked-SAC / ACT policies and evaluate checkpoints.
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use dillo_policy::act::{ActConfig, ActTrainer};
use dillo_policy::checkpoint;
use dillo_policy::eval::{self, EvalConfig};
use dillo_policy::sac::{PolicyTrainConfig, SacConfig, SacTrainer};
use dillo_policy::select::{self, SelectConfig};
use dillo_sim::Task;

/// Train and evaluate policies with readable latents.
#[derive(Args)]
pub struct PolicyArgs {
    #[command(subcommand)]
    command: PolicyCommand,
}

#[derive(Clone, Copy, ValueEnum)]
enum AlgoArg {
    /// Soft actor-critic over action chunks (one task).
    Sac,
    /// ACT-style imitation policy (all tasks).
    Act,
}

#[derive(Subcommand)]
enum PolicyCommand {
    /// Train a policy; resumes from OUT/resume when it exists.
    Train {
        /// Algorithm.
        #[arg(long, value_enum)]
        algo: AlgoArg,
        /// Task (drawer-open-v3, soccer-v3, sweep-into-v3; the -v3 may be left out).
        #[arg(long)]
        task: Task,
        /// Output folder (checkpoints threshold-*, final, evals/, resume/, evals.jsonl).
        #[arg(long, default_value = "runs/policy")]
        out: PathBuf,
        /// Env steps to train for (SAC) / gradient updates (ACT).
        #[arg(long, default_value_t = 300_000)]
        steps: u64,
        /// Seed of initialisation, exploration and sampling.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Chunk length k (env steps per decision).
        #[arg(long, default_value_t = 5)]
        k: usize,
        /// Hidden width (= D_z for SAC).
        #[arg(long, default_value_t = 256)]
        hidden: usize,
        /// Batch size.
        #[arg(long, default_value_t = 256)]
        batch: usize,
        /// Scripted-expert episodes seeding a separate replay buffer (0 = pure SAC).
        #[arg(long, default_value_t = 0)]
        expert_seed_episodes: usize,
        /// Fraction of each batch drawn from the expert buffer.
        #[arg(long, default_value_t = 0.5)]
        expert_fraction: f64,
        /// Std of the noise on expert actions.
        #[arg(long, default_value_t = 0.1)]
        expert_action_noise: f64,
        /// Behaviour-cloning warm-start updates on the expert buffer (0 = none).
        #[arg(long, default_value_t = 0)]
        bc_warm_start: usize,
        /// Weight of a behaviour-cloning term in every SAC actor update, TD3+BC style (0 = none).
        #[arg(long, default_value_t = 0.0)]
        bc_weight: f64,
        /// Adam learning rate (default: SAC 3e-4, ACT 1e-3).
        #[arg(long)]
        lr: Option<f64>,
        /// Random-action decisions before learning.
        #[arg(long, default_value_t = 1000)]
        warmup: usize,
        /// Gradient updates per decision.
        #[arg(long, default_value_t = 1)]
        utd: usize,
        /// Initial entropy temperature.
        #[arg(long, default_value_t = 0.1)]
        init_alpha: f64,
        /// Evaluate every this many env steps (SAC, default 10000) / updates (ACT, default 500);
        /// 0 = only the final evaluation.
        #[arg(long)]
        eval_every: Option<u64>,
        /// Episodes per periodic evaluation (per task for ACT).
        #[arg(long, default_value_t = 20)]
        eval_episodes: usize,
        /// Episodes of the final evaluation.
        #[arg(long, default_value_t = 50)]
        final_eval_episodes: usize,
        /// Success thresholds that trigger a checkpoint, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "0.2,0.5,0.8")]
        thresholds: Vec<f64>,
        /// Write the resume state every this many env steps (SAC, default 25000) / updates (ACT,
        /// default 500).
        #[arg(long)]
        resume_every: Option<u64>,
        /// ACT: scripted-expert demonstration episodes attempted per task (successful ones kept).
        #[arg(long, default_value_t = 30)]
        act_demos: usize,
        /// CPU threads (default: env DILLO_THREADS or 2).
        #[arg(long)]
        threads: Option<usize>,
        /// Hide the progress bar.
        #[arg(long)]
        no_progress: bool,
    },
    /// Pick a run's best checkpoint on validation variants (MT1 seed 2042), copy it to RUN/best and
    /// measure it on held-out variants: the periodic checkpoints with the highest recorded success
    /// and `final` are re-measured, so the reported number is not inflated by the choice.
    Select {
        /// Training run folder (holding evals/step-* and final).
        #[arg(long)]
        run: PathBuf,
        /// Periodic checkpoints re-measured (by recorded success), plus final.
        #[arg(long, default_value_t = 4)]
        top: usize,
        /// Validation episodes per candidate and task.
        #[arg(long, default_value_t = 30)]
        validation_episodes: usize,
        /// Held-out episodes for the winner, per task.
        #[arg(long, default_value_t = 50)]
        episodes: usize,
        /// CPU threads (default: env DILLO_THREADS or 2).
        #[arg(long)]
        threads: Option<usize>,
    },
    /// Evaluate a checkpoint on held-out variants: success rate with a 95 % Wilson interval.
    Eval {
        /// Checkpoint folder (holding meta.json and weights.safetensors).
        #[arg(long)]
        checkpoint: PathBuf,
        /// Episodes (cycling through the 50 variants).
        #[arg(long, default_value_t = 50)]
        episodes: usize,
        /// Std of Gaussian noise added to the observation before the policy sees it.
        #[arg(long, default_value_t = 0.0)]
        obs_noise: f64,
        /// Seed of the noise (and of sampling with --stochastic).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// MT1 seed of the variants (1042 = held out; training uses 42).
        #[arg(long, default_value_t = eval::HELD_OUT_VARIANT_SEED)]
        variant_seed: u32,
        /// Task (only needed for multi-task checkpoints; default: every task of the checkpoint).
        #[arg(long)]
        task: Option<Task>,
        /// Sample chunks (propose) instead of the deterministic act.
        #[arg(long)]
        stochastic: bool,
        /// CPU threads (default: env DILLO_THREADS or 2).
        #[arg(long)]
        threads: Option<usize>,
        /// Print the result as JSON.
        #[arg(long)]
        json: bool,
    },
}

/// Run `dillo policy ...`.
pub fn run(args: PolicyArgs) -> Result<()> {
    let dev = dillo_policy::Device::Cpu;
    match args.command {
        PolicyCommand::Train {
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
        } => {
            let n = dillo_policy::set_threads(threads);
            let command = std::env::args().collect::<Vec<_>>().join(" ");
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
                        lr: lr.unwrap_or(SacConfig::default().lr),
                        warmup_decisions: warmup,
                        updates_per_decision: utd,
                        init_alpha,
                        seed,
                        ..SacConfig::default()
                    };
                    let tc = PolicyTrainConfig {
                        out,
                        total_env_steps: steps,
                        eval_every: eval_every.unwrap_or(10_000),
                        eval_episodes,
                        final_eval_episodes,
                        thresholds,
                        resume_every: resume_every.unwrap_or(25_000),
                        command,
                        progress: !no_progress,
                        ..PolicyTrainConfig::default()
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
                        lr: lr.unwrap_or(ActConfig::default().lr),
                        ..ActConfig::default()
                    };
                    let tc = PolicyTrainConfig {
                        out,
                        eval_every: eval_every.unwrap_or(500),
                        eval_episodes,
                        final_eval_episodes,
                        thresholds,
                        resume_every: resume_every.unwrap_or(500),
                        command,
                        progress: !no_progress,
                        ..PolicyTrainConfig::default()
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
        PolicyCommand::Select {
            run,
            top,
            validation_episodes,
            episodes,
            threads,
        } => {
            dillo_policy::set_threads(threads);
            let cfg = SelectConfig {
                top,
                validation_episodes,
                held_out_episodes: episodes,
                ..SelectConfig::default()
            };
            eprintln!(
                "selecting in {}: top {top} periodic checkpoints + final, {validation_episodes} \
                 validation episodes each (MT1 seed {})",
                run.display(),
                cfg.validation_seed
            );
            let sel = select::select_best(&run, &cfg, &dev, |c| {
                eprintln!(
                    "  {:<40} recorded {:>5}  validation {}",
                    c.dir.display(),
                    c.recorded
                        .map_or("-".to_string(), |s| format!("{:.0} %", 100.0 * s.rate)),
                    c.validation
                );
            })
            .with_context(|| format!("selecting in {}", run.display()))?;
            println!(
                "best: {} -> {}; held-out (MT1 seed {}): {}",
                sel.candidates[sel.winner].dir.display(),
                sel.best_dir.display(),
                cfg.held_out_seed,
                sel.held_out
            );
            for (t, st) in &sel.held_out_per_task {
                println!("  {t}: {st}");
            }
            Ok(())
        }
        PolicyCommand::Eval {
            checkpoint: dir,
            episodes,
            obs_noise,
            seed,
            variant_seed,
            task,
            stochastic,
            threads,
            json,
        } => {
            dillo_policy::set_threads(threads);
            if obs_noise < 0.0 || !obs_noise.is_finite() {
                bail!("--obs-noise must be a finite value >= 0");
            }
            let policy = checkpoint::load_any(&dir, &dev)
                .with_context(|| format!("loading {}", dir.display()))?;
            let meta = policy.meta();
            let tasks: Vec<Task> = match task {
                Some(t) => vec![t],
                None => meta
                    .tasks
                    .iter()
                    .map(|t| t.parse())
                    .collect::<Result<_, _>>()
                    .context("`dillo policy eval` evaluates MetaWorld tasks in-process")?,
            };
            eprintln!(
                "{}: {} policy, k={}, D_z={}, trained {} env steps ({}), label {}",
                dir.display(),
                meta.algo,
                meta.k,
                meta.latent_dim,
                meta.train_env_steps,
                if meta.expert_seeding.is_some() {
                    "expert-seeded"
                } else {
                    "pure RL"
                },
                meta.label
            );
            for t in tasks {
                let cfg = EvalConfig {
                    episodes,
                    obs_noise,
                    variant_seed,
                    seed,
                    stochastic,
                    ..EvalConfig::default()
                };
                let st = eval::evaluate_task(policy.as_ref(), t, &cfg)?;
                if json {
                    println!(
                        "{}",
                        serde_json::json!({"checkpoint": dir, "task": t, "success": st})
                    );
                } else {
                    println!("{t}: success {st} (obs noise {obs_noise}, variants MT1 seed {variant_seed})");
                }
            }
            Ok(())
        }
    }
}
