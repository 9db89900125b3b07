//! Episodes of a policy on a pool of environment processes, and their success per task and suite.
use dillo_bridge::{demos::item_seed, BridgeEnv, BridgePool};
use dillo_collect::{roll_out, EpisodeRules};
use dillo_data::DecisionStep;
use dillo_policy::eval::{pool_success, success_stats, PerTaskSuccess};
use dillo_policy::{Policy, SuccessStats};
use dillo_sim::TaskVariant;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::suites::{by_suite, Episode};
use crate::Result;

/// How episodes are run (defaults in brackets).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RolloutSettings {
    /// Std of the Gaussian noise on the observations the policy sees [0].
    pub obs_noise: f64,
    /// Sample chunks from the policy (true) or take its deterministic chunk [true].
    pub stochastic: bool,
    /// Run seed; each episode's randomness comes from (seed, task, initial state) [0].
    pub seed: u64,
}

impl Default for RolloutSettings {
    fn default() -> Self {
        Self {
            obs_noise: 0.0,
            stochastic: true,
            seed: 0,
        }
    }
}

/// What one episode did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    /// Task name.
    pub task: String,
    /// Initial state.
    pub init_state: usize,
    /// LIBERO's success check held (the episode then ends).
    pub success: bool,
    /// Environment steps taken.
    pub steps: usize,
    /// Decisions (chunks) executed.
    pub decisions: usize,
}

/// One checkpoint's evaluation (an entry of [`EvalFile`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointEval {
    /// Checkpoint folder.
    pub policy: std::path::PathBuf,
    /// Its label (`periodic-eval`, `final`, `threshold-0.50`, ...).
    pub label: String,
    /// Gradient updates behind it.
    pub train_updates: u64,
    /// Success over every episode.
    pub pooled: SuccessStats,
    /// Success per suite.
    pub per_suite: Vec<(String, SuccessStats)>,
    /// Success per task.
    pub per_task: PerTaskSuccess,
    /// Every episode.
    pub episodes: Vec<EpisodeOutcome>,
    /// Wall time of the evaluation, seconds.
    pub wall_s: f64,
}

/// What `dillo libero eval` writes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalFile {
    /// The command line.
    pub command: String,
    /// First initial state of every task.
    pub first_init: usize,
    /// Episodes per task.
    pub episodes_per_task: usize,
    /// The settings.
    pub settings: RolloutSettings,
    /// One entry per checkpoint, in the order given.
    pub results: Vec<CheckpointEval>,
}

/// Roll out one episode of `ep` on `env` and return its decision steps (one per chunk, every one
/// kept). `episode_id` goes into the rows.
pub fn episode_rows(
    env: &mut BridgeEnv,
    policy: &dyn Policy,
    policy_id: &str,
    ep: &Episode,
    episode_id: u64,
    settings: &RolloutSettings,
) -> Result<Vec<DecisionStep>> {
    env.set_task(&ep.task)?;
    let mut rng = ChaCha8Rng::seed_from_u64(item_seed(settings.seed, &ep.task, ep.init_state));
    let rules = EpisodeRules {
        stochastic: settings.stochastic,
        chunks_after_success: 0,
        variant_seed: 0,
    };
    Ok(roll_out(
        policy,
        policy_id,
        &ep.task,
        env,
        &TaskVariant::from_params(ep.init_state, Vec::new()),
        episode_id,
        settings.obs_noise,
        &rules,
        &mut rng,
        None,
    )?)
}

/// The outcome of an episode from its rows.
pub fn outcome_of(ep: &Episode, rows: &[DecisionStep]) -> EpisodeOutcome {
    EpisodeOutcome {
        task: ep.task.clone(),
        init_state: ep.init_state,
        success: rows.first().is_some_and(|r| r.episode_success),
        steps: rows.first().map_or(0, |r| r.episode_length as usize),
        decisions: rows.len(),
    }
}

/// Run every episode of `plan` with `policy`, spread over the pool's processes; outcomes come back
/// in plan order. `on_episode` sees each as it finishes (progress).
pub fn evaluate(
    pool: &mut BridgePool,
    policy: &dyn Policy,
    plan: &[Episode],
    settings: &RolloutSettings,
    on_episode: impl Fn(&EpisodeOutcome) + Sync,
) -> Result<Vec<EpisodeOutcome>> {
    pool.map(plan.to_vec(), |env, ep| -> Result<EpisodeOutcome> {
        let rows = episode_rows(env, policy, "eval", &ep, 0, settings)?;
        let out = outcome_of(&ep, &rows);
        on_episode(&out);
        Ok(out)
    })
}

/// Evaluate the checkpoint at `path` on every episode of `plan` ([`evaluate`]) and summarise it
/// per task and per suite.
pub fn evaluate_checkpoint(
    pool: &mut BridgePool,
    path: &std::path::Path,
    plan: &[Episode],
    settings: &RolloutSettings,
    on_episode: impl Fn(&EpisodeOutcome) + Sync,
) -> Result<CheckpointEval> {
    let policy = dillo_policy::checkpoint::load_any(path, &dillo_policy::Device::Cpu)?;
    let t0 = std::time::Instant::now();
    let outcomes = evaluate(pool, policy.as_ref(), plan, settings, on_episode)?;
    let (per_task, pooled) = success_by_task(&outcomes, settings.obs_noise);
    Ok(CheckpointEval {
        policy: path.to_path_buf(),
        label: policy.meta().label.clone(),
        train_updates: policy.meta().train_updates,
        pooled,
        per_suite: success_by_suite(&outcomes, settings.obs_noise),
        per_task,
        episodes: outcomes,
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

/// Success per task (in order of first appearance) and pooled over every episode.
pub fn success_by_task(
    outcomes: &[EpisodeOutcome],
    obs_noise: f64,
) -> (PerTaskSuccess, SuccessStats) {
    let mut tasks: Vec<(String, usize, usize)> = Vec::new();
    for o in outcomes {
        match tasks.iter_mut().find(|(t, _, _)| *t == o.task) {
            Some((_, s, n)) => {
                *s += o.success as usize;
                *n += 1;
            }
            None => tasks.push((o.task.clone(), o.success as usize, 1)),
        }
    }
    let per_task = tasks
        .into_iter()
        .map(|(t, s, n)| (t, success_stats(s, n, obs_noise, 0)))
        .collect();
    pool_success(per_task, obs_noise, 0)
}

/// Success per suite, pooled over each suite's episodes.
pub fn success_by_suite(
    outcomes: &[EpisodeOutcome],
    obs_noise: f64,
) -> Vec<(String, SuccessStats)> {
    by_suite(outcomes.iter().map(|o| (o.task.clone(), o.success)))
        .into_iter()
        .map(|(suite, wins)| {
            let s = wins.iter().filter(|&&w| w).count();
            (suite, success_stats(s, wins.len(), obs_noise, 0))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn o(task: &str, success: bool) -> EpisodeOutcome {
        EpisodeOutcome {
            task: task.into(),
            init_state: 0,
            success,
            steps: 1,
            decisions: 1,
        }
    }

    #[test]
    fn success_is_counted_per_task_and_per_suite() {
        let out = [
            o("libero_object/a", true),
            o("libero_object/a", false),
            o("libero_object/b", true),
            o("libero_goal/c", false),
        ];
        let (per_task, pooled) = success_by_task(&out, 0.0);
        assert_eq!(per_task.len(), 3);
        assert_eq!(per_task[0].0, "libero_object/a");
        assert_eq!((per_task[0].1.successes, per_task[0].1.episodes), (1, 2));
        assert_eq!((pooled.successes, pooled.episodes), (2, 4));
        let suites = success_by_suite(&out, 0.0);
        assert_eq!(suites[0].0, "libero_object");
        assert_eq!((suites[0].1.successes, suites[0].1.episodes), (2, 3));
        assert_eq!((suites[1].1.successes, suites[1].1.episodes), (0, 1));
    }
}
