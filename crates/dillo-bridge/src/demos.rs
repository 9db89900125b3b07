//! Scripted-expert demonstrations recorded through the bridge (state-based, success-filtered).
//!
//! Each episode resets a task at an initial state, then asks the environment's scripted expert
//! (the EXPERT request) for an action at every step, executes that action plus Gaussian noise
//! (for state diversity, as the MetaWorld ACT demonstrations do) and records the observation with
//! the *clean* expert action as the label. Only episodes that reach the task's success check are
//! kept. Episodes are independent items of a [`BridgePool`], seeded by (seed, task, init state), so
//! the result does not depend on the number of workers.
use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::env::BridgeEnv;
use crate::error::{BridgeError, Result};
use crate::pool::BridgePool;

/// Settings of [`record`] (defaults in brackets).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemoConfig {
    /// Tasks to record.
    pub tasks: Vec<String>,
    /// Initial states per task (0, 1, ...) [10].
    pub episodes_per_task: usize,
    /// Std of the Gaussian noise on executed actions, in action units [0.05].
    pub action_noise: f64,
    /// Steps recorded after the first success (so a chunk policy sees the end) [10].
    pub post_success_steps: usize,
    /// Seed of the noise [0].
    pub seed: u64,
}

impl Default for DemoConfig {
    fn default() -> Self {
        Self {
            tasks: Vec::new(),
            episodes_per_task: 10,
            action_noise: 0.05,
            post_success_steps: 10,
            seed: 0,
        }
    }
}

/// One recorded episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemoEpisode {
    /// Task name.
    pub task: String,
    /// Initial-state index.
    pub init_state: usize,
    /// Whether the success check held at some step.
    pub success: bool,
    /// Step of the first success.
    pub success_step: Option<usize>,
    /// Observations, one per step (before the step's action).
    #[serde(skip)]
    pub obs: Vec<Vec<f64>>,
    /// The clean expert actions, one per step.
    #[serde(skip)]
    pub actions: Vec<Vec<f64>>,
    /// Steps recorded.
    pub steps: usize,
    /// Wall time of the episode, seconds.
    pub wall_s: f64,
}

fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    // Box-Muller.
    let u1: f64 = rng.gen_range(f64::EPSILON..1.0);
    let u2: f64 = rng.gen();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// The seed of the episode of `task` from `init_state` under run seed `seed`: the same whichever
/// worker runs it, different for every (task, initial state).
pub fn item_seed(seed: u64, task: &str, init_state: usize) -> u64 {
    // FNV-1a over the task name, mixed with the seed and the init state.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in task.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
    }
    h ^ seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ (init_state as u64).rotate_left(32)
}

/// Record one episode on `env`.
pub fn record_episode(
    env: &mut BridgeEnv,
    task: &str,
    init_state: usize,
    cfg: &DemoConfig,
) -> Result<DemoEpisode> {
    let t0 = std::time::Instant::now();
    let max_steps = env.hello().max_steps.max(1);
    let mut rng = ChaCha8Rng::seed_from_u64(item_seed(cfg.seed, task, init_state));
    let mut obs = env.reset_task(task, init_state)?;
    let mut ep = DemoEpisode {
        task: task.to_string(),
        init_state,
        success: false,
        success_step: None,
        obs: Vec::new(),
        actions: Vec::new(),
        steps: 0,
        wall_s: 0.0,
    };
    for step in 0..max_steps {
        let clean = env.expert_action()?;
        let noisy: Vec<f64> = clean
            .iter()
            .map(|&a| (a + cfg.action_noise * gaussian(&mut rng)).clamp(-1.0, 1.0))
            .collect();
        let (next, _reward, flags) = env.step_raw(&noisy)?;
        ep.obs.push(std::mem::replace(&mut obs, next));
        ep.actions.push(clean);
        if flags & 1 != 0 && ep.success_step.is_none() {
            ep.success = true;
            ep.success_step = Some(step);
        }
        let done_after_success = ep
            .success_step
            .is_some_and(|s| step >= s + cfg.post_success_steps);
        if flags & 0b110 != 0 || done_after_success {
            break;
        }
    }
    ep.steps = ep.obs.len();
    ep.wall_s = t0.elapsed().as_secs_f64();
    Ok(ep)
}

/// Record every (task, init state) of `cfg` on the pool's workers; returns all episodes (failed
/// ones included, so success rates can be reported), in task-then-init-state order.
/// `on_episode` is called as each finishes (progress). The initial states are 0, 1, ...
/// ([`record_from`] starts elsewhere).
pub fn record(
    pool: &mut BridgePool,
    cfg: &DemoConfig,
    on_episode: impl Fn(&DemoEpisode) + Sync,
) -> Result<Vec<DemoEpisode>> {
    record_from(pool, cfg, 0, on_episode)
}

/// [`record`] from initial states `first_init .. first_init + cfg.episodes_per_task` of every
/// task. On LIBERO, states from 50 on are sampled placements (`bridges/libero/libero_adapter.py`),
/// disjoint from the 50 fixed ones that evaluation, collection and steering use. Each episode's
/// initial state is in its [`DemoEpisode::init_state`] (and so in `demos.json`).
pub fn record_from(
    pool: &mut BridgePool,
    cfg: &DemoConfig,
    first_init: usize,
    on_episode: impl Fn(&DemoEpisode) + Sync,
) -> Result<Vec<DemoEpisode>> {
    if cfg.tasks.is_empty() || cfg.episodes_per_task == 0 {
        return Err(BridgeError::InvalidInput(
            "no demonstrations to record: give at least one task and one episode".into(),
        ));
    }
    if !(cfg.action_noise.is_finite() && cfg.action_noise >= 0.0) {
        return Err(BridgeError::InvalidInput(format!(
            "action noise must be a finite value >= 0, got {}",
            cfg.action_noise
        )));
    }
    let items: Vec<(String, usize)> = cfg
        .tasks
        .iter()
        .flat_map(|t| (first_init..first_init + cfg.episodes_per_task).map(move |i| (t.clone(), i)))
        .collect();
    pool.map(items, |env, (task, i)| {
        let ep = record_episode(env, &task, i, cfg)?;
        on_episode(&ep);
        Ok(ep)
    })
}

/// What `demos.json` holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DemoIndex {
    /// Environment name.
    pub env: String,
    /// Observation length.
    pub obs_dim: usize,
    /// Action length.
    pub action_dim: usize,
    /// The settings.
    pub config: DemoConfig,
    /// Every attempted episode; `offset` rows into the arrays for the kept ones.
    pub episodes: Vec<IndexedEpisode>,
    /// Kept (successful) episodes per task: (task, kept, attempted).
    pub per_task: Vec<(String, usize, usize)>,
    /// The command line that recorded them.
    pub command: String,
}

/// An episode's entry in [`DemoIndex`].
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IndexedEpisode {
    /// The episode's facts.
    #[serde(flatten)]
    pub episode: DemoEpisode,
    /// First row in `obs.f64` / `actions.f64` (kept episodes only).
    pub offset: Option<usize>,
}

/// Write the successful episodes of `episodes` into folder `dir`: `obs.f64` and `actions.f64`
/// (little-endian f64 rows, row-major) and `demos.json` (index, settings, per-task success).
/// The folder is replaced atomically ([`dillo_sim::atomic::replace_dir`]).
pub fn save(
    dir: &Path,
    env: &crate::Hello,
    cfg: &DemoConfig,
    episodes: &[DemoEpisode],
    command: &str,
) -> Result<DemoIndex> {
    let (mut obs, mut act) = (Vec::new(), Vec::new());
    let mut rows = 0;
    let mut indexed = Vec::new();
    for ep in episodes {
        let offset = if ep.success {
            let o = rows;
            for (x, a) in ep.obs.iter().zip(&ep.actions) {
                obs.extend(crate::protocol::f64_bytes(x.iter().copied()));
                act.extend(crate::protocol::f64_bytes(a.iter().copied()));
                rows += 1;
            }
            Some(o)
        } else {
            None
        };
        indexed.push(IndexedEpisode {
            episode: ep.clone(),
            offset,
        });
    }
    let per_task = cfg
        .tasks
        .iter()
        .map(|t| {
            let of_task = episodes.iter().filter(|e| &e.task == t);
            let kept = of_task.clone().filter(|e| e.success).count();
            (t.clone(), kept, of_task.count())
        })
        .collect();
    let index = DemoIndex {
        env: env.name.clone(),
        obs_dim: env.obs_dim,
        action_dim: env.action_dim,
        config: cfg.clone(),
        episodes: indexed,
        per_task,
        command: command.to_string(),
    };
    let text = serde_json::to_string_pretty(&index)
        .map_err(|e| BridgeError::InvalidInput(format!("cannot encode demos.json: {e}")))?;
    dillo_sim::atomic::replace_dir(dir, |tmp| -> Result<()> {
        for (file, bytes) in [
            ("obs.f64", &obs[..]),
            ("actions.f64", &act[..]),
            ("demos.json", text.as_bytes()),
        ] {
            dillo_sim::atomic::write_file(&tmp.join(file), bytes)?;
        }
        Ok(())
    })?;
    Ok(index)
}
