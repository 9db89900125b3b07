//! The environment interface: Gymnasium's `reset`/`step`, plus privileged state and snapshots.
use serde::{Deserialize, Serialize};

use crate::{SimError, TaskVariant};

/// Static facts about an environment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// Task name, e.g. `drawer-open-v3`.
    pub name: String,
    /// Length of an observation vector.
    pub obs_dim: usize,
    /// Length of an action vector.
    pub action_dim: usize,
    /// Steps after which an episode is truncated.
    pub max_episode_steps: usize,
    /// Simulated seconds per `step`.
    pub control_dt: f64,
}

/// Diagnostics returned with every step (Gymnasium's `info` dict): what every environment can
/// report, plus the parts only one simulator has.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct StepInfo {
    /// MetaWorld's reward terms and grasp flags; `None` for environments without them (the
    /// process bridge).
    pub metaworld: Option<MetaWorldStepInfo>,
}

/// MetaWorld's `info` dict for one step.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct MetaWorldStepInfo {
    /// Tool-centre point within 3 cm of the object.
    pub near_object: bool,
    /// The task's grasp criterion.
    pub grasp_success: bool,
    /// The caging/grasp term of the reward.
    pub grasp_reward: f64,
    /// The in-place term of the reward.
    pub in_place_reward: f64,
    /// Distance from the object (or handle) to its target, in metres.
    pub obj_to_target: f64,
    /// Reward before any scaling.
    pub unscaled_reward: f64,
}

/// Where an episode starts: a placement drawn for the task, or one of its stored initial states.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Start {
    /// A task variant: MetaWorld's reset vector (object and goal placement). A variant with no
    /// reset vector names a stored initial state by its `index` (how episode plans that mix
    /// simulators carry LIBERO's initial states).
    Variant(TaskVariant),
    /// Stored initial state number `i` (LIBERO's `init_states`).
    InitState(usize),
}

impl Start {
    /// Its number: the variant's index, or the stored initial state's.
    pub fn index(&self) -> usize {
        match self {
            Start::Variant(v) => v.index,
            Start::InitState(i) => *i,
        }
    }

    /// One start per variant.
    pub fn variants(variants: &[TaskVariant]) -> Vec<Start> {
        variants.iter().cloned().map(Start::Variant).collect()
    }
}

/// The argument of [`Env::reset`] (Gymnasium's `reset(seed=, options=)`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Reset {
    /// Where the episode starts.
    pub start: Start,
    /// Seed for whatever the environment still draws at reset once the start is fixed (LIBERO
    /// places its fixtures by a sampler). `None`: the environment's own rule (LIBERO seeds with
    /// the initial state's number). MetaWorld draws nothing at reset and ignores it.
    pub seed: Option<u64>,
}

impl Reset {
    /// Start from `start`, with the environment's own seed rule.
    pub fn start(start: &Start) -> Self {
        Self {
            start: start.clone(),
            seed: None,
        }
    }

    /// Start from `variant` (cloned), with the environment's own seed rule.
    pub fn variant(variant: &TaskVariant) -> Self {
        Self {
            start: Start::Variant(variant.clone()),
            seed: None,
        }
    }

    /// Start from stored initial state `index`, with the environment's own seed rule.
    pub fn init_state(index: usize) -> Self {
        Self {
            start: Start::InitState(index),
            seed: None,
        }
    }

    /// The same start with an explicit reset seed.
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = Some(seed);
        self
    }

    /// The stored initial state this reset names: [`Start::InitState`], or a variant without a
    /// reset vector (its index). `None` for a placement vector.
    pub fn init_state_index(&self) -> Option<usize> {
        match &self.start {
            Start::InitState(i) => Some(*i),
            Start::Variant(v) if v.params.is_empty() => Some(v.index),
            Start::Variant(_) => None,
        }
    }
}

impl From<&TaskVariant> for Reset {
    fn from(variant: &TaskVariant) -> Self {
        Self::variant(variant)
    }
}

/// What one `step` returns.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Step {
    /// The next observation.
    pub obs: Vec<f64>,
    /// Dense reward.
    pub reward: f64,
    /// Whether the task's success criterion holds after this step.
    pub success: bool,
    /// Always false for MetaWorld (success does not end an episode).
    pub terminated: bool,
    /// True on the step that reaches the episode's step limit.
    pub truncated: bool,
    /// Diagnostics.
    pub info: StepInfo,
}

/// Privileged simulator state: what the teacher may see and the student never does. A core that
/// every simulator fills, plus [`Contact`] where the simulator exposes its fingers' contacts.
///
/// Positions are metres in the world frame (x right, y forward, z up, seen from the robot).
/// Quaternions are scalar-first `(w, x, y, z)` whatever the observation vector uses.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PrivilegedState {
    /// Steps taken in this episode.
    pub step: usize,
    /// Position of the `hand` body (observation `[0:3]`).
    pub hand: [f64; 3],
    /// Tool-centre point: mean of the two end-effector sites.
    pub tcp: [f64; 3],
    /// Gripper opening in `[0, 1]` (0 closed, 1 open; observation `[3]`).
    pub gripper_opening: f64,
    /// Position of the task object (drawer handle, ball, puck).
    pub object_pos: [f64; 3],
    /// Orientation of the task object, scalar-first.
    pub object_quat: [f64; 4],
    /// Goal position.
    pub goal: [f64; 3],
    /// Object-to-target distance used by the success test.
    pub obj_to_target: f64,
    /// Whether the task's success criterion holds.
    pub success: bool,
    /// The fingers' contact state; `None` where the simulator does not report it.
    pub contact: Option<Contact>,
}

/// The fingers against the task object (MetaWorld reports it; LIBERO's adapter does not).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Contact {
    /// Left finger pad position.
    pub left_pad: [f64; 3],
    /// Right finger pad position.
    pub right_pad: [f64; 3],
    /// Both pads press on the object (positive normal force on each).
    pub touching: bool,
    /// Tool-centre point within 3 cm of the object.
    pub near_object: bool,
}

impl PrivilegedState {
    /// Both pads press on the object; false where contacts are not reported.
    pub fn touching(&self) -> bool {
        self.contact.is_some_and(|c| c.touching)
    }

    /// The contact state, or the neutral one where it is not reported: both pads at the
    /// tool-centre point, no contact, not near.
    pub fn contact_or_neutral(&self) -> Contact {
        self.contact.unwrap_or(Contact {
            left_pad: self.tcp,
            right_pad: self.tcp,
            touching: false,
            near_object: false,
        })
    }
}

/// A full, restorable copy of an environment's state: physics (MuJoCo's integration state) and the
/// task's own per-episode variables. Restoring it and replaying the same actions gives bit-identical
/// observations.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Snapshot {
    /// Name of the environment that made it.
    pub env_name: String,
    /// The task variant in force.
    pub variant: TaskVariant,
    /// MuJoCo `mjSTATE_INTEGRATION` state vector.
    pub physics: Vec<f64>,
    /// Task-side state, opaque to callers.
    pub task_state: Vec<f64>,
    /// Steps taken in the episode.
    pub step: usize,
}

/// A simulated environment in the Gymnasium spirit.
///
/// Implemented natively for MetaWorld ([`crate::MetaWorldEnv`]) and, later, by an out-of-process bridge.
pub trait Env {
    /// Static facts: dimensions, step limit.
    fn spec(&self) -> &EnvSpec;
    /// Start an episode as `reset` says; returns the first observation. A start this
    /// environment cannot take (a stored initial state on MetaWorld, a placement vector through
    /// the bridge) is an error naming it.
    fn reset(&mut self, reset: &Reset) -> Result<Vec<f64>, SimError>;
    /// Apply one action (length `action_dim`, finite values; MetaWorld clips to `[-1, 1]`).
    fn step(&mut self, action: &[f32]) -> Result<Step, SimError>;
    /// Privileged state at the current step.
    fn privileged_state(&self) -> Result<PrivilegedState, SimError>;
    /// A copy of the full state.
    fn snapshot(&self) -> Result<Snapshot, SimError>;
    /// Go back to a state taken with [`Env::snapshot`] on an environment of the same task.
    fn restore(&mut self, snapshot: &Snapshot) -> Result<(), SimError>;
}

/// How executing one action chunk ended ([`step_chunk`]).
#[derive(Debug, Clone, PartialEq)]
pub struct ChunkEnd {
    /// Steps taken.
    pub steps: usize,
    /// The observation after the last step taken (empty when none was).
    pub obs: Vec<f64>,
    /// The task's success criterion held after the last step.
    pub success: bool,
    /// The episode ended (terminated or truncated) on the last step.
    pub ended: bool,
}

/// Step `chunk` (`action_dim` values per action) until it is used up, the task succeeds, the
/// episode ends, or `budget` steps are taken, whichever comes first.
pub fn step_chunk(
    env: &mut dyn Env,
    chunk: &[f32],
    action_dim: usize,
    budget: usize,
) -> Result<ChunkEnd, SimError> {
    let mut end = ChunkEnd {
        steps: 0,
        obs: Vec::new(),
        success: false,
        ended: false,
    };
    for a in chunk.chunks(action_dim).take(budget) {
        let s = env.step(a)?;
        end.steps += 1;
        end.obs = s.obs;
        end.success = s.success;
        end.ended = s.truncated || s.terminated;
        if end.success || end.ended {
            break;
        }
    }
    Ok(end)
}

/// Check an action's length and values; shared by every implementation.
pub fn validate_action(action: &[f32], action_dim: usize) -> Result<(), SimError> {
    if action.len() != action_dim {
        return Err(SimError::InvalidAction(format!(
            "expected {action_dim} values, got {}",
            action.len()
        )));
    }
    if let Some(i) = action.iter().position(|a| !a.is_finite()) {
        return Err(SimError::InvalidAction(format!(
            "value {i} is {} (actions must be finite)",
            action[i]
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validate_action_rejects_wrong_length_and_non_finite() {
        assert!(validate_action(&[0.0; 4], 4).is_ok());
        let e = validate_action(&[0.0; 3], 4).unwrap_err().to_string();
        assert!(e.contains("expected 4 values, got 3"), "{e}");
        let e = validate_action(&[0.0, f32::NAN, 0.0, 0.0], 4)
            .unwrap_err()
            .to_string();
        assert!(e.contains("value 1 is NaN"), "{e}");
        let e = validate_action(&[0.0, 0.0, f32::INFINITY, 0.0], 4)
            .unwrap_err()
            .to_string();
        assert!(e.contains("value 2 is inf"), "{e}");
    }
}
