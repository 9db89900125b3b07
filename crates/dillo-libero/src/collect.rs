//! Decision-step collection on LIBERO: checkpoints x observation-noise levels x tasks, rolled out
//! on a pool of environment processes into a [`dillo_data`] dataset.
use std::path::{Path, PathBuf};

use dillo_bridge::BridgePool;
use dillo_collect::{policy_id, CollectReport, UnitProgress};
use dillo_data::{DatasetWriter, Dims};
use dillo_policy::{checkpoint, Device};
use serde::{Deserialize, Serialize};

use crate::rollout::{episode_rows, RolloutSettings};
use crate::suites::{plan, COLLECT_FIRST_INIT};
use crate::{LiberoError, Result};

/// What to collect (defaults in brackets).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CollectConfig {
    /// Policy checkpoints (the competency spectrum); all of one shape.
    pub policies: Vec<PathBuf>,
    /// Tasks, `"<suite>/<task>"`.
    pub tasks: Vec<String>,
    /// First initial state [`COLLECT_FIRST_INIT`, 20].
    pub first_init: usize,
    /// Episodes (initial states) per task, checkpoint and noise level [10].
    pub episodes_per_task: usize,
    /// Observation-noise standard deviations [0].
    pub obs_noise: Vec<f64>,
    /// Seed of the episodes' randomness [0].
    pub seed: u64,
    /// Sample chunks (true) or take the policy's deterministic chunk [true].
    pub stochastic: bool,
}

impl CollectConfig {
    /// A configuration with the defaults above.
    pub fn new(policies: Vec<PathBuf>, tasks: Vec<String>) -> Self {
        Self {
            policies,
            tasks,
            first_init: COLLECT_FIRST_INIT,
            episodes_per_task: 10,
            obs_noise: vec![0.0],
            seed: 0,
            stochastic: true,
        }
    }

    fn validate(&self) -> Result<()> {
        let bad = |m: &str| Err(LiberoError::Invalid(m.to_string()));
        if self.policies.is_empty() {
            return bad("give at least one policy checkpoint");
        }
        if self.obs_noise.is_empty() || self.obs_noise.iter().any(|s| !s.is_finite() || *s < 0.0) {
            return bad("observation noise levels must be finite and >= 0");
        }
        plan(&self.tasks, self.first_init, self.episodes_per_task).map(|_| ())
    }

    /// Shard index of (policy, noise level, task).
    fn unit(&self, policy: usize, noise: usize, task: usize) -> usize {
        (policy * self.obs_noise.len() + noise) * self.tasks.len() + task
    }
}

/// Run (or resume) a collection into `out`: one shard per (checkpoint, noise level, task), each
/// holding every decision step of its episodes, written task by task. A killed run resumes with
/// the same configuration and skips the shards already written. The rows do not depend on the
/// number of processes (every episode is seeded from its shard and initial state). `on_unit` sees the progress after each shard.
pub fn collect(
    pool: &mut BridgePool,
    cfg: &CollectConfig,
    out: &Path,
    mut on_unit: impl FnMut(UnitProgress),
) -> Result<CollectReport> {
    cfg.validate()?;
    let metas: Vec<_> = cfg
        .policies
        .iter()
        .map(|p| checkpoint::read_meta(p))
        .collect::<Result<_, _>>()?;
    let first = &metas[0];
    for (m, p) in metas.iter().zip(&cfg.policies) {
        if let Some(t) = cfg.tasks.iter().find(|t| !m.tasks.contains(t)) {
            return Err(LiberoError::Invalid(format!(
                "{} was not trained on {t}",
                p.display()
            )));
        }
        if (m.latent_dim, m.k, m.action_dim, m.obs_dim)
            != (first.latent_dim, first.k, first.action_dim, first.obs_dim)
        {
            return Err(LiberoError::Invalid(format!(
                "{} and {} differ in D_z, k or action size: one dataset needs one shape",
                p.display(),
                cfg.policies[0].display()
            )));
        }
    }
    let dims = Dims {
        latent: first.latent_dim,
        chunk_len: first.k,
        action_dim: first.action_dim,
        obs: first.obs_dim,
    };
    let identity = serde_json::to_value(cfg).expect("serialisable config");
    let config_json = serde_json::json!({
        "collect": identity,
        "env": "libero",
        "policies": metas.iter().zip(&cfg.policies).map(|(m, p)| serde_json::json!({
            "path": p, "id": policy_id(p), "label": m.label, "algo": m.algo.to_string(),
            "measured_success": m.measured_success, "command": m.command,
        })).collect::<Vec<_>>(),
    });
    let mut writer = DatasetWriter::create_or_resume(out, dims, config_json)?;
    if writer.info().config.get("collect") != Some(&identity) {
        return Err(LiberoError::Invalid(format!(
            "{} was collected with another configuration; use a new --out folder",
            out.display()
        )));
    }
    let done = writer.done_units();
    let total = cfg.policies.len() * cfg.obs_noise.len() * cfg.tasks.len();
    let mut report = CollectReport {
        units_total: total,
        units_skipped: done.len(),
        ..CollectReport::default()
    };
    let device = Device::Cpu;
    let policies: Vec<_> = cfg
        .policies
        .iter()
        .map(|p| checkpoint::load_any(p, &device))
        .collect::<Result<_, _>>()?;
    let ids: Vec<String> = cfg.policies.iter().map(|p| policy_id(p)).collect();
    // Task by task: every checkpoint and noise level of a task in one hand-out over the pool, so
    // each process builds a task's scene once (LIBERO keeps a few scenes loaded) and no process
    // idles while a shard's last episode runs; then that task's shards are written, in unit order.
    for (t, task) in cfg.tasks.iter().enumerate() {
        let episodes = plan(
            std::slice::from_ref(task),
            cfg.first_init,
            cfg.episodes_per_task,
        )?;
        let mut items = Vec::new();
        for p in 0..cfg.policies.len() {
            for n in 0..cfg.obs_noise.len() {
                let unit = cfg.unit(p, n, t);
                if !done.contains(&unit) {
                    items.extend(
                        episodes
                            .iter()
                            .cloned()
                            .enumerate()
                            .map(|(j, ep)| (unit, p, n, j, ep)),
                    );
                }
            }
        }
        if items.is_empty() {
            continue;
        }
        let per_episode = pool.map(items, |env, (unit, p, n, j, ep)| {
            let settings = RolloutSettings {
                obs_noise: cfg.obs_noise[n],
                stochastic: cfg.stochastic,
                seed: cfg.seed ^ (unit as u64).wrapping_mul(0x9E37_79B9),
            };
            let id = (unit * cfg.episodes_per_task + j) as u64;
            let rows = episode_rows(env, policies[p].as_ref(), &ids[p], &ep, id, &settings)?;
            Ok::<_, LiberoError>((unit, rows))
        })?;
        // the results come back in plan order, so each unit's episodes are adjacent
        let mut shards: Vec<(usize, Vec<Vec<dillo_data::DecisionStep>>)> = Vec::new();
        for (unit, rows) in per_episode {
            match shards.last_mut() {
                Some((u, eps)) if *u == unit => eps.push(rows),
                _ => shards.push((unit, vec![rows])),
            }
        }
        for (unit, episodes) in shards {
            let successes = episodes
                .iter()
                .filter(|rows| rows.first().is_some_and(|r| r.episode_success))
                .count();
            let rows: Vec<_> = episodes.into_iter().flatten().collect();
            writer.write_shard(unit, &rows)?;
            report.units_written += 1;
            report.episodes += cfg.episodes_per_task;
            report.successes += successes;
            report.tuples += rows.len();
            on_unit(UnitProgress {
                done: report.units_written + report.units_skipped,
                total,
                episodes: cfg.episodes_per_task,
                successes,
            });
        }
    }
    writer.finish()?;
    Ok(report)
}
