//! The Gemma-3 decoder: embeddings, sliding-window and global attention layers, final norm, tied head.
//!
//! Shapes: `b` batch, `t` new positions, `s` cached + new positions, `H` hidden size, `V` vocabulary.
//! Text embeddings are multiplied by sqrt(H) inside [`Backbone::embed_tokens`]; raw (soft-prompt) embeddings
//! given to [`Backbone::forward_embeds`] are used as they are.

use std::collections::HashMap;
use std::sync::Arc;

use candle_core::quantized::{GgmlDType, QMatMul, QTensor};
use candle_core::{DType, Device, Tensor, Var, D};

use crate::cache::{KvCache, PromptCache};
use crate::config::GemmaConfig;
use crate::error::{LmError, Result};
use crate::lora::{quantized_linear, Linear, LoraConfig};
use crate::ops::{
    frozen_linear, fused_linear_cross_entropy, gelu_tanh, masked_cross_entropy, rms_norm, rope,
    rope_tables, softcap, softmax,
};
use crate::tokenizer::Tokenizer;

/// Additive mask value for disallowed attention positions.
const MASKED: f64 = -1e9;

#[derive(Debug, Clone)]
pub(crate) struct Attention {
    pub q: Linear,
    pub k: Linear,
    pub v: Linear,
    pub o: Linear,
    pub q_norm: Tensor,
    pub k_norm: Tensor,
}

#[derive(Debug, Clone)]
pub(crate) struct Mlp {
    pub gate: Linear,
    pub up: Linear,
    pub down: Linear,
}

#[derive(Debug, Clone)]
pub(crate) struct Layer {
    pub input_norm: Tensor,
    pub post_attn_norm: Tensor,
    pub pre_ffn_norm: Tensor,
    pub post_ffn_norm: Tensor,
    pub attn: Attention,
    pub mlp: Mlp,
    pub sliding: bool,
}

impl Layer {
    /// Mutable access to the projection called `name` (PEFT name, e.g. `q_proj`).
    pub(crate) fn linear_mut(&mut self, name: &str) -> Option<&mut Linear> {
        Some(match name {
            "q_proj" => &mut self.attn.q,
            "k_proj" => &mut self.attn.k,
            "v_proj" => &mut self.attn.v,
            "o_proj" => &mut self.attn.o,
            "gate_proj" => &mut self.mlp.gate,
            "up_proj" => &mut self.mlp.up,
            "down_proj" => &mut self.mlp.down,
            _ => return None,
        })
    }
    /// Every projection, in [`crate::lora::ALL_TARGETS`] order.
    pub(crate) fn linears_mut(&mut self) -> [&mut Linear; 7] {
        let (a, m) = (&mut self.attn, &mut self.mlp);
        [
            &mut a.q,
            &mut a.k,
            &mut a.v,
            &mut a.o,
            &mut m.gate,
            &mut m.up,
            &mut m.down,
        ]
    }
    /// Every projection, in [`crate::lora::ALL_TARGETS`] order.
    pub(crate) fn linears(&self) -> [&Linear; 7] {
        let (a, m) = (&self.attn, &self.mlp);
        [&a.q, &a.k, &a.v, &a.o, &m.gate, &m.up, &m.down]
    }
    pub(crate) fn linear(&self, name: &str) -> Option<&Linear> {
        Some(match name {
            "q_proj" => &self.attn.q,
            "k_proj" => &self.attn.k,
            "v_proj" => &self.attn.v,
            "o_proj" => &self.attn.o,
            "gate_proj" => &self.mlp.gate,
            "up_proj" => &self.mlp.up,
            "down_proj" => &self.mlp.down,
            _ => return None,
        })
    }
}

/// An output vocabulary restricted to a subset of token ids (rows of the tied embedding). Logits computed
/// with it are (…, k) in the order of `ids`.
#[derive(Debug, Clone)]
pub struct VocabSubset {
    /// The allowed token ids, in output order.
    pub ids: Vec<u32>,
    ids_t: Tensor,
    /// Cached head rows (k, H) when all ids are base-vocabulary ids.
    rows: Option<Tensor>,
}

impl VocabSubset {
    /// Position of a token id in the subset.
    pub fn position(&self, id: u32) -> Option<usize> {
        self.ids.iter().position(|&x| x == id)
    }
    /// Number of ids.
    pub fn len(&self) -> usize {
        self.ids.len()
    }
    /// Whether the subset is empty.
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }
}

/// Where the weights came from (for logs and `/v1/models`).
#[derive(Debug, Clone, Default)]
pub struct ModelInfo {
    /// A short model name (e.g. `gemma-3-270m`).
    pub name: String,
    /// The file or directory the weights were read from.
    pub source: String,
}

/// A loaded Gemma-3 backbone (f32 or f64 weights on `device`).
#[derive(Debug, Clone)]
pub struct Backbone {
    pub(crate) cfg: GemmaConfig,
    pub(crate) tokenizer: Arc<Tokenizer>,
    /// Base embedding (V, H), frozen; also the tied output head.
    pub(crate) embed: Tensor,
    /// Rows appended for added special tokens, (n_added, H), trainable.
    pub(crate) extra: Option<Var>,
    pub(crate) final_norm: Tensor,
    pub(crate) layers: Vec<Layer>,
    pub(crate) device: Device,
    pub(crate) dtype: DType,
    pub(crate) training: bool,
    pub(crate) lora_cfg: Option<LoraConfig>,
    pub(crate) info: ModelInfo,
    /// Quantized copy of the tied head for full-vocabulary inference logits.
    pub(crate) head_q: Option<QMatMul>,
}

impl Backbone {
    /// Builds a backbone from Hugging Face-named tensors (`model.embed_tokens.weight`,
    /// `model.layers.N.self_attn.q_proj.weight`, ...; norm weights `w` as stored by HF, the `1 + w`
    /// offset is applied here). Tensors are converted to `dtype` on `device`.
    pub fn from_tensors(
        cfg: GemmaConfig,
        tokenizer: Tokenizer,
        tensors: &HashMap<String, Tensor>,
        device: &Device,
        dtype: DType,
    ) -> Result<Self> {
        cfg.validate()?;
        let get = |name: &str, shape: &[usize]| -> Result<Tensor> {
            let t = tensors
                .get(name)
                .ok_or_else(|| LmError::Format(format!("missing tensor {name}")))?;
            if t.dims() != shape {
                return Err(LmError::Format(format!(
                    "tensor {name}: shape {:?}, expected {:?}",
                    t.dims(),
                    shape
                )));
            }
            Ok(t.to_device(device)?.to_dtype(dtype)?)
        };
        let norm = |name: &str, n: usize| -> Result<Tensor> { Ok((get(name, &[n])? + 1.0)?) };
        let (h, hd, nh, nkv, f) = (
            cfg.hidden_size,
            cfg.head_dim,
            cfg.num_attention_heads,
            cfg.num_key_value_heads,
            cfg.intermediate_size,
        );
        let embed = get("model.embed_tokens.weight", &[cfg.vocab_size, h])?;
        let final_norm = norm("model.norm.weight", h)?;
        let mut layers = Vec::with_capacity(cfg.num_hidden_layers);
        for i in 0..cfg.num_hidden_layers {
            let p = format!("model.layers.{i}.");
            let lin = |n: &str, s: &[usize]| -> Result<Linear> {
                Ok(Linear::new(get(&format!("{p}{n}.weight"), s)?))
            };
            layers.push(Layer {
                input_norm: norm(&format!("{p}input_layernorm.weight"), h)?,
                post_attn_norm: norm(&format!("{p}post_attention_layernorm.weight"), h)?,
                pre_ffn_norm: norm(&format!("{p}pre_feedforward_layernorm.weight"), h)?,
                post_ffn_norm: norm(&format!("{p}post_feedforward_layernorm.weight"), h)?,
                attn: Attention {
                    q: lin("self_attn.q_proj", &[nh * hd, h])?,
                    k: lin("self_attn.k_proj", &[nkv * hd, h])?,
                    v: lin("self_attn.v_proj", &[nkv * hd, h])?,
                    o: lin("self_attn.o_proj", &[h, nh * hd])?,
                    q_norm: norm(&format!("{p}self_attn.q_norm.weight"), hd)?,
                    k_norm: norm(&format!("{p}self_attn.k_norm.weight"), hd)?,
                },
                mlp: Mlp {
                    gate: lin("mlp.gate_proj", &[f, h])?,
                    up: lin("mlp.up_proj", &[f, h])?,
                    down: lin("mlp.down_proj", &[h, f])?,
                },
                sliding: cfg.is_sliding(i),
            });
        }
        let mut bb = Backbone {
            cfg,
            tokenizer: Arc::new(tokenizer),
            embed,
            extra: None,
            final_norm,
            layers,
            device: device.clone(),
            dtype,
            training: false,
            lora_cfg: None,
            info: ModelInfo::default(),
            head_q: None,
        };
        // a tokenizer larger than the embedding (added tokens saved with it): append zero-mean rows
        let n_tok = bb.tokenizer.vocab_size();
        if n_tok > bb.cfg.vocab_size {
            bb.grow_embedding(n_tok - bb.cfg.vocab_size)?;
        }
        Ok(bb)
    }

    /// The configuration.
    pub fn config(&self) -> &GemmaConfig {
        &self.cfg
    }
    /// The tokenizer.
    pub fn tokenizer(&self) -> &Tokenizer {
        &self.tokenizer
    }
    /// The device of the weights.
    pub fn device(&self) -> &Device {
        &self.device
    }
    /// The dtype of the weights and activations.
    pub fn dtype(&self) -> DType {
        self.dtype
    }
    /// Model width H.
    pub fn hidden_size(&self) -> usize {
        self.cfg.hidden_size
    }
    /// Total number of output rows (base vocabulary + added tokens).
    pub fn vocab_size(&self) -> usize {
        self.cfg.vocab_size
            + self
                .extra
                .as_ref()
                .map(|e| e.dim(0).unwrap_or(0))
                .unwrap_or(0)
    }
    /// Name and source of the weights.
    pub fn info(&self) -> &ModelInfo {
        &self.info
    }
    /// Sets name and source.
    pub fn set_info(&mut self, info: ModelInfo) {
        self.info = info;
    }
    /// Training mode switches LoRA dropout on.
    pub fn set_training(&mut self, training: bool) {
        self.training = training;
    }

    /// Adds control tokens (e.g. `<success>`, `<failure>`) to the tokenizer and appends one trainable
    /// embedding row per new token, initialised to the mean of the base embedding rows. Returns the ids.
    pub fn add_special_tokens(&mut self, tokens: &[&str]) -> Result<Vec<u32>> {
        let mut tok = (*self.tokenizer).clone();
        let before = tok.vocab_size().max(self.vocab_size());
        let ids = tok.add_special_tokens(tokens);
        let after = tok.vocab_size();
        self.tokenizer = Arc::new(tok);
        if after > before {
            self.grow_embedding(after - before)?;
        }
        Ok(ids)
    }

    fn grow_embedding(&mut self, n: usize) -> Result<()> {
        let mean = self.embed.mean_keepdim(0)?;
        let rows = mean.broadcast_as((n, self.cfg.hidden_size))?.contiguous()?;
        let all = match &self.extra {
            Some(e) => Tensor::cat(&[e.as_tensor(), &rows], 0)?,
            None => rows,
        };
        self.extra = Some(Var::from_tensor(&all)?);
        Ok(())
    }

    /// Adds quantized copies (e.g. `GgmlDType::Q8_0`) of every projection and of the tied head, used by
    /// inference passes (f32 inputs outside autograd: decoding, scoring). Training passes keep using the f32
    /// weights. Memory grows by the quantized size (Q8_0: ~1.06 bytes per weight).
    pub fn quantize_for_inference(&mut self, dtype: GgmlDType) -> Result<()> {
        if self.dtype != DType::F32 {
            return Err(LmError::Invalid(
                "quantized inference needs an f32 model".into(),
            ));
        }
        for l in self.linears_mut() {
            l.quantize(dtype)?;
        }
        self.head_q = Some(QMatMul::from_qtensor(QTensor::quantize(
            &self.embed,
            dtype,
        )?)?);
        Ok(())
    }

    /// Rounds the inputs of the int8 few-row kernel to int8 in inference passes (on) or keeps them f32
    /// (off, the default): [`crate::kernels::matmul_t_q8`] against [`crate::kernels::matmul_t_int8`].
    /// On is faster where a pass multiplies several rows (a verdict over N candidates) and changes the
    /// results by the inputs' rounding; training passes (inputs with gradients) always keep f32.
    /// Applies to the projections that have an int8 copy (GGUF backbones on the CPU).
    pub fn set_int8_inputs(&mut self, on: bool) {
        for l in self.linears_mut() {
            l.int8_inputs = on;
            if let (true, Some(p)) = (on, &l.packed) {
                p.prepare_int8_inputs();
            }
        }
    }

    /// Whether [`Backbone::set_int8_inputs`] is on for any projection with an int8 copy.
    pub fn int8_inputs(&self) -> bool {
        self.layers
            .iter()
            .flat_map(|layer| layer.linears())
            .any(|l| l.int8_inputs && l.packed.is_some())
    }

    /// Every projection of every layer.
    pub(crate) fn linears_mut(&mut self) -> impl Iterator<Item = &mut Linear> {
        self.layers.iter_mut().flat_map(|layer| layer.linears_mut())
    }

    /// Drops the quantized copies made by [`Backbone::quantize_for_inference`].
    pub fn drop_quantized(&mut self) {
        for l in self.linears_mut() {
            l.quantized = None;
        }
        self.head_q = None;
    }

    /// The frozen base embedding (V, H), also the tied output head.
    pub fn embedding(&self) -> &Tensor {
        &self.embed
    }

    /// The frozen base weight (out, in) of projection `proj` (`q_proj`, ..., `down_proj`) of layer `layer`.
    pub fn base_weight(&self, layer: usize, proj: &str) -> Option<&Tensor> {
        self.layers.get(layer)?.linear(proj).map(|l| &l.weight)
    }

    /// The trainable rows of added tokens, if any: (n_added, H).
    pub fn added_embeddings(&self) -> Option<&Var> {
        self.extra.as_ref()
    }

    /// Scaled text-token embeddings: `ids` (b, t) u32 -> (b, t, H), multiplied by sqrt(H).
    pub fn embed_tokens(&self, ids: &Tensor) -> Result<Tensor> {
        let (b, t) = ids.dims2()?;
        let flat = ids.flatten_all()?;
        let rows = self.embedding_rows(&flat)?;
        let scale = (self.cfg.hidden_size as f64).sqrt();
        Ok((rows * scale)?.reshape((b, t, self.cfg.hidden_size))?)
    }

    /// Scaled embeddings of a token-id slice: (1, n, H).
    pub fn embed_ids(&self, ids: &[u32]) -> Result<Tensor> {
        let t = Tensor::new(ids, &self.device)?.unsqueeze(0)?;
        self.embed_tokens(&t)
    }

    /// Unscaled embedding rows for flat ids (n) -> (n, H), added-token rows included.
    fn embedding_rows(&self, flat: &Tensor) -> Result<Tensor> {
        let v = self.cfg.vocab_size as u32;
        match &self.extra {
            None => Ok(self.embed.index_select(flat, 0)?),
            Some(extra) => {
                let ids = flat.to_vec1::<u32>()?;
                if ids.iter().all(|&i| i < v) {
                    return Ok(self.embed.index_select(flat, 0)?);
                }
                let base_ids: Vec<u32> = ids.iter().map(|&i| if i < v { i } else { 0 }).collect();
                let ex_ids: Vec<u32> = ids.iter().map(|&i| i.saturating_sub(v)).collect();
                let is_ex: Vec<u8> = ids.iter().map(|&i| (i >= v) as u8).collect();
                let n = ids.len();
                let base = self
                    .embed
                    .index_select(&Tensor::new(base_ids, &self.device)?, 0)?;
                let ex = extra
                    .as_tensor()
                    .index_select(&Tensor::new(ex_ids, &self.device)?, 0)?;
                let m = Tensor::from_vec(is_ex, (n, 1), &self.device)?
                    .broadcast_as((n, self.cfg.hidden_size))?;
                Ok(m.where_cond(&ex, &base)?)
            }
        }
    }

    /// Runs the decoder over input embeddings. `embeds`: (b, t, H), already scaled for text tokens (use
    /// [`Backbone::embed_tokens`]) and unscaled for soft-prompt rows. With a cache, positions start at
    /// `cache.len()` and the new keys/values are appended to it (its batch must be b). Returns the final
    /// hidden states after the last norm: (b, t, H).
    pub fn forward_embeds(&self, embeds: &Tensor, cache: Option<&mut KvCache>) -> Result<Tensor> {
        self.forward_impl(embeds, cache, true)
    }

    /// [`Backbone::forward_embeds`] for inference: the input and the LoRA variables are detached, so no
    /// autograd graph is built (no gradient flows back from the result). Same values up to float
    /// rounding.
    pub fn forward_inference(
        &self,
        embeds: &Tensor,
        cache: Option<&mut KvCache>,
    ) -> Result<Tensor> {
        on_worker(|| self.forward_impl(&embeds.detach(), cache, false))
    }

    fn forward_impl(
        &self,
        embeds: &Tensor,
        cache: Option<&mut KvCache>,
        grad: bool,
    ) -> Result<Tensor> {
        let (b, t, h) = embeds.dims3()?;
        if h != self.cfg.hidden_size {
            return Err(LmError::Invalid(format!(
                "embeddings have width {h}, the model {}",
                self.cfg.hidden_size
            )));
        }
        let mut cache = cache;
        let offset = match &cache {
            Some(c) => {
                if c.batch() != 0 && c.batch() != b {
                    return Err(LmError::Invalid(format!(
                        "cache batch {} but input batch {b}",
                        c.batch()
                    )));
                }
                c.len()
            }
            None => 0,
        };
        if let Some(c) = cache.as_deref_mut() {
            c.ensure_layers(self.layers.len());
        }
        let s = offset + t;
        let dt = embeds.dtype();
        let hd = self.cfg.head_dim;
        let global_scale = match &self.cfg.rope_scaling {
            Some(r) if r.rope_type == "linear" => r.factor,
            _ => 1.0,
        };
        let (cos_g, sin_g) = rope_tables(
            hd,
            self.cfg.rope_theta,
            global_scale,
            offset,
            t,
            dt,
            &self.device,
        )?;
        let (cos_l, sin_l) = rope_tables(
            hd,
            self.cfg.rope_local_base_freq,
            1.0,
            offset,
            t,
            dt,
            &self.device,
        )?;
        let mask_g = self.mask(t, offset, None, dt)?;
        let mask_l = self.mask(t, offset, Some(self.cfg.sliding_window), dt)?;
        let mut x = embeds.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            let (cos, sin, mask) = if layer.sliding {
                (&cos_l, &sin_l, mask_l.as_ref())
            } else {
                (&cos_g, &sin_g, mask_g.as_ref())
            };
            let kv = cache.as_deref_mut().map(|c| &mut c.layers[i]);
            x = self.layer_forward(layer, &x, cos, sin, mask, kv, b, t, grad)?;
        }
        if let Some(c) = cache {
            c.set_len(s, b);
        }
        rms_norm(&x, &self.final_norm, self.cfg.rms_norm_eps)
    }

    /// Additive mask (t, offset + t) or None when nothing is masked.
    fn mask(
        &self,
        t: usize,
        offset: usize,
        window: Option<usize>,
        dt: DType,
    ) -> Result<Option<Tensor>> {
        let s = offset + t;
        let mut any = false;
        let mut m = vec![0f64; t * s];
        for i in 0..t {
            let qp = offset + i;
            for j in 0..s {
                let blocked = j > qp || window.is_some_and(|w| qp - j.min(qp) >= w);
                if blocked {
                    m[i * s + j] = MASKED;
                    any = true;
                }
            }
        }
        if !any {
            return Ok(None);
        }
        Ok(Some(
            Tensor::from_vec(m, (t, s), &self.device)?.to_dtype(dt)?,
        ))
    }

    #[allow(clippy::too_many_arguments)]
    fn layer_forward(
        &self,
        layer: &Layer,
        x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        mask: Option<&Tensor>,
        kv: Option<&mut Option<(Tensor, Tensor)>>,
        b: usize,
        t: usize,
        grad: bool,
    ) -> Result<Tensor> {
        let eps = self.cfg.rms_norm_eps;
        let train = self.training;
        let lin = |l: &Linear, x: &Tensor| -> Result<Tensor> {
            if grad {
                l.forward(x, train)
            } else {
                l.forward_no_grad(x)
            }
        };
        let (nh, nkv, hd) = (
            self.cfg.num_attention_heads,
            self.cfg.num_key_value_heads,
            self.cfg.head_dim,
        );
        let n_rep = nh / nkv;
        // attention
        let hn = rms_norm(x, &layer.input_norm, eps)?;
        let a = &layer.attn;
        let q = lin(&a.q, &hn)?.reshape((b, t, nh, hd))?.transpose(1, 2)?;
        let k = lin(&a.k, &hn)?.reshape((b, t, nkv, hd))?.transpose(1, 2)?;
        let v = lin(&a.v, &hn)?.reshape((b, t, nkv, hd))?.transpose(1, 2)?;
        let q = rope(&rms_norm(&q, &a.q_norm, eps)?, cos, sin)?;
        let k = rope(&rms_norm(&k, &a.k_norm, eps)?, cos, sin)?;
        let v = v.contiguous()?;
        let (k, v) = match kv {
            Some(slot) => {
                let (k, v) = match slot.take() {
                    Some((pk, pv)) => (Tensor::cat(&[&pk, &k], 2)?, Tensor::cat(&[&pv, &v], 2)?),
                    None => (k, v),
                };
                *slot = Some((k.clone(), v.clone()));
                (k, v)
            }
            None => (k, v),
        };
        let s = k.dim(2)?;
        let q = (q * (1.0 / self.cfg.query_pre_attn_scalar.sqrt()))?;
        let q = q.contiguous()?.reshape((b, nkv, n_rep * t, hd))?;
        let mut scores = q.matmul(&k.t()?)?;
        if let Some(cap) = self.cfg.attn_logit_softcapping {
            scores = softcap(&scores, cap)?;
        }
        if let Some(m) = mask {
            scores = scores
                .reshape((b, nkv, n_rep, t, s))?
                .broadcast_add(m)?
                .reshape((b, nkv, n_rep * t, s))?;
        }
        let p = softmax(&scores)?;
        let o = p
            .matmul(&v)?
            .reshape((b, nh, t, hd))?
            .transpose(1, 2)?
            .reshape((b, t, nh * hd))?;
        let o = lin(&a.o, &o)?;
        let x = (x + rms_norm(&o, &layer.post_attn_norm, eps)?)?;
        // mlp
        let hn = rms_norm(&x, &layer.pre_ffn_norm, eps)?;
        let m = &layer.mlp;
        let g = gelu_tanh(&lin(&m.gate, &hn)?)?;
        let u = lin(&m.up, &hn)?;
        let d = lin(&m.down, &(g * u)?)?;
        Ok((x + rms_norm(&d, &layer.post_ffn_norm, eps)?)?)
    }

    /// A restricted output vocabulary over `ids` (any mix of base and added token ids).
    pub fn vocab_subset(&self, ids: &[u32]) -> Result<VocabSubset> {
        let n = self.vocab_size() as u32;
        if let Some(bad) = ids.iter().find(|&&i| i >= n) {
            return Err(LmError::Invalid(format!(
                "token id {bad} outside the vocabulary ({n})"
            )));
        }
        let ids_t = Tensor::new(ids, &self.device)?;
        let base = self.cfg.vocab_size as u32;
        let rows = if ids.iter().all(|&i| i < base) {
            Some(self.embed.index_select(&ids_t, 0)?)
        } else {
            None
        };
        Ok(VocabSubset {
            ids: ids.to_vec(),
            ids_t,
            rows,
        })
    }

    /// Output logits of hidden states `hidden` (…, H): over the full vocabulary (…, V + n_added), or over a
    /// subset (…, k) in the subset's order. Gradients flow into `hidden` and into the added-token rows, never
    /// into the frozen base embedding.
    pub fn logits(&self, hidden: &Tensor, subset: Option<&VocabSubset>) -> Result<Tensor> {
        let out = match subset {
            Some(sub) => match &sub.rows {
                Some(r) => frozen_linear(hidden, r)?,
                None => {
                    let rows = self.embedding_rows(&sub.ids_t)?;
                    hidden.broadcast_matmul(&rows.t()?)?
                }
            },
            None => {
                let base = match &self.head_q {
                    Some(q) if !hidden.track_op() && hidden.dtype() == DType::F32 => {
                        quantized_linear(q, hidden)?
                    }
                    _ => frozen_linear(hidden, &self.embed)?,
                };
                match &self.extra {
                    Some(e) => {
                        let ex = hidden.broadcast_matmul(&e.as_tensor().t()?)?;
                        Tensor::cat(&[&base, &ex], D::Minus1)?
                    }
                    None => base,
                }
            }
        };
        match self.cfg.final_logit_softcapping {
            Some(cap) => softcap(&out, cap),
            None => Ok(out),
        }
    }

    /// Runs a shared prompt (batch 1), `embeds` (1, t, H), and keeps its keys and values for reuse across
    /// calls and batches (see [`PromptCache::expand`]). Returns the cache and the prompt's last hidden state
    /// (1, H). Runs outside autograd ([`Backbone::forward_inference`]).
    pub fn prompt_cache(&self, embeds: &Tensor) -> Result<(PromptCache, Tensor)> {
        let mut c = KvCache::new();
        let h = self.forward_inference(embeds, Some(&mut c))?;
        let t = h.dim(1)?;
        let last = h.narrow(1, t - 1, 1)?.squeeze(1)?;
        Ok((PromptCache::new(c), last))
    }

    /// Runs `embeds` (n, t, H) for n sequences after a shared prompt. Returns the hidden states (n, t, H) and
    /// the per-batch cache (prompt + these t positions) for further decoding. Runs outside autograd
    /// ([`Backbone::forward_inference`]).
    pub fn forward_after_prompt(
        &self,
        prompt: &PromptCache,
        embeds: &Tensor,
    ) -> Result<(Tensor, KvCache)> {
        let n = embeds.dim(0)?;
        let mut c = prompt.expand(n)?;
        let h = self.forward_inference(embeds, Some(&mut c))?;
        Ok((h, c))
    }

    /// Several sequences packed into one pass, with gradients (training): `x` (1, S, H) holds the
    /// rows of all of them back to back, and `rows[r] = (segment, position)` says which sequence row
    /// `r` belongs to and where it sits in it. Segment 0 is a shared prefix (e.g. the task prompt,
    /// placed first): every row sees the shared rows before it and the earlier rows of its own
    /// segment, never another segment's (within the sliding window, by position). So each
    /// sequence's hidden states equal those of running `[shared rows; its rows]` alone, up to float
    /// rounding, while the shared rows are computed once and no padding is computed at all.
    pub fn forward_packed(&self, x: &Tensor, rows: &[(u32, usize)]) -> Result<Tensor> {
        let (b, s, h) = x.dims3()?;
        if b != 1 || s != rows.len() || h != self.cfg.hidden_size {
            return Err(LmError::Invalid(format!(
                "packed input is ({b}, {s}, {h}); expected (1, {}, {})",
                rows.len(),
                self.cfg.hidden_size
            )));
        }
        let positions: Vec<usize> = rows.iter().map(|r| r.1).collect();
        let (cos_g, sin_g, cos_l, sin_l) = self.rope_at(&positions, x.dtype())?;
        let visible = |r: usize, c: usize, window: Option<usize>| -> bool {
            let ((sr, pr), (sc, pc)) = (rows[r], rows[c]);
            c <= r && (sc == 0 || sc == sr) && pc <= pr && window.is_none_or(|w| pr - pc < w)
        };
        let mask_g = self.block_mask(s, 0, x.dtype(), |r, c| visible(r, c, None))?;
        let mask_l = self.block_mask(s, 0, x.dtype(), |r, c| {
            visible(r, c, Some(self.cfg.sliding_window))
        })?;
        let mut x = x.clone();
        for layer in &self.layers {
            let (cos, sin, mask) = if layer.sliding {
                (&cos_l, &sin_l, &mask_l)
            } else {
                (&cos_g, &sin_g, &mask_g)
            };
            x = self.layer_forward(layer, &x, cos, sin, Some(mask), None, 1, s, true)?;
        }
        rms_norm(&x, &self.final_norm, self.cfg.rms_norm_eps)
    }

    /// Rotary tables (global, then local) for rows at arbitrary positions: (rows, head_dim / 2).
    fn rope_at(&self, positions: &[usize], dt: DType) -> Result<(Tensor, Tensor, Tensor, Tensor)> {
        let hd = self.cfg.head_dim;
        let global_scale = match &self.cfg.rope_scaling {
            Some(r) if r.rope_type == "linear" => r.factor,
            _ => 1.0,
        };
        let table = |base: f64, scale: f64| -> Result<(Tensor, Tensor)> {
            let max = positions.iter().copied().max().unwrap_or(0);
            let (c, s) = rope_tables(hd, base, scale, 0, max + 1, dt, &self.device)?;
            let idx = Tensor::from_vec(
                positions.iter().map(|&p| p as u32).collect::<Vec<_>>(),
                positions.len(),
                &self.device,
            )?;
            Ok((c.index_select(&idx, 0)?, s.index_select(&idx, 0)?))
        };
        let (cg, sg) = table(self.cfg.rope_theta, global_scale)?;
        let (cl, sl) = table(self.cfg.rope_local_base_freq, 1.0)?;
        Ok((cg, sg, cl, sl))
    }

    /// Additive mask (rows, offset + rows): columns before `offset` (cached rows) and the new rows,
    /// `visible(row, column)` saying which a row may attend to (column counted from 0).
    fn block_mask(
        &self,
        rows: usize,
        offset: usize,
        dt: DType,
        visible: impl Fn(usize, usize) -> bool,
    ) -> Result<Tensor> {
        let s = offset + rows;
        let mut m = vec![0f64; rows * s];
        for r in 0..rows {
            for c in 0..s {
                if !visible(r, c) {
                    m[r * s + c] = MASKED;
                }
            }
        }
        Ok(Tensor::from_vec(m, (rows, s), &self.device)?.to_dtype(dt)?)
    }

    /// Hidden states of `n` candidates that each continue the cached prompt with `t` rows of their
    /// own (`embeds` (n, t, H) -> (n, t, H)), in one pass outside autograd. The candidates' rows go
    /// through the layers as one sequence of n * t rows after the prompt's single copy of keys and
    /// values: each row sits at the position it would have alone (P .. P + t) and its attention mask
    /// lets it see the prompt (within the sliding window) and its own candidate's rows up to itself,
    /// never another candidate's. So the result equals [`Backbone::forward_after_prompt`]'s up to
    /// float rounding, without repeating the prompt's keys and values n times (the cost that made a
    /// verdict pass grow with n far faster than its n rows of matmul work).
    pub fn forward_siblings(&self, prompt: &PromptCache, embeds: &Tensor) -> Result<Tensor> {
        on_worker(|| self.forward_siblings_here(prompt, embeds))
    }

    fn forward_siblings_here(&self, prompt: &PromptCache, embeds: &Tensor) -> Result<Tensor> {
        let (n, t, h) = embeds.dims3()?;
        if h != self.cfg.hidden_size {
            return Err(LmError::Invalid(format!(
                "embeddings have width {h}, the model {}",
                self.cfg.hidden_size
            )));
        }
        if n == 0 || t == 0 {
            return Err(LmError::Invalid("no candidate rows to run".into()));
        }
        let p = prompt.len();
        let rows = n * t;
        let dt = embeds.dtype();
        // The same t positions for every candidate, candidate-major like the rows.
        let positions: Vec<usize> = (0..rows).map(|r| p + r % t).collect();
        let (cos_g, sin_g, cos_l, sin_l) = self.rope_at(&positions, dt)?;
        let visible = |r: usize, col: usize, window: Option<usize>| -> bool {
            let (cand, j) = (r / t, r % t);
            let qp = p + j;
            if col < p {
                window.is_none_or(|w| qp - col < w)
            } else {
                let c = col - p;
                c / t == cand && c % t <= j && window.is_none_or(|w| j - c % t < w)
            }
        };
        let mask_g = self.block_mask(rows, p, dt, |r, c| visible(r, c, None))?;
        let mask_l = self.block_mask(rows, p, dt, |r, c| {
            visible(r, c, Some(self.cfg.sliding_window))
        })?;
        let mut cache = prompt.expand(1)?;
        cache.ensure_layers(self.layers.len());
        let mut x = embeds.detach().reshape((1, rows, h))?;
        for (i, layer) in self.layers.iter().enumerate() {
            let (cos, sin, mask) = if layer.sliding {
                (&cos_l, &sin_l, &mask_l)
            } else {
                (&cos_g, &sin_g, &mask_g)
            };
            let kv = Some(&mut cache.layers[i]);
            x = self.layer_forward(layer, &x, cos, sin, Some(mask), kv, 1, rows, false)?;
        }
        let x = rms_norm(&x, &self.final_norm, self.cfg.rms_norm_eps)?;
        Ok(x.reshape((n, t, h))?)
    }

    /// Mean next-token cross-entropy of a batch. `embeds` (b, t, H), `targets` (b, t) u32 (target of each
    /// position = the next token), `mask` (b, t) in the model dtype (1 = position carries loss). With a
    /// subset, targets must be positions in the subset (see [`VocabSubset::position`]).
    pub fn loss(
        &self,
        embeds: &Tensor,
        targets: &Tensor,
        mask: &Tensor,
        subset: Option<&VocabSubset>,
    ) -> Result<Tensor> {
        let h = self.forward_embeds(embeds, None)?;
        if let Some(w) = self.frozen_head(&h, subset) {
            // The logits are never materialised (see `fused_linear_cross_entropy`).
            let hidden = h.reshape(((), self.cfg.hidden_size))?;
            let tg = targets.flatten_all()?.to_vec1::<u32>()?;
            let mk = mask.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?;
            return fused_linear_cross_entropy(&hidden, w, &tg, &mk);
        }
        let logits = self.logits(&h, subset)?;
        let v = logits.dim(D::Minus1)?;
        let logits = logits.reshape(((), v))?;
        masked_cross_entropy(&logits, &targets.flatten_all()?, &mask.flatten_all()?)
    }

    /// The output matrix when [`Backbone::logits`] would be one frozen f32 matmul on the CPU (no
    /// added trainable rows, no soft-capping), for the fused loss; None otherwise.
    fn frozen_head<'a>(
        &'a self,
        h: &Tensor,
        subset: Option<&'a VocabSubset>,
    ) -> Option<&'a Tensor> {
        if h.dtype() != DType::F32
            || !h.device().is_cpu()
            || self.cfg.final_logit_softcapping.is_some()
        {
            return None;
        }
        match subset {
            Some(sub) => sub.rows.as_ref(),
            None if self.extra.is_none() => Some(&self.embed),
            None => None,
        }
    }

    /// Perplexity of a token sequence (BOS included by the caller): exp(mean NLL of ids[1..] given the
    /// prefix), computed in chunks of `chunk` positions with the KV cache. Returns (predicted tokens, ppl).
    pub fn perplexity(&self, ids: &[u32], chunk: usize) -> Result<(usize, f64)> {
        if ids.len() < 2 {
            return Err(LmError::Invalid(
                "perplexity needs at least two tokens".into(),
            ));
        }
        let mut cache = KvCache::new();
        let mut nll = 0f64;
        let n = ids.len() - 1;
        let mut pos = 0;
        while pos < n {
            let len = chunk.max(1).min(n - pos);
            let x = self.embed_ids(&ids[pos..pos + len])?;
            let h = self.forward_embeds(&x, Some(&mut cache))?;
            let logits = self.logits(&h, None)?.squeeze(0)?.to_dtype(DType::F32)?;
            let lsm = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
            let tg = Tensor::new(&ids[pos + 1..pos + len + 1], &self.device)?;
            let picked = lsm
                .gather(&tg.unsqueeze(1)?, 1)?
                .sum_all()?
                .to_scalar::<f32>()?;
            nll -= picked as f64;
            pos += len;
        }
        Ok((n, (nll / n as f64).exp()))
    }
}

/// Runs `f` on a thread of the rayon pool (the caller waits). A pass makes a parallel call per
/// matmul; from a thread outside the pool each one is handed over and waited for (a wake-up per
/// call), while from a worker the first half runs in place and the other workers steal the rest.
pub(crate) fn on_worker<T: Send>(f: impl FnOnce() -> T + Send) -> T {
    if rayon::current_thread_index().is_some() {
        f()
    } else {
        rayon::scope(|_| f())
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device};

    use crate::config::GemmaConfig;

    #[test]
    fn every_projection_comes_in_the_order_of_its_name() {
        let mut bb =
            crate::hf::random_backbone(&GemmaConfig::tiny(), 1, DType::F32, &Device::Cpu).unwrap();
        let layer = &mut bb.layers[0];
        let by_name: Vec<*const super::Linear> = crate::lora::ALL_TARGETS
            .iter()
            .map(|t| layer.linear(t).unwrap() as *const _)
            .collect();
        let listed: Vec<*const super::Linear> =
            layer.linears().into_iter().map(|l| l as *const _).collect();
        assert_eq!(listed, by_name);
        let listed_mut: Vec<*const super::Linear> = layer
            .linears_mut()
            .into_iter()
            .map(|l| l as *const _)
            .collect();
        assert_eq!(listed_mut, by_name);
        assert_eq!(bb.linears_mut().count(), 7 * bb.layers.len());
    }
}
