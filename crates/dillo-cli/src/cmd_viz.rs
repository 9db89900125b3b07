//! `dillo viz`: qualitative figures (SVG contact sheets with the stored frames).
use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use dillo_data::Dataset;
use dillo_eval::viz::{contact_sheet, SheetImage, SheetLayout, SheetLine, SheetRow};
use dillo_sim::Reset;

#[derive(Args)]
pub struct VizArgs {
    #[command(subcommand)]
    command: VizCommand,
}

#[derive(Subcommand)]
enum VizCommand {
    /// One episode of a dataset collected with `--frames`: o_t and o_{t+k} of each decision next to
    /// the teacher's and the predictions' descriptions and verdicts, and what happened.
    Episode(EpisodeArgs),
    /// One steered episode from `dillo steer eval --records`: replayed in the simulator, each shown
    /// decision with the frame where every candidate would have led (chosen in green, rejected in red)
    /// and the verdicts and descriptions.
    Steer(SteerVizArgs),
}

#[derive(Args)]
struct SteerVizArgs {
    /// Decision records of `dillo steer eval --records`.
    #[arg(long)]
    records: PathBuf,
    /// The task of the run.
    #[arg(long)]
    task: dillo_sim::Task,
    /// The run's --variant-seed.
    #[arg(long, default_value_t = 1042)]
    variant_seed: u32,
    /// Episode index in the run.
    #[arg(long, default_value_t = 0)]
    episode: usize,
    /// Camera.
    #[arg(long, default_value = "corner3")]
    camera: String,
    /// Most decisions shown (evenly spread).
    #[arg(long, default_value_t = 6)]
    max_decisions: usize,
    /// Frame size, WIDTHxHEIGHT.
    #[arg(long, default_value = "240x180")]
    size: String,
    /// Output SVG.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct EpisodeArgs {
    /// Dataset folder (collected with `dillo collect --frames`).
    #[arg(long)]
    data: PathBuf,
    /// Episode id.
    #[arg(long)]
    episode: u64,
    /// Annotation set of the teacher.
    #[arg(long, default_value = "geometric")]
    annotations: String,
    /// Predictions tables (`dillo predict --out`) to show next to the teacher.
    #[arg(long, num_args = 1..)]
    predictions: Vec<PathBuf>,
    /// Camera of the frames (default: the first stored).
    #[arg(long)]
    camera: Option<String>,
    /// Most decisions shown (evenly spread over the episode).
    #[arg(long, default_value_t = 10)]
    max_decisions: usize,
    /// Output SVG.
    #[arg(long)]
    out: PathBuf,
}

/// One method's predictions keyed by (episode, decision).
type PredictionsByStep = HashMap<(u64, u32), dillo_data::PredictionRow>;

pub fn run(a: VizArgs) -> Result<()> {
    match a.command {
        VizCommand::Episode(a) => run_episode(a),
        VizCommand::Steer(a) => run_steer(a),
    }
}

fn verdict_color(positive: bool) -> String {
    if positive { "#1e7b34" } else { "#b03a2e" }.to_string()
}

fn run_episode(a: EpisodeArgs) -> Result<()> {
    if a.max_decisions == 0 {
        bail!("--max-decisions must be at least 1");
    }
    let ds = Dataset::open(&a.data)?;
    let camera = match a.camera.clone() {
        Some(c) => c,
        None => ds.info().config["collect"]["frames"]["cameras"][0]
            .as_str()
            .map(str::to_string)
            .with_context(|| {
                format!(
                    "{} stores no frames: collect it with `dillo collect --frames`",
                    a.data.display()
                )
            })?,
    };
    let mut rows: Vec<_> = ds
        .read_all()?
        .into_iter()
        .filter(|r| r.episode_id == a.episode)
        .collect();
    if rows.is_empty() {
        bail!("episode {} is not in {}", a.episode, a.data.display());
    }
    rows.sort_by_key(|r| r.decision_index);
    let teacher = dillo_data::annotations::load_annotations(&ds, &a.annotations).ok();
    let mut preds: Vec<(String, PredictionsByStep)> = Vec::new();
    for p in &a.predictions {
        let table = dillo_data::read_predictions(p)?;
        let method = table.first().map(|r| r.method.clone()).unwrap_or_default();
        preds.push((
            method,
            table
                .into_iter()
                .map(|r| ((r.episode_id, r.decision_index), r))
                .collect(),
        ));
    }
    // With predictions, show the decisions they cover (`dillo predict --limit` predicts a sample).
    if let Some((_, first)) = preds.first() {
        let covered: Vec<_> = rows
            .iter()
            .filter(|r| first.contains_key(&(r.episode_id, r.decision_index)))
            .cloned()
            .collect();
        if covered.is_empty() {
            bail!("the predictions cover no decision of episode {}", a.episode);
        }
        rows = covered;
    }
    let n = rows.len().min(a.max_decisions);
    let picks: Vec<usize> = (0..n)
        .map(|i| {
            if n == 1 {
                0
            } else {
                i * (rows.len() - 1) / (n - 1)
            }
        })
        .collect();
    let mut sheet = Vec::new();
    for &i in &picks {
        let r = &rows[i];
        let frames =
            dillo_data::frames::decision_frames(&a.data, r.episode_id, r.decision_index, &camera);
        let (Some(first), Some(last)) = (frames.first(), frames.last()) else {
            bail!(
                "no '{camera}' frames for episode {} decision {} (collected without --frames?)",
                r.episode_id,
                r.decision_index
            );
        };
        let read =
            |p: &PathBuf| std::fs::read(p).with_context(|| format!("reading {}", p.display()));
        let images = vec![
            SheetImage {
                caption: format!("o_t (step {})", r.env_step),
                jpeg: read(&first.1)?,
                border: None,
            },
            SheetImage {
                caption: format!("o_t+{} (step {})", last.0, r.env_step + last.0),
                jpeg: read(&last.1)?,
                border: None,
            },
        ];
        let mut lines = Vec::new();
        if let Some(t) = teacher
            .as_ref()
            .and_then(|m| m.get(&(r.episode_id, r.decision_index)))
        {
            lines.push(SheetLine {
                label: format!("teacher [{}]", t.verdict.as_str()),
                text: t.description.clone(),
                color: verdict_color(t.verdict.is_positive()),
            });
        }
        for (method, m) in &preds {
            if let Some(p) = m.get(&(r.episode_id, r.decision_index)) {
                let verdict = match (p.positive, p.p_positive) {
                    (Some(v), Some(pp)) => {
                        format!("{} p={pp:.2}", if v { "positive" } else { "negative" })
                    }
                    (Some(v), None) => (if v { "positive" } else { "negative" }).to_string(),
                    _ => "no verdict".into(),
                };
                lines.push(SheetLine {
                    label: format!("{method} [{verdict}]"),
                    text: p
                        .description
                        .clone()
                        .unwrap_or_else(|| "(no description)".into()),
                    color: p.positive.map_or("#333".into(), verdict_color),
                });
            }
        }
        lines.push(SheetLine {
            label: "happened".into(),
            text: format!(
                "chunk reward {:.2}{}; episode {} (length {})",
                r.chunk_reward,
                if r.chunk_success {
                    ", task solved in this chunk"
                } else {
                    ""
                },
                if r.episode_success {
                    "succeeds"
                } else {
                    "fails"
                },
                r.episode_length
            ),
            color: "#555".into(),
        });
        sheet.push(SheetRow {
            title: format!("decision {} (env step {})", r.decision_index, r.env_step),
            images,
            lines,
        });
    }
    let heading = format!(
        "{} episode {} ({}, policy {}, noise {})",
        rows[0].task, a.episode, camera, rows[0].policy_id, rows[0].obs_noise
    );
    let svg = contact_sheet(&heading, &sheet, &SheetLayout::default());
    crate::write_atomic(&a.out, svg.as_bytes())?;
    println!(
        "wrote {} ({} decisions of {})",
        a.out.display(),
        sheet.len(),
        rows.len()
    );
    Ok(())
}

fn run_steer(a: SteerVizArgs) -> Result<()> {
    use dillo_sim::render::{RenderConfig, Renderer};
    use dillo_sim::{Env, MetaWorldEnv, TaskVariant};
    if a.max_decisions == 0 {
        bail!("--max-decisions must be at least 1");
    }
    let (width, height) = crate::cmd_data::parse_size(&a.size)?;
    let mut records: Vec<_> = dillo_steer::records::read_records(&a.records)?
        .into_iter()
        .filter(|r| r.episode == a.episode && r.arm == "steered")
        .collect();
    if records.is_empty() {
        bail!(
            "no steered decisions of episode {} in {}",
            a.episode,
            a.records.display()
        );
    }
    records.sort_by_key(|r| r.step);
    let variants = TaskVariant::mt1_all(a.task, a.variant_seed);
    let mut env = MetaWorldEnv::new(a.task)?;
    env.reset(&Reset::variant(&variants[a.episode % variants.len()]))?;
    let mut renderer = Renderer::new(&mut env, RenderConfig { width, height })
        .context("`dillo viz steer` renders the candidates' outcomes")?;
    let n = records.len().min(a.max_decisions);
    let picks: Vec<usize> = (0..n)
        .map(|i| {
            if n == 1 {
                0
            } else {
                i * (records.len() - 1) / (n - 1)
            }
        })
        .collect();
    let action_dim = env.spec().action_dim;
    let run_chunk = |env: &mut MetaWorldEnv, chunk: &[f32]| -> Result<bool> {
        for act in chunk.chunks(action_dim) {
            let s = env.step(act)?;
            if s.truncated {
                return Ok(true);
            }
        }
        Ok(false)
    };
    let mut sheet = Vec::new();
    let mut success = false;
    for (i, rec) in records.iter().enumerate() {
        let at = env.privileged_state()?.step;
        if at != rec.step {
            bail!(
                "the records do not replay: decision at step {} but the simulator is at step {at} (wrong --task, --variant-seed or --episode?)",
                rec.step
            );
        }
        let d = &rec.decision;
        if picks.contains(&i) {
            let before = env.snapshot()?;
            let mut images = vec![SheetImage {
                caption: format!("o_t (step {})", rec.step),
                jpeg: renderer.render(&mut env, &a.camera)?.to_jpeg(90)?,
                border: None,
            }];
            let mut lines = Vec::new();
            for (j, c) in d.candidates.iter().enumerate() {
                env.restore(&before)?;
                run_chunk(&mut env, &c.chunk)?;
                let chosen = j == d.chosen;
                let (tag, color) = match (chosen, c.positive) {
                    (true, _) => ("executed", "#1e7b34"),
                    (false, false) => ("rejected", "#b03a2e"),
                    (false, true) => ("accepted, not executed", "#777777"),
                };
                images.push(SheetImage {
                    caption: format!("candidate {j}: {tag}"),
                    jpeg: renderer.render(&mut env, &a.camera)?.to_jpeg(90)?,
                    border: Some(color.into()),
                });
                lines.push(SheetLine {
                    label: format!(
                        "candidate {j} [{} p={:.2}]",
                        if c.positive { "positive" } else { "negative" },
                        c.p_positive
                    ),
                    text: c
                        .description
                        .clone()
                        .unwrap_or_else(|| format!("{tag}; not described")),
                    color: color.into(),
                });
            }
            env.restore(&before)?;
            sheet.push(SheetRow {
                title: format!(
                    "decision {i} (env step {}): executed candidate {}{}",
                    rec.step,
                    d.chosen,
                    if d.fallback {
                        " by fallback (none accepted)"
                    } else {
                        ""
                    }
                ),
                images,
                lines,
            });
        }
        if run_chunk(&mut env, d.chunk())? {
            break;
        }
        success |= env.privileged_state()?.success;
    }
    let heading = format!(
        "{} steered episode {} (variant seed {}), {} decisions, {}",
        a.task,
        a.episode,
        a.variant_seed,
        records.len(),
        if success { "succeeds" } else { "fails" }
    );
    let layout = SheetLayout {
        image_width: width.min(240),
        image_height: height.min(180),
        text_width: 460,
        wrap: 60,
    };
    crate::write_atomic(&a.out, contact_sheet(&heading, &sheet, &layout).as_bytes())?;
    println!(
        "wrote {} ({} of {} decisions)",
        a.out.display(),
        sheet.len(),
        records.len()
    );
    Ok(())
}
