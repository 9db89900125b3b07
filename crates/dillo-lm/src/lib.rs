//! `dillo-lm`: the Gemma-3 language-model backbone of DILLO, in candle.
//!
//! - [`load_backbone`] reads a GGUF file (the default Gemma-3-270M from the cache, dequantized to f32) or a
//!   Hugging Face directory into a [`Backbone`].
//! - [`Backbone::embed_tokens`] gives scaled text embeddings (b, t, H); soft-prompt rows are concatenated
//!   unscaled; [`Backbone::forward_embeds`] runs the decoder (with an optional [`KvCache`]) and returns
//!   hidden states (b, t, H); [`Backbone::logits`] maps them to the full or a restricted vocabulary.
//! - [`Backbone::prompt_cache`] computes a shared prompt once; [`PromptCache::expand`] reuses it for a batch.
//! - [`generate`] decodes N sequences in one batch (greedy or sampling, repetition penalty,
//!   no-repeat-n-gram, restricted vocabulary).
//! - LoRA: [`Backbone::attach_lora`], [`Backbone::lora_vars`], [`Backbone::save_lora`] (PEFT layout),
//!   [`Backbone::load_lora`], [`Backbone::merge_lora`].
//! - [`serve`]: an OpenAI-compatible chat-completions server.
//! - [`peer`]: dillo's LoRA step, decoding and prefill against the PyTorch + transformers + PEFT stack on
//!   the same configuration, alternating in one run (`dillo bench peer`).
pub mod bench;
pub mod cache;
pub mod chat;
pub mod config;
pub mod error;
pub mod generate;
pub mod gguf;
pub mod hf;
pub mod kernels;
pub mod load;
pub mod lora;
pub mod model;
pub mod ops;
pub mod peer;
pub mod peft;
pub mod serve;
pub mod tokenizer;

pub use cache::{KvCache, PromptCache};
pub use chat::{apply_chat_template, ChatMessage};
pub use config::GemmaConfig;
pub use error::{LmError, Result};
pub use generate::{generate, GenerationConfig};
pub use load::{default_model_path, load_backbone, load_default, set_threads, LoadOptions};
pub use lora::LoraConfig;
pub use model::{Backbone, ModelInfo, VocabSubset};
pub use tokenizer::Tokenizer;

/// The candle crates this crate is built on (use these to build tensors of the same version).
pub use candle_core;
pub use candle_nn;
