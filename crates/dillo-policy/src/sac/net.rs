//! The actor (trunk -> latent z_t -> tanh-squashed Gaussian heads) and the twin critics.
use candle_core::Tensor;
use candle_nn::{Linear, Module};
use dillo_nn::{frozen, linear_scaled, randn_vec, VarBuilder};
use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::error::Result;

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

/// The tanh-Gaussian actor (`actor.{l1,l2,mu,log_std}`). The heads start small (a tenth of the
/// usual initialisation), so that the first chunks are near zero.
pub(super) struct Actor {
    pub(super) l1: Linear,
    pub(super) l2: Linear,
    pub(super) mu: Linear,
    pub(super) log_std: Linear,
}

impl Actor {
    pub(super) fn new(net: &SacNet, vb: VarBuilder) -> Result<Self> {
        let vb = vb.pp("actor");
        let (h, c) = (net.hidden, net.chunk_dim());
        Ok(Self {
            l1: linear_scaled(net.obs_dim, h, 1.0, vb.pp("l1"))?,
            l2: linear_scaled(h, h, 1.0, vb.pp("l2"))?,
            mu: linear_scaled(h, c, 0.1, vb.pp("mu"))?,
            log_std: linear_scaled(h, c, 0.1, vb.pp("log_std"))?,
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

/// Twin Q networks on `(obs, chunk)` (`q1.{l1,l2,l3}`, `q2.{l1,l2,l3}`).
pub(super) struct Critic {
    pub(super) q: [[Linear; 3]; 2],
}

impl Critic {
    pub(super) fn new(net: &SacNet, vb: VarBuilder) -> Result<Self> {
        let din = net.obs_dim + net.chunk_dim();
        let h = net.hidden;
        let q = |i: usize| -> Result<[Linear; 3]> {
            let vb = vb.pp(format!("q{i}"));
            Ok([
                linear_scaled(din, h, 1.0, vb.pp("l1"))?,
                linear_scaled(h, h, 1.0, vb.pp("l2"))?,
                linear_scaled(h, 1, 1.0, vb.pp("l3"))?,
            ])
        };
        Ok(Self { q: [q(1)?, q(2)?] })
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
        let f = |d: &Linear, x: &Tensor| {
            if constant_weights {
                frozen(d).forward(x)
            } else {
                d.forward(x)
            }
        };
        let one = |q: &[Linear; 3]| -> Result<Tensor> {
            let h = f(&q[0], &x)?.relu()?;
            let h = f(&q[1], &h)?.relu()?;
            Ok(f(&q[2], &h)?)
        };
        Ok((one(&self.q[0])?, one(&self.q[1])?))
    }
}
