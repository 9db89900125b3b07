//! ACT-style imitation policy (placeholder; see the crate report).
use std::path::Path;

use candle_core::Device;

use crate::error::{PolicyError, Result};

/// The multi-task ACT policy.
pub struct ActPolicy;

impl ActPolicy {
    /// Load a checkpoint.
    pub fn load(dir: &Path, _dev: &Device) -> Result<Box<dyn crate::Policy>> {
        Err(PolicyError::ckpt(
            dir,
            "ACT policies are not implemented yet",
        ))
    }
}
