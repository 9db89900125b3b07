//! The ACT network's shape ([`ActNet`], stored in a checkpoint) and its training settings
//! ([`ActConfig`]).
use dillo_sim::metaworld::{ACTION_DIM, OBS_DIM};
use dillo_sim::Task;
use serde::{Deserialize, Serialize};

/// MetaWorld's observation slices that become tokens.
const METAWORLD_TOKENS: [(usize, usize); 5] = [(0, 4), (4, 11), (18, 22), (22, 29), (36, 39)];

fn default_obs_dim() -> usize {
    OBS_DIM
}

fn default_action_dim() -> usize {
    ACTION_DIM
}

fn default_tokens() -> Vec<(usize, usize)> {
    METAWORLD_TOKENS.to_vec()
}

/// Network shape of an ACT policy (stored in the checkpoint's `net`). Defaults in brackets.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActNet {
    /// Embedding width; D_z [64].
    pub embed: usize,
    /// Attention heads [4].
    pub heads: usize,
    /// Encoder layers [2].
    pub enc_layers: usize,
    /// Decoder layers [2].
    pub dec_layers: usize,
    /// Feed-forward width [256].
    pub ff: usize,
    /// Chunk length k [20].
    pub chunk: usize,
    /// Mixture modes [5].
    pub modes: usize,
    /// Task names, in task-embedding order [soccer-v3, sweep-into-v3, drawer-open-v3].
    pub tasks: Vec<String>,
    /// Observation length [39, MetaWorld's].
    #[serde(default = "default_obs_dim")]
    pub obs_dim: usize,
    /// Values per action [4, MetaWorld's].
    #[serde(default = "default_action_dim")]
    pub action_dim: usize,
    /// Observation slices `[start, end)` that become one token each [MetaWorld's five].
    #[serde(default = "default_tokens")]
    pub tokens: Vec<(usize, usize)>,
    /// Per-value normalisation `(mean, std)` of the features ([`ActNet::features`]: the
    /// observation, then the relative features), applied before the tokens [none: the MetaWorld
    /// policies read raw observations]. [`Demos::feature_normalization`] computes it from the
    /// demonstrations.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obs_norm: Option<(Vec<f32>, Vec<f32>)>,
    /// Relative features `(a, b, n)`: the `n` values `obs[a..a + n] - obs[b..b + n]` (e.g. the
    /// object's position minus the hand's), appended to the observation before normalisation and
    /// read as one extra token each [none]. A difference of raw positions keeps metric precision
    /// that two separately normalised tokens would have to recover.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub rel: Vec<(usize, usize, usize)>,
}

impl ActNet {
    /// Normalise one feature vector in place with [`ActNet::obs_norm`] (a no-op without it).
    pub fn normalize(&self, obs: &mut [f32]) {
        if let Some((mean, std)) = &self.obs_norm {
            for ((x, m), s) in obs.iter_mut().zip(mean).zip(std) {
                *x = (*x - m) / s;
            }
        }
    }

    /// Length of the feature vector: the observation plus every relative feature.
    pub fn feature_dim(&self) -> usize {
        self.obs_dim + self.rel.iter().map(|r| r.2).sum::<usize>()
    }

    /// The raw (unnormalised) features of one observation: the observation, then each relative
    /// feature of [`ActNet::rel`].
    pub fn raw_features(&self, obs: &[f32]) -> Vec<f32> {
        let mut f = Vec::with_capacity(self.feature_dim());
        f.extend_from_slice(obs);
        for &(a, b, n) in &self.rel {
            f.extend((0..n).map(|i| obs[a + i] - obs[b + i]));
        }
        f
    }

    /// The network's input for one observation: [`ActNet::raw_features`], normalised.
    pub fn features(&self, obs: &[f32]) -> Vec<f32> {
        let mut f = self.raw_features(obs);
        self.normalize(&mut f);
        f
    }

    /// Feature slices `[start, end)` that become one token each: [`ActNet::tokens`], then one
    /// per relative feature.
    pub fn token_ranges(&self) -> Vec<(usize, usize)> {
        let mut out = self.tokens.clone();
        let mut at = self.obs_dim;
        for &(_, _, n) in &self.rel {
            out.push((at, at + n));
            at += n;
        }
        out
    }
}

impl Default for ActNet {
    fn default() -> Self {
        Self {
            embed: 64,
            heads: 4,
            enc_layers: 2,
            dec_layers: 2,
            ff: 256,
            chunk: 20,
            modes: 5,
            tasks: Task::ALL.iter().map(|t| t.name().to_string()).collect(),
            obs_dim: OBS_DIM,
            action_dim: ACTION_DIM,
            tokens: default_tokens(),
            obs_norm: None,
            rel: Vec::new(),
        }
    }
}

/// The learning rate at update `u`: a linear warm-up over `warmup_updates`, then a cosine from `lr`
/// down to `lr / 10` at `updates`.
pub fn lr_schedule(cfg: &ActConfig, u: usize) -> f64 {
    let (lr, w, n) = (cfg.lr, cfg.warmup_updates, cfg.updates.max(1));
    if u < w {
        return lr * (u + 1) as f64 / w as f64;
    }
    let progress = ((u - w) as f64 / (n.saturating_sub(w)).max(1) as f64).min(1.0);
    lr * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos()))
}

fn default_warmup() -> usize {
    200
}

fn default_clip() -> f64 {
    1.0
}

/// ACT training settings (defaults in brackets).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActConfig {
    /// Network [`ActNet::default`].
    pub net: ActNet,
    /// Demonstration episodes attempted per task [30].
    pub demos_per_task: usize,
    /// Std of the Gaussian noise on the executed expert actions [0.1].
    pub action_noise: f64,
    /// Gradient updates [3000].
    pub updates: usize,
    /// Batch size [64].
    pub batch_size: usize,
    /// Adam learning rate [1e-3], reached after a linear warm-up and decayed by a cosine to 10 %.
    pub lr: f64,
    /// Linear learning-rate warm-up, updates [200].
    #[serde(default = "default_warmup")]
    pub warmup_updates: usize,
    /// Global gradient-norm clip [1.0] (the transformer's loss spiked without it).
    #[serde(default = "default_clip")]
    pub grad_clip: f64,
    /// Seed [0].
    pub seed: u64,
}

impl Default for ActConfig {
    fn default() -> Self {
        Self {
            net: ActNet::default(),
            demos_per_task: 30,
            action_noise: 0.1,
            updates: 3000,
            batch_size: 64,
            lr: 1e-3,
            warmup_updates: default_warmup(),
            grad_clip: default_clip(),
            seed: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn without_relative_features_the_input_is_the_normalised_observation() {
        let mut net = ActNet {
            obs_dim: 3,
            tokens: vec![(0, 3)],
            ..ActNet::default()
        };
        assert_eq!(net.feature_dim(), 3);
        assert_eq!(net.features(&[1.0, 2.0, 3.0]), vec![1.0, 2.0, 3.0]);
        assert_eq!(net.token_ranges(), vec![(0, 3)]);
        net.obs_norm = Some((vec![1.0, 0.0, 1.0], vec![2.0, 1.0, 0.5]));
        assert_eq!(net.features(&[1.0, 2.0, 3.0]), vec![0.0, 2.0, 4.0]);
        // the default network serialises exactly as before the option existed
        let json = serde_json::to_value(ActNet::default()).unwrap();
        assert!(json.get("rel").is_none());
    }
}
