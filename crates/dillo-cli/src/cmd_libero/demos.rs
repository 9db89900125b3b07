//! `dillo libero demos`.
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Result};
use clap::Args;
use dillo_bridge::demos::DemoConfig;
use dillo_libero::suites;

use super::{progress, Workers};

#[derive(Args)]
pub(super) struct DemosArgs {
    /// Tasks (comma-separated; default: every task of `--suites`).
    #[arg(long, value_delimiter = ',')]
    tasks: Vec<String>,
    /// Suites whose tasks to record when `--tasks` is not given (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "libero_object")]
    suites: Vec<String>,
    /// Episodes (initial states) per task.
    #[arg(long, default_value_t = 40)]
    episodes_per_task: usize,
    /// First initial state (below 50: LIBERO's fixed states, which later stages use).
    #[arg(long, default_value_t = suites::SAMPLED_FIRST_INIT)]
    first_init: usize,
    /// Std of the Gaussian noise on executed actions.
    #[arg(long, default_value_t = DemoConfig::default().action_noise)]
    action_noise: f64,
    /// Seed of the noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output folder (replaced atomically).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    workers: Workers,
}

pub(super) fn run(a: DemosArgs, command: String) -> Result<()> {
    let mut pool = a.workers.spawn_suites(&a.suites.join(","))?;
    let hello = pool.envs_mut()[0].hello().clone();
    let tasks = if a.tasks.is_empty() {
        hello.tasks.clone()
    } else {
        if let Some(t) = a.tasks.iter().find(|t| !hello.tasks.contains(t)) {
            bail!("LIBERO (suites {:?}) has no task '{t}'", a.suites);
        }
        a.tasks
    };
    let cfg = DemoConfig {
        tasks,
        episodes_per_task: a.episodes_per_task,
        action_noise: a.action_noise,
        seed: a.seed,
        ..Default::default()
    };
    let pb = progress(cfg.tasks.len() * a.episodes_per_task, "episodes");
    let t0 = Instant::now();
    let (episodes, ok) = crate::cmd_bridge::record_demos(&mut pool, &cfg, a.first_init, &pb)?;
    let index = dillo_bridge::demos::save(&a.out, &hello, &cfg, &episodes, &command)?;
    let steps: usize = episodes.iter().map(|e| e.steps).sum();
    println!(
        "{ok} of {} episodes successful (initial states {}..{}), {steps} steps in {:.0} s -> {}",
        episodes.len(),
        a.first_init,
        a.first_init + a.episodes_per_task,
        t0.elapsed().as_secs_f64(),
        a.out.display()
    );
    for (t, kept, n) in &index.per_task {
        println!("  {t}: {kept}/{n}");
    }
    Ok(())
}
