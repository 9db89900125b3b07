//! AdamW whose state can be saved and restored, so that a training run resumed from a checkpoint
//! takes the same steps as one that was never interrupted. It follows the decoupled-weight-decay
//! update of Loshchilov and Hutter, with bias-corrected moments, and takes the same settings
//! as [`candle_nn::ParamsAdamW`] (tested to give the same parameters as `candle_nn::AdamW`).
use std::collections::HashMap;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};
use candle_nn::ParamsAdamW;

use crate::{ModelError, Result};

/// AdamW over `vars`, with its moments and step count exposed for checkpoints.
pub struct AdamW {
    vars: Vec<Var>,
    first: Vec<Tensor>,
    second: Vec<Tensor>,
    steps: usize,
    params: ParamsAdamW,
}

/// What [`AdamW::state`] saves: the step count and each variable's two moments, in order.
#[derive(Debug, Clone)]
pub struct OptimizerState {
    pub steps: usize,
    pub first: Vec<Tensor>,
    pub second: Vec<Tensor>,
}

impl OptimizerState {
    /// Write as safetensors (`first.{i}`, `second.{i}`, and `steps` as a one-element u32 tensor),
    /// to a temporary file renamed into place.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut tensors: HashMap<String, Tensor> = HashMap::new();
        for (i, (m, v)) in self.first.iter().zip(&self.second).enumerate() {
            tensors.insert(format!("first.{i}"), m.clone());
            tensors.insert(format!("second.{i}"), v.clone());
        }
        let steps = u32::try_from(self.steps)
            .map_err(|_| ModelError::Invalid(format!("{} optimizer steps", self.steps)))?;
        tensors.insert("steps".into(), Tensor::new(&[steps], &Device::Cpu)?);
        let tmp = dillo_data::dataset::temporary_sibling(path);
        candle_core::safetensors::save(&tensors, &tmp)?;
        std::fs::rename(&tmp, path).map_err(|e| ModelError::Io {
            path: path.to_path_buf(),
            source: e,
        })
    }

    /// Read what [`OptimizerState::save`] wrote, onto `device`.
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        let bad = |m: String| ModelError::Invalid(format!("{}: {m}", path.display()));
        let mut t = candle_core::safetensors::load(path, device).map_err(|e| bad(e.to_string()))?;
        let steps = t
            .remove("steps")
            .ok_or_else(|| bad("no `steps`: not an optimizer state".into()))?
            .to_vec1::<u32>()
            .map_err(|e| bad(e.to_string()))?;
        let n = t.len() / 2;
        let (mut first, mut second) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for i in 0..n {
            let mut take = |k: &str| {
                t.remove(&format!("{k}.{i}"))
                    .ok_or_else(|| bad(format!("`{k}.{i}` is missing")))
            };
            first.push(take("first")?);
            second.push(take("second")?);
        }
        Ok(OptimizerState {
            steps: steps.first().copied().unwrap_or(0) as usize,
            first,
            second,
        })
    }
}

impl AdamW {
    /// An optimizer over `vars` (zero moments) with `params`.
    pub fn new(vars: Vec<Var>, params: ParamsAdamW) -> Result<Self> {
        let zeros = |v: &Var| v.as_tensor().zeros_like();
        Ok(AdamW {
            first: vars.iter().map(zeros).collect::<candle_core::Result<_>>()?,
            second: vars.iter().map(zeros).collect::<candle_core::Result<_>>()?,
            vars,
            steps: 0,
            params,
        })
    }

    /// Set the learning rate of the next steps.
    pub fn set_learning_rate(&mut self, lr: f64) {
        self.params.lr = lr;
    }

    /// One update of every variable that has a gradient in `grads`.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.steps += 1;
        let ParamsAdamW {
            lr,
            beta1,
            beta2,
            eps,
            weight_decay,
        } = self.params;
        let t = self.steps as i32;
        let (correct1, correct2) = (1.0 / (1.0 - beta1.powi(t)), 1.0 / (1.0 - beta2.powi(t)));
        for (i, var) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let m = ((&self.first[i] * beta1)? + (g * (1.0 - beta1))?)?;
            let v = ((&self.second[i] * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let direction = ((&m * correct1)? / ((&v * correct2)?.sqrt()? + eps)?)?;
            let decayed = (var.as_tensor() * (1.0 - lr * weight_decay))?;
            var.set(&(decayed - (direction * lr)?)?)?;
            self.first[i] = m;
            self.second[i] = v;
        }
        Ok(())
    }

    /// The state to checkpoint.
    pub fn state(&self) -> OptimizerState {
        OptimizerState {
            steps: self.steps,
            first: self.first.clone(),
            second: self.second.clone(),
        }
    }

    /// Continue from `state` (saved from an optimizer over the same variables, in the same order).
    pub fn restore(&mut self, state: OptimizerState) -> Result<()> {
        if state.first.len() != self.vars.len() || state.second.len() != self.vars.len() {
            return Err(ModelError::Invalid(format!(
                "the optimizer state holds moments of {} tensors, this run trains {}",
                state.first.len(),
                self.vars.len()
            )));
        }
        for (i, v) in self.vars.iter().enumerate() {
            for m in [&state.first[i], &state.second[i]] {
                if m.dims() != v.dims() {
                    return Err(ModelError::Invalid(format!(
                        "the optimizer state's tensor {i} has shape {:?}, the trained tensor {:?}",
                        m.dims(),
                        v.dims()
                    )));
                }
            }
        }
        self.steps = state.steps;
        let device = self.vars.first().map(|v| v.device().clone());
        let to = |t: Tensor| match &device {
            Some(d) => t.to_device(d),
            None => Ok(t),
        };
        self.first = state
            .first
            .into_iter()
            .map(to)
            .collect::<candle_core::Result<_>>()?;
        self.second = state
            .second
            .into_iter()
            .map(to)
            .collect::<candle_core::Result<_>>()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::Optimizer;

    fn problem(dev: &Device) -> (Var, Tensor) {
        let w = Var::new(&[[0.5f32, -1.0], [2.0, 0.25]], dev).unwrap();
        let x = Tensor::new(&[[1.0f32, 2.0], [-0.5, 3.0]], dev).unwrap();
        (w, x)
    }

    fn loss(w: &Var, x: &Tensor) -> Tensor {
        w.as_tensor()
            .matmul(x)
            .unwrap()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
    }

    #[test]
    fn it_takes_the_same_steps_as_candles_adamw() {
        let dev = Device::Cpu;
        let params = ParamsAdamW {
            lr: 0.05,
            weight_decay: 0.01,
            ..ParamsAdamW::default()
        };
        let (a, x) = problem(&dev);
        let (b, _) = problem(&dev);
        let mut ours = AdamW::new(vec![a.clone()], params.clone()).unwrap();
        let mut theirs = candle_nn::AdamW::new(vec![b.clone()], params).unwrap();
        for _ in 0..20 {
            ours.step(&loss(&a, &x).backward().unwrap()).unwrap();
            theirs.step(&loss(&b, &x).backward().unwrap()).unwrap();
        }
        let (a, b) = (
            a.as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap(),
            b.as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap(),
        );
        for (p, q) in a.iter().zip(&b) {
            assert!((p - q).abs() <= 1e-6 * q.abs().max(1.0), "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn a_restored_optimizer_continues_exactly_and_a_fresh_one_does_not() {
        let dev = Device::Cpu;
        let params = ParamsAdamW {
            lr: 0.05,
            ..ParamsAdamW::default()
        };
        let run = |interrupt: Option<bool>| {
            let (w, x) = problem(&dev);
            let mut opt = AdamW::new(vec![w.clone()], params.clone()).unwrap();
            for _ in 0..5 {
                opt.step(&loss(&w, &x).backward().unwrap()).unwrap();
            }
            if let Some(keep_state) = interrupt {
                let dir = tempfile::tempdir().unwrap();
                let path = dir.path().join("optimizer.safetensors");
                opt.state().save(&path).unwrap();
                opt = AdamW::new(vec![w.clone()], params.clone()).unwrap();
                if keep_state {
                    opt.restore(OptimizerState::load(&path, &dev).unwrap())
                        .unwrap();
                }
            }
            for _ in 0..5 {
                opt.step(&loss(&w, &x).backward().unwrap()).unwrap();
            }
            w.as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        let straight = run(None);
        assert_eq!(
            run(Some(true)),
            straight,
            "a resumed run equals an uninterrupted one"
        );
        assert_ne!(
            run(Some(false)),
            straight,
            "without its moments it would not"
        );
        // A state for other tensors is refused.
        let (w, _) = problem(&dev);
        let mut opt = AdamW::new(vec![w], params.clone()).unwrap();
        let other = AdamW::new(vec![Var::new(&[1f32, 2.0, 3.0], &dev).unwrap()], params).unwrap();
        assert!(opt
            .restore(other.state())
            .unwrap_err()
            .to_string()
            .contains("shape"));
    }
}
