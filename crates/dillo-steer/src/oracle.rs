//! The oracle judge, a diagnostic: it looks at the simulator (which no deployed judge can), runs each
//! candidate chunk from the current state, and gives the geometric teacher's verdict on what really
//! happened. Steering with it bounds what any student distilled from that teacher could achieve: if
//! the oracle does not raise success, the labels, not the student, are what to change.
//!
//! The teacher's progress rule reads the episode's outcome in one case (the arm near the object,
//! neither approaching nor pushing it); the oracle cannot know the future and takes it as a failure.
use std::sync::Mutex;

use dillo_model::Prediction;
use dillo_policy::ActionChunk;
use dillo_sim::{Env, MetaWorldEnv, Snapshot, Task};
use dillo_teacher::{GeometricTeacher, Teacher, VerdictRule};

use crate::{Judge, SteerError};

/// Verdicts from the simulated outcome of each candidate (see the module docs).
pub struct OracleJudge {
    env: Mutex<MetaWorldEnv>,
    state: Mutex<Option<Snapshot>>,
    teacher: GeometricTeacher,
    k: usize,
    action_dim: usize,
}

impl OracleJudge {
    /// An oracle for `task` with chunks of `k` actions of `action_dim` values.
    pub fn new(task: Task, k: usize, action_dim: usize) -> Result<Self, SteerError> {
        let env = MetaWorldEnv::new(task).map_err(|e| SteerError::Config(e.to_string()))?;
        Ok(OracleJudge {
            env: Mutex::new(env),
            state: Mutex::new(None),
            teacher: GeometricTeacher::new(VerdictRule::Progress, 0),
            k,
            action_dim,
        })
    }
}

fn sim(e: impl std::fmt::Display) -> SteerError {
    SteerError::Judge(format!("oracle: {e}"))
}

impl Judge for OracleJudge {
    fn observe(&self, env: &dyn Env) -> Result<(), SteerError> {
        *self.state.lock().expect("oracle state") = Some(env.snapshot().map_err(sim)?);
        Ok(())
    }

    fn judge(
        &self,
        task: &str,
        latent: &[f32],
        chunks: &[Vec<f32>],
    ) -> Result<Vec<Prediction>, SteerError> {
        let state = self.state.lock().expect("oracle state");
        let state = state.as_ref().ok_or_else(|| {
            SteerError::Judge("the oracle was not shown the simulator state".into())
        })?;
        let mut env = self.env.lock().expect("oracle env");
        let mut out = Vec::with_capacity(chunks.len());
        for c in chunks {
            env.restore(state).map_err(sim)?;
            let chunk = ActionChunk::new(self.k, self.action_dim, c.clone()).map_err(sim)?;
            let obs_t = env.privileged_state().map_err(sim)?;
            let run = dillo_collect::run_chunk(&mut *env, &chunk, self.k).map_err(sim)?;
            let step = dillo_data::DecisionStep {
                episode_id: 0,
                decision_index: 0,
                env_step: obs_t.step as u32,
                task: task.into(),
                variant_index: 0,
                variant_seed: 0,
                policy_id: String::new(),
                obs_noise: 0.0,
                latent: latent.to_vec(),
                chunk: c.clone(),
                obs_t: Vec::new(),
                obs_tk: run.obs,
                goal: run.goal,
                states: run.states,
                steps_executed: run.executed,
                chunk_reward: run.reward as f32,
                chunk_success: run.success,
                episode_success: false,
                episode_success_step: -1,
                episode_length: 0,
            };
            let v = self.teacher.annotate(&step).map_err(sim)?.verdict;
            out.push(Prediction {
                positive: v.is_positive(),
                p_positive: if v.is_positive() { 1.0 } else { 0.0 },
                description: None,
            });
        }
        env.restore(state).map_err(sim)?;
        Ok(out)
    }
}
