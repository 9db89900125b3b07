//! Errors of the policy crate.
use std::path::PathBuf;

/// Everything that can go wrong when building, running, saving or loading a policy.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// A tensor operation failed.
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
    /// Building, loading or training parameters failed.
    #[error(transparent)]
    Nn(#[from] dillo_nn::NnError),
    /// The simulator failed.
    #[error("simulator error: {0}")]
    Sim(#[from] dillo_sim::SimError),
    /// An input (observation, latent, chunk) has the wrong shape or non-finite values.
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// A configuration value is out of range.
    #[error("invalid configuration: {0}")]
    InvalidConfig(String),
    /// A checkpoint could not be read or does not match what it claims to be.
    #[error("checkpoint {path}: {msg}")]
    Checkpoint {
        /// The checkpoint folder or file.
        path: PathBuf,
        /// What is wrong with it.
        msg: String,
    },
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// JSON (de)serialisation failed.
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, PolicyError>;

impl PolicyError {
    pub(crate) fn ckpt(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        PolicyError::Checkpoint {
            path: path.into(),
            msg: msg.into(),
        }
    }
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        PolicyError::Io {
            path: path.into(),
            source,
        }
    }
}

impl From<dillo_sim::atomic::AtomicError> for PolicyError {
    fn from(e: dillo_sim::atomic::AtomicError) -> Self {
        PolicyError::io(e.path, e.source)
    }
}
