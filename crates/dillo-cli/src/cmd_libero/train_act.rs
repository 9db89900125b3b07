//! `dillo libero train-act`.
use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;
use dillo_libero::act::{self, TrainOptions};
use dillo_policy::sac::PolicyTrainConfig;
use dillo_policy::Device;

use super::Workers;

#[derive(Args)]
pub(super) struct TrainActArgs {
    /// Demonstration folder.
    #[arg(long)]
    demos: PathBuf,
    /// Output folder (resumes from OUT/resume).
    #[arg(long)]
    out: PathBuf,
    /// Gradient updates.
    #[arg(long, default_value_t = TrainOptions::default().updates)]
    updates: usize,
    /// Batch size.
    #[arg(long, default_value_t = TrainOptions::default().batch)]
    batch: usize,
    /// Peak learning rate.
    #[arg(long, default_value_t = TrainOptions::default().lr)]
    lr: f64,
    /// Evaluate every this many updates (0 = only at the end).
    #[arg(long, default_value_t = 500)]
    eval_every: u64,
    /// Episodes per task at each periodic evaluation.
    #[arg(long, default_value_t = 1)]
    eval_episodes: usize,
    /// Episodes per task at the final evaluation.
    #[arg(long, default_value_t = 2)]
    final_eval_episodes: usize,
    /// Pooled success levels at which a `threshold-X.XX` checkpoint is kept.
    #[arg(long, value_delimiter = ',', default_value = "0.2,0.5,0.8")]
    thresholds: Vec<f64>,
    /// Write the resume state every this many updates.
    #[arg(long, default_value_t = 500)]
    resume_every: u64,
    /// Seed of the initialisation and batches.
    #[arg(long, default_value_t = TrainOptions::default().seed)]
    seed: u64,
    /// CPU threads for the network.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Feed the raw observations (default: normalised by the demonstrations' mean and std,
    /// saved with the network).
    #[arg(long)]
    raw_obs: bool,
    /// Leave out the relative-position tokens (object - hand, target - object).
    #[arg(long)]
    no_rel: bool,
    /// Chunk length k (steps predicted and executed per decision).
    #[arg(long, default_value_t = TrainOptions::default().chunk)]
    chunk: usize,
    /// Embedding width.
    #[arg(long, default_value_t = TrainOptions::default().embed)]
    embed: usize,
    /// Encoder and decoder layers (each).
    #[arg(long, default_value_t = TrainOptions::default().layers)]
    layers: usize,
    /// Feed-forward width.
    #[arg(long, default_value_t = TrainOptions::default().ff)]
    ff: usize,
    /// Mixture modes of the action head.
    #[arg(long, default_value_t = TrainOptions::default().modes)]
    modes: usize,
    /// Evaluate with sampled chunks (as collection does) instead of the most likely mode's
    /// mean.
    #[arg(long)]
    stochastic_eval: bool,
    /// No progress bar.
    #[arg(long)]
    no_progress: bool,
    #[command(flatten)]
    workers: Workers,
}

pub(super) fn run(a: TrainActArgs, command: String) -> Result<()> {
    dillo_policy::set_threads(Some(a.threads));
    if a.final_eval_episodes == 0 {
        bail!("--final-eval-episodes must be at least 1");
    }
    let opts = TrainOptions {
        updates: a.updates,
        batch: a.batch,
        lr: a.lr,
        seed: a.seed,
        chunk: a.chunk,
        embed: a.embed,
        layers: a.layers,
        ff: a.ff,
        modes: a.modes,
        relative_tokens: !a.no_rel,
        normalize: !a.raw_obs,
    };
    let (cfg, demo_set) = act::prepare_training(&a.demos, &opts)?;
    let tasks = cfg.net.tasks.clone();
    eprintln!(
        "ACT on {} LIBERO tasks: {} demonstrations ({} attempted), {} samples; {} updates -> {}",
        tasks.len(),
        demo_set.episodes,
        demo_set.attempted,
        demo_set.len(),
        a.updates,
        a.out.display()
    );
    let tc = PolicyTrainConfig {
        out: a.out,
        eval_every: a.eval_every,
        eval_episodes: a.eval_episodes,
        final_eval_episodes: a.final_eval_episodes,
        thresholds: a.thresholds,
        resume_every: a.resume_every,
        command,
        progress: !a.no_progress,
        ..PolicyTrainConfig::default()
    };
    let mut pool = a.workers.spawn(&tasks)?;
    let per_task = act::train(
        &mut pool,
        cfg,
        &tc,
        &demo_set,
        a.stochastic_eval,
        &Device::Cpu,
    )?;
    for (t, st) in &per_task {
        println!("ACT {t}: {st}");
    }
    if let Some(best) = act::keep_best(&tc.out)? {
        println!(
            "best periodic evaluation: update {} ({:.1} %) -> {}",
            best.updates,
            100.0 * best.success.rate,
            tc.out.join(act::BEST).display()
        );
    }
    Ok(())
}
