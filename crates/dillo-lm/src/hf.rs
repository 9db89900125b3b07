//! Hugging Face checkpoints: `config.json` + `model.safetensors` (or a sharded
//! `model.safetensors.index.json`) + `tokenizer.json`. Gemma-3-4B's multimodal checkpoints keep the language
//! model under `language_model.model.*` (older layout) or `model.language_model.*` (newer); both are mapped
//! to `model.*`, and vision tensors are ignored.
//!
//! Writers for the same layout (used by tests with tiny random models) and for GGUF are here too.

use std::collections::HashMap;
use std::path::Path;

use candle_core::quantized::{gguf_file, GgmlDType, QTensor};
use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};

use crate::config::GemmaConfig;
use crate::error::{LmError, Result};
use crate::gguf::{hf_to_gguf_name, is_norm};
use crate::tokenizer::{TokenKind, Tokenizer};

/// Maps a checkpoint tensor name to the text-model name used here (`model.…`), or None to skip it.
pub fn normalize_hf_name(name: &str) -> Option<String> {
    for (from, to) in [
        ("language_model.model.", "model."),
        ("model.language_model.", "model."),
        ("language_model.", "model."),
    ] {
        if let Some(rest) = name.strip_prefix(from) {
            return Some(format!("{to}{rest}"));
        }
    }
    if name.starts_with("model.") {
        Some(name.to_string())
    } else {
        None
    }
}

/// Reads config, tokenizer and tensors (HF names) of a checkpoint directory.
pub fn read_hf_dir(
    dir: &Path,
    device: &Device,
) -> Result<(GemmaConfig, Tokenizer, HashMap<String, Tensor>)> {
    let config = GemmaConfig::from_json_file(&dir.join("config.json"))?;
    let tokenizer = Tokenizer::from_tokenizer_json(&dir.join("tokenizer.json"))?;
    let mut files = Vec::new();
    let index = dir.join("model.safetensors.index.json");
    if index.exists() {
        let s = std::fs::read_to_string(&index).map_err(|e| LmError::io(&index, e))?;
        let v: serde_json::Value =
            serde_json::from_str(&s).map_err(|e| LmError::json(&index, e))?;
        let map = v
            .get("weight_map")
            .and_then(|m| m.as_object())
            .ok_or_else(|| LmError::Format("index without weight_map".into()))?;
        let mut names: Vec<String> = map
            .values()
            .filter_map(|x| x.as_str().map(|s| s.to_string()))
            .collect();
        names.sort();
        names.dedup();
        files.extend(names.into_iter().map(|n| dir.join(n)));
    } else {
        files.push(dir.join("model.safetensors"));
    }
    let mut tensors = HashMap::new();
    for f in files {
        if !f.exists() {
            return Err(LmError::ModelNotFound(f.display().to_string()));
        }
        for (name, t) in candle_core::safetensors::load(&f, device)? {
            if let Some(n) = normalize_hf_name(&name) {
                tensors.insert(n, t);
            }
        }
    }
    Ok((config, tokenizer, tensors))
}

/// Random weights in HF naming for a configuration (normal, std 0.02 for matrices, ±0.1 for norms), in
/// `dtype`. Deterministic for a seed.
pub fn random_weights(
    cfg: &GemmaConfig,
    seed: u64,
    dtype: DType,
    device: &Device,
) -> Result<HashMap<String, Tensor>> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut out = HashMap::new();
    let mut mat = |name: String,
                   shape: (usize, usize),
                   std: f64,
                   rng: &mut rand::rngs::StdRng|
     -> Result<()> {
        let v: Vec<f64> = (0..shape.0 * shape.1)
            .map(|_| rng.gen_range(-1.0..1.0) * std * 1.732)
            .collect();
        out.insert(name, Tensor::from_vec(v, shape, device)?.to_dtype(dtype)?);
        Ok(())
    };
    let (h, hd, nh, nkv, f) = (
        cfg.hidden_size,
        cfg.head_dim,
        cfg.num_attention_heads,
        cfg.num_key_value_heads,
        cfg.intermediate_size,
    );
    let mut norms = Vec::new();
    mat(
        "model.embed_tokens.weight".into(),
        (cfg.vocab_size, h),
        0.5,
        &mut rng,
    )?;
    norms.push(("model.norm.weight".to_string(), h));
    for i in 0..cfg.num_hidden_layers {
        let p = format!("model.layers.{i}.");
        let s = 1.0 / (h as f64).sqrt();
        mat(
            format!("{p}self_attn.q_proj.weight"),
            (nh * hd, h),
            s,
            &mut rng,
        )?;
        mat(
            format!("{p}self_attn.k_proj.weight"),
            (nkv * hd, h),
            s,
            &mut rng,
        )?;
        mat(
            format!("{p}self_attn.v_proj.weight"),
            (nkv * hd, h),
            s,
            &mut rng,
        )?;
        mat(
            format!("{p}self_attn.o_proj.weight"),
            (h, nh * hd),
            1.0 / ((nh * hd) as f64).sqrt(),
            &mut rng,
        )?;
        mat(format!("{p}mlp.gate_proj.weight"), (f, h), s, &mut rng)?;
        mat(format!("{p}mlp.up_proj.weight"), (f, h), s, &mut rng)?;
        mat(
            format!("{p}mlp.down_proj.weight"),
            (h, f),
            1.0 / (f as f64).sqrt(),
            &mut rng,
        )?;
        for n in [
            "input_layernorm",
            "post_attention_layernorm",
            "pre_feedforward_layernorm",
            "post_feedforward_layernorm",
        ] {
            norms.push((format!("{p}{n}.weight"), h));
        }
        norms.push((format!("{p}self_attn.q_norm.weight"), hd));
        norms.push((format!("{p}self_attn.k_norm.weight"), hd));
    }
    for (name, n) in norms {
        let v: Vec<f64> = (0..n).map(|_| rng.gen_range(-0.1..0.1)).collect();
        out.insert(name, Tensor::from_vec(v, n, device)?.to_dtype(dtype)?);
    }
    Ok(out)
}

/// A small byte-level Gemma-like tokenizer for random test models: `<pad> <eos> <bos> <unk>
/// <start_of_turn> <end_of_turn> "\n"`, the 256 byte pieces, then `vocab - 263` normal pieces made of
/// printable ASCII letters and U+2581-prefixed letters (so `vocab` must be at least 263).
pub fn test_tokenizer(vocab: usize) -> Result<Tokenizer> {
    let mut pieces: Vec<String> = [
        "<pad>",
        "<eos>",
        "<bos>",
        "<unk>",
        "<start_of_turn>",
        "<end_of_turn>",
        "\n",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let mut kinds = vec![
        TokenKind::Control,
        TokenKind::Control,
        TokenKind::Control,
        TokenKind::Unknown,
        TokenKind::Control,
        TokenKind::Control,
        TokenKind::UserDefined,
    ];
    for b in 0..=255u8 {
        pieces.push(format!("<0x{b:02X}>"));
        kinds.push(TokenKind::Byte);
    }
    if vocab < pieces.len() {
        return Err(LmError::Invalid(format!(
            "test tokenizer needs a vocabulary of at least {}",
            pieces.len()
        )));
    }
    let mut scores = vec![0.0f32; pieces.len()];
    let letters: Vec<char> = "▁etaoinshrdlucmfwypvbgkjqxz".chars().collect();
    let mut cand: Vec<String> = letters.iter().map(|c| c.to_string()).collect();
    for a in &letters {
        for b in &letters[1..] {
            cand.push(format!("{a}{b}"));
        }
    }
    let mut k = 0;
    while pieces.len() < vocab {
        let p = cand.get(k).cloned().unwrap_or_else(|| format!("▁w{k}"));
        k += 1;
        if pieces.contains(&p) {
            continue;
        }
        pieces.push(p);
        kinds.push(TokenKind::Normal);
        scores.push(-(k as f32));
    }
    Tokenizer::from_pieces(
        pieces,
        scores,
        kinds,
        crate::tokenizer::SpecialIds {
            bos: 2,
            eos: 1,
            unk: 3,
            pad: 0,
        },
        true,
        false,
    )
}

/// Writes an HF checkpoint directory (config.json, model.safetensors, tokenizer.json).
pub fn write_hf_dir(
    dir: &Path,
    cfg: &GemmaConfig,
    tokenizer: &Tokenizer,
    tensors: &HashMap<String, Tensor>,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| LmError::io(dir, e))?;
    let mut c = serde_json::to_value(cfg).map_err(|e| LmError::json(dir, e))?;
    c["architectures"] = serde_json::json!(["Gemma3ForCausalLM"]);
    c["model_type"] = serde_json::json!("gemma3_text");
    let p = dir.join("config.json");
    std::fs::write(&p, serde_json::to_string_pretty(&c).unwrap())
        .map_err(|e| LmError::io(&p, e))?;
    let p = dir.join("tokenizer.json");
    std::fs::write(&p, tokenizer.to_tokenizer_json().to_string())
        .map_err(|e| LmError::io(&p, e))?;
    candle_core::safetensors::save(tensors, dir.join("model.safetensors"))?;
    Ok(())
}

/// Writes a llama.cpp-style GGUF (`gemma3` architecture) from HF-named tensors: matrices quantized to
/// `matrix_dtype` (e.g. Q8_0 or F32), norms stored as `1 + w` in F32, tokenizer in the metadata.
pub fn write_gguf(
    path: &Path,
    cfg: &GemmaConfig,
    tokenizer: &Tokenizer,
    tensors: &HashMap<String, Tensor>,
    matrix_dtype: GgmlDType,
) -> Result<()> {
    use gguf_file::Value as V;
    let n = tokenizer.vocab_size();
    let mut pieces = Vec::with_capacity(n);
    let mut types = Vec::with_capacity(n);
    let mut scores = Vec::with_capacity(n);
    let merges = tokenizer.merge_list();
    // scores: the rank order of the merges is reproduced by decreasing scores per merged piece
    let mut score_of: HashMap<u32, f32> = HashMap::new();
    for (rank, (a, b)) in merges.iter().enumerate() {
        let merged = format!(
            "{}{}",
            tokenizer.piece(*a).unwrap_or(""),
            tokenizer.piece(*b).unwrap_or("")
        );
        if let Some(id) = tokenizer.token_id(&merged) {
            score_of.entry(id).or_insert(-(rank as f32));
        }
    }
    for i in 0..n as u32 {
        pieces.push(V::String(tokenizer.piece(i).unwrap_or("").to_string()));
        let k = tokenizer.kind(i).unwrap_or(TokenKind::Normal);
        types.push(V::I32(match k {
            TokenKind::Normal => 1,
            TokenKind::Unknown => 2,
            TokenKind::Control => 3,
            TokenKind::UserDefined => 4,
            TokenKind::Unused => 5,
            TokenKind::Byte => 6,
        }));
        scores.push(V::F32(score_of.get(&i).copied().unwrap_or(
            if k == TokenKind::Normal {
                -1e6
            } else {
                -1000.0
            },
        )));
    }
    let md: Vec<(&str, V)> = vec![
        ("general.architecture", V::String("gemma3".into())),
        (
            "gemma3.context_length",
            V::U32(cfg.max_position_embeddings as u32),
        ),
        ("gemma3.embedding_length", V::U32(cfg.hidden_size as u32)),
        ("gemma3.block_count", V::U32(cfg.num_hidden_layers as u32)),
        (
            "gemma3.feed_forward_length",
            V::U32(cfg.intermediate_size as u32),
        ),
        (
            "gemma3.attention.head_count",
            V::U32(cfg.num_attention_heads as u32),
        ),
        (
            "gemma3.attention.head_count_kv",
            V::U32(cfg.num_key_value_heads as u32),
        ),
        ("gemma3.attention.key_length", V::U32(cfg.head_dim as u32)),
        ("gemma3.attention.value_length", V::U32(cfg.head_dim as u32)),
        (
            "gemma3.attention.layer_norm_rms_epsilon",
            V::F32(cfg.rms_norm_eps as f32),
        ),
        ("gemma3.rope.freq_base", V::F32(cfg.rope_theta as f32)),
        (
            "gemma3.attention.sliding_window",
            V::U32(cfg.sliding_window as u32),
        ),
        (
            "gemma3.attention.sliding_window_pattern",
            V::U32(cfg.sliding_window_pattern as u32),
        ),
        ("tokenizer.ggml.model", V::String("llama".into())),
        ("tokenizer.ggml.tokens", V::Array(pieces)),
        ("tokenizer.ggml.scores", V::Array(scores)),
        ("tokenizer.ggml.token_type", V::Array(types)),
        ("tokenizer.ggml.bos_token_id", V::U32(tokenizer.bos_id())),
        ("tokenizer.ggml.eos_token_id", V::U32(tokenizer.eos_id())),
        (
            "tokenizer.ggml.unknown_token_id",
            V::U32(tokenizer.unk_id()),
        ),
        (
            "tokenizer.ggml.padding_token_id",
            V::U32(tokenizer.pad_id()),
        ),
        (
            "tokenizer.ggml.add_bos_token",
            V::Bool(tokenizer.adds_bos()),
        ),
        ("tokenizer.ggml.add_space_prefix", V::Bool(false)),
    ];
    let mut qs: Vec<(String, QTensor)> = Vec::new();
    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    for name in names {
        let Some(g) = hf_to_gguf_name(name) else {
            continue;
        };
        let t = tensors[name].to_dtype(DType::F32)?;
        let q = if is_norm(name) {
            QTensor::quantize(&(t + 1.0)?, GgmlDType::F32)?
        } else {
            QTensor::quantize(&t, matrix_dtype)?
        };
        qs.push((g, q));
    }
    let mut f = std::fs::File::create(path).map_err(|e| LmError::io(path, e))?;
    let md_refs: Vec<(&str, &V)> = md.iter().map(|(k, v)| (*k, v)).collect();
    let t_refs: Vec<(&str, &QTensor)> = qs.iter().map(|(k, v)| (k.as_str(), v)).collect();
    gguf_file::write(&mut f, &md_refs, &t_refs)?;
    Ok(())
}

/// A random backbone for tests: [`random_weights`] with [`test_tokenizer`] (the config's vocabulary must be
/// at least 263).
pub fn random_backbone(
    cfg: &GemmaConfig,
    seed: u64,
    dtype: DType,
    device: &Device,
) -> Result<crate::model::Backbone> {
    let w = random_weights(cfg, seed, dtype, device)?;
    let tok = test_tokenizer(cfg.vocab_size)?;
    crate::model::Backbone::from_tensors(cfg.clone(), tok, &w, device, dtype)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn multimodal_names_are_mapped() {
        assert_eq!(
            normalize_hf_name("language_model.model.layers.0.mlp.up_proj.weight").unwrap(),
            "model.layers.0.mlp.up_proj.weight"
        );
        assert_eq!(
            normalize_hf_name("model.language_model.embed_tokens.weight").unwrap(),
            "model.embed_tokens.weight"
        );
        assert!(normalize_hf_name("vision_tower.encoder.x.weight").is_none());
        assert!(normalize_hf_name("model.vision_tower.x.weight").is_some());
    }
}
