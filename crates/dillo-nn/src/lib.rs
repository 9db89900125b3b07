//! The neural-network toolkit every trained part of dillo is built from: the policies (SAC, ACT),
//! the student's projectors and verdict head, and the MLP critic.
//!
//! It is candle_nn, plus the three things dillo needs that candle_nn leaves out:
//! - [`Params`]: a [`candle_nn::VarMap`] behind a [`candle_nn::VarBuilder`] whose new variables
//!   draw their initial values from a seeded generator, in creation order, so that a model built
//!   twice from one seed is the same model (candle's own initialisers are unseeded). Parameters
//!   are named by their builder path (`actor.l1.weight`), and load with every name, shape and
//!   value checked.
//! - [`LayerNorm`]: candle_nn's layer norm with a forward pass that gradients flow through
//!   (candle_nn's fused kernel has no backward pass, so training through it silently stops the
//!   gradient at the norm).
//! - [`AdamW`]: the update of [`candle_nn::AdamW`], with its moments and step count saved and
//!   restored ([`OptimizerState`]), so that a resumed run takes the steps of an uninterrupted one,
//!   and optional clipping by the gradients' global norm.
//!
//! Layers are candle_nn's: [`linear`] builds a [`candle_nn::Linear`] with PyTorch's initialisation.
pub mod error;
pub mod layers;
pub mod optim;
pub mod params;
pub mod random;

pub use candle_nn::{Linear, Module, ParamsAdamW, VarBuilder};
pub use error::{NnError, Result};
pub use layers::{
    frozen, layer_norm, linear, linear_scaled, linear_with, torch_uniform, LayerNorm,
    LAYER_NORM_EPS,
};
pub use optim::{AdamW, OptimizerState};
pub use params::Params;
pub use random::{randn, randn_vec};
