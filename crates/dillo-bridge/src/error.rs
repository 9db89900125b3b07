//! Errors of the bridge.
use std::time::Duration;

/// What can go wrong talking to an environment process.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// The program could not be started.
    #[error("cannot start environment process `{program}`: {source}")]
    Spawn {
        /// The program.
        program: String,
        /// Why.
        source: std::io::Error,
    },
    /// The process did not answer in time; it has been killed.
    #[error("environment process `{program}` did not answer '{op}' within {timeout:?}; it was killed{stderr}")]
    Timeout {
        /// The program.
        program: String,
        /// The request.
        op: &'static str,
        /// The limit.
        timeout: Duration,
        /// The end of its stderr, formatted.
        stderr: String,
    },
    /// The process ended (crashed or exited) or closed its output.
    #[error("environment process `{program}` ended during '{op}' ({status}){stderr}")]
    Died {
        /// The program.
        program: String,
        /// The request.
        op: &'static str,
        /// Exit status, as text.
        status: String,
        /// The end of its stderr, formatted.
        stderr: String,
    },
    /// The environment answered with an error (the process keeps serving).
    #[error("environment `{env}` refused '{op}': {message}")]
    Refused {
        /// The environment's name.
        env: String,
        /// The request.
        op: &'static str,
        /// Its message.
        message: String,
    },
    /// An answer that does not follow the protocol.
    #[error("environment `{env}` sent a malformed answer to '{op}': {message}")]
    Protocol {
        /// The environment's name (or program before HELLO).
        env: String,
        /// The request.
        op: &'static str,
        /// What is wrong.
        message: String,
    },
    /// A request the caller should not have made (bad action, unknown task, ...).
    #[error("invalid request: {0}")]
    InvalidInput(String),
    /// Writing an output file or folder failed.
    #[error("{0}")]
    Io(#[from] dillo_sim::atomic::AtomicError),
    /// Writing a request failed.
    #[error("cannot write to environment process `{program}`: {source}")]
    Write {
        /// The program.
        program: String,
        /// Why.
        source: std::io::Error,
    },
}

/// Result alias of the bridge.
pub type Result<T> = std::result::Result<T, BridgeError>;
