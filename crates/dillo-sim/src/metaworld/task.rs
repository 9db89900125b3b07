//! What differs between the three tasks: scenes, reset spaces, object readings, rewards and success.
use super::scene::SceneIds;
use super::{norm, sub, Task};
use crate::physics::{Physics, Vec3};
use crate::reward::{hamacher_product, tolerance};
use crate::{MetaWorldStepInfo, StepInfo};

/// Drawer-open: how far the handle must travel (`maxDist`).
const DRAWER_MAX_DIST: f64 = 0.2;
/// Soccer: the ball's resting height, kept from the task's initial configuration.
pub(super) const SOCCER_BALL_Z: f64 = 0.03;
/// Sweep-into: the hole, a fixed target.
const SWEEP_GOAL: Vec3 = [0.0, 0.84, 0.02];
/// Soccer and sweep-into redraw a reset vector while the object starts this close to the goal.
const MIN_START_DISTANCE: f64 = 0.15;

impl Task {
    /// Scene XML, relative to MetaWorld's `assets/` folder.
    pub fn scene(self) -> &'static str {
        match self {
            Task::DrawerOpen => "sawyer_xyz/sawyer_drawer.xml",
            Task::Soccer => "sawyer_xyz/sawyer_soccer.xml",
            Task::SweepInto => "sawyer_xyz/sawyer_table_with_hole.xml",
        }
    }

    /// Bounds of the random reset vector (`_random_reset_space`).
    pub fn reset_space(self) -> (Vec<f64>, Vec<f64>) {
        match self {
            Task::DrawerOpen => (vec![-0.1, 0.9, 0.0], vec![0.1, 0.9, 0.0]),
            Task::Soccer => (
                vec![-0.1, 0.6, 0.03, -0.1, 0.8, 0.0],
                vec![0.1, 0.7, 0.03, 0.1, 0.9, 0.0],
            ),
            Task::SweepInto => (
                vec![-0.1, 0.6, 0.02, -0.001, 0.8399, 0.0199],
                vec![0.1, 0.7, 0.02, 0.001, 0.8401, 0.0201],
            ),
        }
    }

    /// Whether MetaWorld's reset keeps this vector (it redraws while the object starts within
    /// 0.15 m of the goal in the xy plane).
    pub fn accepts_reset_vector(self, v: &[f64]) -> bool {
        let dist_xy = |g: [f64; 2]| ((v[0] - g[0]).powi(2) + (v[1] - g[1]).powi(2)).sqrt();
        match self {
            Task::DrawerOpen => true,
            Task::Soccer => dist_xy([v[3], v[4]]) >= MIN_START_DISTANCE,
            Task::SweepInto => dist_xy([SWEEP_GOAL[0], SWEEP_GOAL[1]]) >= MIN_START_DISTANCE,
        }
    }

    /// Bounds the goal part of a step observation is clipped to (`goal_space`).
    pub fn goal_space(self) -> (Vec3, Vec3) {
        match self {
            Task::DrawerOpen => (super::MOCAP_LOW, super::MOCAP_HIGH),
            Task::Soccer => ([-0.1, 0.8, 0.0], [0.1, 0.9, 0.0]),
            Task::SweepInto => ([-0.001, 0.8399, 0.0199], [0.001, 0.8401, 0.0201]),
        }
    }

    /// Where the hand is driven at reset. Drawer-open stores it as float32.
    pub fn hand_init(self) -> Vec3 {
        match self {
            Task::DrawerOpen => [0.0, 0.6f32 as f64, 0.2f32 as f64],
            Task::Soccer | Task::SweepInto => [0.0, 0.6, 0.2],
        }
    }

    /// Success when the object-to-target distance is at most this (metres).
    pub fn success_radius(self) -> f64 {
        match self {
            Task::DrawerOpen => 0.03,
            Task::Soccer => 0.07,
            Task::SweepInto => 0.05,
        }
    }

    /// The object noun the teacher and the parser use.
    pub fn object_noun(self) -> &'static str {
        match self {
            Task::DrawerOpen => "drawer",
            Task::Soccer => "ball",
            Task::SweepInto => "puck",
        }
    }
}

/// The goal position a reset vector implies.
pub(super) fn target(task: Task, p: &[f64]) -> Vec3 {
    match task {
        Task::DrawerOpen => [p[0] + 0.0, p[1] + (-0.16 - DRAWER_MAX_DIST), p[2] + 0.09],
        Task::Soccer => [p[3], p[4], p[5]],
        Task::SweepInto => SWEEP_GOAL,
    }
}

/// Object position as the observation reports it (the drawer's is its handle).
pub(super) fn object_pos(task: Task, p: &Physics, ids: &SceneIds) -> Vec3 {
    let x = p.xpos(ids.object_body);
    match task {
        Task::DrawerOpen => [x[0] + 0.0, x[1] + -0.16, x[2] + 0.0],
        Task::Soccer | Task::SweepInto => x,
    }
}

/// Object quaternion in the observation's convention: scalar-first for the drawer (`xquat`),
/// scalar-last for soccer and sweep-into (converted from a rotation matrix, as SciPy does).
pub(super) fn object_quat_obs(task: Task, p: &Physics, ids: &SceneIds) -> [f64; 4] {
    match task {
        Task::DrawerOpen => p.xquat(ids.object_body),
        Task::Soccer => quat_from_matrix_xyzw(&p.xmat(ids.object_body)),
        Task::SweepInto => {
            quat_from_matrix_xyzw(&p.geom_xmat(ids.object_geom.expect("objGeom in sweep-into")))
        }
    }
}

/// Object quaternion, always scalar-first.
pub(super) fn object_quat_wxyz(task: Task, p: &Physics, ids: &SceneIds) -> [f64; 4] {
    let q = object_quat_obs(task, p, ids);
    match task {
        Task::DrawerOpen => q,
        Task::Soccer | Task::SweepInto => [q[3], q[0], q[1], q[2]],
    }
}

/// The distance the success test compares with [`Task::success_radius`].
pub(super) fn obj_to_target(task: Task, obj: Vec3, target: Vec3) -> f64 {
    match task {
        Task::DrawerOpen | Task::Soccer => norm(sub(obj, target)),
        Task::SweepInto => norm(sub(obj, [target[0], target[1], obj[2]])),
    }
}

/// Rotation matrix (row-major) to a unit quaternion `(x, y, z, w)`, choosing the numerically
/// largest of the diagonal and the trace first (SciPy's `Rotation.from_matrix`).
pub(crate) fn quat_from_matrix_xyzw(m: &[f64; 9]) -> [f64; 4] {
    let at = |r: usize, c: usize| m[3 * r + c];
    let trace = at(0, 0) + at(1, 1) + at(2, 2);
    let decision = [at(0, 0), at(1, 1), at(2, 2), trace];
    let mut choice = 0;
    for (i, &d) in decision.iter().enumerate() {
        if d > decision[choice] {
            choice = i;
        }
    }
    let mut q = [0.0; 4];
    if choice != 3 {
        let i = choice;
        let j = (i + 1) % 3;
        let k = (j + 1) % 3;
        q[i] = 1.0 - decision[3] + 2.0 * at(i, i);
        q[j] = at(j, i) + at(i, j);
        q[k] = at(k, i) + at(i, k);
        q[3] = at(k, j) - at(j, k);
    } else {
        q[0] = at(2, 1) - at(1, 2);
        q[1] = at(0, 2) - at(2, 0);
        q[2] = at(1, 0) - at(0, 1);
        q[3] = 1.0 + decision[3];
    }
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    q.map(|v| v / n)
}

/// Everything a reward needs, read after the step.
pub(super) struct EvalInput<'a> {
    /// The clipped observation.
    pub obs: &'a [f64],
    pub tcp: Vec3,
    pub left_pad: Vec3,
    pub right_pad: Vec3,
    pub touching: bool,
    pub target: Vec3,
    pub obj_init: Vec3,
    pub init_tcp: Vec3,
}

/// Reward, success and diagnostics of one step.
pub(super) struct Evaluation {
    pub reward: f64,
    pub success: bool,
    pub info: StepInfo,
}

fn v3(s: &[f64]) -> Vec3 {
    [s[0], s[1], s[2]]
}

fn scale(v: Vec3, s: Vec3) -> Vec3 {
    [v[0] * s[0], v[1] * s[1], v[2] * s[2]]
}

/// MetaWorld's "v2" rewards.
pub(super) fn evaluate(task: Task, e: &EvalInput) -> Evaluation {
    match task {
        Task::DrawerOpen => evaluate_drawer(e),
        Task::Soccer => evaluate_soccer(e),
        Task::SweepInto => evaluate_sweep_into(e),
    }
}

fn evaluate_drawer(e: &EvalInput) -> Evaluation {
    let gripper = v3(&e.obs[0..3]);
    let handle = v3(&e.obs[4..7]);
    let handle_error = norm(sub(handle, e.target));
    let opening = tolerance(handle_error, 0.0, 0.02, DRAWER_MAX_DIST);
    let handle_pos_init = [
        e.target[0] + 0.0,
        e.target[1] + DRAWER_MAX_DIST,
        e.target[2] + 0.0,
    ];
    let xy_emphasis = [3.0, 3.0, 1.0];
    let gripper_error = scale(sub(handle, gripper), xy_emphasis);
    let gripper_error_init = scale(sub(handle_pos_init, e.init_tcp), xy_emphasis);
    let caging = tolerance(norm(gripper_error), 0.0, 0.01, norm(gripper_error_init));
    let reward = (caging + opening) * 5.0;
    Evaluation {
        reward,
        success: handle_error <= 0.03,
        info: StepInfo {
            metaworld: Some(MetaWorldStepInfo {
                near_object: norm(sub(handle, gripper)) <= 0.03,
                grasp_success: e.obs[3] > 0.0,
                grasp_reward: caging,
                in_place_reward: opening,
                obj_to_target: handle_error,
                unscaled_reward: reward,
            }),
        },
    }
}

/// Margins of MetaWorld's per-task `_gripper_caging_reward` (soccer and sweep-into).
struct CagingMargins {
    obj_radius: f64,
    grip_success_margin: f64,
    x_z_success_margin: f64,
}

const PAD_SUCCESS_MARGIN: f64 = 0.05;

fn caging_reward(e: &EvalInput, obj: Vec3, m: &CagingMargins) -> f64 {
    let delta_left = e.left_pad[1] - obj[1];
    let delta_right = obj[1] - e.right_pad[1];
    let right_margin = ((obj[1] - e.right_pad[1]).abs() - PAD_SUCCESS_MARGIN).abs();
    let left_margin = ((obj[1] - e.left_pad[1]).abs() - PAD_SUCCESS_MARGIN).abs();
    let r = m.obj_radius;
    let right_caging = tolerance(delta_right, r, PAD_SUCCESS_MARGIN, right_margin);
    let left_caging = tolerance(delta_left, r, PAD_SUCCESS_MARGIN, left_margin);
    let right_gripping = tolerance(delta_right, r, m.grip_success_margin, right_margin);
    let left_gripping = tolerance(delta_left, r, m.grip_success_margin, left_margin);
    let y_caging = hamacher_product(right_caging, left_caging);
    let y_gripping = hamacher_product(right_gripping, left_gripping);

    let xz = |v: Vec3| [v[0], 0.0, v[2]];
    let tcp_obj_xz = norm(sub(xz(e.tcp), xz(obj)));
    let xz_margin = norm(sub(xz(e.obj_init), xz(e.init_tcp))) - m.x_z_success_margin;
    let x_z_caging = tolerance(tcp_obj_xz, 0.0, m.x_z_success_margin, xz_margin);

    let caging = hamacher_product(y_caging, x_z_caging);
    let gripping = if caging > 0.95 { y_gripping } else { 0.0 };
    (caging + gripping) / 2.0
}

fn evaluate_soccer(e: &EvalInput) -> Evaluation {
    const TARGET_RADIUS: f64 = 0.07;
    let obj = v3(&e.obs[4..7]);
    let tcp_opened = e.obs[3];
    let x_scaling = [3.0, 1.0, 1.0];
    let tcp_to_obj = norm(sub(obj, e.tcp));
    let target_to_obj = norm(scale(sub(obj, e.target), x_scaling));
    let target_to_obj_init = norm(scale(sub(obj, e.obj_init), x_scaling));
    let mut in_place = tolerance(target_to_obj, 0.0, TARGET_RADIUS, target_to_obj_init);
    let goal_line = e.target[1] - 0.1;
    if obj[1] > goal_line && (obj[0] - e.target[0]).abs() > 0.10 {
        in_place = (in_place - 2.0 * ((obj[1] - goal_line) / (1.0 - goal_line))).clamp(0.0, 1.0);
    }
    let grasped = caging_reward(
        e,
        obj,
        &CagingMargins {
            obj_radius: 0.013,
            grip_success_margin: 0.013 + 0.01,
            x_z_success_margin: 0.005,
        },
    );
    let mut reward = 3.0 * grasped + 6.5 * in_place;
    if target_to_obj < TARGET_RADIUS {
        reward = 10.0;
    }
    let unscaled_distance = norm(sub(obj, e.target));
    Evaluation {
        reward,
        success: unscaled_distance <= 0.07,
        info: StepInfo {
            metaworld: Some(MetaWorldStepInfo {
                near_object: tcp_to_obj <= 0.03,
                grasp_success: e.touching && tcp_opened > 0.0 && obj[2] - 0.02 > e.obj_init[2],
                grasp_reward: grasped,
                in_place_reward: in_place,
                obj_to_target: unscaled_distance,
                unscaled_reward: reward,
            }),
        },
    }
}

fn evaluate_sweep_into(e: &EvalInput) -> Evaluation {
    const TARGET_RADIUS: f64 = 0.05;
    let obj = v3(&e.obs[4..7]);
    let tcp_opened = e.obs[3];
    let target = [e.target[0], e.target[1], obj[2]];
    let obj_to_target = norm(sub(obj, target));
    let tcp_to_obj = norm(sub(obj, e.tcp));
    let in_place_margin = norm(sub(e.obj_init, target));
    let in_place = tolerance(obj_to_target, 0.0, TARGET_RADIUS, in_place_margin);
    let grasped = caging_reward(
        e,
        obj,
        &CagingMargins {
            obj_radius: 0.02,
            grip_success_margin: 0.02 + 0.005,
            x_z_success_margin: 0.01,
        },
    );
    let mut reward = 2.0 * grasped + 6.0 * hamacher_product(grasped, in_place);
    if obj_to_target < TARGET_RADIUS {
        reward = 10.0;
    }
    Evaluation {
        reward,
        success: obj_to_target <= 0.05,
        info: StepInfo {
            metaworld: Some(MetaWorldStepInfo {
                near_object: tcp_to_obj <= 0.03,
                grasp_success: e.touching && tcp_opened > 0.0,
                grasp_reward: grasped,
                in_place_reward: in_place,
                obj_to_target,
                unscaled_reward: reward,
            }),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quaternion_of_identity_and_of_a_half_turn() {
        let id = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        assert_eq!(quat_from_matrix_xyzw(&id), [0.0, 0.0, 0.0, 1.0]);
        // 180 degrees about z: diag(-1, -1, 1)
        let rz = [-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0];
        assert_eq!(quat_from_matrix_xyzw(&rz), [0.0, 0.0, 1.0, 0.0]);
        // 90 degrees about x
        let rx = [1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0];
        let q = quat_from_matrix_xyzw(&rx);
        let h = std::f64::consts::FRAC_1_SQRT_2;
        assert!(
            (q[0] - h).abs() < 1e-15 && (q[3] - h).abs() < 1e-15,
            "{q:?}"
        );
    }

    #[test]
    fn drawer_target_is_36_cm_in_front_and_9_cm_up() {
        let t = target(Task::DrawerOpen, &[0.05, 0.9, 0.0]);
        assert!((t[0] - 0.05).abs() < 1e-15);
        assert!((t[1] - 0.54).abs() < 1e-12);
        assert!((t[2] - 0.09).abs() < 1e-15);
    }

    #[test]
    fn reset_vectors_too_close_to_the_goal_are_refused() {
        assert!(!Task::Soccer.accepts_reset_vector(&[0.0, 0.7, 0.03, 0.0, 0.8, 0.0]));
        assert!(Task::Soccer.accepts_reset_vector(&[0.0, 0.6, 0.03, 0.1, 0.9, 0.0]));
        assert!(!Task::SweepInto.accepts_reset_vector(&[0.0, 0.7, 0.02, 0.0, 0.84, 0.02]));
        assert!(Task::SweepInto.accepts_reset_vector(&[0.0, 0.6, 0.02, 0.0, 0.84, 0.02]));
        assert!(Task::DrawerOpen.accepts_reset_vector(&[0.0, 0.9, 0.0]));
    }
}
