//! `dillo train --config FILE` and `dillo predict`: the DILLO student.
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use dillo_data::{write_predictions, Dataset, PredictionRow, Split};
use dillo_lm::{load_backbone, load_default, LoadOptions};
use dillo_model::example::load_examples;
use dillo_model::student::{DescribeWhich, EvalOptions};
use dillo_model::train_run::{load_run_examples, run_training, RunFolder, RunStart};
use dillo_model::{Student, TrainConfig};

/// `dillo train`: the 3-stage curriculum from a TOML configuration.
#[derive(Args)]
pub struct TrainArgs {
    /// TOML configuration (every field is optional; see dillo_model::config for the defaults).
    #[arg(long, required_unless_present = "print_default_config")]
    config: Option<PathBuf>,
    /// Print the full default configuration (every field with its default) as TOML, and exit.
    #[arg(long)]
    print_default_config: bool,
}

fn backbone(path: &str) -> Result<dillo_lm::Backbone> {
    let opts = LoadOptions::default();
    Ok(if path.is_empty() {
        load_default(&opts).context("loading the default backbone (run `make setup`)")?
    } else {
        load_backbone(std::path::Path::new(path), &opts)?
    })
}

pub fn run_train(a: TrainArgs) -> Result<()> {
    if a.print_default_config {
        print!("{}", TrainConfig::default().to_toml()?);
        return Ok(());
    }
    let Some(config) = a.config else {
        bail!("--config FILE is required (or --print-default-config)");
    };
    let text = std::fs::read_to_string(&config)
        .with_context(|| format!("reading {}", config.display()))?;
    let cfg = TrainConfig::from_toml(&text)?;
    let threads = if cfg.threads == 0 {
        dillo_lm::load::threads_from_env(2)
    } else {
        cfg.threads
    };
    dillo_lm::set_threads(threads);
    let (train_ex, val_ex) = load_run_examples(&cfg)?;
    let pb = indicatif::ProgressBar::new(0);
    pb.set_style(
        indicatif::ProgressStyle::with_template(
            "stage {msg} {bar:30} {pos}/{len} [{elapsed} < {eta}]",
        )
        .expect("template"),
    );
    let load =
        |name: &str| backbone(name).map_err(|e| dillo_model::ModelError::Config(format!("{e:#}")));
    let summary = run_training(
        &cfg,
        &train_ex,
        &val_ex,
        load,
        |start| match start {
            RunStart::Resumed(state) => eprintln!(
                "resuming from {} (stage {}, step {})",
                RunFolder::new(&cfg.out).checkpoint().display(),
                state.stage,
                state.step
            ),
            RunStart::InitFrom(from) => eprintln!(
                "starting from {} (its architecture; verdict mode {:?})",
                from.display(),
                cfg.student.verdict
            ),
            RunStart::Fresh => {}
        },
        |entry| {
            pb.set_length(entry.steps_in_stage as u64);
            pb.set_position(entry.step as u64);
            pb.set_message(format!(
                "{} loss {:.3} ({:.0} tok/s)",
                entry.stage, entry.loss, entry.tokens_per_s
            ));
            if let Some(acc) = entry.val_verdict_accuracy {
                pb.println(format!(
                    "stage {} epoch {}: val desc loss {:.3}, verdict accuracy {:.3}",
                    entry.stage,
                    entry.epoch,
                    entry.val_desc_loss.unwrap_or(f64::NAN),
                    acc
                ));
            }
        },
    )?;
    pb.finish_and_clear();
    for r in &summary.stages {
        println!(
            "stage {}: {} steps, {:.1} s, {:.0} tokens/s, final loss {:.4}",
            r.stage, r.steps, r.wall_s, r.tokens_per_s, r.final_loss
        );
    }
    println!("student saved to {}", summary.student.display());
    Ok(())
}

/// `dillo predict`: verdicts (and descriptions) of a trained student on a dataset split, written as
/// a predictions table (Parquet, method `dillo`; see `dillo_data::predictions`).
#[derive(Args)]
pub struct PredictArgs {
    /// Student checkpoint folder.
    #[arg(long)]
    pub student: PathBuf,
    /// Dataset folder.
    #[arg(long)]
    pub data: PathBuf,
    /// Split: train or test.
    #[arg(long, default_value = "test")]
    pub split: String,
    /// Annotation set the verdicts are compared with (and whose annotated rows are predicted).
    #[arg(long, default_value = "geometric")]
    pub annotations: String,
    /// Also generate descriptions.
    #[arg(long)]
    pub describe: bool,
    /// At most this many examples, evenly spread over the split (0 = all).
    #[arg(long, default_value_t = 0)]
    pub limit: usize,
    /// Method name written in the table (the report's column), e.g. `dillo-head`.
    #[arg(long, default_value = "dillo")]
    pub method: String,
    /// Output predictions table (`.parquet`), written atomically.
    #[arg(long)]
    pub out: PathBuf,
}

/// Run the student over a split and write its predictions; returns the verdict accuracy against
/// the teacher and the number of predictions.
pub fn predict(a: &PredictArgs) -> Result<(f64, usize)> {
    if a.out
        .extension()
        .is_some_and(|e| e == "jsonl" || e == "json")
    {
        bail!(
            "{}: predictions are a Parquet table now; name the output FILE.parquet",
            a.out.display()
        );
    }
    dillo_lm::set_threads(dillo_lm::load::threads_from_env(2));
    let meta = Student::read_meta(&a.student)?;
    let student = Student::load(&a.student, backbone(&meta.student.backbone)?)?;
    let ds = Dataset::open(&a.data)?;
    let split: Split = a.split.parse()?;
    let mut ex = load_examples(&ds, &a.annotations, split)?;
    if a.limit > 0 && ex.len() > a.limit {
        // An evenly spread sample: the split is ordered by episode (and so by checkpoint).
        let stride = ex.len() as f64 / a.limit as f64;
        ex = (0..a.limit)
            .map(|i| ex[(i as f64 * stride) as usize].clone())
            .collect();
    }
    if ex.is_empty() {
        bail!(
            "no annotated decision steps in the {} split of {} (annotations '{}')",
            a.split,
            a.data.display(),
            a.annotations
        );
    }
    let opts = EvalOptions {
        describe: if a.describe {
            DescribeWhich::All
        } else {
            DescribeWhich::None
        },
        ..EvalOptions::default()
    };
    let pb = indicatif::ProgressBar::new(ex.len() as u64);
    pb.set_style(
        indicatif::ProgressStyle::with_template(
            "predict {bar:30} {pos}/{len} [{elapsed} < {eta}] {msg}",
        )
        .expect("template"),
    );
    let mut rows = Vec::with_capacity(ex.len());
    let mut correct = 0;
    for e in &ex {
        let p = student
            .evaluate(&e.task, &e.latent, std::slice::from_ref(&e.chunk), &opts)?
            .remove(0);
        correct += (p.positive == e.positive) as usize;
        rows.push(PredictionRow {
            episode_id: e.episode_id,
            decision_index: e.decision_index,
            method: a.method.clone(),
            positive: Some(p.positive),
            p_positive: Some(p.p_positive),
            description: p.description,
        });
        pb.inc(1);
        pb.set_message(format!(
            "verdict accuracy {:.3}",
            correct as f64 / rows.len() as f64
        ));
    }
    pb.finish_and_clear();
    write_predictions(&a.out, &rows)?;
    Ok((correct as f64 / ex.len() as f64, ex.len()))
}

pub fn run_predict(a: PredictArgs) -> Result<()> {
    let (accuracy, n) = predict(&a)?;
    println!(
        "{n} predictions, verdict accuracy {accuracy:.3} -> {}",
        a.out.display()
    );
    Ok(())
}

/// `dillo critic`: the MLP-critic ablation (latent + chunk -> verdict, no language).
#[derive(Args)]
pub struct CriticArgs {
    /// Dataset folder (with meta/splits.json).
    #[arg(long)]
    data: PathBuf,
    /// Annotation set whose verdicts are the labels.
    #[arg(long, default_value = "geometric")]
    annotations: String,
    /// Epochs.
    #[arg(long, default_value_t = 20)]
    epochs: usize,
    /// Also write the test split's predictions (method `mlp-critic`) to this Parquet table.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run_critic(a: CriticArgs) -> Result<()> {
    dillo_lm::set_threads(dillo_lm::load::threads_from_env(2));
    let ds = Dataset::open(&a.data)?;
    let train_ex = load_examples(&ds, &a.annotations, Split::Train)?;
    let test_ex = load_examples(&ds, &a.annotations, Split::Test)?;
    let start = Instant::now();
    let cfg = dillo_model::critic::CriticConfig {
        epochs: a.epochs,
        ..Default::default()
    };
    let (critic, loss) = dillo_model::critic::MlpCritic::train(&train_ex, &cfg)?;
    let p = critic.predict(&test_ex)?;
    if let Some(out) = &a.out {
        let rows: Vec<dillo_data::PredictionRow> = p
            .iter()
            .zip(&test_ex)
            .map(|(p, e)| dillo_data::PredictionRow {
                episode_id: e.episode_id,
                decision_index: e.decision_index,
                method: "mlp-critic".into(),
                positive: Some(*p >= 0.5),
                p_positive: Some(*p),
                description: None,
            })
            .collect();
        dillo_data::write_predictions(out, &rows)?;
        println!("{} predictions -> {}", rows.len(), out.display());
    }
    let (mut tp, mut tn, mut fp, mut fneg) = (0usize, 0usize, 0usize, 0usize);
    for (p, e) in p.iter().zip(&test_ex) {
        match (*p >= 0.5, e.positive) {
            (true, true) => tp += 1,
            (false, false) => tn += 1,
            (true, false) => fp += 1,
            (false, true) => fneg += 1,
        }
    }
    let n = test_ex.len().max(1) as f64;
    let tpr = tp as f64 / (tp + fneg).max(1) as f64;
    let tnr = tn as f64 / (tn + fp).max(1) as f64;
    println!(
        "mlp critic: {} train / {} test examples, final train loss {loss:.4}, test accuracy {:.3}, balanced accuracy {:.3} (TPR {tpr:.3}, TNR {tnr:.3}), {:.1} s",
        train_ex.len(),
        test_ex.len(),
        (tp + tn) as f64 / n,
        (tpr + tnr) / 2.0,
        start.elapsed().as_secs_f64()
    );
    Ok(())
}
