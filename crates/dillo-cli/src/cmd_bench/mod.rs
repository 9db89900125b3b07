//! `dillo bench`: `steer` (decision-step latency of the student judge: verdicts, + the chosen
//! candidate's description, + all descriptions; prompt cache on and off), `train` (seconds per
//! 1,000 training examples of each stage, packed and padded), `serve` (the service under load and
//! abuse), `peer` (dillo's LoRA step, decoding and prefill against PyTorch + transformers + PEFT on
//! the same configuration). One file per benchmark.
use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use dillo_model::Student;

mod peer;
mod serve;
mod steer;
mod train;

use peer::PeerBenchArgs;
use serve::ServeBenchArgs;
use steer::SteerBenchArgs;
use train::TrainBenchArgs;

#[derive(Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    command: BenchCommand,
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Latency of one steering decision with the student judge (real `Student::evaluate` calls on
    /// seeded random latents and chunks).
    Steer(SteerBenchArgs),
    /// Load test of `dillo serve` on loopback: latency p50/p95/p99 and throughput at several client
    /// counts (bounded request count and time per level).
    Serve(ServeBenchArgs),
    /// Training throughput: seconds per 1,000 examples of each stage's loss on a dataset's
    /// examples, the batch packed behind one prompt against padded, split into forward, backward
    /// and optimiser step.
    Train(TrainBenchArgs),
    /// dillo against the PyTorch + transformers + PEFT stack on the same configuration (Gemma-3 270M
    /// from the same GGUF, LoRA r 16 on q_proj and v_proj, batch 8 x 96, full-vocabulary loss, AdamW;
    /// batch-1 decoding and prefill), alternating rounds in one run; needs `scripts/setup.sh peer`.
    Peer(PeerBenchArgs),
}

pub fn run(a: BenchArgs) -> Result<()> {
    match a.command {
        BenchCommand::Steer(a) => steer::run_steer_bench(a),
        BenchCommand::Serve(a) => serve::run_serve_bench(a),
        BenchCommand::Train(a) => train::run_train_bench(a),
        BenchCommand::Peer(a) => peer::run_peer_bench_cmd(a),
    }
}

/// The saved student at `dir` with its description, or `fresh` on the cached default backbone.
pub(super) fn saved_or_fresh(
    dir: Option<&std::path::Path>,
    fresh: impl FnOnce(dillo_lm::Backbone) -> Result<(Student, String)>,
) -> Result<(Student, String)> {
    match dir {
        Some(dir) => Ok((
            dillo_pipeline::demo::load_saved_student(dir)
                .with_context(|| format!("loading {}", dir.display()))?,
            format!("student {}", dir.display()),
        )),
        None => fresh(
            dillo_lm::load_default(&dillo_lm::LoadOptions::default())
                .context("the default backbone (run scripts/setup-models.sh)")?,
        ),
    }
}
