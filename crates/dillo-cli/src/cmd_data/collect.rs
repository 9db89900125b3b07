//! `dillo collect`: roll the policies out into a dataset.
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use dillo_collect::{collect, CollectConfig};
use dillo_data::SamplingMode;
use dillo_sim::Task;

use super::{inspect, parse_size};

#[derive(Clone, Copy, ValueEnum)]
pub enum Sampling {
    /// Successful episodes: every chunk up to 2 past success; failed ones: a random window of 10.
    Authors,
    /// Every decision step.
    KeepAll,
}

/// `dillo collect`: roll out checkpoints x noise levels and record decision steps.
#[derive(Args)]
pub struct CollectArgs {
    /// Policy checkpoint folders, comma-separated (the competency spectrum).
    #[arg(long, value_delimiter = ',', required = true)]
    policy: Vec<PathBuf>,
    /// Task.
    #[arg(long)]
    task: Task,
    /// Episodes per (checkpoint, noise level).
    #[arg(long)]
    episodes: usize,
    /// Observation-noise standard deviations, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0")]
    obs_noise: Vec<f64>,
    /// Output dataset folder (resumed if it exists with the same configuration).
    #[arg(long)]
    out: PathBuf,
    /// MT1 seed of the task variants (42: training variants).
    #[arg(long, default_value_t = 42)]
    variant_seed: u32,
    /// Seed of noise, chunk sampling and sampling windows.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Which decision steps to keep.
    #[arg(long, value_enum, default_value_t = Sampling::Authors)]
    sampling: Sampling,
    /// Episodes per shard (the unit of resumption).
    #[arg(long, default_value_t = 10)]
    episodes_per_shard: usize,
    /// Execute the policy's deterministic chunk instead of a sample.
    #[arg(long)]
    deterministic: bool,
    /// Worker threads.
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Also store RGB frames of every kept decision step (offscreen rendering; JPEG under frames/).
    #[arg(long)]
    frames: bool,
    /// Cameras of the frames (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "corner3")]
    frame_cameras: Vec<String>,
    /// Frame size, WIDTHxHEIGHT.
    #[arg(long, default_value = "320x240")]
    frame_size: String,
    /// A frame every this many env steps of a chunk (the chunk's last step always).
    #[arg(long, default_value_t = 1)]
    frame_every: usize,
    /// No progress bar.
    #[arg(long)]
    no_progress: bool,
}

pub fn run_collect(a: CollectArgs) -> Result<()> {
    dillo_policy::set_threads(Some(1));
    let mut cfg = CollectConfig::new(a.task, a.policy, a.episodes);
    cfg.obs_noise = a.obs_noise;
    cfg.variant_seed = a.variant_seed;
    cfg.seed = a.seed;
    cfg.sampling = match a.sampling {
        Sampling::Authors => SamplingMode::default(),
        Sampling::KeepAll => SamplingMode::KeepAll,
    };
    cfg.episodes_per_shard = a.episodes_per_shard;
    cfg.stochastic = !a.deterministic;
    cfg.workers = a.workers;
    if a.frames {
        let (width, height) = parse_size(&a.frame_size)?;
        dillo_sim::render::probe().context("--frames needs offscreen rendering")?;
        cfg.frames = Some(dillo_collect::FrameConfig {
            cameras: a.frame_cameras,
            width,
            height,
            every: a.frame_every,
            ..Default::default()
        });
    }
    let units = cfg.units().len();
    let pb = crate::progress_bar_unless(a.no_progress, units, "collect");
    let start = Instant::now();
    let report = collect(&cfg, &a.out, |p| {
        pb.set_position(p.done as u64);
        true
    })?;
    pb.finish_and_clear();
    println!(
        "collected {} episodes ({} successful) into {} new shards ({} resumed), {} tuples in {:.1} s",
        report.episodes,
        report.successes,
        report.units_written,
        report.units_skipped,
        report.tuples,
        start.elapsed().as_secs_f64()
    );
    inspect(&a.out)
}
