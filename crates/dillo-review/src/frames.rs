//! Frames for the page. A dataset collected with `--frames` has them on disk; otherwise they are
//! rendered on demand: the episode is rolled out again from its recorded collection settings
//! ([`dillo_collect::regenerate_episode`], checked against the stored rows) or, for a steered
//! episode, replayed from its variant through the executed chunks, and the state is drawn with
//! [`dillo_sim::render`].
//!
//! The renderer is not `Send` (it owns a GL context), so one thread owns the simulator and the
//! renderer and answers requests over a channel; rendered JPEGs are kept in a bounded cache.
use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;
use std::sync::{mpsc, Arc, Mutex};

use dillo_collect::RegeneratedEpisode;
use dillo_sim::render::{RenderConfig, Renderer};
use dillo_sim::{Env, MetaWorldEnv, Snapshot, Task, TaskVariant};
use dillo_steer::records::{replay_steered, DecisionRecord};
use dillo_steer::SteerError;

use crate::catalog::Catalog;

/// Which frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FrameKey {
    /// A dataset decision step: o_t (`after == false`) or o_{t+k}.
    Step {
        episode_id: u64,
        decision_index: u32,
        after: bool,
    },
    /// A steered decision (the `index`-th of the episode): o_t (`candidate == None`) or where
    /// candidate `j` leads.
    Steer {
        episode: usize,
        decision: usize,
        candidate: Option<usize>,
    },
}

/// Frame settings. Defaults on the fields.
#[derive(Debug, Clone)]
pub struct FrameSettings {
    /// Camera. Default `corner3` (upright, the whole table).
    pub camera: String,
    /// Size of rendered frames. Default 320 x 240.
    pub width: u32,
    pub height: u32,
    /// JPEG quality of rendered frames. Default 85.
    pub jpeg_quality: u8,
    /// Rendered frames kept in memory. Default 512.
    pub cache_frames: usize,
    /// The task and variant seed of the steering run (for its episodes' replay); None: no
    /// steered frames.
    pub steer: Option<(Task, u32)>,
}

impl Default for FrameSettings {
    fn default() -> Self {
        FrameSettings {
            camera: "corner3".into(),
            width: 320,
            height: 240,
            jpeg_quality: 85,
            cache_frames: 512,
            steer: None,
        }
    }
}

type Reply = mpsc::Sender<Result<Arc<Vec<u8>>, String>>;

/// The frame service: cheap to clone, answers from any thread.
#[derive(Clone)]
pub struct FrameService {
    tx: Arc<Mutex<mpsc::Sender<(FrameKey, Reply)>>>,
}

struct Worker {
    catalog: Arc<Catalog>,
    settings: FrameSettings,
    task: Option<Task>,
    sim: Option<(MetaWorldEnv, Renderer)>,
    episodes: HashMap<u64, RegeneratedEpisode>,
    steered: HashMap<usize, Vec<Snapshot>>,
    cache: HashMap<FrameKey, Arc<Vec<u8>>>,
    order: VecDeque<FrameKey>,
}

impl FrameService {
    /// Starts the rendering thread.
    pub fn start(catalog: Arc<Catalog>, settings: FrameSettings) -> Self {
        let (tx, rx) = mpsc::channel::<(FrameKey, Reply)>();
        let task = catalog.task().parse::<Task>().ok();
        std::thread::Builder::new()
            .name("dillo-review-frames".into())
            .spawn(move || {
                let mut w = Worker {
                    catalog,
                    settings,
                    task,
                    sim: None,
                    episodes: HashMap::new(),
                    steered: HashMap::new(),
                    cache: HashMap::new(),
                    order: VecDeque::new(),
                };
                for (key, reply) in rx {
                    let _ = reply.send(w.frame(key));
                }
            })
            .expect("spawning the frame thread");
        FrameService {
            tx: Arc::new(Mutex::new(tx)),
        }
    }

    /// The JPEG of `key` (blocking: call it off the async runtime).
    pub fn frame(&self, key: FrameKey) -> Result<Arc<Vec<u8>>, String> {
        let (reply, answer) = mpsc::channel();
        self.tx
            .lock()
            .expect("frame channel lock")
            .send((key, reply))
            .map_err(|_| "the frame thread has stopped".to_string())?;
        answer
            .recv()
            .map_err(|_| "the frame thread has stopped".to_string())?
    }
}

impl Worker {
    fn frame(&mut self, key: FrameKey) -> Result<Arc<Vec<u8>>, String> {
        if let Some(f) = self.cache.get(&key) {
            return Ok(f.clone());
        }
        let jpeg = Arc::new(match key {
            FrameKey::Step {
                episode_id,
                decision_index,
                after,
            } => self.step_frame(episode_id, decision_index, after)?,
            FrameKey::Steer {
                episode,
                decision,
                candidate,
            } => self.steer_frame(episode, decision, candidate)?,
        });
        if self.order.len() >= self.settings.cache_frames.max(1) {
            if let Some(old) = self.order.pop_front() {
                self.cache.remove(&old);
            }
        }
        self.order.push_back(key);
        self.cache.insert(key, jpeg.clone());
        Ok(jpeg)
    }

    fn stored(&self, episode_id: u64, decision_index: u32, offset: u32) -> Option<PathBuf> {
        let p = dillo_data::frames::frame_path(
            self.catalog.dataset().root(),
            episode_id,
            decision_index,
            offset,
            &self.settings.camera,
        );
        p.is_file().then_some(p)
    }

    fn sim(&mut self, task: Task) -> Result<&mut (MetaWorldEnv, Renderer), String> {
        if self.sim.as_ref().is_some_and(|(e, _)| e.task() != task) {
            self.sim = None;
        }
        if self.sim.is_none() {
            let mut env = MetaWorldEnv::new(task).map_err(|e| e.to_string())?;
            let r = Renderer::new(
                &mut env,
                RenderConfig {
                    width: self.settings.width,
                    height: self.settings.height,
                },
            )
            .map_err(|e| format!("frames cannot be rendered here: {e}"))?;
            self.sim = Some((env, r));
        }
        Ok(self.sim.as_mut().expect("set above"))
    }

    fn render(&mut self, task: Task, at: &Snapshot, actions: &[f32]) -> Result<Vec<u8>, String> {
        let (camera, quality) = (self.settings.camera.clone(), self.settings.jpeg_quality);
        let (env, renderer) = self.sim(task)?;
        env.restore(at).map_err(|e| e.to_string())?;
        let dim = env.spec().action_dim;
        for a in actions.chunks(dim) {
            if env.step(a).map_err(|e| e.to_string())?.truncated {
                break;
            }
        }
        renderer
            .render(env, &camera)
            .and_then(|f| f.to_jpeg(quality))
            .map_err(|e| e.to_string())
    }

    fn step_frame(&mut self, ep: u64, d: u32, after: bool) -> Result<Vec<u8>, String> {
        let catalog = self.catalog.clone();
        let row = catalog
            .step((ep, d))
            .ok_or_else(|| format!("no decision step ({ep}, {d})"))?;
        let offset = if after { row.steps_executed } else { 0 };
        if let Some(p) = self.stored(ep, d, offset) {
            return std::fs::read(&p).map_err(|e| format!("{}: {e}", p.display()));
        }
        let task = self.task.ok_or_else(|| {
            format!(
                "no stored frames, and {} is not a task this build renders",
                row.task
            )
        })?;
        if !self.episodes.contains_key(&ep) {
            if self.episodes.len() >= 8 {
                self.episodes.clear();
            }
            let again =
                dillo_collect::regenerate_episode(self.catalog.dataset(), ep).map_err(|e| {
                    format!("no stored frames, and the episode does not roll out again: {e}")
                })?;
            self.episodes.insert(ep, again);
        }
        let snap = self.episodes[&ep]
            .snapshots
            .get(d as usize)
            .cloned()
            .ok_or_else(|| format!("episode {ep} has no decision {d} when rolled out again"))?;
        let executed = row.steps_executed as usize * self.catalog.dataset().info().dims.action_dim;
        let actions = if after {
            &row.chunk[..executed.min(row.chunk.len())]
        } else {
            &[][..]
        };
        self.render(task, &snap, actions)
    }

    fn steer_frame(
        &mut self,
        episode: usize,
        decision: usize,
        candidate: Option<usize>,
    ) -> Result<Vec<u8>, String> {
        let (task, seed) = self.settings.steer.ok_or_else(|| {
            "steered frames need the run's task and variant seed (--task, --variant-seed)"
                .to_string()
        })?;
        // The catalog is shared and immutable: hold it by its own handle while the simulator,
        // which is ours, is borrowed mutably (no copy of the episode's records).
        let catalog = self.catalog.clone();
        let records = catalog
            .steered_records(episode)
            .ok_or_else(|| format!("no steered episode {episode}"))?;
        let rec = records
            .get(decision)
            .ok_or_else(|| format!("steered episode {episode} has no decision {decision}"))?;
        if !self.steered.contains_key(&episode) {
            let snaps = self.replay(task, seed, episode, records)?;
            self.steered.insert(episode, snaps);
        }
        let snap = self.steered[&episode][decision].clone();
        let actions: &[f32] = match candidate {
            None => &[],
            Some(j) => {
                &rec.decision
                    .candidates
                    .get(j)
                    .ok_or_else(|| format!("decision {decision} has no candidate {j}"))?
                    .chunk
            }
        };
        self.render(task, &snap, actions)
    }

    /// The snapshot before each steered decision ([`replay_steered`]: the episode's variant reset,
    /// each decision checked against its record, the chosen chunks executed).
    fn replay(
        &mut self,
        task: Task,
        seed: u32,
        episode: usize,
        records: &[DecisionRecord],
    ) -> Result<Vec<Snapshot>, String> {
        let variants = TaskVariant::mt1_all(task, seed);
        let (env, _) = self.sim(task)?;
        let mut snaps = Vec::with_capacity(records.len());
        replay_steered(
            env,
            &variants[episode % variants.len()],
            records,
            |_, _, env| {
                let snap = env
                    .snapshot()
                    .map_err(|e| SteerError::Config(e.to_string()))?;
                snaps.push(snap);
                Ok::<(), SteerError>(())
            },
        )
        .map_err(|e| e.to_string())?;
        Ok(snaps)
    }
}
