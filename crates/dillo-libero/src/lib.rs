//! # dillo-libero
//!
//! The DILLO pipeline on LIBERO, driven through the environment bridge ([`dillo_bridge`]; the
//! Python side is `bridges/libero/`). The same pieces as on MetaWorld, on another environment:
//!
//! - [`suites`]: LIBERO's task names (`"<suite>/<task>"`), the adapter's 24-value observation as
//!   ACT tokens, and which fixed initial states each stage uses (demonstrations, evaluation,
//!   collection and steering never share one);
//! - [`act`]: the ACT policy ([`dillo_policy::act`]) trained multi-task on the scripted experts'
//!   demonstrations (`dillo bridge demos`), evaluated through the bridge while it trains, so its
//!   checkpoints span a competency spectrum;
//! - [`rollout`]: success of a policy per task and per suite, on a pool of environment processes;
//! - [`collect`]: roll-outs of checkpoints x observation-noise levels cut into decision steps,
//!   written as a [`dillo_data`] dataset (resumable, one shard per checkpoint, noise level and
//!   task) that `dillo annotate`, `dillo train` and `dillo eval` read as they read MetaWorld's;
//! - [`steer`]: paired base-versus-steered episodes with any [`dillo_steer::Judge`], one
//!   [`dillo_steer::eval::PairedReport`] per suite;
//! - [`report`]: the per-suite tables, read from what the stages wrote.
//!
//! Every episode is seeded from (seed, task, initial state) or its position in the plan, so the
//! results do not depend on the number of worker processes.
pub mod act;
pub mod collect;
pub mod label;
pub mod report;
pub mod rollout;
pub mod steer;
pub mod suites;

pub use rollout::{EpisodeOutcome, RolloutSettings};
pub use suites::{act_net, suite_of, Episode};

/// Errors of the LIBERO pipeline.
#[derive(Debug, thiserror::Error)]
pub enum LiberoError {
    #[error(transparent)]
    Bridge(#[from] dillo_bridge::BridgeError),
    #[error(transparent)]
    Policy(#[from] dillo_policy::PolicyError),
    #[error(transparent)]
    Collect(#[from] dillo_collect::CollectError),
    #[error(transparent)]
    Data(#[from] dillo_data::DataError),
    #[error(transparent)]
    Steer(#[from] dillo_steer::SteerError),
    #[error(transparent)]
    Teacher(#[from] dillo_teacher::TeacherError),
    #[error("{path}: {message}")]
    File {
        path: std::path::PathBuf,
        message: String,
    },
    #[error("{0}")]
    Invalid(String),
}

/// Result alias of this crate.
pub type Result<T, E = LiberoError> = std::result::Result<T, E>;
