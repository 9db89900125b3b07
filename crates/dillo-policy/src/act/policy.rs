//! The trained ACT policy behind [`Policy`]: its checkpoint, latent and proposals.
use std::path::Path;

use candle_core::{Device, Tensor, D};
use dillo_nn::{randn, Params};
use rand::{Rng, RngCore};

use super::config::ActNet;
use super::model::ActModel;
use crate::checkpoint;
use crate::error::{PolicyError, Result};
use crate::types::{validate_obs, ActionChunk, Algo, Latent, PolicyMeta};
use crate::Policy;

/// A trained ACT policy.
pub struct ActPolicy {
    net: ActNet,
    pub(super) ps: Params,
    model: ActModel,
    pub(super) meta: PolicyMeta,
    pub(super) dev: Device,
}

impl ActPolicy {
    /// A freshly initialised policy.
    pub fn new(net: ActNet, seed: u64, dev: &Device) -> Result<Self> {
        if net.embed == 0
            || net.heads == 0
            || net.embed % net.heads != 0
            || net.chunk == 0
            || net.modes == 0
            || net.tasks.is_empty()
            || net.obs_dim == 0
            || net.action_dim == 0
            || net.tokens.is_empty()
            || net.tokens.iter().any(|&(a, b)| a >= b || b > net.obs_dim)
            || net
                .rel
                .iter()
                .any(|&(a, b, n)| n == 0 || a + n > net.obs_dim || b + n > net.obs_dim)
            || net.obs_norm.as_ref().is_some_and(|(m, s)| {
                m.len() != net.feature_dim()
                    || s.len() != net.feature_dim()
                    || m.iter().chain(s).any(|v| !v.is_finite())
                    || s.iter().any(|&v| v <= 0.0)
            })
        {
            return Err(PolicyError::InvalidConfig(format!(
                "invalid ACT network: {net:?}"
            )));
        }
        let ps = Params::new(seed, dev);
        let model = ActModel::new(&net, ps.builder())?;
        let meta = PolicyMeta::untrained(
            Algo::Act,
            net.tasks.clone(),
            (net.obs_dim, net.action_dim, net.chunk, net.embed),
            serde_json::to_value(&net)?,
        );
        Ok(Self {
            net,
            ps,
            model,
            meta,
            dev: dev.clone(),
        })
    }

    /// Load a checkpoint folder, validating every tensor's shape.
    pub fn load(dir: &Path, dev: &Device) -> Result<Box<dyn Policy>> {
        Ok(Box::new(Self::load_act(dir, dev)?))
    }

    /// [`ActPolicy::load`] with the concrete type.
    pub fn load_act(dir: &Path, dev: &Device) -> Result<Self> {
        let (tensors, meta_json) = checkpoint::load_folder(dir, dev)?;
        let meta = checkpoint::parse_meta(dir, &meta_json)?;
        if meta.algo != Algo::Act {
            return Err(PolicyError::ckpt(
                dir,
                format!("holds a {} policy, not act", meta.algo),
            ));
        }
        let net: ActNet = serde_json::from_value(meta.net.clone()).map_err(|e| {
            PolicyError::ckpt(dir, format!("meta.json 'net' is not an ACT network: {e}"))
        })?;
        let mut p = Self::new(net, 0, dev)?;
        checkpoint::load_params(&p.ps, &tensors, "", &dir.join(checkpoint::WEIGHTS))?;
        p.meta = meta;
        Ok(p)
    }

    /// The network shape.
    pub fn net(&self) -> &ActNet {
        &self.net
    }

    fn task_index(&self, task: &str) -> Result<u32> {
        self.net
            .tasks
            .iter()
            .position(|t| t == task)
            .map(|i| i as u32)
            .ok_or_else(|| {
                PolicyError::InvalidInput(format!("this ACT policy was not trained on {task}"))
            })
    }

    fn memory(&self, task: &str, obs: &[f64]) -> Result<Tensor> {
        validate_obs(obs, self.net.obs_dim)?;
        let o: Vec<f32> = obs.iter().map(|&x| x as f32).collect();
        let o = self.net.features(&o);
        let o = Tensor::from_vec(o, (1, self.net.feature_dim()), &self.dev)?;
        let ti = Tensor::new(&[self.task_index(task)?], &self.dev)?;
        self.model.encode(&o, &ti, &self.net)
    }

    /// Mixture parameters for one observation: (weights [T][M], means [T][M][A], stds [T][M][A]).
    #[allow(clippy::type_complexity)]
    fn mixture(
        &self,
        task: &str,
        obs: &[f64],
    ) -> Result<(Vec<Vec<f32>>, Vec<Vec<Vec<f32>>>, Vec<Vec<Vec<f32>>>)> {
        let mix = self.model.decode(&self.memory(task, obs)?, &self.net)?;
        let w = candle_nn::ops::softmax(&mix.logits, D::Minus1)?
            .squeeze(0)?
            .to_vec2::<f32>()?;
        let mean = mix.mean.squeeze(0)?.to_vec3::<f32>()?;
        let sd = mix.log_std.exp()?.squeeze(0)?.to_vec3::<f32>()?;
        Ok((w, mean, sd))
    }

    /// Negative log-likelihood of target chunks `[B, T, A]` under the mixture, masked by `[B, T]`.
    pub(super) fn nll(
        &self,
        obs: &Tensor,
        task_idx: &Tensor,
        target: &Tensor,
        mask: &Tensor,
    ) -> Result<Tensor> {
        let mix = self
            .model
            .decode(&self.model.encode(obs, task_idx, &self.net)?, &self.net)?;
        let x = target.unsqueeze(2)?; // [B, T, 1, A]
        let z = x
            .broadcast_sub(&mix.mean)?
            .broadcast_div(&mix.log_std.exp()?)?;
        let comp = ((z.sqr()? * -0.5)? - &mix.log_std)?.sum(D::Minus1)?; // [B, T, M] (constant dropped)
        let logw = candle_nn::ops::log_softmax(&mix.logits, D::Minus1)?;
        let s = (comp + logw)?;
        let mx = s.max_keepdim(D::Minus1)?.detach();
        let lse = (s.broadcast_sub(&mx)?.exp()?.sum_keepdim(D::Minus1)?.log()? + &mx)?
            .squeeze(D::Minus1)?;
        let ll = (lse * mask)?.sum_all()?;
        Ok((ll.neg()? / mask.sum_all()?.to_scalar::<f32>()?.max(1.0) as f64)?)
    }
}

impl Policy for ActPolicy {
    fn meta(&self) -> &PolicyMeta {
        &self.meta
    }

    fn meta_mut(&mut self) -> &mut PolicyMeta {
        &mut self.meta
    }

    fn encode(&self, task: &str, obs: &[f64]) -> Result<Latent> {
        let z = self.memory(task, obs)?.mean(1)?;
        Latent::new(z.flatten_all()?.to_vec1::<f32>()?)
    }

    fn propose_tempered(
        &self,
        latent: &Latent,
        task: &str,
        obs: &[f64],
        n: usize,
        temperature: f64,
        rng: &mut dyn RngCore,
    ) -> Result<Vec<ActionChunk>> {
        latent.expect_dim(self.net.embed)?;
        crate::check_temperature(temperature)?;
        let temp = temperature as f32;
        let (w, mean, sd) = self.mixture(task, obs)?;
        let action_dim = self.net.action_dim;
        (0..n)
            .map(|_| {
                let mut v = Vec::with_capacity(self.net.chunk * action_dim);
                for t in 0..self.net.chunk {
                    let u: f32 = rng.gen();
                    let mut acc = 0.0;
                    let mut m = w[t].len() - 1;
                    for (i, wi) in w[t].iter().enumerate() {
                        acc += wi;
                        if u < acc {
                            m = i;
                            break;
                        }
                    }
                    for a in 0..action_dim {
                        v.push((mean[t][m][a] + temp * sd[t][m][a] * randn(rng)).clamp(-1.0, 1.0));
                    }
                }
                ActionChunk::new(self.net.chunk, action_dim, v)
            })
            .collect()
    }

    fn act(&self, latent: &Latent, task: &str, obs: &[f64]) -> Result<ActionChunk> {
        latent.expect_dim(self.net.embed)?;
        let (w, mean, _) = self.mixture(task, obs)?;
        let mut v = Vec::with_capacity(self.net.chunk * self.net.action_dim);
        for t in 0..self.net.chunk {
            let m = (0..w[t].len()).fold(0, |b, i| if w[t][i] > w[t][b] { i } else { b });
            v.extend(mean[t][m].iter().map(|x| x.clamp(-1.0, 1.0)));
        }
        ActionChunk::new(self.net.chunk, self.net.action_dim, v)
    }

    fn save(&self, dir: &Path) -> Result<()> {
        checkpoint::save_folder(
            dir,
            &self.ps.tensors(""),
            &serde_json::to_value(&self.meta)?,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::act::Demos;

    #[test]
    fn relative_features_become_tokens_and_are_normalised() {
        let net = ActNet {
            obs_dim: 4,
            tokens: vec![(0, 2), (2, 4)],
            rel: vec![(2, 0, 2)],
            modes: 2,
            chunk: 3,
            action_dim: 2,
            ..ActNet::default()
        };
        assert_eq!(net.feature_dim(), 6);
        assert_eq!(
            net.raw_features(&[1.0, 2.0, 4.0, 7.0]),
            vec![1.0, 2.0, 4.0, 7.0, 3.0, 5.0]
        );
        assert_eq!(net.token_ranges(), vec![(0, 2), (2, 4), (4, 6)]);
        let mut d = Demos::for_net(&net);
        let obs = vec![vec![0.0, 0.0, 1.0, 1.0], vec![0.0, 0.0, 3.0, 3.0]];
        let labels = vec![vec![0.1, 0.2], vec![0.3, 0.4]];
        d.add_episode(0, &obs, &labels).unwrap();
        let (mean, std) = d.feature_normalization(&net).unwrap();
        assert_eq!(mean, vec![0.0, 0.0, 2.0, 2.0, 2.0, 2.0]);
        assert_eq!(&std[2..], &[1.0, 1.0, 1.0, 1.0]);
        let normed = ActNet {
            obs_norm: Some((mean, std)),
            ..net.clone()
        };
        let p = ActPolicy::new(normed, 0, &Device::Cpu).unwrap();
        let z = p.encode("soccer-v3", &[0.0, 0.0, 1.0, 1.0]).unwrap();
        let c = p.act(&z, "soccer-v3", &[0.0, 0.0, 1.0, 1.0]).unwrap();
        assert_eq!(c.into_vec().len(), 6);
        // a normalisation of the observation alone no longer fits the network's input
        let short = ActNet {
            obs_norm: d.normalization(),
            ..net.clone()
        };
        assert!(ActPolicy::new(short, 0, &Device::Cpu).is_err());
        // a relative feature must lie inside the observation
        let bad = ActNet {
            rel: vec![(3, 0, 2)],
            ..net
        };
        assert!(ActPolicy::new(bad, 0, &Device::Cpu).is_err());
    }
}
