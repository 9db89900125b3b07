//! Linear layers with an optional LoRA adapter, and the PEFT-compatible adapter file layout.
//!
//! `y = x W^T + (dropout(x) A^T B^T) * alpha / r`, with `W` (out, in) frozen, `A` (r, in) initialised
//! uniformly in ±1/sqrt(in) (PEFT's kaiming-uniform with a = sqrt(5)), `B` (out, r) zero-initialised.

use candle_core::quantized::{GgmlDType, QMatMul, QTensor};
use candle_core::{DType, Module, Tensor, Var};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::error::{LmError, Result};
use crate::kernels::Int8Weight;
use crate::ops::frozen_linear_packed;

/// Names of the projections LoRA can target (PEFT `target_modules`).
pub const ALL_TARGETS: [&str; 7] = [
    "q_proj",
    "k_proj",
    "v_proj",
    "o_proj",
    "gate_proj",
    "up_proj",
    "down_proj",
];

/// LoRA hyper-parameters (defaults: the DILLO code's r = 16, alpha = 32, dropout 0.05, all seven
/// projections, seed 0).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoraConfig {
    /// Rank r (default 16).
    pub r: usize,
    /// Scaling numerator alpha; the update is scaled by alpha / r (default 32).
    pub alpha: f64,
    /// Dropout on the adapter input during training (default 0.05).
    pub dropout: f64,
    /// Targeted projections, PEFT names (default all of [`ALL_TARGETS`]).
    pub target_modules: Vec<String>,
    /// Seed of the A initialisation (default 0).
    pub seed: u64,
}

impl Default for LoraConfig {
    fn default() -> Self {
        LoraConfig {
            r: 16,
            alpha: 32.0,
            dropout: 0.05,
            target_modules: ALL_TARGETS.iter().map(|s| s.to_string()).collect(),
            seed: 0,
        }
    }
}

impl LoraConfig {
    /// Checks the target names.
    pub fn validate(&self) -> Result<()> {
        if self.r == 0 {
            return Err(LmError::Invalid("LoRA rank must be > 0".into()));
        }
        for t in &self.target_modules {
            if !ALL_TARGETS.contains(&t.as_str()) {
                return Err(LmError::Invalid(format!("unknown LoRA target module {t}")));
            }
        }
        Ok(())
    }
    /// alpha / r.
    pub fn scale(&self) -> f64 {
        self.alpha / self.r as f64
    }
}

/// A LoRA adapter on one linear layer.
#[derive(Debug, Clone)]
pub struct LoraAdapter {
    /// Down projection A, (r, in), trainable.
    pub a: Var,
    /// Up projection B, (out, r), trainable.
    pub b: Var,
    /// alpha / r.
    pub scale: f64,
    /// Dropout probability applied to the input in training mode.
    pub dropout: f64,
}

/// A bias-free linear layer with a frozen base weight and an optional LoRA adapter.
#[derive(Debug, Clone)]
pub struct Linear {
    /// Frozen base weight, (out, in).
    pub weight: Tensor,
    /// Optional adapter.
    pub lora: Option<LoraAdapter>,
    /// Optional quantized copy of `weight`, used for inference (inputs outside autograd, f32).
    pub quantized: Option<QMatMul>,
    /// Optional exact int8 copy of `weight` (from the GGUF blocks), used for inputs with few rows.
    pub packed: Option<std::sync::Arc<Int8Weight>>,
    /// Round the inputs of inference passes to int8 before the `packed` kernel
    /// ([`crate::kernels::matmul_t_q8`]: faster, not exact). Default false; see
    /// [`crate::Backbone::set_int8_inputs`].
    pub int8_inputs: bool,
}

impl Linear {
    /// A linear layer without adapter.
    pub fn new(weight: Tensor) -> Self {
        Linear {
            weight,
            lora: None,
            quantized: None,
            packed: None,
            int8_inputs: false,
        }
    }

    /// Keeps a quantized copy of the base weight (e.g. Q8_0) for inference.
    pub fn quantize(&mut self, dtype: GgmlDType) -> Result<()> {
        let q = QTensor::quantize(&self.weight.to_dtype(DType::F32)?, dtype)?;
        self.quantized = Some(QMatMul::from_qtensor(q)?);
        Ok(())
    }

    /// The base projection `x W^T`, through the quantized copy when there is one and `x` is an f32 tensor
    /// outside autograd.
    pub fn base_forward(&self, x: &Tensor) -> Result<Tensor> {
        match &self.quantized {
            Some(q) if !x.track_op() && x.dtype() == DType::F32 => quantized_linear(q, x),
            _ => frozen_linear_packed(x, &self.weight, self.packed.as_ref(), self.int8_inputs),
        }
    }

    /// `x`: (..., in) -> (..., out). Dropout of the adapter input only when `train` is true.
    /// On the CPU in f32 the whole projection is one fused graph node ([`crate::ops::lora_linear`]).
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let Some(l) = &self.lora else {
            return self.base_forward(x);
        };
        let dropout = if train { l.dropout as f32 } else { 0.0 };
        if let Some(y) = crate::ops::lora_linear(
            x,
            &self.weight,
            self.packed.as_ref(),
            l.a.as_tensor(),
            l.b.as_tensor(),
            l.scale,
            dropout,
        )? {
            return Ok(y);
        }
        let y = self.base_forward(x)?;
        let xd = if train && l.dropout > 0.0 {
            crate::ops::dropout(x, l.dropout as f32)?
        } else {
            x.clone()
        };
        let h = xd.broadcast_matmul(&l.a.as_tensor().t()?)?;
        let h = h.broadcast_matmul(&l.b.as_tensor().t()?)?;
        Ok((y + (h * l.scale)?)?)
    }

    /// Inference forward outside autograd: the adapter's variables are detached, so nothing downstream
    /// tracks a graph (and the few-row kernels apply to the adapter too). Same values as
    /// `forward(x, false)` up to float rounding.
    pub fn forward_no_grad(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.base_forward(x)?;
        let Some(l) = &self.lora else {
            return Ok(y);
        };
        let h = frozen_linear_packed(x, &l.a.as_tensor().detach(), None, false)?;
        let h = frozen_linear_packed(&h, &l.b.as_tensor().detach(), None, false)?;
        Ok((y + (h * l.scale)?)?)
    }

    /// Attaches a fresh adapter (A random, B zero).
    pub fn attach(&mut self, cfg: &LoraConfig, rng: &mut rand::rngs::StdRng) -> Result<()> {
        let (out, inp) = self.weight.dims2()?;
        let dev = self.weight.device();
        let dt = self.weight.dtype();
        let bound = 1.0 / (inp as f64).sqrt();
        let a: Vec<f64> = (0..cfg.r * inp)
            .map(|_| rng.gen_range(-bound..bound))
            .collect();
        let a = Tensor::from_vec(a, (cfg.r, inp), dev)?.to_dtype(dt)?;
        let b = Tensor::zeros((out, cfg.r), dt, dev)?;
        self.lora = Some(LoraAdapter {
            a: Var::from_tensor(&a)?,
            b: Var::from_tensor(&b)?,
            scale: cfg.scale(),
            dropout: cfg.dropout,
        });
        Ok(())
    }

    /// [`Linear::merge`], then, where the layer had an int8 copy for the few-row kernels, an 8-bit
    /// copy of the merged weight ([`Int8Weight::quantize_f32`]; not exact), so that inference keeps
    /// those kernels and loses the adapter's two extra matmuls.
    pub fn merge_requantized(&mut self) -> Result<()> {
        if self.lora.is_none() {
            return Ok(());
        }
        let had_packed = self.packed.is_some();
        self.merge()?;
        if had_packed && self.weight.dtype() == DType::F32 && self.weight.device().is_cpu() {
            let (n, k) = self.weight.dims2()?;
            let w: Vec<f32> = self.weight.flatten_all()?.to_vec1()?;
            self.packed = Int8Weight::quantize_f32(&w, n, k).map(std::sync::Arc::new);
        }
        Ok(())
    }

    /// Folds the adapter into the base weight (`W += scale * B A`) and removes it.
    pub fn merge(&mut self) -> Result<()> {
        if let Some(l) = self.lora.take() {
            let delta = (l.b.as_tensor().matmul(l.a.as_tensor())? * l.scale)?;
            self.weight = (&self.weight + delta)?.detach();
            // the exact int8 copy no longer matches the merged weight
            self.packed = None;
            if let Some(q) = &self.quantized {
                let dtype = match q {
                    QMatMul::QTensor(t) => t.dtype(),
                    _ => GgmlDType::F32,
                };
                self.quantize(dtype)?;
            }
        }
        Ok(())
    }
}

/// `x W^T` through a quantized matrix; `x`: (..., in) f32 -> (..., out).
pub fn quantized_linear(q: &QMatMul, x: &Tensor) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let inp = *dims.last().expect("rank >= 1");
    let rows: usize = dims[..dims.len() - 1].iter().product();
    let y = q.forward(&x.reshape((rows, inp))?.contiguous()?)?;
    let mut out = dims;
    *out.last_mut().unwrap() = y.dim(1)?;
    Ok(y.reshape(out)?)
}

/// Builds a seeded RNG for adapter initialisation.
pub fn rng(seed: u64) -> rand::rngs::StdRng {
    rand::rngs::StdRng::seed_from_u64(seed)
}

/// The PEFT `adapter_config.json` written next to `adapter_model.safetensors`.
pub fn peft_adapter_config(cfg: &LoraConfig, base_model: &str) -> serde_json::Value {
    serde_json::json!({
        "peft_type": "LORA",
        "task_type": "CAUSAL_LM",
        "base_model_name_or_path": base_model,
        "r": cfg.r,
        "lora_alpha": cfg.alpha,
        "lora_dropout": cfg.dropout,
        "target_modules": cfg.target_modules,
        "bias": "none",
        "fan_in_fan_out": false,
        "inference_mode": true,
        "init_lora_weights": true,
        "use_rslora": false,
        "use_dora": false,
        "modules_to_save": null,
        "revision": null
    })
}

/// Parses a PEFT `adapter_config.json`.
pub fn parse_peft_adapter_config(s: &str) -> Result<LoraConfig> {
    let v: serde_json::Value = serde_json::from_str(s)
        .map_err(|e| LmError::Format(format!("adapter_config.json: {e}")))?;
    let bad = |m: &str| LmError::Format(format!("adapter_config.json: {m}"));
    if v.get("peft_type")
        .and_then(|x| x.as_str())
        .unwrap_or("LORA")
        != "LORA"
    {
        return Err(bad("peft_type is not LORA"));
    }
    let r = v
        .get("r")
        .and_then(|x| x.as_u64())
        .ok_or_else(|| bad("r"))? as usize;
    let alpha = v
        .get("lora_alpha")
        .and_then(|x| x.as_f64())
        .unwrap_or(r as f64);
    let dropout = v
        .get("lora_dropout")
        .and_then(|x| x.as_f64())
        .unwrap_or(0.0);
    let target_modules = match v.get("target_modules") {
        Some(serde_json::Value::Array(a)) => a
            .iter()
            .filter_map(|x| x.as_str().map(|s| s.to_string()))
            .collect(),
        Some(serde_json::Value::String(s)) if s == "all-linear" => {
            ALL_TARGETS.iter().map(|s| s.to_string()).collect()
        }
        _ => return Err(bad("target_modules")),
    };
    let cfg = LoraConfig {
        r,
        alpha,
        dropout,
        target_modules,
        seed: 0,
    };
    cfg.validate()?;
    Ok(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::frozen_linear;
    use crate::ops::tests::grad_check;
    use candle_core::Device;

    #[test]
    fn lora_gradients_match_finite_differences() {
        let dev = Device::Cpu;
        let w = Tensor::randn(0f64, 1.0, (4, 6), &dev).unwrap();
        let mut lin = Linear::new(w);
        let cfg = LoraConfig {
            r: 2,
            dropout: 0.0,
            ..Default::default()
        };
        lin.attach(&cfg, &mut rng(1)).unwrap();
        // make B non-zero so the gradient wrt A is not trivially zero
        let l = lin.lora.as_ref().unwrap();
        l.b.set(&Tensor::randn(0f64, 1.0, (4, 2), &dev).unwrap())
            .unwrap();
        let x = Tensor::randn(0f64, 1.0, (3, 6), &dev).unwrap();
        let wsum = Tensor::randn(0f64, 1.0, (3, 4), &dev).unwrap();
        // gradient wrt the input
        let lin2 = lin.clone();
        grad_check(
            &x,
            &|x| Ok((lin2.forward(x, false)? * &wsum)?.sum_all()?),
            18,
        );
        // gradient wrt A
        let a0 = l.a.as_tensor().copy().unwrap();
        let b = l.b.as_tensor().copy().unwrap();
        let base = lin.weight.clone();
        let f = |a: &Tensor| -> Result<Tensor> {
            let y = frozen_linear(&x, &base)?;
            let h = x.matmul(&a.t()?)?.matmul(&b.t()?)?;
            Ok(((y + (h * cfg.scale())?)? * &wsum)?.sum_all()?)
        };
        grad_check(&a0, &f, 12);
    }

    #[test]
    fn merge_keeps_outputs() {
        let dev = Device::Cpu;
        let w = Tensor::randn(0f64, 1.0, (5, 3), &dev).unwrap();
        let mut lin = Linear::new(w);
        lin.attach(
            &LoraConfig {
                r: 2,
                ..Default::default()
            },
            &mut rng(2),
        )
        .unwrap();
        lin.lora
            .as_ref()
            .unwrap()
            .b
            .set(&Tensor::randn(0f64, 1.0, (5, 2), &dev).unwrap())
            .unwrap();
        let x = Tensor::randn(0f64, 1.0, (4, 3), &dev).unwrap();
        let y0 = lin.forward(&x, false).unwrap();
        lin.merge().unwrap();
        assert!(lin.lora.is_none());
        let y1 = lin.forward(&x, false).unwrap();
        let d = (y0 - y1).unwrap().abs().unwrap().max_all().unwrap();
        assert!(d.to_scalar::<f64>().unwrap() < 1e-10);
    }

    #[test]
    fn merge_requantized_keeps_outputs_within_the_rounding_and_the_int8_kernel() {
        let dev = Device::Cpu;
        let (n, k) = (6, 64);
        let w = Tensor::randn(0f32, 1.0, (n, k), &dev).unwrap();
        let wv: Vec<f32> = w.flatten_all().unwrap().to_vec1().unwrap();
        let mut lin = Linear::new(w);
        // an int8 copy as a GGUF backbone has one (here exact only up to its own rounding)
        lin.packed = Int8Weight::quantize_f32(&wv, n, k).map(std::sync::Arc::new);
        let exact: Vec<f32> = (0..n * k)
            .map(|i| lin.packed.as_ref().unwrap().value(i))
            .collect();
        lin.weight = Tensor::from_vec(exact, (n, k), &dev).unwrap();
        lin.attach(
            &LoraConfig {
                r: 2,
                ..Default::default()
            },
            &mut rng(3),
        )
        .unwrap();
        let b = (Tensor::randn(0f32, 1.0, (n, 2), &dev).unwrap() * 0.1).unwrap();
        lin.lora.as_ref().unwrap().b.set(&b).unwrap();
        let x = Tensor::randn(0f32, 1.0, (3, k), &dev).unwrap();
        let y0 = lin.forward_no_grad(&x).unwrap();
        // without an int8 copy to begin with, no copy is made
        let mut plain = lin.clone();
        plain.packed = None;
        plain.merge_requantized().unwrap();
        assert!(plain.packed.is_none() && plain.lora.is_none());
        lin.merge_requantized().unwrap();
        assert!(lin.lora.is_none());
        let p = lin
            .packed
            .as_ref()
            .expect("an 8-bit copy of the merged weight");
        assert_eq!((p.n, p.k, p.block), (n, k, 32));
        let y1: Vec<f32> = lin
            .forward_no_grad(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let y0: Vec<f32> = y0.flatten_all().unwrap().to_vec1().unwrap();
        let xv: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        let merged: Vec<f32> = lin.weight.flatten_all().unwrap().to_vec1().unwrap();
        for r in 0..3 {
            for o in 0..n {
                // each weight moved by at most half a step of its block
                let bound: f32 = (0..k)
                    .map(|i| 0.5 * p.scale[(o * k + i) / 32] * xv[r * k + i].abs())
                    .sum();
                let (a, e) = (y1[r * n + o], y0[r * n + o]);
                assert!(
                    (a - e).abs() <= bound * 1.001 + 1e-4,
                    "{a} vs {e} (bound {bound})"
                );
                let direct: f32 = (0..k).map(|i| merged[o * k + i] * xv[r * k + i]).sum();
                assert!((direct - e).abs() < 1e-3 * (1.0 + e.abs()), "merge itself");
            }
        }
    }

    #[test]
    fn peft_config_roundtrip() {
        let c = LoraConfig {
            r: 8,
            alpha: 16.0,
            dropout: 0.1,
            target_modules: vec!["q_proj".into(), "v_proj".into()],
            seed: 0,
        };
        let j = peft_adapter_config(&c, "gemma-3-270m").to_string();
        assert_eq!(parse_peft_adapter_config(&j).unwrap(), c);
        assert!(parse_peft_adapter_config(r#"{"r":4,"target_modules":["bogus"]}"#).is_err());
    }
}
