//! Demonstrations for ACT: samples of (features, task, target chunk, mask) from successful
//! episodes, and their collection from MetaWorld's scripted experts.
use dillo_nn::randn;
use dillo_sim::experts::ScriptedExpert;
use dillo_sim::{Env, MetaWorldEnv, Reset, Task, TaskVariant};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::config::{ActConfig, ActNet};
use crate::error::{PolicyError, Result};
use crate::types::validate_obs;

/// Demonstrations: per sample an observation, a task index, a target chunk and its mask.
#[derive(Debug, Clone, Default)]
pub struct Demos {
    pub(super) obs_dim: usize,
    pub(super) action_dim: usize,
    pub(super) chunk: usize,
    pub(super) obs: Vec<f32>,
    pub(super) task: Vec<u32>,
    pub(super) target: Vec<f32>,
    pub(super) mask: Vec<f32>,
    /// Episodes kept (successful ones).
    pub episodes: usize,
    /// Episodes run.
    pub attempted: usize,
}

impl Demos {
    /// An empty set for observations of `obs_dim`, actions of `action_dim` and target chunks of
    /// `chunk` steps.
    pub fn new(obs_dim: usize, action_dim: usize, chunk: usize) -> Self {
        Self {
            obs_dim,
            action_dim,
            chunk,
            ..Self::default()
        }
    }

    /// An empty set shaped for `net`.
    pub fn for_net(net: &ActNet) -> Self {
        Self::new(net.obs_dim, net.action_dim, net.chunk)
    }

    /// Add one successful episode of task `task_index` (its place in [`ActNet::tasks`]): the
    /// observation before every step and the (clean) action label of that step. Every step becomes
    /// a sample whose target is the next `chunk` labels, masked past the episode's end.
    pub fn add_episode(
        &mut self,
        task_index: u32,
        obs: &[Vec<f64>],
        labels: &[Vec<f32>],
    ) -> Result<()> {
        if obs.len() != labels.len() {
            return Err(PolicyError::InvalidInput(format!(
                "an episode of {} observations has {} action labels",
                obs.len(),
                labels.len()
            )));
        }
        for (t, (o, a)) in obs.iter().zip(labels).enumerate() {
            validate_obs(o, self.obs_dim)?;
            if a.len() != self.action_dim || a.iter().any(|v| !v.is_finite()) {
                return Err(PolicyError::InvalidInput(format!(
                    "action label {t} has {} values (expected {} finite ones)",
                    a.len(),
                    self.action_dim
                )));
            }
        }
        self.episodes += 1;
        for (t, o) in obs.iter().enumerate() {
            self.obs.extend(o.iter().map(|&x| x as f32));
            self.task.push(task_index);
            for j in 0..self.chunk {
                match labels.get(t + j) {
                    Some(a) => {
                        self.target.extend(a.iter().map(|v| v.clamp(-1.0, 1.0)));
                        self.mask.push(1.0);
                    }
                    None => {
                        self.target
                            .extend(std::iter::repeat_n(0.0, self.action_dim));
                        self.mask.push(0.0);
                    }
                }
            }
        }
        Ok(())
    }

    /// Per-value mean and standard deviation of the observations (a floor of 1e-3 on the std,
    /// so constant values such as an unused articulation stay finite), for [`ActNet::obs_norm`].
    pub fn normalization(&self) -> Option<(Vec<f32>, Vec<f32>)> {
        self.normalization_of(self.obs_dim, |row| row.to_vec())
    }

    /// [`Demos::normalization`] of the features of `net` ([`ActNet::raw_features`]: the
    /// observation and its relative features), for [`ActNet::obs_norm`].
    pub fn feature_normalization(&self, net: &ActNet) -> Option<(Vec<f32>, Vec<f32>)> {
        if net.obs_dim != self.obs_dim {
            return None;
        }
        self.normalization_of(net.feature_dim(), |row| net.raw_features(row))
    }

    fn normalization_of(
        &self,
        dim: usize,
        features: impl Fn(&[f32]) -> Vec<f32>,
    ) -> Option<(Vec<f32>, Vec<f32>)> {
        let n = self.len();
        if n == 0 || self.obs_dim == 0 || dim == 0 {
            return None;
        }
        let mut mean = vec![0f64; dim];
        let mut sq = vec![0f64; dim];
        for raw in self.obs.chunks_exact(self.obs_dim) {
            let row = features(raw);
            for (j, &x) in row.iter().enumerate() {
                mean[j] += x as f64;
                sq[j] += (x as f64).powi(2);
            }
        }
        let mean: Vec<f64> = mean.iter().map(|m| m / n as f64).collect();
        let std = sq
            .iter()
            .zip(&mean)
            .map(|(s, m)| ((s / n as f64 - m * m).max(0.0).sqrt().max(1e-3)) as f32)
            .collect();
        Some((mean.into_iter().map(|m| m as f32).collect(), std))
    }

    /// Samples held.
    pub fn len(&self) -> usize {
        self.task.len()
    }
    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.task.is_empty()
    }
}

/// Roll out the scripted experts with noisy execution on training variants (MT1 seed
/// `variant_seed`) and keep the successful episodes, labelled with the clean expert actions.
pub fn collect_demos(cfg: &ActConfig, variant_seed: u32) -> Result<Demos> {
    let mut d = Demos::for_net(&cfg.net);
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xde30);
    let k = cfg.net.chunk;
    for (ti, name) in cfg.net.tasks.iter().enumerate() {
        let task: Task = name.parse()?;
        let mut env = MetaWorldEnv::new(task)?;
        let variants = TaskVariant::mt1_all(task, variant_seed);
        let expert = ScriptedExpert::new(task);
        for e in 0..cfg.demos_per_task {
            d.attempted += 1;
            let mut obs = env.reset(&Reset::variant(&variants[e % variants.len()]))?;
            let (mut seen, mut labels) = (Vec::new(), Vec::new());
            let mut success_at = None;
            for step in 0..dillo_sim::metaworld::MAX_PATH_LENGTH {
                let clean: Vec<f32> = expert
                    .act(&obs)
                    .iter()
                    .map(|a| a.clamp(-1.0, 1.0))
                    .collect();
                let noisy: Vec<f32> = clean
                    .iter()
                    .map(|a| (a + cfg.action_noise as f32 * randn(&mut rng)).clamp(-1.0, 1.0))
                    .collect();
                seen.push(obs.clone());
                labels.push(clean);
                let s = env.step(&noisy)?;
                obs = s.obs;
                if s.success && success_at.is_none() {
                    success_at = Some(step);
                }
                if success_at.is_some_and(|t| step >= t + k) || s.truncated {
                    break;
                }
            }
            if success_at.is_some() {
                d.add_episode(ti as u32, &seen, &labels)?;
            }
        }
    }
    Ok(d)
}
