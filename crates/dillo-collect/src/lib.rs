//! # dillo-collect
//!
//! Distillation data collection: every policy checkpoint x observation-noise level is rolled out on
//! MT1 task variants; episodes are cut into decision steps (one per executed chunk) with the policy's
//! latent z_t, the executed chunk, the noise-free observations at t and t+k, the privileged states along
//! the chunk and the episode's outcome, and written as a [`dillo_data`] dataset.
//!
//! The collection plan is a fixed list of *units* (checkpoint, noise level, block of episodes); each
//! unit becomes one shard, written atomically. A killed run resumes by skipping the units already
//! written, and produces the same data as an uninterrupted one (every episode's randomness is seeded
//! from the collection seed and the episode id).
use std::path::PathBuf;
use std::sync::Mutex;

use dillo_data::{ChunkStates, DataError, DatasetWriter, DecisionStep, Dims, SamplingMode};
use dillo_policy::eval::add_obs_noise;
use dillo_policy::{checkpoint, ActionChunk, Device, Policy, PolicyError};
use dillo_sim::render::RenderError;
use dillo_sim::{Env, MetaWorldEnv, PrivilegedState, Reset, SimError, Snapshot, Task, TaskVariant};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Errors of a collection run.
#[derive(Debug, thiserror::Error)]
pub enum CollectError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error(transparent)]
    Data(#[from] DataError),
    #[error("frames: {0}")]
    Render(#[from] RenderError),
    #[error("{0}")]
    Config(String),
}

/// What to collect. Every field has a documented default in [`CollectConfig::new`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CollectConfig {
    /// The task.
    pub task: Task,
    /// Policy checkpoint folders (the competency spectrum).
    pub policies: Vec<PathBuf>,
    /// Observation-noise standard deviations; each policy runs at each. Default `[0.0]`.
    pub obs_noise: Vec<f64>,
    /// Episodes per (policy, noise) pair.
    pub episodes: usize,
    /// Seed of the MT1 variant list episodes cycle through. Default 42 (training variants).
    pub variant_seed: u32,
    /// Seed of the episodes' randomness (noise, chunk sampling, sampling windows). Default 0.
    pub seed: u64,
    /// Which decision steps are kept. Default: the authors' option.
    pub sampling: SamplingMode,
    /// Episodes per shard (the unit of resumption). Default 10.
    pub episodes_per_shard: usize,
    /// Sample chunks from the policy (true) or take its deterministic chunk. Default true.
    pub stochastic: bool,
    /// Chunks run after the first success before the episode is cut. Default 3.
    pub chunks_after_success: usize,
    /// Worker threads (each with its own simulator and policies). Default 2.
    pub workers: usize,
    /// RGB frames of every kept decision step (none by default). Rendering is offscreen on the CPU.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frames: Option<FrameConfig>,
}

/// Which frames a collection stores (see [`dillo_data::frames`] for the layout).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameConfig {
    /// Cameras. Default `["corner3"]` (upright, the whole table; MetaWorld's `corner` is upside down).
    pub cameras: Vec<String>,
    /// Frame size. Default 320 x 240.
    pub width: u32,
    pub height: u32,
    /// Every m-th env step of a chunk, plus its last (o_{t+k}). Default 1: k + 1 frames per chunk.
    pub every: usize,
    /// JPEG quality. Default 90.
    pub jpeg_quality: u8,
}

impl Default for FrameConfig {
    fn default() -> Self {
        FrameConfig {
            cameras: vec!["corner3".into()],
            width: 320,
            height: 240,
            every: 1,
            jpeg_quality: 90,
        }
    }
}

impl FrameConfig {
    /// Offsets within a chunk of `k` steps at which frames are taken: 0, m, 2m, ... and k.
    pub fn offsets(&self, k: usize) -> Vec<usize> {
        let mut v: Vec<usize> = (0..=k).step_by(self.every.max(1)).collect();
        if v.last() != Some(&k) {
            v.push(k);
        }
        v
    }
}

impl CollectConfig {
    /// A configuration with the defaults above.
    pub fn new(task: Task, policies: Vec<PathBuf>, episodes: usize) -> Self {
        Self {
            task,
            policies,
            obs_noise: vec![0.0],
            episodes,
            variant_seed: 42,
            seed: 0,
            sampling: SamplingMode::default(),
            episodes_per_shard: 10,
            stochastic: true,
            chunks_after_success: 3,
            workers: 2,
            frames: None,
        }
    }

    fn validate(&self) -> Result<(), CollectError> {
        let bad = |m: &str| Err(CollectError::Config(m.to_string()));
        if self.policies.is_empty() {
            return bad("give at least one policy checkpoint");
        }
        if self.obs_noise.is_empty() || self.obs_noise.iter().any(|s| !s.is_finite() || *s < 0.0) {
            return bad("observation noise levels must be finite and >= 0");
        }
        if self.episodes == 0 || self.episodes_per_shard == 0 || self.workers == 0 {
            return bad("episodes, episodes per shard and workers must be at least 1");
        }
        if let Some(f) = &self.frames {
            if f.cameras.is_empty() || f.every == 0 || f.width == 0 || f.height == 0 {
                return bad("frames need at least one camera, every >= 1 and a non-empty size");
            }
        }
        Ok(())
    }

    /// The plan: one unit per (policy, noise, block of episodes).
    pub fn units(&self) -> Vec<Unit> {
        let blocks = self.episodes.div_ceil(self.episodes_per_shard);
        let mut units = Vec::new();
        for p in 0..self.policies.len() {
            for n in 0..self.obs_noise.len() {
                for b in 0..blocks {
                    let first = b * self.episodes_per_shard;
                    let count = self.episodes_per_shard.min(self.episodes - first);
                    units.push(Unit {
                        index: units.len(),
                        policy: p,
                        noise: n,
                        first_episode: first,
                        episodes: count,
                    });
                }
            }
        }
        units
    }
}

/// One shard's worth of episodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Unit {
    pub index: usize,
    pub policy: usize,
    pub noise: usize,
    /// Index of the first episode within its (policy, noise) pair.
    pub first_episode: usize,
    pub episodes: usize,
}

/// What a run did.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct CollectReport {
    pub units_total: usize,
    pub units_written: usize,
    pub units_skipped: usize,
    pub episodes: usize,
    pub successes: usize,
    pub tuples: usize,
}

/// The short id of a checkpoint folder in the rows (`policy_id`): its last two path components.
pub fn policy_id(path: &std::path::Path) -> String {
    let mut parts: Vec<String> = path
        .components()
        .rev()
        .take(2)
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    parts.reverse();
    parts.join("/")
}

fn push_state(s: &mut ChunkStates, p: &PrivilegedState) {
    s.hand.extend(p.hand);
    s.tcp.extend(p.tcp);
    s.gripper.push(p.gripper_opening);
    s.object_pos.extend(p.object_pos);
    s.object_quat.extend(p.object_quat);
    s.touching.push(p.touching());
    s.obj_to_target.push(p.obj_to_target);
}

/// How one episode is rolled out and cut ([`roll_out`]); [`CollectConfig::episode_rules`] gives
/// a collection's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeRules {
    /// Sample chunks from the policy (true) or take its deterministic chunk.
    pub stochastic: bool,
    /// Chunks run after the first success before the episode is cut (an environment that ends
    /// the episode at success, as LIBERO does, stops there).
    pub chunks_after_success: usize,
    /// Recorded in every row (`variant_seed`): the seed of the variant list, 0 where the
    /// environment has fixed initial states.
    pub variant_seed: u32,
}

impl CollectConfig {
    /// The per-episode part of the configuration.
    pub fn episode_rules(&self) -> EpisodeRules {
        EpisodeRules {
            stochastic: self.stochastic,
            chunks_after_success: self.chunks_after_success,
            variant_seed: self.variant_seed,
        }
    }
}

/// Roll out one episode and return its decision steps (before sampling).
#[allow(clippy::too_many_arguments)]
pub fn collect_episode(
    policy: &dyn Policy,
    policy_id: &str,
    env: &mut MetaWorldEnv,
    variant: &TaskVariant,
    episode_id: u64,
    obs_noise: f64,
    cfg: &CollectConfig,
    rng: &mut ChaCha8Rng,
) -> Result<Vec<DecisionStep>, CollectError> {
    collect_episode_with_snapshots(
        policy, policy_id, env, variant, episode_id, obs_noise, cfg, rng, None,
    )
}

/// [`collect_episode`], also keeping the simulator snapshot before each decision (to render the kept
/// decisions' frames afterwards without rendering every step).
#[allow(clippy::too_many_arguments)]
pub fn collect_episode_with_snapshots(
    policy: &dyn Policy,
    policy_id: &str,
    env: &mut MetaWorldEnv,
    variant: &TaskVariant,
    episode_id: u64,
    obs_noise: f64,
    cfg: &CollectConfig,
    rng: &mut ChaCha8Rng,
    snapshots: Option<&mut Vec<Snapshot>>,
) -> Result<Vec<DecisionStep>, CollectError> {
    let task = env.task().name();
    let rules = cfg.episode_rules();
    roll_out(
        policy, policy_id, task, env, variant, episode_id, obs_noise, &rules, rng, snapshots,
    )
}

/// Roll out one episode of the task named `task` in any environment (MetaWorld in-process, LIBERO
/// through the bridge) and return its decision steps (before sampling): one per executed chunk,
/// with the latent of the (noisy) observation the policy saw, the noise-free observations at t and
/// t + k and the privileged states along the chunk. `snapshots`, when given, receives the
/// simulator state before each decision.
#[allow(clippy::too_many_arguments)]
pub fn roll_out<E: Env + ?Sized>(
    policy: &dyn Policy,
    policy_id: &str,
    task: &str,
    env: &mut E,
    variant: &TaskVariant,
    episode_id: u64,
    obs_noise: f64,
    rules: &EpisodeRules,
    rng: &mut ChaCha8Rng,
    mut snapshots: Option<&mut Vec<Snapshot>>,
) -> Result<Vec<DecisionStep>, CollectError> {
    let k = policy.k();
    let max_steps = env.spec().max_episode_steps;
    let mut obs = env.reset(&Reset::variant(variant))?;
    let mut rows: Vec<DecisionStep> = Vec::new();
    let mut t = 0usize;
    let mut success_step: Option<usize> = None;
    let mut chunks_since_success = 0usize;
    while t < max_steps {
        let seen = add_obs_noise(&obs, obs_noise, rng);
        let z = policy.encode(task, &seen)?;
        let chunk = if rules.stochastic {
            policy.propose(&z, task, &seen, 1, rng)?.swap_remove(0)
        } else {
            policy.act(&z, task, &seen)?
        };
        let obs_t = obs.clone();
        if let Some(snaps) = snapshots.as_deref_mut() {
            snaps.push(env.snapshot()?);
        }
        let run = run_chunk(env, &chunk, k)?;
        t += run.executed as usize;
        obs = run.obs;
        if run.success {
            success_step.get_or_insert(t - run.executed as usize + run.first_success_offset);
        }
        let (states, reward, chunk_success, executed, start_goal, ended) = (
            run.states,
            run.reward,
            run.success,
            run.executed,
            run.goal,
            run.terminated,
        );
        rows.push(DecisionStep {
            episode_id,
            decision_index: rows.len() as u32,
            env_step: (t - executed as usize) as u32,
            task: task.to_string(),
            variant_index: variant.index as u32,
            variant_seed: rules.variant_seed,
            policy_id: policy_id.to_string(),
            obs_noise: obs_noise as f32,
            latent: z.into_vec(),
            chunk: chunk.into_vec(),
            obs_t,
            obs_tk: obs.clone(),
            goal: start_goal,
            states,
            steps_executed: executed,
            chunk_reward: reward as f32,
            chunk_success,
            episode_success: false,
            episode_success_step: -1,
            episode_length: 0,
        });
        if ended {
            break;
        }
        if success_step.is_some() {
            chunks_since_success += 1;
            if chunks_since_success > rules.chunks_after_success {
                break;
            }
        }
    }
    for r in &mut rows {
        r.episode_success = success_step.is_some();
        r.episode_success_step = success_step.map_or(-1, |s| s as i32);
        r.episode_length = t as u32;
    }
    Ok(rows)
}

/// What executing one chunk did: the privileged states at its k + 1 instants (padded with the last
/// when the episode ended early), the summed reward, whether the task was solved, the steps
/// executed, the final observation, and the goal.
pub struct ChunkRun {
    pub states: ChunkStates,
    pub reward: f64,
    pub success: bool,
    /// Offset (1-based step within the chunk) of the first success, when `success`.
    pub first_success_offset: usize,
    pub executed: u32,
    pub obs: Vec<f64>,
    pub goal: [f64; 3],
    /// The environment ended the episode (it terminated, e.g. LIBERO at success, or truncated it).
    pub terminated: bool,
}

/// Execute `chunk` open-loop in `env` from its current state, recording what the teacher needs.
pub fn run_chunk<E: Env + ?Sized>(
    env: &mut E,
    chunk: &ActionChunk,
    k: usize,
) -> Result<ChunkRun, CollectError> {
    let mut states = ChunkStates::default();
    let start = env.privileged_state()?;
    push_state(&mut states, &start);
    let (mut reward, mut success, mut executed, mut first) = (0.0f64, false, 0u32, 0usize);
    let mut ended = false;
    let mut obs = Vec::new();
    for a in chunk.actions() {
        let step = env.step(a)?;
        executed += 1;
        reward += step.reward;
        obs = step.obs;
        if step.success && !success {
            success = true;
            first = executed as usize;
        }
        push_state(&mut states, &env.privileged_state()?);
        if step.truncated || step.terminated {
            ended = true;
            break;
        }
    }
    let last = env.privileged_state()?;
    for _ in executed as usize..k {
        push_state(&mut states, &last);
    }
    Ok(ChunkRun {
        states,
        reward,
        success,
        first_success_offset: first,
        executed,
        obs,
        goal: start.goal,
        terminated: ended,
    })
}

/// Render and store the frames of one kept decision step: restore the snapshot taken before it,
/// replay its chunk (bit-exact), and write a JPEG per camera at each of [`FrameConfig::offsets`].
pub fn render_decision(
    env: &mut MetaWorldEnv,
    renderer: &mut dillo_sim::render::Renderer,
    frames: &FrameConfig,
    root: &std::path::Path,
    row: &DecisionStep,
    before: &Snapshot,
    action_dim: usize,
) -> Result<(), CollectError> {
    env.restore(before)?;
    let executed = row.steps_executed as usize;
    let offsets = frames.offsets(executed);
    let mut actions = row.chunk.chunks(action_dim);
    for t in 0..=executed {
        if offsets.contains(&t) {
            for cam in &frames.cameras {
                let frame = renderer.render(env, cam)?;
                let path = dillo_data::frames::frame_path(
                    root,
                    row.episode_id,
                    row.decision_index,
                    t as u32,
                    cam,
                );
                let bytes = frame.to_jpeg(frames.jpeg_quality)?;
                if let Some(dir) = path.parent() {
                    std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
                }
                dillo_data::dataset::write_atomic(&path, &bytes)?;
            }
        }
        if t < executed {
            env.step(actions.next().expect("chunk holds steps_executed actions"))?;
        }
    }
    Ok(())
}

/// Progress after one unit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UnitProgress {
    /// Units finished (including those skipped because an earlier run wrote them).
    pub done: usize,
    /// Units in the plan.
    pub total: usize,
    /// Episodes and successes of the unit just written.
    pub episodes: usize,
    pub successes: usize,
}

/// The part of the configuration that fixes the plan and the data (everything but `workers`).
fn plan_identity(cfg: &CollectConfig) -> serde_json::Value {
    let mut v = serde_json::to_value(cfg).expect("serialisable config");
    v.as_object_mut().expect("struct").remove("workers");
    v
}

/// The settings a dataset was collected with, as [`collect`] recorded them in `meta/info.json`
/// (with one worker: the worker count is not part of a collection's identity).
pub fn recorded_config(dataset: &dillo_data::Dataset) -> Result<CollectConfig, CollectError> {
    let collect = dataset.info().config.get("collect").ok_or_else(|| {
        CollectError::Config(format!(
            "{} records no collection settings (not written by `dillo collect`): its episodes cannot be rolled out again",
            dataset.root().display()
        ))
    })?;
    let mut value = collect.clone();
    if let Some(o) = value.as_object_mut() {
        o.insert("workers".into(), serde_json::json!(1));
    }
    serde_json::from_value(value).map_err(|e| {
        CollectError::Config(format!(
            "{}: the collection settings do not read ({e})",
            dataset.root().display()
        ))
    })
}

/// The cameras whose frames a dataset stores, in the order collected (empty without frames).
/// Read from the recorded frame settings alone, so any collection that records them in
/// `collect.frames` (MetaWorld's, LIBERO's) answers.
pub fn stored_cameras(dataset: &dillo_data::Dataset) -> Vec<String> {
    dataset
        .info()
        .config
        .get("collect")
        .and_then(|c| c.get("frames"))
        .and_then(|f| serde_json::from_value::<FrameConfig>(f.clone()).ok())
        .map(|f| f.cameras)
        .unwrap_or_default()
}

/// Run (or resume) a collection into `out`. `on_unit` is called after each unit; returning `false`
/// stops the run after the shards in flight (as a kill would, but cleanly): a later call resumes.
/// Resuming requires the same configuration (workers may differ).
pub fn collect(
    cfg: &CollectConfig,
    out: &std::path::Path,
    on_unit: impl Fn(UnitProgress) -> bool + Sync,
) -> Result<CollectReport, CollectError> {
    cfg.validate()?;
    let device = Device::Cpu;
    // Dimensions from the first checkpoint; every other must agree.
    let metas: Vec<_> = cfg
        .policies
        .iter()
        .map(|p| checkpoint::read_meta(p))
        .collect::<Result<_, _>>()?;
    let first = &metas[0];
    for (m, p) in metas.iter().zip(&cfg.policies) {
        if !m.tasks.iter().any(|t| t == cfg.task.name()) {
            return Err(CollectError::Config(format!(
                "{} was not trained on {}",
                p.display(),
                cfg.task
            )));
        }
        if (m.latent_dim, m.k, m.action_dim) != (first.latent_dim, first.k, first.action_dim) {
            return Err(CollectError::Config(format!(
                "{} has D_z={}, k={}, action_dim={}, but {} has D_z={}, k={}, action_dim={}: one dataset needs one shape",
                p.display(), m.latent_dim, m.k, m.action_dim,
                cfg.policies[0].display(), first.latent_dim, first.k, first.action_dim
            )));
        }
    }
    let dims = Dims {
        latent: first.latent_dim,
        chunk_len: first.k,
        action_dim: first.action_dim,
        obs: first.obs_dim,
    };
    let config_json = serde_json::json!({
        "collect": plan_identity(cfg),
        "policies": metas.iter().zip(&cfg.policies).map(|(m, p)| serde_json::json!({
            "path": p, "id": policy_id(p), "label": m.label, "algo": m.algo.to_string(),
            "measured_success": m.measured_success, "command": m.command,
        })).collect::<Vec<_>>(),
    });
    let writer = DatasetWriter::create_or_resume(out, dims, config_json)?;
    if writer.info().config.get("collect") != Some(&plan_identity(cfg)) {
        return Err(CollectError::Config(format!(
            "{} was collected with another configuration ({}); use a new --out folder",
            out.display(),
            writer
                .info()
                .config
                .get("collect")
                .map_or("none".into(), |c| c.to_string())
        )));
    }
    let done = writer.done_units();
    let units = cfg.units();
    let todo: Vec<Unit> = units
        .iter()
        .copied()
        .filter(|u| !done.contains(&u.index))
        .collect();
    let report = Mutex::new(CollectReport {
        units_total: units.len(),
        units_skipped: units.len() - todo.len(),
        ..CollectReport::default()
    });
    let writer = Mutex::new(writer);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let variants = TaskVariant::mt1_all(cfg.task, cfg.variant_seed);
    let first_error: Mutex<Option<CollectError>> = Mutex::new(None);
    let stopped = std::sync::atomic::AtomicBool::new(false);
    std::thread::scope(|scope| {
        for _ in 0..cfg.workers.min(todo.len().max(1)) {
            scope.spawn(|| {
                let work = || -> Result<(), CollectError> {
                    let mut env = MetaWorldEnv::new(cfg.task)?;
                    let mut renderer = match &cfg.frames {
                        Some(f) => Some(dillo_sim::render::Renderer::new(
                            &mut env,
                            dillo_sim::render::RenderConfig {
                                width: f.width,
                                height: f.height,
                            },
                        )?),
                        None => None,
                    };
                    let mut loaded: Vec<Option<Box<dyn Policy>>> =
                        (0..cfg.policies.len()).map(|_| None).collect();
                    loop {
                        if first_error.lock().expect("lock").is_some()
                            || stopped.load(std::sync::atomic::Ordering::SeqCst)
                        {
                            return Ok(());
                        }
                        let i = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                        let Some(unit) = todo.get(i) else {
                            return Ok(());
                        };
                        if loaded[unit.policy].is_none() {
                            loaded[unit.policy] =
                                Some(checkpoint::load_any(&cfg.policies[unit.policy], &device)?);
                        }
                        let policy = loaded[unit.policy].as_deref().expect("loaded above");
                        let pid = policy_id(&cfg.policies[unit.policy]);
                        let sigma = cfg.obs_noise[unit.noise];
                        let mut rows = Vec::new();
                        let mut successes = 0;
                        for j in 0..unit.episodes {
                            let episode_id = (unit.index * cfg.episodes_per_shard + j) as u64;
                            let n = unit.first_episode + j;
                            let variant = &variants[n % variants.len()];
                            let mut rng = ChaCha8Rng::seed_from_u64(
                                cfg.seed.wrapping_mul(0x9E37_79B9).wrapping_add(episode_id),
                            );
                            let mut snaps = Vec::new();
                            let ep = collect_episode_with_snapshots(
                                policy,
                                &pid,
                                &mut env,
                                variant,
                                episode_id,
                                sigma,
                                cfg,
                                &mut rng,
                                renderer.is_some().then_some(&mut snaps),
                            )?;
                            successes += ep.first().is_some_and(|r| r.episode_success) as usize;
                            let kept = cfg.sampling.select(ep, cfg.seed ^ episode_id);
                            if let (Some(r), Some(f)) = (renderer.as_mut(), &cfg.frames) {
                                for row in &kept {
                                    render_decision(
                                        &mut env,
                                        r,
                                        f,
                                        out,
                                        row,
                                        &snaps[row.decision_index as usize],
                                        policy.action_dim(),
                                    )?;
                                }
                            }
                            rows.extend(kept);
                        }
                        let n_rows = rows.len();
                        writer
                            .lock()
                            .expect("lock")
                            .write_shard(unit.index, &rows)?;
                        let mut r = report.lock().expect("lock");
                        r.units_written += 1;
                        r.episodes += unit.episodes;
                        r.successes += successes;
                        r.tuples += n_rows;
                        let progress = UnitProgress {
                            done: r.units_written + r.units_skipped,
                            total: r.units_total,
                            episodes: unit.episodes,
                            successes,
                        };
                        drop(r);
                        if !on_unit(progress) {
                            stopped.store(true, std::sync::atomic::Ordering::SeqCst);
                        }
                    }
                };
                if let Err(e) = work() {
                    first_error.lock().expect("lock").get_or_insert(e);
                }
            });
        }
    });
    if let Some(e) = first_error.into_inner().expect("threads joined") {
        return Err(e);
    }
    let writer = writer.into_inner().expect("threads joined");
    if stopped.into_inner() {
        return Ok(report.into_inner().expect("threads joined"));
    }
    writer.finish()?;
    Ok(report.into_inner().expect("threads joined"))
}

/// One episode of a collected dataset, rolled out again: every decision step (also those the
/// sampling dropped) with the simulator snapshot taken before it.
#[derive(Debug, Clone)]
pub struct RegeneratedEpisode {
    pub rows: Vec<DecisionStep>,
    /// `snapshots[d]` is the state before decision `d`.
    pub snapshots: Vec<Snapshot>,
}

/// Rolls out episode `episode_id` of the dataset at `root` again, from the collection settings its
/// `meta/info.json` records (policy folder, variant, seed, noise), and checks that every stored row
/// of the episode is reproduced exactly (the chunk, bit for bit). This is how frames are rendered
/// for a dataset collected without `--frames`: restore a decision's snapshot and render.
///
/// The policy folders are read from the paths recorded at collection time (relative ones from the
/// working directory), so an error names a policy that has moved.
pub fn regenerate_episode(
    dataset: &dillo_data::Dataset,
    episode_id: u64,
) -> Result<RegeneratedEpisode, CollectError> {
    let cfg = recorded_config(dataset)?;
    let unit_index = (episode_id / cfg.episodes_per_shard as u64) as usize;
    let unit = cfg
        .units()
        .into_iter()
        .find(|u| u.index == unit_index)
        .filter(|u| episode_id < (u.index * cfg.episodes_per_shard + u.episodes) as u64)
        .ok_or_else(|| {
            CollectError::Config(format!(
                "episode {episode_id} is not in the collection plan of {}",
                dataset.root().display()
            ))
        })?;
    let j = episode_id as usize - unit.index * cfg.episodes_per_shard;
    let policy_path = &cfg.policies[unit.policy];
    if !policy_path.exists() {
        return Err(CollectError::Config(format!(
            "the dataset was collected with the policy {}, which is not there (run from the folder the collection ran in)",
            policy_path.display()
        )));
    }
    let policy = checkpoint::load_any(policy_path, &Device::Cpu)?;
    let variants = TaskVariant::mt1_all(cfg.task, cfg.variant_seed);
    let variant = &variants[(unit.first_episode + j) % variants.len()];
    let mut rng =
        ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_mul(0x9E37_79B9).wrapping_add(episode_id));
    let mut env = MetaWorldEnv::new(cfg.task)?;
    let mut snapshots = Vec::new();
    let rows = collect_episode_with_snapshots(
        policy.as_ref(),
        &policy_id(policy_path),
        &mut env,
        variant,
        episode_id,
        cfg.obs_noise[unit.noise],
        &cfg,
        &mut rng,
        Some(&mut snapshots),
    )?;
    let shard = dataset
        .info()
        .shards
        .iter()
        .find(|s| s.unit == unit.index)
        .ok_or_else(|| {
            CollectError::Config(format!(
                "{} has no shard of unit {}",
                dataset.root().display(),
                unit.index
            ))
        })?;
    for stored in dataset
        .read_shard(shard)?
        .iter()
        .filter(|r| r.episode_id == episode_id)
    {
        let again = rows.get(stored.decision_index as usize);
        if again.map(|r| &r.chunk) != Some(&stored.chunk) {
            return Err(CollectError::Config(format!(
                "episode {episode_id} does not roll out again as stored (decision {} differs): the policy or the simulator changed since collection",
                stored.decision_index
            )));
        }
    }
    Ok(RegeneratedEpisode { rows, snapshots })
}
