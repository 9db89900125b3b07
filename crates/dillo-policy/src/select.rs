//! Checkpoint selection on validation variants.
//!
//! RL and imitation training are noisy: on this CPU the last checkpoint of a run is often not its
//! best (drawer-open SAC swung between 35 % and 100 % over its last 50k steps). A training run keeps
//! the policy of every periodic evaluation under `evals/`; [`select_best`] re-measures the most
//! promising of them (and `final`) on *validation* variants, which neither training (MT1 seed 42) nor
//! the held-out report (seed 1042) uses, keeps the winner, and only then measures the winner on the
//! held-out variants. The number reported for `best` is therefore not inflated by the selection.
use std::path::{Path, PathBuf};

use candle_core::Device;
use serde::{Deserialize, Serialize};

use crate::checkpoint;
use crate::error::{PolicyError, Result};
use crate::eval::{self, EvalConfig};
use crate::types::SuccessStats;

/// MT1 seed of the validation variants [2042] (training uses 42, the held-out report 1042).
pub const VALIDATION_VARIANT_SEED: u32 = 2042;

/// Settings of [`select_best`] (defaults in brackets).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SelectConfig {
    /// Candidates re-measured: the periodic checkpoints with the highest recorded success [4],
    /// plus `final`.
    pub top: usize,
    /// Validation episodes per candidate and task [30].
    pub validation_episodes: usize,
    /// MT1 seed of the validation variants [`VALIDATION_VARIANT_SEED`].
    pub validation_seed: u32,
    /// Held-out episodes for the winner, per task [50].
    pub held_out_episodes: usize,
    /// MT1 seed of the held-out variants [1042].
    pub held_out_seed: u32,
}

impl Default for SelectConfig {
    fn default() -> Self {
        Self {
            top: 4,
            validation_episodes: 30,
            validation_seed: VALIDATION_VARIANT_SEED,
            held_out_episodes: 50,
            held_out_seed: eval::HELD_OUT_VARIANT_SEED,
        }
    }
}

/// One re-measured candidate.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Candidate {
    /// Its folder.
    pub dir: PathBuf,
    /// Gradient updates behind it.
    pub train_updates: u64,
    /// Env steps behind it.
    pub train_env_steps: u64,
    /// Success recorded during training (the periodic evaluation), if any.
    pub recorded: Option<SuccessStats>,
    /// Success on the validation variants, pooled over the policy's tasks.
    pub validation: SuccessStats,
}

/// What [`select_best`] decided (also written to `RUN/best/selection.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointChoice {
    /// The settings used.
    pub config: SelectConfig,
    /// Every candidate, in the order measured.
    pub candidates: Vec<Candidate>,
    /// Index of the winner in `candidates`.
    pub winner: usize,
    /// The winner's held-out success, pooled over tasks.
    pub held_out: SuccessStats,
    /// The winner's held-out success per task.
    pub held_out_per_task: eval::PerTaskSuccess,
    /// Where the winner was copied (`RUN/best`).
    pub best_dir: PathBuf,
}

/// Success of `policy` over all its tasks, `episodes` each, on MT1 seed `variant_seed`.
fn measure(
    policy: &dyn crate::Policy,
    episodes: usize,
    variant_seed: u32,
) -> Result<(eval::PerTaskSuccess, SuccessStats)> {
    eval::evaluate_all_tasks(
        policy,
        &EvalConfig {
            episodes,
            variant_seed,
            seed: 11,
            ..EvalConfig::default()
        },
    )
}

/// The candidates of `run_dir`: the `top` periodic checkpoints under `evals/` by recorded success
/// (later ones first among equals), then `final` if present.
pub fn candidates(run_dir: &Path, top: usize) -> Result<Vec<PathBuf>> {
    let evals = run_dir.join("evals");
    let mut periodic: Vec<(f64, PathBuf)> = Vec::new();
    if evals.is_dir() {
        for e in std::fs::read_dir(&evals).map_err(|e| PolicyError::io(&evals, e))? {
            let p = e.map_err(|e| PolicyError::io(&evals, e))?.path();
            if !p.join(checkpoint::META).is_file() {
                continue;
            }
            let rate = checkpoint::read_meta(&p)?
                .measured_success
                .map_or(0.0, |s| s.rate);
            periodic.push((rate, p));
        }
    }
    // Highest recorded success first; among equals the later checkpoint (names sort by step).
    periodic.sort_by(|a, b| b.0.total_cmp(&a.0).then_with(|| b.1.cmp(&a.1)));
    let mut out: Vec<PathBuf> = periodic.into_iter().take(top).map(|(_, p)| p).collect();
    let fin = run_dir.join("final");
    if fin.join(checkpoint::META).is_file() {
        out.push(fin);
    }
    if out.is_empty() {
        return Err(PolicyError::ckpt(
            run_dir,
            "no checkpoints to select from (expected evals/step-* or final; train with periodic \
             evaluation and keep_eval_checkpoints)",
        ));
    }
    Ok(out)
}

/// Re-measure the candidates of `run_dir` on validation variants, copy the winner to
/// `run_dir/best` (label `best`, its held-out success as `measured_success`) and write
/// `run_dir/best/selection.json`. `on_candidate` is called after each measurement (progress).
pub fn select_best(
    run_dir: &Path,
    cfg: &SelectConfig,
    dev: &Device,
    mut on_candidate: impl FnMut(&Candidate),
) -> Result<CheckpointChoice> {
    if cfg.validation_episodes == 0 || cfg.held_out_episodes == 0 {
        return Err(PolicyError::InvalidConfig(
            "selection needs at least one validation and one held-out episode".into(),
        ));
    }
    if cfg.validation_seed == cfg.held_out_seed {
        return Err(PolicyError::InvalidConfig(format!(
            "the validation variants (seed {}) must differ from the held-out ones",
            cfg.validation_seed
        )));
    }
    let mut measured = Vec::new();
    for dir in candidates(run_dir, cfg.top)? {
        let policy = checkpoint::load_any(&dir, dev)?;
        let (_, validation) = measure(
            policy.as_ref(),
            cfg.validation_episodes,
            cfg.validation_seed,
        )?;
        let meta = policy.meta();
        let c = Candidate {
            dir,
            train_updates: meta.train_updates,
            train_env_steps: meta.train_env_steps,
            recorded: meta.measured_success,
            validation,
        };
        on_candidate(&c);
        measured.push(c);
    }
    // Highest validation success; among equals the one trained longest.
    let winner = (0..measured.len())
        .max_by(|&a, &b| {
            let (x, y) = (&measured[a], &measured[b]);
            x.validation
                .rate
                .total_cmp(&y.validation.rate)
                .then(x.train_updates.cmp(&y.train_updates))
        })
        .unwrap_or(0);
    let mut policy = checkpoint::load_any(&measured[winner].dir, dev)?;
    let (held_out_per_task, held_out) =
        measure(policy.as_ref(), cfg.held_out_episodes, cfg.held_out_seed)?;
    let meta = policy.meta_mut();
    meta.label = "best".into();
    meta.measured_success = Some(held_out);
    let best_dir = run_dir.join("best");
    let selection = CheckpointChoice {
        config: cfg.clone(),
        candidates: measured,
        winner,
        held_out,
        held_out_per_task,
        best_dir: best_dir.clone(),
    };
    let record = serde_json::to_string_pretty(&selection)?;
    checkpoint::write_dir_atomically(&best_dir, |tmp| {
        // The policy's own files (saved into the fresh folder), then the record beside them.
        policy.save(tmp)?;
        let p = tmp.join("selection.json");
        std::fs::write(&p, &record).map_err(|e| PolicyError::io(&p, e))
    })?;
    Ok(selection)
}
