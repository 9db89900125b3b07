//! Observations as text: the appendix prompt's `Gripper: [x, y, z, openness] Object: [x, y, z]`,
//! read from a decision step's privileged chunk states (hand position, gripper opening in `[0, 1]`,
//! object position), three decimals.
use dillo_data::{ChunkStates, DecisionStep};
use serde::{Deserialize, Serialize};

/// One observation in the prompt's form.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObservationText {
    /// End-effector (hand) position, m.
    pub hand: [f64; 3],
    /// Gripper opening in `[0, 1]` (0 = closed).
    pub gripper: f64,
    /// Object position, m.
    pub object: [f64; 3],
}

impl ObservationText {
    /// `Gripper: [x, y, z, o] Object: [x, y, z]`.
    pub fn line(&self) -> String {
        let h = self.hand;
        format!(
            "Gripper: {} Object: {}",
            fmt_vec(&[h[0], h[1], h[2], self.gripper]),
            fmt_vec(&self.object)
        )
    }
}

/// `[a, b, c]` with three decimals.
pub fn fmt_vec(v: &[f64]) -> String {
    let parts: Vec<String> = v.iter().map(|x| format!("{x:.3}")).collect();
    format!("[{}]", parts.join(", "))
}

/// The observation at instant `i` of the chunk (0 = `o_t`); `i` is clamped to the last executed step.
pub fn render_observation(step: &DecisionStep, i: usize) -> ObservationText {
    let s = &step.states;
    let i = i.min(last_instant(step));
    ObservationText {
        hand: ChunkStates::at3(&s.hand, i),
        gripper: s.gripper[i],
        object: ChunkStates::at3(&s.object_pos, i),
    }
}

/// The instant of `o_{t+k}`: the last step that ran (fewer than k when the episode ended inside).
pub fn last_instant(step: &DecisionStep) -> usize {
    (step.steps_executed as usize).min(step.states.len().saturating_sub(1))
}
