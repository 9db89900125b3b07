//! # dillo-sim
//!
//! Simulators for DILLO, in the Gymnasium spirit plus what distillation and steering need beyond it:
//! privileged state (what the teacher sees), full-state snapshots (counterfactual labelling and paired
//! steering evaluation), and seeded task variants.
//!
//! The MetaWorld v3 tasks `drawer-open-v3`, `soccer-v3` and `sweep-into-v3` run natively on the MuJoCo
//! 3.17 C library (through `mujoco-rs`) and reproduce Python MetaWorld 3.1.1 on the same library to the
//! last bit (see [`parity`]). Scene assets come from the `metaworld` wheel, unpacked by
//! `scripts/setup.sh` (see [`assets`]).
//!
//! ```no_run
//! use dillo_sim::{Env, MetaWorldEnv, Reset, Task, TaskVariant};
//! let mut env = MetaWorldEnv::new(Task::DrawerOpen)?;
//! let variant = TaskVariant::mt1(Task::DrawerOpen, 42, 0)?;
//! let mut obs = env.reset(&Reset::variant(&variant))?;
//! let expert = dillo_sim::experts::ScriptedExpert::new(Task::DrawerOpen);
//! for _ in 0..500 {
//!     let step = env.step(&expert.act(&obs))?;
//!     obs = step.obs;
//!     if step.success || step.truncated { break; }
//! }
//! # Ok::<(), dillo_sim::SimError>(())
//! ```

pub mod assets;
pub use dillo_atomic as atomic;
pub mod env;
pub mod error;
pub mod experts;
pub mod metaworld;
pub mod mt19937;
pub mod parity;
pub(crate) mod physics;
pub mod render;
pub mod reward;
pub mod variants;

pub use env::{
    step_chunk, ChunkEnd, Contact, Env, EnvSpec, MetaWorldStepInfo, PrivilegedState, Reset,
    Snapshot, Start, Step, StepInfo,
};
pub use error::SimError;
pub use metaworld::{MetaWorldEnv, Task};
pub use variants::TaskVariant;
