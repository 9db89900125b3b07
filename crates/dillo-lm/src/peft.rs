//! LoRA on a [`Backbone`]: attach, list trainable variables, merge, and save/load in the PEFT layout
//! (`adapter_config.json` + `adapter_model.safetensors`, tensors named
//! `base_model.model.model.layers.N.self_attn.q_proj.lora_A.weight` (r, in) and `...lora_B.weight` (out, r)).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Tensor, Var};

use crate::error::{LmError, Result};
use crate::lora::{parse_peft_adapter_config, peft_adapter_config, rng, LoraAdapter, LoraConfig};
use crate::model::Backbone;

/// Default PEFT tensor-name prefix for a causal LM (`PeftModel` -> `Gemma3ForCausalLM` -> `model`).
pub const PEFT_PREFIX: &str = "base_model.model.model.";

fn module_path(proj: &str) -> &'static str {
    match proj {
        "q_proj" | "k_proj" | "v_proj" | "o_proj" => "self_attn",
        _ => "mlp",
    }
}

impl Backbone {
    /// Attaches fresh LoRA adapters (A random from `cfg.seed`, B zero) to the target projections of every
    /// layer, replacing existing ones. The base weights stay frozen.
    pub fn attach_lora(&mut self, cfg: &LoraConfig) -> Result<()> {
        cfg.validate()?;
        let mut r = rng(cfg.seed);
        for layer in self.layers.iter_mut() {
            for t in &cfg.target_modules {
                layer
                    .linear_mut(t)
                    .ok_or_else(|| LmError::Invalid(format!("no module {t}")))?
                    .attach(cfg, &mut r)?;
            }
        }
        self.lora_cfg = Some(cfg.clone());
        Ok(())
    }

    /// The LoRA configuration in use, if adapters are attached.
    pub fn lora_config(&self) -> Option<&LoraConfig> {
        self.lora_cfg.as_ref()
    }

    /// All LoRA variables (A and B of every adapted projection), in a fixed order.
    pub fn lora_vars(&self) -> Vec<Var> {
        let mut v = Vec::new();
        for l in self.layers.iter().flat_map(|layer| layer.linears()) {
            if let Some(l) = &l.lora {
                v.push(l.a.clone());
                v.push(l.b.clone());
            }
        }
        v
    }

    /// LoRA variables plus the added-token embedding rows (if any): everything trainable in the backbone.
    pub fn trainable_vars(&self) -> Vec<Var> {
        let mut v = self.lora_vars();
        if let Some(e) = &self.extra {
            v.push(e.clone());
        }
        v
    }

    /// [`Backbone::merge_lora`] for inference with the few-row int8 kernels: each merged projection
    /// that had an int8 copy gets an 8-bit copy of its merged weight
    /// ([`crate::lora::Linear::merge_requantized`]; not exact). The adapters are gone: for a model
    /// that only runs inference from here on.
    pub fn merge_lora_requantized(&mut self) -> Result<()> {
        self.merge_each(crate::lora::Linear::merge_requantized)
    }

    /// Folds all adapters into the base weights (for faster inference) and removes them.
    pub fn merge_lora(&mut self) -> Result<()> {
        self.merge_each(crate::lora::Linear::merge)
    }

    fn merge_each(&mut self, merge: impl Fn(&mut crate::lora::Linear) -> Result<()>) -> Result<()> {
        for l in self.linears_mut() {
            merge(l)?;
        }
        self.lora_cfg = None;
        Ok(())
    }

    /// The adapter tensors under PEFT names (prefix [`PEFT_PREFIX`]).
    pub fn lora_tensors(&self) -> HashMap<String, Tensor> {
        let mut m = HashMap::new();
        for (i, layer) in self.layers.iter().enumerate() {
            for t in crate::lora::ALL_TARGETS {
                if let Some(l) = layer.linear(t).and_then(|l| l.lora.as_ref()) {
                    let base = format!("{PEFT_PREFIX}layers.{i}.{}.{t}", module_path(t));
                    m.insert(format!("{base}.lora_A.weight"), l.a.as_tensor().detach());
                    m.insert(format!("{base}.lora_B.weight"), l.b.as_tensor().detach());
                }
            }
        }
        m
    }

    /// Saves the adapters in the PEFT layout into `dir` (created if needed).
    pub fn save_lora(&self, dir: &Path) -> Result<()> {
        let cfg = self
            .lora_cfg
            .as_ref()
            .ok_or_else(|| LmError::Invalid("no LoRA adapters attached".into()))?;
        std::fs::create_dir_all(dir).map_err(|e| LmError::io(dir, e))?;
        let p = dir.join("adapter_config.json");
        let j = peft_adapter_config(cfg, &self.info.name);
        std::fs::write(&p, serde_json::to_string_pretty(&j).unwrap())
            .map_err(|e| LmError::io(&p, e))?;
        candle_core::safetensors::save(
            &self.lora_tensors(),
            dir.join("adapter_model.safetensors"),
        )?;
        Ok(())
    }

    /// Loads PEFT adapters from `dir` (any name prefix before `layers.N.`), replacing existing ones.
    pub fn load_lora(&mut self, dir: &Path) -> Result<()> {
        let p = dir.join("adapter_config.json");
        let s = std::fs::read_to_string(&p).map_err(|e| LmError::io(&p, e))?;
        let cfg = parse_peft_adapter_config(&s)?;
        let tensors =
            candle_core::safetensors::load(dir.join("adapter_model.safetensors"), &self.device)?;
        let mut found: HashMap<(usize, String), (Option<Tensor>, Option<Tensor>)> = HashMap::new();
        for (name, t) in tensors {
            let Some(pos) = name.find("layers.") else {
                continue;
            };
            let parts: Vec<&str> = name[pos..].split('.').collect();
            // layers N module proj lora_X weight
            if parts.len() < 6 {
                continue;
            }
            let Ok(i) = parts[1].parse::<usize>() else {
                continue;
            };
            let e = found.entry((i, parts[3].to_string())).or_default();
            match parts[4] {
                "lora_A" => e.0 = Some(t),
                "lora_B" => e.1 = Some(t),
                _ => {}
            }
        }
        if found.is_empty() {
            return Err(LmError::Format(
                "adapter_model.safetensors has no LoRA tensors".into(),
            ));
        }
        let dtype = self.dtype;
        for ((i, proj), (a, b)) in found {
            let (Some(a), Some(b)) = (a, b) else {
                return Err(LmError::Format(format!(
                    "layer {i} {proj}: lora_A or lora_B missing"
                )));
            };
            let layer = self.layers.get_mut(i).ok_or_else(|| {
                LmError::Format(format!("adapter for layer {i}, model has fewer"))
            })?;
            let lin = layer
                .linear_mut(&proj)
                .ok_or_else(|| LmError::Format(format!("unknown module {proj}")))?;
            let (out, inp) = lin.weight.dims2()?;
            if a.dims() != [cfg.r, inp] || b.dims() != [out, cfg.r] {
                return Err(LmError::Format(format!(
                    "layer {i} {proj}: adapter shapes {:?} {:?} do not fit ({out}, {inp}) with r {}",
                    a.dims(),
                    b.dims(),
                    cfg.r
                )));
            }
            lin.lora = Some(LoraAdapter {
                a: Var::from_tensor(&a.to_dtype(dtype)?)?,
                b: Var::from_tensor(&b.to_dtype(dtype)?)?,
                scale: cfg.scale(),
                dropout: cfg.dropout,
            });
        }
        self.lora_cfg = Some(cfg);
        Ok(())
    }
}
