//! `dillo policy eval`: a checkpoint's success on held-out variants.
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use dillo_policy::checkpoint;
use dillo_policy::eval::{self, EvalConfig};
use dillo_sim::Task;

/// Evaluate a checkpoint on held-out variants: success rate with a 95 % Wilson interval.
#[derive(Args)]
pub(super) struct EvalArgs {
    /// Checkpoint folder (holding meta.json and weights.safetensors).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Episodes (cycling through the 50 variants).
    #[arg(long, default_value_t = EvalConfig::default().episodes)]
    episodes: usize,
    /// Std of Gaussian noise added to the observation before the policy sees it.
    #[arg(long, default_value_t = EvalConfig::default().obs_noise)]
    obs_noise: f64,
    /// Seed of the noise (and of sampling with --stochastic).
    #[arg(long, default_value_t = EvalConfig::default().seed)]
    seed: u64,
    /// MT1 seed of the variants (1042 = held out; training uses 42).
    #[arg(long, default_value_t = EvalConfig::default().variant_seed)]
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
}

pub(super) fn run(a: EvalArgs) -> Result<()> {
    let dev = dillo_policy::Device::Cpu;
    let EvalArgs {
        checkpoint: dir,
        episodes,
        obs_noise,
        seed,
        variant_seed,
        task,
        stochastic,
        threads,
        json,
    } = a;
    dillo_policy::set_threads(threads);
    if obs_noise < 0.0 || !obs_noise.is_finite() {
        bail!("--obs-noise must be a finite value >= 0");
    }
    let policy =
        checkpoint::load_any(&dir, &dev).with_context(|| format!("loading {}", dir.display()))?;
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
