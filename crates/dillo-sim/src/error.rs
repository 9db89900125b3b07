//! Errors of the simulator crate.
use std::path::PathBuf;

/// Everything that can go wrong while loading, resetting or stepping a simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The MetaWorld assets are not where the set-up puts them.
    #[error("MetaWorld asset {path} not found: run `make setup` (or scripts/setup.sh), or set DILLO_CACHE to the cache that holds metaworld-3.1.1")]
    AssetsMissing { path: PathBuf },
    /// MuJoCo refused to compile a scene.
    #[error("MuJoCo could not load {path}: {message}")]
    ModelLoad { path: PathBuf, message: String },
    /// A body, site, geom or joint the task needs is missing from the scene.
    #[error("the scene has no {kind} named '{name}'")]
    MissingName { kind: &'static str, name: String },
    /// An unknown task name.
    #[error("unknown task '{0}' (known: drawer-open-v3, soccer-v3, sweep-into-v3)")]
    UnknownTask(String),
    /// An action of the wrong length or with non-finite values.
    #[error("invalid action: {0}")]
    InvalidAction(String),
    /// A task variant that cannot be used for this task.
    #[error("invalid task variant: {0}")]
    InvalidVariant(String),
    /// `step` before `reset`, or after the episode was truncated.
    #[error("{0}")]
    NotReady(&'static str),
    /// A snapshot that does not belong to this environment.
    #[error("invalid snapshot: {0}")]
    InvalidSnapshot(String),
    /// A parity fixture that cannot be read or parsed.
    #[error("fixture {path}: {message}")]
    Fixture { path: PathBuf, message: String },
    /// An environment in another process (see the `dillo-bridge` crate) failed.
    #[error("external environment {env}: {message}")]
    External { env: String, message: String },
    /// An I/O error with the file it happened on.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}
