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
use dillo_teacher::counterfactual::evaluate_candidates;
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

/// The rollout oracle, the ceiling of best-of-N steering: it looks at the simulator, and for each
/// candidate restores the state, executes the chunk and lets the base policy finish `finishes`
/// times (the counterfactual teacher's [`evaluate_candidates`]); p is the success fraction q. Steer
/// with it under the `argmax` selection.
pub struct RolloutOracle<'a> {
    env: Mutex<Box<dyn Env + Send + 'a>>,
    state: Mutex<Option<Snapshot>>,
    policy: &'a dyn dillo_policy::Policy,
    finishes: usize,
    horizon: usize,
    seed: u64,
}

impl<'a> RolloutOracle<'a> {
    /// An oracle that simulates in `env` (its own copy of the task), finishing with `policy`.
    pub fn new(
        env: Box<dyn Env + Send + 'a>,
        policy: &'a dyn dillo_policy::Policy,
        finishes: usize,
        horizon: usize,
        seed: u64,
    ) -> Result<Self, SteerError> {
        if finishes == 0 || horizon == 0 {
            return Err(SteerError::Config(
                "the rollout oracle needs at least 1 finish and a horizon of at least 1 step"
                    .into(),
            ));
        }
        Ok(RolloutOracle {
            env: Mutex::new(env),
            state: Mutex::new(None),
            policy,
            finishes,
            horizon,
            seed,
        })
    }
}

impl Judge for RolloutOracle<'_> {
    fn observe(&self, env: &dyn Env) -> Result<(), SteerError> {
        *self.state.lock().expect("oracle state") = Some(env.snapshot().map_err(sim)?);
        Ok(())
    }

    fn judge(
        &self,
        task: &str,
        _latent: &[f32],
        chunks: &[Vec<f32>],
    ) -> Result<Vec<Prediction>, SteerError> {
        let state = self.state.lock().expect("oracle state");
        let state = state.as_ref().ok_or_else(|| {
            SteerError::Judge("the rollout oracle was not shown the simulator state".into())
        })?;
        // The finishes' streams follow from the candidates themselves (which follow from the
        // decision's stream), so a rerun of the same evaluation simulates the same finishes.
        let key = chunks
            .iter()
            .flatten()
            .fold(0xCBF2_9CE4_8422_2325u64, |h, v| {
                (h ^ v.to_bits() as u64).wrapping_mul(0x0100_0000_01B3)
            });
        let mut rng = dillo_policy::decision_rng(self.seed, u64::MAX, key);
        let seed = rand::RngCore::next_u64(&mut rng);
        let mut env = self.env.lock().expect("oracle env");
        let outcomes = evaluate_candidates(
            &mut **env,
            state,
            self.policy,
            task,
            chunks,
            self.finishes,
            self.horizon,
            seed,
        )
        .map_err(sim)?;
        Ok(outcomes
            .into_iter()
            .map(|o| Prediction {
                positive: o.q() >= 0.5,
                p_positive: o.q(),
                description: None,
            })
            .collect())
    }
}

/// The value-model judge: it looks at the simulator, and for each candidate restores the state,
/// executes the chunk, and scores the state it leads to with V (a critic over
/// [`dillo_teacher::value::state_features`], fitted on the base policy's Monte-Carlo outcomes);
/// a chunk that reaches success scores 1. Within one state this orders the candidates as
/// `gamma^k V(s_{t+k}) - V(s_t)` does, at the cost of k steps per candidate instead of the
/// rollout oracle's k plus M finishes. Steer with it under the `argmax` selection.
pub struct ValueOracle<'a> {
    env: Mutex<Box<dyn Env + Send + 'a>>,
    state: Mutex<Option<Snapshot>>,
    value: &'a dillo_model::critic::MlpCritic,
    action_dim: usize,
}

impl<'a> ValueOracle<'a> {
    /// A judge that simulates in `env` (its own copy of the task) and scores with `value`.
    pub fn new(
        env: Box<dyn Env + Send + 'a>,
        value: &'a dillo_model::critic::MlpCritic,
        action_dim: usize,
    ) -> Result<Self, SteerError> {
        let (features, _) = value.dims();
        if features != dillo_teacher::value::STATE_FEATURES || action_dim == 0 {
            return Err(SteerError::Config(format!(
                "the value model takes {features} features, not the {} of a privileged state \
                 (fit it with `dillo counterfactual fit-value`)",
                dillo_teacher::value::STATE_FEATURES
            )));
        }
        Ok(ValueOracle {
            env: Mutex::new(env),
            state: Mutex::new(None),
            value,
            action_dim,
        })
    }
}

impl Judge for ValueOracle<'_> {
    fn observe(&self, env: &dyn Env) -> Result<(), SteerError> {
        *self.state.lock().expect("value oracle state") = Some(env.snapshot().map_err(sim)?);
        Ok(())
    }

    fn judge(
        &self,
        _task: &str,
        _latent: &[f32],
        chunks: &[Vec<f32>],
    ) -> Result<Vec<Prediction>, SteerError> {
        let state = self.state.lock().expect("value oracle state");
        let state = state.as_ref().ok_or_else(|| {
            SteerError::Judge("the value oracle was not shown the simulator state".into())
        })?;
        let mut env = self.env.lock().expect("value oracle env");
        let (p, _) = value_after_chunks(&mut **env, state, self.value, self.action_dim, chunks)?;
        Ok(p.into_iter()
            .map(|p| Prediction {
                positive: p >= 0.5,
                p_positive: p,
                description: None,
            })
            .collect())
    }
}

/// For each of `chunks`: restore `start` in `env`, execute the chunk, and score the state it
/// leads to with the value model (1 when the chunk itself reaches success). Returns the scores
/// and the environment steps taken; `env` is left at `start`. The value oracle's judgement, and
/// the value-model teacher's labels (`dillo_pipeline::value`).
pub fn value_after_chunks(
    env: &mut dyn Env,
    start: &Snapshot,
    value: &dillo_model::critic::MlpCritic,
    action_dim: usize,
    chunks: &[Vec<f32>],
) -> Result<(Vec<f64>, u64), SteerError> {
    let max_steps = env.spec().max_episode_steps;
    let (_, chunk_dim) = value.dims();
    let mut scores = Vec::with_capacity(chunks.len());
    let mut steps = 0u64;
    for chunk in chunks {
        env.restore(start).map_err(sim)?;
        let end = dillo_sim::step_chunk(env, chunk, action_dim, usize::MAX).map_err(sim)?;
        steps += end.steps as u64;
        scores.push(if end.success {
            1.0
        } else {
            let s = env.privileged_state().map_err(sim)?;
            let f = dillo_teacher::value::state_features(&s, max_steps);
            value
                .p_positive(&f, &[vec![0.0; chunk_dim]])
                .map_err(|e| SteerError::Judge(e.to_string()))?[0]
        });
    }
    env.restore(start).map_err(sim)?;
    Ok((scores, steps))
}
