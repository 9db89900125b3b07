//! # dillo-steer
//!
//! The describe-then-act loop: per decision, encode the observation once, draw N candidate chunks,
//! judge all N in one batched call, execute by a selection rule, resample up to R rounds, and fall
//! back when no candidate is accepted or the deadline would be missed. The loop never stalls: it
//! always returns a chunk to execute. After the decision, the executed candidate (or every candidate)
//! can be described in words ([`Describe`]), timed apart from the verdicts.
pub mod bench;
pub mod eval;
pub mod oracle;
pub mod records;

use std::time::{Duration, Instant};

use dillo_model::student::EvalOptions;
/// What a judge says about one candidate (re-exported: it is the [`Judge`] trait's answer).
pub use dillo_model::Prediction;
use dillo_model::{DescribeGroup, EvalGroup, Student};
use dillo_policy::{ActionChunk, Policy, PolicyError};
use rand::RngCore;
use serde::{Deserialize, Serialize};

/// Errors of the steering loop (the policy or the judge failed outright).
#[derive(Debug, thiserror::Error)]
pub enum SteerError {
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error("judge: {0}")]
    Judge(String),
    #[error("{0}")]
    Config(String),
    #[error("{path}: {source}")]
    Io {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: line {line}: {message}")]
    Record {
        path: std::path::PathBuf,
        line: usize,
        message: String,
    },
}

impl SteerError {
    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        SteerError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// Anything that gives verdicts for N candidates in one call: the DILLO student, the MLP critic, a test
/// double. A judge may also describe candidates in words (the student does, the MLP critic does not).
pub trait Judge {
    /// One prediction per chunk (flattened `k x action_dim`), in order.
    fn judge(
        &self,
        task: &str,
        latent: &[f32],
        chunks: &[Vec<f32>],
    ) -> Result<Vec<Prediction>, SteerError>;

    /// Shown the simulator before each decision of a closed-loop evaluation. Deployed judges ignore it
    /// (the default); the diagnostic [`oracle::OracleJudge`] reads the state from it.
    fn observe(&self, _env: &dyn dillo_sim::Env) -> Result<(), SteerError> {
        Ok(())
    }

    /// Whether [`Judge::describe`] gives descriptions. Default false.
    fn describes(&self) -> bool {
        false
    }

    /// Descriptions of `chunks` (one batched call), whose verdicts are `positive`; `Ok(None)` when this
    /// judge has no descriptions (the default).
    fn describe(
        &self,
        _task: &str,
        _latent: &[f32],
        _chunks: &[Vec<f32>],
        _positive: &[bool],
    ) -> Result<Option<Vec<String>>, SteerError> {
        Ok(None)
    }

    /// Verdicts for several decisions at once (each group: a latent and its chunks), as a server
    /// batches requests from several clients. The default calls [`Judge::judge`] per group; judges that
    /// can share one batched pass override it.
    fn judge_many(
        &self,
        task: &str,
        groups: &[EvalGroup<'_>],
    ) -> Result<Vec<Vec<Prediction>>, SteerError> {
        groups.iter().map(|(z, c)| self.judge(task, z, c)).collect()
    }

    /// Descriptions for several decisions at once (each group: latent, chunks, their verdicts);
    /// `Ok(None)` when this judge has no descriptions. The default calls [`Judge::describe`] per group.
    fn describe_many(
        &self,
        task: &str,
        groups: &[DescribeGroup<'_>],
    ) -> Result<Option<Vec<Vec<String>>>, SteerError> {
        let mut out = Vec::with_capacity(groups.len());
        for (z, c, p) in groups {
            match self.describe(task, z, c, p)? {
                Some(texts) => out.push(texts),
                None => return Ok(None),
            }
        }
        Ok(Some(out))
    }
}

impl Judge for dillo_model::critic::MlpCritic {
    fn judge(
        &self,
        _task: &str,
        latent: &[f32],
        chunks: &[Vec<f32>],
    ) -> Result<Vec<Prediction>, SteerError> {
        let p = self
            .p_positive(latent, chunks)
            .map_err(|e| SteerError::Judge(e.to_string()))?;
        Ok(p.into_iter()
            .map(|p| Prediction {
                positive: p >= 0.5,
                p_positive: p,
                description: None,
            })
            .collect())
    }
}

impl Judge for Student {
    fn judge(
        &self,
        task: &str,
        latent: &[f32],
        chunks: &[Vec<f32>],
    ) -> Result<Vec<Prediction>, SteerError> {
        self.evaluate(task, latent, chunks, &EvalOptions::default())
            .map_err(|e| SteerError::Judge(e.to_string()))
    }

    fn describes(&self) -> bool {
        true
    }

    fn describe(
        &self,
        task: &str,
        latent: &[f32],
        chunks: &[Vec<f32>],
        positive: &[bool],
    ) -> Result<Option<Vec<String>>, SteerError> {
        self.describe_candidates(task, latent, chunks, positive, &EvalOptions::default())
            .map(Some)
            .map_err(|e| SteerError::Judge(e.to_string()))
    }

    fn judge_many(
        &self,
        task: &str,
        groups: &[EvalGroup<'_>],
    ) -> Result<Vec<Vec<Prediction>>, SteerError> {
        self.evaluate_many(task, groups, &EvalOptions::default())
            .map_err(|e| SteerError::Judge(e.to_string()))
    }

    fn describe_many(
        &self,
        task: &str,
        groups: &[DescribeGroup<'_>],
    ) -> Result<Option<Vec<Vec<String>>>, SteerError> {
        Student::describe_many(self, task, groups, &EvalOptions::default())
            .map(Some)
            .map_err(|e| SteerError::Judge(e.to_string()))
    }
}

/// Which candidates of a decision are described after it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Describe {
    /// No descriptions (verdicts only). The default.
    #[default]
    None,
    /// The executed candidate.
    Chosen,
    /// Every judged candidate of every round (one batched call).
    All,
}

impl Describe {
    /// The command-line name (`none`, `chosen`, `all`).
    pub fn name(self) -> &'static str {
        match self {
            Describe::None => "none",
            Describe::Chosen => "chosen",
            Describe::All => "all",
        }
    }
}

impl std::str::FromStr for Describe {
    type Err = SteerError;
    fn from_str(s: &str) -> Result<Self, SteerError> {
        match s {
            "none" => Ok(Describe::None),
            "chosen" => Ok(Describe::Chosen),
            "all" => Ok(Describe::All),
            _ => Err(SteerError::Config(format!(
                "unknown describe setting '{s}' (none, chosen or all)"
            ))),
        }
    }
}

impl std::str::FromStr for Selection {
    type Err = SteerError;
    fn from_str(s: &str) -> Result<Self, SteerError> {
        match [
            Selection::FirstPositive,
            Selection::MaxPPositive,
            Selection::ArgMax,
        ]
        .into_iter()
        .find(|v| v.name() == s)
        {
            Some(v) => Ok(v),
            None => Err(SteerError::Config(format!(
                "unknown selection '{s}' (first-positive, max-p-positive or argmax)"
            ))),
        }
    }
}

impl std::str::FromStr for Fallback {
    type Err = SteerError;
    fn from_str(s: &str) -> Result<Self, SteerError> {
        match [
            Fallback::FirstCandidate,
            Fallback::LastRefused,
            Fallback::HighestP,
        ]
        .into_iter()
        .find(|v| v.name() == s)
        {
            Some(v) => Ok(v),
            None => Err(SteerError::Config(format!(
                "unknown fallback '{s}' (first-candidate, last-refused or highest-p)"
            ))),
        }
    }
}

/// Which accepted candidate is executed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Selection {
    /// The first Positive (the paper).
    FirstPositive,
    /// The Positive with the highest p_positive.
    MaxPPositive,
    /// The candidate with the highest p_positive, whatever the threshold: a ranking rule for
    /// judges whose p estimates q(s, a) (the counterfactual critic); it never falls back.
    #[serde(rename = "argmax")]
    ArgMax,
}

/// What runs when no candidate is accepted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Fallback {
    /// A candidate of the first proposal (the paper).
    FirstCandidate,
    /// The last refused candidate (the authors' code).
    LastRefused,
    /// The candidate with the highest p_positive over all rounds.
    HighestP,
}

impl Selection {
    /// The rule's name, as `--selection` takes it.
    pub fn name(self) -> &'static str {
        match self {
            Selection::FirstPositive => "first-positive",
            Selection::MaxPPositive => "max-p-positive",
            Selection::ArgMax => "argmax",
        }
    }
}

impl Fallback {
    /// The rule's name, as `--fallback` takes it.
    pub fn name(self) -> &'static str {
        match self {
            Fallback::FirstCandidate => "first-candidate",
            Fallback::LastRefused => "last-refused",
            Fallback::HighestP => "highest-p",
        }
    }
}

/// The accepted candidate among one round's probabilities of Positive under `selection`, or None when
/// none reaches `threshold`.
pub fn select(p_positive: &[f64], threshold: f64, selection: Selection) -> Option<usize> {
    if selection == Selection::ArgMax {
        // ties go to the earliest candidate: with all equal, the base policy's own sample
        return (0..p_positive.len()).reduce(|best, i| {
            if p_positive[i].total_cmp(&p_positive[best]).is_gt() {
                i
            } else {
                best
            }
        });
    }
    let mut accepted = (0..p_positive.len()).filter(|&i| p_positive[i] >= threshold);
    match selection {
        Selection::FirstPositive => accepted.next(),
        Selection::MaxPPositive | Selection::ArgMax => {
            accepted.max_by(|&a, &b| p_positive[a].total_cmp(&p_positive[b]))
        }
    }
}

/// The candidate the fallback rule executes when none was accepted (`p_positive` over all judged
/// candidates, in order; it must not be empty).
pub fn fall_back(p_positive: &[f64], fallback: Fallback) -> usize {
    match fallback {
        Fallback::FirstCandidate => 0,
        Fallback::LastRefused => p_positive.len().saturating_sub(1),
        Fallback::HighestP => (0..p_positive.len())
            .max_by(|&a, &b| p_positive[a].total_cmp(&p_positive[b]))
            .unwrap_or(0),
    }
}

/// Candidates per round when steering by the argmax of a q critic. The argmax has no threshold
/// to pass, so more candidates only give it more to choose from; N = 10 was chosen over 5 on the
/// validation variants (MT1 seed 2042) of every task (`results/counterfactual/validation/`).
pub const ARGMAX_CANDIDATES: usize = 10;

impl SteerConfig {
    /// The default N for `selection`: [`ARGMAX_CANDIDATES`] for argmax, else the paper's 5.
    pub fn default_n(selection: Selection) -> usize {
        match selection {
            Selection::ArgMax => ARGMAX_CANDIDATES,
            _ => Self::default().n,
        }
    }
}

/// Steering settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SteerConfig {
    /// Candidates per round. Default 5 (the paper).
    pub n: usize,
    /// Rounds of resampling. Default 1.
    pub rounds: usize,
    /// Selection rule. Default first-positive.
    pub selection: Selection,
    /// Fallback rule. Default first-candidate.
    pub fallback: Fallback,
    /// Positive when p_positive >= threshold. Default 0.5.
    pub threshold: f64,
    /// Time budget per decision; a round that would exceed it is not started. Default none.
    /// Descriptions are made after the decision and do not count against it.
    pub deadline: Option<Duration>,
    /// Candidates described after the decision. Default none.
    #[serde(default)]
    pub describe: Describe,
    /// Spread of the candidates after the first of each round: the policy's sampling standard
    /// deviations are scaled by this (see `Policy::propose_tempered`). The first candidate is
    /// always the policy's own sample, so the first-candidate fallback behaves as the base policy.
    /// Default 1.0 (every candidate as the policy samples it, the paper).
    #[serde(default = "default_temperature")]
    pub proposal_temperature: f64,
}

/// The default proposal temperature (1: the policy's own samples).
pub(crate) fn default_temperature() -> f64 {
    1.0
}

impl Default for SteerConfig {
    fn default() -> Self {
        Self {
            n: 5,
            rounds: 1,
            selection: Selection::FirstPositive,
            fallback: Fallback::FirstCandidate,
            threshold: 0.5,
            deadline: None,
            describe: Describe::None,
            proposal_temperature: 1.0,
        }
    }
}

/// One judged candidate, for the decision record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CandidateRecord {
    /// Resampling round (0-based).
    pub round: usize,
    /// The flattened chunk (`k x action_dim`).
    pub chunk: Vec<f32>,
    /// The judge's probability of Positive.
    pub p_positive: f64,
    /// `p_positive >= threshold`.
    pub positive: bool,
    /// The judge's description, when one was made.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
}

/// Everything about one decision.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Decision {
    /// Index into `candidates` of the executed chunk.
    pub chosen: usize,
    /// No candidate was accepted: the fallback rule chose.
    pub fallback: bool,
    /// A round was skipped because the deadline would have been missed.
    pub deadline_missed: bool,
    /// Refused candidates.
    pub refused: usize,
    pub rounds: usize,
    pub candidates: Vec<CandidateRecord>,
    /// Time in the policy (encode + proposals).
    pub policy_ms: f64,
    /// Time in the judge's verdicts.
    pub judge_ms: f64,
    /// Time spent describing after the decision (None when nothing was described).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub describe_ms: Option<f64>,
}

impl Decision {
    /// The chunk to execute.
    pub fn chunk(&self) -> &[f32] {
        &self.candidates[self.chosen].chunk
    }
}

/// The steering loop's decision rule.
#[derive(Debug, Clone, Default)]
pub struct Steerer {
    pub config: SteerConfig,
}

impl Steerer {
    /// A steerer with `config` (checked).
    pub fn new(config: SteerConfig) -> Result<Self, SteerError> {
        if config.n == 0 || config.rounds == 0 {
            return Err(SteerError::Config("n and rounds must be at least 1".into()));
        }
        if !(0.0..=1.0).contains(&config.threshold) {
            return Err(SteerError::Config(format!(
                "threshold {} is outside [0, 1]",
                config.threshold
            )));
        }
        let t = config.proposal_temperature;
        if !(t.is_finite() && t > 0.0) {
            return Err(SteerError::Config(format!(
                "proposal temperature {t} must be a finite value > 0"
            )));
        }
        Ok(Self { config })
    }

    /// Decide which chunk to execute for observation `obs` (the policy's view of it), then describe
    /// the candidates [`SteerConfig::describe`] asks for (when the judge describes).
    pub fn decide(
        &self,
        policy: &dyn Policy,
        judge: &dyn Judge,
        task: &str,
        obs: &[f64],
        rng: &mut dyn RngCore,
    ) -> Result<Decision, SteerError> {
        let (mut d, z) = self.decide_verdicts(policy, judge, task, obs, rng)?;
        let which: Vec<usize> = match self.config.describe {
            Describe::None => Vec::new(),
            Describe::Chosen => vec![d.chosen],
            Describe::All => (0..d.candidates.len()).collect(),
        };
        if !which.is_empty() && judge.describes() {
            let t = Instant::now();
            let chunks: Vec<Vec<f32>> = which
                .iter()
                .map(|&i| d.candidates[i].chunk.clone())
                .collect();
            let positive: Vec<bool> = which.iter().map(|&i| d.candidates[i].positive).collect();
            if let Some(texts) = judge.describe(task, &z, &chunks, &positive)? {
                if texts.len() != which.len() {
                    return Err(SteerError::Judge(format!(
                        "{} descriptions for {} candidates",
                        texts.len(),
                        which.len()
                    )));
                }
                for (&i, text) in which.iter().zip(texts) {
                    d.candidates[i].description = Some(text);
                }
                d.describe_ms = Some(t.elapsed().as_secs_f64() * 1e3);
            }
        }
        Ok(d)
    }

    /// One round's N candidates (flattened): one sampling pass at the policy's own spread; with a
    /// proposal temperature the first candidate keeps it and the other n - 1 (a second pass) are
    /// spread wider. The base arm of a paired evaluation executes candidate 0 of the first round.
    pub fn propose_round(
        &self,
        policy: &dyn Policy,
        z: &dillo_policy::Latent,
        task: &str,
        obs: &[f64],
        rng: &mut dyn RngCore,
    ) -> Result<Vec<Vec<f32>>, SteerError> {
        let c = &self.config;
        let proposed = if c.proposal_temperature == 1.0 || c.n == 1 {
            policy.propose(z, task, obs, c.n, rng)?
        } else {
            let mut v = policy.propose(z, task, obs, 1, rng)?;
            v.extend(policy.propose_tempered(
                z,
                task,
                obs,
                c.n - 1,
                c.proposal_temperature,
                rng,
            )?);
            v
        };
        Ok(proposed.into_iter().map(ActionChunk::into_vec).collect())
    }

    /// The decision rule alone; also returns the latent.
    fn decide_verdicts(
        &self,
        policy: &dyn Policy,
        judge: &dyn Judge,
        task: &str,
        obs: &[f64],
        rng: &mut dyn RngCore,
    ) -> Result<(Decision, Vec<f32>), SteerError> {
        let c = &self.config;
        let start = Instant::now();
        let t0 = Instant::now();
        let z = policy.encode(task, obs)?;
        let mut policy_ms = t0.elapsed().as_secs_f64() * 1e3;
        let mut judge_ms = 0.0;
        let mut candidates: Vec<CandidateRecord> = Vec::new();
        let mut deadline_missed = false;
        let mut last_round = Duration::ZERO;
        let mut rounds = 0;
        for round in 0..c.rounds {
            if let Some(d) = c.deadline {
                if round > 0 && start.elapsed() + last_round > d {
                    deadline_missed = true;
                    break;
                }
            }
            let r0 = Instant::now();
            let t = Instant::now();
            let chunks = self.propose_round(policy, &z, task, obs, rng)?;
            policy_ms += t.elapsed().as_secs_f64() * 1e3;
            let t = Instant::now();
            let preds = judge.judge(task, z.as_slice(), &chunks)?;
            judge_ms += t.elapsed().as_secs_f64() * 1e3;
            if preds.len() != chunks.len() {
                return Err(SteerError::Judge(format!(
                    "{} predictions for {} candidates",
                    preds.len(),
                    chunks.len()
                )));
            }
            let base = candidates.len();
            for (chunk, p) in chunks.into_iter().zip(preds) {
                candidates.push(CandidateRecord {
                    round,
                    chunk,
                    p_positive: p.p_positive,
                    positive: p.p_positive >= c.threshold,
                    description: None,
                });
            }
            rounds += 1;
            last_round = r0.elapsed();
            let ps: Vec<f64> = candidates[base..].iter().map(|x| x.p_positive).collect();
            let accepted = select(&ps, c.threshold, c.selection).map(|i| base + i);
            if let Some(i) = accepted {
                let refused = candidates[..i].iter().filter(|x| !x.positive).count();
                return Ok((
                    Decision {
                        chosen: i,
                        fallback: false,
                        deadline_missed,
                        refused,
                        rounds,
                        candidates,
                        policy_ms,
                        judge_ms,
                        describe_ms: None,
                    },
                    z.into_vec(),
                ));
            }
            if let Some(d) = c.deadline {
                if start.elapsed() > d {
                    deadline_missed = round + 1 < c.rounds;
                    break;
                }
            }
        }
        let ps: Vec<f64> = candidates.iter().map(|x| x.p_positive).collect();
        let chosen = fall_back(&ps, c.fallback);
        let refused = candidates.len();
        Ok((
            Decision {
                chosen,
                fallback: true,
                deadline_missed,
                refused,
                rounds,
                candidates,
                policy_ms,
                judge_ms,
                describe_ms: None,
            },
            z.into_vec(),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn selection_and_fallback_rules() {
        let p = [0.2, 0.7, 0.4, 0.9, 0.6];
        assert_eq!(select(&p, 0.5, Selection::FirstPositive), Some(1));
        assert_eq!(select(&p, 0.5, Selection::MaxPPositive), Some(3));
        assert_eq!(select(&p, 0.95, Selection::FirstPositive), None);
        assert_eq!(select(&[], 0.5, Selection::MaxPPositive), None);
        assert_eq!(select(&p, 0.95, Selection::ArgMax), Some(3));
        assert_eq!(select(&[0.1, 0.3, 0.3], 0.95, Selection::ArgMax), Some(1));
        assert_eq!(select(&[], 0.5, Selection::ArgMax), None);
        assert_eq!(fall_back(&p, Fallback::FirstCandidate), 0);
        assert_eq!(fall_back(&p, Fallback::LastRefused), 4);
        assert_eq!(fall_back(&p, Fallback::HighestP), 3);
    }
}
