//! Evaluation: success rate over held-out task variants with a 95 % Wilson interval, optionally
//! under Gaussian observation noise (added to the observation before the policy sees it; the
//! environment itself is untouched).
use dillo_sim::metaworld::MAX_PATH_LENGTH;
use dillo_sim::{Env, MetaWorldEnv, Reset, Task, TaskVariant};
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::types::SuccessStats;
use crate::Policy;
use dillo_nn::randn;

/// Default MT1 seed of the held-out evaluation variants (training uses seed 42).
pub const HELD_OUT_VARIANT_SEED: u32 = 1042;

pub use dillo_stats::{wilson_interval, wilson_interval_z};

/// Build [`SuccessStats`] from counts.
pub fn success_stats(
    successes: usize,
    episodes: usize,
    obs_noise: f64,
    variant_seed: u32,
) -> SuccessStats {
    let (lo, hi) = wilson_interval(successes, episodes);
    SuccessStats {
        successes,
        episodes,
        rate: if episodes == 0 {
            0.0
        } else {
            successes as f64 / episodes as f64
        },
        wilson_lo: lo,
        wilson_hi: hi,
        obs_noise,
        variant_seed,
    }
}

/// How to evaluate a policy.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalConfig {
    /// Episodes to run; they cycle through the 50 variants. Default 50.
    pub episodes: usize,
    /// Std of the Gaussian observation noise (0 = none). Default 0.
    pub obs_noise: f64,
    /// MT1 seed of the variants. Default [`HELD_OUT_VARIANT_SEED`] (1042).
    pub variant_seed: u32,
    /// Seed of the noise and sampling generator. Default 0.
    pub seed: u64,
    /// Sample chunks with `propose` instead of the deterministic `act`. Default false.
    pub stochastic: bool,
    /// Step limit per episode. Default 500 (MetaWorld's).
    pub max_steps: usize,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            episodes: 50,
            obs_noise: 0.0,
            variant_seed: HELD_OUT_VARIANT_SEED,
            seed: 0,
            stochastic: false,
            max_steps: MAX_PATH_LENGTH,
        }
    }
}

/// What one episode did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeOutcome {
    /// Success at any step.
    pub success: bool,
    /// Env steps taken (the episode stops at the first success).
    pub steps: usize,
    /// Sum of rewards.
    pub ret: f64,
}

/// Add `N(0, sigma^2)` noise to every observation value (no-op for `sigma = 0`).
pub fn add_obs_noise(obs: &[f64], sigma: f64, rng: &mut dyn RngCore) -> Vec<f64> {
    if sigma == 0.0 {
        return obs.to_vec();
    }
    obs.iter().map(|&o| o + sigma * randn(rng) as f64).collect()
}

/// Run one episode of `policy` on `task` in `variant`: one decision per chunk, each chunk executed
/// open-loop; stops at the first success or the step limit.
pub fn run_episode(
    policy: &dyn Policy,
    env: &mut MetaWorldEnv,
    variant: &TaskVariant,
    cfg: &EvalConfig,
    rng: &mut dyn RngCore,
) -> Result<EpisodeOutcome> {
    let task = env.task().name();
    let mut obs = env.reset(&Reset::variant(variant))?;
    let mut out = EpisodeOutcome {
        success: false,
        steps: 0,
        ret: 0.0,
    };
    while out.steps < cfg.max_steps {
        let seen = add_obs_noise(&obs, cfg.obs_noise, rng);
        let z = policy.encode(task, &seen)?;
        let chunk = if cfg.stochastic {
            policy.propose(&z, task, &seen, 1, rng)?.swap_remove(0)
        } else {
            policy.act(&z, task, &seen)?
        };
        for a in chunk.actions() {
            let s = env.step(a)?;
            out.steps += 1;
            out.ret += s.reward;
            obs = s.obs;
            if s.success {
                out.success = true;
                return Ok(out);
            }
            if s.truncated || out.steps >= cfg.max_steps {
                return Ok(out);
            }
        }
    }
    Ok(out)
}

/// Success rate of `policy` on `task` over `cfg.episodes` episodes of held-out variants.
pub fn evaluate(
    policy: &dyn Policy,
    env: &mut MetaWorldEnv,
    cfg: &EvalConfig,
) -> Result<SuccessStats> {
    let variants = TaskVariant::mt1_all(env.task(), cfg.variant_seed);
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut successes = 0;
    for e in 0..cfg.episodes {
        if run_episode(policy, env, &variants[e % variants.len()], cfg, &mut rng)?.success {
            successes += 1;
        }
    }
    Ok(success_stats(
        successes,
        cfg.episodes,
        cfg.obs_noise,
        cfg.variant_seed,
    ))
}

/// [`evaluate`] with a fresh environment for `task`.
pub fn evaluate_task(policy: &dyn Policy, task: Task, cfg: &EvalConfig) -> Result<SuccessStats> {
    let mut env = MetaWorldEnv::new(task)?;
    evaluate(policy, &mut env, cfg)
}

/// Success per task, by task name, in the policy's task order.
pub type PerTaskSuccess = Vec<(String, SuccessStats)>;

/// [`evaluate_task`] on every task of the policy's metadata with `cfg`; returns per-task success
/// and the success pooled over all tasks' episodes. Every task must be a MetaWorld task (a policy
/// of a bridged environment is evaluated through that environment).
pub fn evaluate_all_tasks(
    policy: &dyn Policy,
    cfg: &EvalConfig,
) -> Result<(PerTaskSuccess, SuccessStats)> {
    let mut per_task = Vec::new();
    for name in &policy.meta().tasks {
        let task: Task = name.parse()?;
        per_task.push((name.clone(), evaluate_task(policy, task, cfg)?));
    }
    Ok(pool_success(per_task, cfg.obs_noise, cfg.variant_seed))
}

/// The success pooled over every task's episodes, returned beside the per-task figures.
pub fn pool_success(
    per_task: PerTaskSuccess,
    obs_noise: f64,
    variant_seed: u32,
) -> (PerTaskSuccess, SuccessStats) {
    let (s, n) = per_task.iter().fold((0, 0), |(s, n), (_, st)| {
        (s + st.successes, n + st.episodes)
    });
    let pooled = success_stats(s, n, obs_noise, variant_seed);
    (per_task, pooled)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn obs_noise_is_zero_mean_with_the_requested_spread() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let obs = vec![0.5; 20_000];
        let noisy = add_obs_noise(&obs, 0.05, &mut rng);
        let d: Vec<f64> = noisy.iter().map(|x| x - 0.5).collect();
        let mean = d.iter().sum::<f64>() / d.len() as f64;
        let sd = (d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / d.len() as f64).sqrt();
        assert!(
            mean.abs() < 0.002 && (sd - 0.05).abs() < 0.002,
            "{mean} {sd}"
        );
        assert_eq!(add_obs_noise(&obs[..3], 0.0, &mut rng), obs[..3].to_vec());
    }
}
