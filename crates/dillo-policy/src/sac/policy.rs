//! The trained SAC policy behind [`Policy`]: its checkpoint and its proposals.
use std::path::Path;

use candle_core::{Device, Tensor};
use dillo_nn::{randn, Params};
use rand::RngCore;

use super::net::{Actor, SacNet};
use crate::checkpoint;
use crate::error::{PolicyError, Result};
use crate::types::{validate_obs, ActionChunk, Algo, Latent, PolicyMeta};
use crate::Policy;

/// A trained SAC actor: the inference half, what a checkpoint holds.
pub struct SacPolicy {
    pub(super) net: SacNet,
    pub(super) ps: Params,
    pub(super) actor: Actor,
    pub(super) meta: PolicyMeta,
    pub(super) dev: Device,
}

impl SacPolicy {
    /// A freshly initialised actor for the task named `task`.
    pub fn new(task: &str, net: SacNet, seed: u64, dev: &Device) -> Result<Self> {
        if net.k == 0 || net.hidden == 0 || net.obs_dim == 0 || net.action_dim == 0 {
            return Err(PolicyError::InvalidConfig(format!(
                "SAC network sizes must be positive: {net:?}"
            )));
        }
        let ps = Params::new(seed, dev);
        let actor = Actor::new(&net, ps.builder())?;
        let meta = PolicyMeta::untrained(
            Algo::Sac,
            vec![task.to_string()],
            (net.obs_dim, net.action_dim, net.k, net.hidden),
            serde_json::to_value(&net)?,
        );
        Ok(Self {
            net,
            ps,
            actor,
            meta,
            dev: dev.clone(),
        })
    }

    /// The network shape.
    pub fn net(&self) -> &SacNet {
        &self.net
    }

    /// Load a checkpoint folder written by [`Policy::save`], validating every tensor's shape.
    pub fn load(dir: &Path, dev: &Device) -> Result<Self> {
        let (tensors, meta_json) = checkpoint::load_folder(dir, dev)?;
        let meta = checkpoint::parse_meta(dir, &meta_json)?;
        if meta.algo != Algo::Sac {
            return Err(PolicyError::ckpt(
                dir,
                format!("holds a {} policy, not sac", meta.algo),
            ));
        }
        let net: SacNet = serde_json::from_value(meta.net.clone()).map_err(|e| {
            PolicyError::ckpt(dir, format!("meta.json 'net' is not a SAC network: {e}"))
        })?;
        if net.hidden != meta.latent_dim || net.k != meta.k || net.action_dim != meta.action_dim {
            return Err(PolicyError::ckpt(
                dir,
                "meta.json disagrees with its own 'net' section",
            ));
        }
        let task = meta
            .tasks
            .first()
            .ok_or_else(|| PolicyError::ckpt(dir, "meta.json names no task"))?;
        let mut p = Self::new(task, net, 0, dev)?;
        checkpoint::load_params(&p.ps, &tensors, "", &dir.join(checkpoint::WEIGHTS))?;
        p.meta = meta;
        Ok(p)
    }

    pub(super) fn obs_tensor(&self, obs: &[f64]) -> Result<Tensor> {
        validate_obs(obs, self.net.obs_dim)?;
        let v: Vec<f32> = obs.iter().map(|&x| x as f32).collect();
        Ok(Tensor::from_vec(v, (1, self.net.obs_dim), &self.dev)?)
    }

    pub(super) fn latent_tensor(&self, latent: &Latent) -> Result<Tensor> {
        latent.expect_dim(self.net.hidden)?;
        Ok(Tensor::from_slice(
            latent.as_slice(),
            (1, self.net.hidden),
            &self.dev,
        )?)
    }

    pub(super) fn chunk(&self, v: Vec<f32>) -> Result<ActionChunk> {
        // tanh can round to exactly +-1 in f32; that is inside the action box.
        ActionChunk::new(self.net.k, self.net.action_dim, v)
    }

    /// A stochastic chunk for an observation (exploration during training).
    pub(super) fn sample_for_obs(&self, obs: &[f64], rng: &mut dyn RngCore) -> Result<Vec<f32>> {
        let z = self.actor.trunk(&self.obs_tensor(obs)?)?;
        let (mu, ls) = self.actor.heads(&z)?;
        let mu = mu.flatten_all()?.to_vec1::<f32>()?;
        let ls = ls.flatten_all()?.to_vec1::<f32>()?;
        Ok(mu
            .iter()
            .zip(&ls)
            .map(|(m, l)| (m + l.exp() * randn(rng)).tanh())
            .collect())
    }
}

impl Policy for SacPolicy {
    fn meta(&self) -> &PolicyMeta {
        &self.meta
    }

    fn meta_mut(&mut self) -> &mut PolicyMeta {
        &mut self.meta
    }

    fn encode(&self, task: &str, obs: &[f64]) -> Result<Latent> {
        crate::check_task(&self.meta, task)?;
        let z = self.actor.trunk(&self.obs_tensor(obs)?)?;
        Latent::new(z.flatten_all()?.to_vec1::<f32>()?)
    }

    fn propose_tempered(
        &self,
        latent: &Latent,
        task: &str,
        _obs: &[f64],
        n: usize,
        temperature: f64,
        rng: &mut dyn RngCore,
    ) -> Result<Vec<ActionChunk>> {
        crate::check_task(&self.meta, task)?;
        crate::check_temperature(temperature)?;
        let temp = temperature as f32;
        let (mu, ls) = self.actor.heads(&self.latent_tensor(latent)?)?;
        let mu = mu.flatten_all()?.to_vec1::<f32>()?;
        let sd: Vec<f32> = ls
            .flatten_all()?
            .to_vec1::<f32>()?
            .iter()
            .map(|l| l.exp())
            .collect();
        (0..n)
            .map(|_| {
                let v = mu
                    .iter()
                    .zip(&sd)
                    .map(|(m, s)| (m + temp * s * randn(rng)).tanh())
                    .collect();
                self.chunk(v)
            })
            .collect()
    }

    fn act(&self, latent: &Latent, task: &str, _obs: &[f64]) -> Result<ActionChunk> {
        crate::check_task(&self.meta, task)?;
        let (mu, _) = self.actor.heads(&self.latent_tensor(latent)?)?;
        self.chunk(mu.tanh()?.flatten_all()?.to_vec1::<f32>()?)
    }

    fn save(&self, dir: &Path) -> Result<()> {
        checkpoint::save_folder(
            dir,
            &self.ps.tensors(""),
            &serde_json::to_value(&self.meta)?,
        )
    }
}
