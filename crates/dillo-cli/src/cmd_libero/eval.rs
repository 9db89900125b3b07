//! `dillo libero eval`.
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use dillo_libero::rollout;
use dillo_libero::suites::{self, plan};

use super::{ensure_parent, progress, tasks_or_policy, Workers};

#[derive(Args)]
pub(super) struct EvalArgs {
    /// Policy checkpoints (comma-separated).
    #[arg(long, value_delimiter = ',', required = true)]
    policy: Vec<PathBuf>,
    /// Tasks (comma-separated; default: every task of the first policy).
    #[arg(long, value_delimiter = ',')]
    tasks: Vec<String>,
    /// Episodes per task.
    #[arg(long, default_value_t = 5)]
    episodes_per_task: usize,
    /// First initial state (the demonstrations used 0-9).
    #[arg(long, default_value_t = suites::EVAL_FIRST_INIT)]
    first_init: usize,
    /// Std of the Gaussian observation noise the policy sees.
    #[arg(long, default_value_t = 0.0)]
    obs_noise: f64,
    /// Seed of the policy's sampling.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Execute the most likely mode's mean chunk instead of a sampled one.
    #[arg(long)]
    deterministic: bool,
    /// JSON report.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    workers: Workers,
}

pub(super) fn run(a: EvalArgs, command: String) -> Result<()> {
    dillo_policy::set_threads(Some(1));
    if !(a.obs_noise.is_finite() && a.obs_noise >= 0.0) {
        bail!("--obs-noise must be a finite value >= 0");
    }
    let tasks = tasks_or_policy(a.tasks, &a.policy[0])?;
    let episodes = plan(&tasks, a.first_init, a.episodes_per_task)?;
    let mut pool = a.workers.spawn(&tasks)?;
    let settings = rollout::RolloutSettings {
        obs_noise: a.obs_noise,
        seed: a.seed,
        stochastic: !a.deterministic,
    };
    let mut results = Vec::new();
    for path in &a.policy {
        let pb = progress(episodes.len(), "episodes");
        let r = rollout::evaluate_checkpoint(&mut pool, path, &episodes, &settings, |_| pb.inc(1))
            .with_context(|| format!("evaluating {}", path.display()))?;
        pb.finish_and_clear();
        println!("{} ({}): {}", path.display(), r.label, r.pooled);
        for (s, st) in &r.per_suite {
            println!("  {s}: {st}");
        }
        results.push(r);
    }
    ensure_parent(&a.out)?;
    let file = rollout::EvalFile {
        command,
        first_init: a.first_init,
        episodes_per_task: a.episodes_per_task,
        settings,
        results,
    };
    crate::write_json_atomically(&a.out, &serde_json::to_value(&file)?)?;
    println!("-> {}", a.out.display());
    Ok(())
}
