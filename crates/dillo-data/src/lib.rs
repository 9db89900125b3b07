//! # dillo-data
//!
//! The distillation dataset: one row per *decision step*, the tuple the paper calls
//! `tau = (z_t, a_{t:t+k}, privileged states, outcome)` before annotation.
//!
//! A dataset is a folder in the spirit of LeRobot's format:
//!
//! ```text
//! DIR/
//!   meta/info.json        features (dtype, shape), counts, shards, the collection config, versions
//!   meta/stats.json       mean/std/min/max of latents, chunks and observations
//!   meta/splits.json      train/test episode ids (written by `split`)
//!   data/shard-00000.parquet ...   decision steps (snappy Parquet, fixed-size-list columns)
//!   annotations/<teacher>/shard-00000.parquet ...   descriptions and verdicts
//! ```
//!
//! Predictions of any method are a separate table ([`predictions`]): one row per decision step and
//! method, written by `dillo predict` and the baselines, read by `dillo eval report`.
//!
//! Every file is written to a temporary name and renamed into place, so a killed run never leaves a
//! partial shard; `info.json` is rewritten after each shard, so it always describes complete shards.
//! Read it back with [`Dataset::open`] (validates schema, dimensions, finiteness and counts) or with
//! pyarrow/pandas (`pd.read_parquet("DIR/data")`).

pub mod annotations;
pub mod checksum;
pub mod dataset;
pub mod error;
pub mod frames;
pub mod groups;
pub mod predictions;
pub mod ratings;
pub mod record;
pub mod sampling;
pub mod split;
pub mod stats;
pub mod summary;
mod table;

pub use annotations::{Annotation, AnnotationStatus, Verdict};
pub use dataset::{Dataset, DatasetInfo, DatasetWriter, Dims, ShardInfo, VerifyReport};
pub use error::DataError;
pub use predictions::{read_predictions, write_predictions, PredictionRow};
pub use ratings::{FactScore, Rating, RatingLog};
pub use record::{ChunkStates, DecisionStep};
pub use sampling::SamplingMode;
pub use split::{Split, SplitBy, SplitConfig, Splits};
