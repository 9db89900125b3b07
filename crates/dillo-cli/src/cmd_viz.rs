//! `dillo viz`: qualitative figures (SVG contact sheets with the stored frames).
use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand};
use dillo_pipeline::figures::{episode_figure, steer_figure, EpisodeFigure, SteerFigure};

#[derive(Args)]
pub struct VizArgs {
    #[command(subcommand)]
    command: VizCommand,
}

#[derive(Subcommand)]
enum VizCommand {
    /// One episode of a dataset collected with `--frames`: o_t and o_{t+k} of each decision next to
    /// the teacher's and the predictions' descriptions and verdicts, and what happened.
    Episode(EpisodeArgs),
    /// One steered episode from `dillo steer eval --records`: replayed in the simulator, each shown
    /// decision with the frame where every candidate would have led (chosen in green, rejected in red)
    /// and the verdicts and descriptions.
    Steer(SteerVizArgs),
}

#[derive(Args)]
struct SteerVizArgs {
    /// Decision records of `dillo steer eval --records`.
    #[arg(long)]
    records: PathBuf,
    /// The task of the run.
    #[arg(long)]
    task: dillo_sim::Task,
    /// The run's --variant-seed.
    #[arg(long, default_value_t = dillo_policy::eval::HELD_OUT_VARIANT_SEED)]
    variant_seed: u32,
    /// Episode index in the run.
    #[arg(long, default_value_t = 0)]
    episode: usize,
    /// Camera.
    #[arg(long, default_value = "corner3")]
    camera: String,
    /// Most decisions shown (evenly spread).
    #[arg(long, default_value_t = 6)]
    max_decisions: usize,
    /// Frame size, WIDTHxHEIGHT.
    #[arg(long, default_value = "240x180")]
    size: String,
    /// Output SVG.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct EpisodeArgs {
    /// Dataset folder (collected with `dillo collect --frames`).
    #[arg(long)]
    data: PathBuf,
    /// Episode id.
    #[arg(long)]
    episode: u64,
    /// Annotation set of the teacher.
    #[arg(long, default_value = "geometric")]
    annotations: String,
    /// Predictions tables (`dillo predict --out`) to show next to the teacher.
    #[arg(long, num_args = 1..)]
    predictions: Vec<PathBuf>,
    /// Camera of the frames (default: the first stored).
    #[arg(long)]
    camera: Option<String>,
    /// Most decisions shown (evenly spread over the episode).
    #[arg(long, default_value_t = 10)]
    max_decisions: usize,
    /// Output SVG.
    #[arg(long)]
    out: PathBuf,
}

pub fn run(a: VizArgs) -> Result<()> {
    match a.command {
        VizCommand::Episode(a) => run_episode(a),
        VizCommand::Steer(a) => run_steer(a),
    }
}

fn run_episode(a: EpisodeArgs) -> Result<()> {
    let fig = episode_figure(&EpisodeFigure {
        data: a.data,
        episode: a.episode,
        annotations: a.annotations,
        predictions: a.predictions,
        camera: a.camera,
        max_decisions: a.max_decisions,
    })?;
    crate::write_atomic(&a.out, fig.svg.as_bytes())?;
    println!(
        "wrote {} ({} decisions of {})",
        a.out.display(),
        fig.shown,
        fig.available
    );
    Ok(())
}

fn run_steer(a: SteerVizArgs) -> Result<()> {
    let (width, height) = crate::cmd_data::parse_size(&a.size)?;
    let fig = steer_figure(&SteerFigure {
        records: a.records,
        task: a.task,
        variant_seed: a.variant_seed,
        episode: a.episode,
        camera: a.camera,
        max_decisions: a.max_decisions,
        width,
        height,
    })?;
    crate::write_atomic(&a.out, fig.svg.as_bytes())?;
    println!(
        "wrote {} ({} of {} decisions)",
        a.out.display(),
        fig.shown,
        fig.available
    );
    Ok(())
}
