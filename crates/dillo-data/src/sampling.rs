//! Which decision steps of an episode enter the dataset.
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::record::DecisionStep;

/// How an episode's decision steps are kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "mode")]
pub enum SamplingMode {
    /// Every decision step.
    KeepAll,
    /// The authors' option: a successful episode contributes all chunks up to `after_success` chunks past
    /// the first successful one; a failed episode a random window of `failed_window` consecutive chunks.
    Authors {
        after_success: usize,
        failed_window: usize,
    },
}

impl Default for SamplingMode {
    /// The authors' values: 2 chunks past success, windows of 10 chunks.
    fn default() -> Self {
        SamplingMode::Authors {
            after_success: 2,
            failed_window: 10,
        }
    }
}

impl SamplingMode {
    /// Keep the selected steps of one episode (rows in decision order). `seed` makes the failed-episode
    /// window reproducible (combine the collection seed and the episode id).
    pub fn select(self, rows: Vec<DecisionStep>, seed: u64) -> Vec<DecisionStep> {
        match self {
            SamplingMode::KeepAll => rows,
            SamplingMode::Authors {
                after_success,
                failed_window,
            } => {
                if let Some(first) = rows.iter().position(|r| r.chunk_success) {
                    rows.into_iter().take(first + after_success + 1).collect()
                } else if rows.len() <= failed_window {
                    rows
                } else {
                    let mut rng = ChaCha8Rng::seed_from_u64(seed);
                    let start = rng.gen_range(0..=rows.len() - failed_window);
                    rows.into_iter().skip(start).take(failed_window).collect()
                }
            }
        }
    }
}
