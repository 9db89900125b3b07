//! Errors of the toolkit.

/// What can go wrong building, loading or training parameters.
#[derive(Debug, thiserror::Error)]
pub enum NnError {
    /// A tensor operation failed.
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
    /// A stored tensor the model needs is absent.
    #[error("tensor '{0}' is missing")]
    Missing(String),
    /// A stored tensor has another shape than the model's.
    #[error("tensor '{name}' has shape {found:?}, the model expects {expected:?}")]
    Shape {
        /// Its name.
        name: String,
        /// Its shape in the file.
        found: Vec<usize>,
        /// The model's shape.
        expected: Vec<usize>,
    },
    /// A stored tensor holds NaN or an infinity.
    #[error("tensor '{0}' holds a NaN or infinite value")]
    NonFinite(String),
    /// A request the toolkit cannot honour.
    #[error("{0}")]
    Invalid(String),
    /// Writing a file failed.
    #[error(transparent)]
    Write(#[from] dillo_atomic::AtomicError),
}

/// The toolkit's result type.
pub type Result<T> = std::result::Result<T, NnError>;
