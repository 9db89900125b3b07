//! The run settings both policy trainers share (output folder, evaluation and checkpoint
//! schedule, resume), and their progress display.
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::eval;

/// Training-run settings shared by the algorithms (defaults in brackets).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyTrainConfig {
    /// Output folder: checkpoints, `resume/`, `evals.jsonl`.
    pub out: PathBuf,
    /// Env steps to train for [300000].
    pub total_env_steps: u64,
    /// Evaluate every this many env steps [10000].
    pub eval_every: u64,
    /// Episodes per periodic evaluation (held-out variants) [20].
    pub eval_episodes: usize,
    /// Episodes of the final evaluation [50].
    pub final_eval_episodes: usize,
    /// MT1 seed of the training variants [42].
    pub train_variant_seed: u32,
    /// MT1 seed of the held-out evaluation variants [1042].
    pub eval_variant_seed: u32,
    /// Save a checkpoint when evaluated success first reaches each of these [0.2, 0.5, 0.8].
    pub thresholds: Vec<f64>,
    /// Write the resume state every this many env steps [25000].
    pub resume_every: u64,
    /// Keep the actor of every periodic evaluation under `evals/` (about 0.4 MB each) [true].
    pub keep_eval_checkpoints: bool,
    /// The command line, recorded in the metadata.
    pub command: String,
    /// Show a progress bar [true].
    pub progress: bool,
}

impl Default for PolicyTrainConfig {
    fn default() -> Self {
        Self {
            out: PathBuf::from("runs/policy"),
            total_env_steps: 300_000,
            eval_every: 10_000,
            eval_episodes: 20,
            final_eval_episodes: 50,
            train_variant_seed: 42,
            eval_variant_seed: eval::HELD_OUT_VARIANT_SEED,
            thresholds: vec![0.2, 0.5, 0.8],
            resume_every: 25_000,
            keep_eval_checkpoints: true,
            command: String::new(),
            progress: true,
        }
    }
}

impl PolicyTrainConfig {
    /// Where a run keeps its resume state: `out/resume`.
    pub fn resume_dir(&self) -> PathBuf {
        self.out.join("resume")
    }
}

/// A training progress bar over `len` `unit`s (hidden unless `show`).
pub(crate) fn progress_bar(len: u64, unit: &str, show: bool) -> indicatif::ProgressBar {
    if !show {
        return indicatif::ProgressBar::hidden();
    }
    let pb = indicatif::ProgressBar::new(len);
    pb.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{{elapsed_precise}} [{{bar:30}}] {{pos}}/{{len}} {unit} ({{per_sec}}, eta {{eta}}) {{msg}}"
        ))
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    pb
}

/// Print a line above the progress bar, or to stderr when the bar is hidden.
pub(crate) fn log_line(pb: &indicatif::ProgressBar, msg: String) {
    if pb.is_hidden() {
        eprintln!("{msg}");
    } else {
        pb.println(msg);
    }
}
