//! # dillo-baselines
//!
//! The paper's description baselines, run on the student's own backbone (Gemma-3) with the appendix
//! prompts:
//!
//! - **Zero-Shot** ([`Method::Zs`]): the current observation `o_t` and the task;
//! - **Few-Shot** ([`Method::Fs`]): the same plus 3 demonstrations `(o_t, d_T)` from the train split;
//! - **Few-Shot Captioning** ([`Method::Cap`]): `o_t` *and the true* `o_{t+k}`, with 3 demonstrations
//!   `(o_t, o_{t+k}, d_T)`: it captions what happened, so it is an oracle, not a predictor.
//!
//! **These are text-observation LLM baselines, not the paper's VLM baselines.** The backbone is
//! text-only and no renderer exists yet, so an observation is the compact text line of the appendix
//! prompt, `Gripper: [x, y, z, openness] Object: [x, y, z]`, read from the privileged chunk states
//! ([`render`]); the target position is in the prompt's header.
//!
//! - [`render`]: observations as text;
//! - [`prompt`]: the appendix prompts;
//! - [`run`]: loading a split, choosing demonstrations, resumable greedy generation, Parquet output.
pub mod prompt;
pub mod render;
pub mod run;

pub use prompt::{build_prompt, Demo, Method, PromptInput, TaskText};
pub use render::{render_observation, ObservationText};
pub use run::{
    load_baseline_data, run_method, BackboneDescriber, BaselineConfig, BaselineData,
    BaselineExample, Describer, MethodReport,
};

/// Errors of the baselines.
#[derive(Debug, thiserror::Error)]
pub enum BaselineError {
    /// Dataset, annotation or predictions I/O.
    #[error(transparent)]
    Data(#[from] dillo_data::DataError),
    /// The language model failed.
    #[error(transparent)]
    Lm(#[from] dillo_lm::LmError),
    /// Bad settings or input (unknown method, missing split, too few demonstrations).
    #[error("{0}")]
    Config(String),
    /// An output folder holds a run with other settings.
    #[error("{path}: {message}")]
    Mismatch {
        /// The run file.
        path: std::path::PathBuf,
        /// What differs.
        message: String,
    },
    /// File I/O.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: std::path::PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
}

impl BaselineError {
    pub(crate) fn io(path: impl Into<std::path::PathBuf>, source: std::io::Error) -> Self {
        BaselineError::Io {
            path: path.into(),
            source,
        }
    }
}
