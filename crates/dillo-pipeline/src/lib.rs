//! # dillo-pipeline
//!
//! The stages of the other crates wired end to end:
//! - [`manifest`]: shipped checkpoints (a policy and a student per task, f16, every file
//!   checksummed, provenance recorded) and their verification before loading;
//! - [`demo`]: the main job, describe-then-act on one task: a fresh held-out evaluation set, the
//!   student's verdicts and descriptions scored against the geometric teacher and the simulator's
//!   true transitions, then paired base vs steered episodes;
//! - [`counterfactual`]: critics and student verdicts trained on candidate groups, and their
//!   ranking metrics;
//! - [`ablation`]: the paper's ablation table over judges steered on the same paired episodes;
//! - [`steer_eval`]: `dillo steer eval`: the judge and control arms a run names, then paired
//!   base vs steered episodes;
//! - [`value`]: the value model of the counterfactual teacher's cheap variant;
//! - [`figures`]: qualitative figures (`dillo viz`) as SVG contact sheets;
//! - [`reproduce`]: the MetaWorld protocol (`dillo reproduce metaworld`): every stage of the three
//!   tasks as `dillo` commands ([`commands`]), then the report from what they wrote.
pub mod ablation;
pub mod commands;
pub mod counterfactual;
pub mod cues;
pub mod demo;
pub mod figures;
pub mod manifest;
pub mod replay;
pub mod reproduce;
pub mod service;
pub mod steer_eval;
pub mod value;

use std::path::{Path, PathBuf};

/// Errors of the pipeline: a stage failed, or an artifact is missing or corrupt.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("{path}: {message}")]
    Artifact { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{stage}: {message}")]
    Stage {
        stage: &'static str,
        message: String,
    },
    #[error("{0}")]
    Config(String),
}

impl PipelineError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    pub(crate) fn artifact(path: &Path, message: impl std::fmt::Display) -> Self {
        Self::Artifact {
            path: path.to_path_buf(),
            message: message.to_string(),
        }
    }

    pub(crate) fn stage(stage: &'static str, message: impl std::fmt::Display) -> Self {
        Self::Stage {
            stage,
            message: message.to_string(),
        }
    }
}

/// A steering error met inside a pipeline stage (replaying records, evaluating).
impl From<dillo_steer::SteerError> for PipelineError {
    fn from(e: dillo_steer::SteerError) -> Self {
        PipelineError::stage("steer", e)
    }
}

/// Result with [`PipelineError`].
pub type Result<T, E = PipelineError> = std::result::Result<T, E>;
