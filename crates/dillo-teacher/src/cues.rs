//! Outcome cues: the quantities of the privileged state after a chunk that a description could
//! state (how far the fingers are from the object, how high above it, how open the gripper is,
//! how far the object is from its target), measured so that one can ask which of them tell the
//! candidates of one state apart by their counterfactual q, and at what resolution words would
//! have to state them.
//!
//! Within one state every candidate starts from the same place, so an absolute position after the
//! chunk ranks the candidates exactly as the displacement of the chunk does.
use dillo_sim::PrivilegedState;
use serde::{Deserialize, Serialize};

/// One cue: its name, what it measures, and the step a description in words could resolve.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Cue {
    /// Short name (`tcp_to_object`).
    pub name: &'static str,
    /// What it measures, in words.
    pub meaning: &'static str,
    /// The resolution of a phrase that states it ("2 cm", "half open"): values are rounded to
    /// multiples of this before the coarse ranking.
    pub resolution: f64,
}

/// The cues [`outcome_cues`] returns, in order.
pub const CUES: [Cue; 13] = [
    Cue {
        name: "gripper_command",
        meaning: "mean gripper command of the chunk (MetaWorld: +1 closes, -1 opens)",
        resolution: 0.25,
    },
    Cue {
        name: "tcp_to_object",
        meaning: "distance from the fingers to the object (m)",
        resolution: 0.01,
    },
    Cue {
        name: "tcp_to_object_xy",
        meaning: "horizontal distance from the fingers to the object (m)",
        resolution: 0.01,
    },
    Cue {
        name: "tcp_above_object",
        meaning: "height of the fingers above the object (m)",
        resolution: 0.01,
    },
    Cue {
        name: "gripper_opening",
        meaning: "gripper opening (0 closed, 1 open)",
        resolution: 0.1,
    },
    Cue {
        name: "object_to_target",
        meaning: "distance from the object to its target (m)",
        resolution: 0.01,
    },
    Cue {
        name: "touching",
        meaning: "both finger pads press on the object (0 or 1)",
        resolution: 1.0,
    },
    Cue {
        name: "object_x",
        meaning: "object position, x (right) (m)",
        resolution: 0.01,
    },
    Cue {
        name: "object_y",
        meaning: "object position, y (forward) (m)",
        resolution: 0.01,
    },
    Cue {
        name: "object_z",
        meaning: "object position, z (up) (m)",
        resolution: 0.01,
    },
    Cue {
        name: "tcp_x",
        meaning: "finger position, x (right) (m)",
        resolution: 0.01,
    },
    Cue {
        name: "tcp_y",
        meaning: "finger position, y (forward) (m)",
        resolution: 0.01,
    },
    Cue {
        name: "tcp_z",
        meaning: "finger position, z (up) (m)",
        resolution: 0.01,
    },
];

/// The [`CUES`] of the chunk `chunk` (`k x action_dim`, the gripper command last in each action)
/// and the privileged state `s` it led to, in their order.
pub fn outcome_cues(chunk: &[f32], action_dim: usize, s: &PrivilegedState) -> Vec<f64> {
    let d = |a: [f64; 3], b: [f64; 3], axes: usize| {
        (0..axes).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt()
    };
    let touching = s.contact.is_some_and(|c| c.touching);
    let steps = chunk.len() / action_dim.max(1);
    let gripper_command = chunk
        .chunks(action_dim.max(1))
        .map(|a| a[a.len() - 1] as f64)
        .sum::<f64>()
        / steps.max(1) as f64;
    vec![
        gripper_command,
        d(s.tcp, s.object_pos, 3),
        d(s.tcp, s.object_pos, 2),
        s.tcp[2] - s.object_pos[2],
        s.gripper_opening,
        s.obj_to_target,
        touching as u8 as f64,
        s.object_pos[0],
        s.object_pos[1],
        s.object_pos[2],
        s.tcp[0],
        s.tcp[1],
        s.tcp[2],
    ]
}

/// `v` rounded to a multiple of `resolution` (what a phrase at that resolution can tell apart).
pub fn at_resolution(v: f64, resolution: f64) -> f64 {
    if resolution > 0.0 {
        (v / resolution).round() * resolution
    } else {
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state() -> PrivilegedState {
        PrivilegedState {
            step: 10,
            hand: [0.0, 0.6, 0.2],
            tcp: [0.0, 0.6, 0.15],
            gripper_opening: 0.8,
            object_pos: [0.03, 0.64, 0.15],
            object_quat: [1.0, 0.0, 0.0, 0.0],
            goal: [0.0, 0.8, 0.15],
            obj_to_target: 0.16,
            success: false,
            contact: None,
        }
    }

    #[test]
    fn cues_follow_their_table_and_measure_what_they_say() {
        let c = outcome_cues(&[0.1, 0.0, 0.0, 1.0, 0.2, 0.0, 0.0, 0.5], 4, &state());
        assert_eq!(c.len(), CUES.len());
        let at = |name: &str| c[CUES.iter().position(|q| q.name == name).unwrap()];
        assert!((at("tcp_to_object") - 0.05).abs() < 1e-12);
        assert!((at("tcp_to_object_xy") - 0.05).abs() < 1e-12);
        assert_eq!(at("tcp_above_object"), 0.0);
        assert_eq!(at("gripper_opening"), 0.8);
        assert_eq!(at("object_to_target"), 0.16);
        // LIBERO reports no contacts: never touching.
        assert_eq!(at("touching"), 0.0);
        assert_eq!(at("tcp_z"), 0.15);
        assert_eq!(at("gripper_command"), 0.75);
    }

    #[test]
    fn rounding_keeps_only_what_a_phrase_resolves() {
        assert!((at_resolution(0.0249, 0.01) - 0.02).abs() < 1e-12);
        assert!((at_resolution(0.0251, 0.01) - 0.03).abs() < 1e-12);
        assert_eq!(at_resolution(0.7, 0.0), 0.7);
        // Candidates 3 mm apart usually share one centimetre.
        assert_eq!(at_resolution(0.021, 0.01), at_resolution(0.024, 0.01));
    }
}
