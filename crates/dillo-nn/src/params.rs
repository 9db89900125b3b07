//! [`Params`]: named trainable parameters in a [`VarMap`], created through a [`VarBuilder`] with
//! seeded initial values.
use std::collections::HashMap;
use std::sync::{Arc, Mutex, MutexGuard};

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::init::NormalOrUniform;
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{NnError, Result};
use crate::random::randn_f64;

/// A model's trainable parameters, named by their [`VarBuilder`] path (`enc0.self.q.weight`).
///
/// Build a model with [`Params::builder`] and candle_nn's layer constructors: a path asked for
/// the first time becomes a new variable whose values are drawn from this store's generator
/// (seeded by [`Params::new`]) as its [`Init`] says; a path asked for again returns the same
/// variable. So one seed and one construction order give the same model every time. The
/// variables keep their creation order, which is the order of [`Params::vars`] (what an
/// optimiser's state is indexed by).
///
/// Clones share the variables.
#[derive(Clone)]
pub struct Params {
    varmap: VarMap,
    creation: Arc<Mutex<Creation>>,
    device: Device,
}

struct Creation {
    rng: ChaCha8Rng,
    order: Vec<String>,
}

impl Params {
    /// An empty store whose new variables draw from a generator seeded with `seed`, on `device`.
    pub fn new(seed: u64, device: &Device) -> Self {
        Self {
            varmap: VarMap::new(),
            creation: Arc::new(Mutex::new(Creation {
                rng: ChaCha8Rng::seed_from_u64(seed),
                order: Vec::new(),
            })),
            device: device.clone(),
        }
    }

    /// A builder (f32, this store's device) that creates and finds variables here.
    pub fn builder(&self) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(self.clone()), DType::F32, self.device.clone())
    }

    /// The device the variables live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The generator at the point where initialisation left it: a caller that drew from one
    /// generator for its weights and then for its own sampling can go on from here.
    pub fn generator(&self) -> ChaCha8Rng {
        self.lock().rng.clone()
    }

    /// `(name, variable)` in creation order.
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        let order = self.lock().order.clone();
        let data = self
            .varmap
            .data()
            .lock()
            .expect("the variable map is never poisoned");
        order
            .into_iter()
            .map(|n| {
                let v = data[&n].clone();
                (n, v)
            })
            .collect()
    }

    /// The variables in creation order.
    pub fn vars(&self) -> Vec<Var> {
        self.named_vars().into_iter().map(|(_, v)| v).collect()
    }

    /// The variable at `name`, if there is one.
    pub fn var(&self, name: &str) -> Option<Var> {
        self.varmap
            .data()
            .lock()
            .expect("the variable map is never poisoned")
            .get(name)
            .cloned()
    }

    /// Number of scalar parameters.
    pub fn numel(&self) -> usize {
        self.vars().iter().map(|v| v.elem_count()).sum()
    }

    /// The values by name, each name prefixed with `prefix` (for saving).
    pub fn tensors(&self, prefix: &str) -> HashMap<String, Tensor> {
        self.named_vars()
            .into_iter()
            .map(|(n, v)| (format!("{prefix}{n}"), v.as_tensor().clone()))
            .collect()
    }

    /// Overwrite every variable from `map[prefix + name]`. Every name must be there, with this
    /// model's shape and finite values; nothing is changed unless all are.
    pub fn load(&self, map: &HashMap<String, Tensor>, prefix: &str) -> Result<()> {
        let mut checked = Vec::new();
        for (name, var) in self.named_vars() {
            let key = format!("{prefix}{name}");
            let t = map.get(&key).ok_or_else(|| NnError::Missing(key.clone()))?;
            if t.dims() != var.dims() {
                return Err(NnError::Shape {
                    name: key,
                    found: t.dims().to_vec(),
                    expected: var.dims().to_vec(),
                });
            }
            let t = t.to_dtype(var.dtype())?.to_device(&self.device)?;
            let finite = t
                .to_dtype(DType::F32)?
                .flatten_all()?
                .to_vec1::<f32>()?
                .iter()
                .all(|x| x.is_finite());
            if !finite {
                return Err(NnError::NonFinite(key));
            }
            checked.push((var, t));
        }
        for (var, t) in checked {
            var.set(&t)?;
        }
        Ok(())
    }

    /// Polyak averaging: every variable becomes `(1 - tau) * self + tau * src` (`tau >= 1`
    /// copies `src`). Both stores must hold the same names and shapes.
    pub fn soft_update_from(&self, src: &Params, tau: f64) -> Result<()> {
        let (ours, theirs) = (self.named_vars(), src.named_vars());
        if ours.len() != theirs.len() {
            return Err(NnError::Invalid(format!(
                "soft update between stores of {} and {} variables",
                ours.len(),
                theirs.len()
            )));
        }
        for ((n, t), (m, s)) in ours.iter().zip(&theirs) {
            if n != m || t.dims() != s.dims() {
                return Err(NnError::Invalid(format!(
                    "soft update of '{n}' {:?} from '{m}' {:?}",
                    t.dims(),
                    s.dims()
                )));
            }
            let new = if tau >= 1.0 {
                s.as_tensor().clone()
            } else {
                ((t.as_tensor() * (1.0 - tau))? + (s.as_tensor() * tau)?)?
            };
            t.set(&new)?;
        }
        Ok(())
    }

    fn lock(&self) -> MutexGuard<'_, Creation> {
        self.creation
            .lock()
            .expect("parameter creation never panics while holding the lock")
    }
}

/// `n` initial values drawn as `init` says.
fn draw(init: Init, shape: &Shape, rng: &mut ChaCha8Rng) -> candle_core::Result<Vec<f32>> {
    let n = shape.elem_count();
    let uniform = |lo: f64, up: f64, rng: &mut ChaCha8Rng| -> candle_core::Result<Vec<f32>> {
        if lo.partial_cmp(&up) != Some(std::cmp::Ordering::Less) {
            candle_core::bail!("uniform initialisation needs lo < up, got [{lo}, {up})");
        }
        Ok((0..n).map(|_| rng.gen_range(lo..up) as f32).collect())
    };
    let normal = |mean: f64, std: f64, rng: &mut ChaCha8Rng| -> Vec<f32> {
        (0..n)
            .map(|_| (mean + std * randn_f64(rng)) as f32)
            .collect()
    };
    Ok(match init {
        Init::Const(v) => vec![v as f32; n],
        Init::Uniform { lo, up } => uniform(lo, up, rng)?,
        Init::Randn { mean, stdev } => normal(mean, stdev, rng),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                NormalOrUniform::Normal => normal(0.0, std, rng),
                NormalOrUniform::Uniform => {
                    let bound = 3f64.sqrt() * std;
                    uniform(-bound, bound, rng)?
                }
            }
        }
    })
}

impl SimpleBackend for Params {
    fn get(
        &self,
        shape: Shape,
        name: &str,
        init: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let mut data = self
            .varmap
            .data()
            .lock()
            .expect("the variable map is never poisoned");
        if let Some(v) = data.get(name) {
            if v.shape() != &shape {
                candle_core::bail!(
                    "parameter '{name}' exists with shape {:?}, asked for {:?}",
                    v.dims(),
                    shape.dims()
                );
            }
            return v.as_tensor().to_dtype(dtype)?.to_device(dev);
        }
        let mut creation = self.lock();
        let values = draw(init, &shape, &mut creation.rng)?;
        let t = Tensor::from_vec(values, shape, dev)?.to_dtype(dtype)?;
        let var = Var::from_tensor(&t)?;
        data.insert(name.to_string(), var.clone());
        creation.order.push(name.to_string());
        Ok(var.as_tensor().clone())
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        match self.var(name) {
            Some(v) => v.as_tensor().to_dtype(dtype)?.to_device(dev),
            None => candle_core::bail!("parameter '{name}' does not exist"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.var(name).is_some()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::Module;

    fn build(seed: u64) -> (Params, candle_nn::Linear, candle_nn::Linear) {
        let p = Params::new(seed, &Device::Cpu);
        let vb = p.builder();
        let a = crate::linear(3, 4, vb.pp("net").pp("a")).unwrap();
        let b = crate::linear(4, 2, vb.pp("net").pp("b")).unwrap();
        (p, a, b)
    }

    fn values(p: &Params) -> Vec<(String, Vec<f32>)> {
        p.named_vars()
            .into_iter()
            .map(|(n, v)| (n, v.as_tensor().flatten_all().unwrap().to_vec1().unwrap()))
            .collect()
    }

    #[test]
    fn names_follow_the_builder_path_in_creation_order_and_a_seed_repeats() {
        let (p, _, _) = build(5);
        let names: Vec<String> = p.named_vars().into_iter().map(|(n, _)| n).collect();
        assert_eq!(
            names,
            ["net.a.weight", "net.a.bias", "net.b.weight", "net.b.bias"]
        );
        assert_eq!(p.var("net.a.weight").unwrap().dims(), [4, 3]);
        assert_eq!(p.numel(), 12 + 4 + 8 + 2);
        assert_eq!(values(&p), values(&build(5).0));
        assert_ne!(values(&p), values(&build(6).0));
        // Asking for a path again returns the same variable, and another shape is refused.
        let again = p
            .builder()
            .pp("net.a")
            .get_with_hints((4, 3), "weight", Init::Const(0.0))
            .unwrap();
        assert_eq!(
            again.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            values(&p)[0].1
        );
        assert!(p.builder().pp("net.a").get((3, 3), "weight").is_err());
    }

    #[test]
    fn initialisers_draw_what_they_say() {
        let p = Params::new(1, &Device::Cpu);
        let vb = p.builder();
        let get = |name: &str, init: Init| {
            vb.get_with_hints(10_000, name, init)
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        assert!(get("c", Init::Const(0.5)).iter().all(|&x| x == 0.5));
        let u = get("u", Init::Uniform { lo: -0.2, up: 0.2 });
        assert!(u.iter().all(|&x| (-0.2..0.2).contains(&x)));
        assert!(u.iter().any(|&x| x > 0.15) && u.iter().any(|&x| x < -0.15));
        let n = get(
            "n",
            Init::Randn {
                mean: 1.0,
                stdev: 0.1,
            },
        );
        let mean = n.iter().sum::<f32>() / n.len() as f32;
        assert!((mean - 1.0).abs() < 0.01, "{mean}");
        let k = vb
            .get_with_hints((100, 400), "k", candle_nn::init::DEFAULT_KAIMING_NORMAL)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let var = k.iter().map(|x| x * x).sum::<f32>() / k.len() as f32;
        // ReLU gain sqrt(2), fan-in 400: variance 2 / 400.
        assert!((var / (2.0 / 400.0) - 1.0).abs() < 0.05, "{var}");
        assert!(vb
            .get_with_hints(3, "bad", Init::Uniform { lo: 1.0, up: 1.0 })
            .is_err());
    }

    #[test]
    fn load_checks_names_shapes_and_values_and_changes_nothing_on_failure() {
        let (p, a, _) = build(1);
        let (q, qa, _) = build(2);
        let x = Tensor::new(&[[0.1f32, -0.4, 0.9]], &Device::Cpu).unwrap();
        q.load(&p.tensors("m."), "m.").unwrap();
        assert_eq!(
            a.forward(&x).unwrap().to_vec2::<f32>().unwrap(),
            qa.forward(&x).unwrap().to_vec2::<f32>().unwrap(),
            "the layers built before the load see the loaded values"
        );
        let (r, _, _) = build(3);
        let before = values(&r);
        let mut bad = p.tensors("");
        bad.insert(
            "net.b.bias".into(),
            Tensor::new(&[1f32, f32::NAN], &Device::Cpu).unwrap(),
        );
        assert!(matches!(r.load(&bad, ""), Err(NnError::NonFinite(n)) if n == "net.b.bias"));
        bad.insert(
            "net.b.bias".into(),
            Tensor::new(&[1f32], &Device::Cpu).unwrap(),
        );
        assert!(matches!(r.load(&bad, ""), Err(NnError::Shape { .. })));
        bad.remove("net.b.bias");
        assert!(matches!(r.load(&bad, ""), Err(NnError::Missing(n)) if n == "net.b.bias"));
        assert_eq!(values(&r), before, "a failed load leaves the values");
    }

    #[test]
    fn soft_update_averages_and_copies() {
        let (p, _, _) = build(1);
        let (q, _, _) = build(2);
        let (vp, vq) = (values(&p), values(&q));
        q.soft_update_from(&p, 0.25).unwrap();
        for ((_, a), ((_, b), (_, c))) in vp.iter().zip(vq.iter().zip(values(&q))) {
            for i in 0..a.len() {
                assert!((c[i] - (0.75 * b[i] + 0.25 * a[i])).abs() < 1e-6);
            }
        }
        q.soft_update_from(&p, 1.0).unwrap();
        assert_eq!(values(&q), vp);
        let other = Params::new(0, &Device::Cpu);
        crate::linear(3, 4, other.builder()).unwrap();
        assert!(other.soft_update_from(&p, 1.0).is_err());
    }
}
