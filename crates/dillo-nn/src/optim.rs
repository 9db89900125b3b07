//! AdamW whose state can be saved and restored, so that a training run resumed from a checkpoint
//! takes the same steps as one that was never interrupted. It is the decoupled-weight-decay update
//! of Loshchilov and Hutter with bias-corrected moments, computed as [`candle_nn::AdamW`]
//! computes it (tested to give the same parameters) and with the same [`ParamsAdamW`]. Plain
//! Adam is `weight_decay: 0`.
use std::collections::HashMap;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::ParamsAdamW;

use crate::error::{NnError, Result};

/// AdamW over `vars`, with its moments and step count exposed for checkpoints.
pub struct AdamW {
    vars: Vec<Var>,
    first: Vec<Tensor>,
    second: Vec<Tensor>,
    steps: usize,
    params: ParamsAdamW,
}

/// What [`AdamW::state`] saves: the step count and each variable's two moments, in the
/// optimiser's variable order.
#[derive(Debug, Clone)]
pub struct OptimizerState {
    /// Updates taken.
    pub steps: usize,
    /// First moments.
    pub first: Vec<Tensor>,
    /// Second moments.
    pub second: Vec<Tensor>,
}

impl OptimizerState {
    /// As named tensors: `{prefix}first.{i}`, `{prefix}second.{i}`, and `{prefix}steps` (a
    /// one-element u32 tensor), to store beside a model's weights.
    pub fn to_tensors(&self, prefix: &str) -> Result<HashMap<String, Tensor>> {
        let mut tensors = HashMap::new();
        for (i, (m, v)) in self.first.iter().zip(&self.second).enumerate() {
            tensors.insert(format!("{prefix}first.{i}"), m.clone());
            tensors.insert(format!("{prefix}second.{i}"), v.clone());
        }
        let steps = u32::try_from(self.steps)
            .map_err(|_| NnError::Invalid(format!("{} optimizer steps", self.steps)))?;
        tensors.insert(
            format!("{prefix}steps"),
            Tensor::new(&[steps], &Device::Cpu)?,
        );
        Ok(tensors)
    }

    /// Read what [`OptimizerState::to_tensors`] wrote under `prefix` (other names are ignored).
    pub fn from_tensors(map: &HashMap<String, Tensor>, prefix: &str) -> Result<Self> {
        let key = format!("{prefix}steps");
        let steps = map
            .get(&key)
            .ok_or(NnError::Missing(key))?
            .to_dtype(DType::U32)?
            .to_vec1::<u32>()?;
        let (mut first, mut second) = (Vec::new(), Vec::new());
        for i in 0.. {
            let (m, v) = (format!("{prefix}first.{i}"), format!("{prefix}second.{i}"));
            match (map.get(&m), map.get(&v)) {
                (Some(a), Some(b)) => {
                    first.push(a.clone());
                    second.push(b.clone());
                }
                (None, None) => break,
                (None, Some(_)) => return Err(NnError::Missing(m)),
                (Some(_), None) => return Err(NnError::Missing(v)),
            }
        }
        Ok(Self {
            steps: steps.first().copied().unwrap_or(0) as usize,
            first,
            second,
        })
    }

    /// Write as safetensors ([`OptimizerState::to_tensors`] without a prefix), to a temporary
    /// file renamed into place.
    pub fn save(&self, path: &Path) -> Result<()> {
        let tmp = dillo_atomic::temporary_sibling(path);
        candle_core::safetensors::save(&self.to_tensors("")?, &tmp)?;
        std::fs::rename(&tmp, path).map_err(|e| {
            NnError::Invalid(format!(
                "cannot move the optimizer state to {}: {e}",
                path.display()
            ))
        })
    }

    /// Read what [`OptimizerState::save`] wrote, onto `device`.
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        let bad = |m: String| NnError::Invalid(format!("{}: {m}", path.display()));
        let t = candle_core::safetensors::load(path, device).map_err(|e| bad(e.to_string()))?;
        if !t.contains_key("steps") {
            return Err(bad("no `steps`: not an optimizer state".into()));
        }
        Self::from_tensors(&t, "").map_err(|e| bad(e.to_string()))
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

    /// Plain Adam (no weight decay) at learning rate `lr`, candle's other defaults.
    pub fn adam(vars: Vec<Var>, lr: f64) -> Result<Self> {
        Self::new(
            vars,
            ParamsAdamW {
                lr,
                weight_decay: 0.0,
                ..ParamsAdamW::default()
            },
        )
    }

    /// Set the learning rate of the next steps.
    pub fn set_learning_rate(&mut self, lr: f64) {
        self.params.lr = lr;
    }

    /// The learning rate of the next step.
    pub fn learning_rate(&self) -> f64 {
        self.params.lr
    }

    /// One update on the gradients of `loss`.
    pub fn backward_step(&mut self, loss: &Tensor) -> Result<()> {
        self.step(&loss.backward()?)
    }

    /// [`AdamW::backward_step`] with the gradients scaled down so that their global L2 norm is
    /// at most `max_norm`. Returns the norm before clipping.
    pub fn backward_step_clipped(&mut self, loss: &Tensor, max_norm: f64) -> Result<f64> {
        let grads = loss.backward()?;
        let mut squares = 0.0f64;
        for var in &self.vars {
            if let Some(g) = grads.get(var.as_tensor()) {
                squares += g
                    .sqr()?
                    .sum_all()?
                    .to_dtype(DType::F64)?
                    .to_scalar::<f64>()?;
            }
        }
        let norm = squares.sqrt();
        let scale = if norm > max_norm && norm > 0.0 {
            max_norm / norm
        } else {
            1.0
        };
        self.update(&grads, scale)?;
        Ok(norm)
    }

    /// One update of every variable that has a gradient in `grads`.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.update(grads, 1.0)
    }

    fn update(&mut self, grads: &GradStore, scale: f64) -> Result<()> {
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
            let g = if scale == 1.0 {
                g.detach()
            } else {
                (g.detach() * scale)?
            };
            let m = ((&self.first[i] * beta1)? + (&g * (1.0 - beta1))?)?.detach();
            let v = ((&self.second[i] * beta2)? + (g.sqr()? * (1.0 - beta2))?)?.detach();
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
            return Err(NnError::Invalid(format!(
                "the optimizer state holds moments of {} tensors, this run trains {}",
                state.first.len(),
                self.vars.len()
            )));
        }
        for (i, v) in self.vars.iter().enumerate() {
            for m in [&state.first[i], &state.second[i]] {
                if m.dims() != v.dims() {
                    return Err(NnError::Invalid(format!(
                        "the optimizer state's tensor {i} has shape {:?}, the trained tensor {:?}",
                        m.dims(),
                        v.dims()
                    )));
                }
            }
        }
        self.steps = state.steps;
        let on_device = |t: Tensor, v: &Var| t.to_dtype(v.dtype())?.to_device(v.device());
        self.first = (state.first.into_iter().zip(&self.vars))
            .map(|(t, v)| on_device(t, v))
            .collect::<candle_core::Result<_>>()?;
        self.second = (state.second.into_iter().zip(&self.vars))
            .map(|(t, v)| on_device(t, v))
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

    fn flat(w: &Var) -> Vec<f32> {
        w.as_tensor().flatten_all().unwrap().to_vec1().unwrap()
    }

    #[test]
    fn it_takes_candles_adamw_steps_exactly() {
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
            ours.backward_step(&loss(&a, &x)).unwrap();
            theirs.step(&loss(&b, &x).backward().unwrap()).unwrap();
        }
        assert_eq!(flat(&a), flat(&b));
    }

    #[test]
    fn clipping_scales_the_step_to_the_norm() {
        let dev = Device::Cpu;
        let (a, x) = problem(&dev);
        let (b, _) = problem(&dev);
        let mut clipped = AdamW::adam(vec![a.clone()], 0.1).unwrap();
        let mut plain = AdamW::adam(vec![b.clone()], 0.1).unwrap();
        // Far above the gradient's norm: no clipping, the same step.
        let norm = clipped.backward_step_clipped(&loss(&a, &x), 1e9).unwrap();
        plain.backward_step(&loss(&b, &x)).unwrap();
        assert!(norm > 1.0);
        assert_eq!(flat(&a), flat(&b));
        // Adam's first step is sign-like, so a clipped gradient moves the weights differently
        // only through the moments: check the moments instead.
        let (c, _) = problem(&dev);
        let mut tiny = AdamW::adam(vec![c.clone()], 0.1).unwrap();
        tiny.backward_step_clipped(&loss(&c, &x), norm / 10.0)
            .unwrap();
        let m_tiny = tiny.state().first[0]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let (d, _) = problem(&dev);
        let mut full = AdamW::adam(vec![d.clone()], 0.1).unwrap();
        full.backward_step(&loss(&d, &x)).unwrap();
        let m_full = full.state().first[0]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for (t, f) in m_tiny.iter().zip(&m_full) {
            assert!(
                (t * 10.0 - f).abs() <= 1e-4 * f.abs().max(1.0),
                "{t} vs {f}"
            );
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
                opt.backward_step(&loss(&w, &x)).unwrap();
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
                opt.backward_step(&loss(&w, &x)).unwrap();
            }
            flat(&w)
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

    #[test]
    fn named_state_round_trips_under_a_prefix_and_a_gap_is_named() {
        let dev = Device::Cpu;
        let (w, x) = problem(&dev);
        let mut opt = AdamW::adam(vec![w.clone()], 0.1).unwrap();
        opt.backward_step(&loss(&w, &x)).unwrap();
        let mut t = opt.state().to_tensors("opt.").unwrap();
        let back = OptimizerState::from_tensors(&t, "opt.").unwrap();
        assert_eq!(back.steps, 1);
        assert_eq!(back.first.len(), 1);
        t.remove("opt.second.0");
        assert!(OptimizerState::from_tensors(&t, "opt.")
            .unwrap_err()
            .to_string()
            .contains("opt.second.0"));
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("x"), b"not safetensors").unwrap();
        assert!(OptimizerState::load(&dir.path().join("x"), &dev).is_err());
    }
}
