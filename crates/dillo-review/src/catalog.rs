//! Everything the page shows, read once at start: the dataset's decision steps, the teacher's
//! annotations, each method's predictions, and optionally a steering run's decision records. The
//! views are plain serialisable structs, so the JSON the page reads is what the tests check.
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use dillo_data::{Annotation, Dataset, DecisionStep, PredictionRow};
use dillo_eval::report::true_slots;
use dillo_eval::{g_parse, ParseMode, SlotName, Slots};
use dillo_steer::records::DecisionRecord;
use serde::Serialize;

use crate::ReviewError;

/// What to load.
#[derive(Debug, Clone, Default)]
pub struct CatalogSources {
    /// Dataset folder.
    pub data: PathBuf,
    /// Annotation set of the teacher. Default: `geometric` when present, else the only set, else
    /// none.
    pub teacher: Option<String>,
    /// Predictions tables (`dillo predict`, the baselines), any number of methods each.
    pub predictions: Vec<PathBuf>,
    /// Decision records of `dillo steer eval --records` (the steered-episode view).
    pub steer_records: Option<PathBuf>,
}

/// A decision step's key.
pub type StepKey = (u64, u32);

/// The loaded review material.
pub struct Catalog {
    dataset: Dataset,
    steps: BTreeMap<StepKey, DecisionStep>,
    teacher_name: Option<String>,
    teacher: HashMap<StepKey, Annotation>,
    predictions: HashMap<StepKey, Vec<PredictionRow>>,
    methods: Vec<String>,
    steered: BTreeMap<usize, Vec<DecisionRecord>>,
}

/// One episode in the list.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeSummary {
    pub episode_id: u64,
    pub task: String,
    pub policy_id: String,
    pub obs_noise: f32,
    pub episode_success: bool,
    /// The decision indices the dataset kept, in order.
    pub decisions: Vec<u32>,
}

/// What one source said of a decision step.
#[derive(Debug, Clone, Serialize)]
pub struct Said {
    /// `teacher:<set>` or the predictions' method name.
    pub source: String,
    pub description: Option<String>,
    pub positive: Option<bool>,
    pub p_positive: Option<f64>,
    /// The description's slots against the true transition's (T2O), when both exist.
    pub slots: Vec<SlotCheck>,
}

/// One slot of a description against the truth.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SlotCheck {
    pub slot: &'static str,
    /// What the description says (None: not mentioned).
    pub said: Option<&'static str>,
    /// What happened (None: not scored for this transition).
    pub truth: Option<&'static str>,
    /// `matched`, `wrong`, `missed` (true but unmentioned) or `extra` (mentioned, not scored).
    pub status: &'static str,
}

/// The decision-step view.
#[derive(Debug, Clone, Serialize)]
pub struct StepView {
    pub episode_id: u64,
    pub decision_index: u32,
    pub env_step: u32,
    pub task: String,
    pub policy_id: String,
    pub obs_noise: f32,
    pub steps_executed: u32,
    pub chunk_reward: f32,
    pub chunk_success: bool,
    pub episode_success: bool,
    pub episode_length: u32,
    /// The teacher first (when labelled), then each method by name.
    pub said: Vec<Said>,
    /// The true transition's slots (`f_extract`).
    pub truth: Vec<(&'static str, Option<&'static str>)>,
    /// The previous and next kept decisions of the episode.
    pub previous: Option<u32>,
    pub next: Option<u32>,
}

/// One candidate of a steered decision.
#[derive(Debug, Clone, Serialize)]
pub struct CandidateView {
    pub index: usize,
    pub round: usize,
    pub p_positive: f64,
    pub positive: bool,
    pub description: Option<String>,
    pub chosen: bool,
}

/// One steered decision.
#[derive(Debug, Clone, Serialize)]
pub struct SteerDecisionView {
    pub index: usize,
    pub step: usize,
    pub chosen: usize,
    /// Why the chosen candidate ran: `selected`, `fallback (none accepted)`, `deadline`.
    pub reason: String,
    pub rounds: usize,
    pub judge_ms: f64,
    pub candidates: Vec<CandidateView>,
}

/// A steered episode.
#[derive(Debug, Clone, Serialize)]
pub struct SteerEpisodeView {
    pub episode: usize,
    pub decisions: Vec<SteerDecisionView>,
}

/// Slots of `text` against `truth`.
pub fn slot_checks(text: &str, truth: &Slots) -> Vec<SlotCheck> {
    let said = g_parse(text, ParseMode::Improved);
    SlotName::ALL
        .iter()
        .filter_map(|&slot| {
            let (s, t) = (said.get(slot), truth.get(slot));
            let status = match (s, t) {
                (None, None) => return None,
                (Some(a), Some(b)) if a == b => "matched",
                (Some(_), Some(_)) => "wrong",
                (None, Some(_)) => "missed",
                (Some(_), None) => "extra",
            };
            Some(SlotCheck {
                slot: slot.as_str(),
                said: s,
                truth: t,
                status,
            })
        })
        .collect()
}

/// The atomic facts of a description a rater scores: each slot its parse mentions, with what it
/// says.
pub fn atomic_facts(text: &str) -> Vec<(&'static str, &'static str)> {
    let said = g_parse(text, ParseMode::Improved);
    SlotName::ALL
        .iter()
        .filter_map(|&slot| said.get(slot).map(|label| (slot.as_str(), label)))
        .collect()
}

impl Catalog {
    /// Loads and checks every source; an error names the file that is missing or does not read.
    pub fn load(src: &CatalogSources) -> Result<Self, ReviewError> {
        let dataset = Dataset::open(&src.data)?;
        let rows = dataset.read_all()?;
        if rows.is_empty() {
            return Err(ReviewError::Invalid(format!(
                "{} has no decision steps",
                src.data.display()
            )));
        }
        let steps: BTreeMap<StepKey, DecisionStep> = rows
            .into_iter()
            .map(|r| ((r.episode_id, r.decision_index), r))
            .collect();
        let sets = annotation_sets(&dataset);
        let teacher_name = match &src.teacher {
            Some(t) if !sets.contains(t) => {
                return Err(ReviewError::Invalid(format!(
                    "{} has no annotation set '{t}' (it has: {})",
                    src.data.display(),
                    if sets.is_empty() {
                        "none".to_string()
                    } else {
                        sets.join(", ")
                    }
                )))
            }
            Some(t) => Some(t.clone()),
            None if sets.iter().any(|s| s == "geometric") => Some("geometric".into()),
            None if sets.len() == 1 => Some(sets[0].clone()),
            None => None,
        };
        let teacher = match &teacher_name {
            Some(t) => dillo_data::annotations::load_annotations(&dataset, t)?,
            None => HashMap::new(),
        };
        let mut predictions: HashMap<StepKey, Vec<PredictionRow>> = HashMap::new();
        let mut methods = Vec::new();
        for path in &src.predictions {
            let rows = dillo_data::read_predictions(path)?;
            let unknown = rows
                .iter()
                .filter(|r| !steps.contains_key(&(r.episode_id, r.decision_index)))
                .count();
            if unknown == rows.len() && !rows.is_empty() {
                return Err(ReviewError::Invalid(format!(
                    "{}: none of its {} rows is a decision step of {} (predictions of another dataset?)",
                    path.display(),
                    rows.len(),
                    src.data.display()
                )));
            }
            for r in rows {
                if !methods.contains(&r.method) {
                    methods.push(r.method.clone());
                }
                predictions
                    .entry((r.episode_id, r.decision_index))
                    .or_default()
                    .push(r);
            }
        }
        methods.sort();
        let mut steered: BTreeMap<usize, Vec<DecisionRecord>> = BTreeMap::new();
        if let Some(path) = &src.steer_records {
            for r in dillo_steer::records::read_records(path)
                .map_err(|e| ReviewError::Invalid(e.to_string()))?
            {
                if r.arm == "steered" {
                    steered.entry(r.episode).or_default().push(r);
                }
            }
            if steered.is_empty() {
                return Err(ReviewError::Invalid(format!(
                    "{} holds no steered decisions",
                    path.display()
                )));
            }
            for v in steered.values_mut() {
                v.sort_by_key(|r| r.step);
            }
        }
        Ok(Catalog {
            dataset,
            steps,
            teacher_name,
            teacher,
            predictions,
            methods,
            steered,
        })
    }

    /// The dataset.
    pub fn dataset(&self) -> &Dataset {
        &self.dataset
    }

    /// The dataset's task (of its first row).
    pub fn task(&self) -> &str {
        &self.steps.values().next().expect("not empty").task
    }

    /// The teacher's annotation set, when there is one.
    pub fn teacher_name(&self) -> Option<&str> {
        self.teacher_name.as_deref()
    }

    /// The methods of the predictions, by name.
    pub fn methods(&self) -> &[String] {
        &self.methods
    }

    /// A decision step.
    pub fn step(&self, key: StepKey) -> Option<&DecisionStep> {
        self.steps.get(&key)
    }

    /// Every decision step's key, in order.
    pub fn keys(&self) -> impl Iterator<Item = StepKey> + '_ {
        self.steps.keys().copied()
    }

    /// The teacher's annotation of a step.
    pub fn teacher(&self, key: StepKey) -> Option<&Annotation> {
        self.teacher.get(&key)
    }

    /// The predictions of a step (every method).
    pub fn predictions(&self, key: StepKey) -> &[PredictionRow] {
        self.predictions.get(&key).map_or(&[], |v| v.as_slice())
    }

    /// The episode list.
    pub fn episodes(&self) -> Vec<EpisodeSummary> {
        let mut out: Vec<EpisodeSummary> = Vec::new();
        for ((ep, d), r) in &self.steps {
            match out.last_mut() {
                Some(e) if e.episode_id == *ep => e.decisions.push(*d),
                _ => out.push(EpisodeSummary {
                    episode_id: *ep,
                    task: r.task.clone(),
                    policy_id: r.policy_id.clone(),
                    obs_noise: r.obs_noise,
                    episode_success: r.episode_success,
                    decisions: vec![*d],
                }),
            }
        }
        out
    }

    /// The decision-step view of `key`.
    pub fn step_view(&self, key: StepKey) -> Option<StepView> {
        let r = self.steps.get(&key)?;
        let truth = true_slots(r);
        let mut said = Vec::new();
        if let (Some(name), Some(a)) = (&self.teacher_name, self.teacher.get(&key)) {
            said.push(Said {
                source: format!("teacher:{name}"),
                slots: slot_checks(&a.description, &truth),
                description: Some(a.description.clone()),
                positive: Some(a.verdict.is_positive()),
                p_positive: None,
            });
        }
        let mut preds: Vec<&PredictionRow> = self.predictions(key).iter().collect();
        preds.sort_by(|a, b| a.method.cmp(&b.method));
        for p in preds {
            said.push(Said {
                source: p.method.clone(),
                slots: p
                    .description
                    .as_deref()
                    .map(|d| slot_checks(d, &truth))
                    .unwrap_or_default(),
                description: p.description.clone(),
                positive: p.positive,
                p_positive: p.p_positive,
            });
        }
        let (ep, d) = key;
        let previous = self
            .steps
            .range(..key)
            .next_back()
            .filter(|((e, _), _)| *e == ep)
            .map(|((_, d), _)| *d);
        let next = self
            .steps
            .range((ep, d + 1)..)
            .next()
            .filter(|((e, _), _)| *e == ep)
            .map(|((_, d), _)| *d);
        Some(StepView {
            episode_id: ep,
            decision_index: d,
            env_step: r.env_step,
            task: r.task.clone(),
            policy_id: r.policy_id.clone(),
            obs_noise: r.obs_noise,
            steps_executed: r.steps_executed,
            chunk_reward: r.chunk_reward,
            chunk_success: r.chunk_success,
            episode_success: r.episode_success,
            episode_length: r.episode_length,
            said,
            truth: SlotName::ALL
                .iter()
                .map(|&s| (s.as_str(), truth.get(s)))
                .collect(),
            previous,
            next,
        })
    }

    /// The steered episodes' indices.
    pub fn steered_episodes(&self) -> Vec<usize> {
        self.steered.keys().copied().collect()
    }

    /// The records of one steered episode, in step order.
    pub fn steered_records(&self, episode: usize) -> Option<&[DecisionRecord]> {
        self.steered.get(&episode).map(|v| v.as_slice())
    }

    /// The steered-episode view.
    pub fn steer_view(&self, episode: usize) -> Option<SteerEpisodeView> {
        let recs = self.steered.get(&episode)?;
        let decisions = recs
            .iter()
            .enumerate()
            .map(|(i, r)| {
                let d = &r.decision;
                let reason = if d.deadline_missed {
                    "deadline missed: the fallback without verdicts chose"
                } else if d.fallback {
                    "fallback: no candidate was accepted"
                } else {
                    "selected by the rule"
                };
                SteerDecisionView {
                    index: i,
                    step: r.step,
                    chosen: d.chosen,
                    reason: reason.into(),
                    rounds: d.rounds,
                    judge_ms: d.judge_ms,
                    candidates: d
                        .candidates
                        .iter()
                        .enumerate()
                        .map(|(j, c)| CandidateView {
                            index: j,
                            round: c.round,
                            p_positive: c.p_positive,
                            positive: c.positive,
                            description: c.description.clone(),
                            chosen: j == d.chosen,
                        })
                        .collect(),
                }
            })
            .collect();
        Some(SteerEpisodeView { episode, decisions })
    }
}

/// The annotation sets of a dataset (folders under `annotations/`), by name.
pub fn annotation_sets(dataset: &Dataset) -> Vec<String> {
    let dir: &Path = &dataset.root().join("annotations");
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .map(|it| {
            it.filter_map(|e| e.ok())
                .filter(|e| e.path().is_dir())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slot_checks_sort_matched_wrong_missed_and_extra() {
        let mut truth = Slots::empty();
        truth.robot.z = Some(dillo_eval::ZLabel::Up);
        truth.robot.x = Some(dillo_eval::XLabel::Left);
        truth.robot.gripper = Some(dillo_eval::GripperLabel::Closing);
        let checks = slot_checks("The gripper moves up and to the right.", &truth);
        let status: HashMap<&str, &str> = checks.iter().map(|c| (c.slot, c.status)).collect();
        assert_eq!(status["robot.z"], "matched");
        assert_eq!(status["robot.x"], "wrong");
        assert_eq!(status["robot.gripper"], "missed");
        assert!(atomic_facts("The gripper moves up and to the right.").contains(&("robot.z", "up")));
    }
}
