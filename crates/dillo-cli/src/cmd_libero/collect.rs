//! `dillo libero collect`.
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use clap::Args;
use dillo_libero::collect::{self, CollectConfig};
use dillo_libero::suites;

use super::{progress, tasks_or_policy, Workers};

#[derive(Args)]
pub(super) struct CollectArgs {
    /// Policy checkpoints (comma-separated), the competency spectrum.
    #[arg(long, value_delimiter = ',', required = true)]
    policy: Vec<PathBuf>,
    /// Tasks (comma-separated; default: every task of the first policy).
    #[arg(long, value_delimiter = ',')]
    tasks: Vec<String>,
    /// Episodes per task, checkpoint and noise level.
    #[arg(long, default_value_t = 10)]
    episodes_per_task: usize,
    /// First initial state.
    #[arg(long, default_value_t = suites::COLLECT_FIRST_INIT)]
    first_init: usize,
    /// Observation-noise levels (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "0")]
    obs_noise: Vec<f64>,
    /// Seed of the episodes' randomness.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Dataset folder.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    workers: Workers,
}

pub(super) fn run(a: CollectArgs) -> Result<()> {
    dillo_policy::set_threads(Some(1));
    let tasks = tasks_or_policy(a.tasks, &a.policy[0])?;
    let cfg = CollectConfig {
        first_init: a.first_init,
        episodes_per_task: a.episodes_per_task,
        obs_noise: a.obs_noise,
        seed: a.seed,
        ..CollectConfig::new(a.policy, tasks)
    };
    let units = cfg.policies.len() * cfg.obs_noise.len() * cfg.tasks.len();
    let mut pool = a.workers.spawn(&cfg.tasks)?;
    let pb = progress(units, "shards");
    let t0 = Instant::now();
    let r = collect::collect(&mut pool, &cfg, &a.out, |u| {
        pb.set_position(u.done as u64);
        pb.set_message(format!(
            "last shard {}/{} successful",
            u.successes, u.episodes
        ));
    })?;
    pb.finish_and_clear();
    println!(
        "{} shards written ({} already there): {} episodes, {} successful, {} decision steps in {:.0} s -> {}",
        r.units_written,
        r.units_skipped,
        r.episodes,
        r.successes,
        r.tuples,
        t0.elapsed().as_secs_f64(),
        a.out.display()
    );
    Ok(())
}
