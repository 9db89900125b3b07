//! The value-model variant of the counterfactual teacher: instead of finishing every candidate
//! M times with the base policy, fit V(privileged state) = the base policy's chance of success
//! from a state, on the Monte-Carlo outcomes of its own episodes, and judge a candidate by the
//! value of the state it leads to (`gamma^k V(s_{t+k}) - V(s_t)`; within one state, the order of
//! V(s_{t+k})). Executing a candidate costs its k steps, not k plus M finishes.
//!
//! This module makes the training samples (one per decision of the base policy's episodes: the
//! state's features, whether and when the episode then succeeded) and the features themselves;
//! the model is an MLP (`dillo_model::critic::MlpCritic` over the features), and the steering
//! judge that uses it is `dillo_steer::oracle::ValueOracle`.
use dillo_policy::{decision_rng, Policy};
use dillo_sim::{step_chunk, Env, PrivilegedState, Reset, TaskVariant};
use serde::{Deserialize, Serialize};

use crate::TeacherError;

/// Number of values [`state_features`] returns.
pub const STATE_FEATURES: usize = 33;

/// The privileged state as model inputs: the hand, tool-centre point, gripper opening, object
/// position and orientation, goal, finger pads, contact flags, object-to-target distance, the
/// object relative to the tool and the goal relative to the object, and the fraction of the
/// episode's steps used (success must come before the step limit).
pub fn state_features(s: &PrivilegedState, max_steps: usize) -> Vec<f32> {
    let mut f = Vec::with_capacity(STATE_FEATURES);
    f.extend(s.hand);
    f.extend(s.tcp);
    f.push(s.gripper_opening);
    f.extend(s.object_pos);
    f.extend(s.object_quat);
    f.extend(s.goal);
    let contact = s.contact_or_neutral();
    f.extend(contact.left_pad);
    f.extend(contact.right_pad);
    f.push(contact.touching as u8 as f64);
    f.push(contact.near_object as u8 as f64);
    f.push(s.obj_to_target);
    f.extend((0..3).map(|i| s.object_pos[i] - s.tcp[i]));
    f.extend((0..3).map(|i| s.goal[i] - s.object_pos[i]));
    f.push(s.step as f64 / max_steps.max(1) as f64);
    f.into_iter().map(|v| v as f32).collect()
}

/// One decision state of a base-policy episode and what followed it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValueSample {
    pub episode: u64,
    pub decision: u32,
    /// [`state_features`] at the decision.
    pub features: Vec<f32>,
    /// The episode succeeded afterwards.
    pub success: bool,
    /// Environment steps from this decision to the success.
    pub steps_to_success: Option<usize>,
}

/// Roll the base policy through episode `episode` on `variant` (decision `j` draws from
/// `decision_rng(seed, episode, j)`, as steering evaluations do) and return one sample per decision.
pub fn value_samples(
    env: &mut dyn Env,
    policy: &dyn Policy,
    task: &str,
    variant: &TaskVariant,
    episode: u64,
    seed: u64,
) -> Result<Vec<ValueSample>, TeacherError> {
    let sim = |e: dillo_sim::SimError| TeacherError::Config(format!("simulator: {e}"));
    let pol = |e: dillo_policy::PolicyError| TeacherError::Config(format!("policy: {e}"));
    let mut obs = env.reset(&Reset::variant(variant)).map_err(sim)?;
    let max_steps = env.spec().max_episode_steps;
    let mut at: Vec<(u32, usize, Vec<f32>)> = Vec::new();
    let (mut steps, mut success, mut decision) = (0usize, false, 0u32);
    while steps < max_steps {
        at.push((
            decision,
            steps,
            state_features(&env.privileged_state().map_err(sim)?, max_steps),
        ));
        let mut rng = decision_rng(seed, episode, decision as u64);
        let z = policy.encode(task, &obs).map_err(pol)?;
        let chunk = policy
            .propose(&z, task, &obs, 1, &mut rng)
            .map_err(pol)?
            .swap_remove(0);
        let end =
            step_chunk(env, chunk.as_slice(), policy.action_dim(), usize::MAX).map_err(sim)?;
        steps += end.steps;
        decision += 1;
        if end.success {
            success = true;
            break;
        }
        if end.ended {
            break;
        }
        obs = end.obs;
    }
    Ok(at
        .into_iter()
        .map(|(decision, t, features)| ValueSample {
            episode,
            decision,
            features,
            success,
            steps_to_success: success.then_some(steps - t),
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn features_have_their_documented_length_and_relative_parts() {
        let s = PrivilegedState {
            step: 250,
            hand: [0.1, 0.2, 0.3],
            tcp: [0.1, 0.2, 0.25],
            gripper_opening: 0.5,
            object_pos: [0.2, 0.4, 0.25],
            object_quat: [1.0, 0.0, 0.0, 0.0],
            goal: [0.2, 0.6, 0.25],
            obj_to_target: 0.2,
            success: false,
            contact: Some(dillo_sim::Contact {
                left_pad: [0.09, 0.2, 0.25],
                right_pad: [0.11, 0.2, 0.25],
                touching: true,
                near_object: false,
            }),
        };
        let f = state_features(&s, 500);
        assert_eq!(f.len(), STATE_FEATURES);
        assert_eq!(f[23], 1.0, "touching: {f:?}");
        // Without contacts (LIBERO), the pads sit at the tool-centre point and nothing touches.
        let bare = state_features(&PrivilegedState { contact: None, ..s }, 500);
        assert_eq!(bare.len(), STATE_FEATURES);
        assert_eq!(&bare[17..20], &bare[3..6]);
        assert_eq!(bare[23], 0.0);
        assert!(
            (f[26] - 0.1).abs() < 1e-6 && (f[27] - 0.2).abs() < 1e-6,
            "{f:?}"
        );
        assert!(f[29].abs() < 1e-6 && (f[30] - 0.2).abs() < 1e-6, "{f:?}");
        assert_eq!(f[32], 0.5);
    }
}
