//! `dillo annotate`: the teacher's descriptions and verdicts for a dataset.
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Result;
use clap::{Args, ValueEnum};
use dillo_data::annotations::annotation_dir;
use dillo_data::Dataset;
use dillo_teacher::{
    annotate_dataset, GeometricTeacher, OpenAiConfig, OpenAiTeacher, Teacher, VerdictRule,
};

use super::stored_frame_camera;

#[derive(Clone, Copy, ValueEnum)]
pub(super) enum TeacherKind {
    /// Deterministic geometric teacher from the privileged states (offline).
    Geometric,
    /// Any OpenAI-compatible chat-completions server.
    Openai,
}

/// `dillo annotate`: write a description and a verdict for every decision step.
#[derive(Args)]
pub struct AnnotateArgs {
    /// Dataset folder.
    #[arg(long)]
    data: PathBuf,
    /// OpenAI teacher: do not send the dataset's frames even when it stores them.
    #[arg(long)]
    no_frames: bool,
    /// OpenAI teacher: camera of the frames sent (default: the first the dataset stores).
    #[arg(long)]
    frame_camera: Option<String>,
    /// OpenAI teacher: most frames per chunk (the authors: 8).
    #[arg(long, default_value_t = 8)]
    max_frames: usize,
    /// Which teacher.
    #[arg(long, value_enum, default_value_t = TeacherKind::Geometric)]
    teacher: TeacherKind,
    /// Name of the annotation set (folder under annotations/). Default: the teacher's kind.
    #[arg(long)]
    name: Option<String>,
    /// Verdict rule of the geometric teacher: progress (the paper) or episode-outcome (the authors' code).
    #[arg(long, default_value = "progress")]
    verdict: String,
    /// Seed of the geometric teacher's phrasing.
    #[arg(long, default_value_t = 42)]
    seed: u64,
    /// OpenAI-compatible base URL (up to /v1).
    #[arg(long, default_value = "http://127.0.0.1:8080/v1")]
    base_url: String,
    /// Model name for the server.
    #[arg(long, default_value = "default")]
    model: String,
    /// Environment variable holding the API key.
    #[arg(long, default_value = "OPENAI_API_KEY")]
    api_key_env: String,
    /// Requests in flight.
    #[arg(long, default_value_t = 4)]
    concurrency: usize,
    /// Request timeout in seconds.
    #[arg(long, default_value_t = 60)]
    timeout_s: u64,
}

pub fn run_annotate(a: AnnotateArgs) -> Result<()> {
    let ds = Dataset::open(&a.data)?;
    let teacher: Box<dyn Teacher> = match a.teacher {
        TeacherKind::Geometric => Box::new(GeometricTeacher::new(
            a.verdict.parse::<VerdictRule>()?,
            a.seed,
        )),
        TeacherKind::Openai => Box::new(OpenAiTeacher::new(OpenAiConfig {
            frames: if a.no_frames {
                None
            } else {
                stored_frame_camera(&ds).map(|cam| dillo_teacher::TeacherFrames {
                    root: a.data.clone(),
                    camera: a.frame_camera.clone().unwrap_or(cam),
                    max_frames: a.max_frames,
                })
            },
            base_url: a.base_url,
            model: a.model,
            api_key_env: a.api_key_env,
            concurrency: a.concurrency,
            timeout: Duration::from_secs(a.timeout_s),
            cache_dir: dillo_sim::assets::cache_root().join("teacher"),
            ..OpenAiConfig::default()
        })?),
    };
    let name = a.name.unwrap_or_else(|| match a.teacher {
        TeacherKind::Geometric => "geometric".into(),
        TeacherKind::Openai => "openai".into(),
    });
    let pb = crate::progress_bar(ds.info().shards.len(), "annotate");
    let start = Instant::now();
    let report = annotate_dataset(&ds, teacher.as_ref(), &name, |done, _| {
        pb.set_position(done as u64)
    })?;
    pb.finish_and_clear();
    println!(
        "annotated {} shards ({} already done) with {}: {} ok ({} positive), {} failed, {:.1} s -> {}",
        report.shards_done,
        report.shards_skipped,
        teacher.id(),
        report.ok,
        report.positive,
        report.failed,
        start.elapsed().as_secs_f64(),
        annotation_dir(&ds, &name).display()
    );
    if report.failed > 0 {
        eprintln!("warning: {} decision steps have failed annotations (status 'failed'); rerun to retry them after deleting their shards", report.failed);
    }
    Ok(())
}
