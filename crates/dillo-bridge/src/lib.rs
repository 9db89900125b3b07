//! # dillo-bridge
//!
//! Environments that live in another process, behind dillo-sim's [`dillo_sim::Env`] trait. The
//! first user is LIBERO, which only exists in Python: `bridges/libero/libero_adapter.py` serves it,
//! `bridges/dillo_bridge.py` holds the Python side of the protocol, and `bridges/toy_env.py` is a
//! dependency-free environment the tests drive.
//!
//! The protocol ([`protocol`], `docs/bridge.md`) is a length-prefixed binary exchange on the
//! child's stdin/stdout: HELLO, RESET (task + initial-state index), STEP, PRIVILEGED, SNAPSHOT /
//! RESTORE, RENDER, BENCH and CLOSE. Every request has a deadline; a process that misses it is
//! killed, one that dies is reported with its exit status and the end of its stderr
//! ([`process`]). [`BridgePool`] runs N processes for parallel rollouts.
//!
//! ```no_run
//! use dillo_bridge::{BridgeCommand, BridgeEnv};
//! use dillo_sim::{Env, Reset};
//! let cmd = BridgeCommand::new("python3", &["bridges/toy_env.py"]);
//! let mut env = BridgeEnv::spawn(&cmd, Some("reach-near"))?;
//! let obs = env.reset(&Reset::init_state(0))?;
//! let step = env.step(&[0.5, 0.0])?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
pub mod bench;
pub mod demos;
pub mod env;
pub mod error;
pub mod libero;
pub mod pool;
pub mod process;
pub mod protocol;

pub use env::{privileged_from_json, BridgeEnv, RgbFrame};
pub use error::{BridgeError, Result};
pub use pool::BridgePool;
pub use process::{BridgeCommand, BridgeProcess};
pub use protocol::Hello;
