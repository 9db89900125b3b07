//! `dillo libero report`.
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use dillo_libero::report::{self, ReportInputs};

#[derive(Args)]
pub(super) struct ReportArgs {
    /// Demonstration folder (`dillo bridge demos`).
    #[arg(long)]
    demos: Option<PathBuf>,
    /// ACT training folder (its periodic evaluations, `OUT/evals.jsonl`).
    #[arg(long)]
    act_run: Option<PathBuf>,
    /// `dillo libero eval` outputs over the ACT checkpoints (comma-separated; each row is named by
    /// its file and checkpoint).
    #[arg(long, value_delimiter = ',')]
    act_eval: Vec<PathBuf>,
    /// `bridges/libero/expert_success.py` outputs: the experts on fixed initial states
    /// (comma-separated).
    #[arg(long, value_delimiter = ',')]
    experts: Vec<PathBuf>,
    /// Counterfactual groups folders (`dillo libero label`; comma-separated).
    #[arg(long, value_delimiter = ',')]
    groups: Vec<PathBuf>,
    /// Without --groups: keep the label rows of this earlier report.json (the groups folders
    /// live in runs/, which this machine may not have).
    #[arg(long, conflicts_with = "groups")]
    labels_from: Option<PathBuf>,
    /// `LABEL=PATH` of a `dillo counterfactual eval-critic --out` file (repeatable).
    #[arg(long = "ranking")]
    rankings: Vec<String>,
    /// The collected, annotated dataset.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Annotation set verdicts are scored against.
    #[arg(long, default_value = "geometric")]
    annotations: String,
    /// Predictions tables on the dataset's test split (comma-separated).
    #[arg(long, value_delimiter = ',')]
    predictions: Vec<PathBuf>,
    /// `dillo libero steer` outputs (comma-separated).
    #[arg(long, value_delimiter = ',')]
    steer: Vec<PathBuf>,
    /// `dillo bridge bench --libero --json` output.
    #[arg(long)]
    bench: Option<PathBuf>,
    /// Output folder: report.md and report.json.
    #[arg(long)]
    out: PathBuf,
}

pub(super) fn run(a: ReportArgs) -> Result<()> {
    if a.data.is_none() && !a.predictions.is_empty() {
        bail!("--predictions are scored against --data's annotations: give --data too");
    }
    let rankings = a
        .rankings
        .iter()
        .map(|r| crate::label_and_path("--ranking", r))
        .collect::<Result<Vec<_>>>()?;
    let inputs = ReportInputs {
        demos: a.demos,
        act_run: a.act_run,
        act_eval: a.act_eval,
        expert_measurements: a.experts,
        groups: a.groups,
        labels_from: a.labels_from,
        rankings,
        data: a.data,
        annotations: a.annotations,
        predictions: a.predictions,
        steer: a.steer,
        bench: a.bench,
    };
    let report = report::build(&inputs)?;
    let md = report::to_markdown(&report);
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    crate::write_atomic(&a.out.join("report.md"), md.as_bytes())?;
    crate::write_json_atomically(&a.out.join("report.json"), &serde_json::to_value(&report)?)?;
    println!("{md}");
    println!("-> {}", a.out.join("report.md").display());
    Ok(())
}
