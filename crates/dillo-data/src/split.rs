//! Train/test splits by episode or by task variant (held-out variants), seeded.
use std::collections::{BTreeMap, BTreeSet};

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::record::DecisionStep;
use crate::{DataError, Dataset, DatasetInfo};

/// What a split was made from: the dataset's shards and their row counts at `dillo data split`.
/// A dataset that has changed since (a collection resumed, shards added) makes the split stale:
/// its new rows would count as train whatever their variant.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SplitBasis {
    pub total_tuples: usize,
    pub total_episodes: usize,
    /// Shard file -> rows.
    pub shards: BTreeMap<String, usize>,
    /// SHA-256 over every shard's name and SHA-256, in order: the dataset's content hash (None when
    /// a shard has no checksum, or for splits made before it was recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub content_sha256: Option<String>,
}

impl SplitBasis {
    /// The basis of the dataset described by `info`.
    pub fn of(info: &DatasetInfo) -> Self {
        Self {
            total_tuples: info.total_tuples,
            total_episodes: info.total_episodes,
            shards: info
                .shards
                .iter()
                .map(|s| (s.file.clone(), s.tuples))
                .collect(),
            content_sha256: info
                .shards
                .iter()
                .map(|s| s.sha256.as_ref().map(|h| format!("{}:{h}\n", s.file)))
                .collect::<Option<String>>()
                .map(|listing| crate::checksum::sha256_hex(listing.as_bytes())),
        }
    }

    /// Whether a split made on `self` still holds for a dataset whose basis is `now`: the same
    /// shards and counts, and the same content where both record it.
    pub fn still_holds_for(&self, now: &SplitBasis) -> bool {
        let counts = self.total_tuples == now.total_tuples
            && self.total_episodes == now.total_episodes
            && self.shards == now.shards;
        let content = match (&self.content_sha256, &now.content_sha256) {
            (Some(a), Some(b)) => a == b,
            _ => true,
        };
        counts && content
    }
}

/// What a split keeps apart.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SplitBy {
    /// Whole episodes go to one side.
    Episode,
    /// Whole task variants go to one side: the test side has placements never seen in training.
    Variant,
}

/// Split settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SplitConfig {
    /// Episode or variant split. Default: variant.
    pub by: SplitBy,
    /// Fraction of episodes (or variants) on the test side. Default 0.1 (the authors' 90/10).
    pub test_fraction: f64,
    /// Shuffle seed. Default 42.
    pub seed: u64,
}

impl Default for SplitConfig {
    fn default() -> Self {
        Self {
            by: SplitBy::Variant,
            test_fraction: 0.1,
            seed: 42,
        }
    }
}

/// Shuffle `keys` and take `fraction` of them (rounded, at least one).
fn pick_fraction<T: Ord>(mut keys: Vec<T>, fraction: f64, rng: &mut ChaCha8Rng) -> BTreeSet<T> {
    keys.shuffle(rng);
    let n = ((keys.len() as f64 * fraction).round() as usize).max(1);
    keys.into_iter().take(n).collect()
}

/// Which side a row is on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Test,
}

impl std::str::FromStr for Split {
    type Err = DataError;
    fn from_str(s: &str) -> Result<Self, DataError> {
        match s {
            "train" => Ok(Split::Train),
            "test" => Ok(Split::Test),
            other => Err(DataError::Invalid(format!(
                "unknown split '{other}' (train | test)"
            ))),
        }
    }
}

/// `meta/splits.json`: the test episodes (all others are train).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Splits {
    pub config: SplitConfig,
    /// Episode ids on the test side.
    pub test_episodes: BTreeSet<u64>,
    /// Variant keys `(variant_seed, variant_index)` on the test side (variant splits only).
    pub test_variants: BTreeSet<(u32, u32)>,
    /// The data the split was made from ([`Splits::read`] refuses the split when the dataset no
    /// longer matches it). Absent in splits written before it was recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub basis: Option<SplitBasis>,
}

impl Splits {
    /// Assign episodes (or variants) to the test side, `test_fraction` of them rounded, at least one.
    pub fn make(rows: &[DecisionStep], config: SplitConfig) -> Result<Self, DataError> {
        if !(config.test_fraction > 0.0 && config.test_fraction < 1.0) {
            return Err(DataError::Invalid(format!(
                "test fraction must be in (0, 1), got {}",
                config.test_fraction
            )));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
        let fraction = config.test_fraction;

        let episodes: BTreeSet<u64> = rows.iter().map(|r| r.episode_id).collect();
        if episodes.len() < 2 {
            return Err(DataError::Invalid(
                "a split needs at least two episodes".into(),
            ));
        }
        let (test_episodes, test_variants) = match config.by {
            SplitBy::Episode => (
                pick_fraction(episodes.into_iter().collect(), fraction, &mut rng),
                BTreeSet::new(),
            ),
            SplitBy::Variant => {
                let variants: BTreeSet<(u32, u32)> = rows
                    .iter()
                    .map(|r| (r.variant_seed, r.variant_index))
                    .collect();
                if variants.len() < 2 {
                    return Err(DataError::Invalid(
                        "a variant split needs at least two task variants".into(),
                    ));
                }
                let test_variants =
                    pick_fraction(variants.into_iter().collect(), fraction, &mut rng);
                let test_episodes = rows
                    .iter()
                    .filter(|r| test_variants.contains(&(r.variant_seed, r.variant_index)))
                    .map(|r| r.episode_id)
                    .collect();
                (test_episodes, test_variants)
            }
        };
        Ok(Self {
            config,
            test_episodes,
            test_variants,
            basis: None,
        })
    }

    /// [`Splits::make`] over every row of `dataset`, recording its [`SplitBasis`].
    pub fn make_for(
        dataset: &Dataset,
        config: SplitConfig,
    ) -> Result<(Self, Vec<DecisionStep>), DataError> {
        let rows = dataset.read_all()?;
        let mut s = Self::make(&rows, config)?;
        s.basis = Some(SplitBasis::of(dataset.info()));
        Ok((s, rows))
    }

    /// [`Splits::make_for`], written to the dataset's `meta/splits.json` (atomically); returns
    /// the split and its test and train tuple counts.
    pub fn write_for(
        dataset: &Dataset,
        config: SplitConfig,
    ) -> Result<(Self, usize, usize), DataError> {
        let (splits, rows) = Self::make_for(dataset, config)?;
        let test_rows = rows
            .iter()
            .filter(|r| splits.test_episodes.contains(&r.episode_id))
            .count();
        let path = dataset.root().join(crate::dataset::SPLITS_FILE);
        let text = serde_json::to_string_pretty(&splits).expect("a split serialises");
        crate::dataset::write_atomic(&path, text.as_bytes())?;
        Ok((splits, test_rows, rows.len() - test_rows))
    }

    /// The test episodes of `dataset` for reading `split`: those of its split (checked by
    /// [`Splits::read`]); with no split every row is train, and asking for the test side is an error.
    pub fn test_episodes_of(dataset: &Dataset, split: Split) -> Result<BTreeSet<u64>, DataError> {
        match Self::read(dataset)? {
            Some(s) => Ok(s.test_episodes),
            None if split == Split::Test => Err(DataError::Invalid(format!(
                "{} has no meta/splits.json: run `dillo data split` first",
                dataset.root().display()
            ))),
            None => Ok(BTreeSet::new()),
        }
    }

    /// `meta/splits.json` of `dataset`, or `None` when it has none. A split whose basis no longer
    /// matches the dataset is an error that says what changed.
    pub fn read(dataset: &Dataset) -> Result<Option<Self>, DataError> {
        let path = dataset.root().join(crate::dataset::SPLITS_FILE);
        if !path.is_file() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path).map_err(|e| DataError::Io {
            path: path.clone(),
            source: e,
        })?;
        let s: Splits = serde_json::from_str(&text).map_err(|e| DataError::Meta {
            path: path.clone(),
            message: e.to_string(),
        })?;
        if let Some(b) = &s.basis {
            let now = SplitBasis::of(dataset.info());
            if !b.still_holds_for(&now) {
                return Err(DataError::Meta {
                    path,
                    message: format!(
                        "stale split: it was made when the dataset had {} rows of {} episodes in {} \
                         shards, and it now has {} rows of {} episodes in {}{}; run `dillo data \
                         split` again",
                        b.total_tuples,
                        b.total_episodes,
                        b.shards.len(),
                        now.total_tuples,
                        now.total_episodes,
                        now.shards.len(),
                        if b.shards == now.shards { " (the shards' content changed)" } else { "" }
                    ),
                });
            }
        }
        Ok(Some(s))
    }

    /// The side of a row.
    pub fn side(&self, row: &DecisionStep) -> Split {
        if self.test_episodes.contains(&row.episode_id) {
            Split::Test
        } else {
            Split::Train
        }
    }
}
