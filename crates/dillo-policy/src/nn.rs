//! Small neural-network pieces on candle: dense layers with seeded initialisation, named parameter
//! sets and an Adam optimiser whose state can be saved.
use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, RngCore};

use crate::error::{PolicyError, Result};

/// A standard normal sample (Box–Muller), so that every random draw comes from our seeded generators.
pub fn randn(rng: &mut dyn RngCore) -> f32 {
    let u1: f64 = rng.gen::<f64>().max(1e-300);
    let u2: f64 = rng.gen::<f64>();
    ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
}

/// `n` standard normal samples.
pub fn randn_vec(rng: &mut dyn RngCore, n: usize) -> Vec<f32> {
    (0..n).map(|_| randn(rng)).collect()
}

/// Named trainable tensors, in a fixed order.
#[derive(Default)]
pub struct ParamSet {
    /// `(name, variable)` pairs.
    pub vars: Vec<(String, Var)>,
}

impl ParamSet {
    /// A new variable with the given initial values.
    pub fn add(&mut self, name: &str, t: Tensor) -> Result<Var> {
        let v = Var::from_tensor(&t)?;
        self.vars.push((name.to_string(), v.clone()));
        Ok(v)
    }

    /// The tensors by name (for saving).
    pub fn tensors(&self, prefix: &str) -> HashMap<String, Tensor> {
        self.vars
            .iter()
            .map(|(n, v)| (format!("{prefix}{n}"), v.as_tensor().clone()))
            .collect()
    }

    /// Overwrite every variable from `map[prefix + name]`, checking shapes and finiteness.
    pub fn load_from(
        &self,
        map: &HashMap<String, Tensor>,
        prefix: &str,
        path: &std::path::Path,
    ) -> Result<()> {
        for (n, v) in &self.vars {
            let key = format!("{prefix}{n}");
            let t = map
                .get(&key)
                .ok_or_else(|| PolicyError::ckpt(path, format!("tensor '{key}' is missing")))?;
            if t.dims() != v.dims() {
                return Err(PolicyError::ckpt(
                    path,
                    format!(
                        "tensor '{key}' has shape {:?}, the configuration expects {:?}",
                        t.dims(),
                        v.dims()
                    ),
                ));
            }
            let t = t.to_dtype(DType::F32)?;
            let finite = t
                .flatten_all()?
                .to_vec1::<f32>()?
                .iter()
                .all(|x| x.is_finite());
            if !finite {
                return Err(PolicyError::ckpt(
                    path,
                    format!("tensor '{key}' has non-finite values"),
                ));
            }
            v.set(&t)?;
        }
        Ok(())
    }

    /// Copy `src`'s values into `self` (same layout), or Polyak-average with weight `tau` on `src`.
    pub fn soft_update_from(&self, src: &ParamSet, tau: f64) -> Result<()> {
        for ((_, t), (_, s)) in self.vars.iter().zip(&src.vars) {
            let new = if tau >= 1.0 {
                s.as_tensor().clone()
            } else {
                ((t.as_tensor() * (1.0 - tau))? + (s.as_tensor() * tau)?)?
            };
            t.set(&new)?;
        }
        Ok(())
    }

    /// Number of scalar parameters.
    pub fn numel(&self) -> usize {
        self.vars.iter().map(|(_, v)| v.elem_count()).sum()
    }
}

/// A dense layer `y = x W + b` with `W: [in, out]`.
#[derive(Clone)]
pub struct Dense {
    w: Var,
    b: Var,
}

impl Dense {
    /// PyTorch's default initialisation (uniform in `±1/sqrt(in)`), scaled by `scale`.
    pub fn new(
        ps: &mut ParamSet,
        name: &str,
        din: usize,
        dout: usize,
        scale: f32,
        rng: &mut dyn RngCore,
        dev: &Device,
    ) -> Result<Self> {
        let bound = scale / (din as f32).sqrt();
        let mut uni =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.gen_range(-bound..=bound)).collect() };
        let w = Tensor::from_vec(uni(din * dout), (din, dout), dev)?;
        let b = Tensor::from_vec(uni(dout), (1, dout), dev)?;
        Ok(Self {
            w: ps.add(&format!("{name}.w"), w)?,
            b: ps.add(&format!("{name}.b"), b)?,
        })
    }

    /// `x: [B, in] -> [B, out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.matmul(self.w.as_tensor())?
            .broadcast_add(self.b.as_tensor())?)
    }

    /// Like [`Dense::forward`] with the weights as constants: no gradient flows into them.
    pub fn forward_const(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.matmul(&self.w.as_tensor().detach())?
            .broadcast_add(&self.b.as_tensor().detach())?)
    }

    /// `x: [B, T, in] -> [B, T, out]`.
    pub fn forward3(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.broadcast_matmul(self.w.as_tensor())?
            .broadcast_add(self.b.as_tensor())?)
    }
}

/// Adam (Kingma & Ba) over a [`ParamSet`], with saveable moments.
pub struct Adam {
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    step: u64,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
}

impl Adam {
    /// Zero moments for every parameter of `ps`.
    pub fn new(ps: &ParamSet, lr: f64) -> Result<Self> {
        let zeros = |v: &Var| v.as_tensor().zeros_like();
        Ok(Self {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            step: 0,
            m: ps
                .vars
                .iter()
                .map(|(_, v)| zeros(v))
                .collect::<candle_core::Result<_>>()?,
            v: ps
                .vars
                .iter()
                .map(|(_, v)| zeros(v))
                .collect::<candle_core::Result<_>>()?,
        })
    }

    /// The learning rate of the next steps (for schedules).
    pub fn set_lr(&mut self, lr: f64) {
        self.lr = lr;
    }

    /// [`Adam::backward_step`] with the gradients scaled down so that their global L2 norm is at most
    /// `max_norm` (returns the norm before clipping).
    pub fn backward_step_clipped(
        &mut self,
        ps: &ParamSet,
        loss: &Tensor,
        max_norm: f64,
    ) -> Result<f64> {
        let grads = loss.backward()?;
        let mut sq = 0.0f64;
        for (_, var) in &ps.vars {
            if let Some(g) = grads.get(var.as_tensor()) {
                sq += g
                    .sqr()?
                    .sum_all()?
                    .to_dtype(candle_core::DType::F64)?
                    .to_scalar::<f64>()?;
            }
        }
        let norm = sq.sqrt();
        let scale = if norm > max_norm && norm > 0.0 {
            max_norm / norm
        } else {
            1.0
        };
        self.apply(ps, &grads, scale)?;
        Ok(norm)
    }

    /// One step on the gradients of `loss` for the parameters of `ps`.
    pub fn backward_step(&mut self, ps: &ParamSet, loss: &Tensor) -> Result<()> {
        let grads = loss.backward()?;
        self.apply(ps, &grads, 1.0)
    }

    fn apply(
        &mut self,
        ps: &ParamSet,
        grads: &candle_core::backprop::GradStore,
        scale: f64,
    ) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - self.beta1.powi(t);
        let bc2 = 1.0 - self.beta2.powi(t);
        let step_size = self.lr * bc2.sqrt() / bc1;
        for (i, (_, var)) in ps.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            // Gradients can carry a graph; detach so that the moments never chain one.
            let g = if scale == 1.0 {
                g.detach()
            } else {
                (g.detach() * scale)?
            };
            let m = ((&self.m[i] * self.beta1)? + (&g * (1.0 - self.beta1))?)?.detach();
            let v = ((&self.v[i] * self.beta2)? + (g.sqr()? * (1.0 - self.beta2))?)?.detach();
            let upd = (&m / (v.sqrt()? + self.eps)?)?;
            var.set(&(var.as_tensor() - (upd * step_size)?)?.detach())?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(())
    }

    /// The moments and step count as named tensors.
    pub fn tensors(&self, ps: &ParamSet, prefix: &str) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for (i, (n, _)) in ps.vars.iter().enumerate() {
            out.insert(format!("{prefix}m.{n}"), self.m[i].clone());
            out.insert(format!("{prefix}v.{n}"), self.v[i].clone());
        }
        let dev = self
            .m
            .first()
            .map(|t| t.device().clone())
            .unwrap_or(Device::Cpu);
        out.insert(
            format!("{prefix}step"),
            Tensor::new(&[self.step as f32], &dev)?,
        );
        Ok(out)
    }

    /// Restore moments saved by [`Adam::tensors`].
    pub fn load_from(
        &mut self,
        ps: &ParamSet,
        map: &HashMap<String, Tensor>,
        prefix: &str,
        path: &std::path::Path,
    ) -> Result<()> {
        for (i, (n, var)) in ps.vars.iter().enumerate() {
            for (slot, which) in [(&mut self.m[i], "m"), (&mut self.v[i], "v")] {
                let key = format!("{prefix}{which}.{n}");
                let t = map.get(&key).ok_or_else(|| {
                    PolicyError::ckpt(path, format!("optimiser tensor '{key}' is missing"))
                })?;
                if t.dims() != var.dims() {
                    return Err(PolicyError::ckpt(
                        path,
                        format!("optimiser tensor '{key}' has the wrong shape"),
                    ));
                }
                *slot = t.clone();
            }
        }
        let key = format!("{prefix}step");
        let s = map.get(&key).ok_or_else(|| {
            PolicyError::ckpt(path, format!("optimiser tensor '{key}' is missing"))
        })?;
        self.step = s.to_vec1::<f32>()?[0] as u64;
        Ok(())
    }
}
