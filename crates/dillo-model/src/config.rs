//! Student and training configuration (TOML for `dillo train --config FILE`). Every field has a
//! default; a config file only needs the fields it changes.
use serde::{Deserialize, Serialize};

use crate::{ModelError, Result};

/// Shape of a projector.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ProjectorKind {
    /// One Linear layer (the paper).
    Linear,
    /// Linear, GELU, Linear, LayerNorm (the authors' code default).
    Mlp2xGelu,
}

/// How the latent and action tokens are combined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Fusion {
    /// `P_z(z) + P_a(a)`: one prefix token (the authors' default).
    Sum,
    /// `[P_z(z), P_a(a)]`: two prefix tokens.
    Concat,
}

/// Where the prefix goes relative to the task prompt.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Placement {
    /// `[TASK PROMPT] [prefix]` (the paper): the prompt's KV cache is shared by every candidate.
    PromptFirst,
    /// `[prefix] [TASK PROMPT]` (the authors' code): no sharing, every candidate runs the prompt.
    PrefixFirst,
}

/// How the verdict is produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum VerdictMode {
    /// A verdict token right after the prefix, then the description (one batched forward per verdict).
    TokenFirst,
    /// The description first, then the verdict token (the paper's order).
    AfterDescription,
    /// LayerNorm + Linear on the mean of the prefix (the authors' released stage 3; no LLM pass).
    Head,
}

/// The student's architecture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StudentConfig {
    /// Backbone: a `.gguf` file or a Hugging Face directory; empty = Gemma-3 270M from the cache.
    pub backbone: String,
    /// Projector shape. Default `mlp2x_gelu`.
    pub projector: ProjectorKind,
    /// Fusion of the two tokens. Default `sum`.
    pub fusion: Fusion,
    /// Prefix placement. Default `prompt-first`.
    pub placement: Placement,
    /// Verdict mode. Default `token-first`.
    pub verdict: VerdictMode,
    /// LoRA rank. Default 16.
    pub lora_r: usize,
    /// LoRA alpha. Default 32.
    pub lora_alpha: f64,
    /// LoRA dropout. Default 0.05.
    pub lora_dropout: f64,
    /// LoRA target modules. Default all seven projections.
    pub lora_targets: Vec<String>,
    /// Longest description (tokens) kept in training and generated at inference. Default 64
    /// (the authors generate up to 128; MetaWorld descriptions are 1-3 short sentences).
    pub max_description_tokens: usize,
    /// Restrict the output vocabulary to the tokens of the training descriptions (much cheaper loss and
    /// decoding on CPU). Default true.
    pub restricted_vocab: bool,
    /// Seed of the initialisation. Default 42.
    pub seed: u64,
}

impl Default for StudentConfig {
    fn default() -> Self {
        Self {
            backbone: String::new(),
            projector: ProjectorKind::Mlp2xGelu,
            fusion: Fusion::Sum,
            placement: Placement::PromptFirst,
            verdict: VerdictMode::TokenFirst,
            lora_r: 16,
            lora_alpha: 32.0,
            lora_dropout: 0.05,
            lora_targets: dillo_lm::lora::ALL_TARGETS.map(String::from).to_vec(),
            max_description_tokens: 64,
            restricted_vocab: true,
            seed: 42,
        }
    }
}

/// One stage of the curriculum.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StageConfig {
    /// Epochs over the training split (0 skips the stage). Defaults: 3 each (the authors).
    pub epochs: f64,
    /// Peak learning rate. Default 2e-4 (stage 1: 1e-3, projectors only).
    pub lr: f64,
}

/// Training settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// The student's architecture.
    pub student: StudentConfig,
    /// Dataset folder.
    pub data: String,
    /// Annotation set under `annotations/`. Default `geometric`.
    pub annotations: String,
    /// Output folder (checkpoints, log).
    pub out: String,
    /// Start from this student checkpoint instead of a fresh student (projectors, LoRA, normaliser,
    /// vocabulary; its architecture wins over `[student]`, except the verdict mode, which is taken
    /// from `[student]`). With `stage1` and `stage2` at 0 epochs this continues a stage-2
    /// checkpoint into stage 3 with any verdict mode. Default empty (fresh student).
    pub init_from: String,
    /// Stage 1: projector alignment (LM frozen).
    pub stage1: StageConfig,
    /// Stage 2: description distillation (LoRA + projectors).
    pub stage2: StageConfig,
    /// Stage 3: verdict optimisation (`L = w_desc L_desc + lambda L_verdict`).
    pub stage3: StageConfig,
    /// Weight of the description loss in stage 3 (0 = the "verdict only" ablation). Default 1.
    pub desc_weight: f64,
    /// lambda, weight of the verdict loss. Default 1.
    pub verdict_weight: f64,
    /// Examples per optimiser step. Default 8.
    pub batch_size: usize,
    /// Micro-batches accumulated per step (the micro-batch is batch_size / accumulation). Default 1.
    pub grad_accumulation: usize,
    /// AdamW weight decay. Default 0.01.
    pub weight_decay: f64,
    /// Fraction of a stage's steps with linear warm-up, then cosine decay. Default 0.1.
    pub warmup_ratio: f64,
    /// Cap on training examples (0 = all). Default 0.
    pub max_train_examples: usize,
    /// Cap on validation examples evaluated each epoch (0 = all). Default 64.
    pub max_val_examples: usize,
    /// Save a resumable checkpoint every this many steps. Default 50.
    pub checkpoint_every: usize,
    /// CPU threads (0 = $DILLO_THREADS or 2).
    pub threads: usize,
    /// Shuffling seed. Default 42.
    pub seed: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            student: StudentConfig::default(),
            data: String::new(),
            annotations: "geometric".into(),
            out: "runs/student".into(),
            init_from: String::new(),
            stage1: StageConfig {
                epochs: 3.0,
                lr: 1e-3,
            },
            stage2: StageConfig {
                epochs: 3.0,
                lr: 2e-4,
            },
            stage3: StageConfig {
                epochs: 3.0,
                lr: 2e-4,
            },
            desc_weight: 1.0,
            verdict_weight: 1.0,
            batch_size: 8,
            grad_accumulation: 1,
            weight_decay: 0.01,
            warmup_ratio: 0.1,
            max_train_examples: 0,
            max_val_examples: 64,
            checkpoint_every: 50,
            threads: 0,
            seed: 42,
        }
    }
}

impl Default for StageConfig {
    fn default() -> Self {
        Self {
            epochs: 3.0,
            lr: 2e-4,
        }
    }
}

impl TrainConfig {
    /// Parse a TOML file's text.
    pub fn from_toml(text: &str) -> Result<Self> {
        let cfg: Self = toml::from_str(text).map_err(|e| ModelError::Config(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The configuration as TOML (every field; `TrainConfig::default().to_toml()` is the full
    /// default configuration, which [`TrainConfig::from_toml`] reads back unchanged).
    pub fn to_toml(&self) -> Result<String> {
        toml::to_string(self).map_err(|e| ModelError::Config(e.to_string()))
    }

    /// Check ranges.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(ModelError::Config(m));
        if self.batch_size == 0
            || self.grad_accumulation == 0
            || self.batch_size % self.grad_accumulation != 0
        {
            return bad(format!(
                "batch_size ({}) must be a positive multiple of grad_accumulation ({})",
                self.batch_size, self.grad_accumulation
            ));
        }
        for (name, s) in [
            ("stage1", &self.stage1),
            ("stage2", &self.stage2),
            ("stage3", &self.stage3),
        ] {
            if !(s.epochs.is_finite() && s.epochs >= 0.0) {
                return bad(format!(
                    "{name}.epochs = {}: must be finite and >= 0",
                    s.epochs
                ));
            }
            if !(s.lr.is_finite() && s.lr > 0.0) {
                return bad(format!("{name}.lr = {}: must be finite and > 0", s.lr));
            }
        }
        for (name, w) in [
            ("desc_weight", self.desc_weight),
            ("verdict_weight", self.verdict_weight),
            ("weight_decay", self.weight_decay),
        ] {
            if !(w.is_finite() && w >= 0.0) {
                return bad(format!("{name} = {w}: must be finite and >= 0"));
            }
        }
        if self.stage3.epochs > 0.0 && self.desc_weight + self.verdict_weight == 0.0 {
            return bad(
                "desc_weight and verdict_weight are both 0: stage 3 would learn nothing".into(),
            );
        }
        if !(0.0..1.0).contains(&self.warmup_ratio) {
            return bad(format!(
                "warmup_ratio = {}: must be in [0, 1)",
                self.warmup_ratio
            ));
        }
        let st = &self.student;
        if st.lora_r == 0 {
            return bad("lora_r must be at least 1".into());
        }
        if !(st.lora_alpha.is_finite() && st.lora_alpha > 0.0) {
            return bad(format!(
                "lora_alpha = {}: must be finite and > 0",
                st.lora_alpha
            ));
        }
        if !(0.0..1.0).contains(&st.lora_dropout) {
            return bad(format!(
                "lora_dropout = {}: must be in [0, 1)",
                st.lora_dropout
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_partial_toml_keeps_the_defaults() {
        let cfg = TrainConfig::from_toml(
            "data = \"d\"\nbatch_size = 4\n[student]\nverdict = \"head\"\nfusion = \"concat\"\n[stage2]\nepochs = 1.5\n",
        )
        .unwrap();
        assert_eq!(cfg.batch_size, 4);
        assert_eq!(cfg.student.verdict, VerdictMode::Head);
        assert_eq!(cfg.student.fusion, Fusion::Concat);
        assert_eq!(cfg.student.lora_r, 16);
        assert_eq!(cfg.stage2.epochs, 1.5);
        assert_eq!(cfg.stage2.lr, 2e-4);
        assert_eq!(cfg.stage1.lr, 1e-3);
    }

    #[test]
    fn the_default_config_prints_every_field_and_reads_back_unchanged() {
        let text = TrainConfig::default().to_toml().unwrap();
        for field in [
            "verdict_weight",
            "[stage3]",
            "[student]",
            "lora_targets",
            "seed",
        ] {
            assert!(text.contains(field), "{field} missing from:\n{text}");
        }
        assert_eq!(
            TrainConfig::from_toml(&text).unwrap(),
            TrainConfig::default()
        );
    }

    #[test]
    fn non_finite_and_out_of_range_values_are_refused_before_any_work() {
        for (toml, field) in [
            ("verdict_weight = nan\n", "verdict_weight"),
            ("desc_weight = -1.0\n", "desc_weight"),
            ("weight_decay = inf\n", "weight_decay"),
            ("[stage3]\nepochs = inf\n", "stage3.epochs"),
            ("[stage1]\nepochs = nan\n", "stage1.epochs"),
            ("[stage2]\nlr = inf\n", "stage2.lr"),
            ("warmup_ratio = nan\n", "warmup_ratio"),
            ("[student]\nlora_dropout = 1.0\n", "lora_dropout"),
            ("[student]\nlora_alpha = nan\n", "lora_alpha"),
            ("desc_weight = 0.0\nverdict_weight = 0.0\n", "both 0"),
        ] {
            let e = TrainConfig::from_toml(toml).unwrap_err().to_string();
            assert!(e.contains(field), "{toml:?}: {e}");
        }
    }

    #[test]
    fn bad_configs_are_refused_with_the_field_named() {
        let e = TrainConfig::from_toml("batch_size = 6\ngrad_accumulation = 4\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("grad_accumulation"), "{e}");
        let e = TrainConfig::from_toml("bacth_size = 6\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("bacth_size"), "{e}");
        let e = TrainConfig::from_toml("[student]\nverdict = \"later\"\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("later"), "{e}");
    }

    #[test]
    fn the_shipped_example_config_parses() {
        let cfg =
            TrainConfig::from_toml(include_str!("../../../configs/student-drawer.toml")).unwrap();
        assert_eq!(cfg.student.verdict, VerdictMode::TokenFirst);
        assert_eq!(cfg.stage1.lr, 1e-3);
        assert_eq!(cfg.checkpoint_every, 50);
    }

    #[test]
    fn the_configs_of_the_recorded_runs_parse() {
        let head =
            TrainConfig::from_toml(include_str!("../../../configs/student-drawer-head.toml"))
                .unwrap();
        assert_eq!(head.student.verdict, VerdictMode::Head);
        assert_eq!((head.desc_weight, head.stage1.epochs), (0.0, 0.0));
        assert!(!head.init_from.is_empty());
        let after = TrainConfig::from_toml(include_str!(
            "../../../configs/student-drawer-after-description.toml"
        ))
        .unwrap();
        assert_eq!(after.student.verdict, VerdictMode::AfterDescription);
        let main = TrainConfig::from_toml(include_str!(
            "../../../configs/student-drawer-token-first.toml"
        ))
        .unwrap();
        assert_eq!(main.max_train_examples, 960);
        let libero =
            TrainConfig::from_toml(include_str!("../../../configs/student-libero.toml")).unwrap();
        assert_eq!(libero.student.verdict, VerdictMode::TokenFirst);
        assert_eq!(libero.max_train_examples, 240);
        for cfg in [
            include_str!("../../../configs/student-sweep-head.toml"),
            include_str!("../../../configs/student-soccer-head.toml"),
            include_str!("../../../configs/student-libero-head.toml"),
        ] {
            let c = TrainConfig::from_toml(cfg).unwrap();
            assert_eq!(c.student.verdict, VerdictMode::Head);
            assert!(c.init_from.is_empty() && c.stage3.epochs == 3.0);
        }
    }
}
