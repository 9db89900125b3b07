//! `dillo collect`, `dillo annotate` and `dillo data inspect|split`: the distillation dataset.
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use dillo_collect::{collect, CollectConfig};
use dillo_data::annotations::annotation_dir;
use dillo_data::{Dataset, SamplingMode, SplitBy, SplitConfig, Splits};
use dillo_sim::Task;
use dillo_teacher::{
    annotate_dataset, GeometricTeacher, OpenAiConfig, OpenAiTeacher, Teacher, VerdictRule,
};

#[derive(Clone, Copy, ValueEnum)]
pub enum Sampling {
    /// Successful episodes: every chunk up to 2 past success; failed ones: a random window of 10.
    Authors,
    /// Every decision step.
    KeepAll,
}

/// `dillo collect`: roll out checkpoints x noise levels and record decision steps.
#[derive(Args)]
pub struct CollectArgs {
    /// Policy checkpoint folders, comma-separated (the competency spectrum).
    #[arg(long, value_delimiter = ',', required = true)]
    policy: Vec<PathBuf>,
    /// Task.
    #[arg(long)]
    task: Task,
    /// Episodes per (checkpoint, noise level).
    #[arg(long)]
    episodes: usize,
    /// Observation-noise standard deviations, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0")]
    obs_noise: Vec<f64>,
    /// Output dataset folder (resumed if it exists with the same configuration).
    #[arg(long)]
    out: PathBuf,
    /// MT1 seed of the task variants (42: training variants).
    #[arg(long, default_value_t = 42)]
    variant_seed: u32,
    /// Seed of noise, chunk sampling and sampling windows.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Which decision steps to keep.
    #[arg(long, value_enum, default_value_t = Sampling::Authors)]
    sampling: Sampling,
    /// Episodes per shard (the unit of resumption).
    #[arg(long, default_value_t = 10)]
    episodes_per_shard: usize,
    /// Execute the policy's deterministic chunk instead of a sample.
    #[arg(long)]
    deterministic: bool,
    /// Worker threads.
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Also store RGB frames of every kept decision step (offscreen rendering; JPEG under frames/).
    #[arg(long)]
    frames: bool,
    /// Cameras of the frames (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "corner3")]
    frame_cameras: Vec<String>,
    /// Frame size, WIDTHxHEIGHT.
    #[arg(long, default_value = "320x240")]
    frame_size: String,
    /// A frame every this many env steps of a chunk (the chunk's last step always).
    #[arg(long, default_value_t = 1)]
    frame_every: usize,
}

/// The first camera a dataset stores frames of, if it stores any.
fn stored_frame_camera(ds: &dillo_data::Dataset) -> Option<String> {
    dillo_collect::stored_cameras(ds).into_iter().next()
}

/// `WIDTHxHEIGHT`.
pub(crate) fn parse_size(s: &str) -> Result<(u32, u32)> {
    let (w, h) = s
        .split_once('x')
        .ok_or_else(|| anyhow::anyhow!("size '{s}' must look like 320x240"))?;
    Ok((
        w.trim()
            .parse()
            .with_context(|| format!("width in '{s}'"))?,
        h.trim()
            .parse()
            .with_context(|| format!("height in '{s}'"))?,
    ))
}

pub fn run_collect(a: CollectArgs) -> Result<()> {
    dillo_policy::set_threads(Some(1));
    let mut cfg = CollectConfig::new(a.task, a.policy, a.episodes);
    cfg.obs_noise = a.obs_noise;
    cfg.variant_seed = a.variant_seed;
    cfg.seed = a.seed;
    cfg.sampling = match a.sampling {
        Sampling::Authors => SamplingMode::default(),
        Sampling::KeepAll => SamplingMode::KeepAll,
    };
    cfg.episodes_per_shard = a.episodes_per_shard;
    cfg.stochastic = !a.deterministic;
    cfg.workers = a.workers;
    if a.frames {
        let (width, height) = parse_size(&a.frame_size)?;
        dillo_sim::render::probe().context("--frames needs offscreen rendering")?;
        cfg.frames = Some(dillo_collect::FrameConfig {
            cameras: a.frame_cameras,
            width,
            height,
            every: a.frame_every,
            ..Default::default()
        });
    }
    let units = cfg.units().len();
    let pb = crate::progress_bar(units, "collect");
    let start = Instant::now();
    let report = collect(&cfg, &a.out, |p| {
        pb.set_position(p.done as u64);
        true
    })?;
    pb.finish_and_clear();
    println!(
        "collected {} episodes ({} successful) into {} new shards ({} resumed), {} tuples in {:.1} s",
        report.episodes,
        report.successes,
        report.units_written,
        report.units_skipped,
        report.tuples,
        start.elapsed().as_secs_f64()
    );
    inspect(&a.out)
}

#[derive(Clone, Copy, ValueEnum)]
enum TeacherKind {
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

/// `dillo data ...`
#[derive(Args)]
pub struct DataArgs {
    #[command(subcommand)]
    command: DataCommand,
}

#[derive(Subcommand)]
enum DataCommand {
    /// Summarise a dataset: episodes, tuples, success share and label balance per checkpoint.
    Inspect {
        /// Dataset folder.
        dir: PathBuf,
    },
    /// Check a whole dataset: every shard's checksum, schema, row count and values, and that its
    /// split still matches the data. Exits non-zero on the first problem, naming it.
    Verify {
        /// Dataset folder.
        dir: PathBuf,
    },
    /// Write meta/splits.json: held-out task variants (or episodes) for evaluation.
    Split {
        /// Dataset folder.
        dir: PathBuf,
        /// Split by variant (held-out placements) or by episode.
        #[arg(long, default_value = "variant")]
        by: String,
        /// Test fraction.
        #[arg(long, default_value_t = 0.1)]
        test_fraction: f64,
        /// Shuffle seed.
        #[arg(long, default_value_t = 42)]
        seed: u64,
    },
}

pub fn run_data(a: DataArgs) -> Result<()> {
    match a.command {
        DataCommand::Inspect { dir } => inspect(&dir),
        DataCommand::Verify { dir } => {
            let r = Dataset::open(&dir)?.verify()?;
            println!(
                "{}: {} shards, {} rows read and checked ({} with a recorded SHA-256){}",
                dir.display(),
                r.shards,
                r.rows,
                r.checksummed,
                if r.split {
                    "; the split matches the data"
                } else {
                    "; no split"
                }
            );
            Ok(())
        }
        DataCommand::Split {
            dir,
            by,
            test_fraction,
            seed,
        } => {
            let ds = Dataset::open(&dir)?;
            let by = match by.as_str() {
                "variant" => SplitBy::Variant,
                "episode" => SplitBy::Episode,
                other => bail!("--by must be variant or episode, not '{other}'"),
            };
            let (splits, test_rows, train_rows) = Splits::write_for(
                &ds,
                SplitConfig {
                    by,
                    test_fraction,
                    seed,
                },
            )?;
            println!(
                "test: {} episodes, {} variants, {test_rows} tuples; train: {train_rows} tuples -> {}",
                splits.test_episodes.len(),
                splits.test_variants.len(),
                dir.join(dillo_data::dataset::SPLITS_FILE).display()
            );
            Ok(())
        }
    }
}

/// Print the summary of a dataset ([`dillo_data::summary`]).
pub fn inspect(dir: &std::path::Path) -> Result<()> {
    let ds = Dataset::open(dir)?;
    print!(
        "{}",
        dillo_data::summary::summarize(&ds, dir).context("reading the dataset")?
    );
    Ok(())
}
