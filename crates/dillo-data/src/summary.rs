//! What `dillo data inspect` prints: a dataset's size, its success rates per checkpoint and noise
//! level, the share of Positive verdicts in each annotation set, and its statistics.
use std::collections::{BTreeMap, BTreeSet};
use std::fmt;

use crate::annotations::load_annotations;
use crate::{AnnotationStatus, DataError, Dataset};

/// One checkpoint at one observation-noise level.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PolicyRow {
    /// The checkpoint's id (as collected).
    pub policy: String,
    /// The observation noise, as recorded.
    pub noise: String,
    /// Episodes, and those that succeeded.
    pub episodes: usize,
    pub success_episodes: usize,
    /// Decision-step tuples.
    pub tuples: usize,
    /// Per annotation set: (Positive, labelled) among these tuples.
    pub positive: BTreeMap<String, (usize, usize)>,
}

/// One annotation set's counts.
#[derive(Debug, Clone, PartialEq)]
pub enum AnnotationSummary {
    /// Read: rows, Positive, failed (the rest are Negative).
    Read {
        rows: usize,
        positive: usize,
        failed: usize,
    },
    /// The set could not be read (the message says why).
    Unreadable(String),
}

/// The mean absolute mean and std of the latent and of the chunk (`meta/stats.json`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StatsSummary {
    pub latent_mean: f64,
    pub latent_std: f64,
    pub chunk_mean: f64,
    pub chunk_std: f64,
}

/// A dataset's summary ([`summarize`]); `Display` prints it as `dillo data inspect` does.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    /// The folder, as given.
    pub dir: String,
    pub episodes: usize,
    pub tuples: usize,
    pub shards: usize,
    pub latent_dim: usize,
    pub chunk_len: usize,
    pub action_dim: usize,
    /// Episodes that succeeded, and tuples read / tuples of successful episodes.
    pub success_episodes: usize,
    pub rows_read: usize,
    pub success_rows: usize,
    /// One row per (checkpoint, noise), in order.
    pub policies: Vec<PolicyRow>,
    /// Every annotation set under `annotations/`, by name.
    pub annotations: BTreeMap<String, AnnotationSummary>,
    /// `None` while the collection is unfinished.
    pub stats: Option<StatsSummary>,
}

/// Read every shard and annotation set of `ds` (at `dir`) and count.
pub fn summarize(ds: &Dataset, dir: &std::path::Path) -> Result<Summary, DataError> {
    let rows = ds.read_all()?;
    let info = ds.info();
    let mut annotations = BTreeMap::new();
    let mut sets = Vec::new();
    if let Ok(entries) = std::fs::read_dir(dir.join("annotations")) {
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            match load_annotations(ds, &name) {
                Ok(map) => {
                    let failed = map
                        .values()
                        .filter(|a| a.status == AnnotationStatus::Failed)
                        .count();
                    let positive = map
                        .values()
                        .filter(|a| a.status == AnnotationStatus::Ok && a.verdict.is_positive())
                        .count();
                    annotations.insert(
                        name.clone(),
                        AnnotationSummary::Read {
                            rows: map.len(),
                            positive,
                            failed,
                        },
                    );
                    sets.push((name, map));
                }
                Err(e) => {
                    annotations.insert(name, AnnotationSummary::Unreadable(e.to_string()));
                }
            }
        }
    }
    // Per (checkpoint, noise): the row, its episodes and its successful episodes.
    type Tally = (PolicyRow, BTreeSet<u64>, BTreeSet<u64>);
    let mut by_policy: BTreeMap<(String, String), Tally> = BTreeMap::new();
    for r in &rows {
        let noise = format!("{}", r.obs_noise);
        let (row, episodes, successes) = by_policy
            .entry((r.policy_id.clone(), noise.clone()))
            .or_insert_with(|| {
                (
                    PolicyRow {
                        policy: r.policy_id.clone(),
                        noise,
                        ..PolicyRow::default()
                    },
                    BTreeSet::new(),
                    BTreeSet::new(),
                )
            });
        episodes.insert(r.episode_id);
        if r.episode_success {
            successes.insert(r.episode_id);
        }
        row.tuples += 1;
        for (name, map) in &sets {
            if let Some(a) = map.get(&(r.episode_id, r.decision_index)) {
                if a.status == AnnotationStatus::Ok {
                    let e = row.positive.entry(name.clone()).or_default();
                    e.0 += a.verdict.is_positive() as usize;
                    e.1 += 1;
                }
            }
        }
    }
    let policies = by_policy
        .into_values()
        .map(|(mut row, episodes, successes)| {
            row.episodes = episodes.len();
            row.success_episodes = successes.len();
            row
        })
        .collect();
    let mean_abs = |v: &[f64]| v.iter().map(|x| x.abs()).sum::<f64>() / v.len().max(1) as f64;
    let stats = ds.stats()?.map(|s| StatsSummary {
        latent_mean: mean_abs(&s.latent.mean),
        latent_std: mean_abs(&s.latent.std),
        chunk_mean: mean_abs(&s.chunk.mean),
        chunk_std: mean_abs(&s.chunk.std),
    });
    Ok(Summary {
        dir: dir.display().to_string(),
        episodes: info.total_episodes,
        tuples: info.total_tuples,
        shards: info.shards.len(),
        latent_dim: info.dims.latent,
        chunk_len: info.dims.chunk_len,
        action_dim: info.dims.action_dim,
        success_episodes: rows
            .iter()
            .filter(|r| r.episode_success)
            .map(|r| r.episode_id)
            .collect::<BTreeSet<_>>()
            .len(),
        rows_read: rows.len(),
        success_rows: rows.iter().filter(|r| r.episode_success).count(),
        policies,
        annotations,
        stats,
    })
}

fn pct(part: usize, whole: usize) -> f64 {
    100.0 * part as f64 / whole.max(1) as f64
}

impl fmt::Display for Summary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "dataset {}", self.dir)?;
        writeln!(
            f,
            "  episodes {}  tuples {}  shards {}  D_z {}  k {}  action_dim {}",
            self.episodes,
            self.tuples,
            self.shards,
            self.latent_dim,
            self.chunk_len,
            self.action_dim
        )?;
        writeln!(
            f,
            "  successful episodes {} ({:.1} %), tuples from successful episodes {:.1} %",
            self.success_episodes,
            pct(self.success_episodes, self.episodes),
            pct(self.success_rows, self.rows_read)
        )?;
        for (name, a) in &self.annotations {
            if let AnnotationSummary::Unreadable(e) = a {
                writeln!(f, "  annotations '{name}': {e}")?;
            }
        }
        writeln!(
            f,
            "  {:<32} {:>6} {:>9} {:>7} {:>8}  positive share by annotation set",
            "checkpoint", "noise", "episodes", "success", "tuples"
        )?;
        for p in &self.policies {
            let labels: Vec<String> = p
                .positive
                .iter()
                .map(|(n, (pos, total))| format!("{n} {:.1} % of {total}", pct(*pos, *total)))
                .collect();
            writeln!(
                f,
                "  {:<32} {:>6} {:>9} {:>6.1}% {:>8}  {}",
                p.policy,
                p.noise,
                p.episodes,
                pct(p.success_episodes, p.episodes),
                p.tuples,
                labels.join(", ")
            )?;
        }
        for (name, a) in &self.annotations {
            if let AnnotationSummary::Read {
                rows,
                positive,
                failed,
            } = a
            {
                writeln!(
                    f,
                    "  annotations '{name}': {rows} rows, {positive} positive, {} negative, {failed} failed",
                    rows - positive - failed
                )?;
            }
        }
        match &self.stats {
            Some(s) => writeln!(
                f,
                "  stats: latent mean|.| {:.3} std {:.3}; chunk mean|.| {:.3} std {:.3}",
                s.latent_mean, s.latent_std, s.chunk_mean, s.chunk_std
            ),
            None => writeln!(
                f,
                "  stats: not written yet (collection unfinished: rerun `dillo collect` to resume)"
            ),
        }
    }
}
