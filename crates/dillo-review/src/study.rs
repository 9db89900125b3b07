//! The rating mode: a seeded, blinded sample of (decision step, method) items, and the raters'
//! ratings of them.
//!
//! A study lives in a folder: `study.json` (the settings and the sample, written once; the same
//! folder resumes the same study) and `ratings.jsonl` (append-only, [`dillo_data::RatingLog`]),
//! exported to `ratings.parquet` by [`Study::export`]. The page never learns which method wrote an
//! item: the server keeps the method and writes it into the rating itself. Each rater sees the items
//! in an order of their own (seeded by the study seed and the rater name), so position effects do
//! not line up with methods.
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{SystemTime, UNIX_EPOCH};

use dillo_data::{FactScore, Rating, RatingLog};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::catalog::{atomic_facts, Catalog};
use crate::ReviewError;

/// How a study samples its items. Defaults on the fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StudyConfig {
    /// Seed of the sample and of the raters' orders. Default 0.
    pub seed: u64,
    /// Items per method (fewer where a method described fewer steps). Default 30: with two
    /// methods, 60 items, the paper's study size.
    pub items_per_method: usize,
    /// Methods to compare (the teacher is `teacher:<set>`). Default: every method with
    /// descriptions, and the teacher.
    pub methods: Vec<String>,
}

impl Default for StudyConfig {
    fn default() -> Self {
        StudyConfig {
            seed: 0,
            items_per_method: 30,
            methods: Vec::new(),
        }
    }
}

/// One item: a description and verdict of one method for one decision step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StudyItem {
    pub item_id: u32,
    pub episode_id: u64,
    pub decision_index: u32,
    /// Kept on the server, never sent to the page.
    pub method: String,
    pub description: String,
    pub positive: bool,
}

/// `study.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StudySpec {
    pub format: String,
    pub config: StudyConfig,
    /// The dataset the items come from.
    pub data: PathBuf,
    pub items: Vec<StudyItem>,
}

const STUDY_FORMAT: &str = "dillo-study/1";

/// What the page gets for an item: no method.
#[derive(Debug, Clone, Serialize)]
pub struct BlindItem {
    pub item_id: u32,
    pub episode_id: u64,
    pub decision_index: u32,
    pub description: String,
    pub positive: bool,
    /// The atomic facts to score, as (slot, what the description says).
    pub facts: Vec<(&'static str, &'static str)>,
}

/// A rater's place in the study.
#[derive(Debug, Clone, Serialize)]
pub struct NextItem {
    pub rater: String,
    pub session: String,
    /// Items this rater has rated, of the total.
    pub done: usize,
    pub total: usize,
    /// The next item (None: all rated).
    pub item: Option<BlindItem>,
}

/// What the page sends for a rating.
#[derive(Debug, Clone, Deserialize)]
pub struct RatingInput {
    pub rater: String,
    pub item_id: u32,
    pub verdict_agree: bool,
    /// One score per atomic fact, in the order given.
    pub fact_scores: Vec<f64>,
}

/// An open study.
pub struct Study {
    dir: PathBuf,
    spec: StudySpec,
    log: Mutex<RatingLog>,
}

impl Study {
    /// Opens the study in `dir`, or samples a new one from `catalog` with `config`. An existing
    /// study whose settings differ from `config` is refused (a different study needs its own
    /// folder).
    pub fn open_or_create(
        dir: &Path,
        catalog: &Catalog,
        config: &StudyConfig,
    ) -> Result<Self, ReviewError> {
        let spec_path = dir.join("study.json");
        let spec = if spec_path.is_file() {
            let bytes = std::fs::read(&spec_path).map_err(|e| ReviewError::io(&spec_path, e))?;
            let spec: StudySpec = serde_json::from_slice(&bytes).map_err(|e| {
                ReviewError::Invalid(format!("{}: not a study ({e})", spec_path.display()))
            })?;
            if spec.format != STUDY_FORMAT {
                return Err(ReviewError::Invalid(format!(
                    "{}: format '{}', expected '{STUDY_FORMAT}'",
                    spec_path.display(),
                    spec.format
                )));
            }
            if &spec.config != config {
                return Err(ReviewError::Invalid(format!(
                    "{} holds a study with other settings ({}); use another --study folder",
                    dir.display(),
                    serde_json::to_string(&spec.config).expect("serialisable")
                )));
            }
            for it in &spec.items {
                if catalog.step((it.episode_id, it.decision_index)).is_none() {
                    return Err(ReviewError::Invalid(format!(
                        "{}: item {} is decision ({}, {}), which the dataset does not hold",
                        spec_path.display(),
                        it.item_id,
                        it.episode_id,
                        it.decision_index
                    )));
                }
            }
            spec
        } else {
            let spec = sample(catalog, config)?;
            std::fs::create_dir_all(dir).map_err(|e| ReviewError::io(dir, e))?;
            let bytes = serde_json::to_vec_pretty(&spec).expect("serialisable");
            dillo_data::dataset::write_atomic(&spec_path, &bytes)?;
            spec
        };
        let log = RatingLog::open(&dir.join("ratings.jsonl"))?;
        Ok(Study {
            dir: dir.to_path_buf(),
            spec,
            log: Mutex::new(log),
        })
    }

    /// The sample.
    pub fn spec(&self) -> &StudySpec {
        &self.spec
    }

    fn session(&self, rater: &str) -> String {
        let log = self.log.lock().expect("ratings lock");
        log.ratings()
            .iter()
            .find(|r| r.rater == rater)
            .map(|r| r.session.clone())
            .unwrap_or_else(|| format!("seed{}-{}", self.spec.config.seed, now_ms()))
    }

    /// The item order of `rater`.
    fn order(&self, rater: &str) -> Vec<usize> {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in rater.bytes() {
            h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
        let mut idx: Vec<usize> = (0..self.spec.items.len()).collect();
        idx.shuffle(&mut ChaCha8Rng::seed_from_u64(self.spec.config.seed ^ h));
        idx
    }

    /// Where `rater` stands and the next item they have not rated.
    pub fn next(&self, rater: &str) -> Result<NextItem, ReviewError> {
        dillo_data::ratings::validate_rater(rater).map_err(ReviewError::Invalid)?;
        let rated: std::collections::HashSet<u32> = self
            .log
            .lock()
            .expect("ratings lock")
            .ratings()
            .iter()
            .filter(|r| r.rater == rater)
            .map(|r| r.item_id)
            .collect();
        let item = self
            .order(rater)
            .into_iter()
            .map(|i| &self.spec.items[i])
            .find(|it| !rated.contains(&it.item_id))
            .map(|it| BlindItem {
                item_id: it.item_id,
                episode_id: it.episode_id,
                decision_index: it.decision_index,
                description: it.description.clone(),
                positive: it.positive,
                facts: atomic_facts(&it.description),
            });
        Ok(NextItem {
            rater: rater.to_string(),
            session: self.session(rater),
            done: rated.len(),
            total: self.spec.items.len(),
            item,
        })
    }

    /// Checks and saves one rating (synced to disk before it returns).
    pub fn rate(&self, input: &RatingInput) -> Result<Rating, ReviewError> {
        let item = self
            .spec
            .items
            .iter()
            .find(|it| it.item_id == input.item_id)
            .ok_or_else(|| ReviewError::Invalid(format!("no item {}", input.item_id)))?;
        let facts = atomic_facts(&item.description);
        if input.fact_scores.len() != facts.len() {
            return Err(ReviewError::Invalid(format!(
                "item {} has {} facts to score, the rating scores {}",
                item.item_id,
                facts.len(),
                input.fact_scores.len()
            )));
        }
        let session = self.session(&input.rater);
        let rating = Rating {
            rater: input.rater.clone(),
            session,
            item_id: item.item_id,
            episode_id: item.episode_id,
            decision_index: item.decision_index,
            method: item.method.clone(),
            shown_positive: item.positive,
            verdict_agree: input.verdict_agree,
            facts: facts
                .iter()
                .zip(&input.fact_scores)
                .map(|(&(slot, label), &score)| FactScore {
                    slot: slot.into(),
                    label: label.into(),
                    score,
                })
                .collect(),
            given_at_ms: now_ms(),
        };
        rating.validate().map_err(ReviewError::Invalid)?;
        self.log
            .lock()
            .expect("ratings lock")
            .append(rating.clone())?;
        Ok(rating)
    }

    /// Every rating so far.
    pub fn ratings(&self) -> Vec<Rating> {
        self.log.lock().expect("ratings lock").ratings().to_vec()
    }

    /// Writes `ratings.parquet` beside the log (atomically) and returns its path.
    pub fn export(&self) -> Result<PathBuf, ReviewError> {
        let path = self.dir.join("ratings.parquet");
        dillo_data::ratings::write_ratings_parquet(&path, &self.ratings())?;
        Ok(path)
    }
}

fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

/// Draws the items: per method, `items_per_method` of its described and verdicted steps (seeded),
/// then one shuffled list with ids in that order.
pub fn sample(catalog: &Catalog, config: &StudyConfig) -> Result<StudySpec, ReviewError> {
    let teacher = catalog.teacher_name().map(|t| format!("teacher:{t}"));
    let mut candidates: std::collections::BTreeMap<String, Vec<(u64, u32, String, bool)>> =
        Default::default();
    for key in catalog.keys() {
        if let (Some(t), Some(a)) = (&teacher, catalog.teacher(key)) {
            candidates.entry(t.clone()).or_default().push((
                key.0,
                key.1,
                a.description.clone(),
                a.verdict.is_positive(),
            ));
        }
        for p in catalog.predictions(key) {
            if let (Some(d), Some(pos)) = (&p.description, p.positive) {
                if !d.trim().is_empty() {
                    candidates.entry(p.method.clone()).or_default().push((
                        key.0,
                        key.1,
                        d.clone(),
                        pos,
                    ));
                }
            }
        }
    }
    let methods: Vec<String> = if config.methods.is_empty() {
        candidates.keys().cloned().collect()
    } else {
        for m in &config.methods {
            if !candidates.contains_key(m) {
                return Err(ReviewError::Invalid(format!(
                    "method '{m}' has no described, verdicted step here (methods: {})",
                    candidates.keys().cloned().collect::<Vec<_>>().join(", ")
                )));
            }
        }
        config.methods.clone()
    };
    if methods.is_empty() {
        return Err(ReviewError::Invalid(
            "nothing to rate: no method or teacher gave both a description and a verdict".into(),
        ));
    }
    if config.items_per_method == 0 {
        return Err(ReviewError::Invalid(
            "items per method must be at least 1".into(),
        ));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let mut drawn = Vec::new();
    for m in &methods {
        let mut pool = candidates[m].clone();
        pool.shuffle(&mut rng);
        pool.truncate(config.items_per_method);
        drawn.extend(pool.into_iter().map(|p| (m.clone(), p)));
    }
    drawn.shuffle(&mut rng);
    let items = drawn
        .into_iter()
        .enumerate()
        .map(
            |(i, (method, (episode_id, decision_index, description, positive)))| StudyItem {
                item_id: i as u32,
                episode_id,
                decision_index,
                method,
                description,
                positive,
            },
        )
        .collect();
    Ok(StudySpec {
        format: STUDY_FORMAT.into(),
        config: config.clone(),
        data: catalog.dataset().root().to_path_buf(),
        items,
    })
}
