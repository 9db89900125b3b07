//! MetaWorld's scripted experts for the three tasks, reading only the observation.
//!
//! Each computes `p * (to - hand)` for a task-specific waypoint `to` (unclipped, stored as float32 as
//! MetaWorld's `Action` array does) and a fixed or rule-based gripper effort.
use crate::metaworld::Task;

/// A scripted expert policy for one task.
#[derive(Debug, Clone, Copy)]
pub struct ScriptedExpert {
    task: Task,
}

fn move_to(hand: [f64; 3], to: [f64; 3], p: f64) -> [f64; 3] {
    [
        (to[0] - hand[0]) * p,
        (to[1] - hand[1]) * p,
        (to[2] - hand[2]) * p,
    ]
}

fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn dist_xy(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

impl ScriptedExpert {
    /// The expert for `task`.
    pub fn new(task: Task) -> Self {
        Self { task }
    }

    /// The action for a 39-value MetaWorld observation.
    ///
    /// # Panics
    /// If `obs` has fewer than 39 values.
    pub fn act(&self, obs: &[f64]) -> [f32; 4] {
        assert!(obs.len() >= 39, "a MetaWorld observation has 39 values");
        let hand = [obs[0], obs[1], obs[2]];
        let obj = [obs[4], obs[5], obs[6]];
        let goal = [obs[36], obs[37], obs[38]];
        let (delta, grab) = match self.task {
            Task::DrawerOpen => Self::drawer_open(hand, obj),
            Task::Soccer => (
                move_to(hand, Self::soccer_waypoint(hand, obj, goal), 25.0),
                1.0,
            ),
            Task::SweepInto => Self::sweep_into(hand, obj, goal),
        };
        [
            delta[0] as f32,
            delta[1] as f32,
            delta[2] as f32,
            grab as f32,
        ]
    }

    fn drawer_open(hand: [f64; 3], drawer: [f64; 3]) -> ([f64; 3], f64) {
        let handle = add(drawer, [0.0, 0.0, -0.02]);
        let delta = if dist_xy(hand, handle) > 0.06 {
            move_to(hand, add(handle, [0.0, 0.0, 0.3]), 4.0)
        } else if (hand[2] - handle[2]).abs() > 0.04 {
            move_to(hand, handle, 4.0)
        } else {
            move_to(hand, add(handle, [0.0, -0.06, 0.0]), 50.0)
        };
        (delta, -1.0)
    }

    fn soccer_waypoint(hand: [f64; 3], ball: [f64; 3], goal: [f64; 3]) -> [f64; 3] {
        let ball = add(ball, [0.0, 0.0, 0.03]);
        let desired_z = if dist_xy(hand, ball) < 0.02 {
            0.1
        } else {
            0.03
        };
        let offset = 0.03;
        let mut push = if ball[0] - goal[0] < -0.05 {
            add(ball, [-offset, 0.0, 0.0])
        } else if ball[0] - goal[0] > 0.05 {
            add(ball, [offset, 0.0, 0.0])
        } else {
            add(ball, [0.0, -offset, 0.0])
        };
        push[2] = desired_z;
        if dist(hand, push) > 0.01 {
            push
        } else {
            ball
        }
    }

    fn sweep_into(hand: [f64; 3], cube: [f64; 3], goal: [f64; 3]) -> ([f64; 3], f64) {
        let approach = add(cube, [-0.005, 0.0, 0.01]);
        let to = if dist_xy(hand, approach) > 0.04 {
            add(approach, [0.0, 0.0, 0.3])
        } else if (hand[2] - approach[2]).abs() > 0.04 {
            approach
        } else {
            goal
        };
        let grab = if dist_xy(hand, cube) > 0.04 || (hand[2] - cube[2]).abs() > 0.15 {
            -1.0
        } else {
            0.7
        };
        (move_to(hand, to, 25.0), grab)
    }
}
