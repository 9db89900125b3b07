//! The student: building input sequences, training losses, and batched inference.
use std::collections::HashMap;
use std::sync::Mutex;

use candle_core::{DType, Device, Tensor, Var, D};
use dillo_lm::{
    apply_chat_template, generate, Backbone, ChatMessage, GenerationConfig, PromptCache,
    VocabSubset,
};
use serde::{Deserialize, Serialize};

use crate::config::{Fusion, Placement, StudentConfig, VerdictMode};
use crate::example::Example;
use crate::normalize::Normalizer;
use crate::projector::{Projector, VerdictHead};
use crate::{ModelError, Result};

/// The verdict tokens added to the vocabulary (the authors' names).
pub const VERDICT_TOKENS: [&str; 2] = ["<success>", "<failure>"];

/// The task prompt: a short instruction, chat-templated (the paper's `[TASK PROMPT]`). MetaWorld's
/// tasks get a sentence each; a LIBERO name (`"<suite>/<task_name>"`) gives its instruction (the
/// task name with spaces); any other name is used as it is.
pub fn task_prompt_text(task: &str) -> String {
    let libero;
    let what = match task {
        "drawer-open-v3" => "open the drawer",
        "soccer-v3" => "push the ball into the goal",
        "sweep-into-v3" => "sweep the puck into the hole",
        other => match other.split_once('/') {
            Some((_, name)) => {
                libero = name.replace('_', " ");
                &libero
            }
            None => other,
        },
    };
    format!(
        "Task: {what}. Describe what the robot's next action chunk will do and whether it helps."
    )
}

/// One decision's candidates for a batched call: (latent, chunks).
pub type EvalGroup<'a> = (&'a [f32], &'a [Vec<f32>]);

/// One decision's candidates to describe: (latent, chunks, their verdicts).
pub type DescribeGroup<'a> = (&'a [f32], &'a [Vec<f32>], &'a [bool]);

/// One candidate's outcome.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Prediction {
    /// True = Positive.
    pub positive: bool,
    /// Probability of Positive.
    pub p_positive: f64,
    /// The predicted description, when asked for.
    pub description: Option<String>,
}

/// Which candidates get a description.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DescribeWhich {
    /// Verdicts only (fastest).
    None,
    /// Every candidate.
    All,
}

/// Inference options.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalOptions {
    /// Descriptions to generate.
    pub describe: DescribeWhich,
    /// Positive when `p_positive >= threshold`. Default 0.5.
    pub threshold: f64,
    /// Decoding settings (greedy, repetition penalty 1.15, no-repeat-ngram 4 by default).
    pub generation: GenerationConfig,
    /// Reuse the task prompt's KV cache across candidates and calls (prompt-first placement). Default
    /// true; false runs the whole prompt for every candidate of every call (for latency comparisons;
    /// the results agree up to float noise).
    pub prompt_cache: bool,
}

/// Opt-in settings of a judging student that trade exactness for speed (both off by default):
/// see [`Student::set_int8_inputs`] and [`Student::merge_adapters`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FastInference {
    /// Round the backbone's inputs to int8 in its int8 kernels.
    pub int8_inputs: bool,
    /// Fold the LoRA adapters into 8-bit copies of the weights.
    pub merge_adapters: bool,
}

impl FastInference {
    /// What is on, as a suffix for a judge's name: `""`, `" (int8 inputs)"`, `" (adapters merged)"`
    /// or `" (int8 inputs, adapters merged)"`.
    pub fn label(&self) -> &'static str {
        match (self.int8_inputs, self.merge_adapters) {
            (false, false) => "",
            (true, false) => " (int8 inputs)",
            (false, true) => " (adapters merged)",
            (true, true) => " (int8 inputs, adapters merged)",
        }
    }
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self {
            describe: DescribeWhich::None,
            threshold: 0.5,
            generation: GenerationConfig {
                max_new_tokens: 64,
                repetition_penalty: 1.15,
                no_repeat_ngram_size: 4,
                ..GenerationConfig::default()
            },
            prompt_cache: true,
        }
    }
}

/// A tokenised training example.
pub(crate) struct Encoded {
    pub latent: Vec<f32>,
    pub chunk: Vec<f32>,
    /// Target tokens after the prefix (verdict/description/EOS in the mode's order).
    pub targets: Vec<u32>,
    /// Index in `targets` of the verdict token, if the mode has one.
    pub verdict_at: Option<usize>,
    pub positive: bool,
    pub task: String,
    /// Where the example came from (named when its loss is not finite).
    pub episode_id: u64,
    pub decision_index: u32,
}

/// Loss terms of a batch.
pub struct LossParts {
    pub total: Tensor,
    pub description: f64,
    pub verdict: f64,
    /// Tokens that carried description loss.
    pub tokens: usize,
    /// Sequence positions the language model computed (0 for the verdict head alone).
    pub positions: usize,
}

/// The DILLO student.
pub struct Student {
    pub(crate) cfg: StudentConfig,
    pub(crate) backbone: Backbone,
    pub(crate) proj_z: Projector,
    pub(crate) proj_a: Projector,
    pub(crate) head: Option<VerdictHead>,
    pub(crate) norm: Normalizer,
    /// `[<success>, <failure>]`.
    pub(crate) verdict_ids: [u32; 2],
    pub(crate) vocab_ids: Vec<u32>,
    vocab: Option<VocabSubset>,
    prompts: Mutex<HashMap<String, TaskPrompt>>,
    device: Device,
}

/// A task prompt's token ids and, with prompt-first placement, its KV cache.
type TaskPrompt = (Vec<u32>, Option<PromptCache>);

/// Whether training packs a batch behind one copy of its task prompt (prompt-first placement):
/// on unless `DILLO_PACKED_TRAINING=0` (read once; for A/B measurements against the padded batch
/// in one binary). Both give the same loss up to float rounding (a test checks it).
pub fn packed_training() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var("DILLO_PACKED_TRAINING").map_or(true, |v| v != "0"))
}

impl Student {
    /// A fresh student over `backbone` (LoRA attached, verdict tokens added). `vocab_ids` is the
    /// restricted output vocabulary (ignored when `cfg.restricted_vocab` is false): every token the
    /// descriptions use; the verdict tokens and EOS are added.
    pub fn new(
        mut backbone: Backbone,
        cfg: StudentConfig,
        norm: Normalizer,
        vocab_ids: Vec<u32>,
    ) -> Result<Self> {
        let device = backbone.device().clone();
        if backbone.dtype() != DType::F32 {
            return Err(ModelError::Config(
                "the student trains an f32 backbone".into(),
            ));
        }
        let ids = backbone.add_special_tokens(&VERDICT_TOKENS)?;
        let verdict_ids = [ids[0], ids[1]];
        backbone.attach_lora(&dillo_lm::LoraConfig {
            r: cfg.lora_r,
            alpha: cfg.lora_alpha,
            dropout: cfg.lora_dropout,
            target_modules: cfg.lora_targets.clone(),
            seed: cfg.seed,
        })?;
        let h = backbone.hidden_size();
        let proj_z = Projector::new(cfg.projector, norm.latent_dim(), h, cfg.seed ^ 1, &device)?;
        let proj_a = Projector::new(cfg.projector, norm.chunk_dim(), h, cfg.seed ^ 2, &device)?;
        let head = (cfg.verdict == VerdictMode::Head)
            .then(|| VerdictHead::new(h, cfg.seed ^ 3, &device))
            .transpose()?;
        let mut s = Self {
            cfg,
            backbone,
            proj_z,
            proj_a,
            head,
            norm,
            verdict_ids,
            vocab_ids: Vec::new(),
            vocab: None,
            prompts: Mutex::new(HashMap::new()),
            device,
        };
        s.set_vocab(vocab_ids)?;
        Ok(s)
    }

    pub(crate) fn set_vocab(&mut self, mut ids: Vec<u32>) -> Result<()> {
        let tok = self.backbone.tokenizer();
        ids.extend(self.verdict_ids);
        ids.push(tok.eos_id());
        if let Some(eot) = tok.token_id("<end_of_turn>") {
            ids.push(eot);
        }
        ids.sort_unstable();
        ids.dedup();
        self.vocab = if self.cfg.restricted_vocab {
            Some(self.backbone.vocab_subset(&ids)?)
        } else {
            None
        };
        self.vocab_ids = ids;
        Ok(())
    }

    /// The tokens of a set of descriptions (for the restricted vocabulary).
    pub fn description_vocab(
        backbone: &Backbone,
        descriptions: impl Iterator<Item = String>,
    ) -> Vec<u32> {
        let tok = backbone.tokenizer();
        let mut ids: Vec<u32> = descriptions.flat_map(|d| tok.encode(&d, false)).collect();
        ids.sort_unstable();
        ids.dedup();
        ids
    }

    /// The architecture.
    pub fn config(&self) -> &StudentConfig {
        &self.cfg
    }

    /// The device its tensors live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The backbone.
    pub fn backbone(&self) -> &Backbone {
        &self.backbone
    }

    /// Input normalisation (D_z and chunk size come from it).
    pub fn normalizer(&self) -> &Normalizer {
        &self.norm
    }

    /// Training mode (LoRA dropout on).
    pub fn set_training(&mut self, on: bool) {
        self.backbone.set_training(on);
    }

    /// Projector (and head) variables.
    pub fn projector_vars(&self) -> Vec<Var> {
        let mut v = self.proj_z.vars();
        v.extend(self.proj_a.vars());
        v
    }

    /// Verdict head variables (empty unless the mode is `head`).
    pub fn head_vars(&self) -> Vec<Var> {
        self.head.as_ref().map(|h| h.vars()).unwrap_or_default()
    }

    /// LoRA variables plus the added verdict-token embedding rows.
    pub fn backbone_vars(&self) -> Vec<Var> {
        self.backbone.trainable_vars()
    }

    fn prompt_ids(&self, task: &str) -> Result<Vec<u32>> {
        let text = apply_chat_template(&[ChatMessage::new("user", &task_prompt_text(task))], true)?;
        Ok(self.backbone.tokenizer().encode(&text, false))
    }

    /// The task prompt's ids and (prompt-first) its KV cache, computed once per task.
    fn prompt(&self, task: &str) -> Result<(Vec<u32>, Option<PromptCache>)> {
        if let Some(p) = self.prompts.lock().expect("prompt lock").get(task) {
            return Ok(p.clone());
        }
        let ids = self.prompt_ids(task)?;
        let cache = match self.cfg.placement {
            Placement::PromptFirst => Some(
                self.backbone
                    .prompt_cache(&self.backbone.embed_ids(&ids)?)?
                    .0,
            ),
            Placement::PrefixFirst => None,
        };
        let entry = (ids, cache);
        self.prompts
            .lock()
            .expect("prompt lock")
            .insert(task.to_string(), entry.clone());
        Ok(entry)
    }

    /// The task prompt's ids and, when `opts.prompt_cache` is on, its KV cache.
    fn prompt_for(
        &self,
        task: &str,
        opts: &EvalOptions,
    ) -> Result<(Vec<u32>, Option<PromptCache>)> {
        if opts.prompt_cache {
            self.prompt(task)
        } else {
            Ok((self.prompt_ids(task)?, None))
        }
    }

    /// Rounds the backbone's inputs to int8 in inference passes, or keeps them f32 (the default); see
    /// [`Backbone::set_int8_inputs`]. Faster verdicts for several candidates, with probabilities that
    /// differ by the rounding. Cached prompts are dropped, so that every pass uses one setting.
    pub fn set_int8_inputs(&mut self, on: bool) {
        self.backbone.set_int8_inputs(on);
        self.clear_prompt_cache();
    }

    /// Folds the backbone's LoRA adapters into its weights, with 8-bit copies of the merged
    /// projections for the few-row kernels ([`Backbone::merge_lora_requantized`]): each pass loses
    /// two small matmuls per projection, and the weights move by their rounding. For a student that
    /// only judges from here on (the adapters cannot be trained or saved after). Cached prompts are
    /// dropped.
    pub fn merge_adapters(&mut self) -> Result<()> {
        self.backbone.merge_lora_requantized()?;
        self.clear_prompt_cache();
        Ok(())
    }

    /// Applies `fast` ([`Student::set_int8_inputs`], then [`Student::merge_adapters`] if asked).
    pub fn use_fast_inference(&mut self, fast: FastInference) -> Result<()> {
        self.set_int8_inputs(fast.int8_inputs);
        if fast.merge_adapters {
            self.merge_adapters()?;
        }
        Ok(())
    }

    /// Forget cached prompts (after training changes the adapters).
    pub fn clear_prompt_cache(&self) {
        self.prompts.lock().expect("prompt lock").clear();
    }

    /// Soft prefix of n (latent, chunk) pairs, already normalised: (n, P, H), P = 1 (sum) or 2 (concat).
    fn prefix(&self, latents: &[Vec<f32>], chunks: &[Vec<f32>]) -> Result<Tensor> {
        let n = chunks.len();
        let dz = self.norm.latent_dim();
        let da = self.norm.chunk_dim();
        let z = Tensor::from_vec(latents.concat(), (latents.len(), dz), &self.device)?;
        let a = Tensor::from_vec(chunks.concat(), (n, da), &self.device)?;
        let pz = self.proj_z.forward(&z)?;
        let pz = if latents.len() == 1 && n > 1 {
            pz.broadcast_as((n, pz.dim(1)?))?.contiguous()?
        } else {
            pz
        };
        let pa = self.proj_a.forward(&a)?;
        Ok(match self.cfg.fusion {
            Fusion::Sum => (pz + pa)?.unsqueeze(1)?,
            Fusion::Concat => Tensor::stack(&[&pz, &pa], 1)?,
        })
    }

    /// The verdict logit (log-odds of Positive) of n normalised (latent, chunk) pairs, with the
    /// autograd graph through the projectors, the head and the added verdict-token rows: the head's
    /// logit, or with a token-first verdict `l(<success>) - l(<failure>)` at the first position after
    /// the prefix, read over the task prompt's KV cache (so the prompt runs once, and the LoRA
    /// adapters, which that cache was computed with, must stay fixed while these logits train).
    ///
    /// With `adapters`, the token verdict is read from one packed pass of the prompt and every
    /// candidate's prefix instead (`Backbone::forward_packed`), so gradients reach the LoRA
    /// adapters through the prompt's keys and values too.
    pub(crate) fn verdict_logits(
        &self,
        task: &str,
        latents: &[Vec<f32>],
        chunks: &[Vec<f32>],
        adapters: bool,
    ) -> Result<Tensor> {
        let prefix = self.prefix(latents, chunks)?;
        match (&self.head, self.cfg.verdict, self.cfg.placement) {
            (Some(head), _, _) => head.forward(&prefix),
            (None, VerdictMode::TokenFirst, Placement::PromptFirst) if adapters => {
                let (n, p) = (prefix.dim(0)?, prefix.dim(1)?);
                let blocks = (0..n)
                    .map(|i| Ok(vec![prefix.narrow(0, i, 1)?]))
                    .collect::<Result<Vec<_>>>()?;
                let (hidden, starts) = self.forward_packed_blocks(&self.prompt_ids(task)?, blocks)?;
                let last: Vec<u32> = starts.iter().map(|&s| (s + p - 1) as u32).collect();
                let last = hidden.index_select(&Tensor::new(last.as_slice(), &self.device)?, 0)?;
                self.verdict_logit(&last)
            }
            (None, VerdictMode::TokenFirst, Placement::PromptFirst) => {
                let (_, cache) = self.prompt(task)?;
                let cache = cache.ok_or_else(|| {
                    ModelError::Invalid("prompt-first placement keeps a prompt cache".into())
                })?;
                let mut kv = cache.expand(prefix.dim(0)?)?;
                let h = self.backbone.forward_embeds(&prefix, Some(&mut kv))?;
                let last = h.narrow(1, h.dim(1)? - 1, 1)?.squeeze(1)?;
                self.verdict_logit(&last)
            }
            (None, mode, placement) => Err(ModelError::Config(format!(
                "verdict logits without a description need the verdict head, or a token-first \
                 verdict after the prompt (prompt-first); this student has {mode:?} with {placement:?}"
            ))),
        }
    }

    /// One packed pass (`Backbone::forward_packed`) of the task prompt followed by `blocks`, each
    /// the pieces `(1, len, H)` of one example's input: no block sees another, every block sees the
    /// prompt, and each block's positions continue after the prompt. Returns the hidden states
    /// `(rows, H)` and the row at which each block starts.
    fn forward_packed_blocks(
        &self,
        prompt_ids: &[u32],
        blocks: Vec<Vec<Tensor>>,
    ) -> Result<(Tensor, Vec<usize>)> {
        let tp = prompt_ids.len();
        let mut rows: Vec<(u32, usize)> = (0..tp).map(|j| (0, j)).collect();
        let mut starts = Vec::with_capacity(blocks.len());
        let mut parts = vec![self.backbone.embed_ids(prompt_ids)?];
        for (i, block) in blocks.into_iter().enumerate() {
            let len: usize = block
                .iter()
                .map(|t| t.dim(1))
                .sum::<candle_core::Result<_>>()?;
            starts.push(rows.len());
            rows.extend((0..len).map(|j| (i as u32 + 1, tp + j)));
            parts.extend(block);
        }
        let x = Tensor::cat(&parts, 1)?;
        Ok((self.backbone.forward_packed(&x, &rows)?.squeeze(0)?, starts))
    }

    /// The variables [`Student::verdict_logits`] trains: the projectors, and the head or the added
    /// verdict-token rows.
    pub(crate) fn verdict_vars(&self, adapters: bool) -> Vec<Var> {
        let mut vars = self.projector_vars();
        match &self.head {
            Some(h) => vars.extend(h.vars()),
            None => vars.extend(self.backbone.added_embeddings().cloned()),
        }
        if adapters && self.head.is_none() {
            vars.extend(self.backbone.lora_vars());
        }
        vars
    }

    /// Tokenise an example for this student's verdict mode.
    pub(crate) fn encode(&self, e: &Example) -> Result<Encoded> {
        let tok = self.backbone.tokenizer();
        let mut desc = tok.encode(&e.description, false);
        desc.truncate(self.cfg.max_description_tokens);
        let v = if e.positive {
            self.verdict_ids[0]
        } else {
            self.verdict_ids[1]
        };
        let eos = tok.eos_id();
        let (targets, verdict_at) = match self.cfg.verdict {
            VerdictMode::TokenFirst => ([vec![v], desc, vec![eos]].concat(), Some(0)),
            VerdictMode::AfterDescription => {
                let at = desc.len();
                ([desc, vec![v, eos]].concat(), Some(at))
            }
            VerdictMode::Head => ([desc, vec![eos]].concat(), None),
        };
        Ok(Encoded {
            latent: self.norm.latent(&e.latent)?,
            chunk: self.norm.chunk(&e.chunk)?,
            targets,
            verdict_at,
            positive: e.positive,
            task: e.task.clone(),
            episode_id: e.episode_id,
            decision_index: e.decision_index,
        })
    }

    /// Encode many examples.
    pub(crate) fn encode_all(&self, examples: &[Example]) -> Result<Vec<Encoded>> {
        examples.iter().map(|e| self.encode(e)).collect()
    }

    fn vocab_position(&self, id: u32) -> Option<u32> {
        match &self.vocab {
            Some(v) => v.position(id).map(|p| p as u32),
            None => Some(id),
        }
    }

    fn subset_position(&self, id: u32) -> Result<u32> {
        match &self.vocab {
            Some(v) => v.position(id).map(|p| p as u32).ok_or_else(|| {
                ModelError::Invalid(format!("token {id} is outside the restricted vocabulary"))
            }),
            None => Ok(id),
        }
    }

    /// Loss of a batch (all examples of one task). `desc_weight` and `verdict_weight` weigh the two
    /// terms (stage 1-2: verdict weight 0; "verdict only": description weight 0).
    pub(crate) fn loss(
        &self,
        batch: &[&Encoded],
        desc_weight: f64,
        verdict_weight: f64,
    ) -> Result<LossParts> {
        self.loss_with(batch, desc_weight, verdict_weight, packed_training())
    }

    /// [`Student::loss`] with the batch packed behind one prompt (`packed`, prompt-first placement
    /// only) or padded.
    pub(crate) fn loss_with(
        &self,
        batch: &[&Encoded],
        desc_weight: f64,
        verdict_weight: f64,
        packed: bool,
    ) -> Result<LossParts> {
        let task = &batch[0].task;
        if batch.iter().any(|e| &e.task != task) {
            return Err(ModelError::Invalid("a batch must hold one task".into()));
        }
        let b = batch.len();
        let prefix = self.prefix(
            &batch.iter().map(|e| e.latent.clone()).collect::<Vec<_>>(),
            &batch.iter().map(|e| e.chunk.clone()).collect::<Vec<_>>(),
        )?;
        if desc_weight == 0.0 && self.head.is_some() {
            // Verdict-only training of the head reads the projector output alone: no LLM pass.
            let vloss = self.verdict_loss(batch, &prefix, None, &[])?;
            let vl = vloss.to_scalar::<f32>()? as f64;
            return Ok(LossParts {
                total: (vloss * verdict_weight)?,
                description: 0.0,
                verdict: vl,
                tokens: 0,
                positions: 0,
            });
        }
        let prompt_ids = self.prompt_ids(task)?;
        let tp = prompt_ids.len();
        let p = prefix.dim(1)?;
        let eos = self.backbone.tokenizer().eos_id();
        let eos_position = self.subset_position(eos)?;
        // Per example: the target positions in the output vocabulary and the description mask.
        let mut targets = Vec::new();
        let mut desc_mask = Vec::new();
        let mut push_targets = |e: &Encoded, len: usize| {
            for j in 0..len {
                // A token outside the restricted vocabulary (e.g. a validation word never seen in
                // training) cannot be scored: it is fed as input but carries no loss.
                let position = e.targets.get(j).and_then(|&id| self.vocab_position(id));
                targets.push(position.unwrap_or(eos_position));
                let is_desc = position.is_some() && Some(j) != e.verdict_at;
                desc_mask.push(if is_desc { 1f32 } else { 0f32 });
            }
        };
        // `starts[i]`: the row of example i's first target in the flattened logits.
        let (flat, starts, positions) = if self.cfg.placement == Placement::PromptFirst && packed {
            // The task prompt once, then each example's prefix and inputs, unpadded: one packed
            // pass in which no example sees another (`Backbone::forward_packed`).
            let mut blocks = Vec::with_capacity(b);
            for (i, e) in batch.iter().enumerate() {
                let len = e.targets.len().max(1);
                let mut block = vec![prefix.narrow(0, i, 1)?];
                if len > 1 {
                    let ids = Tensor::new(&e.targets[..len - 1], &self.device)?.unsqueeze(0)?;
                    block.push(self.backbone.embed_tokens(&ids)?);
                }
                blocks.push(block);
                push_targets(e, len);
            }
            let (hidden, block_starts) = self.forward_packed_blocks(&prompt_ids, blocks)?;
            let positions = hidden.dim(0)?;
            let mut picks = Vec::new();
            let mut starts = Vec::with_capacity(b);
            for (e, block) in batch.iter().zip(block_starts) {
                starts.push(picks.len());
                let len = e.targets.len().max(1);
                picks.extend((0..len).map(|j| (block + p - 1 + j) as u32));
            }
            let h = hidden.index_select(&Tensor::new(picks.as_slice(), &self.device)?, 0)?;
            (
                self.backbone.logits(&h, self.vocab.as_ref())?,
                starts,
                positions,
            )
        } else {
            let l = batch.iter().map(|e| e.targets.len()).max().unwrap_or(1);
            // Inputs after the prefix: the targets shifted right (teacher forcing), padded with EOS.
            let mut inputs = Vec::with_capacity(b * (l - 1));
            for e in batch {
                for j in 0..l.saturating_sub(1) {
                    inputs.push(e.targets.get(j).copied().unwrap_or(eos));
                }
                push_targets(e, l);
            }
            let prompt = self.backbone.embed_ids(&prompt_ids)?.broadcast_as((
                b,
                tp,
                self.backbone.hidden_size(),
            ))?;
            let mut parts: Vec<Tensor> = match self.cfg.placement {
                Placement::PromptFirst => vec![prompt.contiguous()?, prefix.clone()],
                Placement::PrefixFirst => vec![prefix.clone(), prompt.contiguous()?],
            };
            if l > 1 {
                let ids = Tensor::from_vec(inputs, (b, l - 1), &self.device)?;
                parts.push(self.backbone.embed_tokens(&ids)?);
            }
            let x = Tensor::cat(&parts, 1)?;
            let positions = b * x.dim(1)?;
            let hidden = self.backbone.forward_embeds(&x, None)?;
            let h = hidden.narrow(1, tp + p - 1, l)?;
            let logits = self.backbone.logits(&h, self.vocab.as_ref())?;
            let v = logits.dim(D::Minus1)?;
            (
                logits.reshape((b * l, v))?,
                (0..b).map(|i| i * l).collect(),
                positions,
            )
        };
        let n_rows = targets.len();
        let tg = Tensor::from_vec(targets, n_rows, &self.device)?;
        let tokens = desc_mask.iter().filter(|&&m| m > 0.0).count();
        let mask = Tensor::from_vec(desc_mask, n_rows, &self.device)?;
        let desc_loss = dillo_lm::ops::masked_cross_entropy(&flat, &tg, &mask)?;
        let verdict_loss = if verdict_weight > 0.0 {
            Some(self.verdict_loss(batch, &prefix, Some(&flat), &starts)?)
        } else {
            None
        };
        let d = desc_loss.to_scalar::<f32>()? as f64;
        let mut total = (desc_loss * desc_weight)?;
        let mut vl = 0.0;
        if let Some(vloss) = verdict_loss {
            vl = vloss.to_scalar::<f32>()? as f64;
            total = (total + (vloss * verdict_weight)?)?;
        }
        Ok(LossParts {
            total,
            description: d,
            verdict: vl,
            tokens,
            positions,
        })
    }

    /// Binary cross-entropy of the verdict: 2-way softmax over the verdict tokens' logits at the verdict
    /// position, or the head's logit.
    fn verdict_loss(
        &self,
        batch: &[&Encoded],
        prefix: &Tensor,
        flat_logits: Option<&Tensor>,
        starts: &[usize],
    ) -> Result<Tensor> {
        let labels: Vec<f32> = batch
            .iter()
            .map(|e| if e.positive { 1.0 } else { 0.0 })
            .collect();
        let y = Tensor::from_vec(labels, batch.len(), &self.device)?;
        let logit = match &self.head {
            Some(head) => head.forward(prefix)?,
            None => {
                let rows: Vec<u32> = batch
                    .iter()
                    .enumerate()
                    .map(|(i, e)| {
                        (starts[i] + e.verdict_at.expect("mode has a verdict token")) as u32
                    })
                    .collect();
                let flat_logits = flat_logits.ok_or_else(|| {
                    ModelError::Invalid("token verdicts need the LLM's logits".into())
                })?;
                let picked =
                    flat_logits.index_select(&Tensor::new(rows.as_slice(), &self.device)?, 0)?;
                let cols = [
                    self.subset_position(self.verdict_ids[0])?,
                    self.subset_position(self.verdict_ids[1])?,
                ];
                let two = picked.index_select(&Tensor::new(&cols, &self.device)?, 1)?;
                // logit of Positive in the 2-way softmax = l_success - l_failure
                (two.narrow(1, 0, 1)? - two.narrow(1, 1, 1)?)?.squeeze(1)?
            }
        };
        // BCE with logits: softplus(x) - y x, stable form max(x,0) - x y + log(1 + exp(-|x|))
        let relu = logit.relu()?;
        let loss =
            ((relu - (&logit * &y)?)? + logit.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?)?;
        Ok(loss.mean_all()?)
    }

    fn check_inputs(
        &self,
        latent: &[f32],
        chunks: &[Vec<f32>],
    ) -> Result<(Vec<f32>, Vec<Vec<f32>>)> {
        if chunks.is_empty() {
            return Err(ModelError::Invalid(
                "no candidate chunks to evaluate".into(),
            ));
        }
        let z = self.norm.latent(latent)?;
        let a = chunks
            .iter()
            .enumerate()
            .map(|(i, c)| {
                self.norm
                    .chunk(c)
                    .map_err(|e| ModelError::Invalid(format!("candidate {i}: {e}")))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok((z, a))
    }

    /// Evaluate N candidate chunks for one latent in one batched pass: verdicts with probabilities, and
    /// descriptions when asked.
    pub fn evaluate(
        &self,
        task: &str,
        latent: &[f32],
        chunks: &[Vec<f32>],
        opts: &EvalOptions,
    ) -> Result<Vec<Prediction>> {
        let (z, a) = self.check_inputs(latent, chunks)?;
        self.evaluate_normalized(task, &[z], &a, opts)
    }

    /// Evaluate the candidates of several decisions (each group: one latent and its chunks) in one
    /// batched pass, as a server does for requests from several clients. The task prompt's cache is
    /// shared by every candidate of every group; results come back per group, in order. Equal to calling
    /// [`Student::evaluate`] on each group, up to float noise.
    pub fn evaluate_many(
        &self,
        task: &str,
        groups: &[EvalGroup<'_>],
        opts: &EvalOptions,
    ) -> Result<Vec<Vec<Prediction>>> {
        let (zs, a, sizes) = self.check_groups(groups.iter().map(|&(z, c)| (z, c)))?;
        let mut flat = self.evaluate_normalized(task, &zs, &a, opts)?.into_iter();
        Ok(sizes
            .into_iter()
            .map(|n| flat.by_ref().take(n).collect())
            .collect())
    }

    /// Check and normalise groups of (latent, chunks): one normalised latent per candidate, the
    /// normalised chunks, and the group sizes.
    #[allow(clippy::type_complexity)]
    fn check_groups<'a>(
        &self,
        groups: impl Iterator<Item = (&'a [f32], &'a [Vec<f32>])>,
    ) -> Result<(Vec<Vec<f32>>, Vec<Vec<f32>>, Vec<usize>)> {
        let (mut zs, mut a, mut sizes) = (Vec::new(), Vec::new(), Vec::new());
        for (g, (latent, chunks)) in groups.enumerate() {
            let (z, c) = self
                .check_inputs(latent, chunks)
                .map_err(|e| ModelError::Invalid(format!("group {g}: {e}")))?;
            sizes.push(c.len());
            zs.extend(std::iter::repeat_n(z, c.len()));
            a.extend(c);
        }
        if sizes.is_empty() {
            return Err(ModelError::Invalid("no groups to evaluate".into()));
        }
        Ok((zs, a, sizes))
    }

    /// [`Student::evaluate`] on normalised inputs; `zs` holds one latent for all candidates or one each.
    fn evaluate_normalized(
        &self,
        task: &str,
        zs: &[Vec<f32>],
        a: &[Vec<f32>],
        opts: &EvalOptions,
    ) -> Result<Vec<Prediction>> {
        let n = a.len();
        // Inference only: no autograd graph through the projectors' variables.
        let prefix = self.prefix(zs, a)?.detach();
        let (prompt_ids, cache) = self.prompt_for(task, opts)?;
        let p_pos: Vec<f64> = match (&self.head, self.cfg.verdict) {
            (Some(head), _) => candle_nn::ops::sigmoid(&head.forward(&prefix)?)?
                .to_vec1::<f32>()?
                .into_iter()
                .map(f64::from)
                .collect(),
            (None, VerdictMode::TokenFirst) => {
                let last = self.hidden_after_prompt(&prompt_ids, cache.as_ref(), &prefix)?;
                self.verdict_probabilities(&last)?
            }
            (None, _) => Vec::new(), // after-description: read after decoding
        };
        let need_desc = opts.describe == DescribeWhich::All
            || self.cfg.verdict == VerdictMode::AfterDescription;
        let descriptions: Vec<Option<(String, Vec<u32>)>> = if need_desc {
            let verdicts: Vec<bool> = p_pos.iter().map(|&p| p >= opts.threshold).collect();
            self.describe_batch(&prompt_ids, cache.as_ref(), &prefix, &verdicts, opts)?
                .into_iter()
                .map(Some)
                .collect()
        } else {
            vec![None; n]
        };
        let p_pos = if self.cfg.verdict == VerdictMode::AfterDescription && self.head.is_none() {
            self.verdict_after_descriptions(&prompt_ids, cache.as_ref(), &prefix, &descriptions)?
        } else {
            p_pos
        };
        Ok(p_pos
            .into_iter()
            .zip(descriptions)
            .map(|(p, d)| Prediction {
                positive: p >= opts.threshold,
                p_positive: p,
                description: if opts.describe == DescribeWhich::All {
                    d.map(|(t, _)| t)
                } else {
                    None
                },
            })
            .collect())
    }

    /// Descriptions of candidates whose verdicts are already known (e.g. the one the steering loop
    /// selected), in one batched decoding. With token-first verdicts, `positive[i]` picks the verdict
    /// token fed before candidate i's description (as in [`Student::evaluate`]); the other modes ignore
    /// it. No verdict is recomputed.
    pub fn describe_candidates(
        &self,
        task: &str,
        latent: &[f32],
        chunks: &[Vec<f32>],
        positive: &[bool],
        opts: &EvalOptions,
    ) -> Result<Vec<String>> {
        Ok(self
            .describe_many(task, &[(latent, chunks, positive)], opts)?
            .swap_remove(0))
    }

    /// [`Student::describe_candidates`] for several decisions (each group: latent, chunks, verdicts) in
    /// one batched decoding; results per group, in order.
    pub fn describe_many(
        &self,
        task: &str,
        groups: &[DescribeGroup<'_>],
        opts: &EvalOptions,
    ) -> Result<Vec<Vec<String>>> {
        for (g, (_, chunks, positive)) in groups.iter().enumerate() {
            if positive.len() != chunks.len() {
                return Err(ModelError::Invalid(format!(
                    "group {g}: {} verdicts for {} candidates",
                    positive.len(),
                    chunks.len()
                )));
            }
        }
        let (zs, a, sizes) = self.check_groups(groups.iter().map(|&(z, c, _)| (z, c)))?;
        let positive: Vec<bool> = groups.iter().flat_map(|g| g.2.iter().copied()).collect();
        let prefix = self.prefix(&zs, &a)?.detach();
        let (prompt_ids, cache) = self.prompt_for(task, opts)?;
        let mut flat = self
            .describe_batch(&prompt_ids, cache.as_ref(), &prefix, &positive, opts)?
            .into_iter()
            .map(|(t, _)| t);
        Ok(sizes
            .into_iter()
            .map(|n| flat.by_ref().take(n).collect())
            .collect())
    }

    /// Hidden state of the last prefix position for each candidate: (n, H).
    fn hidden_after_prompt(
        &self,
        prompt_ids: &[u32],
        cache: Option<&PromptCache>,
        prefix: &Tensor,
    ) -> Result<Tensor> {
        let n = prefix.dim(0)?;
        let h = match (self.cfg.placement, cache) {
            // The candidates share one copy of the prompt's keys and values (sibling rows).
            (Placement::PromptFirst, Some(c)) => self.backbone.forward_siblings(c, prefix)?,
            _ => {
                let prompt = self.backbone.embed_ids(prompt_ids)?;
                let prompt = prompt
                    .broadcast_as((n, prompt.dim(1)?, prompt.dim(2)?))?
                    .contiguous()?;
                let x = match self.cfg.placement {
                    Placement::PromptFirst => Tensor::cat(&[&prompt, prefix], 1)?,
                    Placement::PrefixFirst => Tensor::cat(&[prefix, &prompt], 1)?,
                };
                self.backbone.forward_inference(&x, None)?
            }
        };
        let t = h.dim(1)?;
        Ok(h.narrow(1, t - 1, 1)?.squeeze(1)?)
    }

    /// The verdict's logit from hidden states (n, H): `l(<success>) - l(<failure>)`, with gradients.
    fn verdict_logit(&self, hidden: &Tensor) -> Result<Tensor> {
        let sub = self.backbone.vocab_subset(&self.verdict_ids)?;
        let two = self.backbone.logits(hidden, Some(&sub))?;
        Ok((two.narrow(1, 0, 1)? - two.narrow(1, 1, 1)?)?.squeeze(1)?)
    }

    /// p(Positive) from hidden states (n, H): 2-way softmax over the verdict tokens.
    fn verdict_probabilities(&self, hidden: &Tensor) -> Result<Vec<f64>> {
        let sub = self.backbone.vocab_subset(&self.verdict_ids)?;
        let two = self
            .backbone
            .logits(hidden, Some(&sub))?
            .to_dtype(DType::F32)?;
        let diff = (two.narrow(1, 0, 1)? - two.narrow(1, 1, 1)?)?.squeeze(1)?;
        Ok(candle_nn::ops::sigmoid(&diff)?
            .to_vec1::<f32>()?
            .into_iter()
            .map(f64::from)
            .collect())
    }

    /// Greedy descriptions for every candidate. Token-first: the chosen verdict token is fed first.
    fn describe_batch(
        &self,
        prompt_ids: &[u32],
        cache: Option<&PromptCache>,
        prefix: &Tensor,
        verdicts: &[bool],
        opts: &EvalOptions,
    ) -> Result<Vec<(String, Vec<u32>)>> {
        let n = prefix.dim(0)?;
        let start = if self.cfg.verdict == VerdictMode::TokenFirst {
            let ids: Vec<u32> = verdicts
                .iter()
                .map(|&positive| {
                    if positive {
                        self.verdict_ids[0]
                    } else {
                        self.verdict_ids[1]
                    }
                })
                .collect();
            let v = self
                .backbone
                .embed_tokens(&Tensor::from_vec(ids, (n, 1), &self.device)?)?;
            Tensor::cat(&[prefix, &v], 1)?
        } else {
            prefix.clone()
        };
        let cache = match (self.cfg.placement, cache) {
            (Placement::PromptFirst, Some(c)) => c,
            // Prefix-first (or no cache): run the whole sequence per candidate from an empty cache.
            _ => return self.describe_uncached(prompt_ids, &start, opts),
        };
        self.decode_after(cache, &start, opts)
    }

    /// Greedy decoding of n sequences whose first positions are `start`, after `cache`; returns each
    /// description and its token ids (decoding stops at EOS or a verdict token).
    fn decode_after(
        &self,
        cache: &PromptCache,
        start: &Tensor,
        opts: &EvalOptions,
    ) -> Result<Vec<(String, Vec<u32>)>> {
        let mut gen = opts.generation.clone();
        gen.max_new_tokens = gen.max_new_tokens.min(self.cfg.max_description_tokens + 1);
        gen.stop_tokens.extend(self.verdict_ids);
        let histories = vec![Vec::new(); start.dim(0)?];
        let out = generate(
            &self.backbone,
            cache,
            start,
            &histories,
            self.vocab.as_ref(),
            &gen,
        )?;
        Ok(out
            .tokens
            .into_iter()
            .map(|ids| (self.decode_description(&ids), ids))
            .collect())
    }

    fn describe_uncached(
        &self,
        prompt_ids: &[u32],
        start: &Tensor,
        opts: &EvalOptions,
    ) -> Result<Vec<(String, Vec<u32>)>> {
        // No shared prompt cache: hand the whole sequence, prompt included, to the decoder as its start
        // over an empty cache. Prefix-first: [prefix, prompt, verdict]; prompt-first: [prompt, prefix,
        // verdict].
        let n = start.dim(0)?;
        let prompt = self.backbone.embed_ids(prompt_ids)?;
        let prompt = prompt
            .broadcast_as((n, prompt.dim(1)?, prompt.dim(2)?))?
            .contiguous()?;
        let seq = match self.cfg.placement {
            Placement::PromptFirst => Tensor::cat(&[&prompt, start], 1)?,
            Placement::PrefixFirst => {
                let p = self.prefix_len();
                let (pre, verdict) = (
                    start.narrow(1, 0, p)?,
                    start.narrow(1, p, start.dim(1)? - p)?,
                );
                Tensor::cat(&[&pre, &prompt, &verdict], 1)?
            }
        };
        let empty = PromptCache::new(dillo_lm::KvCache::new());
        self.decode_after(&empty, &seq, opts)
    }

    fn prefix_len(&self) -> usize {
        match self.cfg.fusion {
            Fusion::Sum => 1,
            Fusion::Concat => 2,
        }
    }

    fn decode_description(&self, ids: &[u32]) -> String {
        let tok = self.backbone.tokenizer();
        let kept: Vec<u32> = ids
            .iter()
            .copied()
            .take_while(|i| !self.verdict_ids.contains(i) && *i != tok.eos_id())
            .collect();
        // A student continued from token-first training into `head` mode sometimes opens with the
        // ':' it learnt to write after the verdict token.
        tok.decode(&kept, true)
            .trim_start_matches(|c: char| c == ':' || c.is_whitespace())
            .trim_end()
            .to_string()
    }

    /// After-description mode: p(Positive) at the position after each candidate's description.
    fn verdict_after_descriptions(
        &self,
        prompt_ids: &[u32],
        cache: Option<&PromptCache>,
        prefix: &Tensor,
        descriptions: &[Option<(String, Vec<u32>)>],
    ) -> Result<Vec<f64>> {
        let mut out = Vec::with_capacity(descriptions.len());
        for (i, d) in descriptions.iter().enumerate() {
            let ids: Vec<u32> = d
                .as_ref()
                .map(|(_, ids)| {
                    ids.iter()
                        .copied()
                        .take_while(|t| {
                            !self.verdict_ids.contains(t)
                                && *t != self.backbone.tokenizer().eos_id()
                        })
                        .collect()
                })
                .unwrap_or_default();
            let pre = prefix.narrow(0, i, 1)?;
            let x = if ids.is_empty() {
                pre
            } else {
                Tensor::cat(&[&pre, &self.backbone.embed_ids(&ids)?], 1)?
            };
            let last = self.hidden_after_prompt(prompt_ids, cache, &x)?;
            out.extend(self.verdict_probabilities(&last)?);
        }
        Ok(out)
    }

    /// The description of one candidate (e.g. the one the steering loop selected).
    pub fn describe(
        &self,
        task: &str,
        latent: &[f32],
        chunk: &[f32],
        opts: &EvalOptions,
    ) -> Result<Prediction> {
        let mut o = opts.clone();
        o.describe = DescribeWhich::All;
        Ok(self
            .evaluate(task, latent, &[chunk.to_vec()], &o)?
            .swap_remove(0))
    }
}

#[cfg(test)]
mod tests {
    use super::task_prompt_text;
    use crate::{Example, Normalizer, Student, StudentConfig, VerdictMode};

    #[test]
    fn a_packed_batch_has_the_padded_batch_loss_and_gradients() {
        use candle_core::{DType, Device};
        let ex: Vec<Example> = [
            ("arm goes left", true),
            ("arm goes up and the ball rolls on to the goal", false),
            ("ball", true),
        ]
        .iter()
        .enumerate()
        .map(|(i, (d, p))| Example {
            task: "soccer-v3".into(),
            latent: (0..6).map(|j| ((i * 7 + j) as f32 * 0.37).sin()).collect(),
            chunk: (0..8).map(|j| ((i * 3 + j) as f32 * 0.91).cos()).collect(),
            description: d.to_string(),
            positive: *p,
            episode_id: i as u64,
            decision_index: 0,
        })
        .collect();
        for mode in [VerdictMode::TokenFirst, VerdictMode::AfterDescription] {
            let bb = dillo_lm::hf::random_backbone(
                &dillo_lm::GemmaConfig::tiny(),
                7,
                DType::F32,
                &Device::Cpu,
            )
            .unwrap();
            let cfg = StudentConfig {
                verdict: mode,
                lora_r: 4,
                lora_dropout: 0.0,
                ..StudentConfig::default()
            };
            let vocab = Student::description_vocab(&bb, ex.iter().map(|e| e.description.clone()));
            let s = Student::new(bb, cfg, Normalizer::fit(&ex).unwrap(), vocab).unwrap();
            let enc = s.encode_all(&ex).unwrap();
            let refs: Vec<_> = enc.iter().collect();
            let packed = s.loss_with(&refs, 1.0, 0.5, true).unwrap();
            let padded = s.loss_with(&refs, 1.0, 0.5, false).unwrap();
            assert_eq!(packed.tokens, padded.tokens);
            assert!(
                (packed.description - padded.description).abs() < 1e-5,
                "{mode:?}"
            );
            assert!((packed.verdict - padded.verdict).abs() < 1e-5, "{mode:?}");
            let (ga, gb) = (
                packed.total.backward().unwrap(),
                padded.total.backward().unwrap(),
            );
            for v in s.projector_vars() {
                let d = (ga.get(v.as_tensor()).unwrap() - gb.get(v.as_tensor()).unwrap())
                    .unwrap()
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                assert!(d < 1e-4, "{mode:?}: gradient differs by {d}");
            }
        }
    }

    #[test]
    fn task_prompts_name_the_instruction() {
        assert!(task_prompt_text("drawer-open-v3").starts_with("Task: open the drawer."));
        assert!(
            task_prompt_text("libero_object/pick_up_the_ketchup_and_place_it_in_the_basket")
                .starts_with("Task: pick up the ketchup and place it in the basket.")
        );
        assert!(task_prompt_text("reach-far").starts_with("Task: reach-far."));
    }
}
