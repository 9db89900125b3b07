//! Model configuration, mirroring the Hugging Face Gemma-3 text `config.json`.

use serde::{Deserialize, Serialize};

use crate::error::{LmError, Result};

/// RoPE scaling as stored in `config.json` (`{"rope_type": "linear", "factor": 8.0}` for Gemma-3-4B).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RopeScaling {
    /// Scaling type; only `"linear"` is supported (positions are divided by `factor`).
    #[serde(default = "default_rope_type", alias = "type")]
    pub rope_type: String,
    /// Linear scaling factor (default 1.0).
    #[serde(default = "one")]
    pub factor: f64,
}

fn default_rope_type() -> String {
    "linear".into()
}
fn one() -> f64 {
    1.0
}

/// Gemma-3 text-model configuration. Field names follow Hugging Face's `Gemma3TextConfig`; defaults are
/// those of Gemma-3-270M.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GemmaConfig {
    /// Vocabulary size (rows of the tied embedding). Default 262,144.
    #[serde(default = "d_vocab")]
    pub vocab_size: usize,
    /// Model width H. Default 640.
    #[serde(default = "d_hidden")]
    pub hidden_size: usize,
    /// MLP width. Default 2048.
    #[serde(default = "d_ffn")]
    pub intermediate_size: usize,
    /// Number of decoder layers. Default 18.
    #[serde(default = "d_layers")]
    pub num_hidden_layers: usize,
    /// Query heads. Default 4.
    #[serde(default = "d_heads")]
    pub num_attention_heads: usize,
    /// Key/value heads (grouped-query attention). Default 1.
    #[serde(default = "d_kv_heads")]
    pub num_key_value_heads: usize,
    /// Per-head width. Default 256.
    #[serde(default = "d_head_dim")]
    pub head_dim: usize,
    /// RMS-norm epsilon. Default 1e-6.
    #[serde(default = "d_eps")]
    pub rms_norm_eps: f64,
    /// RoPE base of the global (full-attention) layers. Default 1e6.
    #[serde(default = "d_rope")]
    pub rope_theta: f64,
    /// RoPE base of the sliding-window layers. Default 10,000 (not stored in GGUF files).
    #[serde(default = "d_rope_local")]
    pub rope_local_base_freq: f64,
    /// Optional RoPE scaling of the global layers (Gemma-3-4B: linear, factor 8).
    #[serde(default)]
    pub rope_scaling: Option<RopeScaling>,
    /// Window of the sliding-window layers, in tokens. Default 512.
    #[serde(default = "d_window")]
    pub sliding_window: usize,
    /// Every `sliding_window_pattern`-th layer is global (used when `layer_types` is absent). Default 6.
    #[serde(default = "d_pattern")]
    pub sliding_window_pattern: usize,
    /// Explicit per-layer types (`"sliding_attention"` / `"full_attention"`), overriding the pattern.
    #[serde(default)]
    pub layer_types: Option<Vec<String>>,
    /// Attention scores are multiplied by `query_pre_attn_scalar^-0.5`. Default 256.
    #[serde(default = "d_qpas")]
    pub query_pre_attn_scalar: f64,
    /// Longest supported context. Default 32,768.
    #[serde(default = "d_maxpos")]
    pub max_position_embeddings: usize,
    /// Optional soft-capping of attention logits (absent in Gemma-3).
    #[serde(default)]
    pub attn_logit_softcapping: Option<f64>,
    /// Optional soft-capping of the output logits (absent in Gemma-3).
    #[serde(default)]
    pub final_logit_softcapping: Option<f64>,
    /// MLP activation; only `gelu_pytorch_tanh` (the Gemma one) is supported.
    #[serde(default = "d_act")]
    pub hidden_activation: String,
    /// BOS token id. Default 2.
    #[serde(default = "d_bos")]
    pub bos_token_id: u32,
    /// EOS token id. Default 1.
    #[serde(default = "d_eos", deserialize_with = "de_eos")]
    pub eos_token_id: u32,
    /// Padding token id. Default 0.
    #[serde(default)]
    pub pad_token_id: u32,
}

fn d_vocab() -> usize {
    262_144
}
fn d_hidden() -> usize {
    640
}
fn d_ffn() -> usize {
    2048
}
fn d_layers() -> usize {
    18
}
fn d_heads() -> usize {
    4
}
fn d_kv_heads() -> usize {
    1
}
fn d_head_dim() -> usize {
    256
}
fn d_eps() -> f64 {
    1e-6
}
fn d_rope() -> f64 {
    1e6
}
fn d_rope_local() -> f64 {
    10_000.0
}
fn d_window() -> usize {
    512
}
fn d_pattern() -> usize {
    6
}
fn d_qpas() -> f64 {
    256.0
}
fn d_maxpos() -> usize {
    32_768
}
fn d_act() -> String {
    "gelu_pytorch_tanh".into()
}
fn d_bos() -> u32 {
    2
}
fn d_eos() -> u32 {
    1
}

/// `eos_token_id` may be an integer or a list (first entry used).
fn de_eos<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<u32, D::Error> {
    let v = serde_json::Value::deserialize(d)?;
    match v {
        serde_json::Value::Number(n) => Ok(n.as_u64().unwrap_or(1) as u32),
        serde_json::Value::Array(a) => Ok(a.first().and_then(|x| x.as_u64()).unwrap_or(1) as u32),
        _ => Ok(1),
    }
}

impl Default for GemmaConfig {
    fn default() -> Self {
        serde_json::from_str("{}").expect("defaults")
    }
}

impl GemmaConfig {
    /// Parses a `config.json`; a multimodal config (Gemma-3-4B) is read through its `text_config`.
    pub fn from_json_str(s: &str) -> Result<Self> {
        let v: serde_json::Value =
            serde_json::from_str(s).map_err(|e| LmError::Format(format!("config.json: {e}")))?;
        let text = v.get("text_config").cloned().unwrap_or(v);
        serde_json::from_value(text).map_err(|e| LmError::Format(format!("config.json: {e}")))
    }

    /// Reads a `config.json` file.
    pub fn from_json_file(path: &std::path::Path) -> Result<Self> {
        let s = std::fs::read_to_string(path).map_err(|e| LmError::io(path, e))?;
        Self::from_json_str(&s)
    }

    /// Whether layer `i` uses sliding-window (local) attention.
    pub fn is_sliding(&self, i: usize) -> bool {
        if let Some(t) = &self.layer_types {
            if let Some(s) = t.get(i) {
                return s == "sliding_attention";
            }
        }
        self.sliding_window_pattern == 0 || (i + 1) % self.sliding_window_pattern != 0
    }

    /// A tiny random-test configuration (vocab 300, H 16, 3 layers with pattern 3, window 4).
    pub fn tiny() -> Self {
        GemmaConfig {
            vocab_size: 300,
            hidden_size: 16,
            intermediate_size: 24,
            num_hidden_layers: 3,
            num_attention_heads: 2,
            num_key_value_heads: 1,
            head_dim: 8,
            rms_norm_eps: 1e-6,
            rope_theta: 1e6,
            rope_local_base_freq: 10_000.0,
            rope_scaling: None,
            sliding_window: 4,
            sliding_window_pattern: 3,
            layer_types: None,
            query_pre_attn_scalar: 8.0,
            max_position_embeddings: 512,
            attn_logit_softcapping: None,
            final_logit_softcapping: None,
            hidden_activation: d_act(),
            bos_token_id: 2,
            eos_token_id: 1,
            pad_token_id: 0,
        }
    }

    /// Checks internal consistency.
    pub fn validate(&self) -> Result<()> {
        if self.num_key_value_heads == 0 || self.num_attention_heads % self.num_key_value_heads != 0
        {
            return Err(LmError::Format(format!(
                "num_attention_heads {} is not a multiple of num_key_value_heads {}",
                self.num_attention_heads, self.num_key_value_heads
            )));
        }
        if self.head_dim % 2 != 0 {
            return Err(LmError::Format("head_dim must be even".into()));
        }
        if !self.hidden_activation.starts_with("gelu") {
            return Err(LmError::Format(format!(
                "unsupported activation {}",
                self.hidden_activation
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_gemma3_270m() {
        let c = GemmaConfig::default();
        assert_eq!(c.hidden_size, 640);
        assert_eq!(c.num_hidden_layers, 18);
        assert!(c.is_sliding(0));
        assert!(!c.is_sliding(5));
        assert!(c.is_sliding(6));
        assert!(!c.is_sliding(11));
    }

    #[test]
    fn multimodal_config_reads_text_config() {
        let s = r#"{"architectures":["Gemma3ForConditionalGeneration"],"text_config":{"hidden_size":2560,
            "num_hidden_layers":34,"eos_token_id":[1,106],"rope_scaling":{"rope_type":"linear","factor":8.0},
            "layer_types":["sliding_attention","full_attention"]}}"#;
        let c = GemmaConfig::from_json_str(s).unwrap();
        assert_eq!(c.hidden_size, 2560);
        assert_eq!(c.eos_token_id, 1);
        assert_eq!(c.rope_scaling.as_ref().unwrap().factor, 8.0);
        assert!(c.is_sliding(0));
        assert!(!c.is_sliding(1));
    }
}
