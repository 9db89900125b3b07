//! What happened during a chunk, measured from the privileged states.
use dillo_data::{ChunkStates, DecisionStep};

/// Thresholds (metres, gripper units) below which a change counts as none.
/// Axis and gripper thresholds are those of the evaluation's `f_extract` (0.002 m, 0.005).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionThresholds {
    /// Per-axis displacement that counts as movement. Default 0.002 m.
    pub axis: f64,
    /// Gripper-opening change that counts as opening/closing. Default 0.005.
    pub gripper: f64,
    /// Change of a distance that counts as approaching/receding or progress. Default 0.003 m.
    pub distance: f64,
}

impl Default for MotionThresholds {
    fn default() -> Self {
        Self {
            axis: 0.002,
            gripper: 0.005,
            distance: 0.003,
        }
    }
}

/// Sign of a change: -1, 0 or +1 after thresholding.
pub fn sign(delta: f64, eps: f64) -> i8 {
    if delta > eps {
        1
    } else if delta < -eps {
        -1
    } else {
        0
    }
}

/// Measured motion of a chunk.
#[derive(Debug, Clone, PartialEq)]
pub struct ChunkMotion {
    /// Hand displacement over the chunk.
    pub hand_delta: [f64; 3],
    /// Length of the hand's path (sum of per-step displacements).
    pub hand_path: f64,
    /// Gripper-opening change (positive: opening).
    pub gripper_delta: f64,
    /// Gripper opening at the start.
    pub gripper_start: f64,
    /// Object displacement.
    pub object_delta: [f64; 3],
    /// TCP-to-object distance at the start and end.
    pub reach_start: f64,
    pub reach_end: f64,
    /// TCP-to-object distance in the xy plane at the start and end.
    pub reach_xy_start: f64,
    pub reach_xy_end: f64,
    /// Height of the TCP above the object at the end.
    pub height_above_object: f64,
    /// Object-to-target distance at the start and end.
    pub target_start: f64,
    pub target_end: f64,
    /// Both pads touched the object at some instant.
    pub touched: bool,
    /// The success test held at the end of the chunk.
    pub success_end: bool,
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn dist_xy(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

impl ChunkMotion {
    /// Measure a decision step's chunk (up to the steps that really ran).
    pub fn of(step: &DecisionStep, success_radius: f64) -> Self {
        let s = &step.states;
        let last = (step.steps_executed as usize).min(s.len().saturating_sub(1));
        let at = |f: &[f64], i| ChunkStates::at3(f, i);
        let (h0, hk) = (at(&s.hand, 0), at(&s.hand, last));
        let (t0, tk) = (at(&s.tcp, 0), at(&s.tcp, last));
        let (o0, ok) = (at(&s.object_pos, 0), at(&s.object_pos, last));
        let hand_path = (1..=last)
            .map(|i| dist(at(&s.hand, i - 1), at(&s.hand, i)))
            .sum();
        Self {
            hand_delta: [hk[0] - h0[0], hk[1] - h0[1], hk[2] - h0[2]],
            hand_path,
            gripper_delta: s.gripper[last] - s.gripper[0],
            gripper_start: s.gripper[0],
            object_delta: [ok[0] - o0[0], ok[1] - o0[1], ok[2] - o0[2]],
            reach_start: dist(t0, o0),
            reach_end: dist(tk, ok),
            reach_xy_start: dist_xy(t0, o0),
            reach_xy_end: dist_xy(tk, ok),
            height_above_object: tk[2] - ok[2],
            target_start: s.obj_to_target[0],
            target_end: s.obj_to_target[last],
            touched: s.touching[..=last].iter().any(|&t| t),
            success_end: s.obj_to_target[last] <= success_radius,
        }
    }

    /// Net hand displacement.
    pub fn hand_distance(&self) -> f64 {
        dist(self.hand_delta, [0.0; 3])
    }

    /// Net object displacement.
    pub fn object_distance(&self) -> f64 {
        dist(self.object_delta, [0.0; 3])
    }
}
