//! `dillo eval`: evaluation (the report of a dataset split; description parsing into slots).
//!
//! `dillo eval --data DIR [--student S] [--predictions FILE ...] [--steer FILE.json ...]` is
//! `dillo eval report ...`.
use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use dillo_data::{read_predictions, Dataset, PredictionRow, Split};
use dillo_eval::{g_parse, write_report, ParseMode, ReportMetrics, SteerSummary, Truth};

use crate::cmd_model::{predict, PredictArgs};

/// Evaluation: the report of a split (fidelity, verdicts, steering), description parsing.
#[derive(Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct EvalArgs {
    #[command(subcommand)]
    command: Option<EvalCommand>,
    /// Without a subcommand: the arguments of `dillo eval report`.
    #[command(flatten)]
    report: ReportArgs,
}

#[derive(Subcommand)]
enum EvalCommand {
    /// The evaluation report of a dataset split: T2O / T2T fidelity per method (both g_parse
    /// modes), verdict metrics against the teacher, steering; writes report.md, metrics.json and
    /// SVG plots.
    Report(ReportArgs),
    /// Parse a description into the T2O/T2T slots; prints one JSON line
    /// {"robot":{"x","y","z","gripper","approach"},"object":{"x","y","z","target"}}, null where unmentioned.
    Parse(ParseArgs),
    /// Text-observation Zero-Shot / Few-Shot / Few-Shot Captioning baselines on the Gemma backbone
    /// (the appendix prompts); one predictions table per method.
    Baselines(crate::cmd_eval_llm::BaselinesArgs),
    /// The human validation study's tables from `dillo review`'s ratings: each method's verdict
    /// agreement with the raters (Wilson interval), its fact scores, Cohen's kappa between raters.
    Human(HumanArgs),
    /// LLM-judge fact recall of predictions against the teacher's descriptions, and the AI
    /// preference study, through an OpenAI-compatible server.
    Judge(crate::cmd_eval_llm::JudgeArgs),
}

#[derive(Args)]
struct HumanArgs {
    /// The ratings log (`ratings.jsonl`) or the study folder holding it.
    #[arg(long)]
    ratings: PathBuf,
    /// Seed of the kappa bootstrap.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Also write the tables (markdown) and the numbers (JSON, beside it).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// The ratings of a log file or a study folder.
fn read_human(path: &std::path::Path, seed: u64) -> Result<dillo_eval::human::HumanReport> {
    let log = if path.is_dir() {
        path.join("ratings.jsonl")
    } else {
        path.to_path_buf()
    };
    let ratings = dillo_data::ratings::read_ratings_log(&log, |torn| {
        eprintln!(
            "warning: {}: a torn last line ({} bytes) is left out",
            log.display(),
            torn.len()
        )
    })
    .with_context(|| format!("reading the ratings {}", log.display()))?;
    if ratings.is_empty() {
        bail!("{}: no ratings yet", log.display());
    }
    Ok(dillo_eval::human::HumanReport::compute(&ratings, seed))
}

fn run_human(a: HumanArgs) -> Result<()> {
    let report = read_human(&a.ratings, a.seed)?;
    let md = report.to_markdown();
    print!("{md}");
    if let Some(out) = a.out {
        crate::write_atomic(&out, md.as_bytes())?;
        let json = out.with_extension("json");
        crate::write_atomic(&json, serde_json::to_string_pretty(&report)?.as_bytes())?;
        println!("tables -> {}, numbers -> {}", out.display(), json.display());
    }
    Ok(())
}

#[derive(Args)]
struct ParseArgs {
    /// Parser: `reference` (the paper's, traps included) or `improved` (traps fixed).
    #[arg(long, value_enum, default_value_t = ModeArg::Improved)]
    mode: ModeArg,
    /// The description (several arguments are joined with spaces).
    #[arg(required = true, num_args = 1..)]
    text: Vec<String>,
}

#[derive(Clone, Copy, ValueEnum)]
enum ModeArg {
    Reference,
    Improved,
}

impl From<ModeArg> for ParseMode {
    fn from(m: ModeArg) -> Self {
        match m {
            ModeArg::Reference => ParseMode::Reference,
            ModeArg::Improved => ParseMode::Improved,
        }
    }
}

#[derive(Args)]
struct ReportArgs {
    /// Dataset folder (privileged states for f_extract, teacher annotations).
    #[arg(long, required = true)]
    data: Option<PathBuf>,
    /// Split: test, train or all.
    #[arg(long, default_value = "test")]
    split: String,
    /// Annotation set with the teacher's descriptions and verdicts (`none`: no T2T, no verdicts).
    #[arg(long, default_value = "geometric")]
    annotations: String,
    /// A predictions table (Parquet; its `method` column names the methods). Repeatable.
    #[arg(long)]
    predictions: Vec<PathBuf>,
    /// Run this student checkpoint first (`dillo predict --describe`) and add its predictions
    /// (written to OUT/predictions-dillo.parquet).
    #[arg(long)]
    student: Option<PathBuf>,
    /// With --student: verdicts only, no descriptions (faster; no student fidelity).
    #[arg(long)]
    no_describe: bool,
    /// With --student: at most this many decision steps (0 = all).
    #[arg(long, default_value_t = 0)]
    limit: usize,
    /// A `dillo steer eval` result (JSON). Repeatable.
    #[arg(long)]
    steer: Vec<PathBuf>,
    /// Ratings of the human validation study (`dillo review --study`'s ratings.jsonl or its
    /// folder): adds the agreement tables to the report.
    #[arg(long)]
    human: Option<PathBuf>,
    /// Output folder (default results/<task>/).
    #[arg(long)]
    out: Option<PathBuf>,
}

fn run_report(a: ReportArgs) -> Result<()> {
    let data = a.data.context("--data DIR is required")?;
    let split = match a.split.as_str() {
        "all" => None,
        s => Some(s.parse::<Split>()?),
    };
    let annotations = (a.annotations != "none").then_some(a.annotations.as_str());
    if a.predictions.is_empty() && a.student.is_none() {
        bail!("nothing to evaluate: pass --predictions FILE (repeatable) and/or --student DIR");
    }
    let ds = Dataset::open(&data)?;
    let truth = Truth::load(&ds, split, annotations)?;
    let out = a.out.unwrap_or_else(|| {
        let tasks: std::collections::BTreeSet<&str> =
            truth.rows.values().map(|r| r.task.as_str()).collect();
        PathBuf::from("results").join(tasks.into_iter().collect::<Vec<_>>().join("+"))
    });
    let mut files = a.predictions.clone();
    if let Some(student) = a.student {
        std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
        let path = out.join("predictions-dillo.parquet");
        let (accuracy, n) = predict(&PredictArgs {
            student,
            data: data.clone(),
            split: a.split.clone(),
            annotations: annotations.unwrap_or("geometric").to_string(),
            describe: !a.no_describe,
            limit: a.limit,
            method: "dillo".into(),
            out: path.clone(),
        })?;
        println!(
            "student: {n} predictions, verdict accuracy {accuracy:.3} -> {}",
            path.display()
        );
        files.push(path);
    }
    let mut rows: Vec<PredictionRow> = Vec::new();
    let mut origin: BTreeMap<String, PathBuf> = BTreeMap::new();
    for f in &files {
        let table = read_predictions(f)?;
        if table.is_empty() {
            bail!("{}: the predictions table has no rows", f.display());
        }
        for m in table.iter().map(|r| &r.method) {
            match origin.get(m) {
                Some(prev) if prev != f => bail!(
                    "method '{m}' is in both {} and {}: give each method once",
                    prev.display(),
                    f.display()
                ),
                Some(_) => {}
                None => {
                    origin.insert(m.clone(), f.clone());
                }
            }
        }
        rows.extend(table);
    }
    let steering = a
        .steer
        .iter()
        .map(|p| SteerSummary::read(p))
        .collect::<Result<Vec<_>, _>>()?;
    let mut metrics = ReportMetrics::compute(&truth, &rows, steering)?;
    if let Some(h) = &a.human {
        metrics.human = Some(read_human(h, 0)?);
    }
    let written = write_report(&out, &mut metrics)?;
    for r in &metrics.methods {
        let verdict = r.verdict.as_ref().map_or(String::new(), |v| {
            format!(
                ", verdict accuracy {} (balanced {}), ROC-AUC {}",
                dillo_eval::markdown::num(v.accuracy),
                dillo_eval::markdown::num(v.balanced_accuracy),
                dillo_eval::markdown::num(v.roc_auc)
            )
        });
        let fidelity = r.fidelity.as_ref().map_or(String::new(), |f| {
            format!(
                ", T2O {} / {} (reference / improved g_parse)",
                dillo_eval::markdown::num(f.reference.t2o.mean_example),
                dillo_eval::markdown::num(f.improved.t2o.mean_example)
            )
        });
        println!("{}: {} rows{fidelity}{verdict}", r.method, r.rows);
    }
    println!(
        "report -> {} ({} plots, metrics in {})",
        written.markdown.display(),
        written.plots.len(),
        written.metrics.display()
    );
    Ok(())
}

/// Run `dillo eval ...`.
pub fn run(args: EvalArgs) -> Result<()> {
    match args.command {
        Some(EvalCommand::Parse(p)) => {
            let text = p.text.join(" ");
            println!("{}", g_parse(&text, p.mode.into()).to_json());
            Ok(())
        }
        Some(EvalCommand::Report(r)) => run_report(r),
        Some(EvalCommand::Baselines(b)) => crate::cmd_eval_llm::run_baselines(b),
        Some(EvalCommand::Judge(j)) => crate::cmd_eval_llm::run_judge(j),
        Some(EvalCommand::Human(h)) => run_human(h),
        None => run_report(args.report),
    }
}
