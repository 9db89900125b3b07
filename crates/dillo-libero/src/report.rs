//! The LIBERO report: per suite, the scripted experts' success, ACT's success per checkpoint, the
//! collected data, verdict accuracy against the teacher, the counterfactual teacher's labels and
//! the judges' ranking of them, base vs steered success against judge-free controls and the
//! bridge's overhead, read from the files the stages wrote (nothing is typed in by hand).
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use dillo_bridge::demos::DemoIndex;
use dillo_data::annotations::load_annotations;
use dillo_data::{read_predictions, Dataset};
use dillo_eval::{VerdictMetrics, VerdictSample};
use dillo_policy::act::ActEvalRecord;
use dillo_policy::eval::success_stats;
use dillo_policy::SuccessStats;
use serde::{Deserialize, Serialize};

use crate::rollout::EvalFile;
use crate::steer::SteerFile;
use crate::suites::by_suite;
use crate::{LiberoError, Result};

/// Where the stages' outputs are; every part is optional and its table is left out without it.
#[derive(Debug, Clone, Default)]
pub struct ReportInputs {
    /// A demonstration folder (`dillo bridge demos`).
    pub demos: Option<PathBuf>,
    /// An ACT training folder (`dillo libero train-act --out`): its periodic evaluations.
    pub act_run: Option<PathBuf>,
    /// `dillo libero eval` outputs over the ACT checkpoints (one file per policy or setting; each
    /// row is named by its file and checkpoint folder).
    pub act_eval: Vec<PathBuf>,
    /// `bridges/libero/expert_success.py` outputs: the scripted experts on fixed initial states.
    pub expert_measurements: Vec<PathBuf>,
    /// Counterfactual candidate groups (`dillo libero label`): the labelled states per suite.
    pub groups: Vec<PathBuf>,
    /// A previous `report.json` whose label rows (and their groups' source lines) are kept when
    /// `groups` is empty: the groups live in `runs/`, which a later machine may not have.
    pub labels_from: Option<PathBuf>,
    /// `(label, path)` of `dillo counterfactual eval-critic` outputs: a judge's within-state
    /// ranking on labelled states.
    pub rankings: Vec<(String, PathBuf)>,
    /// The collected dataset (annotated).
    pub data: Option<PathBuf>,
    /// Annotation set the verdicts are scored against ["geometric"].
    pub annotations: String,
    /// Predictions tables (`dillo predict`, `dillo critic --out`) on the dataset's test split.
    pub predictions: Vec<PathBuf>,
    /// `dillo libero steer` outputs.
    pub steer: Vec<PathBuf>,
    /// `dillo bridge bench --libero --json` output.
    pub bench: Option<PathBuf>,
}

/// A success rate of one suite.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SuiteSuccess {
    /// Suite (`libero_object`, ...; `all` pools every suite).
    pub suite: String,
    /// The rate with its Wilson interval.
    pub success: SuccessStats,
}

/// One ACT checkpoint's row.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActRow {
    /// Checkpoint label.
    pub label: String,
    /// Checkpoint folder.
    pub policy: PathBuf,
    /// Gradient updates behind it.
    pub train_updates: u64,
    /// Per suite, then `all`.
    pub suites: Vec<SuiteSuccess>,
}

/// The collected data of one suite.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DataRow {
    /// Suite, or `all`.
    pub suite: String,
    /// Episodes.
    pub episodes: usize,
    /// Successful episodes.
    pub successful_episodes: usize,
    /// Decision steps.
    pub tuples: usize,
    /// Share of decision steps the teacher calls Positive.
    pub positive_share: f64,
}

/// Verdict accuracy of one method on one suite's test steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VerdictRow {
    /// Method name in the predictions table.
    pub method: String,
    /// Suite, or `all`.
    pub suite: String,
    /// Steps scored.
    pub n: u64,
    /// Agreement with the teacher.
    pub accuracy: Option<f64>,
    /// Balanced accuracy.
    pub balanced_accuracy: Option<f64>,
    /// ROC-AUC of p(Positive).
    pub roc_auc: Option<f64>,
    /// Share of the teacher's Positive verdicts among these steps.
    pub majority: f64,
}

/// The counterfactual teacher's labels of one suite.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelRow {
    /// Suite, or `all`.
    pub suite: String,
    /// Tasks labelled.
    pub tasks: usize,
    /// Labelled states (groups).
    pub states: usize,
    /// Candidates (labelled tuples).
    pub candidates: usize,
    /// States whose candidates differ in q (the only ones where a choice matters).
    pub states_with_spread: usize,
    /// Mean q over the candidates.
    pub mean_q: f64,
}

/// Steering of one judge on one suite.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SteerRow {
    /// The judge.
    pub judge: String,
    /// Selection rule and fallback.
    pub rule: String,
    /// The suite's paired report.
    pub report: dillo_steer::eval::PairedReport,
}

/// Everything the report shows.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// Scripted experts per suite (kept demonstrations / attempted).
    pub experts: Vec<SuiteSuccess>,
    /// Scripted experts per suite on fixed initial states (`expert_success.py`), one row per file.
    #[serde(default)]
    pub experts_measured: Vec<(String, Vec<SuiteSuccess>)>,
    /// ACT at each periodic evaluation of its training run.
    pub act_training: Vec<ActRow>,
    /// ACT per checkpoint (`dillo libero eval`).
    pub act: Vec<ActRow>,
    /// The collected data per suite.
    pub data: Vec<DataRow>,
    /// Success of each checkpoint over its collection episodes, per suite (`policy_id` of the
    /// rows; the collection's initial states).
    pub collected_success: Vec<(String, Vec<SuiteSuccess>)>,
    /// Verdict accuracy per method and suite.
    pub verdicts: Vec<VerdictRow>,
    /// The counterfactual teacher's labelled states per suite.
    #[serde(default)]
    pub labels: Vec<LabelRow>,
    /// Judges' within-state ranking of labelled candidates: (label, metrics).
    #[serde(default)]
    pub rankings: Vec<(String, dillo_eval::ranking::RankingMetrics)>,
    /// Steering per judge and suite.
    pub steering: Vec<SteerRow>,
    /// The bridge benchmark, as `dillo bridge bench --json` wrote it.
    pub bridge: Option<dillo_bridge::bench::BenchReport>,
    /// The input files, for the record.
    pub sources: Vec<String>,
}

/// How a report's sources name the groups folders its label rows came from.
const GROUPS_SOURCE: &str = "counterfactual groups: ";

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| LiberoError::File {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    serde_json::from_str(&text).map_err(|e| LiberoError::File {
        path: path.to_path_buf(),
        message: format!("not the expected JSON: {e}"),
    })
}

/// Suite rates of `(task, successes, episodes)` triples, then `all`.
fn suite_rates(items: impl IntoIterator<Item = (String, usize, usize)>) -> Vec<SuiteSuccess> {
    let items: Vec<_> = items.into_iter().collect();
    let mut out: Vec<SuiteSuccess> = by_suite(items.iter().map(|(t, s, n)| (t.clone(), (*s, *n))))
        .into_iter()
        .map(|(suite, v)| {
            let (s, n) = v.iter().fold((0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
            SuiteSuccess {
                suite,
                success: success_stats(s, n, 0.0, 0),
            }
        })
        .collect();
    let (s, n) = items.iter().fold((0, 0), |a, b| (a.0 + b.1, a.1 + b.2));
    out.push(SuiteSuccess {
        suite: "all".into(),
        success: success_stats(s, n, 0.0, 0),
    });
    out
}

/// An episode of the collection: (episode id, task, success).
type EpisodeKey = (u64, String, bool);

/// Read every input and compute the tables.
pub fn build(inputs: &ReportInputs) -> Result<Report> {
    let mut r = Report::default();
    if let Some(dir) = &inputs.demos {
        let index: DemoIndex = read_json(&dir.join("demos.json"))?;
        r.experts = suite_rates(index.per_task.iter().cloned());
        r.sources.push(format!("demonstrations: {}", dir.display()));
    }
    if let Some(dir) = &inputs.act_run {
        let path = dir.join("evals.jsonl");
        let text = std::fs::read_to_string(&path).map_err(|e| LiberoError::File {
            path: path.clone(),
            message: e.to_string(),
        })?;
        for (i, line) in text.lines().filter(|l| !l.trim().is_empty()).enumerate() {
            let rec: ActEvalRecord = serde_json::from_str(line).map_err(|e| LiberoError::File {
                path: path.clone(),
                message: format!("line {}: not an evaluation record: {e}", i + 1),
            })?;
            let tasks = rec
                .per_task
                .iter()
                .map(|(t, s)| (t.clone(), s.successes, s.episodes));
            r.act_training.push(ActRow {
                label: "periodic-eval".into(),
                policy: dir.join("evals").join(format!("step-{:09}", rec.updates)),
                train_updates: rec.updates,
                suites: suite_rates(tasks),
            });
        }
        r.sources
            .push(format!("ACT training run: {}", dir.display()));
    }
    for path in &inputs.expert_measurements {
        let file: ExpertMeasurement = read_json(path)?;
        let tasks = file
            .tasks
            .into_iter()
            .filter(|(_, t)| t.has_expert)
            .map(|(name, t)| (name, t.successes, t.episodes));
        r.experts_measured
            .push((file_stem(path), suite_rates(tasks)));
        r.sources.push(format!(
            "scripted experts on fixed states: {}",
            path.display()
        ));
    }
    for path in &inputs.act_eval {
        let file: EvalFile = read_json(path)?;
        for c in &file.results {
            let tasks = c
                .episodes
                .iter()
                .map(|e| (e.task.clone(), e.success as usize, 1));
            r.act.push(ActRow {
                label: format!("{}: {}", file_stem(path), c.policy.display()),
                policy: c.policy.clone(),
                train_updates: c.train_updates,
                suites: suite_rates(tasks),
            });
        }
        r.sources
            .push(format!("ACT evaluation: {}", path.display()));
    }
    if let Some(dir) = &inputs.data {
        let ds = Dataset::open(dir)?;
        let rows = ds.read_all()?;
        let name = if inputs.annotations.is_empty() {
            "geometric"
        } else {
            &inputs.annotations
        };
        let ann = load_annotations(&ds, name)?;
        let task_of: HashMap<(u64, u32), String> = rows
            .iter()
            .map(|s| ((s.episode_id, s.decision_index), s.task.clone()))
            .collect();
        let positive = |k: &(u64, u32)| ann.get(k).is_some_and(|a| a.verdict.is_positive());
        let mut groups: Vec<(String, Vec<&dillo_data::DecisionStep>)> =
            by_suite(rows.iter().map(|s| (s.task.clone(), s)));
        groups.push(("all".into(), rows.iter().collect()));
        // per checkpoint: its episodes as (episode id, task, success)
        let mut policies: Vec<(String, Vec<EpisodeKey>)> = Vec::new();
        for s in &rows {
            let ep = (s.episode_id, s.task.clone(), s.episode_success);
            match policies.iter_mut().find(|(p, _)| *p == s.policy_id) {
                Some((_, eps)) => eps.push(ep),
                None => policies.push((s.policy_id.clone(), vec![ep])),
            }
        }
        for (policy, mut eps) in policies {
            eps.sort_unstable();
            eps.dedup();
            let rates = suite_rates(eps.into_iter().map(|(_, t, ok)| (t, ok as usize, 1)));
            r.collected_success.push((policy, rates));
        }
        for (suite, steps) in &groups {
            let mut episodes: Vec<(u64, bool)> = steps
                .iter()
                .map(|s| (s.episode_id, s.episode_success))
                .collect();
            episodes.sort_unstable();
            episodes.dedup();
            let pos = steps
                .iter()
                .filter(|s| positive(&(s.episode_id, s.decision_index)))
                .count();
            r.data.push(DataRow {
                suite: suite.clone(),
                episodes: episodes.len(),
                successful_episodes: episodes.iter().filter(|e| e.1).count(),
                tuples: steps.len(),
                positive_share: pos as f64 / steps.len().max(1) as f64,
            });
        }
        for path in &inputs.predictions {
            let preds = read_predictions(path)?;
            let mut by_method: Vec<(String, Vec<(String, VerdictSample)>)> = Vec::new();
            for p in preds {
                let key = (p.episode_id, p.decision_index);
                let (Some(predicted), Some(a), Some(task)) =
                    (p.positive, ann.get(&key), task_of.get(&key))
                else {
                    continue;
                };
                let sample = VerdictSample {
                    truth: a.verdict.is_positive(),
                    predicted,
                    p_positive: p.p_positive,
                };
                match by_method.iter_mut().find(|(m, _)| *m == p.method) {
                    Some((_, v)) => v.push((task.clone(), sample)),
                    None => by_method.push((p.method.clone(), vec![(task.clone(), sample)])),
                }
            }
            for (method, samples) in by_method {
                let mut groups = by_suite(samples.iter().cloned());
                groups.push(("all".into(), samples.into_iter().map(|(_, s)| s).collect()));
                for (suite, s) in groups {
                    let m = VerdictMetrics::compute(&s);
                    r.verdicts.push(VerdictRow {
                        method: method.clone(),
                        suite,
                        n: m.n,
                        accuracy: m.accuracy,
                        balanced_accuracy: m.balanced_accuracy,
                        roc_auc: m.roc_auc,
                        majority: m.truth_positive.max(m.truth_negative) as f64 / m.n.max(1) as f64,
                    });
                }
            }
            r.sources.push(format!("predictions: {}", path.display()));
        }
        r.sources
            .push(format!("data: {} (annotations '{name}')", dir.display()));
    }
    if !inputs.groups.is_empty() {
        r.labels = label_rows(&inputs.groups)?;
        for g in &inputs.groups {
            r.sources.push(format!("{GROUPS_SOURCE}{}", g.display()));
        }
    } else if let Some(path) = &inputs.labels_from {
        let old: Report = read_json(path)?;
        if old.labels.is_empty() {
            return Err(LiberoError::File {
                path: path.clone(),
                message: "has no counterfactual label rows to keep".into(),
            });
        }
        r.labels = old.labels;
        r.sources.extend(
            old.sources
                .into_iter()
                .filter(|s| s.starts_with(GROUPS_SOURCE)),
        );
    }
    for (label, path) in &inputs.rankings {
        r.rankings.push((label.clone(), read_json(path)?));
        r.sources
            .push(format!("ranking of {label}: {}", path.display()));
    }
    for path in &inputs.steer {
        let file: SteerFile = read_json(path)?;
        let rule = format!(
            "N = {}, R = {}, {}, fallback {}",
            file.steer.n,
            file.steer.rounds,
            file.steer.selection.name(),
            file.steer.fallback.name()
        );
        for rep in file.reports {
            r.steering.push(SteerRow {
                judge: file.judge.clone(),
                rule: rule.clone(),
                report: rep,
            });
        }
        r.sources.push(format!("steering: {}", path.display()));
    }
    if let Some(path) = &inputs.bench {
        r.bridge = Some(read_json(path)?);
        r.sources
            .push(format!("bridge benchmark: {}", path.display()));
    }
    Ok(r)
}

/// What `bridges/libero/expert_success.py` writes: per task, successes of the expert.
#[derive(Deserialize)]
struct ExpertMeasurement {
    tasks: std::collections::BTreeMap<String, ExpertTask>,
}

#[derive(Deserialize)]
struct ExpertTask {
    has_expert: bool,
    successes: usize,
    episodes: usize,
}

fn file_stem(path: &Path) -> String {
    path.file_stem()
        .map_or_else(String::new, |s| s.to_string_lossy().into_owned())
}

/// Labelled states of one task or suite, summed.
#[derive(Debug, Clone, Copy, Default)]
struct LabelCounts {
    states: usize,
    candidates: usize,
    with_spread: usize,
    q_sum: f64,
}

impl LabelCounts {
    fn add(self, o: LabelCounts) -> LabelCounts {
        LabelCounts {
            states: self.states + o.states,
            candidates: self.candidates + o.candidates,
            with_spread: self.with_spread + o.with_spread,
            q_sum: self.q_sum + o.q_sum,
        }
    }
}

/// The labelled states of `dirs` per suite, then `all`.
fn label_rows(dirs: &[PathBuf]) -> Result<Vec<LabelRow>> {
    use dillo_data::groups::{by_group, GroupsDir};
    let mut per_task: Vec<(String, LabelCounts)> = Vec::new();
    for d in dirs {
        let g = GroupsDir::open(d)?;
        let task = g.info().task.clone();
        let rows = g.read_all()?;
        let mut c = LabelCounts::default();
        for group in by_group(&rows) {
            c = c.add(LabelCounts {
                states: 1,
                candidates: group.len(),
                with_spread: group.iter().any(|r| r.q != group[0].q) as usize,
                q_sum: group.iter().map(|r| r.q).sum(),
            });
        }
        match per_task.iter_mut().find(|(t, _)| *t == task) {
            Some((_, t)) => *t = t.add(c),
            None => per_task.push((task, c)),
        }
    }
    let row = |suite: String, counts: &[LabelCounts]| {
        let sum = counts.iter().fold(LabelCounts::default(), |a, &c| a.add(c));
        LabelRow {
            suite,
            tasks: counts.len(),
            states: sum.states,
            candidates: sum.candidates,
            states_with_spread: sum.with_spread,
            mean_q: sum.q_sum / sum.candidates.max(1) as f64,
        }
    };
    let mut out: Vec<LabelRow> = by_suite(per_task.iter().map(|(t, c)| (t.clone(), *c)))
        .into_iter()
        .map(|(suite, counts)| row(suite, &counts))
        .collect();
    let all: Vec<LabelCounts> = per_task.iter().map(|(_, c)| *c).collect();
    out.push(row("all".into(), &all));
    Ok(out)
}

fn pct(x: f64) -> String {
    format!("{:.1} %", 100.0 * x)
}

fn rate(s: &SuccessStats) -> String {
    format!(
        "{} ({}/{}) [{:.0}, {:.0}]",
        pct(s.rate),
        s.successes,
        s.episodes,
        100.0 * s.wilson_lo,
        100.0 * s.wilson_hi
    )
}

fn opt_pct(x: Option<f64>) -> String {
    x.map_or("-".into(), pct)
}

/// Suite names in order of first appearance across the tables, `all` last.
fn suites_of(r: &Report) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    let names = r
        .experts
        .iter()
        .map(|s| &s.suite)
        .chain(r.act.iter().flat_map(|a| a.suites.iter().map(|s| &s.suite)))
        .chain(
            r.act_training
                .iter()
                .flat_map(|a| a.suites.iter().map(|s| &s.suite)),
        )
        .chain(r.data.iter().map(|d| &d.suite))
        .chain(
            r.experts_measured
                .iter()
                .flat_map(|(_, v)| v.iter().map(|s| &s.suite)),
        )
        .chain(r.steering.iter().map(|s| &s.report.task));
    for n in names {
        if n != "all" && !out.contains(n) {
            out.push(n.clone());
        }
    }
    out.push("all".into());
    out
}

/// The report as markdown.
pub fn to_markdown(r: &Report) -> String {
    let suites = suites_of(r);
    let named: Vec<&str> = suites
        .iter()
        .map(String::as_str)
        .filter(|s| *s != "all")
        .collect();
    let mut md = format!("# DILLO on LIBERO ({})\n\n", named.join(", "));
    md.push_str(
        "Demonstrations are scripted (a privileged expert per task, success-filtered), not LIBERO's \
         human demonstrations. Observations are the adapter's 24-value state, not images. Each \
         stage starts from initial states no earlier stage used: demonstrations from LIBERO's \
         sampler (states 50-79 of its stream) for the per-suite policies, ACT's periodic \
         evaluation from fixed state 10, its held-out evaluation 13-19, collection and \
         counterfactual labels from 20, steering from 35. Intervals are 95 % Wilson.\n\n",
    );
    let header = |first: &str| {
        let mut h = format!("| {first} |");
        let mut sep = String::from("|---|");
        for s in &suites {
            h.push_str(&format!(" {s} |"));
            sep.push_str("---|");
        }
        format!("{h}\n{sep}\n")
    };
    let cells = |get: &dyn Fn(&str) -> Option<String>| {
        suites
            .iter()
            .map(|s| format!(" {} |", get(s).unwrap_or_else(|| "-".into())))
            .collect::<String>()
    };
    let row = |label: String, rates: &[SuiteSuccess]| {
        format!(
            "| {label} |{}\n",
            cells(&|s| rates
                .iter()
                .find(|e| e.suite == s)
                .map(|e| rate(&e.success)))
        )
    };
    if !r.experts.is_empty() {
        md.push_str("## Scripted experts (kept / attempted demonstrations)\n\n");
        md.push_str(&header("expert"));
        md.push_str(&row("scripted".into(), &r.experts));
        md.push('\n');
    }
    if !r.experts_measured.is_empty() {
        md.push_str("## Scripted experts on fixed initial states (`bridges/libero/expert_success.py`; tasks with an expert)\n\n");
        md.push_str(&header("measurement"));
        for (name, rates) in &r.experts_measured {
            md.push_str(&row(name.clone(), rates));
        }
        md.push('\n');
    }
    if !r.act_training.is_empty() {
        md.push_str("## ACT while it trained (periodic evaluations from initial state 10)\n\n");
        md.push_str(&header("updates"));
        for a in &r.act_training {
            md.push_str(&row(a.train_updates.to_string(), &a.suites));
        }
        md.push('\n');
    }
    if !r.act.is_empty() {
        md.push_str("## ACT per checkpoint\n\n");
        md.push_str(&header("checkpoint (updates)"));
        for a in &r.act {
            md.push_str(&row(
                format!("{} ({})", a.label, a.train_updates),
                &a.suites,
            ));
        }
        md.push('\n');
    }
    if !r.collected_success.is_empty() {
        md.push_str("## ACT per checkpoint, on the collection's episodes\n\n");
        md.push_str(&header("checkpoint"));
        for (policy, rates) in &r.collected_success {
            md.push_str(&row(policy.clone(), rates));
        }
        md.push('\n');
    }
    if !r.data.is_empty() {
        md.push_str("## Collected decision steps\n\n");
        md.push_str("| suite | episodes | successful | decision steps | teacher Positive |\n|---|---|---|---|---|\n");
        for d in &r.data {
            md.push_str(&format!(
                "| {} | {} | {} | {} | {} |\n",
                d.suite,
                d.episodes,
                d.successful_episodes,
                d.tuples,
                pct(d.positive_share)
            ));
        }
        md.push('\n');
    }
    if !r.verdicts.is_empty() {
        md.push_str("## Verdicts against the teacher (test split)\n\n");
        md.push_str("| method | suite | steps | accuracy | balanced | ROC-AUC | majority class |\n|---|---|---|---|---|---|---|\n");
        for v in &r.verdicts {
            md.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} |\n",
                v.method,
                v.suite,
                v.n,
                opt_pct(v.accuracy),
                opt_pct(v.balanced_accuracy),
                v.roc_auc.map_or("-".into(), |a| format!("{a:.3}")),
                pct(v.majority)
            ));
        }
        md.push('\n');
    }
    if !r.labels.is_empty() {
        md.push_str("## Counterfactual labels (`dillo libero label`: each candidate executed from the state's snapshot, then the base policy finishes)\n\n");
        md.push_str("| suite | tasks | labelled states | candidates | states with differing q | mean q |\n|---|---|---|---|---|---|\n");
        for l in &r.labels {
            md.push_str(&format!(
                "| {} | {} | {} | {} | {} | {:.3} |\n",
                l.suite, l.tasks, l.states, l.candidates, l.states_with_spread, l.mean_q
            ));
        }
        md.push('\n');
    }
    if !r.rankings.is_empty() {
        md.push_str("## Judges' ranking of the candidates of one state (`dillo counterfactual eval-critic`)\n\n");
        md.push_str(&dillo_eval::ranking::ranking_table(&r.rankings));
        md.push('\n');
    }
    if !r.steering.is_empty() {
        md.push_str("## Steering (paired episodes: base vs steered)\n\n");
        md.push_str("| judge | rule | suite | base | steered | steered-only / base-only | McNemar p | decision p50 ms |\n|---|---|---|---|---|---|---|---|\n");
        for s in &r.steering {
            let p = &s.report;
            let arm = |a: &dillo_steer::eval::ArmReport| {
                format!(
                    "{} ({}/{}) [{:.0}, {:.0}]",
                    pct(a.rate),
                    a.successes,
                    a.episodes,
                    100.0 * a.wilson_lo,
                    100.0 * a.wilson_hi
                )
            };
            md.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} / {} | {:.2} | {:.1} |\n",
                s.judge,
                s.rule,
                p.task,
                arm(&p.base),
                arm(&p.steered),
                p.steered_only,
                p.base_only,
                p.mcnemar_p,
                p.decision_ms.p50
            ));
        }
        md.push('\n');
        let with_controls: Vec<&SteerRow> = r
            .steering
            .iter()
            .filter(|s| !s.report.controls.is_empty())
            .collect();
        if !with_controls.is_empty() {
            md.push_str("Judge-free controls on the same episodes and draws (steered against each: McNemar p):\n\n| judge | suite | control | success | steered vs control p |\n|---|---|---|---|---|\n");
            for s in with_controls {
                for (name, c) in &s.report.controls {
                    md.push_str(&format!(
                        "| {} | {} | {name} | {} ({}/{}) | {:.2} |\n",
                        s.judge,
                        s.report.task,
                        pct(c.arm.rate),
                        c.arm.successes,
                        c.arm.episodes,
                        c.steered_vs_p
                    ));
                }
            }
            md.push('\n');
        }
    }
    if let Some(b) = &r.bridge {
        md.push_str(&format!(
            "## The bridge\n\nOn `{}`, {} zero-action steps each way: {:.3} ms a step through the \
             bridge, {:.3} ms stepping inside the Python process, so {:.3} ms of overhead a step \
             ({:.1} %).\n\n",
            b.task,
            b.steps,
            b.bridged_ms_per_step,
            b.in_process_ms_per_step,
            b.overhead_ms_per_step,
            100.0 * b.overhead_ms_per_step / b.in_process_ms_per_step
        ));
    }
    md.push_str("## Sources\n\n");
    for s in &r.sources {
        md.push_str(&format!("- {s}\n"));
    }
    md
}
