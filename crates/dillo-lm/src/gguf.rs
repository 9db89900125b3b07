//! GGUF loading (llama.cpp files): metadata -> [`GemmaConfig`], vocabulary -> [`Tokenizer`], tensors
//! dequantized to f32 and renamed to Hugging Face names.
//!
//! Name map (per layer N under `model.layers.N.`): `token_embd` -> `model.embed_tokens`, `output_norm` ->
//! `model.norm`, `attn_norm` -> `input_layernorm`, `attn_q/k/v/output` -> `self_attn.q_proj/k_proj/v_proj/o_proj`,
//! `attn_q_norm/attn_k_norm` -> `self_attn.q_norm/k_norm`, `post_attention_norm` -> `post_attention_layernorm`,
//! `ffn_norm` -> `pre_feedforward_layernorm`, `post_ffw_norm` -> `post_feedforward_layernorm`,
//! `ffn_gate/up/down` -> `mlp.gate_proj/up_proj/down_proj`. Gemma norm weights are stored as `1 + w`: 1 is
//! subtracted so the result matches a Hugging Face checkpoint.

use std::collections::HashMap;
use std::path::Path;

use candle_core::quantized::gguf_file::{self, Value};
use candle_core::{Device, Tensor};

use crate::config::GemmaConfig;
use crate::error::{LmError, Result};
use crate::tokenizer::{SpecialIds, TokenKind, Tokenizer};

/// Maps a GGUF tensor name to its Hugging Face name (None for unknown tensors).
pub fn gguf_to_hf_name(name: &str) -> Option<String> {
    let base = name.strip_suffix(".weight")?;
    let direct = match base {
        "token_embd" => Some("model.embed_tokens"),
        "output_norm" => Some("model.norm"),
        _ => None,
    };
    if let Some(d) = direct {
        return Some(format!("{d}.weight"));
    }
    let rest = base.strip_prefix("blk.")?;
    let (n, part) = rest.split_once('.')?;
    let n: usize = n.parse().ok()?;
    let hf = match part {
        "attn_norm" => "input_layernorm",
        "attn_q" => "self_attn.q_proj",
        "attn_k" => "self_attn.k_proj",
        "attn_v" => "self_attn.v_proj",
        "attn_output" => "self_attn.o_proj",
        "attn_q_norm" => "self_attn.q_norm",
        "attn_k_norm" => "self_attn.k_norm",
        "post_attention_norm" => "post_attention_layernorm",
        "ffn_norm" => "pre_feedforward_layernorm",
        "post_ffw_norm" => "post_feedforward_layernorm",
        "ffn_gate" => "mlp.gate_proj",
        "ffn_up" => "mlp.up_proj",
        "ffn_down" => "mlp.down_proj",
        _ => return None,
    };
    Some(format!("model.layers.{n}.{hf}.weight"))
}

/// The inverse of [`gguf_to_hf_name`].
pub fn hf_to_gguf_name(name: &str) -> Option<String> {
    let base = name.strip_suffix(".weight")?;
    match base {
        "model.embed_tokens" => return Some("token_embd.weight".into()),
        "model.norm" => return Some("output_norm.weight".into()),
        _ => {}
    }
    let rest = base.strip_prefix("model.layers.")?;
    let (n, part) = rest.split_once('.')?;
    let g = match part {
        "input_layernorm" => "attn_norm",
        "self_attn.q_proj" => "attn_q",
        "self_attn.k_proj" => "attn_k",
        "self_attn.v_proj" => "attn_v",
        "self_attn.o_proj" => "attn_output",
        "self_attn.q_norm" => "attn_q_norm",
        "self_attn.k_norm" => "attn_k_norm",
        "post_attention_layernorm" => "post_attention_norm",
        "pre_feedforward_layernorm" => "ffn_norm",
        "post_feedforward_layernorm" => "post_ffw_norm",
        "mlp.gate_proj" => "ffn_gate",
        "mlp.up_proj" => "ffn_up",
        "mlp.down_proj" => "ffn_down",
        _ => return None,
    };
    Some(format!("blk.{n}.{g}.weight"))
}

/// Whether a HF tensor name is a Gemma norm weight (stored as `1 + w` in GGUF).
pub fn is_norm(hf_name: &str) -> bool {
    hf_name.contains("norm")
}

/// Everything read from a GGUF file.
pub struct GgufModel {
    /// The configuration from the metadata.
    pub config: GemmaConfig,
    /// The tokenizer from the metadata.
    pub tokenizer: Tokenizer,
    /// Dequantized f32 tensors under Hugging Face names (norms as HF `w`).
    pub tensors: HashMap<String, Tensor>,
}

fn md<'a>(m: &'a HashMap<String, Value>, k: &str) -> Result<&'a Value> {
    m.get(k)
        .ok_or_else(|| LmError::Format(format!("GGUF metadata {k} missing")))
}

/// Reads a GGUF file: config, tokenizer and dequantized tensors.
pub fn read_gguf(path: &Path, device: &Device) -> Result<GgufModel> {
    let mut f = std::fs::File::open(path).map_err(|e| LmError::io(path, e))?;
    let content = gguf_file::Content::read(&mut f)?;
    let m = &content.metadata;
    let arch = md(m, "general.architecture")?.to_string()?.clone();
    if arch != "gemma3" {
        return Err(LmError::Format(format!(
            "unsupported GGUF architecture {arch} (only gemma3)"
        )));
    }
    let config = config_from_metadata(m)?;
    let tokenizer = tokenizer_from_metadata(m)?;
    let mut tensors = HashMap::new();
    for name in content.tensor_infos.keys() {
        let Some(hf) = gguf_to_hf_name(name) else {
            continue;
        };
        let q = content.tensor(&mut f, name, device)?;
        let mut t = q.dequantize(device)?;
        if is_norm(&hf) {
            t = (t - 1.0)?;
        }
        tensors.insert(hf, t);
    }
    Ok(GgufModel {
        config,
        tokenizer,
        tensors,
    })
}

fn config_from_metadata(m: &HashMap<String, Value>) -> Result<GemmaConfig> {
    let u = |k: &str| -> Result<usize> { Ok(md(m, &format!("gemma3.{k}"))?.to_u32()? as usize) };
    let fl = |k: &str| -> Option<f64> {
        m.get(&format!("gemma3.{k}"))
            .and_then(|v| v.to_f32().ok())
            .map(|x| x as f64)
    };
    let head_dim = u("attention.key_length").unwrap_or(256);
    let tokens = md(m, "tokenizer.ggml.tokens")?.to_vec()?.len();
    let mut c = GemmaConfig {
        vocab_size: tokens,
        hidden_size: u("embedding_length")?,
        intermediate_size: u("feed_forward_length")?,
        num_hidden_layers: u("block_count")?,
        num_attention_heads: u("attention.head_count")?,
        num_key_value_heads: u("attention.head_count_kv")?,
        head_dim,
        query_pre_attn_scalar: head_dim as f64,
        max_position_embeddings: u("context_length").unwrap_or(32_768),
        ..GemmaConfig::default()
    };
    if let Some(e) = fl("attention.layer_norm_rms_epsilon") {
        // stored as f32: 1e-6 reads back as 9.99999997e-7; round to the f32-representable decimal
        c.rms_norm_eps = (e as f32).to_string().parse().unwrap_or(e);
    }
    if let Some(r) = fl("rope.freq_base") {
        c.rope_theta = r;
    }
    if let Ok(w) = u("attention.sliding_window") {
        c.sliding_window = w;
    }
    // not written by llama.cpp for Gemma-3 (pattern 6 is implied there); written by `hf::write_gguf`
    if let Ok(p) = u("attention.sliding_window_pattern") {
        c.sliding_window_pattern = p;
    }
    if let Some(f) = fl("rope.scaling.factor") {
        if f != 1.0 {
            c.rope_scaling = Some(crate::config::RopeScaling {
                rope_type: "linear".into(),
                factor: f,
            });
        }
    }
    let tid = |k: &str, d: u32| {
        m.get(&format!("tokenizer.ggml.{k}"))
            .and_then(|v| v.to_u32().ok())
            .unwrap_or(d)
    };
    c.bos_token_id = tid("bos_token_id", 2);
    c.eos_token_id = tid("eos_token_id", 1);
    c.pad_token_id = tid("padding_token_id", 0);
    Ok(c)
}

/// Builds the tokenizer from `tokenizer.ggml.*` metadata (tokens, scores, token types).
pub fn tokenizer_from_metadata(m: &HashMap<String, Value>) -> Result<Tokenizer> {
    let tokens = md(m, "tokenizer.ggml.tokens")?.to_vec()?;
    let pieces = tokens
        .iter()
        .map(|v| v.to_string().cloned())
        .collect::<candle_core::Result<Vec<_>>>()?;
    let scores = match m.get("tokenizer.ggml.scores") {
        Some(v) => v
            .to_vec()?
            .iter()
            .map(|x| x.to_f32())
            .collect::<candle_core::Result<Vec<_>>>()?,
        None => vec![0.0; pieces.len()],
    };
    let kinds = match m.get("tokenizer.ggml.token_type") {
        Some(v) => v
            .to_vec()?
            .iter()
            .map(|x| match x {
                Value::I32(i) => TokenKind::from_gguf(*i),
                Value::U32(i) => TokenKind::from_gguf(*i as i32),
                _ => TokenKind::Normal,
            })
            .collect(),
        None => vec![TokenKind::Normal; pieces.len()],
    };
    let tid = |k: &str, d: u32| {
        m.get(&format!("tokenizer.ggml.{k}"))
            .and_then(|v| v.to_u32().ok())
            .unwrap_or(d)
    };
    let flag = |k: &str, d: bool| {
        m.get(&format!("tokenizer.ggml.{k}"))
            .and_then(|v| v.to_bool().ok())
            .unwrap_or(d)
    };
    Tokenizer::from_pieces(
        pieces,
        scores,
        kinds,
        SpecialIds {
            bos: tid("bos_token_id", 2),
            eos: tid("eos_token_id", 1),
            unk: tid("unknown_token_id", 3),
            pad: tid("padding_token_id", 0),
        },
        flag("add_bos_token", true),
        flag("add_space_prefix", false),
    )
}

/// Attaches exact int8 copies ([`crate::kernels::Int8Weight`]) of the projection weights of `bb`,
/// decoded from the GGUF file it was loaded from; a copy is kept only when it reproduces the f32
/// weight bit for bit. Returns (attached, skipped).
pub fn attach_packed_weights(bb: &mut crate::Backbone, path: &Path) -> Result<(usize, usize)> {
    let mut f = std::fs::File::open(path).map_err(|e| LmError::io(path, e))?;
    let content = gguf_file::Content::read(&mut f)?;
    let (mut attached, mut skipped) = (0, 0);
    let names: Vec<String> = content.tensor_infos.keys().cloned().collect();
    for name in names {
        let Some(hf) = gguf_to_hf_name(&name) else {
            continue;
        };
        let Some(rest) = hf.strip_prefix("model.layers.") else {
            continue;
        };
        let parts: Vec<&str> = rest.split('.').collect();
        let (Some(idx), Some(proj)) = (
            parts.first().and_then(|i| i.parse::<usize>().ok()),
            parts.len().checked_sub(2).map(|i| parts[i]),
        ) else {
            continue;
        };
        let Some(lin) = bb.layers.get_mut(idx).and_then(|l| l.linear_mut(proj)) else {
            continue;
        };
        let (n, k) = lin.weight.dims2()?;
        let q = content.tensor(&mut f, &name, &Device::Cpu)?;
        let packed = crate::kernels::Int8Weight::from_gguf(q.dtype(), &q.data()?, n, k);
        let w: Vec<f32> = lin.weight.flatten_all()?.to_vec1()?;
        match packed {
            Some(p) if p.reproduces(&w) => {
                lin.packed = Some(std::sync::Arc::new(p));
                attached += 1;
            }
            _ => skipped += 1,
        }
    }
    Ok((attached, skipped))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn name_map_roundtrip() {
        for g in [
            "token_embd.weight",
            "output_norm.weight",
            "blk.3.attn_q.weight",
            "blk.17.post_ffw_norm.weight",
            "blk.0.ffn_norm.weight",
            "blk.2.attn_k_norm.weight",
        ] {
            let h = gguf_to_hf_name(g).unwrap();
            assert_eq!(hf_to_gguf_name(&h).unwrap(), g);
        }
        assert_eq!(
            gguf_to_hf_name("blk.0.ffn_norm.weight").unwrap(),
            "model.layers.0.pre_feedforward_layernorm.weight"
        );
        assert!(gguf_to_hf_name("rope_freqs.weight").is_none());
    }
}
