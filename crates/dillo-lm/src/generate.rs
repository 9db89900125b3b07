//! Batched decoding of N sequences after a shared prompt: greedy or sampling (temperature, top-k, top-p),
//! repetition penalty, no-repeat-n-gram, stop tokens and an optional restricted output vocabulary.

use std::collections::{HashMap, HashSet};

use candle_core::{DType, Tensor};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::cache::PromptCache;
use crate::error::{LmError, Result};
use crate::model::{Backbone, VocabSubset};

/// Decoding options. Defaults: 128 new tokens, greedy, no penalty, no n-gram ban, EOS and
/// `<end_of_turn>` stop, seed 0. (DILLO's setting: repetition_penalty 1.15, no_repeat_ngram_size 4.)
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GenerationConfig {
    /// Maximum number of generated tokens per sequence (default 128).
    pub max_new_tokens: usize,
    /// Sampling temperature; 0 means greedy (default 0).
    pub temperature: f64,
    /// Keep only the k most likely tokens when sampling; 0 = off (default 0).
    pub top_k: usize,
    /// Nucleus sampling mass; 1 = off (default 1).
    pub top_p: f64,
    /// HF-style repetition penalty over the history (prompt ids given + generated); 1 = off (default 1).
    pub repetition_penalty: f64,
    /// Forbid repeating any n-gram of this size in the history; 0 = off (default 0).
    pub no_repeat_ngram_size: usize,
    /// Extra stop token ids (the tokenizer's EOS and `<end_of_turn>` always stop).
    pub stop_tokens: Vec<u32>,
    /// RNG seed for sampling (default 0).
    pub seed: u64,
}

impl Default for GenerationConfig {
    fn default() -> Self {
        GenerationConfig {
            max_new_tokens: 128,
            temperature: 0.0,
            top_k: 0,
            top_p: 1.0,
            repetition_penalty: 1.0,
            no_repeat_ngram_size: 0,
            stop_tokens: Vec::new(),
            seed: 0,
        }
    }
}

/// Result of a batched generation.
#[derive(Debug, Clone, PartialEq)]
pub struct GenerationOutput {
    /// Generated ids per sequence (the stop token excluded).
    pub tokens: Vec<Vec<u32>>,
    /// Whether each sequence ended on a stop token (false: length limit).
    pub stopped: Vec<bool>,
}

/// Decodes `n` sequences after `prompt`. `start`: (n, t, H) embeddings of each sequence's first positions
/// after the prompt (t >= 1; e.g. the candidates' soft tokens, or the last prompt token). `histories[i]`: ids
/// the penalties see before generation (may be empty). With `subset`, tokens are drawn from it only.
pub fn generate(
    bb: &Backbone,
    prompt: &PromptCache,
    start: &Tensor,
    histories: &[Vec<u32>],
    subset: Option<&VocabSubset>,
    cfg: &GenerationConfig,
) -> Result<GenerationOutput> {
    let (n, t, _) = start.dims3()?;
    if t == 0 {
        return Err(LmError::Invalid(
            "generation needs at least one start position".into(),
        ));
    }
    let mut stops: HashSet<u32> = cfg.stop_tokens.iter().copied().collect();
    stops.insert(bb.tokenizer().eos_id());
    if let Some(e) = bb.tokenizer().token_id("<end_of_turn>") {
        stops.insert(e);
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(cfg.seed);
    let mut hist: Vec<Vec<u32>> = (0..n)
        .map(|i| histories.get(i).cloned().unwrap_or_default())
        .collect();
    let mut out = vec![Vec::new(); n];
    let mut stopped = vec![false; n];
    let mut active: Vec<usize> = (0..n).collect();
    if cfg.max_new_tokens == 0 {
        return Ok(GenerationOutput {
            tokens: out,
            stopped,
        });
    }
    let pos_of: Option<HashMap<u32, usize>> =
        subset.map(|s| s.ids.iter().enumerate().map(|(p, &id)| (id, p)).collect());
    let (h, mut cache) = bb.forward_after_prompt(prompt, start)?;
    let mut last = h.narrow(1, t - 1, 1)?.squeeze(1)?;
    for _step in 0..cfg.max_new_tokens {
        let logits = bb
            .logits(&last, subset)?
            .to_dtype(DType::F32)?
            .to_vec2::<f32>()?;
        let mut next = Vec::with_capacity(active.len());
        let mut keep = Vec::new();
        for (row, &i) in active.iter().enumerate() {
            let mut l = logits[row].clone();
            process_logits(&mut l, &hist[i], cfg, pos_of.as_ref());
            let p = choose(&l, cfg, &mut rng);
            let id = match subset {
                Some(s) => s.ids[p],
                None => p as u32,
            };
            if stops.contains(&id) {
                stopped[i] = true;
            } else {
                out[i].push(id);
                hist[i].push(id);
                next.push(id);
                keep.push(row as u32);
            }
        }
        if keep.is_empty() || out[active[keep[0] as usize]].len() >= cfg.max_new_tokens {
            break;
        }
        if keep.len() != active.len() {
            cache = cache.select(&keep)?;
            active = keep.iter().map(|&r| active[r as usize]).collect();
        }
        let ids = Tensor::from_vec(next, (active.len(), 1), bb.device())?;
        let x = bb.embed_tokens(&ids)?;
        let h = bb.forward_inference(&x, Some(&mut cache))?;
        last = h.squeeze(1)?;
    }
    Ok(GenerationOutput {
        tokens: out,
        stopped,
    })
}

/// Applies repetition penalty and the n-gram ban to one row of logits (indices are subset positions when
/// `pos_of` is given).
pub fn process_logits(
    l: &mut [f32],
    history: &[u32],
    cfg: &GenerationConfig,
    pos_of: Option<&HashMap<u32, usize>>,
) {
    let len = l.len();
    let idx = |id: u32| -> Option<usize> {
        match pos_of {
            Some(m) => m.get(&id).copied(),
            None => Some(id as usize).filter(|&p| p < len),
        }
    };
    if cfg.repetition_penalty != 1.0 {
        let seen: HashSet<u32> = history.iter().copied().collect();
        let p = cfg.repetition_penalty as f32;
        for id in seen {
            if let Some(k) = idx(id) {
                l[k] = if l[k] > 0.0 { l[k] / p } else { l[k] * p };
            }
        }
    }
    let n = cfg.no_repeat_ngram_size;
    if n > 0 && history.len() >= n {
        let tail = &history[history.len() - (n - 1)..];
        for w in history.windows(n) {
            if &w[..n - 1] == tail {
                if let Some(k) = idx(w[n - 1]) {
                    l[k] = f32::NEG_INFINITY;
                }
            }
        }
    }
}

fn choose(l: &[f32], cfg: &GenerationConfig, rng: &mut rand::rngs::StdRng) -> usize {
    let argmax = || {
        let mut best = 0;
        for (k, &v) in l.iter().enumerate() {
            if v > l[best] {
                best = k;
            }
        }
        best
    };
    if cfg.temperature <= 0.0 {
        return argmax();
    }
    let mut idx: Vec<usize> = (0..l.len()).filter(|&k| l[k].is_finite()).collect();
    if idx.is_empty() {
        return argmax();
    }
    idx.sort_by(|&a, &b| l[b].total_cmp(&l[a]));
    if cfg.top_k > 0 {
        idx.truncate(cfg.top_k);
    }
    let mx = l[idx[0]] as f64;
    let mut p: Vec<f64> = idx
        .iter()
        .map(|&k| ((l[k] as f64 - mx) / cfg.temperature).exp())
        .collect();
    let s: f64 = p.iter().sum();
    p.iter_mut().for_each(|x| *x /= s);
    if cfg.top_p < 1.0 {
        let mut acc = 0.0;
        let mut cut = p.len();
        for (k, x) in p.iter().enumerate() {
            acc += x;
            if acc >= cfg.top_p {
                cut = k + 1;
                break;
            }
        }
        p.truncate(cut);
        idx.truncate(cut);
        let s: f64 = p.iter().sum();
        p.iter_mut().for_each(|x| *x /= s);
    }
    let mut r: f64 = rng.gen();
    for (k, x) in p.iter().enumerate() {
        if r < *x {
            return idx[k];
        }
        r -= x;
    }
    idx[idx.len() - 1]
}

/// Generates from a token-id prompt (BOS included by the caller) for `n` sequences: the prompt minus its last
/// token is cached once, the last token starts each sequence. Returns the generated ids.
pub fn generate_from_ids(
    bb: &Backbone,
    prompt_ids: &[u32],
    n: usize,
    subset: Option<&VocabSubset>,
    cfg: &GenerationConfig,
) -> Result<GenerationOutput> {
    if prompt_ids.is_empty() {
        return Err(LmError::Invalid("empty prompt".into()));
    }
    let (head, last) = prompt_ids.split_at(prompt_ids.len() - 1);
    let prompt = if head.is_empty() {
        PromptCache::new(crate::cache::KvCache::new())
    } else {
        bb.prompt_cache(&bb.embed_ids(head)?)?.0
    };
    let start = bb.embed_ids(last)?.repeat((n, 1, 1))?;
    let hist = vec![prompt_ids.to_vec(); n];
    generate(bb, &prompt, &start, &hist, subset, cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn repetition_penalty_and_ngram_ban() {
        let cfg = GenerationConfig {
            repetition_penalty: 2.0,
            no_repeat_ngram_size: 2,
            ..Default::default()
        };
        let mut l = vec![1.0f32, -1.0, 4.0, 0.5];
        // history 2,1,2 : bigram (2,1) seen, last token 2 -> token 1 banned
        process_logits(&mut l, &[2, 1, 2], &cfg, None);
        assert_eq!(l[0], 1.0);
        assert_eq!(l[1], f32::NEG_INFINITY);
        assert_eq!(l[2], 2.0);
        assert_eq!(l[3], 0.5);
    }

    #[test]
    fn sampling_respects_top_k_and_greedy() {
        let l = vec![0.0f32, 5.0, 4.9, -3.0];
        let g = GenerationConfig::default();
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        assert_eq!(choose(&l, &g, &mut rng), 1);
        let s = GenerationConfig {
            temperature: 1.0,
            top_k: 2,
            ..Default::default()
        };
        let mut seen = HashSet::new();
        for _ in 0..200 {
            seen.insert(choose(&l, &s, &mut rng));
        }
        assert_eq!(seen, [1usize, 2].into_iter().collect());
    }
}
