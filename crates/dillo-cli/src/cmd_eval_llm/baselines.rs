//! `dillo eval baselines`: the ZS / FS / CAP baselines on the student's backbone.
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use dillo_baselines::run::{load_baseline_data, run_method, BaselineConfig};
use dillo_baselines::{BackboneDescriber, Method};
use dillo_data::{Dataset, Split};
use dillo_lm::{default_model_path, load_backbone, LoadOptions};
use serde_json::json;

use crate::write_atomic;

/// What the baselines are, said in every output.
const BASELINE_NOTE: &str =
    "text-observation LLM baselines (o_t as 'Gripper: [x, y, z, openness] Object: [x, y, z]' \
from the privileged chunk states; target in the prompt header), not the paper's VLM baselines";

/// `dillo eval baselines`: the paper's description baselines with the student's backbone.
#[derive(Args)]
pub struct BaselinesArgs {
    /// Dataset folder (with meta/splits.json and the annotation set).
    #[arg(long)]
    data: PathBuf,
    /// Evaluated split: test or train (demonstrations always come from train).
    #[arg(long, default_value = "test")]
    split: String,
    /// Methods, comma-separated: zs (zero-shot), fs (few-shot, 3 demonstrations), cap (few-shot
    /// captioning: also sees the true o_{t+k}, an oracle).
    #[arg(long, value_delimiter = ',', default_value = "zs,fs,cap")]
    methods: Vec<String>,
    /// Annotation set giving the demonstrations' descriptions.
    #[arg(long, default_value = "geometric")]
    annotations: String,
    /// Output folder: METHOD.parquet (predictions), METHOD.partial.jsonl (resume log),
    /// METHOD.run.json (settings), METHOD.prompt.txt (the first prompt), baselines.json.
    #[arg(long)]
    out: PathBuf,
    /// At most this many examples, the first in dataset order as `dillo predict --limit` (0 = all).
    #[arg(long, default_value_t = 0)]
    limit: usize,
    /// Seed of the demonstration draw.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Model: a .gguf file or a Hugging Face directory (default: Gemma-3-270M from the cache).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Wrap prompts in the Gemma chat template (for instruction-tuned checkpoints; the default
    /// Gemma-3-270M is the base model and continues the plain prompt).
    #[arg(long)]
    chat_template: bool,
    /// Maximum new tokens (the student's setting: 64).
    #[arg(long, default_value_t = 64)]
    max_tokens: usize,
    /// CPU threads for the kernels (default: $DILLO_THREADS, else 2).
    #[arg(long)]
    threads: Option<usize>,
}

/// Run `dillo eval baselines`.
pub fn run_baselines(a: BaselinesArgs) -> Result<()> {
    dillo_lm::set_threads(
        a.threads
            .unwrap_or_else(|| dillo_lm::load::threads_from_env(2)),
    );
    let methods: Vec<Method> = a
        .methods
        .iter()
        .map(|m| m.parse())
        .collect::<std::result::Result<_, _>>()?;
    if methods.is_empty() {
        bail!("--methods is empty (zs, fs, cap)");
    }
    let split: Split = a.split.parse()?;
    let ds = Dataset::open(&a.data)?;
    let data = load_baseline_data(&ds, &a.annotations, split)?;
    let n = if a.limit > 0 {
        a.limit.min(data.examples.len())
    } else {
        data.examples.len()
    };
    let path = a.model.clone().unwrap_or_else(default_model_path);
    let bb = load_backbone(&path, &LoadOptions::default())
        .with_context(|| format!("loading the model from {}", path.display()))?;
    let mut describer = BackboneDescriber::new(&bb, a.chat_template);
    describer.gen.max_new_tokens = a.max_tokens;
    let cfg = BaselineConfig {
        limit: a.limit,
        seed: a.seed,
        annotations: a.annotations.clone(),
        split,
    };
    eprintln!(
        "dillo eval baselines: {BASELINE_NOTE}; {n} examples of the {} split",
        a.split
    );
    let mut reports = Vec::new();
    for m in methods {
        let b = crate::progress_bar(n, m.as_str());
        let r = run_method(&data, m, &describer, &cfg, &a.out, |d, _| {
            b.set_position(d as u64)
        })?;
        b.finish();
        println!(
            "{}: {} predictions ({} generated now, {} resumed, {} empty) -> {}",
            r.method,
            r.examples,
            r.generated,
            r.resumed,
            r.empty,
            r.predictions.display()
        );
        reports.push(r);
    }
    let summary = json!({
        "note": BASELINE_NOTE,
        "data": a.data, "split": a.split, "annotations": a.annotations,
        "model": bb.info().source, "chat_template": a.chat_template, "generation": describer.gen,
        "seed": a.seed, "limit": a.limit, "methods": reports,
    });
    write_atomic(
        &a.out.join("baselines.json"),
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )?;
    Ok(())
}
