//! Training throughput (`dillo bench train`): seconds per 1,000 training examples of each stage's
//! real loss on a student and a dataset's examples, with the batch packed behind one copy of its
//! task prompt and padded, interleaved, and the time of a step split into the forward pass (loss),
//! the backward pass and the optimiser step. A benchmark: it measures and reports, never asserts.
use std::time::Instant;

use candle_nn::ParamsAdamW;
use dillo_nn::AdamW;
use serde::Serialize;

use crate::example::Example;
use crate::student::Student;
use crate::{ModelError, Result};

/// Settings. Defaults on the fields.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainBenchConfig {
    /// Examples per step (one task). Default 8, the curriculum's batch.
    pub batch: usize,
    /// Timed steps per case. Default 3.
    pub steps: usize,
    /// Untimed steps before them. Default 1.
    pub warmup: usize,
}

impl Default for TrainBenchConfig {
    fn default() -> Self {
        TrainBenchConfig {
            batch: 8,
            steps: 3,
            warmup: 1,
        }
    }
}

/// One measured case.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrainBenchRow {
    /// `stages 1-2 (descriptions)` or `stage 3 (descriptions + verdict)`.
    pub stage: &'static str,
    /// Packed behind one prompt (true) or padded.
    pub packed: bool,
    pub batch: usize,
    pub steps: usize,
    /// Mean seconds per step of each part, and in all.
    pub forward_s: f64,
    pub backward_s: f64,
    pub optimizer_s: f64,
    pub step_s: f64,
    /// Seconds per 1,000 examples at this step time.
    pub s_per_1000: f64,
    /// Description tokens scored per step.
    pub tokens_per_step: f64,
    /// Sequence positions the language model computed per step (the packed batch holds its
    /// prompt once; the padded one once per row, and every row padded to the longest).
    pub positions_per_step: f64,
}

const STAGES: [(&str, f64, f64); 2] = [
    ("stages 1-2 (descriptions)", 1.0, 0.0),
    ("stage 3 (descriptions + verdict)", 1.0, 1.0),
];

/// Times every stage, packed and padded (interleaved step by step, so that the machine's drift
/// falls on both), on the first `warmup + steps` batches of `examples` (one task).
pub fn bench_train(
    student: &mut Student,
    examples: &[Example],
    cfg: &TrainBenchConfig,
) -> Result<Vec<TrainBenchRow>> {
    if cfg.batch == 0 || cfg.steps == 0 {
        return Err(ModelError::Invalid(
            "batch and steps must be at least 1".into(),
        ));
    }
    let need = cfg.batch * (cfg.warmup + cfg.steps);
    let task = examples
        .first()
        .map(|e| e.task.clone())
        .ok_or_else(|| ModelError::Invalid("no examples to train on".into()))?;
    let same_task: Vec<&Example> = examples.iter().filter(|e| e.task == task).collect();
    if same_task.len() < need {
        return Err(ModelError::Invalid(format!(
            "{} examples of {task}, the bench needs {need} ({} steps of {})",
            same_task.len(),
            cfg.warmup + cfg.steps,
            cfg.batch
        )));
    }
    let owned: Vec<Example> = same_task[..need].iter().map(|e| (*e).clone()).collect();
    let encoded = student.encode_all(&owned)?;
    student.set_training(true);
    let mut vars = student.projector_vars();
    vars.extend(student.backbone_vars());
    vars.extend(student.head_vars());
    let mut opt = AdamW::new(
        vars,
        ParamsAdamW {
            lr: 1e-5,
            ..ParamsAdamW::default()
        },
    )?;
    let mut rows = Vec::new();
    for (stage, desc_w, verdict_w) in STAGES {
        // [packed, padded]: (forward, backward, optimizer, tokens, positions) summed over the
        // timed steps.
        let mut sums = [[0f64; 5]; 2];
        for (i, batch) in encoded.chunks(cfg.batch).enumerate() {
            let refs: Vec<_> = batch.iter().collect();
            for (k, packed) in [true, false].into_iter().enumerate() {
                let t0 = Instant::now();
                let parts = student.loss_with(&refs, desc_w, verdict_w, packed)?;
                let t1 = Instant::now();
                let grads = parts.total.backward()?;
                let t2 = Instant::now();
                opt.step(&grads)?;
                let t3 = Instant::now();
                if i >= cfg.warmup {
                    let s = &mut sums[k];
                    s[0] += (t1 - t0).as_secs_f64();
                    s[1] += (t2 - t1).as_secs_f64();
                    s[2] += (t3 - t2).as_secs_f64();
                    s[3] += parts.tokens as f64;
                    s[4] += parts.positions as f64;
                }
            }
        }
        for (k, packed) in [true, false].into_iter().enumerate() {
            let n = cfg.steps as f64;
            let [f, b, o, tok, pos] = sums[k].map(|v| v / n);
            let step = f + b + o;
            rows.push(TrainBenchRow {
                stage,
                packed,
                batch: cfg.batch,
                steps: cfg.steps,
                forward_s: f,
                backward_s: b,
                optimizer_s: o,
                step_s: step,
                s_per_1000: step / cfg.batch as f64 * 1000.0,
                tokens_per_step: tok,
                positions_per_step: pos,
            });
        }
    }
    student.set_training(false);
    Ok(rows)
}

/// The rows as a markdown table.
pub fn markdown(rows: &[TrainBenchRow]) -> String {
    let mut s = String::from(
        "| stage | batch | forward s | backward s | optimiser s | step s | s / 1,000 examples | description tokens / step | positions / step |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        s += &format!(
            "| {}, {} | {} | {:.2} | {:.2} | {:.3} | {:.2} | {:.0} | {:.0} | {:.0} |\n",
            r.stage,
            if r.packed { "packed" } else { "padded" },
            r.batch,
            r.forward_s,
            r.backward_s,
            r.optimizer_s,
            r.step_s,
            r.s_per_1000,
            r.tokens_per_step,
            r.positions_per_step
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Normalizer, StudentConfig};

    #[test]
    fn every_stage_is_measured_packed_and_padded_on_the_same_batches() {
        use candle_core::{DType, Device};
        let ex: Vec<Example> = (0..6)
            .map(|i| Example {
                task: "soccer-v3".into(),
                latent: (0..6).map(|j| ((i * 7 + j) as f32 * 0.37).sin()).collect(),
                chunk: (0..8).map(|j| ((i * 3 + j) as f32 * 0.91).cos()).collect(),
                description: ["arm goes left", "ball rolls on to the goal"][i % 2].into(),
                positive: i % 3 == 0,
                episode_id: i as u64,
                decision_index: 0,
            })
            .collect();
        let bb = dillo_lm::hf::random_backbone(
            &dillo_lm::GemmaConfig::tiny(),
            3,
            DType::F32,
            &Device::Cpu,
        )
        .unwrap();
        let vocab = Student::description_vocab(&bb, ex.iter().map(|e| e.description.clone()));
        let cfg = StudentConfig {
            lora_r: 2,
            lora_dropout: 0.0,
            ..StudentConfig::default()
        };
        let mut s = Student::new(bb, cfg, Normalizer::fit(&ex).unwrap(), vocab).unwrap();
        let bench = TrainBenchConfig {
            batch: 2,
            steps: 2,
            warmup: 1,
        };
        let rows = bench_train(&mut s, &ex, &bench).unwrap();
        assert_eq!(rows.len(), 4);
        for pair in rows.chunks(2) {
            assert!(pair[0].packed && !pair[1].packed);
            assert_eq!(pair[0].stage, pair[1].stage);
            assert_eq!(pair[0].tokens_per_step, pair[1].tokens_per_step);
            // the packed batch holds its prompt once, the padded one once per row
            assert!(pair[0].positions_per_step < pair[1].positions_per_step);
            for r in pair {
                assert!(r.step_s > 0.0 && r.s_per_1000 > 0.0);
                assert!((r.step_s - (r.forward_s + r.backward_s + r.optimizer_s)).abs() < 1e-9);
            }
        }
        assert!(markdown(&rows).contains("stage 3 (descriptions + verdict), padded"));
        // Too few examples for the steps asked is refused, naming what it needs.
        let e = bench_train(&mut s, &ex, &TrainBenchConfig { steps: 9, ..bench })
            .unwrap_err()
            .to_string();
        assert!(e.contains("needs 20"), "{e}");
    }
}
