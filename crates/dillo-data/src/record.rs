//! One decision step: what the policy saw and proposed, what the simulator did, how the episode ended.
use serde::{Deserialize, Serialize};

use crate::dataset::Dims;
use crate::DataError;

/// Privileged simulator states at the `k + 1` instants `t, t+1, ..., t+k` of a chunk (the teacher's
/// view; never the student's). When the episode ends inside the chunk, the last state is repeated and
/// [`DecisionStep::steps_executed`] says how many steps really ran.
///
/// Flattened row-major: `hand[3 * i + axis]` is the hand at instant `i`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ChunkStates {
    /// Hand body position, `(k+1) x 3`.
    pub hand: Vec<f64>,
    /// Tool-centre point, `(k+1) x 3`.
    pub tcp: Vec<f64>,
    /// Gripper opening in `[0, 1]`, `k+1`.
    pub gripper: Vec<f64>,
    /// Object position, `(k+1) x 3`.
    pub object_pos: Vec<f64>,
    /// Object quaternion, scalar-first, `(k+1) x 4`.
    pub object_quat: Vec<f64>,
    /// Both pads press on the object, `k+1`.
    pub touching: Vec<bool>,
    /// Object-to-target distance of the task's success test, `k+1`.
    pub obj_to_target: Vec<f64>,
}

impl ChunkStates {
    /// Number of instants stored (`k + 1`).
    pub fn len(&self) -> usize {
        self.gripper.len()
    }

    /// True when no instant is stored.
    pub fn is_empty(&self) -> bool {
        self.gripper.is_empty()
    }

    /// A 3-vector of a flattened `(n x 3)` field at instant `i`.
    pub fn at3(field: &[f64], i: usize) -> [f64; 3] {
        [field[3 * i], field[3 * i + 1], field[3 * i + 2]]
    }
}

/// One row of a distillation dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecisionStep {
    /// Episode id, unique within the dataset.
    pub episode_id: u64,
    /// Index of this decision within its episode (0, 1, ...).
    pub decision_index: u32,
    /// Environment step at which the chunk starts.
    pub env_step: u32,
    /// Task name, e.g. `drawer-open-v3`.
    pub task: String,
    /// Task variant index and the seed of the variant list it comes from.
    pub variant_index: u32,
    /// Seed of the MT1 variant list.
    pub variant_seed: u32,
    /// Identity of the policy checkpoint that acted.
    pub policy_id: String,
    /// Standard deviation of the Gaussian noise added to the policy's observation.
    pub obs_noise: f32,
    /// The policy latent z_t, `D_z` values.
    pub latent: Vec<f32>,
    /// The executed action chunk a_{t:t+k}, `k x action_dim`, row-major.
    pub chunk: Vec<f32>,
    /// Observation at t (noise-free).
    pub obs_t: Vec<f64>,
    /// Observation after the chunk (noise-free).
    pub obs_tk: Vec<f64>,
    /// Goal position.
    pub goal: [f64; 3],
    /// Privileged states along the chunk.
    pub states: ChunkStates,
    /// Environment steps that ran (`k`, or fewer when the episode ended inside the chunk).
    pub steps_executed: u32,
    /// Sum of rewards over the executed steps.
    pub chunk_reward: f32,
    /// The task's success test held at some step of the chunk.
    pub chunk_success: bool,
    /// The episode was a success (at any step).
    pub episode_success: bool,
    /// First step at which the episode succeeded, or -1.
    pub episode_success_step: i32,
    /// Length of the episode in environment steps.
    pub episode_length: u32,
}

fn check_finite<T: Copy + Into<f64>>(
    name: &str,
    values: &[T],
    episode: u64,
    decision: u32,
) -> Result<(), DataError> {
    if let Some(i) = values.iter().position(|v| !(*v).into().is_finite()) {
        return Err(DataError::Record {
            episode,
            decision,
            message: format!("{name}[{i}] is {}", values[i].into()),
        });
    }
    Ok(())
}

impl DecisionStep {
    /// Check every vector's length against `dims` and that all values are finite.
    pub fn validate(&self, dims: &Dims) -> Result<(), DataError> {
        let (e, d) = (self.episode_id, self.decision_index);
        let n = dims.chunk_len + 1;
        let lengths: [(&str, usize, usize); 11] = [
            ("latent", self.latent.len(), dims.latent),
            ("chunk", self.chunk.len(), dims.chunk_len * dims.action_dim),
            ("obs_t", self.obs_t.len(), dims.obs),
            ("obs_tk", self.obs_tk.len(), dims.obs),
            ("states.hand", self.states.hand.len(), 3 * n),
            ("states.tcp", self.states.tcp.len(), 3 * n),
            ("states.gripper", self.states.gripper.len(), n),
            ("states.object_pos", self.states.object_pos.len(), 3 * n),
            ("states.object_quat", self.states.object_quat.len(), 4 * n),
            ("states.touching", self.states.touching.len(), n),
            ("states.obj_to_target", self.states.obj_to_target.len(), n),
        ];
        for (name, got, want) in lengths {
            if got != want {
                return Err(DataError::Record {
                    episode: e,
                    decision: d,
                    message: format!(
                        "{name} has {got} values, the dataset's dimensions need {want}"
                    ),
                });
            }
        }
        check_finite("latent", &self.latent, e, d)?;
        check_finite("chunk", &self.chunk, e, d)?;
        check_finite("obs_t", &self.obs_t, e, d)?;
        check_finite("obs_tk", &self.obs_tk, e, d)?;
        check_finite("goal", &self.goal, e, d)?;
        for (name, v) in [
            ("states.hand", &self.states.hand),
            ("states.tcp", &self.states.tcp),
            ("states.gripper", &self.states.gripper),
            ("states.object_pos", &self.states.object_pos),
            ("states.object_quat", &self.states.object_quat),
            ("states.obj_to_target", &self.states.obj_to_target),
        ] {
            check_finite(name, v, e, d)?;
        }
        check_finite("chunk_reward", &[self.chunk_reward], e, d)?;
        check_finite("obs_noise", &[self.obs_noise], e, d)?;
        if self.steps_executed == 0 || self.steps_executed as usize > dims.chunk_len {
            return Err(DataError::Record {
                episode: e,
                decision: d,
                message: format!(
                    "steps_executed = {} is outside 1..={}",
                    self.steps_executed, dims.chunk_len
                ),
            });
        }
        Ok(())
    }
}
