//! ACT on LIBERO: scripted demonstrations in, checkpoints across a competency spectrum out.
use std::path::Path;

use dillo_bridge::demos::DemoIndex;
use dillo_bridge::BridgePool;
use dillo_policy::act::{ActConfig, ActPolicy, ActTrainer, Demos};
use dillo_policy::eval::PerTaskSuccess;
use dillo_policy::sac::PolicyTrainConfig;
use dillo_policy::{Device, PolicyError};

use crate::rollout::{evaluate, success_by_task, RolloutSettings};
use crate::suites::{plan, EVAL_FIRST_INIT};
use crate::{LiberoError, Result};

fn file_err(path: &Path, message: impl Into<String>) -> LiberoError {
    LiberoError::File {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

fn read_f64s(path: &Path) -> Result<Vec<f64>> {
    let bytes = std::fs::read(path).map_err(|e| file_err(path, e.to_string()))?;
    if bytes.len() % 8 != 0 {
        return Err(file_err(
            path,
            format!("{} bytes is not a whole number of f64 values", bytes.len()),
        ));
    }
    Ok(bytes
        .chunks_exact(8)
        .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
        .collect())
}

/// The task list of a demonstration folder: every task with at least one kept episode, in the
/// folder's order.
pub fn demo_tasks(index: &DemoIndex) -> Vec<String> {
    index
        .per_task
        .iter()
        .filter(|(_, kept, _)| *kept > 0)
        .map(|(t, _, _)| t.clone())
        .collect()
}

/// Read a folder written by `dillo bridge demos` (`demos.json`, `obs.f64`, `actions.f64`),
/// checking every size, and turn its kept episodes into ACT samples for the network of `cfg`
/// (episodes of tasks outside `cfg.net.tasks` are refused).
pub fn load_demos(dir: &Path, cfg: &ActConfig) -> Result<(Demos, DemoIndex)> {
    let index_path = dir.join("demos.json");
    let text =
        std::fs::read_to_string(&index_path).map_err(|e| file_err(&index_path, e.to_string()))?;
    let index: DemoIndex = serde_json::from_str(&text)
        .map_err(|e| file_err(&index_path, format!("not a demonstration index: {e}")))?;
    let net = &cfg.net;
    if (index.obs_dim, index.action_dim) != (net.obs_dim, net.action_dim) {
        return Err(file_err(
            &index_path,
            format!(
                "holds {}-value observations and {}-value actions; the ACT network takes {} and {}",
                index.obs_dim, index.action_dim, net.obs_dim, net.action_dim
            ),
        ));
    }
    let obs = read_f64s(&dir.join("obs.f64"))?;
    let actions = read_f64s(&dir.join("actions.f64"))?;
    let rows = obs.len() / net.obs_dim.max(1);
    if obs.len() != rows * net.obs_dim || actions.len() != rows * net.action_dim {
        return Err(file_err(
            dir,
            format!(
                "obs.f64 ({} values) and actions.f64 ({} values) do not hold the same number of rows",
                obs.len(),
                actions.len()
            ),
        ));
    }
    let mut demos = Demos::for_net(net);
    for e in &index.episodes {
        demos.attempted += 1;
        let Some(offset) = e.offset else { continue };
        let ep = &e.episode;
        if offset + ep.steps > rows {
            return Err(file_err(
                &index_path,
                format!(
                    "episode of {} at rows {offset}..{} runs past the {rows} rows recorded",
                    ep.task,
                    offset + ep.steps
                ),
            ));
        }
        let task = net
            .tasks
            .iter()
            .position(|t| *t == ep.task)
            .ok_or_else(|| {
                LiberoError::Invalid(format!(
                    "the demonstrations hold task {}, which the ACT network does not list",
                    ep.task
                ))
            })?;
        let o: Vec<Vec<f64>> = (offset..offset + ep.steps)
            .map(|r| obs[r * net.obs_dim..(r + 1) * net.obs_dim].to_vec())
            .collect();
        let a: Vec<Vec<f32>> = (offset..offset + ep.steps)
            .map(|r| {
                actions[r * net.action_dim..(r + 1) * net.action_dim]
                    .iter()
                    .map(|&x| x as f32)
                    .collect()
            })
            .collect();
        demos
            .add_episode(task as u32, &o, &a)
            .map_err(|e| file_err(dir, format!("episode of {}: {e}", ep.task)))?;
    }
    if demos.is_empty() {
        return Err(file_err(dir, "holds no successful episode to learn from"));
    }
    Ok((demos, index))
}

/// Train ACT on `demos` ([`ActTrainer::train_on`]): checkpoints, thresholds and resume as on
/// MetaWorld, every evaluation run through `pool` on LIBERO's initial states from
/// [`EVAL_FIRST_INIT`] (never a demonstration's). Returns the final per-task success.
pub fn train(
    pool: &mut BridgePool,
    cfg: ActConfig,
    tc: &PolicyTrainConfig,
    demos: &Demos,
    dev: &Device,
) -> Result<PerTaskSuccess> {
    let tasks = cfg.net.tasks.clone();
    let mut trainer = ActTrainer::new(cfg, dev)?;
    let seed = tc.eval_variant_seed as u64;
    let mut evaluator = |policy: &ActPolicy, episodes: usize| {
        let episodes_plan = plan(&tasks, EVAL_FIRST_INIT, episodes)
            .map_err(|e| PolicyError::InvalidConfig(e.to_string()))?;
        let settings = RolloutSettings {
            seed,
            ..RolloutSettings::default()
        };
        let outcomes = evaluate(pool, policy, &episodes_plan, &settings, |_| {}).map_err(|e| {
            PolicyError::InvalidInput(format!("evaluating through the bridge: {e}"))
        })?;
        Ok(success_by_task(&outcomes, 0.0))
    };
    Ok(trainer.train_on(tc, demos, &mut evaluator)?)
}
