//! Errors of the student crate.

/// What can go wrong building, training, saving or running a student.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// Backbone errors.
    #[error(transparent)]
    Lm(#[from] dillo_lm::LmError),
    /// Tensor errors.
    #[error("tensor: {0}")]
    Tensor(#[from] candle_core::Error),
    /// Parameter and optimiser errors (a missing, misshapen or non-finite tensor).
    #[error(transparent)]
    Nn(#[from] dillo_nn::NnError),
    /// Dataset errors.
    #[error(transparent)]
    Data(#[from] dillo_data::DataError),
    /// Inputs of the wrong shape or with non-finite values.
    #[error("invalid input: {0}")]
    Invalid(String),
    /// A configuration that cannot be used.
    #[error("configuration: {0}")]
    Config(String),
    /// A checkpoint that is missing, corrupt or does not match.
    #[error("checkpoint {path}: {message}")]
    Checkpoint {
        path: std::path::PathBuf,
        message: String,
    },
    /// I/O with the file it happened on.
    #[error("{path}: {source}")]
    Io {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
}

/// Result alias.
pub type Result<T> = std::result::Result<T, ModelError>;

impl ModelError {
    pub(crate) fn io(path: impl Into<std::path::PathBuf>, source: std::io::Error) -> Self {
        ModelError::Io {
            path: path.into(),
            source,
        }
    }
}
