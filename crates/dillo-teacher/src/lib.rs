//! # dillo-teacher
//!
//! The privileged teacher of DILLO's distillation: it sees what the student never will (the states
//! along the chunk, the future, the episode outcome) and writes, for each decision step, a description
//! `d_T` (1-3 sentences, the arm first, then the object) and a verdict `c_T` (Positive / Negative).
//!
//! Two teachers implement [`Teacher`]:
//! - [`GeometricTeacher`]: deterministic given a seed, offline, fast; varied phrasings built from the
//!   privileged geometry with the paper's direction words;
//! - [`OpenAiTeacher`]: any OpenAI-compatible chat-completions server (vLLM, llama.cpp, `dillo lm serve`,
//!   a hosted API), prompted with the schema of the paper's appendix, cached on disk.
//!
//! Beside them, the [`counterfactual`] teacher ranks the N candidates of one state by simulating
//! each and letting the base policy finish: q(s, a_j), the signal steering needs.

pub mod annotate;
pub mod counterfactual;
pub mod cues;
pub mod geometric;
pub mod labelling;
pub mod motion;
pub mod openai;
pub mod value;

pub use annotate::{annotate_dataset, AnnotateReport};
/// The registry itself (`dillo_tasks`), for `task_info::ProgressKind` and friends.
pub use dillo_tasks as task_info;
/// The task registry's card, under the teacher's historical name.
pub use dillo_tasks::TaskCard as TaskInfo;
pub use geometric::{GeometricTeacher, VerdictRule};
pub use motion::ChunkMotion;
pub use openai::{OpenAiConfig, OpenAiTeacher, TeacherFrames};

use dillo_data::{DecisionStep, Verdict};

/// A teacher's answer for one decision step.
#[derive(Debug, Clone, PartialEq)]
pub struct TeacherOutput {
    /// 1-3 sentences.
    pub description: String,
    /// Positive when the chunk advances the task.
    pub verdict: Verdict,
    /// Requests it took (1 for offline teachers).
    pub attempts: u32,
}

/// Errors of the teachers.
#[derive(Debug, thiserror::Error)]
pub enum TeacherError {
    /// The task is not one the teacher knows how to describe.
    #[error("no task description for '{0}'")]
    UnknownTask(String),
    /// The server could not be reached or kept failing.
    #[error("teacher server {url}: {message}")]
    Server { url: String, message: String },
    /// The server answered, but not with a usable description and verdict.
    #[error("unusable teacher answer after {attempts} attempts: {message}")]
    BadAnswer { attempts: u32, message: String },
    /// Configuration problems (missing API key variable, bad URL, ...).
    #[error("{0}")]
    Config(String),
    /// Dataset errors while annotating.
    #[error(transparent)]
    Data(#[from] dillo_data::DataError),
    /// Cache I/O.
    #[error("{path}: {source}")]
    Io {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
}

/// Something that describes and judges decision steps.
pub trait Teacher: Send + Sync {
    /// A stable identity recorded with every annotation (e.g. `geometric-progress-s42`).
    fn id(&self) -> String;

    /// Annotate one decision step.
    fn annotate(&self, step: &DecisionStep) -> Result<TeacherOutput, TeacherError>;

    /// Annotate many; the default is sequential, servers override it with bounded concurrency.
    fn annotate_many(&self, steps: &[DecisionStep]) -> Vec<Result<TeacherOutput, TeacherError>> {
        steps.iter().map(|s| self.annotate(s)).collect()
    }
}

impl From<dillo_tasks::UnknownTask> for TeacherError {
    fn from(e: dillo_tasks::UnknownTask) -> Self {
        TeacherError::UnknownTask(e.0)
    }
}
