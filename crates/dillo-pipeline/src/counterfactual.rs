//! The counterfactual stages after labelling: a critic, or a student's verdict, trained on
//! candidate groups, and their ranking metrics on held-out groups.
use std::path::{Path, PathBuf};

use dillo_data::groups::{by_group, GroupsDir};
use dillo_eval::ranking::{ranking_metrics, RankedGroup, RankingMetrics};
use dillo_model::critic::{GroupTrainConfig, MlpCritic, QGroup};
use dillo_model::student::EvalOptions;
use dillo_model::student_groups::{
    normalizer_for_groups, train_on_groups, GroupStep, StudentGroupConfig,
};
use dillo_model::{Student, StudentConfig, VerdictMode};

use crate::{PipelineError, Result};

/// The states of one or more groups folders, as training groups.
pub fn load_groups(dirs: &[&Path]) -> Result<Vec<QGroup>> {
    Ok(read_groups(dirs)?.1)
}

/// The states of `dirs` and the task of each folder, read in one pass (every folder's latent and
/// chunk sizes must match the first's).
fn read_groups(dirs: &[&Path]) -> Result<(Vec<String>, Vec<QGroup>)> {
    let mut out = Vec::new();
    let mut tasks = Vec::with_capacity(dirs.len());
    let mut dims = None;
    for d in dirs {
        let g = GroupsDir::open(d).map_err(|e| PipelineError::artifact(d, e))?;
        let these = (g.info().latent_dim, g.info().chunk_dim);
        if *dims.get_or_insert(these) != these {
            return Err(PipelineError::artifact(
                d,
                format!("latent/chunk sizes {these:?} differ from the first folder's {dims:?}"),
            ));
        }
        tasks.push(g.info().task.clone());
        let rows = g.read_all().map_err(|e| PipelineError::artifact(d, e))?;
        for group in by_group(&rows) {
            out.push(QGroup {
                latent: group[0].latent.clone(),
                chunks: group.iter().map(|r| r.chunk.clone()).collect(),
                q: group.iter().map(|r| r.q).collect(),
                steps_to_success: group.iter().map(|r| r.mean_steps_to_success).collect(),
            });
        }
    }
    Ok((tasks, out))
}

/// The groups of `dirs` with their one task (a student is trained and scored on one task's prompt).
fn read_one_task_groups(dirs: &[&Path]) -> Result<(String, Vec<QGroup>)> {
    let (tasks, groups) = read_groups(dirs)?;
    let Some(first) = tasks.first() else {
        return Err(PipelineError::stage("groups", "no groups folder given"));
    };
    if let Some((d, t)) = dirs.iter().zip(&tasks).find(|(_, t)| *t != first) {
        return Err(PipelineError::artifact(
            d,
            format!("task {t}, the first folder's is {first}: train one task at a time"),
        ));
    }
    Ok((first.clone(), groups))
}

/// Train a critic on the groups of `train` and save it to `out`; returns it with its final loss and
/// its ranking metrics on those same training groups (read once).
pub fn train_critic(
    train: &[&Path],
    cfg: &GroupTrainConfig,
    out: &Path,
) -> Result<(MlpCritic, f64, RankingMetrics)> {
    let groups = load_groups(train)?;
    let (critic, loss) = MlpCritic::train_on_groups(&groups, cfg)
        .map_err(|e| PipelineError::stage("train critic", e))?;
    critic
        .save(out)
        .map_err(|e| PipelineError::artifact(out, e))?;
    let metrics = rank_groups(&groups, |g| critic.p_positive(&g.latent, &g.chunks))?;
    Ok((critic, loss, metrics))
}

/// Within-state AUC, regret and calibration of `critic` on the groups of `dirs`.
pub fn evaluate_critic(critic: &MlpCritic, dirs: &[&Path]) -> Result<RankingMetrics> {
    rank_groups(&load_groups(dirs)?, |g| {
        critic.p_positive(&g.latent, &g.chunks)
    })
}

/// Where a student trained on groups starts.
#[derive(Debug, Clone)]
pub enum StudentStart {
    /// A saved student (its projectors, adapters and normaliser; a head is kept only when the
    /// verdict mode stays `head`).
    From(PathBuf),
    /// A fresh student on the cached Gemma-3 270M, its normaliser fitted on the groups.
    Fresh,
}

/// Train a student's verdict (`head` or `token-first`) on the groups of `train` (one task) and save
/// it to `out`; returns it with its final loss and its ranking metrics on the training groups.
pub fn train_student(
    train: &[&Path],
    start: &StudentStart,
    verdict: VerdictMode,
    cfg: &StudentGroupConfig,
    out: &Path,
    on_step: impl FnMut(&GroupStep),
) -> Result<(Student, f64, RankingMetrics)> {
    let (task, groups) = read_one_task_groups(train)?;
    let started = std::time::Instant::now();
    let mut student = match start {
        StudentStart::From(dir) => {
            let meta = Student::read_meta(dir).map_err(|e| PipelineError::artifact(dir, e))?;
            Student::load_as(
                dir,
                crate::demo::backbone_for(&meta.student.backbone)?,
                Some(verdict),
            )
            .map_err(|e| PipelineError::artifact(dir, e))?
        }
        StudentStart::Fresh => {
            let norm = normalizer_for_groups(&groups)
                .map_err(|e| PipelineError::stage("train student", e))?;
            let cfg = StudentConfig {
                verdict,
                ..StudentConfig::default()
            };
            Student::new(crate::demo::backbone_for("")?, cfg, norm, Vec::new())
                .map_err(|e| PipelineError::stage("train student", e))?
        }
    };
    let loss = train_on_groups(&mut student, &task, &groups, cfg, on_step)
        .map_err(|e| PipelineError::stage("train student", e))?;
    let record = GroupStudentRecord {
        trained_on: GROUP_STUDENT_DATA.to_string(),
        groups: train.iter().map(|p| p.display().to_string()).collect(),
        states: groups.len(),
        start: match start {
            StudentStart::From(d) => d.display().to_string(),
            StudentStart::Fresh => "fresh".to_string(),
        },
        epochs: cfg.epochs,
        lr: cfg.lr,
        rank_weight: cfg.loss.rank_weight,
        q_weight: cfg.loss.q_weight,
        discount: cfg.loss.discount,
        wall_s: started.elapsed().as_secs_f64(),
    };
    let provenance = serde_json::to_value(&record).expect("the record serialises");
    student
        .save(out, provenance)
        .map_err(|e| PipelineError::artifact(out, e))?;
    let metrics = evaluate_student_groups(&student, &task, &groups)?;
    Ok((student, loss, metrics))
}

/// What [`GroupStudentRecord::trained_on`] says of every student trained on groups.
pub const GROUP_STUDENT_DATA: &str = "candidate groups (counterfactual q)";

/// The provenance a student trained on candidate groups saves with it (`config.json`'s
/// `provenance`): what `dillo counterfactual ship --student` records in a manifest.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GroupStudentRecord {
    /// Always [`GROUP_STUDENT_DATA`].
    pub trained_on: String,
    /// The groups folders it was trained on.
    pub groups: Vec<String>,
    /// Labelled states (groups) in them.
    pub states: usize,
    /// The checkpoint it started from, or `fresh`.
    pub start: String,
    pub epochs: usize,
    pub lr: f64,
    pub rank_weight: f64,
    pub q_weight: f64,
    /// Discount on the steps to success in the soft targets.
    pub discount: f64,
    /// Training wall time, seconds.
    pub wall_s: f64,
}

impl GroupStudentRecord {
    /// The record in a student's saved provenance, when `train_student` wrote it.
    pub fn of(provenance: &serde_json::Value) -> Option<Self> {
        serde_json::from_value::<Self>(provenance.clone())
            .ok()
            .filter(|r| r.trained_on == GROUP_STUDENT_DATA)
    }
}

/// Within-state AUC, regret and calibration of a student's p on the groups of `dirs`.
pub fn evaluate_student(student: &Student, dirs: &[&Path]) -> Result<RankingMetrics> {
    let (task, groups) = read_one_task_groups(dirs)?;
    evaluate_student_groups(student, &task, &groups)
}

fn evaluate_student_groups(
    student: &Student,
    task: &str,
    groups: &[QGroup],
) -> Result<RankingMetrics> {
    let opts = EvalOptions::default();
    rank_groups(groups, |g| {
        Ok(student
            .evaluate(task, &g.latent, &g.chunks, &opts)?
            .iter()
            .map(|p| p.p_positive)
            .collect())
    })
}

/// Ranking metrics of the probabilities `score` gives each group's candidates.
fn rank_groups(
    groups: &[QGroup],
    score: impl Fn(&QGroup) -> dillo_model::Result<Vec<f64>>,
) -> Result<RankingMetrics> {
    let mut ranked = Vec::with_capacity(groups.len());
    for g in groups {
        let p = score(g).map_err(|e| PipelineError::stage("evaluate judge", e))?;
        ranked.push(RankedGroup { p, q: g.q.clone() });
    }
    Ok(ranking_metrics(&ranked))
}

/// One steering evaluation for [`steering_table`]: its label (e.g. the variant set) and the report
/// `dillo steer eval` wrote.
#[derive(Debug, Clone)]
pub struct SteeringRun {
    pub label: String,
    pub judge: String,
    pub report: dillo_steer::eval::PairedReport,
}

/// Read a `dillo steer eval` JSON file (`{"judge": ..., "report": PairedReport}`).
pub fn read_steering(label: &str, path: &Path) -> Result<SteeringRun> {
    let f = dillo_steer::eval::SteerRunFile::read(path)
        .map_err(|e| PipelineError::artifact(path, e))?;
    Ok(SteeringRun {
        label: label.into(),
        judge: f.judge,
        report: f.report,
    })
}

pub(crate) fn pct_ci(a: &dillo_steer::eval::ArmReport) -> String {
    format!(
        "{:.1} % [{:.1}, {:.1}] ({}/{})",
        100.0 * a.rate,
        100.0 * a.wilson_lo,
        100.0 * a.wilson_hi,
        a.successes,
        a.episodes
    )
}

/// The markdown table of several steering runs: base, steered (gain, exact McNemar p), then every
/// control with the p of steered against it; each run's arms share its episodes and streams.
pub fn steering_table(runs: &[SteeringRun]) -> String {
    let mut s = String::from(
        "| task | variants | judge | base | steered | gain, steered-only / base-only, p | control: success (steered vs control: p) |\n|---|---|---|---|---|---|---|\n",
    );
    for r in runs {
        let p = &r.report;
        let controls: Vec<String> = p
            .controls
            .iter()
            .map(|(name, c)| {
                format!(
                    "{name} {:.1} % [{:.1}, {:.1}] ({:.1e})",
                    100.0 * c.arm.rate,
                    100.0 * c.arm.wilson_lo,
                    100.0 * c.arm.wilson_hi,
                    c.steered_vs_p
                )
            })
            .collect();
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {:+.1} pp, {} / {}, {:.1e} | {} |\n",
            p.task,
            r.label,
            r.judge,
            pct_ci(&p.base),
            pct_ci(&p.steered),
            100.0 * (p.steered.rate - p.base.rate),
            p.steered_only,
            p.base_only,
            p.mcnemar_p,
            if controls.is_empty() {
                "–".to_string()
            } else {
                controls.join("; ")
            }
        ));
    }
    s
}

/// Success with Wilson intervals of every run's base, steered and control arms, grouped by run
/// label (e.g. `N=5`), as an SVG bar chart.
pub fn steering_svg(title: &str, runs: &[SteeringRun]) -> Result<String> {
    use dillo_eval::plots::{interval_bars_svg, IntervalBar};
    let mut bars = Vec::new();
    for r in runs {
        let mut push = |series: &str, a: &dillo_steer::eval::ArmReport| {
            bars.push(IntervalBar {
                group: r.label.clone(),
                series: series.to_string(),
                value: a.rate,
                lo: a.wilson_lo,
                hi: a.wilson_hi,
            })
        };
        push("base", &r.report.base);
        push("steered", &r.report.steered);
        for (name, c) in &r.report.controls {
            push(name, &c.arm);
        }
    }
    interval_bars_svg(title, "success rate (Wilson 95 %)", &bars)
        .map_err(|e| PipelineError::stage("plot", e.to_string()))
}
