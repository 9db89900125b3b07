//! `dillo bench train`: training throughput of the student's real stage losses.
use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use dillo_model::{Normalizer, Student, StudentConfig};

use super::saved_or_fresh;

#[derive(Args)]
pub(super) struct TrainBenchArgs {
    /// Dataset folder (annotated).
    #[arg(long)]
    data: PathBuf,
    /// Annotation set of the descriptions and verdicts.
    #[arg(long, default_value = "geometric")]
    annotations: String,
    /// Student to train from (default: a fresh token-first student on the cached Gemma-3 270M,
    /// normalised on the examples).
    #[arg(long)]
    student: Option<PathBuf>,
    /// Examples per step.
    #[arg(long, default_value_t = dillo_model::train_bench::TrainBenchConfig::default().batch)]
    batch: usize,
    /// Timed steps per case.
    #[arg(long, default_value_t = dillo_model::train_bench::TrainBenchConfig::default().steps)]
    steps: usize,
    /// CPU threads (default $DILLO_THREADS, else 2).
    #[arg(long)]
    threads: Option<usize>,
    /// Write the settings and rows as JSON here.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub(super) fn run_train_bench(a: TrainBenchArgs) -> Result<()> {
    let threads = a
        .threads
        .unwrap_or_else(|| dillo_lm::load::threads_from_env(2));
    dillo_lm::set_threads(threads);
    let ds = dillo_data::Dataset::open(&a.data)?;
    let examples =
        dillo_model::example::load_examples(&ds, &a.annotations, dillo_data::Split::Train)?;
    let (mut student, which) = saved_or_fresh(a.student.as_deref(), |bb| {
        let vocab = Student::description_vocab(&bb, examples.iter().map(|e| e.description.clone()));
        let s = Student::new(
            bb,
            StudentConfig::default(),
            Normalizer::fit(&examples)?,
            vocab,
        )?;
        Ok((s, "a fresh student (default config: token-first, prompt-first, LoRA r 16 on all projections)".to_string()))
    })?;
    let cfg = dillo_model::train_bench::TrainBenchConfig {
        batch: a.batch,
        steps: a.steps,
        ..Default::default()
    };
    eprintln!(
        "dillo bench train: {which}, {} train examples of {}, batch {}, {} timed steps after {} warm-up, {threads} threads",
        examples.len(),
        a.data.display(),
        cfg.batch,
        cfg.steps,
        cfg.warmup
    );
    let rows = dillo_model::train_bench::bench_train(&mut student, &examples, &cfg)?;
    print!("{}", dillo_model::train_bench::markdown(&rows));
    if let Some(out) = &a.out {
        let v = serde_json::json!({"student": which, "data": a.data, "threads": threads,
            "batch": cfg.batch, "steps": cfg.steps, "warmup": cfg.warmup, "rows": rows});
        crate::write_json_atomically(out, &v)?;
    }
    Ok(())
}
