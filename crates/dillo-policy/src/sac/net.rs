//! The actor (trunk -> latent z_t -> tanh-squashed Gaussian heads) and the twin critics.
use candle_core::{Device, Tensor};
use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::nn::{randn_vec, Dense, ParamSet};

pub(super) const LOG_STD_MIN: f64 = -5.0;
pub(super) const LOG_STD_MAX: f64 = 2.0;

/// Network shape of a SAC actor (stored in the checkpoint's `net`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SacNet {
    /// Observation length (39).
    pub obs_dim: usize,
    /// Values per action (4).
    pub action_dim: usize,
    /// Chunk length k.
    pub k: usize,
    /// Width of both hidden layers; D_z.
    pub hidden: usize,
}

impl SacNet {
    /// Flattened chunk length `k * action_dim`.
    pub fn chunk_dim(&self) -> usize {
        self.k * self.action_dim
    }
}

/// The tanh-Gaussian actor.
pub(super) struct Actor {
    pub(super) l1: Dense,
    pub(super) l2: Dense,
    pub(super) mu: Dense,
    pub(super) log_std: Dense,
}

impl Actor {
    pub(super) fn new(
        ps: &mut ParamSet,
        net: &SacNet,
        rng: &mut dyn RngCore,
        dev: &Device,
    ) -> Result<Self> {
        Ok(Self {
            l1: Dense::new(ps, "actor.l1", net.obs_dim, net.hidden, 1.0, rng, dev)?,
            l2: Dense::new(ps, "actor.l2", net.hidden, net.hidden, 1.0, rng, dev)?,
            mu: Dense::new(ps, "actor.mu", net.hidden, net.chunk_dim(), 0.1, rng, dev)?,
            log_std: Dense::new(
                ps,
                "actor.log_std",
                net.hidden,
                net.chunk_dim(),
                0.1,
                rng,
                dev,
            )?,
        })
    }

    /// Latent `[B, hidden]`.
    pub(super) fn trunk(&self, obs: &Tensor) -> Result<Tensor> {
        Ok(self.l2.forward(&self.l1.forward(obs)?.relu()?)?.relu()?)
    }

    /// Mean and log-std `[B, A]` from the latent.
    pub(super) fn heads(&self, z: &Tensor) -> Result<(Tensor, Tensor)> {
        let mu = self.mu.forward(z)?;
        let ls = self.log_std.forward(z)?.tanh()?;
        let ls = ((ls + 1.0)? * (0.5 * (LOG_STD_MAX - LOG_STD_MIN)))? + LOG_STD_MIN;
        Ok((mu, ls?))
    }

    /// A reparameterised sample and its log-probability `[B, 1]`.
    pub(super) fn sample(&self, obs: &Tensor, rng: &mut dyn RngCore) -> Result<(Tensor, Tensor)> {
        let (mu, ls) = self.heads(&self.trunk(obs)?)?;
        let (b, a) = mu.dims2()?;
        let eps = Tensor::from_vec(randn_vec(rng, b * a), (b, a), mu.device())?;
        let act = (&mu + (ls.exp()? * &eps)?)?.tanh()?;
        let gauss = ((eps.sqr()? * -0.5)? - &ls)? - 0.5 * (2.0 * std::f64::consts::PI).ln();
        let squash = ((act.sqr()? * -1.0)? + (1.0 + 1e-6))?.log()?;
        let logp = (gauss?.sum_keepdim(1)? - squash.sum_keepdim(1)?)?;
        Ok((act, logp))
    }
}

/// Twin Q networks on `(obs, chunk)`.
pub(super) struct Critic {
    pub(super) q: [[Dense; 3]; 2],
}

impl Critic {
    pub(super) fn new(
        ps: &mut ParamSet,
        net: &SacNet,
        rng: &mut dyn RngCore,
        dev: &Device,
    ) -> Result<Self> {
        let din = net.obs_dim + net.chunk_dim();
        let mut mk = |i: usize, ps: &mut ParamSet| -> Result<[Dense; 3]> {
            Ok([
                Dense::new(ps, &format!("q{i}.l1"), din, net.hidden, 1.0, rng, dev)?,
                Dense::new(
                    ps,
                    &format!("q{i}.l2"),
                    net.hidden,
                    net.hidden,
                    1.0,
                    rng,
                    dev,
                )?,
                Dense::new(ps, &format!("q{i}.l3"), net.hidden, 1, 1.0, rng, dev)?,
            ])
        };
        let q1 = mk(1, ps)?;
        let q2 = mk(2, ps)?;
        Ok(Self { q: [q1, q2] })
    }

    /// Both Q values; with `constant_weights` no gradient reaches the critic's weights (the actor
    /// loss only needs gradients with respect to the action).
    pub(super) fn forward(
        &self,
        obs: &Tensor,
        act: &Tensor,
        constant_weights: bool,
    ) -> Result<(Tensor, Tensor)> {
        let x = Tensor::cat(&[obs, act], 1)?;
        let f = |d: &Dense, x: &Tensor| {
            if constant_weights {
                d.forward_const(x)
            } else {
                d.forward(x)
            }
        };
        let one = |q: &[Dense; 3]| -> Result<Tensor> {
            let h = f(&q[0], &x)?.relu()?;
            let h = f(&q[1], &h)?.relu()?;
            f(&q[2], &h)
        };
        Ok((one(&self.q[0])?, one(&self.q[1])?))
    }
}
