//! MetaWorld v3 tasks on MuJoCo 3.17, step for step equal to Python MetaWorld 3.1.1.
//!
//! The order of every MuJoCo call follows the Python implementation, because the Newton solver's warm
//! start makes results depend on it: see `../../../../docs/metaworld.md` for the facts this port rests on.
mod scene;
mod task;

use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::env::validate_action;
use crate::physics::{Physics, Vec3};
use crate::{
    Contact, Env, EnvSpec, PrivilegedState, Reset, SimError, Snapshot, Start, Step, TaskVariant,
};
use scene::SceneIds;

/// Observation length of every MetaWorld v3 task.
pub const OBS_DIM: usize = 39;
/// Action length: xyz displacement of the hand and gripper effort.
pub const ACTION_DIM: usize = 4;
/// Episode length.
pub const MAX_PATH_LENGTH: usize = 500;
/// MuJoCo steps per environment step.
pub const FRAME_SKIP: usize = 5;
/// Metres of hand motion per unit of action.
pub const ACTION_SCALE: f32 = 0.01;
/// Mocap (hand target) bounds, shared by the three tasks.
pub const MOCAP_LOW: Vec3 = [-0.5, 0.40, 0.05];
/// Upper mocap bound.
pub const MOCAP_HIGH: Vec3 = [0.5, 1.0, 0.5];
/// Observation bounds of the hand position (`_HAND_SPACE`).
pub const HAND_SPACE_LOW: Vec3 = [-0.525, 0.348, -0.0525];
/// Upper hand observation bound.
pub const HAND_SPACE_HIGH: Vec3 = [0.525, 1.025, 0.7];
/// The hand's orientation target, written every step.
const MOCAP_QUAT: [f64; 4] = [1.0, 0.0, 1.0, 0.0];
/// Steps of the hand reset.
const HAND_RESET_STEPS: usize = 50;
const FRAME: usize = 18;

/// The MetaWorld tasks of the DILLO paper.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Task {
    /// Pull a drawer open by its handle.
    #[serde(rename = "drawer-open-v3")]
    DrawerOpen,
    /// Push a ball into a goal.
    #[serde(rename = "soccer-v3")]
    Soccer,
    /// Sweep a puck into a hole in the table.
    #[serde(rename = "sweep-into-v3")]
    SweepInto,
}

impl Task {
    /// All tasks, in the paper's order of the MetaWorld tables.
    pub const ALL: [Task; 3] = [Task::Soccer, Task::SweepInto, Task::DrawerOpen];

    /// MetaWorld's name, e.g. `drawer-open-v3`.
    pub fn name(self) -> &'static str {
        match self {
            Task::DrawerOpen => "drawer-open-v3",
            Task::Soccer => "soccer-v3",
            Task::SweepInto => "sweep-into-v3",
        }
    }
}

impl std::fmt::Display for Task {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Task {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let canonical = dillo_tasks::metaworld_name(s);
        Task::ALL
            .into_iter()
            .find(|t| Some(t.name()) == canonical)
            .ok_or_else(|| SimError::UnknownTask(s.trim().to_string()))
    }
}

/// Per-episode variables of a task.
#[derive(Debug, Clone, PartialEq)]
struct Episode {
    variant: TaskVariant,
    step: usize,
    target: Vec3,
    obj_init: Vec3,
    init_tcp: Vec3,
    /// The previous step's unclipped frame (observation `[0:18]`), stacked into the next observation.
    prev_frame: [f64; FRAME],
    last_obs: Vec<f64>,
}

const EPISODE_STATE_LEN: usize = 3 + 3 + 3 + FRAME + OBS_DIM;

impl Episode {
    fn to_vec(&self) -> Vec<f64> {
        let mut v = Vec::with_capacity(EPISODE_STATE_LEN);
        v.extend_from_slice(&self.target);
        v.extend_from_slice(&self.obj_init);
        v.extend_from_slice(&self.init_tcp);
        v.extend_from_slice(&self.prev_frame);
        v.extend_from_slice(&self.last_obs);
        v
    }

    fn from_vec(variant: TaskVariant, step: usize, v: &[f64]) -> Result<Self, SimError> {
        if v.len() != EPISODE_STATE_LEN {
            return Err(SimError::InvalidSnapshot(format!(
                "task state has {} values, expected {EPISODE_STATE_LEN}",
                v.len()
            )));
        }
        let v3 = |i: usize| [v[i], v[i + 1], v[i + 2]];
        let mut prev_frame = [0.0; FRAME];
        prev_frame.copy_from_slice(&v[9..9 + FRAME]);
        Ok(Self {
            variant,
            step,
            target: v3(0),
            obj_init: v3(3),
            init_tcp: v3(6),
            prev_frame,
            last_obs: v[9 + FRAME..].to_vec(),
        })
    }
}

/// One MetaWorld task on MuJoCo: `reset` with a [`TaskVariant`], then `step` with 4-vectors.
pub struct MetaWorldEnv {
    task: Task,
    spec: EnvSpec,
    physics: Physics,
    ids: SceneIds,
    episode: Option<Episode>,
}

impl MetaWorldEnv {
    /// Names of the scene's cameras (`corner`, `topview`, `gripperPOV`, ...).
    pub fn camera_names(&self) -> Vec<String> {
        self.physics.camera_names()
    }

    pub(crate) fn physics_mut(&mut self) -> &mut Physics {
        &mut self.physics
    }

    /// Load the task's scene from the MetaWorld assets in the cache.
    pub fn new(task: Task) -> Result<Self, SimError> {
        let path = crate::assets::metaworld_scene(task.scene())?;
        let mut physics = Physics::load(&path)?;
        let ids = SceneIds::find(&physics, task)?;
        physics.reset_mocap_welds();
        physics.forward();
        let spec = EnvSpec {
            name: task.name().to_string(),
            obs_dim: OBS_DIM,
            action_dim: ACTION_DIM,
            max_episode_steps: MAX_PATH_LENGTH,
            control_dt: physics.timestep() * FRAME_SKIP as f64,
        };
        Ok(Self {
            task,
            spec,
            physics,
            ids,
            episode: None,
        })
    }

    /// The task this environment runs.
    pub fn task(&self) -> Task {
        self.task
    }

    /// The current variant, if an episode was started.
    pub fn variant(&self) -> Option<&TaskVariant> {
        self.episode.as_ref().map(|e| &e.variant)
    }

    /// The last observation returned, if an episode was started.
    pub fn last_obs(&self) -> Option<&[f64]> {
        self.episode.as_ref().map(|e| e.last_obs.as_slice())
    }

    fn episode(&self) -> Result<&Episode, SimError> {
        self.episode.as_ref().ok_or(SimError::NotReady(
            "call reset before stepping the environment",
        ))
    }

    /// Tool-centre point: the mean of the two end-effector sites.
    fn tcp(&self) -> Vec3 {
        let r = self.physics.site_xpos(self.ids.right_end_effector);
        let l = self.physics.site_xpos(self.ids.left_end_effector);
        [
            (r[0] + l[0]) / 2.0,
            (r[1] + l[1]) / 2.0,
            (r[2] + l[2]) / 2.0,
        ]
    }

    /// Hand, gripper opening, object position and quaternion, zero padding (observation `[0:18]`).
    fn frame(&self) -> [f64; FRAME] {
        let mut f = [0.0; FRAME];
        f[0..3].copy_from_slice(&self.physics.xpos(self.ids.hand));
        let right = self.physics.xpos(self.ids.right_claw);
        let left = self.physics.xpos(self.ids.left_claw);
        f[3] = (norm(sub(right, left)) / 0.1).clamp(0.0, 1.0);
        f[4..7].copy_from_slice(&task::object_pos(self.task, &self.physics, &self.ids));
        f[7..11].copy_from_slice(&task::object_quat_obs(self.task, &self.physics, &self.ids));
        f
    }

    fn observation(frame: &[f64; FRAME], prev: &[f64; FRAME], goal: Vec3) -> Vec<f64> {
        let mut obs = Vec::with_capacity(OBS_DIM);
        obs.extend_from_slice(frame);
        obs.extend_from_slice(prev);
        obs.extend_from_slice(&goal);
        obs
    }

    /// The model edits a variant implies (drawer or goal placement, the goal site). They persist in the
    /// model across `mj_resetData`, as in MetaWorld, where the first of reset's two `reset_model` runs
    /// has made them before the hand reset of the second.
    fn apply_model_edits(&mut self, variant: &TaskVariant) {
        let target = task::target(self.task, &variant.params);
        match self.task {
            Task::DrawerOpen => {
                let p = &variant.params;
                self.physics
                    .set_body_pos(self.ids.task_body.expect("drawer body"), [p[0], p[1], p[2]]);
            }
            Task::Soccer => self
                .physics
                .set_body_pos(self.ids.task_body.expect("goal_whole body"), target),
            Task::SweepInto => {}
        }
        self.physics.set_site_pos(self.ids.goal_site, target);
    }

    fn hand_reset(&mut self) -> Vec3 {
        let hand_init = self.task.hand_init();
        for _ in 0..HAND_RESET_STEPS {
            self.physics.set_mocap(hand_init, MOCAP_QUAT);
            self.physics.simulate(&[-1.0, 1.0], FRAME_SKIP);
        }
        self.tcp()
    }

    /// MetaWorld's `_set_obj_xyz`: place the free object, zero its velocity, `mj_forward`.
    fn set_object_xyz(&mut self, pos: Vec3) {
        let mut qpos = self.physics.qpos().to_vec();
        let mut qvel = self.physics.qvel().to_vec();
        qpos[9..12].copy_from_slice(&pos);
        qvel[9..15].iter_mut().for_each(|v| *v = 0.0);
        self.physics.set_qpos_qvel(&qpos, &qvel);
    }

    fn privileged_from(&self, ep: &Episode) -> PrivilegedState {
        let tcp = self.tcp();
        let object_pos = task::object_pos(self.task, &self.physics, &self.ids);
        let obj_to_target = task::obj_to_target(self.task, object_pos, ep.target);
        PrivilegedState {
            step: ep.step,
            hand: self.physics.xpos(self.ids.hand),
            tcp,
            gripper_opening: ep.last_obs[3],
            object_pos,
            object_quat: task::object_quat_wxyz(self.task, &self.physics, &self.ids),
            goal: ep.target,
            obj_to_target,
            success: obj_to_target <= self.task.success_radius(),
            contact: Some(Contact {
                left_pad: self.physics.xpos(self.ids.left_pad),
                right_pad: self.physics.xpos(self.ids.right_pad),
                touching: self.touching_object(),
                near_object: norm(sub(tcp, object_pos)) <= 0.03,
            }),
        }
    }

    /// Both finger pads press on the main object (MetaWorld's `touching_main_object`).
    fn touching_object(&self) -> bool {
        let Some(obj) = self.ids.object_geom else {
            return false;
        };
        let left = self
            .physics
            .contact_normal_force(self.ids.left_pad_geom, obj);
        let right = self
            .physics
            .contact_normal_force(self.ids.right_pad_geom, obj);
        left > 0.0 && right > 0.0
    }
}

impl Env for MetaWorldEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Takes a [`Start::Variant`] with its reset vector; MetaWorld has no stored initial states
    /// and draws nothing at reset, so the seed is not used.
    fn reset(&mut self, reset: &Reset) -> Result<Vec<f64>, SimError> {
        let Start::Variant(variant) = &reset.start else {
            return Err(SimError::InvalidVariant(format!(
                "{} starts from a task variant (its reset vector), not from a stored initial state",
                self.spec.name
            )));
        };
        variant.validate(self.task)?;
        self.apply_model_edits(variant);
        self.physics.reset_data();
        let init_tcp = self.hand_reset();
        let p = &variant.params;
        let obj_init = match self.task {
            Task::DrawerOpen => [p[0], p[1], p[2]],
            Task::Soccer => {
                let obj = [p[0], p[1], task::SOCCER_BALL_Z];
                self.set_object_xyz(obj);
                obj
            }
            Task::SweepInto => {
                // MetaWorld keeps the puck's current height (read before it is moved).
                let z = self.physics.xpos(self.ids.object_body)[2];
                let obj = [p[0], p[1], z];
                self.set_object_xyz(obj);
                obj
            }
        };
        let target = task::target(self.task, p);
        let frame = self.frame();
        let obs = Self::observation(&frame, &frame, target);
        self.episode = Some(Episode {
            variant: variant.clone(),
            step: 0,
            target,
            obj_init,
            init_tcp,
            prev_frame: frame,
            last_obs: obs.clone(),
        });
        Ok(obs)
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, SimError> {
        validate_action(action, ACTION_DIM)?;
        if self.episode()?.step >= MAX_PATH_LENGTH {
            return Err(SimError::NotReady(
                "the episode reached its step limit (truncated): call reset",
            ));
        }
        // set_xyz_action: clip, scale in float32, add to the mocap target, clip to the mocap box.
        let mut mocap = self.physics.mocap_pos();
        for i in 0..3 {
            let delta = action[i].clamp(-1.0, 1.0) * ACTION_SCALE;
            mocap[i] = (mocap[i] + delta as f64).clamp(MOCAP_LOW[i], MOCAP_HIGH[i]);
        }
        self.physics.set_mocap(mocap, MOCAP_QUAT);
        let grip = action[3] as f64;
        self.physics.simulate(&[grip, -grip], FRAME_SKIP);
        self.physics.forward();

        let frame = self.frame();
        let tcp = self.tcp();
        let left_pad = self.physics.xpos(self.ids.left_pad);
        let right_pad = self.physics.xpos(self.ids.right_pad);
        let touching = self.touching_object();
        let ep = self.episode.as_mut().expect("checked above");
        ep.step += 1;
        let mut obs = Self::observation(&frame, &ep.prev_frame, ep.target);
        ep.prev_frame = frame;
        let (lo, hi) = self.task.goal_space();
        clip_obs(&mut obs, lo, hi);
        let eval = task::evaluate(
            self.task,
            &task::EvalInput {
                obs: &obs,
                tcp,
                left_pad,
                right_pad,
                touching,
                target: ep.target,
                obj_init: ep.obj_init,
                init_tcp: ep.init_tcp,
            },
        );
        ep.last_obs.clone_from(&obs);
        let truncated = ep.step == MAX_PATH_LENGTH;
        Ok(Step {
            obs,
            reward: eval.reward,
            success: eval.success,
            terminated: false,
            truncated,
            info: eval.info,
        })
    }

    fn privileged_state(&self) -> Result<PrivilegedState, SimError> {
        Ok(self.privileged_from(self.episode()?))
    }

    fn snapshot(&self) -> Result<Snapshot, SimError> {
        let ep = self.episode()?;
        Ok(Snapshot {
            env_name: self.spec.name.clone(),
            variant: ep.variant.clone(),
            physics: self.physics.state(),
            task_state: ep.to_vec(),
            step: ep.step,
        })
    }

    fn restore(&mut self, snapshot: &Snapshot) -> Result<(), SimError> {
        if snapshot.env_name != self.spec.name {
            return Err(SimError::InvalidSnapshot(format!(
                "snapshot is of {}, this environment runs {}",
                snapshot.env_name, self.spec.name
            )));
        }
        snapshot.variant.validate(self.task)?;
        let episode = Episode::from_vec(
            snapshot.variant.clone(),
            snapshot.step,
            &snapshot.task_state,
        )?;
        self.apply_model_edits(&snapshot.variant);
        self.physics.set_state(&snapshot.physics)?;
        self.episode = Some(episode);
        Ok(())
    }
}

/// Clip a step observation to MetaWorld's observation space (hand box, gripper `[-1, 1]`, goal space).
fn clip_obs(obs: &mut [f64], goal_lo: Vec3, goal_hi: Vec3) {
    for base in [0, FRAME] {
        for i in 0..3 {
            obs[base + i] = obs[base + i].clamp(HAND_SPACE_LOW[i], HAND_SPACE_HIGH[i]);
        }
        obs[base + 3] = obs[base + 3].clamp(-1.0, 1.0);
    }
    for i in 0..3 {
        obs[36 + i] = obs[36 + i].clamp(goal_lo[i], goal_hi[i]);
    }
}

pub(crate) fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub(crate) fn norm(v: Vec3) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn task_names_follow_the_registry_alias_rule() {
        assert_eq!(Task::ALL.len(), dillo_tasks::METAWORLD.len());
        for t in Task::ALL {
            assert!(dillo_tasks::METAWORLD.contains(&t.name()), "{}", t.name());
            assert_eq!(t.name().parse::<Task>().unwrap(), t);
            let short = t.name().trim_end_matches("-v3");
            assert_eq!(format!(" {short} ").parse::<Task>().unwrap(), t);
        }
        let e = "drawer-close-v3".parse::<Task>().unwrap_err().to_string();
        assert!(e.contains("drawer-close-v3"), "{e}");
    }
}
