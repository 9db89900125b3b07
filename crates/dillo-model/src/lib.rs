//! # dillo-model: the DILLO student
//!
//! A Language-Action World Model: from a policy latent `z_t` and a candidate action chunk
//! `a_{t:t+k}` alone, it writes what the chunk will do and whether it helps.
//!
//! ```text
//!   z_t ──norm──> P_z ─┐
//!                      ├─ sum (1 token) | concat (2 tokens) ──> soft prefix (NOT scaled by sqrt(H))
//!   a   ──norm──> P_a ─┘
//!   prompt-first: [BOS + chat-templated TASK PROMPT] [prefix] [<success>|<failure>] description <eos>
//! ```
//!
//! With the `prompt-first` placement (the paper's `X_in = [TASK PROMPT] ⊕ P_z(z) ⊕ P_a(a)`) the task
//! prompt's KV cache is computed once per task and shared by every candidate of every decision; with
//! the `token-first` verdict, the verdict of N candidates costs one batched forward of N x (1-2)
//! positions over that cache. See [`config`] for every option and its default.
pub mod checkpoint;
pub mod config;
pub mod critic;
pub mod error;
pub mod example;
pub mod groups;
pub mod normalize;
pub mod projector;
pub mod student;
pub mod student_groups;
pub mod train;
pub mod train_bench;
pub mod train_run;

pub use config::{Fusion, Placement, ProjectorKind, StudentConfig, TrainConfig, VerdictMode};
pub use error::{ModelError, Result};
pub use example::Example;
pub use normalize::Normalizer;
pub use student::{
    DescribeGroup, DescribeWhich, EvalGroup, EvalOptions, FastInference, Prediction, Student,
};
