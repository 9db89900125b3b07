//! Error type of the crate.

/// Errors raised by `dillo-lm`.
#[derive(Debug, thiserror::Error)]
pub enum LmError {
    /// A tensor operation failed inside candle.
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
    /// Reading or writing a file failed.
    #[error("i/o error on {path}: {source}")]
    Io {
        /// The file involved.
        path: String,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A JSON file could not be parsed or written.
    #[error("json error in {path}: {source}")]
    Json {
        /// The file involved.
        path: String,
        /// The underlying error.
        #[source]
        source: serde_json::Error,
    },
    /// The checkpoint is not in the expected format (missing tensor, wrong shape, unknown architecture, ...).
    #[error("bad checkpoint: {0}")]
    Format(String),
    /// The model file is not in the cache (run `scripts/setup-models.sh`).
    #[error("model not found: {0} (run scripts/setup-models.sh to fetch it)")]
    ModelNotFound(String),
    /// The caller passed inconsistent arguments.
    #[error("invalid argument: {0}")]
    Invalid(String),
}

/// Result alias of the crate.
pub type Result<T> = std::result::Result<T, LmError>;

impl LmError {
    /// Wraps an `std::io::Error` with the path it concerns.
    pub fn io(path: impl AsRef<std::path::Path>, source: std::io::Error) -> Self {
        LmError::Io {
            path: path.as_ref().display().to_string(),
            source,
        }
    }
    /// Wraps a `serde_json::Error` with the path it concerns.
    pub fn json(path: impl AsRef<std::path::Path>, source: serde_json::Error) -> Self {
        LmError::Json {
            path: path.as_ref().display().to_string(),
            source,
        }
    }
}
