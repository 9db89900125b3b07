//! `dillo review`: the review page in the browser (decision steps, steered episodes, the rating
//! mode of the human validation study). The logic is in `dillo-review`.
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use dillo_review::{CatalogSources, FrameSettings, ReviewConfig, StudyConfig};

#[derive(Args)]
pub struct ReviewArgs {
    /// Dataset folder (decision steps, the teacher's annotations, frames when collected with
    /// --frames; otherwise frames are rendered on demand).
    #[arg(long)]
    data: PathBuf,
    /// A predictions table (`dillo predict`, the baselines). Repeatable.
    #[arg(long)]
    predictions: Vec<PathBuf>,
    /// Decision records of `dillo steer eval --records` (the steered-episode view).
    #[arg(long)]
    steer_records: Option<PathBuf>,
    /// The steering run's task (to replay its episodes for frames).
    #[arg(long)]
    task: Option<dillo_sim::Task>,
    /// The steering run's --variant-seed.
    #[arg(long, default_value_t = 1042)]
    variant_seed: u32,
    /// The teacher's annotation set. Default: geometric when present, else the only one.
    #[arg(long)]
    teacher: Option<String>,
    /// Study folder: turns on the rating mode (study.json, ratings.jsonl, ratings.parquet).
    #[arg(long)]
    study: Option<PathBuf>,
    /// The study's seed (sample and raters' orders).
    #[arg(long, default_value_t = StudyConfig::default().seed)]
    study_seed: u64,
    /// Items per method in the study.
    #[arg(long, default_value_t = StudyConfig::default().items_per_method)]
    items_per_method: usize,
    /// Methods in the study (comma-separated; the teacher is `teacher:<set>`). Default: all.
    #[arg(long, value_delimiter = ',')]
    methods: Vec<String>,
    /// Camera of the frames.
    #[arg(long, default_value_t = FrameSettings::default().camera)]
    camera: String,
    /// Listen address (loopback by default). Any other address needs a token.
    #[arg(long, default_value_t = ReviewConfig::default().addr)]
    addr: std::net::SocketAddr,
    /// File holding the token every request must carry (open the page once as /?token=TOKEN).
    /// Default: the DILLO_REVIEW_TOKEN variable, else none (then only loopback is served).
    #[arg(long)]
    token_file: Option<PathBuf>,
}

pub fn run(a: ReviewArgs) -> Result<()> {
    let token = match &a.token_file {
        Some(f) => Some(
            std::fs::read_to_string(f)
                .with_context(|| format!("reading the token file {}", f.display()))?,
        ),
        None => std::env::var("DILLO_REVIEW_TOKEN").ok(),
    }
    .map(|t| t.trim().to_string());
    if a.steer_records.is_some() && a.task.is_none() {
        eprintln!("note: without --task the steered episodes are shown without frames");
    }
    let cfg = ReviewConfig {
        addr: a.addr,
        token,
        sources: CatalogSources {
            data: a.data,
            teacher: a.teacher,
            predictions: a.predictions,
            steer_records: a.steer_records,
        },
        frames: FrameSettings {
            camera: a.camera,
            steer: a.task.map(|t| (t, a.variant_seed)),
            ..FrameSettings::default()
        },
        study: a.study.map(|dir| {
            (
                dir,
                StudyConfig {
                    seed: a.study_seed,
                    items_per_method: a.items_per_method,
                    methods: a.methods,
                },
            )
        }),
    };
    let exported = dillo_review::serve(&cfg, |addr| {
        println!("dillo review: open http://{addr}/ (Ctrl-C stops)");
        use std::io::Write;
        let _ = std::io::stdout().flush();
    })?;
    if let Some(p) = exported {
        println!("ratings -> {}", p.display());
    }
    println!("dillo review: stopped");
    Ok(())
}
