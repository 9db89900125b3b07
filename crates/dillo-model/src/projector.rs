//! Projectors `P_z`, `P_a` into the backbone's embedding space, and the verdict head. Built from
//! candle `Var`s with differentiable ops only (matmul, GELU, a hand-written LayerNorm).
use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, Var, D};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::ProjectorKind;
use crate::{ModelError, Result};

fn init(rows: usize, cols: usize, rng: &mut ChaCha8Rng, dev: &Device) -> Result<Var> {
    // Uniform(-1/sqrt(cols), 1/sqrt(cols)), as torch.nn.Linear.
    let bound = 1.0 / (cols as f64).sqrt();
    let v: Vec<f32> = (0..rows * cols)
        .map(|_| rng.gen_range(-bound..bound) as f32)
        .collect();
    Ok(Var::from_tensor(&Tensor::from_vec(v, (rows, cols), dev)?)?)
}

fn filled(n: usize, value: f32, dev: &Device) -> Result<Var> {
    Ok(Var::from_tensor(&Tensor::full(value, n, dev)?)?)
}

/// `y = x W^T + b`: x (n, in), W (out, in), b (out).
fn linear(x: &Tensor, w: &Var, b: &Var) -> Result<Tensor> {
    Ok(x.matmul(&w.as_tensor().t()?)?
        .broadcast_add(b.as_tensor())?)
}

/// LayerNorm over the last dimension with learned scale and shift (eps 1e-5).
pub fn layer_norm(x: &Tensor, gamma: &Var, beta: &Var) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let centred = x.broadcast_sub(&mean)?;
    let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
    let normed = centred.broadcast_div(&(var + 1e-5)?.sqrt()?)?;
    Ok(normed
        .broadcast_mul(gamma.as_tensor())?
        .broadcast_add(beta.as_tensor())?)
}

/// A projector from `input` values to `hidden`.
pub struct Projector {
    kind: ProjectorKind,
    input: usize,
    params: Vec<(String, Var)>,
}

impl Projector {
    /// Fresh weights.
    pub fn new(
        kind: ProjectorKind,
        input: usize,
        hidden: usize,
        seed: u64,
        dev: &Device,
    ) -> Result<Self> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut params = vec![
            (
                "fc1.weight".to_string(),
                init(hidden, input, &mut rng, dev)?,
            ),
            ("fc1.bias".to_string(), filled(hidden, 0.0, dev)?),
        ];
        if kind == ProjectorKind::Mlp2xGelu {
            params.push(("fc2.weight".into(), init(hidden, hidden, &mut rng, dev)?));
            params.push(("fc2.bias".into(), filled(hidden, 0.0, dev)?));
            params.push(("norm.weight".into(), filled(hidden, 1.0, dev)?));
            params.push(("norm.bias".into(), filled(hidden, 0.0, dev)?));
        }
        Ok(Self {
            kind,
            input,
            params,
        })
    }

    fn p(&self, name: &str) -> &Var {
        &self
            .params
            .iter()
            .find(|(n, _)| n == name)
            .expect("known parameter")
            .1
    }

    /// Input width.
    pub fn input_dim(&self) -> usize {
        self.input
    }

    /// `x` (n, input) -> (n, hidden).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = linear(x, self.p("fc1.weight"), self.p("fc1.bias"))?;
        match self.kind {
            ProjectorKind::Linear => Ok(h),
            ProjectorKind::Mlp2xGelu => {
                let h = linear(&h.gelu()?, self.p("fc2.weight"), self.p("fc2.bias"))?;
                layer_norm(&h, self.p("norm.weight"), self.p("norm.bias"))
            }
        }
    }

    /// Trainable variables.
    pub fn vars(&self) -> Vec<Var> {
        self.params.iter().map(|(_, v)| v.clone()).collect()
    }

    /// Named tensors under `prefix.`.
    pub fn tensors(&self, prefix: &str) -> HashMap<String, Tensor> {
        self.params
            .iter()
            .map(|(n, v)| (format!("{prefix}.{n}"), v.as_tensor().clone()))
            .collect()
    }

    /// Load values saved by [`Projector::tensors`] (shapes are checked).
    pub fn load(&self, prefix: &str, tensors: &HashMap<String, Tensor>) -> Result<()> {
        let named: Vec<(&str, &Var)> = self.params.iter().map(|(n, v)| (n.as_str(), v)).collect();
        load_named(&named, prefix, tensors)
    }
}

/// Set each `prefix.name` variable from `tensors`, checking presence and shape.
fn load_named(
    named: &[(&str, &Var)],
    prefix: &str,
    tensors: &HashMap<String, Tensor>,
) -> Result<()> {
    for (n, v) in named {
        let key = format!("{prefix}.{n}");
        let t = tensors
            .get(&key)
            .ok_or_else(|| ModelError::Invalid(format!("missing tensor {key}")))?;
        if t.dims() != v.dims() {
            return Err(ModelError::Invalid(format!(
                "tensor {key} has shape {:?}, expected {:?}",
                t.dims(),
                v.dims()
            )));
        }
        v.set(&t.to_dtype(DType::F32)?.to_device(v.device())?)?;
    }
    Ok(())
}

/// The verdict head: LayerNorm(H) + Linear(H, 1) on the mean of the prefix tokens.
pub struct VerdictHead {
    norm_w: Var,
    norm_b: Var,
    w: Var,
    b: Var,
}

impl VerdictHead {
    /// Fresh weights.
    pub fn new(hidden: usize, seed: u64, dev: &Device) -> Result<Self> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        Ok(Self {
            norm_w: filled(hidden, 1.0, dev)?,
            norm_b: filled(hidden, 0.0, dev)?,
            w: init(1, hidden, &mut rng, dev)?,
            b: filled(1, 0.0, dev)?,
        })
    }

    /// Logit of Positive: prefix (n, P, H) -> (n).
    pub fn forward(&self, prefix: &Tensor) -> Result<Tensor> {
        let pooled = prefix.mean(1)?;
        let h = layer_norm(&pooled, &self.norm_w, &self.norm_b)?;
        Ok(linear(&h, &self.w, &self.b)?.squeeze(1)?)
    }

    /// Trainable variables.
    pub fn vars(&self) -> Vec<Var> {
        vec![
            self.norm_w.clone(),
            self.norm_b.clone(),
            self.w.clone(),
            self.b.clone(),
        ]
    }

    fn named(&self) -> [(&'static str, &Var); 4] {
        [
            ("norm.weight", &self.norm_w),
            ("norm.bias", &self.norm_b),
            ("fc.weight", &self.w),
            ("fc.bias", &self.b),
        ]
    }

    /// Named tensors under `head.`.
    pub fn tensors(&self) -> HashMap<String, Tensor> {
        self.named()
            .iter()
            .map(|(n, v)| (format!("head.{n}"), v.as_tensor().clone()))
            .collect()
    }

    /// Load values saved by [`VerdictHead::tensors`].
    pub fn load(&self, tensors: &HashMap<String, Tensor>) -> Result<()> {
        load_named(&self.named(), "head", tensors)
    }
}
