//! Qualitative figures as SVG contact sheets (`dillo viz`): one collected episode with its stored
//! frames beside the teacher's and each method's descriptions, and one steered episode replayed
//! in the simulator with the frame every candidate would have led to.
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use dillo_data::Dataset;
use dillo_eval::viz::{contact_sheet, SheetImage, SheetLayout, SheetLine, SheetRow};
use dillo_sim::render::{RenderConfig, Renderer};
use dillo_sim::{Env, MetaWorldEnv, Task, TaskVariant};
use dillo_steer::records::replay_steered;

use crate::{PipelineError, Result};

/// One method's predictions keyed by (episode, decision).
type PredictionsByStep = HashMap<(u64, u32), dillo_data::PredictionRow>;

/// A finished figure.
#[derive(Debug, Clone, PartialEq)]
pub struct Figure {
    /// The SVG document.
    pub svg: String,
    /// Decisions shown, of those available.
    pub shown: usize,
    pub available: usize,
}

/// [`episode_figure`]'s settings.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeFigure {
    /// Dataset folder (collected with frames).
    pub data: PathBuf,
    pub episode: u64,
    /// The teacher's annotation set.
    pub annotations: String,
    /// Predictions tables shown next to the teacher.
    pub predictions: Vec<PathBuf>,
    /// Camera of the frames; `None`: the first the collection stored.
    pub camera: Option<String>,
    /// Most decisions shown (evenly spread, at least 1).
    pub max_decisions: usize,
}

/// [`steer_figure`]'s settings.
#[derive(Debug, Clone, PartialEq)]
pub struct SteerFigure {
    /// Decision records of a steering run.
    pub records: PathBuf,
    /// The run's task and variant seed.
    pub task: Task,
    pub variant_seed: u32,
    /// Episode index in the run.
    pub episode: usize,
    pub camera: String,
    /// Most decisions shown (evenly spread, at least 1).
    pub max_decisions: usize,
    /// Frame size.
    pub width: u32,
    pub height: u32,
}

/// `n` indices spread evenly over `0..len`, first and last included (`n <= len`).
pub fn evenly_spread(len: usize, n: usize) -> Vec<usize> {
    (0..n)
        .map(|i| if n == 1 { 0 } else { i * (len - 1) / (n - 1) })
        .collect()
}

fn verdict_color(positive: bool) -> String {
    if positive { "#1e7b34" } else { "#b03a2e" }.to_string()
}

fn invalid(message: impl Into<String>) -> PipelineError {
    PipelineError::Config(message.into())
}

fn at(path: &Path) -> impl Fn(&dyn std::fmt::Display) -> PipelineError + '_ {
    move |e| PipelineError::artifact(path, e)
}

/// The contact sheet of one collected episode.
pub fn episode_figure(a: &EpisodeFigure) -> Result<Figure> {
    if a.max_decisions == 0 {
        return Err(invalid("max_decisions must be at least 1"));
    }
    let ds = Dataset::open(&a.data).map_err(|e| at(&a.data)(&e))?;
    let camera = match a.camera.clone() {
        Some(c) => c,
        None => dillo_collect::stored_cameras(&ds)
            .into_iter()
            .next()
            .ok_or_else(|| {
                at(&a.data)(&"stores no frames: collect it with `dillo collect --frames`")
            })?,
    };
    let mut rows: Vec<_> = ds
        .read_all()
        .map_err(|e| at(&a.data)(&e))?
        .into_iter()
        .filter(|r| r.episode_id == a.episode)
        .collect();
    if rows.is_empty() {
        return Err(at(&a.data)(&format!("holds no episode {}", a.episode)));
    }
    rows.sort_by_key(|r| r.decision_index);
    let teacher = dillo_data::annotations::load_annotations(&ds, &a.annotations).ok();
    let mut preds: Vec<(String, PredictionsByStep)> = Vec::new();
    for p in &a.predictions {
        let table = dillo_data::read_predictions(p).map_err(|e| at(p)(&e))?;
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
            return Err(invalid(format!(
                "the predictions cover no decision of episode {}",
                a.episode
            )));
        }
        rows = covered;
    }
    let picks = evenly_spread(rows.len(), rows.len().min(a.max_decisions));
    let mut sheet = Vec::new();
    for &i in &picks {
        let r = &rows[i];
        let frames =
            dillo_data::frames::decision_frames(&a.data, r.episode_id, r.decision_index, &camera);
        let (Some(first), Some(last)) = (frames.first(), frames.last()) else {
            return Err(at(&a.data)(&format!(
                "no '{camera}' frames for episode {} decision {} (collected without frames?)",
                r.episode_id, r.decision_index
            )));
        };
        let read = |p: &PathBuf| std::fs::read(p).map_err(|e| PipelineError::io(p, e));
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
    Ok(Figure {
        svg: contact_sheet(&heading, &sheet, &SheetLayout::default()),
        shown: sheet.len(),
        available: rows.len(),
    })
}

/// The contact sheet of one steered episode, replayed from its records: at each shown decision the
/// frame every candidate leads to (the executed one in green, rejected ones in red).
pub fn steer_figure(a: &SteerFigure) -> Result<Figure> {
    if a.max_decisions == 0 {
        return Err(invalid("max_decisions must be at least 1"));
    }
    let (width, height) = (a.width, a.height);
    let sim = |e: dillo_sim::SimError| PipelineError::stage("replay", e);
    let render = |e: dillo_sim::render::RenderError| PipelineError::stage("render", e);
    let mut records: Vec<_> = dillo_steer::records::read_records(&a.records)
        .map_err(|e| at(&a.records)(&e))?
        .into_iter()
        .filter(|r| r.episode == a.episode && r.arm == "steered")
        .collect();
    if records.is_empty() {
        return Err(at(&a.records)(&format!(
            "holds no steered decision of episode {}",
            a.episode
        )));
    }
    records.sort_by_key(|r| r.step);
    let variants = TaskVariant::mt1_all(a.task, a.variant_seed);
    let mut env = MetaWorldEnv::new(a.task).map_err(sim)?;
    let mut renderer = Renderer::new(&mut env, RenderConfig { width, height }).map_err(render)?;
    let picks = evenly_spread(records.len(), records.len().min(a.max_decisions));
    let action_dim = env.spec().action_dim;
    // Steps a candidate's whole chunk (to the episode's end at most), for the frame it leads to.
    let run_chunk = |env: &mut MetaWorldEnv, chunk: &[f32]| -> Result<()> {
        for act in chunk.chunks(action_dim) {
            if env.step(act).map_err(sim)?.truncated {
                break;
            }
        }
        Ok(())
    };
    let mut sheet = Vec::new();
    let variant = &variants[a.episode % variants.len()];
    let replayed = replay_steered(&mut env, variant, &records, |i, rec, env| {
        let d = &rec.decision;
        if picks.contains(&i) {
            let before = env.snapshot().map_err(sim)?;
            let mut images = vec![SheetImage {
                caption: format!("o_t (step {})", rec.step),
                jpeg: renderer
                    .render(env, &a.camera)
                    .and_then(|f| f.to_jpeg(90))
                    .map_err(render)?,
                border: None,
            }];
            let mut lines = Vec::new();
            for (j, c) in d.candidates.iter().enumerate() {
                env.restore(&before).map_err(sim)?;
                run_chunk(env, &c.chunk)?;
                let chosen = j == d.chosen;
                let (tag, color) = match (chosen, c.positive) {
                    (true, _) => ("executed", "#1e7b34"),
                    (false, false) => ("rejected", "#b03a2e"),
                    (false, true) => ("accepted, not executed", "#777777"),
                };
                images.push(SheetImage {
                    caption: format!("candidate {j}: {tag}"),
                    jpeg: renderer
                        .render(env, &a.camera)
                        .and_then(|f| f.to_jpeg(90))
                        .map_err(render)?,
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
            env.restore(&before).map_err(sim)?;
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
        Ok::<(), PipelineError>(())
    });
    let success = replayed.map_err(|e| match e {
        PipelineError::Stage {
            stage: "steer",
            message,
        } => at(&a.records)(&message),
        e => e,
    })?;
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
    Ok(Figure {
        svg: contact_sheet(&heading, &sheet, &layout),
        shown: sheet.len(),
        available: records.len(),
    })
}
