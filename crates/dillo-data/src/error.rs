//! Errors of the dataset crate; each names the file or field at fault.
use std::path::PathBuf;

/// What can go wrong reading or writing a dataset.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// I/O on a named file.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// A folder that is not a dillo dataset.
    #[error("{0} is not a dillo dataset (no meta/info.json): collect one with `dillo collect`")]
    NotADataset(PathBuf),
    /// Metadata that cannot be parsed or is inconsistent.
    #[error("{path}: invalid metadata: {message}")]
    Meta { path: PathBuf, message: String },
    /// A Parquet file that cannot be read or has the wrong schema.
    #[error("{path}: {message}")]
    Shard { path: PathBuf, message: String },
    /// A record whose values do not fit the dataset (dimensions, NaN/inf).
    #[error("invalid record (episode {episode}, decision {decision}): {message}")]
    Record {
        episode: u64,
        decision: u32,
        message: String,
    },
    /// Bad arguments (e.g. a split fraction outside (0, 1)).
    #[error("{0}")]
    Invalid(String),
}

impl DataError {
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.into(),
            source,
        }
    }
}
