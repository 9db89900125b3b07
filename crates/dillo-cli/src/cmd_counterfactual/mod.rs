//! `dillo counterfactual`: label candidate groups with the counterfactual teacher (q under the base
//! policy), merge shards, train and score a critic on them. One file per stage: [`label`],
//! [`value`] (the value-model variant), [`train`] (critic and student on groups).
use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::{Args, Subcommand};
use dillo_model::critic::MlpCritic;
use dillo_sim::Task;
use dillo_teacher::labelling::merge;

pub(crate) mod label;
mod train;
mod value;

use label::LabelArgs;
use train::{TrainCriticArgs, TrainStudentArgs};
use value::{CueTableArgs, CuesArgs, FitValueArgs, ValueLabelArgs};

#[derive(Args)]
pub struct CounterfactualArgs {
    #[command(subcommand)]
    command: CfCommand,
}

#[derive(Subcommand)]
enum CfCommand {
    /// Roll out the base policy and label the N candidates of its states with q (success fraction of
    /// M base-policy finishes after each candidate). Resumable; parallel with --workers; one part of
    /// a bigger run with --shard i/n or a Slurm / Kubernetes array index.
    Label(LabelArgs),
    /// Join the groups folders of one run's shards into one folder.
    Merge(MergeArgs),
    /// Train the MLP critic on candidate groups (soft-target BCE on q + within-state ranking).
    TrainCritic(TrainCriticArgs),
    /// Train the student's verdict (head, or the token-first verdict over the task prompt) on
    /// candidate groups with the critic's loss; steer with it by `dillo steer eval --student OUT
    /// --selection argmax`.
    TrainStudent(TrainStudentArgs),
    /// Within-state AUC, regret and calibration of a saved critic (or student) on candidate groups.
    EvalCritic(EvalCriticArgs),
    /// The cheap variant of the teacher: fit V(privileged state) on the base policy's own episode
    /// outcomes (a critic over the state's features), scored on other variants; steer with it by
    /// `dillo steer eval --controls value-oracle --value-model OUT`.
    FitValue(FitValueArgs),
    /// Label a groups folder's states with a value model instead of rollouts: its base episodes
    /// are replayed, each candidate simulated for its chunk only and scored by V; the copy at OUT
    /// trains a critic like any groups folder.
    ValueLabel(ValueLabelArgs),
    /// Which describable quantities of a candidate's outcome (distance of the fingers to the
    /// object, its height, the gripper, the object's distance to its target, ...) rank the
    /// candidates of one state by q: labelled states replayed, each cue's within-state AUC, also
    /// at the resolution of words.
    Cues(CuesArgs),
    /// The markdown table of `cues` reports.
    CueTable(CueTableArgs),
    /// Add a trained critic (`shipped/<task>/critic`) or a student trained on groups
    /// (`shipped/<task>/student`, f16) to a shipped folder, listed in its manifest.
    Ship(ShipArgs),
    /// The markdown table of steering runs (`dillo steer eval` JSON files), arms and controls.
    Report(ReportArgs),
    /// The markdown table of judges' ranking metrics (`eval-critic --out` JSON files).
    ScoreTable(ScoreTableArgs),
    /// The paper's ablation table: judges steered on the same paired episodes (`steer eval`
    /// JSON files), each against the base and the first judge, with their ranking metrics.
    AblationTable(AblationTableArgs),
}

#[derive(Args)]
struct AblationTableArgs {
    /// `JUDGE=PATH` of each judge's steering JSON, all on the same episodes; the first is the
    /// one the others are compared with.
    #[arg(long = "run", required = true)]
    runs: Vec<String>,
    /// `JUDGE=PATH` of an `eval-critic --out` JSON for a judge named by `--run` (optional).
    #[arg(long = "score")]
    scores: Vec<String>,
    /// Markdown output (written atomically); printed too.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct ReportArgs {
    /// `LABEL=PATH` of each steering JSON (the label names its variant set).
    #[arg(long = "run", required = true)]
    runs: Vec<String>,
    /// Markdown output (written atomically); printed too.
    #[arg(long)]
    out: PathBuf,
    /// Also draw the runs' arms as an SVG bar chart here (groups: the labels).
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Title of the plot.
    #[arg(long, default_value = "steering")]
    title: String,
}

#[derive(Args)]
struct ScoreTableArgs {
    /// `LABEL=PATH` of each `eval-critic` JSON (the label names the judge and its states).
    #[arg(long = "score", required = true)]
    scores: Vec<String>,
    /// Markdown output (written atomically); printed too.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct ShipArgs {
    /// Task.
    #[arg(long)]
    task: Task,
    /// The critic folder written by `train-critic`.
    #[arg(long, required_unless_present = "student", conflicts_with = "student")]
    critic: Option<PathBuf>,
    /// Or the student folder written by `train-student` (its data and wall time come from the
    /// record saved with it).
    #[arg(long)]
    student: Option<PathBuf>,
    /// The command that trained it (recorded in the manifest).
    #[arg(long)]
    command: String,
    /// What the critic was trained on (recorded in the manifest; required with --critic).
    #[arg(long, conflicts_with = "student")]
    data: Option<String>,
    /// The critic's training wall time in seconds (recorded in the manifest; required with
    /// --critic).
    #[arg(long, conflicts_with = "student")]
    wall_s: Option<f64>,
    /// The shipped folder (default shipped/<task>).
    #[arg(long)]
    shipped: Option<PathBuf>,
    /// Candidates per decision chosen for steering with this critic on validation variants,
    /// recorded in its config.json: `dillo steer eval` and `dillo demo` take it when `--n` is not
    /// given (default: none recorded; they use 10 with argmax).
    #[arg(long, conflicts_with = "student")]
    candidates: Option<usize>,
}

#[derive(Args)]
struct MergeArgs {
    /// The shards' groups folders.
    #[arg(required = true)]
    parts: Vec<PathBuf>,
    /// The merged folder.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct EvalCriticArgs {
    /// A critic saved by `train-critic`.
    #[arg(long, required_unless_present = "student", conflicts_with = "student")]
    critic: Option<PathBuf>,
    /// Or a student saved by `train-student` (or any student: its p is scored against q).
    #[arg(long)]
    student: Option<PathBuf>,
    /// Groups folders to score on.
    #[arg(long, required = true, value_delimiter = ',')]
    groups: Vec<PathBuf>,
    /// Write the metrics as JSON here.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(a: CounterfactualArgs) -> Result<()> {
    match a.command {
        CfCommand::Label(a) => label::run_label(a),
        CfCommand::Merge(a) => {
            let parts: Vec<&std::path::Path> = a.parts.iter().map(PathBuf::as_path).collect();
            let units = merge(&parts, &a.out)?;
            println!("{units} units -> {}", a.out.display());
            Ok(())
        }
        CfCommand::TrainCritic(a) => train::run_train(a),
        CfCommand::FitValue(a) => value::run_fit_value(a),
        CfCommand::ValueLabel(a) => value::run_value_label(a),
        CfCommand::Cues(a) => value::run_cues(a),
        CfCommand::CueTable(a) => value::run_cue_table(a),
        CfCommand::Report(a) => {
            let mut runs = Vec::new();
            for r in &a.runs {
                let (label, path) = crate::label_and_path("--run", r)?;
                runs.push(dillo_pipeline::counterfactual::read_steering(
                    &label, &path,
                )?);
            }
            let table = dillo_pipeline::counterfactual::steering_table(&runs);
            print!("{table}");
            if let Some(p) = &a.plot {
                let svg = dillo_pipeline::counterfactual::steering_svg(&a.title, &runs)?;
                crate::write_atomic(p, svg.as_bytes())?;
            }
            crate::write_atomic(&a.out, table.as_bytes())
        }
        CfCommand::Ship(a) => ship(a),
        CfCommand::ScoreTable(a) => {
            let mut rows = Vec::new();
            for r in &a.scores {
                let (label, path) = crate::label_and_path("--score", r)?;
                let m: dillo_eval::ranking::RankingMetrics =
                    crate::read_json_file(&path, "an eval-critic report")?;
                rows.push((label, m));
            }
            let table = dillo_eval::ranking::ranking_table(&rows);
            print!("{table}");
            crate::write_atomic(&a.out, table.as_bytes())
        }
        CfCommand::AblationTable(a) => ablation_table(a),
        CfCommand::TrainStudent(a) => train::run_train_student(a),
        CfCommand::EvalCritic(a) => {
            let dirs: Vec<&std::path::Path> = a.groups.iter().map(PathBuf::as_path).collect();
            let m = match (&a.critic, &a.student) {
                (Some(c), _) => {
                    dillo_pipeline::counterfactual::evaluate_critic(&MlpCritic::load(c)?, &dirs)?
                }
                (None, Some(s)) => {
                    dillo_lm::set_threads(dillo_lm::load::threads_from_env(2));
                    let student = dillo_pipeline::demo::load_saved_student(s)?;
                    dillo_pipeline::counterfactual::evaluate_student(&student, &dirs)?
                }
                (None, None) => bail!("name --critic or --student"),
            };
            println!("{m}");
            if let Some(out) = &a.out {
                crate::write_json_atomically(out, &serde_json::to_value(&m)?)?;
            }
            Ok(())
        }
    }
}

fn ablation_table(a: AblationTableArgs) -> Result<()> {
    let mut scores = std::collections::BTreeMap::new();
    for r in &a.scores {
        let (label, path) = crate::label_and_path("--score", r)?;
        let m: dillo_eval::ranking::RankingMetrics =
            crate::read_json_file(&path, "an eval-critic report")?;
        scores.insert(label, m);
    }
    let mut arms = Vec::new();
    for r in &a.runs {
        let (label, path) = crate::label_and_path("--run", r)?;
        let run = dillo_pipeline::counterfactual::read_steering(&label, &path)?;
        let score = scores.remove(&label);
        arms.push(dillo_pipeline::ablation::AblationArm { label, run, score });
    }
    if let Some(label) = scores.keys().next() {
        bail!("--score {label}=...: no --run names the judge {label:?}");
    }
    let table = dillo_pipeline::ablation::ablation_table(&arms)?;
    print!("{table}");
    crate::write_atomic(&a.out, table.as_bytes())
}

fn ship(a: ShipArgs) -> Result<()> {
    use dillo_pipeline::manifest;
    let shipped = a
        .shipped
        .unwrap_or_else(|| PathBuf::from("shipped").join(a.task.name()));
    let m = match (a.critic, a.student) {
        (Some(critic), _) => {
            let (Some(data), Some(wall_s)) = (a.data, a.wall_s) else {
                bail!("--critic needs --data and --wall-s (recorded in the manifest)");
            };
            let provenance = manifest::Provenance {
                command: a.command,
                commit: dillo_pipeline::commands::git_commit(),
                data,
                wall_s,
                source: critic.display().to_string(),
            };
            manifest::ship_critic(&shipped, &critic, a.candidates, provenance)?
        }
        (None, Some(student)) => manifest::ship_student(&shipped, &student, a.command)?,
        (None, None) => bail!("name --critic or --student"),
    };
    println!("{} files verified in {}", m.files.len(), shipped.display());
    Ok(())
}

/// A progress callback `(done, total)` that moves `pb`.
pub(super) fn follow(pb: &indicatif::ProgressBar) -> impl Fn(usize, usize) + Sync + '_ {
    move |done, total| {
        pb.set_length(total as u64);
        pb.set_position(done as u64);
    }
}
