//! The evaluation report of one dataset split: every method's predictions scored against the
//! privileged truth and the teacher.
//!
//! 1. [`Truth::load`]: the split's decision steps, `f_extract` of each true transition (from the
//!    privileged [`ChunkStates`](dillo_data::ChunkStates)) and, from an annotation set, the teacher's
//!    description and verdict.
//! 2. [`ReportMetrics::compute`]: per method (the predictions' `method` column) T2O and T2T
//!    fidelity under both `g_parse` modes, and verdict metrics against the teacher; plus the
//!    teacher's own T2O and any steering results.
//! 3. [`write_report`]: `report.md`, `metrics.json` (every number of the report) and SVG plots,
//!    each written atomically.
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use dillo_data::annotations::load_annotations;
use dillo_data::{AnnotationStatus, ChunkStates, DataError, Dataset, DecisionStep, PredictionRow};
use dillo_data::{Split, Splits};
use serde::{Deserialize, Serialize};

use crate::extract::{f_extract, ExtractInput, TaskKind};
use crate::fidelity::{FidelityAccumulator, FidelityReport};
use crate::parse::{g_parse, ParseMode};
use crate::slots::Slots;
use crate::steering::SteerSummary;
use crate::verdict::{VerdictMetrics, VerdictSample};

/// What can go wrong building a report.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// Reading the dataset, its annotations or a predictions table, or writing a file.
    #[error(transparent)]
    Data(#[from] DataError),
    /// Inputs that do not fit together (empty, duplicated, not in the split).
    #[error("{0}")]
    Input(String),
    /// A steering result that cannot be read.
    #[error("{path}: {message}")]
    Steering {
        /// The file.
        path: String,
        /// What is wrong with it.
        message: String,
    },
    /// A plot that could not be drawn.
    #[error(transparent)]
    Plot(#[from] crate::plots::PlotError),
}

/// How `f_extract` reads object-to-target progress for a task name (`drawer-open-v3`, ...).
pub fn task_kind(task: &str) -> TaskKind {
    if task.starts_with("drawer-open") {
        TaskKind::DrawerOpen
    } else if task.starts_with("drawer-close") {
        TaskKind::DrawerClose
    } else {
        TaskKind::ObjectToGoal
    }
}

/// `f_extract` of a decision step's true transition: the privileged state at the chunk's start
/// and after the steps that really ran.
pub fn true_slots(step: &DecisionStep) -> Slots {
    let s = &step.states;
    let last = (step.steps_executed as usize).min(s.len().saturating_sub(1));
    let kind = task_kind(&step.task);
    let at = |i: usize| ExtractInput {
        hand: ChunkStates::at3(&s.hand, i),
        gripper: s.gripper[i],
        object: ChunkStates::at3(&s.object_pos, i),
        goal: step.goal,
        task_kind: kind,
    };
    f_extract(&at(0), &at(last))
}

/// The teacher's annotation of a decision step.
#[derive(Debug, Clone, PartialEq)]
pub struct TeacherLabel {
    /// Teacher description `d_T`.
    pub description: String,
    /// Teacher verdict, true = Positive.
    pub positive: bool,
}

/// What a prediction is scored against, for one decision step.
#[derive(Debug, Clone, PartialEq)]
pub struct TruthRow {
    /// Task of the step.
    pub task: String,
    /// `f_extract` of the true transition.
    pub slots: Slots,
    /// The teacher's annotation (`None`: no annotation set, or its annotation failed).
    pub teacher: Option<TeacherLabel>,
}

/// The reference side of a report: one [`TruthRow`] per decision step of the split.
#[derive(Debug, Clone, PartialEq)]
pub struct Truth {
    /// Dataset folder.
    pub dataset: String,
    /// `train`, `test` or `all`.
    pub split: String,
    /// Annotation set of the teacher labels, if any.
    pub annotations: Option<String>,
    /// Keyed by `(episode_id, decision_index)`.
    pub rows: BTreeMap<(u64, u32), TruthRow>,
}

impl Truth {
    /// Load the rows of `split` (all rows for `None`; a split needs `meta/splits.json`) with the
    /// teacher labels of the annotation set `annotations`.
    pub fn load(
        dataset: &Dataset,
        split: Option<Split>,
        annotations: Option<&str>,
    ) -> Result<Self, ReportError> {
        let splits = match split {
            None => None,
            Some(side) => {
                let Some(s) = Splits::read(dataset)? else {
                    return Err(ReportError::Input(format!(
                        "{} has no meta/splits.json: run `dillo data split` first",
                        dataset.root().display()
                    )));
                };
                Some((s, side))
            }
        };
        let labels = match annotations {
            Some(name) => Some(load_annotations(dataset, name)?),
            None => None,
        };
        let mut rows = BTreeMap::new();
        for step in dataset.read_all()? {
            if let Some((s, side)) = &splits {
                if s.side(&step) != *side {
                    continue;
                }
            }
            let key = (step.episode_id, step.decision_index);
            let teacher = labels.as_ref().and_then(|m| {
                m.get(&key)
                    .filter(|a| a.status == AnnotationStatus::Ok)
                    .map(|a| TeacherLabel {
                        description: a.description.clone(),
                        positive: a.verdict.is_positive(),
                    })
            });
            rows.insert(
                key,
                TruthRow {
                    task: step.task.clone(),
                    slots: true_slots(&step),
                    teacher,
                },
            );
        }
        let split_name = match split {
            None => "all".to_string(),
            Some(Split::Train) => "train".into(),
            Some(Split::Test) => "test".into(),
        };
        if rows.is_empty() {
            return Err(ReportError::Input(format!(
                "{} has no decision steps in the {split_name} split",
                dataset.root().display()
            )));
        }
        Ok(Self {
            dataset: dataset.root().display().to_string(),
            split: split_name,
            annotations: annotations.map(str::to_string),
            rows,
        })
    }
}

/// T2O and T2T under one `g_parse` mode.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FidelityPair {
    /// Parsed description vs `f_extract` of the true transition.
    pub t2o: FidelityReport,
    /// Parsed description vs the parsed teacher description (`None` without teacher labels).
    pub t2t: Option<FidelityReport>,
}

/// Fidelity under both `g_parse` modes.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FidelityByMode {
    /// The paper's parser, traps included.
    pub reference: FidelityPair,
    /// The fixed parser.
    pub improved: FidelityPair,
}

impl FidelityByMode {
    /// The pair of one mode.
    pub fn mode(&self, mode: ParseMode) -> &FidelityPair {
        match mode {
            ParseMode::Reference => &self.reference,
            ParseMode::Improved => &self.improved,
        }
    }
}

/// Everything measured for one method.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct MethodReport {
    /// The method (the predictions' `method` column).
    pub method: String,
    /// Prediction rows (each a decision step of the split).
    pub rows: u64,
    /// Rows with a description.
    pub descriptions: u64,
    /// Rows with a verdict or a probability and a teacher verdict to compare with.
    pub verdicts: u64,
    /// Fidelity of the descriptions (`None` when the method gives none).
    pub fidelity: Option<FidelityByMode>,
    /// Verdict metrics against the teacher (`None` when the method gives no verdicts).
    pub verdict: Option<VerdictMetrics>,
}

/// Every number of a report (serialized as `metrics.json`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ReportMetrics {
    /// Dataset folder.
    pub dataset: String,
    /// `train`, `test` or `all`.
    pub split: String,
    /// Teacher annotation set.
    pub annotations: Option<String>,
    /// Tasks in the split.
    pub tasks: Vec<String>,
    /// Decision steps in the split.
    pub decision_steps: u64,
    /// Episodes in the split.
    pub episodes: u64,
    /// Decision steps with a teacher label.
    pub teacher_labelled: u64,
    /// Of those, teacher-positive.
    pub teacher_positive: u64,
    /// The teacher's own T2O (its descriptions against `f_extract`), when labelled.
    pub teacher_fidelity: Option<FidelityByMode>,
    /// One entry per method: `dillo`, then `fs`, `zs`, `cap`, then others by name.
    pub methods: Vec<MethodReport>,
    /// Steering results, in the order given.
    pub steering: Vec<SteerSummary>,
    /// SVG files written beside the report.
    pub plots: Vec<String>,
    /// The human validation study (`dillo eval report --human`), when given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub human: Option<crate::human::HumanReport>,
}

/// The paper's column order: DILLO, FS, ZS, CAP, then any other method by name.
fn method_rank(m: &str) -> (usize, String) {
    let rank = ["dillo", "fs", "zs", "cap"]
        .iter()
        .position(|k| *k == m)
        .unwrap_or(4);
    (rank, m.to_string())
}

fn fidelity_of<'a>(items: impl Iterator<Item = (&'a str, &'a TruthRow)> + Clone) -> FidelityByMode {
    let pair = |mode: ParseMode| {
        let (mut t2o, mut t2t) = (FidelityAccumulator::t2o(), FidelityAccumulator::t2t());
        let mut any_teacher = false;
        for (text, truth) in items.clone() {
            let parsed = g_parse(text, mode);
            t2o.add(&parsed, &truth.slots);
            if let Some(t) = &truth.teacher {
                any_teacher = true;
                t2t.add(&parsed, &g_parse(&t.description, mode));
            }
        }
        FidelityPair {
            t2o: t2o.report(),
            t2t: any_teacher.then(|| t2t.report()),
        }
    };
    FidelityByMode {
        reference: pair(ParseMode::Reference),
        improved: pair(ParseMode::Improved),
    }
}

impl ReportMetrics {
    /// Score `predictions` (any number of methods) against `truth`. Errors on no predictions, a
    /// row whose key is not a decision step of the split (naming the first), a duplicate
    /// `(method, key)` or an empty method name.
    pub fn compute(
        truth: &Truth,
        predictions: &[PredictionRow],
        steering: Vec<SteerSummary>,
    ) -> Result<Self, ReportError> {
        if predictions.is_empty() {
            return Err(ReportError::Input(
                "no predictions to evaluate: pass a predictions table with rows".into(),
            ));
        }
        let mut by_method: HashMap<&str, Vec<&PredictionRow>> = HashMap::new();
        let mut seen: BTreeSet<(&str, u64, u32)> = BTreeSet::new();
        for p in predictions {
            let key = (p.episode_id, p.decision_index);
            if p.method.trim().is_empty() {
                return Err(ReportError::Input(format!(
                    "prediction (episode {}, decision {}) has an empty method name",
                    key.0, key.1
                )));
            }
            if !truth.rows.contains_key(&key) {
                return Err(ReportError::Input(format!(
                    "prediction of method '{}' for (episode {}, decision {}) is not a decision \
                     step of the {} split of {}: were the predictions made on another dataset \
                     or split?",
                    p.method, key.0, key.1, truth.split, truth.dataset
                )));
            }
            if !seen.insert((p.method.as_str(), key.0, key.1)) {
                return Err(ReportError::Input(format!(
                    "method '{}' has two predictions for (episode {}, decision {})",
                    p.method, key.0, key.1
                )));
            }
            by_method.entry(p.method.as_str()).or_default().push(p);
        }
        let mut names: Vec<&str> = by_method.keys().copied().collect();
        names.sort_by_key(|m| method_rank(m));
        let methods = names
            .into_iter()
            .map(|name| {
                let rows = &by_method[name];
                let described: Vec<(&str, &TruthRow)> = rows
                    .iter()
                    .filter_map(|p| {
                        let t = &truth.rows[&(p.episode_id, p.decision_index)];
                        p.description.as_deref().map(|d| (d, t))
                    })
                    .collect();
                let samples: Vec<VerdictSample> = rows
                    .iter()
                    .filter_map(|p| {
                        let t = truth.rows[&(p.episode_id, p.decision_index)]
                            .teacher
                            .as_ref()?;
                        let predicted = p.positive.or(p.p_positive.map(|q| q >= 0.5))?;
                        Some(VerdictSample {
                            truth: t.positive,
                            predicted,
                            p_positive: p.p_positive,
                        })
                    })
                    .collect();
                MethodReport {
                    method: name.to_string(),
                    rows: rows.len() as u64,
                    descriptions: described.len() as u64,
                    verdicts: samples.len() as u64,
                    fidelity: (!described.is_empty())
                        .then(|| fidelity_of(described.iter().copied())),
                    verdict: (!samples.is_empty()).then(|| VerdictMetrics::compute(&samples)),
                }
            })
            .collect();
        let labelled: Vec<(&str, &TruthRow)> = truth
            .rows
            .values()
            .filter_map(|t| Some((t.teacher.as_ref()?.description.as_str(), t)))
            .collect();
        let teacher_fidelity = (!labelled.is_empty()).then(|| {
            let mut f = fidelity_of(labelled.iter().copied());
            // T2T of the teacher against itself is 1 by construction: leave it out.
            f.reference.t2t = None;
            f.improved.t2t = None;
            f
        });
        let tasks: BTreeSet<&str> = truth.rows.values().map(|t| t.task.as_str()).collect();
        let episodes: BTreeSet<u64> = truth.rows.keys().map(|k| k.0).collect();
        Ok(Self {
            dataset: truth.dataset.clone(),
            split: truth.split.clone(),
            annotations: truth.annotations.clone(),
            tasks: tasks.into_iter().map(str::to_string).collect(),
            decision_steps: truth.rows.len() as u64,
            episodes: episodes.len() as u64,
            teacher_labelled: labelled.len() as u64,
            teacher_positive: truth
                .rows
                .values()
                .filter(|t| t.teacher.as_ref().is_some_and(|l| l.positive))
                .count() as u64,
            teacher_fidelity,
            methods,
            steering,
            plots: Vec::new(),
            human: None,
        })
    }

    /// The report's title: its task(s).
    pub fn title(&self) -> String {
        self.tasks.join(", ")
    }
}

/// The files [`write_report`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ReportFiles {
    /// `report.md`.
    pub markdown: PathBuf,
    /// `metrics.json`.
    pub metrics: PathBuf,
    /// The SVG plots.
    pub plots: Vec<PathBuf>,
}

fn write(path: &Path, text: &str) -> Result<(), ReportError> {
    dillo_data::dataset::write_atomic(path, text.as_bytes())?;
    Ok(())
}

/// Write `report.md`, `metrics.json` and the plots that have data into `dir` (created), each
/// atomically. Fills [`ReportMetrics::plots`].
pub fn write_report(dir: &Path, metrics: &mut ReportMetrics) -> Result<ReportFiles, ReportError> {
    std::fs::create_dir_all(dir).map_err(|e| DataError::Io {
        path: dir.to_path_buf(),
        source: e,
    })?;
    let plots = crate::report_plots::plots(metrics)?;
    metrics.plots = plots.iter().map(|(name, _)| name.clone()).collect();
    let mut files = ReportFiles {
        markdown: dir.join("report.md"),
        metrics: dir.join("metrics.json"),
        plots: Vec::new(),
    };
    for (name, svg) in &plots {
        let path = dir.join(name);
        write(&path, svg)?;
        files.plots.push(path);
    }
    let json = serde_json::to_string_pretty(metrics).expect("metrics serialize");
    write(&files.metrics, &json)?;
    write(&files.markdown, &crate::markdown::render(metrics))?;
    Ok(files)
}
