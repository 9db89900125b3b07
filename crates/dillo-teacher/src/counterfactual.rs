//! The counterfactual teacher: which of the N candidates at one state leads to success from here.
//!
//! For each candidate chunk it restores the simulator to the decision state, executes the chunk,
//! then lets the *base policy* finish the episode `finishes` times (capped at `horizon` further
//! steps). The success fraction is q(s, a_j), a Monte-Carlo estimate of Q^pi(s, a_j) on the sparse
//! success reward. Candidates of one state share the finishes' random streams (common random
//! numbers), so the differences between their q are not drowned by the finishes' own noise.
//!
//! The raw counts are kept ([`CandidateOutcome`]), so a verdict rule ([`VerdictRule`]) can change
//! without simulating again.
use dillo_policy::{decision_rng, ActionChunk, Policy};
use dillo_sim::{step_chunk, Env, Reset, Snapshot, Start};
use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::TeacherError;

/// Settings of the counterfactual teacher.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CounterfactualConfig {
    /// Candidates per labelled state (steering's N). Default 5.
    pub n: usize,
    /// Base-policy finishes per candidate (M). Default 2.
    pub finishes: usize,
    /// Environment steps a finish may take after the candidate chunk. Default 300: a drawer-open
    /// success of the 50 % policy takes well under that from anywhere on its path, and the cap
    /// bounds the cost of the failures, which otherwise run to the episode's end.
    pub horizon: usize,
    /// Label one decision in `stride` (the others are executed, not labelled). Default 2.
    pub stride: usize,
    /// Label only decisions taken before this environment step (the base episode still runs to
    /// its end). Where a task is decided early, as sweep-into is in its first few chunks, the
    /// later states of a failing episode are stuck (no candidate succeeds from them) and cost the
    /// most finish steps. Default `None`: every decision.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub label_until_step: Option<usize>,
    /// Seed of every random stream (the base episode, the candidates, the finishes). Default 0.
    pub seed: u64,
    /// The verdict rule over a group of q values.
    pub rule: VerdictRule,
}

impl Default for CounterfactualConfig {
    fn default() -> Self {
        Self {
            n: 5,
            finishes: 2,
            horizon: 300,
            stride: 2,
            label_until_step: None,
            seed: 0,
            rule: VerdictRule::default(),
        }
    }
}

impl CounterfactualConfig {
    /// Check every field (a clear error naming the bad one).
    pub fn validate(&self) -> Result<(), TeacherError> {
        let bad = |m: String| Err(TeacherError::Config(m));
        if self.label_until_step == Some(0) {
            return bad("label_until_step must be at least 1 (or unset: every decision)".into());
        }
        if self.n == 0 || self.finishes == 0 || self.horizon == 0 || self.stride == 0 {
            return bad(format!(
                "n ({}), finishes ({}), horizon ({}) and stride ({}) must each be at least 1",
                self.n, self.finishes, self.horizon, self.stride
            ));
        }
        self.rule.validate()
    }
}

/// Positive when a candidate's q beats its group's mean by `margin`, or reaches `high` while not
/// below the mean.
///
/// Why relative: at most states all N candidates succeed about equally often, and a label that
/// tracks the absolute q says more about the state than about the candidate (the trap of the
/// episode-outcome rule). The `high` clause keeps the candidates of a state from which everything
/// succeeds Positive, so a verdict-driven steerer does not refuse a good state's every proposal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VerdictRule {
    /// Advantage over the group mean that makes a candidate Positive. Default 0.1.
    pub margin: f64,
    /// q at which a candidate not below its group's mean is Positive. Default 0.9.
    pub high: f64,
}

impl Default for VerdictRule {
    fn default() -> Self {
        Self {
            margin: 0.1,
            high: 0.9,
        }
    }
}

impl VerdictRule {
    /// Check that both values are finite and in range.
    pub fn validate(&self) -> Result<(), TeacherError> {
        if !(self.margin.is_finite() && (0.0..=1.0).contains(&self.margin)) {
            return Err(TeacherError::Config(format!(
                "verdict margin {} must lie in [0, 1]",
                self.margin
            )));
        }
        if !(self.high.is_finite() && (0.0..=1.0).contains(&self.high)) {
            return Err(TeacherError::Config(format!(
                "verdict high {} must lie in [0, 1]",
                self.high
            )));
        }
        Ok(())
    }

    /// The verdicts of one group of q values (true = Positive).
    pub fn verdicts(&self, q: &[f64]) -> Vec<bool> {
        if q.is_empty() {
            return Vec::new();
        }
        let mean = q.iter().sum::<f64>() / q.len() as f64;
        q.iter()
            .map(|&x| x - mean >= self.margin - 1e-12 || (x >= self.high && x >= mean - 1e-12))
            .collect()
    }
}

/// What the finishes of one candidate did.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CandidateOutcome {
    /// Finishes that reached success (the chunk itself may reach it).
    pub successes: u32,
    /// Finishes run.
    pub finishes: u32,
    /// Mean environment steps from the decision to success, over the successful finishes.
    pub mean_steps_to_success: Option<f64>,
    /// Environment steps simulated for this candidate (chunk + finishes).
    pub env_steps: u64,
}

impl CandidateOutcome {
    /// q = successes / finishes.
    pub fn q(&self) -> f64 {
        self.successes as f64 / self.finishes.max(1) as f64
    }
}

fn sim(e: impl std::fmt::Display) -> TeacherError {
    TeacherError::Config(format!("simulator: {e}"))
}

fn policy_err(e: impl std::fmt::Display) -> TeacherError {
    TeacherError::Config(format!("policy: {e}"))
}

/// Execute `chunk` from the environment's current state, then let `policy` finish; `Some(steps)`
/// at success (steps counted from the decision), `None` when the horizon, the episode's step limit
/// or its end comes first. `finish_seed` seeds the finish's decisions.
fn finish_once(
    env: &mut dyn Env,
    policy: &dyn Policy,
    task: &str,
    chunk: &[f32],
    horizon: usize,
    finish_seed: u64,
    steps: &mut u64,
) -> Result<Option<usize>, TeacherError> {
    let dim = policy.action_dim();
    let k = chunk.len() / dim.max(1);
    let limit = k + horizon;
    let mut t = 0usize;
    let mut next: Vec<f32> = chunk.to_vec();
    let mut decision = 0u64;
    loop {
        let end = step_chunk(env, &next, dim, limit - t).map_err(sim)?;
        t += end.steps;
        *steps += end.steps as u64;
        if end.success {
            return Ok(Some(t));
        }
        if end.ended || t >= limit {
            return Ok(None);
        }
        let obs = end.obs;
        let mut rng = decision_rng(finish_seed, 0, decision);
        decision += 1;
        let z = policy.encode(task, &obs).map_err(policy_err)?;
        next = policy
            .propose(&z, task, &obs, 1, &mut rng)
            .map_err(policy_err)?
            .swap_remove(0)
            .into_vec();
    }
}

/// q of every candidate at the state `start`: for each, restore, execute, finish `finishes` times.
/// Finish m of every candidate uses the stream `(seed, m)`. The environment is left at `start`.
#[allow(clippy::too_many_arguments)]
pub fn evaluate_candidates(
    env: &mut dyn Env,
    start: &Snapshot,
    policy: &dyn Policy,
    task: &str,
    chunks: &[Vec<f32>],
    finishes: usize,
    horizon: usize,
    seed: u64,
) -> Result<Vec<CandidateOutcome>, TeacherError> {
    let want = policy.k() * policy.action_dim();
    let mut out = Vec::with_capacity(chunks.len());
    for (j, chunk) in chunks.iter().enumerate() {
        if chunk.len() != want {
            return Err(TeacherError::Config(format!(
                "candidate {j} has {} values, the policy's chunks have {want}",
                chunk.len()
            )));
        }
        let (mut successes, mut to_success, mut env_steps) = (0u32, 0usize, 0u64);
        for m in 0..finishes {
            env.restore(start).map_err(sim)?;
            let finish_seed = seed ^ (m as u64).wrapping_mul(0xA24B_AED4_963E_E407);
            if let Some(t) = finish_once(
                env,
                policy,
                task,
                chunk,
                horizon,
                finish_seed,
                &mut env_steps,
            )? {
                successes += 1;
                to_success += t;
            }
        }
        out.push(CandidateOutcome {
            successes,
            finishes: finishes as u32,
            mean_steps_to_success: (successes > 0).then(|| to_success as f64 / successes as f64),
            env_steps,
        });
    }
    env.restore(start).map_err(sim)?;
    Ok(out)
}

/// One labelled state: the N candidates the steerer would have seen, with their outcomes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelledGroup {
    /// Episode index within the labelling run.
    pub episode: u64,
    /// Decision index within the episode.
    pub decision: u32,
    /// Environment step at the decision.
    pub env_step: u32,
    /// The start's number: the task variant's index, or the stored initial state's.
    pub variant_index: u32,
    /// z_t of the decision.
    pub latent: Vec<f32>,
    /// The N candidate chunks (flattened `k x action_dim`); candidate 0 is the one the base policy
    /// executed.
    pub chunks: Vec<Vec<f32>>,
    /// Their outcomes, in order.
    pub outcomes: Vec<CandidateOutcome>,
}

/// One base-policy episode with its labelled states.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelledEpisode {
    pub groups: Vec<LabelledGroup>,
    /// Whether the base episode itself succeeded.
    pub success: bool,
    /// Environment steps of the base episode.
    pub steps: usize,
    /// Environment steps simulated by the finishes.
    pub finish_steps: u64,
}

/// Roll the base policy through episode `episode` from `from` (a MetaWorld variant, or a stored
/// initial state of a bridged environment such as LIBERO) and label one decision in
/// `cfg.stride`. Decision `j` draws its N candidates from `decision_rng(cfg.seed, episode, j)`
/// exactly as a steering evaluation with the same seed does, and the base policy executes
/// candidate 0, so the labelled states are the base policy's own.
pub fn label_episode(
    env: &mut dyn Env,
    policy: &dyn Policy,
    task: &str,
    from: &Start,
    episode: u64,
    cfg: &CounterfactualConfig,
) -> Result<LabelledEpisode, TeacherError> {
    cfg.validate()?;
    let mut obs = env.reset(&Reset::start(from)).map_err(sim)?;
    let max_steps = env.spec().max_episode_steps;
    let mut out = LabelledEpisode {
        groups: Vec::new(),
        success: false,
        steps: 0,
        finish_steps: 0,
    };
    let mut decision = 0u32;
    while out.steps < max_steps {
        let mut rng = decision_rng(cfg.seed, episode, decision as u64);
        let z = policy.encode(task, &obs).map_err(policy_err)?;
        let chunks: Vec<Vec<f32>> = policy
            .propose(&z, task, &obs, cfg.n, &mut rng)
            .map_err(policy_err)?
            .into_iter()
            .map(ActionChunk::into_vec)
            .collect();
        let in_window = cfg.label_until_step.is_none_or(|until| out.steps < until);
        if in_window && decision as usize % cfg.stride == 0 {
            let start = env.snapshot().map_err(sim)?;
            let finish_seed = rng.next_u64();
            let outcomes = evaluate_candidates(
                env,
                &start,
                policy,
                task,
                &chunks,
                cfg.finishes,
                cfg.horizon,
                finish_seed,
            )?;
            out.finish_steps += outcomes.iter().map(|o| o.env_steps).sum::<u64>();
            out.groups.push(LabelledGroup {
                episode,
                decision,
                env_step: out.steps as u32,
                variant_index: from.index() as u32,
                latent: z.as_slice().to_vec(),
                chunks: chunks.clone(),
                outcomes,
            });
        }
        decision += 1;
        let end = step_chunk(env, &chunks[0], policy.action_dim(), usize::MAX).map_err(sim)?;
        out.steps += end.steps;
        out.success = end.success;
        if end.success || end.ended {
            break;
        }
        obs = end.obs;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn verdicts_are_relative_to_the_group() {
        let r = VerdictRule::default();
        // all equal and low: nobody stands out
        assert_eq!(r.verdicts(&[0.5, 0.5, 0.5]), vec![false; 3]);
        // all equal and high: all Positive
        assert_eq!(r.verdicts(&[1.0, 1.0]), vec![true, true]);
        // one better than the rest by more than the margin
        assert_eq!(r.verdicts(&[0.0, 0.5, 0.0]), vec![false, true, false]);
        assert!(r.verdicts(&[]).is_empty());
    }

    #[test]
    fn bad_settings_are_refused() {
        let mut c = CounterfactualConfig::default();
        assert!(c.validate().is_ok());
        c.finishes = 0;
        assert!(c.validate().is_err());
        let mut c = CounterfactualConfig::default();
        c.rule.margin = f64::NAN;
        assert!(c.validate().is_err());
    }

    #[test]
    fn q_is_the_success_fraction() {
        let o = CandidateOutcome {
            successes: 1,
            finishes: 4,
            mean_steps_to_success: Some(10.0),
            env_steps: 40,
        };
        assert_eq!(o.q(), 0.25);
    }
}
