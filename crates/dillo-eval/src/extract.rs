//! `f_extract(o_t, o_{t+k})`: the true slots of a transition from privileged states.
//!
//! Frame and signs (the teacher prompt's direction words): +x right, +y forward, +z up, in
//! metres; gripper openness in `[0, 1]`, larger = more open (MetaWorld's observation index 3),
//! so an increase is `opening`.
//!
//! Rules (all thresholds in [`ExtractConfig`], strict `>`):
//! - robot / object axis: `|delta| > axis_eps` (0.002 m) moves in the sign's direction, else
//!   `static`;
//! - gripper: `|delta| > gripper_eps` (0.005) is opening / closing, else `no_change`;
//! - approach: the change of the hand-to-object distance, `< -approach_eps` approaching,
//!   `> approach_eps` receding, else `no_change`;
//! - target: `on_target` when the final object-to-goal distance is `<= on_target_radius`;
//!   otherwise the change of that distance, `< -target_eps` closer, `> target_eps` farther; for
//!   drawer tasks (object = handle, goal = its target position) the same change reads as
//!   `opening` / `closing` (toward the open target = opening for [`TaskKind::DrawerOpen`], toward
//!   the closed target = closing for [`TaskKind::DrawerClose`]). Inside the dead band the slot
//!   is `None`: there is no "no progress" label, and T2O counts any target claim as wrong then.
use crate::slots::{
    ApproachLabel, GripperLabel, ObjectSlots, RobotSlots, Slots, TargetLabel, XLabel, YLabel,
    ZLabel,
};
use serde::{Deserialize, Serialize};

/// What the object-to-target slot means for a task.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskKind {
    /// Move an object to a goal (soccer, sweep-into, push, ...): closer / farther / on target.
    #[default]
    ObjectToGoal,
    /// Open a drawer (object = handle, goal = its open position): opening / closing / on target.
    DrawerOpen,
    /// Close a drawer (object = handle, goal = its closed position): closing / opening / on target.
    DrawerClose,
}

/// One privileged observation; plain numbers, independent of the simulator crate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ExtractInput {
    /// End-effector position (m).
    pub hand: [f64; 3],
    /// Gripper openness, larger = more open.
    pub gripper: f64,
    /// Task object position (m); the handle for drawer tasks.
    pub object: [f64; 3],
    /// Target position of the object (m).
    pub goal: [f64; 3],
    /// How to read object-to-target progress.
    pub task_kind: TaskKind,
}

/// Thresholds of [`f_extract_with`]; [`Default`] gives the paper's values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ExtractConfig {
    /// Per-axis movement threshold of the end effector, metres (paper: 0.002).
    pub robot_axis_eps: f64,
    /// Per-axis movement threshold of the object, metres (paper: 0.002).
    pub object_axis_eps: f64,
    /// Gripper openness change threshold (paper: 0.005).
    pub gripper_eps: f64,
    /// Hand-to-object distance change threshold, metres (default 0.002, the axis threshold:
    /// the paper gives no value).
    pub approach_eps: f64,
    /// Object-to-goal distance change threshold, metres (default 0.002, as above).
    pub target_eps: f64,
    /// Final object-to-goal distance at or below which the object is on target, metres
    /// (default 0.05; MetaWorld success radii are 0.05 sweep-into, 0.07 soccer, 0.03 drawer).
    pub on_target_radius: f64,
}

impl Default for ExtractConfig {
    fn default() -> Self {
        Self {
            robot_axis_eps: 0.002,
            object_axis_eps: 0.002,
            gripper_eps: 0.005,
            approach_eps: 0.002,
            target_eps: 0.002,
            on_target_radius: 0.05,
        }
    }
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    a.iter()
        .zip(b.iter())
        .map(|(p, q)| (p - q) * (p - q))
        .sum::<f64>()
        .sqrt()
}

/// -1, 0 or +1 for a change outside / inside the dead band `eps`.
fn sign(delta: f64, eps: f64) -> i8 {
    if delta > eps {
        1
    } else if delta < -eps {
        -1
    } else {
        0
    }
}

fn axes(before: [f64; 3], after: [f64; 3], eps: f64) -> (XLabel, YLabel, ZLabel) {
    let s = |i: usize| sign(after[i] - before[i], eps);
    let x = match s(0) {
        1 => XLabel::Right,
        -1 => XLabel::Left,
        _ => XLabel::Static,
    };
    let y = match s(1) {
        1 => YLabel::Forward,
        -1 => YLabel::Backward,
        _ => YLabel::Static,
    };
    let z = match s(2) {
        1 => ZLabel::Up,
        -1 => ZLabel::Down,
        _ => ZLabel::Static,
    };
    (x, y, z)
}

/// [`f_extract_with`] with the default thresholds.
pub fn f_extract(before: &ExtractInput, after: &ExtractInput) -> Slots {
    f_extract_with(before, after, &ExtractConfig::default())
}

/// The true slots of the transition `before -> after` (the task kind is `before`'s).
pub fn f_extract_with(before: &ExtractInput, after: &ExtractInput, cfg: &ExtractConfig) -> Slots {
    let (rx, ry, rz) = axes(before.hand, after.hand, cfg.robot_axis_eps);
    let (ox, oy, oz) = axes(before.object, after.object, cfg.object_axis_eps);
    let gripper = match sign(after.gripper - before.gripper, cfg.gripper_eps) {
        1 => GripperLabel::Opening,
        -1 => GripperLabel::Closing,
        _ => GripperLabel::NoChange,
    };
    let d_hand = dist(after.hand, after.object) - dist(before.hand, before.object);
    let approach = match sign(d_hand, cfg.approach_eps) {
        -1 => ApproachLabel::Approaching,
        1 => ApproachLabel::Receding,
        _ => ApproachLabel::NoChange,
    };
    let final_goal = dist(after.object, after.goal);
    let d_goal = final_goal - dist(before.object, before.goal);
    let target = if final_goal <= cfg.on_target_radius {
        Some(TargetLabel::OnTarget)
    } else {
        let (nearer, farther) = match before.task_kind {
            TaskKind::ObjectToGoal => (TargetLabel::Closer, TargetLabel::Farther),
            TaskKind::DrawerOpen => (TargetLabel::Opening, TargetLabel::Closing),
            TaskKind::DrawerClose => (TargetLabel::Closing, TargetLabel::Opening),
        };
        match sign(d_goal, cfg.target_eps) {
            -1 => Some(nearer),
            1 => Some(farther),
            _ => None,
        }
    };
    Slots {
        robot: RobotSlots {
            x: Some(rx),
            y: Some(ry),
            z: Some(rz),
            gripper: Some(gripper),
            approach: Some(approach),
        },
        object: ObjectSlots {
            x: Some(ox),
            y: Some(oy),
            z: Some(oz),
            target,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(hand: [f64; 3], gripper: f64, object: [f64; 3]) -> ExtractInput {
        ExtractInput {
            hand,
            gripper,
            object,
            goal: [0.0, 1.0, 0.0],
            task_kind: TaskKind::ObjectToGoal,
        }
    }

    #[test]
    fn axis_threshold_is_strict_and_signed() {
        let a = obs([0.0, 0.0, 0.2], 0.5, [0.0, 0.5, 0.0]);
        // just below / at the threshold: static (|delta| > 0.002 is required)
        let b = obs([0.0019, -0.002, 0.2 + 0.0015], 0.5, [0.0, 0.5, 0.0]);
        let s = f_extract(&a, &b);
        assert_eq!(s.robot.x, Some(XLabel::Static));
        assert_eq!(s.robot.y, Some(YLabel::Static));
        assert_eq!(s.robot.z, Some(ZLabel::Static));
        // just above: moving, with +x right, +y forward, +z up
        let c = obs([0.0021, 0.003, 0.2 - 0.0025], 0.5, [0.0, 0.5, 0.0]);
        let s = f_extract(&a, &c);
        assert_eq!(s.robot.x, Some(XLabel::Right));
        assert_eq!(s.robot.y, Some(YLabel::Forward));
        assert_eq!(s.robot.z, Some(ZLabel::Down));
        let d = obs([-0.01, -0.01, 0.25], 0.5, [0.0, 0.5, 0.0]);
        let s = f_extract(&a, &d);
        assert_eq!(s.robot.x, Some(XLabel::Left));
        assert_eq!(s.robot.y, Some(YLabel::Backward));
        assert_eq!(s.robot.z, Some(ZLabel::Up));
    }

    #[test]
    fn gripper_threshold() {
        let a = obs([0.0; 3], 0.5, [0.0, 0.5, 0.0]);
        let s = |g: f64| {
            f_extract(&a, &obs([0.0; 3], g, [0.0, 0.5, 0.0]))
                .robot
                .gripper
        };
        assert_eq!(s(0.504), Some(GripperLabel::NoChange));
        assert_eq!(s(0.496), Some(GripperLabel::NoChange));
        assert_eq!(s(0.506), Some(GripperLabel::Opening));
        assert_eq!(s(0.494), Some(GripperLabel::Closing));
    }

    #[test]
    fn approach_and_object_axes() {
        let a = obs([0.0, 0.0, 0.0], 0.5, [0.0, 0.5, 0.0]);
        // hand moves 5 cm toward the object
        let s = f_extract(&a, &obs([0.0, 0.05, 0.0], 0.5, [0.0, 0.5, 0.0]));
        assert_eq!(s.robot.approach, Some(ApproachLabel::Approaching));
        assert_eq!(s.object.x, Some(XLabel::Static));
        assert_eq!(
            s.object.target, None,
            "object did not move: no progress label"
        );
        // hand moves away
        let s = f_extract(&a, &obs([0.0, -0.05, 0.0], 0.5, [0.0, 0.5, 0.0]));
        assert_eq!(s.robot.approach, Some(ApproachLabel::Receding));
        // hand and object move together: no arm-to-object change, object forward & closer
        let s = f_extract(&a, &obs([0.0, 0.05, 0.0], 0.5, [0.0, 0.55, 0.0]));
        assert_eq!(s.robot.approach, Some(ApproachLabel::NoChange));
        assert_eq!(s.object.y, Some(YLabel::Forward));
        assert_eq!(s.object.target, Some(TargetLabel::Closer));
        // object pushed back, away from the goal at y = 1
        let s = f_extract(&a, &obs([0.0, 0.0, 0.0], 0.5, [0.01, 0.45, 0.0]));
        assert_eq!(s.object.x, Some(XLabel::Right));
        assert_eq!(s.object.y, Some(YLabel::Backward));
        assert_eq!(s.object.target, Some(TargetLabel::Farther));
    }

    #[test]
    fn on_target_radius_and_config() {
        let a = obs([0.0; 3], 0.5, [0.0, 0.9, 0.0]);
        let b = obs([0.0; 3], 0.5, [0.0, 0.96, 0.0]);
        assert_eq!(f_extract(&a, &b).object.target, Some(TargetLabel::OnTarget));
        let tight = ExtractConfig {
            on_target_radius: 0.03,
            ..ExtractConfig::default()
        };
        assert_eq!(
            f_extract_with(&a, &b, &tight).object.target,
            Some(TargetLabel::Closer)
        );
        // a larger axis threshold turns a 3 mm move into static
        let c = obs([0.003, 0.0, 0.0], 0.5, [0.0, 0.9, 0.0]);
        let loose = ExtractConfig {
            robot_axis_eps: 0.005,
            ..ExtractConfig::default()
        };
        assert_eq!(f_extract(&a, &c).robot.x, Some(XLabel::Right));
        assert_eq!(f_extract_with(&a, &c, &loose).robot.x, Some(XLabel::Static));
    }

    #[test]
    fn drawer_tasks_read_opening_and_closing() {
        // MetaWorld drawer-open: the handle slides toward -y when opening; goal = open position.
        let mk = |y: f64, kind: TaskKind, goal_y: f64| ExtractInput {
            hand: [0.0, y, 0.1],
            gripper: 0.2,
            object: [0.0, y, 0.09],
            goal: [0.0, goal_y, 0.09],
            task_kind: kind,
        };
        let s = f_extract(
            &mk(0.70, TaskKind::DrawerOpen, 0.54),
            &mk(0.66, TaskKind::DrawerOpen, 0.54),
        );
        assert_eq!(s.object.target, Some(TargetLabel::Opening));
        assert_eq!(s.object.y, Some(YLabel::Backward));
        let s = f_extract(
            &mk(0.66, TaskKind::DrawerOpen, 0.54),
            &mk(0.70, TaskKind::DrawerOpen, 0.54),
        );
        assert_eq!(s.object.target, Some(TargetLabel::Closing));
        let s = f_extract(
            &mk(0.66, TaskKind::DrawerOpen, 0.54),
            &mk(0.56, TaskKind::DrawerOpen, 0.54),
        );
        assert_eq!(s.object.target, Some(TargetLabel::OnTarget));
        // drawer-close: goal = the closed position, moving toward it is closing
        let s = f_extract(
            &mk(0.60, TaskKind::DrawerClose, 0.74),
            &mk(0.64, TaskKind::DrawerClose, 0.74),
        );
        assert_eq!(s.object.target, Some(TargetLabel::Closing));
        let s = f_extract(
            &mk(0.64, TaskKind::DrawerClose, 0.74),
            &mk(0.60, TaskKind::DrawerClose, 0.74),
        );
        assert_eq!(s.object.target, Some(TargetLabel::Opening));
    }
}
