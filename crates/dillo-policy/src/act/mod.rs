//! An ACT-style imitation policy (state-based, multi-task, no CVAE).
//!
//! The observation is split into tokens ([`ActNet::tokens`]; MetaWorld's 39 values into 5: hand +
//! gripper, object pose, previous hand + gripper, previous object pose, goal), each projected to the
//! embedding width; a task-embedding token is prepended and a learned position embedding added. A pre-LayerNorm transformer encoder turns these
//! 6 tokens into a memory; its mean over tokens is the latent z_t (D_z = `embed`, 64). A decoder of
//! `chunk` (20) learned queries self-attends and cross-attends to the memory; each query's output goes
//! to a Gaussian-mixture head (5 modes, diagonal) over the action values of that step (4 for
//! MetaWorld, 7 for LIBERO). Trained by maximum likelihood on scripted-expert demonstrations
//! (executed with action noise, labelled with the clean expert action, successful episodes only) of
//! all its tasks: the three MetaWorld tasks ([`ActTrainer::train`]), or any environment's
//! demonstrations ([`Demos::add_episode`], [`ActTrainer::train_on`] with that environment's
//! evaluation).
//!
//! `propose` samples, per step, a mode from the mixture weights and a value from its Gaussian
//! (clamped to `[-1, 1]`); `act` takes the mean of the most likely mode at every step.
//!
//! By concern: [`config`] (the network's shape and the training settings), `model` (the
//! transformer and its mixture head), [`policy`] (the trained policy behind [`crate::Policy`]),
//! [`demos`] (demonstrations and their collection from MetaWorld's experts) and [`train`].
pub mod config;
pub mod demos;
mod model;
pub mod policy;
pub mod train;

pub use config::{lr_schedule, ActConfig, ActNet};
pub use demos::{collect_demos, Demos};
pub use policy::ActPolicy;
pub use train::{ActEvalRecord, ActEvaluator, ActTrainer};
