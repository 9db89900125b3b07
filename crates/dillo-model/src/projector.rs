//! Projectors `P_z`, `P_a` into the backbone's embedding space, and the verdict head, built with
//! the dillo-nn toolkit (candle_nn layers on seeded [`Params`]).
use std::collections::HashMap;

use candle_core::{Device, Tensor, Var};
use candle_nn::{Init, Linear, Module};
use dillo_nn::{layer_norm, linear_with, torch_uniform, LayerNorm, Params};

use crate::config::ProjectorKind;
use crate::Result;

/// A linear layer as the student's networks draw them: PyTorch's uniform weights, zero bias.
pub(crate) fn zero_bias_linear(
    din: usize,
    dout: usize,
    vb: dillo_nn::VarBuilder,
) -> Result<Linear> {
    Ok(linear_with(
        din,
        dout,
        torch_uniform(din, 1.0),
        Init::Const(0.0),
        vb,
    )?)
}

/// A projector from `input` values to `hidden`: `fc1`, or `fc1 -> GELU -> fc2 -> norm`.
pub struct Projector {
    input: usize,
    fc1: Linear,
    /// `fc2` and `norm` of [`ProjectorKind::Mlp2xGelu`].
    mlp: Option<(Linear, LayerNorm)>,
    params: Params,
}

impl Projector {
    /// Fresh weights drawn from `seed`.
    pub fn new(
        kind: ProjectorKind,
        input: usize,
        hidden: usize,
        seed: u64,
        dev: &Device,
    ) -> Result<Self> {
        let params = Params::new(seed, dev);
        let vb = params.builder();
        let fc1 = zero_bias_linear(input, hidden, vb.pp("fc1"))?;
        let mlp = match kind {
            ProjectorKind::Linear => None,
            ProjectorKind::Mlp2xGelu => Some((
                zero_bias_linear(hidden, hidden, vb.pp("fc2"))?,
                layer_norm(hidden, vb.pp("norm"))?,
            )),
        };
        Ok(Self {
            input,
            fc1,
            mlp,
            params,
        })
    }

    /// Input width.
    pub fn input_dim(&self) -> usize {
        self.input
    }

    /// `x` (n, input) -> (n, hidden).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.fc1.forward(x)?;
        Ok(match &self.mlp {
            None => h,
            Some((fc2, norm)) => norm.forward(&fc2.forward(&h.gelu()?)?)?,
        })
    }

    /// Trainable variables.
    pub fn vars(&self) -> Vec<Var> {
        self.params.vars()
    }

    /// Named tensors under `prefix.`.
    pub fn tensors(&self, prefix: &str) -> HashMap<String, Tensor> {
        self.params.tensors(&format!("{prefix}."))
    }

    /// Load values saved by [`Projector::tensors`] (names, shapes and values are checked).
    pub fn load(&self, prefix: &str, tensors: &HashMap<String, Tensor>) -> Result<()> {
        Ok(self.params.load(tensors, &format!("{prefix}."))?)
    }
}

/// The verdict head: LayerNorm(H) + Linear(H, 1) on the mean of the prefix tokens.
pub struct VerdictHead {
    norm: LayerNorm,
    fc: Linear,
    params: Params,
}

/// The prefix of the head's saved tensors.
const HEAD_PREFIX: &str = "head.";

impl VerdictHead {
    /// Fresh weights drawn from `seed`.
    pub fn new(hidden: usize, seed: u64, dev: &Device) -> Result<Self> {
        let params = Params::new(seed, dev);
        let vb = params.builder();
        Ok(Self {
            norm: layer_norm(hidden, vb.pp("norm"))?,
            fc: zero_bias_linear(hidden, 1, vb.pp("fc"))?,
            params,
        })
    }

    /// Logit of Positive: prefix (n, P, H) -> (n).
    pub fn forward(&self, prefix: &Tensor) -> Result<Tensor> {
        let pooled = prefix.mean(1)?;
        Ok(self.fc.forward(&self.norm.forward(&pooled)?)?.squeeze(1)?)
    }

    /// Trainable variables.
    pub fn vars(&self) -> Vec<Var> {
        self.params.vars()
    }

    /// Named tensors under `head.`.
    pub fn tensors(&self) -> HashMap<String, Tensor> {
        self.params.tensors(HEAD_PREFIX)
    }

    /// Load values saved by [`VerdictHead::tensors`].
    pub fn load(&self, tensors: &HashMap<String, Tensor>) -> Result<()> {
        Ok(self.params.load(tensors, HEAD_PREFIX)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn saved_names_are_stable_and_a_load_reproduces_the_outputs() {
        let dev = Device::Cpu;
        let p = Projector::new(ProjectorKind::Mlp2xGelu, 3, 8, 1, &dev).unwrap();
        let mut names: Vec<String> = p.tensors("proj_z").into_keys().collect();
        names.sort();
        assert_eq!(
            names,
            [
                "proj_z.fc1.bias",
                "proj_z.fc1.weight",
                "proj_z.fc2.bias",
                "proj_z.fc2.weight",
                "proj_z.norm.bias",
                "proj_z.norm.weight"
            ]
        );
        let q = Projector::new(ProjectorKind::Mlp2xGelu, 3, 8, 2, &dev).unwrap();
        let x = Tensor::new(&[[0.3f32, -1.0, 2.0]], &dev).unwrap();
        let before = q.forward(&x).unwrap().to_vec2::<f32>().unwrap();
        q.load("proj_z", &p.tensors("proj_z")).unwrap();
        let (a, b) = (
            p.forward(&x).unwrap().to_vec2::<f32>().unwrap(),
            q.forward(&x).unwrap().to_vec2::<f32>().unwrap(),
        );
        assert_eq!(a, b);
        assert_ne!(before, b);
        let h = VerdictHead::new(8, 3, &dev).unwrap();
        let mut names: Vec<String> = h.tensors().into_keys().collect();
        names.sort();
        assert_eq!(
            names,
            [
                "head.fc.bias",
                "head.fc.weight",
                "head.norm.bias",
                "head.norm.weight"
            ]
        );
        assert!(h.load(&p.tensors("proj_z")).is_err());
    }
}
