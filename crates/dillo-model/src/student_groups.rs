//! The student's verdict trained on candidate groups (the counterfactual teacher's q), with the
//! loss the MLP critic uses ([`crate::groups::GroupLoss`]): soft-target BCE on q plus the
//! within-state ranking term, so that p predicts which of a state's candidates succeeds.
//!
//! Two verdict modes train this way without a description pass:
//! - `head`: the verdict head on the projector output (no LLM pass at all);
//! - `token-first`: the LLM reads the task prompt and the soft prefix and answers with its verdict
//!   token. By default the prompt's KV cache is computed once and shared, so the LoRA adapters stay
//!   as they are (a changed adapter would change the prompt's keys and values) and the projectors
//!   and the verdict-token rows learn. With [`StudentGroupConfig::train_adapters`] each step runs
//!   the prompt and the batch's candidates in one packed pass, and the adapters learn too.
use std::time::Instant;

use candle_nn::ParamsAdamW;
use dillo_nn::AdamW;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::groups::{check_groups, GroupLoss, QGroup};
use crate::normalize::Normalizer;
use crate::student::Student;
use crate::{ModelError, Result};

/// Settings of training a student's verdict on groups.
#[derive(Debug, Clone, PartialEq)]
pub struct StudentGroupConfig {
    /// The loss (weights of the BCE and ranking terms, the target's discount).
    pub loss: GroupLoss,
    /// Passes over the groups. Default 5.
    pub epochs: usize,
    /// Peak learning rate of AdamW (cosine to zero after a 5 % warm-up). Default 1e-3.
    pub lr: f64,
    /// States per optimiser step, each with all its candidates. Default 16.
    pub groups_per_batch: usize,
    /// Seed of the batch order. Default 42.
    pub seed: u64,
    /// Token-first verdicts: train the LoRA adapters too (the prompt runs in every step's packed
    /// pass instead of from its cache). Default false (the earlier recipe; the head ignores it).
    pub train_adapters: bool,
}

impl Default for StudentGroupConfig {
    fn default() -> Self {
        Self {
            loss: GroupLoss::default(),
            epochs: 5,
            lr: 1e-3,
            groups_per_batch: 16,
            seed: 42,
            train_adapters: false,
        }
    }
}

/// Where training on groups is, for a progress display.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GroupStep {
    pub epoch: usize,
    pub step: usize,
    pub steps: usize,
    pub loss: f64,
    pub elapsed_s: f64,
}

/// The normaliser of a fresh student trained on `groups` (statistics of their latents and chunks).
pub fn normalizer_for_groups(groups: &[QGroup]) -> Result<Normalizer> {
    let z: Vec<&[f32]> = groups.iter().map(|g| g.latent.as_slice()).collect();
    let a: Vec<&[f32]> = groups
        .iter()
        .flat_map(|g| g.chunks.iter().map(Vec::as_slice))
        .collect();
    Normalizer::fit_rows(&z, &a)
}

/// Train `student`'s verdict on the groups of one task. `on_step` sees every optimiser step.
/// Returns the mean loss of the last epoch.
pub fn train_on_groups(
    student: &mut Student,
    task: &str,
    groups: &[QGroup],
    cfg: &StudentGroupConfig,
    mut on_step: impl FnMut(&GroupStep),
) -> Result<f64> {
    let n = check_groups(groups)?;
    cfg.loss.validate()?;
    if cfg.epochs == 0 || cfg.groups_per_batch == 0 || !(cfg.lr.is_finite() && cfg.lr > 0.0) {
        return Err(ModelError::Invalid(
            "epochs, groups per batch and the learning rate must be > 0".into(),
        ));
    }
    // Normalise once; the sizes are checked here, naming the group.
    let mut latents = Vec::with_capacity(groups.len());
    let mut chunks = Vec::with_capacity(groups.len());
    for (i, g) in groups.iter().enumerate() {
        let bad = |e: ModelError| ModelError::Invalid(format!("group {i}: {e}"));
        latents.push(student.norm.latent(&g.latent).map_err(bad)?);
        chunks.push(
            g.chunks
                .iter()
                .map(|c| student.norm.chunk(c))
                .collect::<Result<Vec<_>>>()
                .map_err(bad)?,
        );
    }
    let targets: Vec<Vec<f32>> = groups
        .iter()
        .map(|g| {
            g.targets(cfg.loss.discount)
                .into_iter()
                .map(|t| t as f32)
                .collect()
        })
        .collect();
    // No dropout: the prompt cache the token verdict reads was computed without it.
    student.set_training(false);
    let vars = student.verdict_vars(cfg.train_adapters);
    let mut opt = AdamW::new(
        vars,
        ParamsAdamW {
            lr: cfg.lr,
            ..ParamsAdamW::default()
        },
    )?;
    let steps = groups.len().div_ceil(cfg.groups_per_batch) * cfg.epochs;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut order: Vec<usize> = (0..groups.len()).collect();
    let start = Instant::now();
    let (mut step, mut last) = (0usize, f64::NAN);
    for epoch in 0..cfg.epochs {
        order.shuffle(&mut rng);
        let (mut sum, mut batches) = (0.0, 0usize);
        for batch in order.chunks(cfg.groups_per_batch) {
            let b = batch.len();
            let z: Vec<Vec<f32>> = batch
                .iter()
                .flat_map(|&g| std::iter::repeat_n(latents[g].clone(), n))
                .collect();
            let a: Vec<Vec<f32>> = batch
                .iter()
                .flat_map(|&g| chunks[g].iter().cloned())
                .collect();
            let y: Vec<f32> = batch
                .iter()
                .flat_map(|&g| targets[g].iter().copied())
                .collect();
            dillo_lm::ops::seed_dropout(cfg.seed ^ step as u64);
            let logit = student.verdict_logits(task, &z, &a, cfg.train_adapters)?;
            let loss = cfg.loss.loss(&logit, &y, b, n, student.device())?;
            let l = loss.to_scalar::<f32>()? as f64;
            if !l.is_finite() {
                return Err(ModelError::Invalid(format!(
                    "step {}: non-finite loss {l} on the groups {:?}; lower the learning rate",
                    step + 1,
                    &batch[..batch.len().min(8)]
                )));
            }
            opt.set_learning_rate(crate::train::lr_at(cfg.lr, step, steps, 0.05));
            opt.backward_step(&loss)?;
            sum += l;
            batches += 1;
            step += 1;
            on_step(&GroupStep {
                epoch,
                step,
                steps,
                loss: l,
                elapsed_s: start.elapsed().as_secs_f64(),
            });
        }
        last = sum / batches.max(1) as f64;
    }
    if cfg.train_adapters {
        // The cached prompts were computed with the adapters as they were.
        student.clear_prompt_cache();
    }
    Ok(last)
}
