//! The 3-stage curriculum: projector alignment, description distillation, verdict optimisation.
use std::time::Instant;

use candle_core::backprop::GradStore;
use candle_core::Var;
use candle_nn::ParamsAdamW;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::{TrainConfig, VerdictMode};
use crate::example::Example;
use crate::student::{Encoded, EvalOptions, LossParts, Student};
use crate::{ModelError, Result};
use dillo_nn::{AdamW, OptimizerState};

/// One line of the JSONL training log.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LogEntry {
    pub stage: u8,
    pub epoch: usize,
    pub step: usize,
    pub steps_in_stage: usize,
    pub loss: f64,
    pub desc_loss: f64,
    pub verdict_loss: f64,
    pub lr: f64,
    pub tokens_per_s: f64,
    pub elapsed_s: f64,
    /// Set on validation lines.
    pub val_desc_loss: Option<f64>,
    pub val_verdict_accuracy: Option<f64>,
}

/// Where a run is, for resuming.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct TrainState {
    /// Stage in progress (1-3), 4 when done.
    pub stage: u8,
    /// Optimiser steps already taken in that stage.
    pub step: usize,
}

/// Where a run resumes: its state, and the optimiser's moments of the stage in progress (without
/// them a resumed stage restarts AdamW from zero moments and drifts from an uninterrupted run).
#[derive(Debug, Clone)]
pub struct Resume {
    pub state: TrainState,
    pub optimizer: Option<OptimizerState>,
}

/// Summary per stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageReport {
    pub stage: u8,
    pub steps: usize,
    pub wall_s: f64,
    pub tokens: usize,
    pub tokens_per_s: f64,
    pub final_loss: f64,
}

/// Learning rate at `step` of `total`: linear warm-up over `warmup` steps, then cosine to zero.
pub fn lr_at(peak: f64, step: usize, total: usize, warmup_ratio: f64) -> f64 {
    let warmup = ((total as f64) * warmup_ratio).ceil() as usize;
    if step < warmup {
        return peak * (step + 1) as f64 / warmup as f64;
    }
    let progress = (step - warmup) as f64 / (total - warmup).max(1) as f64;
    peak * 0.5 * (1.0 + (std::f64::consts::PI * progress.min(1.0)).cos())
}

fn add_grads(acc: &mut Option<GradStore>, grads: GradStore, vars: &[Var]) -> Result<()> {
    match acc {
        None => *acc = Some(grads),
        Some(a) => {
            for v in vars {
                if let Some(g) = grads.get(v.as_tensor()) {
                    let sum = match a.get(v.as_tensor()) {
                        Some(prev) => (prev + g)?,
                        None => g.clone(),
                    };
                    a.insert(v.as_tensor(), sum);
                }
            }
        }
    }
    Ok(())
}

/// Stop on a non-finite loss, naming the stage, the step and the examples of the micro-batch, so
/// that nothing trained on it is saved as final.
fn check_finite(parts: &LossParts, stage: u8, step: usize, batch: &[&Encoded]) -> Result<()> {
    let total = parts.total.to_scalar::<f32>()?;
    if total.is_finite() && parts.description.is_finite() && parts.verdict.is_finite() {
        return Ok(());
    }
    let examples: Vec<String> = batch
        .iter()
        .take(8)
        .map(|e| format!("episode {} decision {}", e.episode_id, e.decision_index))
        .collect();
    Err(ModelError::Invalid(format!(
        "stage {stage}, step {}: non-finite loss (total {total}, description {}, verdict {}) on \
         the batch of {}{}; nothing from this step is saved",
        step + 1,
        parts.description,
        parts.verdict,
        examples.join(", "),
        if batch.len() > 8 { ", ..." } else { "" }
    )))
}

/// Stop on a non-finite gradient (a finite loss can still overflow on the way back), naming the
/// stage, the step and the batch, before the optimiser applies it.
fn check_finite_grads(
    grads: &GradStore,
    vars: &[Var],
    stage: u8,
    step: usize,
    batch: &[&Encoded],
) -> Result<()> {
    for (i, v) in vars.iter().enumerate() {
        let Some(g) = grads.get(v.as_tensor()) else {
            continue;
        };
        let sum = g.sqr()?.sum_all()?.to_dtype(candle_core::DType::F64)?;
        let sum = sum.to_scalar::<f64>()?;
        if !sum.is_finite() {
            let first = batch
                .first()
                .map(|e| format!("episode {} decision {}", e.episode_id, e.decision_index))
                .unwrap_or_default();
            return Err(ModelError::Invalid(format!(
                "stage {stage}, step {}: the gradient of trainable tensor {i} {:?} is not finite \
                 (squared norm {sum}) on the batch of {} examples from {first}; nothing from this \
                 step is applied or saved",
                step + 1,
                g.dims(),
                batch.len()
            )));
        }
    }
    Ok(())
}

/// Batches of one task each, shuffled.
fn batches<'a>(data: &'a [Encoded], size: usize, rng: &mut ChaCha8Rng) -> Vec<Vec<&'a Encoded>> {
    let mut by_task: std::collections::BTreeMap<&str, Vec<&Encoded>> = Default::default();
    for e in data {
        by_task.entry(e.task.as_str()).or_default().push(e);
    }
    let mut out = Vec::new();
    for (_, mut v) in by_task {
        v.shuffle(rng);
        out.extend(v.chunks(size).map(|c| c.to_vec()));
    }
    out.shuffle(rng);
    out
}

/// Validation: mean description loss and verdict accuracy.
pub fn validate(student: &Student, val: &[Example], cfg: &TrainConfig) -> Result<(f64, f64)> {
    if val.is_empty() {
        return Ok((f64::NAN, f64::NAN));
    }
    let enc = student.encode_all(val)?;
    let mut loss_sum = 0.0;
    let mut n = 0usize;
    // The training micro-batch, at most 8: a verdict-only run may use large batches that never
    // pass through the LLM, but the validation loss does.
    let micro = (cfg.batch_size / cfg.grad_accumulation.max(1)).clamp(1, 8);
    for chunk in enc.chunks(micro) {
        // one task per batch
        let refs: Vec<&Encoded> = chunk.iter().filter(|e| e.task == chunk[0].task).collect();
        let parts = student.loss(&refs, 1.0, 0.0)?;
        loss_sum += parts.description * refs.len() as f64;
        n += refs.len();
    }
    let opts = EvalOptions::default();
    let mut correct = 0usize;
    for e in val {
        let p = student.evaluate(&e.task, &e.latent, std::slice::from_ref(&e.chunk), &opts)?;
        correct += (p[0].positive == e.positive) as usize;
    }
    Ok((
        loss_sum / n.max(1) as f64,
        correct as f64 / val.len() as f64,
    ))
}

/// Run the curriculum. `checkpoint` is called with the student and the state to save (every
/// `cfg.checkpoint_every` steps and after each stage) and the optimiser's state; `log` receives
/// every log line. `resume` skips what an earlier run finished and, within a stage, restores the
/// optimiser, so that a resumed run takes the same steps as an uninterrupted one. Returns a report
/// per stage that ran.
pub fn train(
    student: &mut Student,
    train: &[Example],
    val: &[Example],
    cfg: &TrainConfig,
    resume: Option<Resume>,
    mut checkpoint: impl FnMut(&Student, TrainState, &OptimizerState) -> Result<()>,
    mut log: impl FnMut(&LogEntry),
) -> Result<Vec<StageReport>> {
    cfg.validate()?;
    if train.is_empty() {
        return Err(ModelError::Invalid("no training examples".into()));
    }
    let enc = student.encode_all(train)?;
    let start = Instant::now();
    let mut reports = Vec::new();
    let (resume, mut resume_optimizer) = match resume {
        Some(r) => (r.state, r.optimizer),
        None => (TrainState { stage: 1, step: 0 }, None),
    };
    for (stage, sc) in [(1u8, &cfg.stage1), (2, &cfg.stage2), (3, &cfg.stage3)] {
        if stage < resume.stage || sc.epochs <= 0.0 {
            continue;
        }
        let (desc_w, verdict_w) = match stage {
            1 | 2 => (1.0, 0.0),
            _ => (cfg.desc_weight, cfg.verdict_weight),
        };
        let mut vars = student.projector_vars();
        if stage >= 2 {
            vars.extend(student.backbone_vars());
        }
        if stage == 3 {
            vars.extend(student.head_vars());
        }
        let mut opt = AdamW::new(
            vars.clone(),
            ParamsAdamW {
                lr: sc.lr,
                weight_decay: cfg.weight_decay,
                ..ParamsAdamW::default()
            },
        )?;
        let per_epoch = enc.len().div_ceil(cfg.batch_size);
        let total = ((per_epoch as f64) * sc.epochs).ceil().max(1.0) as usize;
        if stage == resume.stage && resume.step > 0 {
            if let Some(state) = resume_optimizer.take() {
                opt.restore(state)?;
            }
        }
        let first_step = if stage == resume.stage {
            resume.step
        } else {
            0
        };
        let stage_start = Instant::now();
        let mut tokens = 0usize;
        let mut step = 0usize;
        let mut last_loss = f64::NAN;
        let mut epoch = 0usize;
        let micro = cfg.batch_size / cfg.grad_accumulation;
        student.set_training(true);
        loop {
            let mut rng =
                ChaCha8Rng::seed_from_u64(cfg.seed ^ ((stage as u64) << 32) ^ epoch as u64);
            for batch in batches(&enc, cfg.batch_size, &mut rng) {
                if step >= total {
                    // A fractional last epoch ends here; it is still validated below.
                    break;
                }
                if step < first_step {
                    step += 1;
                    continue;
                }
                let lr = lr_at(sc.lr, step, total, cfg.warmup_ratio);
                opt.set_learning_rate(lr);
                // the step's dropout masks from (seed, stage, step): a resumed run draws the same
                dillo_lm::ops::seed_dropout(cfg.seed ^ ((stage as u64) << 56) ^ step as u64);
                let t0 = Instant::now();
                let mut acc: Option<GradStore> = None;
                let (mut loss_sum, mut d_sum, mut v_sum, mut n_tok) = (0.0, 0.0, 0.0, 0usize);
                let n_micro = batch.len().div_ceil(micro.max(1));
                for mb in batch.chunks(micro.max(1)) {
                    let parts = student.loss(mb, desc_w, verdict_w)?;
                    check_finite(&parts, stage, step, mb)?;
                    let scaled = (parts.total.clone() / n_micro as f64)?;
                    let grads = scaled.backward()?;
                    add_grads(&mut acc, grads, &vars)?;
                    loss_sum += parts.total.to_scalar::<f32>()? as f64 / n_micro as f64;
                    d_sum += parts.description / n_micro as f64;
                    v_sum += parts.verdict / n_micro as f64;
                    n_tok += parts.tokens;
                }
                if let Some(g) = acc {
                    check_finite_grads(&g, &vars, stage, step, &batch)?;
                    opt.step(&g)?;
                }
                tokens += n_tok;
                last_loss = loss_sum;
                step += 1;
                log(&LogEntry {
                    stage,
                    epoch,
                    step,
                    steps_in_stage: total,
                    loss: loss_sum,
                    desc_loss: d_sum,
                    verdict_loss: v_sum,
                    lr,
                    tokens_per_s: n_tok as f64 / t0.elapsed().as_secs_f64().max(1e-9),
                    elapsed_s: start.elapsed().as_secs_f64(),
                    val_desc_loss: None,
                    val_verdict_accuracy: None,
                });
                if cfg.checkpoint_every > 0 && step % cfg.checkpoint_every == 0 && step < total {
                    student.set_training(false);
                    student.clear_prompt_cache();
                    checkpoint(student, TrainState { stage, step }, &opt.state())?;
                    student.set_training(true);
                }
            }
            epoch += 1;
            // validation at each epoch end
            student.set_training(false);
            student.clear_prompt_cache();
            // An evenly spread subset: the split is ordered by episode.
            let stride = match cfg.max_val_examples {
                0 => 1,
                m => val.len().div_ceil(m).max(1),
            };
            let vset: Vec<Example> = val.iter().step_by(stride).cloned().collect();
            let (vl, va) = validate(student, &vset, cfg)?;
            log(&LogEntry {
                stage,
                epoch,
                step,
                steps_in_stage: total,
                loss: last_loss,
                desc_loss: f64::NAN,
                verdict_loss: f64::NAN,
                lr: 0.0,
                tokens_per_s: 0.0,
                elapsed_s: start.elapsed().as_secs_f64(),
                val_desc_loss: Some(vl),
                val_verdict_accuracy: (stage == 3
                    || student.config().verdict == VerdictMode::TokenFirst)
                    .then_some(va),
            });
            student.set_training(true);
            if step >= total {
                break;
            }
        }
        student.set_training(false);
        student.clear_prompt_cache();
        let wall = stage_start.elapsed().as_secs_f64();
        checkpoint(
            student,
            TrainState {
                stage: stage + 1,
                step: 0,
            },
            &opt.state(),
        )?;
        reports.push(StageReport {
            stage,
            steps: step - first_step,
            wall_s: wall,
            tokens,
            tokens_per_s: tokens as f64 / wall.max(1e-9),
            final_loss: last_loss,
        });
    }
    Ok(reports)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_non_finite_loss_names_the_stage_step_and_examples() {
        let dev = candle_core::Device::Cpu;
        let parts = |v: f32| LossParts {
            total: candle_core::Tensor::new(v, &dev).unwrap(),
            description: v as f64,
            verdict: 0.0,
            tokens: 1,
            positions: 1,
        };
        let e = Encoded {
            latent: vec![],
            chunk: vec![],
            targets: vec![],
            verdict_at: None,
            positive: true,
            task: "t".into(),
            episode_id: 7,
            decision_index: 3,
        };
        check_finite(&parts(0.5), 3, 0, &[&e]).unwrap();
        let msg = check_finite(&parts(f32::NAN), 3, 41, &[&e])
            .unwrap_err()
            .to_string();
        assert!(msg.contains("stage 3, step 42"), "{msg}");
        assert!(msg.contains("episode 7 decision 3"), "{msg}");
        // A finite loss whose gradient is not: sqrt at 0 has an infinite slope.
        let v = Var::new(&[0f32, 4.0], &dev).unwrap();
        let loss = v.as_tensor().sqrt().unwrap().sum_all().unwrap();
        assert!(loss.to_scalar::<f32>().unwrap().is_finite());
        let grads = loss.backward().unwrap();
        let msg = check_finite_grads(&grads, std::slice::from_ref(&v), 2, 9, &[&e])
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("stage 2, step 10") && msg.contains("gradient"),
            "{msg}"
        );
        let w = Var::new(&[1f32, 4.0], &dev).unwrap();
        let grads = w
            .as_tensor()
            .sqrt()
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        check_finite_grads(&grads, std::slice::from_ref(&w), 2, 9, &[&e]).unwrap();
    }

    #[test]
    fn schedule_warms_up_then_decays_to_zero() {
        let lrs: Vec<f64> = (0..100).map(|s| lr_at(1.0, s, 100, 0.1)).collect();
        assert!((lrs[0] - 0.1).abs() < 1e-12);
        assert!((lrs[9] - 1.0).abs() < 1e-12);
        assert!(lrs[10] <= 1.0 && lrs[50] < lrs[20] && lrs[99] < 0.01);
    }
}
