//! A ring replay buffer of chunk transitions `(o_t, a_{t:t+k}, R, o_{t+k}, discount)`.
use std::collections::HashMap;

use candle_core::{Device, Tensor};
use rand::{Rng, RngCore};

use crate::error::{PolicyError, Result};

/// One sampled batch, as `[B, .]` tensors.
pub struct Batch {
    /// Observations `[B, obs_dim]`.
    pub obs: Tensor,
    /// Chunks `[B, k * action_dim]`.
    pub act: Tensor,
    /// Summed (scaled) chunk reward `[B, 1]`.
    pub rew: Tensor,
    /// Next observations `[B, obs_dim]`.
    pub next_obs: Tensor,
    /// `gamma^len` (0 for a terminal transition) `[B, 1]`.
    pub discount: Tensor,
}

/// Fixed-capacity ring buffer.
pub struct ReplayBuffer {
    obs_dim: usize,
    act_dim: usize,
    capacity: usize,
    len: usize,
    next: usize,
    obs: Vec<f32>,
    act: Vec<f32>,
    rew: Vec<f32>,
    next_obs: Vec<f32>,
    discount: Vec<f32>,
}

impl ReplayBuffer {
    /// An empty buffer of `capacity` transitions.
    pub fn new(obs_dim: usize, act_dim: usize, capacity: usize) -> Self {
        Self {
            obs_dim,
            act_dim,
            capacity: capacity.max(1),
            len: 0,
            next: 0,
            obs: Vec::new(),
            act: Vec::new(),
            rew: Vec::new(),
            next_obs: Vec::new(),
            discount: Vec::new(),
        }
    }

    /// Transitions held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether it holds nothing.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Add a transition (overwrites the oldest when full).
    pub fn push(&mut self, obs: &[f64], act: &[f32], rew: f32, next_obs: &[f64], discount: f32) {
        debug_assert_eq!(obs.len(), self.obs_dim);
        debug_assert_eq!(act.len(), self.act_dim);
        let o: Vec<f32> = obs.iter().map(|&x| x as f32).collect();
        let n: Vec<f32> = next_obs.iter().map(|&x| x as f32).collect();
        if self.len < self.capacity {
            self.obs.extend_from_slice(&o);
            self.act.extend_from_slice(act);
            self.rew.push(rew);
            self.next_obs.extend_from_slice(&n);
            self.discount.push(discount);
            self.len += 1;
        } else {
            let i = self.next;
            self.obs[i * self.obs_dim..(i + 1) * self.obs_dim].copy_from_slice(&o);
            self.act[i * self.act_dim..(i + 1) * self.act_dim].copy_from_slice(act);
            self.rew[i] = rew;
            self.next_obs[i * self.obs_dim..(i + 1) * self.obs_dim].copy_from_slice(&n);
            self.discount[i] = discount;
        }
        self.next = (self.next + 1) % self.capacity;
    }

    /// Uniformly sampled indices, gathered into flat vectors appended to `out`.
    fn gather(&self, n: usize, rng: &mut dyn RngCore, out: &mut [Vec<f32>; 5]) {
        for _ in 0..n {
            let i = rng.gen_range(0..self.len);
            out[0].extend_from_slice(&self.obs[i * self.obs_dim..(i + 1) * self.obs_dim]);
            out[1].extend_from_slice(&self.act[i * self.act_dim..(i + 1) * self.act_dim]);
            out[2].push(self.rew[i]);
            out[3].extend_from_slice(&self.next_obs[i * self.obs_dim..(i + 1) * self.obs_dim]);
            out[4].push(self.discount[i]);
        }
    }

    /// A batch of `n` uniformly sampled transitions.
    pub fn sample(&self, n: usize, rng: &mut dyn RngCore, dev: &Device) -> Result<Batch> {
        Self::sample_mixed(self, None, 0.0, n, rng, dev)
    }

    /// A batch of `n` transitions, a fraction `frac` of them from `other` (e.g. expert data).
    pub fn sample_mixed(
        &self,
        other: Option<&ReplayBuffer>,
        frac: f64,
        n: usize,
        rng: &mut dyn RngCore,
        dev: &Device,
    ) -> Result<Batch> {
        let mut out: [Vec<f32>; 5] = Default::default();
        let other = other.filter(|o| !o.is_empty());
        let n_other = match other {
            None => 0,
            Some(_) if self.is_empty() => n,
            Some(_) => ((n as f64 * frac).round() as usize).min(n),
        };
        let n_self = if self.is_empty() { 0 } else { n - n_other };
        if let Some(o) = other {
            o.gather(n_other, rng, &mut out);
        }
        self.gather(n_self, rng, &mut out);
        let b = out[2].len();
        if b == 0 {
            return Err(PolicyError::InvalidInput(
                "cannot sample from empty replay buffers".into(),
            ));
        }
        let [o, a, r, no, d] = out;
        Ok(Batch {
            obs: Tensor::from_vec(o, (b, self.obs_dim), dev)?,
            act: Tensor::from_vec(a, (b, self.act_dim), dev)?,
            rew: Tensor::from_vec(r, (b, 1), dev)?,
            next_obs: Tensor::from_vec(no, (b, self.obs_dim), dev)?,
            discount: Tensor::from_vec(d, (b, 1), dev)?,
        })
    }

    /// The contents as named tensors (for resume checkpoints).
    pub fn tensors(&self, prefix: &str) -> Result<HashMap<String, Tensor>> {
        let dev = Device::Cpu;
        let n = self.len;
        let mut m = HashMap::new();
        if n == 0 {
            return Ok(m);
        }
        m.insert(
            format!("{prefix}obs"),
            Tensor::from_slice(&self.obs, (n, self.obs_dim), &dev)?,
        );
        m.insert(
            format!("{prefix}act"),
            Tensor::from_slice(&self.act, (n, self.act_dim), &dev)?,
        );
        m.insert(
            format!("{prefix}rew"),
            Tensor::from_slice(&self.rew, n, &dev)?,
        );
        m.insert(
            format!("{prefix}next_obs"),
            Tensor::from_slice(&self.next_obs, (n, self.obs_dim), &dev)?,
        );
        m.insert(
            format!("{prefix}discount"),
            Tensor::from_slice(&self.discount, n, &dev)?,
        );
        m.insert(
            format!("{prefix}next"),
            Tensor::new(&[self.next as u32], &dev)?,
        );
        Ok(m)
    }

    /// Restore from [`ReplayBuffer::tensors`]; an absent buffer restores as empty.
    pub fn load_from(
        &mut self,
        map: &HashMap<String, Tensor>,
        prefix: &str,
        path: &std::path::Path,
    ) -> Result<()> {
        let Some(obs) = map.get(&format!("{prefix}obs")) else {
            return Ok(());
        };
        let get = |k: &str| {
            map.get(&format!("{prefix}{k}")).ok_or_else(|| {
                PolicyError::ckpt(path, format!("replay tensor '{prefix}{k}' is missing"))
            })
        };
        let n = obs.dims()[0];
        if obs.dims() != [n, self.obs_dim]
            || get("act")?.dims() != [n, self.act_dim]
            || n > self.capacity
        {
            return Err(PolicyError::ckpt(
                path,
                "replay buffer has the wrong shape for this configuration",
            ));
        }
        self.obs = obs.flatten_all()?.to_vec1()?;
        self.act = get("act")?.flatten_all()?.to_vec1()?;
        self.rew = get("rew")?.to_vec1()?;
        self.next_obs = get("next_obs")?.flatten_all()?.to_vec1()?;
        self.discount = get("discount")?.to_vec1()?;
        self.next = get("next")?.to_vec1::<u32>()?[0] as usize % self.capacity;
        self.len = n;
        Ok(())
    }
}
