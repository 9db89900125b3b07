//! ACT on LIBERO: scripted demonstrations in, checkpoints across a competency spectrum out.
use std::path::Path;

use dillo_bridge::demos::DemoIndex;
use dillo_bridge::BridgePool;
use dillo_policy::act::{ActConfig, ActEvalRecord, ActPolicy, ActTrainer, Demos};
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
    let index = read_index(dir)?;
    Ok((demos_of(dir, &index, cfg)?, index))
}

/// The `demos.json` of a demonstration folder.
fn read_index(dir: &Path) -> Result<DemoIndex> {
    let index_path = dir.join("demos.json");
    let text =
        std::fs::read_to_string(&index_path).map_err(|e| file_err(&index_path, e.to_string()))?;
    serde_json::from_str(&text)
        .map_err(|e| file_err(&index_path, format!("not a demonstration index: {e}")))
}

/// [`load_demos`] with the folder's index already read.
fn demos_of(dir: &Path, index: &DemoIndex, cfg: &ActConfig) -> Result<Demos> {
    let index_path = dir.join("demos.json");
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
    Ok(demos)
}

/// How `dillo libero train-act` shapes and trains the network; the defaults are the per-suite
/// network of [`crate::suites::act_net`] and [`ActConfig`]'s schedule, with 10-step chunks.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainOptions {
    /// Gradient updates [3000].
    pub updates: usize,
    /// Batch size [64].
    pub batch: usize,
    /// Peak learning rate [1e-3].
    pub lr: f64,
    /// Seed of the initialisation and the batches [0].
    pub seed: u64,
    /// Chunk length k, steps predicted and executed per decision [10].
    pub chunk: usize,
    /// Embedding width [64].
    pub embed: usize,
    /// Encoder and decoder layers, each [2].
    pub layers: usize,
    /// Feed-forward width [256].
    pub ff: usize,
    /// Mixture modes of the action head [5].
    pub modes: usize,
    /// The relative-position tokens (object - hand, target - object) [true].
    pub relative_tokens: bool,
    /// Normalise the features by the demonstrations' mean and std, saved with the network [true].
    pub normalize: bool,
}

impl Default for TrainOptions {
    fn default() -> Self {
        let net = crate::suites::act_net(Vec::new());
        let act = ActConfig::default();
        Self {
            updates: act.updates,
            batch: act.batch_size,
            lr: act.lr,
            seed: act.seed,
            chunk: 10,
            embed: net.embed,
            layers: net.enc_layers,
            ff: net.ff,
            modes: net.modes,
            relative_tokens: true,
            normalize: true,
        }
    }
}

/// The training configuration and samples for the demonstration folder `dir` with `opts`: every
/// task with a kept episode, the network sized by `opts`, the features normalised over the
/// demonstrations unless `opts.normalize` is off.
pub fn prepare_training(dir: &Path, opts: &TrainOptions) -> Result<(ActConfig, Demos)> {
    if opts.updates == 0 || opts.batch == 0 {
        return Err(LiberoError::Invalid(
            "ACT training needs at least one update and a batch of at least one".into(),
        ));
    }
    if !(opts.lr.is_finite() && opts.lr > 0.0) {
        return Err(LiberoError::Invalid(format!(
            "the learning rate must be a finite value > 0, got {}",
            opts.lr
        )));
    }
    let index = read_index(dir)?;
    let mut net = crate::suites::act_net(demo_tasks(&index));
    net.chunk = opts.chunk;
    net.embed = opts.embed;
    net.enc_layers = opts.layers;
    net.dec_layers = opts.layers;
    net.ff = opts.ff;
    net.modes = opts.modes;
    if !opts.relative_tokens {
        net.rel.clear();
    }
    let mut cfg = ActConfig {
        net,
        demos_per_task: index.config.episodes_per_task,
        action_noise: index.config.action_noise,
        updates: opts.updates,
        batch_size: opts.batch,
        lr: opts.lr,
        seed: opts.seed,
        ..ActConfig::default()
    };
    let demos = demos_of(dir, &index, &cfg)?;
    if opts.normalize {
        cfg.net.obs_norm = demos.feature_normalization(&cfg.net);
    }
    Ok((cfg, demos))
}

/// Train ACT on `demos` ([`ActTrainer::train_on`]): checkpoints, thresholds and resume as on
/// MetaWorld, every evaluation run through `pool` on LIBERO's initial states from
/// [`EVAL_FIRST_INIT`] (never a demonstration's), with sampled chunks when `stochastic_eval`
/// (as collection runs the policy) or the most likely mode's mean chunk. Returns the final
/// per-task success.
pub fn train(
    pool: &mut BridgePool,
    cfg: ActConfig,
    tc: &PolicyTrainConfig,
    demos: &Demos,
    stochastic_eval: bool,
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
            stochastic: stochastic_eval,
            ..RolloutSettings::default()
        };
        let outcomes = evaluate(pool, policy, &episodes_plan, &settings, |_| {}).map_err(|e| {
            PolicyError::InvalidInput(format!("evaluating through the bridge: {e}"))
        })?;
        Ok(success_by_task(&outcomes, 0.0))
    };
    Ok(trainer.train_on(tc, demos, &mut evaluator)?)
}

/// Folder under a training run where [`keep_best`] copies the best periodic checkpoint.
pub const BEST: &str = "best";

/// The best of a run's periodic evaluations: the highest pooled success, the later one on a tie
/// (more updates behind the same measured success). `None` without evaluations.
pub fn best_eval(records: &[ActEvalRecord]) -> Option<&ActEvalRecord> {
    records
        .iter()
        .fold(None, |best: Option<&ActEvalRecord>, r| match best {
            Some(b) if b.success.rate > r.success.rate => Some(b),
            _ => Some(r),
        })
}

/// Read a run's `evals.jsonl` (one [`ActEvalRecord`] a line).
pub fn read_evals(out: &Path) -> Result<Vec<ActEvalRecord>> {
    let path = out.join("evals.jsonl");
    let text = std::fs::read_to_string(&path).map_err(|e| file_err(&path, e.to_string()))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l)
                .map_err(|e| file_err(&path, format!("line {}: not an evaluation: {e}", i + 1)))
        })
        .collect()
}

/// Copy the checkpoint of the best periodic evaluation ([`best_eval`]; its weights are
/// `OUT/evals/step-N`) to `OUT/best`, replacing an older copy. Returns that evaluation, or
/// `None` when the run has none (or kept no periodic checkpoints).
pub fn keep_best(out: &Path) -> Result<Option<ActEvalRecord>> {
    let records = match read_evals(out) {
        Ok(r) => r,
        Err(_) if !out.join("evals.jsonl").exists() => return Ok(None),
        Err(e) => return Err(e),
    };
    let Some(best) = best_eval(&records) else {
        return Ok(None);
    };
    let src = out.join("evals").join(format!("step-{:09}", best.updates));
    if !src.is_dir() {
        return Ok(None);
    }
    let dst = out.join(BEST);
    if dst.exists() {
        std::fs::remove_dir_all(&dst).map_err(|e| file_err(&dst, e.to_string()))?;
    }
    std::fs::create_dir_all(&dst).map_err(|e| file_err(&dst, e.to_string()))?;
    for entry in std::fs::read_dir(&src).map_err(|e| file_err(&src, e.to_string()))? {
        let entry = entry.map_err(|e| file_err(&src, e.to_string()))?;
        if entry.path().is_file() {
            std::fs::copy(entry.path(), dst.join(entry.file_name()))
                .map_err(|e| file_err(&entry.path(), e.to_string()))?;
        }
    }
    Ok(Some(best.clone()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use dillo_policy::eval::success_stats;

    fn rec(updates: u64, wins: usize) -> ActEvalRecord {
        ActEvalRecord {
            updates,
            wall_s: 0.0,
            nll: 0.0,
            lr: 1e-3,
            success: success_stats(wins, 10, 0.0, 0),
            per_task: Vec::new(),
        }
    }

    #[test]
    fn the_best_evaluation_is_the_highest_and_the_latest_on_a_tie() {
        assert!(best_eval(&[]).is_none());
        let r = [rec(500, 2), rec(1000, 7), rec(1500, 5), rec(2000, 7)];
        assert_eq!(best_eval(&r).unwrap().updates, 2000);
        assert_eq!(best_eval(&r[..3]).unwrap().updates, 1000);
    }

    #[test]
    fn keep_best_copies_that_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path();
        assert!(keep_best(out).unwrap().is_none());
        let lines: Vec<String> = [rec(500, 2), rec(1000, 7), rec(1500, 5)]
            .iter()
            .map(|r| serde_json::to_string(r).unwrap())
            .collect();
        std::fs::write(out.join("evals.jsonl"), lines.join("\n") + "\n").unwrap();
        for u in [500, 1000, 1500] {
            let d = out.join("evals").join(format!("step-{u:09}"));
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(d.join("meta.json"), format!("{u}")).unwrap();
        }
        assert_eq!(keep_best(out).unwrap().unwrap().updates, 1000);
        let kept = std::fs::read_to_string(out.join(BEST).join("meta.json")).unwrap();
        assert_eq!(kept, "1000");
    }
}
