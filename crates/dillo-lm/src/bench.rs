//! Speed measurements of a backbone: prefill, batched decoding, a scoring pass of N candidates over a
//! cached prompt, and one LoRA training step. Used by `dillo lm bench`; figures are reported, never asserted.

use std::time::Instant;

use candle_core::Tensor;
use candle_nn::Optimizer;

use crate::cache::KvCache;
use crate::error::Result;
use crate::lora::LoraConfig;
use crate::model::Backbone;

/// Bench settings (defaults: 80-token prefill, 16 decode steps, batches 1 and 5, 5 candidates x 2 soft
/// positions over the prompt with a 2-token vocabulary, LoRA r 16 on all projections, training batch 8 x 96
/// with a 2048-token output vocabulary; `train_vocab` 0 = full vocabulary).
#[derive(Debug, Clone)]
pub struct BenchConfig {
    /// Prompt length of the prefill measurement.
    pub prefill_tokens: usize,
    /// Timed decode steps per batch size.
    pub decode_steps: usize,
    /// Batch sizes of the decode measurement.
    pub decode_batches: Vec<usize>,
    /// Candidates in the scoring pass.
    pub candidates: usize,
    /// New (soft) positions per candidate in the scoring pass.
    pub candidate_positions: usize,
    /// Training batch size (0 skips the training step).
    pub train_batch: usize,
    /// Training sequence length.
    pub train_len: usize,
    /// Output vocabulary of the training loss (0 = full).
    pub train_vocab: usize,
    /// LoRA settings of the training step.
    pub lora: LoraConfig,
}

impl Default for BenchConfig {
    fn default() -> Self {
        BenchConfig {
            prefill_tokens: 80,
            decode_steps: 16,
            decode_batches: vec![1, 5],
            candidates: 5,
            candidate_positions: 2,
            train_batch: 8,
            train_len: 96,
            train_vocab: 2048,
            lora: LoraConfig::default(),
        }
    }
}

/// One measured line: a label, a value and its unit.
#[derive(Debug, Clone)]
pub struct Measure {
    /// What was measured.
    pub label: String,
    /// The value.
    pub value: f64,
    /// The unit.
    pub unit: &'static str,
}

/// Peak resident set size of this process in bytes (Linux `VmHWM`), if available.
pub fn peak_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// `n` pseudo-random token ids in `lo..hi` (xorshift, deterministic in `seed`).
pub(crate) fn ids(n: usize, lo: u32, hi: u32, seed: u64) -> Vec<u32> {
    let mut x = seed.wrapping_add(0x9E3779B97F4A7C15);
    (0..n)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            lo + (x % (hi - lo) as u64) as u32
        })
        .collect()
}

/// A fixed pseudo-random training batch of `b` rows of `t` tokens in `lo..v`: the inputs and
/// their next-token targets (each row is `t + 1` tokens, shifted by one).
pub(crate) fn training_batch(b: usize, t: usize, lo: u32, v: u32) -> (Vec<u32>, Vec<u32>) {
    let seq = ids(b * (t + 1), lo, v, 7);
    let inp = (0..b)
        .flat_map(|i| seq[i * (t + 1)..i * (t + 1) + t].to_vec())
        .collect();
    let tgt = (0..b)
        .flat_map(|i| seq[i * (t + 1) + 1..(i + 1) * (t + 1)].to_vec())
        .collect();
    (inp, tgt)
}

/// Runs the measurements; `progress` is called with each result as it comes.
pub fn run_bench(
    bb: &Backbone,
    cfg: &BenchConfig,
    mut progress: impl FnMut(&Measure),
) -> Result<Vec<Measure>> {
    let mut out = Vec::new();
    let mut push = |m: Measure, out: &mut Vec<Measure>| {
        progress(&m);
        out.push(m);
    };
    let v = bb.config().vocab_size as u32;
    let lo = 300.min(v / 2);
    let dev = bb.device().clone();
    // prefill (a warm-up pass first)
    let prompt = ids(cfg.prefill_tokens.max(1), lo, v, 1);
    let x = bb.embed_ids(&prompt)?;
    let _ = bb.forward_embeds(&x, Some(&mut KvCache::new()))?;
    let t0 = Instant::now();
    let (pc, _) = bb.prompt_cache(&x)?;
    let dt = t0.elapsed().as_secs_f64();
    push(
        Measure {
            label: format!("prefill b1 x {} tokens", prompt.len()),
            value: prompt.len() as f64 / dt,
            unit: "tok/s",
        },
        &mut out,
    );
    // decode: one new token per step per sequence, full-vocabulary logits and argmax
    for &b in &cfg.decode_batches {
        let mut cache = pc.expand(b)?;
        let mut cur = Tensor::new(vec![prompt[prompt.len() - 1]; b], &dev)?.reshape((b, 1))?;
        let mut times = Vec::new();
        for step in 0..cfg.decode_steps + 1 {
            let t0 = Instant::now();
            let h = bb.forward_embeds(&bb.embed_tokens(&cur)?, Some(&mut cache))?;
            let next = bb.logits(&h, None)?.argmax(candle_core::D::Minus1)?;
            cur = next.to_dtype(candle_core::DType::U32)?.reshape((b, 1))?;
            let _ = cur.to_vec2::<u32>()?;
            if step > 0 {
                times.push(t0.elapsed().as_secs_f64());
            }
        }
        let ms = 1e3 * times.iter().sum::<f64>() / times.len().max(1) as f64;
        push(
            Measure {
                label: format!("decode b{b} (full vocab), per step"),
                value: ms,
                unit: "ms",
            },
            &mut out,
        );
        push(
            Measure {
                label: format!("decode b{b} aggregate"),
                value: 1e3 * b as f64 / ms,
                unit: "tok/s",
            },
            &mut out,
        );
    }
    // DILLO scoring pass: N candidates x k soft positions over the cached prompt, 2-token vocabulary
    if cfg.candidates > 0 && cfg.candidate_positions > 0 {
        let sub = bb.vocab_subset(&[lo, lo + 1])?;
        let soft = Tensor::randn(
            0f32,
            1.0,
            (cfg.candidates, cfg.candidate_positions, bb.hidden_size()),
            &dev,
        )?
        .to_dtype(bb.dtype())?;
        let mut times = Vec::new();
        for _ in 0..4 {
            let t0 = Instant::now();
            let (h, _) = bb.forward_after_prompt(&pc, &soft)?;
            let l = bb.logits(&h.narrow(1, cfg.candidate_positions - 1, 1)?, Some(&sub))?;
            let _ = l.flatten_all()?.to_vec1::<f32>();
            times.push(t0.elapsed().as_secs_f64());
        }
        times.sort_by(f64::total_cmp);
        push(
            Measure {
                label: format!(
                    "score {} candidates x {} soft positions over the {}-token prompt (median)",
                    cfg.candidates,
                    cfg.candidate_positions,
                    prompt.len()
                ),
                value: 1e3 * times[times.len() / 2],
                unit: "ms",
            },
            &mut out,
        );
    }
    // one LoRA training step
    if cfg.train_batch > 0 {
        let mut tb = bb.clone();
        tb.attach_lora(&cfg.lora)?;
        tb.set_training(true);
        let (b, t) = (cfg.train_batch, cfg.train_len);
        let (inp, tgt) = training_batch(b, t, lo, v);
        let (sub, tgt) = if cfg.train_vocab > 0 && (cfg.train_vocab as u32) < v {
            let mut allowed: Vec<u32> = tgt.clone();
            allowed.sort();
            allowed.dedup();
            let mut k = 0;
            while allowed.len() < cfg.train_vocab {
                if allowed.binary_search(&k).is_err() {
                    allowed.push(k);
                }
                k += 1;
            }
            let sub = tb.vocab_subset(&allowed)?;
            let pos: Vec<u32> = tgt
                .iter()
                .map(|&x| sub.position(x).unwrap_or(0) as u32)
                .collect();
            (Some(sub), pos)
        } else {
            (None, tgt)
        };
        let inp = Tensor::from_vec(inp, (b, t), &dev)?;
        let tgt = Tensor::from_vec(tgt, (b, t), &dev)?;
        let mask = Tensor::ones((b, t), tb.dtype(), &dev)?;
        let mut opt = candle_nn::AdamW::new(tb.lora_vars(), candle_nn::ParamsAdamW::default())?;
        let t0 = Instant::now();
        let x = tb.embed_tokens(&inp)?;
        let loss = tb.loss(&x, &tgt, &mask, sub.as_ref())?;
        let grads = loss.backward()?;
        opt.step(&grads)?;
        let dt = t0.elapsed().as_secs_f64();
        push(
            Measure {
                label: format!(
                    "LoRA r{} step, batch {b} x {t}, {} output vocab",
                    cfg.lora.r,
                    if sub.is_some() {
                        cfg.train_vocab.to_string()
                    } else {
                        "full".into()
                    }
                ),
                value: dt,
                unit: "s",
            },
            &mut out,
        );
    }
    if let Some(rss) = peak_rss_bytes() {
        push(
            Measure {
                label: "peak RSS".into(),
                value: rss as f64 / (1u64 << 30) as f64,
                unit: "GiB",
            },
            &mut out,
        );
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn bench_runs_on_a_tiny_model() {
        let bb = crate::hf::random_backbone(
            &crate::config::GemmaConfig::tiny(),
            1,
            candle_core::DType::F32,
            &Device::Cpu,
        )
        .unwrap();
        let cfg = BenchConfig {
            prefill_tokens: 8,
            decode_steps: 2,
            train_batch: 2,
            train_len: 6,
            train_vocab: 20,
            lora: LoraConfig {
                r: 2,
                ..Default::default()
            },
            ..Default::default()
        };
        let m = run_bench(&bb, &cfg, |_| {}).unwrap();
        let labels: Vec<&str> = m.iter().map(|x| x.label.as_str()).collect();
        assert!(labels.iter().any(|l| l.starts_with("prefill")));
        assert!(labels.iter().any(|l| l.starts_with("decode b5")));
        assert!(labels.iter().any(|l| l.starts_with("score 5 candidates")));
        assert!(labels.iter().any(|l| l.starts_with("LoRA r2 step")));
        assert!(m.iter().all(|x| x.value.is_finite() && x.value > 0.0));
    }
}
