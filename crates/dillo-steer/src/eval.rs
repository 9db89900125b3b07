//! Paired closed-loop evaluation: base and steered policy on the same task variants and seeds.
use dillo_policy::Policy;
use dillo_sim::{step_chunk, Env, MetaWorldEnv, Reset, Task, TaskVariant};
use dillo_stats::wilson_interval;
use std::collections::BTreeMap;

use dillo_policy::decision_rng;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::records::DecisionRecord;
use crate::{Describe, Judge, SteerError, Steerer};

/// Sees the evaluation as it runs: every steered decision and every finished episode pair.
pub trait EvalObserver {
    /// A steered decision was made (e.g. write it to a [`crate::records::RecordWriter`]).
    fn decision(&mut self, _record: &DecisionRecord) -> Result<(), SteerError> {
        Ok(())
    }
    /// `done` episode pairs are finished.
    fn episode_done(&mut self, _done: usize) {}
}

/// Observes nothing.
impl EvalObserver for () {}

/// One arm of the comparison.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ArmReport {
    pub successes: usize,
    pub episodes: usize,
    pub rate: f64,
    pub wilson_lo: f64,
    pub wilson_hi: f64,
    /// Mean environment steps per episode (episodes stop at the first success).
    pub mean_steps: f64,
}

/// Latency percentiles in milliseconds.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Latency {
    pub p50: f64,
    pub p95: f64,
}

impl Latency {
    /// p50 and p95 of `samples` (None when empty).
    pub fn of(samples: &[f64]) -> Option<Self> {
        if samples.is_empty() {
            return None;
        }
        let mut v = samples.to_vec();
        Some(Latency {
            p50: percentile(&mut v, 0.5),
            p95: percentile(&mut v, 0.95),
        })
    }
}

/// The paired comparison.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PairedReport {
    pub task: String,
    pub base: ArmReport,
    pub steered: ArmReport,
    /// Episodes only the steered arm solved / only the base arm solved.
    pub steered_only: usize,
    pub base_only: usize,
    /// Exact two-sided McNemar p-value on the discordant pairs.
    pub mcnemar_p: f64,
    pub decisions: usize,
    pub refusals_per_decision: f64,
    pub fallbacks: usize,
    pub deadline_misses: usize,
    pub policy_ms: Latency,
    pub judge_ms: Latency,
    /// Whole decision (encode, every round's sampling and verdicts), descriptions excluded.
    #[serde(default)]
    pub decision_ms: Latency,
    /// Which candidates were described.
    #[serde(default)]
    pub describe: Describe,
    /// Descriptions made (0 when the judge has none, e.g. the MLP critic).
    #[serde(default)]
    pub descriptions: usize,
    /// Time per decision spent describing (None when nothing was described).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub describe_ms: Option<Latency>,
    /// The steerer's proposal temperature (1 = the policy's own samples).
    #[serde(default = "crate::default_temperature")]
    pub proposal_temperature: f64,
    /// The control arms on the same episodes and decision streams, by name.
    #[serde(default)]
    pub controls: BTreeMap<String, ControlReport>,
    /// Whether the arms shared their decision streams (common random numbers; false in reports
    /// written before they did).
    #[serde(default)]
    pub common_random_numbers: bool,
    /// Every episode's outcome in every arm, by episode index: two reports on the same episodes
    /// and streams (two judges) can then be compared pair by pair. Empty in reports written
    /// before it was recorded.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub outcomes: Vec<EpisodeOutcomes>,
}

/// One episode's success in each arm of a paired evaluation.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeOutcomes {
    /// Episode index within the evaluation (its seeds and decision streams).
    pub index: usize,
    /// Variant (initial-state) index.
    pub variant_index: usize,
    pub base: bool,
    pub steered: bool,
    /// The control arms' successes, by name.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub controls: BTreeMap<String, bool>,
}

/// One control arm, compared with the base and the steered arm on the same episodes.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ControlReport {
    #[serde(flatten)]
    pub arm: ArmReport,
    /// Exact McNemar p of this control against the base arm.
    pub vs_base_p: f64,
    /// Episodes only the steered arm / only this control solved.
    pub steered_only: usize,
    pub control_only: usize,
    /// Exact McNemar p of the steered arm against this control.
    pub steered_vs_p: f64,
}

/// The file `dillo steer eval --out` writes and every later stage reads: which judge steered, and
/// the paired report (`{"judge": NAME, "report": PairedReport}`, pretty JSON). `dillo_eval`'s
/// `SteerSummary` reads the same file for the evaluation report (the fields it needs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SteerRunFile {
    /// The judge's name (`student`, `critic`, `oracle`, ...).
    pub judge: String,
    pub report: PairedReport,
}

impl SteerRunFile {
    /// Writes the file atomically (temporary sibling, then rename); creates the parent folder.
    pub fn write(&self, path: &std::path::Path) -> Result<(), SteerError> {
        let text = serde_json::to_string_pretty(self).expect("a report serialises");
        dillo_sim::atomic::write_file(path, text.as_bytes())
            .map_err(|e| SteerError::Config(e.to_string()))
    }

    /// Reads a file written by [`SteerRunFile::write`]; an error names the file and what is wrong.
    pub fn read(path: &std::path::Path) -> Result<Self, SteerError> {
        let text = std::fs::read_to_string(path).map_err(|e| SteerError::io(path, e))?;
        serde_json::from_str(&text).map_err(|e| {
            SteerError::Config(format!("{}: not a steering report ({e})", path.display()))
        })
    }
}

impl PairedReport {
    /// A markdown summary: the success table, then the decision and latency figures.
    pub fn to_markdown(&self, judge: &str, n: usize, rounds: usize) -> String {
        let pct = |x: f64| 100.0 * x;
        let mut s = String::new();
        s.push_str(&format!(
            "| {} | base | steered ({judge}, N={n}, R={rounds}) |\n|---|---|---|\n",
            self.task
        ));
        s.push_str(&format!(
            "| success | {:.1} % [{:.1}, {:.1}] | {:.1} % [{:.1}, {:.1}] |\n",
            pct(self.base.rate),
            pct(self.base.wilson_lo),
            pct(self.base.wilson_hi),
            pct(self.steered.rate),
            pct(self.steered.wilson_lo),
            pct(self.steered.wilson_hi)
        ));
        s.push_str(&format!(
            "| mean episode steps | {:.1} | {:.1} |\n\n",
            self.base.mean_steps, self.steered.mean_steps
        ));
        if !self.controls.is_empty() {
            s.push_str("| control (same episodes and streams) | success | McNemar p vs base | steered-only / control-only | McNemar p steered vs control |\n|---|---|---|---|---|\n");
            for (name, c) in &self.controls {
                s.push_str(&format!(
                    "| {name} | {:.1} % [{:.1}, {:.1}] | {:.4} | {} / {} | {:.4} |\n",
                    pct(c.arm.rate),
                    pct(c.arm.wilson_lo),
                    pct(c.arm.wilson_hi),
                    c.vs_base_p,
                    c.steered_only,
                    c.control_only,
                    c.steered_vs_p
                ));
            }
            s.push('\n');
        }
        s.push_str("| | value |\n|---|---|\n");
        let rows = [
            ("paired episodes", self.base.episodes.to_string()),
            (
                "steered-only / base-only",
                format!("{} / {}", self.steered_only, self.base_only),
            ),
            ("McNemar exact p", format!("{:.3}", self.mcnemar_p)),
            ("decisions", self.decisions.to_string()),
            (
                "refusals per decision",
                format!("{:.2}", self.refusals_per_decision),
            ),
            ("fallbacks", self.fallbacks.to_string()),
            ("deadline misses", self.deadline_misses.to_string()),
            (
                "policy ms p50 / p95",
                format!("{:.2} / {:.2}", self.policy_ms.p50, self.policy_ms.p95),
            ),
            (
                "judge (verdicts) ms p50 / p95",
                format!("{:.2} / {:.2}", self.judge_ms.p50, self.judge_ms.p95),
            ),
        ];
        for (k, v) in rows {
            s.push_str(&format!("| {k} | {v} |\n"));
        }
        if self.proposal_temperature != 1.0 {
            s.push_str(&format!(
                "| proposal temperature (candidates 2..N) | {} |\n",
                self.proposal_temperature
            ));
        }
        let desc = match (&self.describe, &self.describe_ms) {
            (Describe::None, _) => "not asked".to_string(),
            (_, Some(l)) => format!(
                "{} made; {:.2} / {:.2} ms p50 / p95 per decision",
                self.descriptions, l.p50, l.p95
            ),
            (_, None) => "none: this judge has no descriptions".to_string(),
        };
        s.push_str(&format!(
            "| descriptions ({}) | {desc} |\n",
            self.describe.name()
        ));
        s
    }
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

pub use dillo_stats::mcnemar_exact;

fn arm(successes: usize, episodes: usize, steps: usize) -> ArmReport {
    let (lo, hi) = wilson_interval(successes, episodes);
    ArmReport {
        successes,
        episodes,
        rate: successes as f64 / episodes.max(1) as f64,
        wilson_lo: lo,
        wilson_hi: hi,
        mean_steps: steps as f64 / episodes.max(1) as f64,
    }
}

/// A control arm: another way of choosing among the same candidates, run on the same episodes and
/// decision streams as the base and steered arms. A steering gain that a control also gets is
/// denoising, not foresight.
#[derive(Clone, Copy)]
pub enum Control<'a> {
    /// The policy's deterministic chunk (its mean action).
    Deterministic,
    /// The candidate nearest the candidates' mean.
    Medoid,
    /// A uniformly random candidate.
    Random,
    /// The candidate with the largest mean gripper command (the last action value): a
    /// one-dimensional heuristic that corrects a gripper-biased policy.
    Gripper,
    /// Another judge with its own steering rule (e.g. the rollout oracle, the ceiling).
    Judged {
        judge: &'a dyn Judge,
        steerer: &'a Steerer,
    },
}

impl Control<'_> {
    /// The judge-free controls by name: `deterministic`, `medoid`, `random`, `gripper`.
    pub fn simple(name: &str) -> Result<Control<'static>, SteerError> {
        match name {
            "deterministic" => Ok(Control::Deterministic),
            "medoid" => Ok(Control::Medoid),
            "random" => Ok(Control::Random),
            "gripper" => Ok(Control::Gripper),
            _ => Err(SteerError::Config(format!(
                "unknown control '{name}' (deterministic, medoid, random, gripper, rollout-oracle, \
                 value-oracle)"
            ))),
        }
    }
}

/// A control arm with its name in the report.
#[derive(Clone, Copy)]
pub struct NamedControl<'a> {
    pub name: &'a str,
    pub control: Control<'a>,
}

/// The outcome of one arm of one episode.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ArmOutcome {
    pub success: bool,
    pub steps: usize,
}

/// One paired episode: every arm from the same initial state and the same decision streams.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodePair {
    /// Episode index within the evaluation.
    pub index: usize,
    /// Task name.
    pub task: String,
    /// Variant (initial-state) index.
    pub variant_index: usize,
    /// Whether the base arm succeeded.
    pub base_success: bool,
    /// Whether the steered arm succeeded.
    pub steered_success: bool,
    /// Environment steps of the base arm.
    pub base_steps: usize,
    /// Environment steps of the steered arm.
    pub steered_steps: usize,
    /// The control arms, by name.
    #[serde(default)]
    pub controls: BTreeMap<String, ArmOutcome>,
    /// Every steered decision, in order.
    #[serde(skip)]
    pub decisions: Vec<DecisionRecord>,
}

/// The index of the candidate nearest (squared distance) the candidates' mean.
pub fn medoid(chunks: &[Vec<f32>]) -> usize {
    let n = chunks.len().max(1) as f32;
    let dim = chunks.first().map_or(0, Vec::len);
    let mean: Vec<f32> = (0..dim)
        .map(|i| chunks.iter().map(|c| c[i]).sum::<f32>() / n)
        .collect();
    let dist = |c: &Vec<f32>| -> f32 { c.iter().zip(&mean).map(|(a, b)| (a - b) * (a - b)).sum() };
    (0..chunks.len())
        .min_by(|&a, &b| dist(&chunks[a]).total_cmp(&dist(&chunks[b])))
        .unwrap_or(0)
}

/// The index of the candidate whose mean gripper command (value `action_dim - 1` of each action)
/// is largest.
pub fn max_gripper(chunks: &[Vec<f32>], action_dim: usize) -> usize {
    let grip =
        |c: &Vec<f32>| -> f32 { c.chunks(action_dim).map(|a| a[action_dim - 1]).sum::<f32>() };
    (0..chunks.len())
        .max_by(|&a, &b| grip(&chunks[a]).total_cmp(&grip(&chunks[b])))
        .unwrap_or(0)
}

/// How one arm chooses: candidate 1, a judge under its steering rule (the steered arm, whose
/// decisions are recorded, and judged controls), or a judge-free control.
enum ArmKind<'a> {
    Base,
    Judged {
        judge: &'a dyn Judge,
        steerer: &'a Steerer,
        record: bool,
    },
    Control(Control<'a>),
}

/// Run one arm of episode `index`: decision `j` draws from `decision_rng(seed, index, j)`, so
/// arms that choose alike stay identical.
#[allow(clippy::too_many_arguments)]
fn run_arm<E: Env>(
    env: &mut E,
    policy: &dyn Policy,
    steerer: &Steerer,
    task: &str,
    variant: &TaskVariant,
    index: usize,
    seed: u64,
    arm: ArmKind<'_>,
    records: &mut Vec<DecisionRecord>,
) -> Result<ArmOutcome, SteerError> {
    // a judged control runs exactly as the steered arm, unrecorded
    let arm = match arm {
        ArmKind::Control(Control::Judged { judge, steerer }) => ArmKind::Judged {
            judge,
            steerer,
            record: false,
        },
        other => other,
    };
    let sim = |e: dillo_sim::SimError| SteerError::Config(e.to_string());
    let max_steps = env.spec().max_episode_steps;
    let mut obs = env.reset(&Reset::variant(variant)).map_err(sim)?;
    let (mut t, mut decision) = (0usize, 0u64);
    while t < max_steps {
        let mut rng = decision_rng(seed, index as u64, decision);
        decision += 1;
        let chunk: Vec<f32> = match &arm {
            ArmKind::Judged {
                judge,
                steerer,
                record,
            } => {
                judge.observe(&*env)?;
                let d = steerer.decide(policy, *judge, task, &obs, &mut rng)?;
                let chunk = d.chunk().to_vec();
                if *record {
                    records.push(DecisionRecord {
                        episode: index,
                        arm: "steered".into(),
                        step: t,
                        obs: obs.clone(),
                        decision: d,
                    });
                }
                chunk
            }
            ArmKind::Control(Control::Deterministic) => {
                let z = policy.encode(task, &obs)?;
                policy.act(&z, task, &obs)?.into_vec()
            }
            ArmKind::Base | ArmKind::Control(_) => {
                let z = policy.encode(task, &obs)?;
                let mut c = steerer.propose_round(policy, &z, task, &obs, &mut rng)?;
                let i = match &arm {
                    ArmKind::Control(Control::Medoid) => medoid(&c),
                    ArmKind::Control(Control::Random) => rng.gen_range(0..c.len()),
                    ArmKind::Control(Control::Gripper) => max_gripper(&c, policy.action_dim()),
                    _ => 0,
                };
                c.swap_remove(i)
            }
        };
        let end = step_chunk(env, &chunk, policy.action_dim(), usize::MAX).map_err(sim)?;
        t += end.steps;
        if end.success || end.ended {
            return Ok(ArmOutcome {
                success: end.success,
                steps: t,
            });
        }
        obs = end.obs;
    }
    Ok(ArmOutcome {
        success: false,
        steps: t,
    })
}

/// Run every arm of episode `index` in any environment, each reset to `variant`. Decision `j` of
/// every arm draws its candidates from `dillo_policy::decision_rng(seed, index, j)` (common random
/// numbers): the base arm executes candidate 1 of the steerer's first round, the steered arm the
/// steerer's choice, each control its own choice among the same draw. An arm ends at success, when
/// the environment ends the episode, or at its step limit.
#[allow(clippy::too_many_arguments)]
pub fn run_episode_pair<E: Env>(
    env: &mut E,
    policy: &dyn Policy,
    judge: &dyn Judge,
    steerer: &Steerer,
    task: &str,
    variant: &TaskVariant,
    index: usize,
    seed: u64,
    controls: &[NamedControl<'_>],
) -> Result<EpisodePair, SteerError> {
    let mut decisions = Vec::new();
    let mut run = |arm: ArmKind<'_>, records: &mut Vec<DecisionRecord>| {
        run_arm(
            env, policy, steerer, task, variant, index, seed, arm, records,
        )
    };
    let base = run(ArmKind::Base, &mut decisions)?;
    let steered = run(
        ArmKind::Judged {
            judge,
            steerer,
            record: true,
        },
        &mut decisions,
    )?;
    let mut out = BTreeMap::new();
    for c in controls {
        let o = run(ArmKind::Control(c.control), &mut Vec::new())?;
        out.insert(c.name.to_string(), o);
    }
    Ok(EpisodePair {
        index,
        task: task.to_string(),
        variant_index: variant.index,
        base_success: base.success,
        steered_success: steered.success,
        base_steps: base.steps,
        steered_steps: steered.steps,
        controls: out,
        decisions,
    })
}

/// The paired comparison over finished episode pairs (in any order of tasks and variants).
pub fn summarize_pairs(task: &str, steerer: &Steerer, pairs: &[EpisodePair]) -> PairedReport {
    let mut report = PairedReport {
        task: task.into(),
        describe: steerer.config.describe,
        proposal_temperature: steerer.config.proposal_temperature,
        ..PairedReport::default()
    };
    let (mut policy_ms, mut judge_ms, mut describe_ms, mut decision_ms) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut refused = 0usize;
    for d in pairs.iter().flat_map(|p| &p.decisions).map(|r| &r.decision) {
        report.decisions += 1;
        refused += d.refused;
        report.fallbacks += d.fallback as usize;
        report.deadline_misses += d.deadline_missed as usize;
        policy_ms.push(d.policy_ms);
        judge_ms.push(d.judge_ms);
        decision_ms.push(d.policy_ms + d.judge_ms);
        describe_ms.extend(d.describe_ms);
        report.descriptions += d
            .candidates
            .iter()
            .filter(|c| c.description.is_some())
            .count();
    }
    let count = |f: fn(&EpisodePair) -> bool| pairs.iter().filter(|p| f(p)).count();
    let steps = |f: fn(&EpisodePair) -> usize| pairs.iter().map(f).sum::<usize>();
    let n = pairs.len();
    report.base = arm(count(|p| p.base_success), n, steps(|p| p.base_steps));
    report.steered = arm(count(|p| p.steered_success), n, steps(|p| p.steered_steps));
    report.steered_only = count(|p| p.steered_success && !p.base_success);
    report.base_only = count(|p| p.base_success && !p.steered_success);
    report.mcnemar_p = mcnemar_exact(report.steered_only, report.base_only);
    report.common_random_numbers = true;
    report.outcomes = pairs
        .iter()
        .map(|p| EpisodeOutcomes {
            index: p.index,
            variant_index: p.variant_index,
            base: p.base_success,
            steered: p.steered_success,
            controls: p
                .controls
                .iter()
                .map(|(name, o)| (name.clone(), o.success))
                .collect(),
        })
        .collect();
    report.outcomes.sort_by_key(|o| o.index);
    let names: std::collections::BTreeSet<&String> =
        pairs.iter().flat_map(|p| p.controls.keys()).collect();
    for name in names {
        let won = |p: &EpisodePair| p.controls.get(name).is_some_and(|o| o.success);
        // pairs that arm `a` solved and arm `b` did not
        let only = |a: &dyn Fn(&EpisodePair) -> bool, b: &dyn Fn(&EpisodePair) -> bool| {
            pairs.iter().filter(|p| a(p) && !b(p)).count()
        };
        let (base, steered) = (
            |p: &EpisodePair| p.base_success,
            |p: &EpisodePair| p.steered_success,
        );
        let wins = pairs.iter().filter(|p| won(p)).count();
        let steps: usize = pairs
            .iter()
            .map(|p| p.controls.get(name).map_or(0, |o| o.steps))
            .sum();
        let (c_only_b, b_only_c) = (only(&won, &base), only(&base, &won));
        let (s_only, c_only) = (only(&steered, &won), only(&won, &steered));
        report.controls.insert(
            name.clone(),
            ControlReport {
                arm: arm(wins, n, steps),
                vs_base_p: mcnemar_exact(c_only_b, b_only_c),
                steered_only: s_only,
                control_only: c_only,
                steered_vs_p: mcnemar_exact(s_only, c_only),
            },
        );
    }
    report.refusals_per_decision = refused as f64 / report.decisions.max(1) as f64;
    report.policy_ms = Latency::of(&policy_ms).unwrap_or_default();
    report.judge_ms = Latency::of(&judge_ms).unwrap_or_default();
    report.describe_ms = Latency::of(&describe_ms);
    report.decision_ms = Latency::of(&decision_ms).unwrap_or_default();
    report
}

/// Run `variants.len()` paired MetaWorld episodes ([`run_episode_pair`], with `controls`); episode
/// `i` uses variant `i` and the decision streams of `(seed, i)`. Every steered decision goes to
/// `observer`, episode by episode.
#[allow(clippy::too_many_arguments)]
pub fn paired_eval(
    policy: &dyn Policy,
    judge: &dyn Judge,
    steerer: &Steerer,
    task: Task,
    variants: &[TaskVariant],
    seed: u64,
    controls: &[NamedControl<'_>],
    observer: &mut dyn EvalObserver,
) -> Result<PairedReport, SteerError> {
    let mut env = MetaWorldEnv::new(task).map_err(|e| SteerError::Config(e.to_string()))?;
    let mut pairs = Vec::with_capacity(variants.len());
    for (i, v) in variants.iter().enumerate() {
        let pair = run_episode_pair(
            &mut env,
            policy,
            judge,
            steerer,
            task.name(),
            v,
            i,
            seed,
            controls,
        )?;
        for record in &pair.decisions {
            observer.decision(record)?;
        }
        observer.episode_done(i + 1);
        pairs.push(pair);
    }
    Ok(summarize_pairs(task.name(), steerer, &pairs))
}
