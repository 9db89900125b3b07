//! # dillo-policy
//!
//! Robot policies whose latents DILLO reads: the [`Policy`] trait, the shared [`Latent`] and
//! [`ActionChunk`] types, chunked soft actor-critic ([`sac`]) for single MetaWorld tasks, an ACT-style
//! imitation policy ([`act`]) over all three tasks, atomic safetensors checkpoints ([`checkpoint`]) and
//! evaluation with Wilson intervals and observation-noise injection ([`eval`]) and checkpoint
//! selection on validation variants ([`select`]).
//!
//! The loop a caller runs (data collection, steering):
//!
//! ```no_run
//! use dillo_policy::{checkpoint, Policy};
//! use dillo_sim::{Env, MetaWorldEnv, Reset, Task, TaskVariant};
//! use rand::SeedableRng;
//! let dev = candle_core::Device::Cpu;
//! let policy = checkpoint::load_any("runs/sac-drawer/threshold-0.50".as_ref(), &dev)?;
//! let mut env = MetaWorldEnv::new(Task::DrawerOpen)?;
//! let obs = env.reset(&Reset::variant(&TaskVariant::mt1(Task::DrawerOpen, 1042, 0)?))?;
//! let z = policy.encode("drawer-open-v3", &obs)?;           // D_z = policy.meta().latent_dim
//! let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
//! let chunks = policy.propose(&z, "drawer-open-v3", &obs, 5, &mut rng)?; // 5 x [k, 4]
//! for a in chunks[0].actions() { env.step(a)?; }
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! Threads: candle's CPU matmuls use rayon; call [`set_threads`] once at start-up.
pub mod act;
pub mod checkpoint;
pub mod error;
pub mod eval;
pub mod replay;
pub mod run;
pub mod sac;
pub mod select;
pub mod types;

use std::path::Path;

use rand::RngCore;

pub use candle_core::Device;
pub use error::{PolicyError, Result};
pub use types::{validate_obs, ActionChunk, Algo, ExpertSeeding, Latent, PolicyMeta, SuccessStats};

/// A policy with a readable latent.
///
/// `encode` computes z_t = E(o_t) once per decision; `propose` draws chunks from the policy's action
/// distribution given that latent (and the observation, which ACT's decoder attends to); `act` is the
/// deterministic chunk (the distribution's mode or mean).
pub trait Policy: Send + Sync {
    /// What the policy is: D_z, k, action_dim, tasks, training step, measured success, ...
    fn meta(&self) -> &PolicyMeta;

    /// Mutable metadata (e.g. to record a fresh success measurement before saving).
    fn meta_mut(&mut self) -> &mut PolicyMeta;

    /// The latent z_t of observation `obs` (`obs_dim` values) for the task named `task` (one of
    /// [`PolicyMeta::tasks`], e.g. `drawer-open-v3`); deterministic.
    fn encode(&self, task: &str, obs: &[f64]) -> Result<Latent>;

    /// `n` independent samples of a `k x action_dim` chunk, with the spread of the action
    /// distribution scaled by `temperature` (the Gaussian standard deviations, before any
    /// squashing or clamping; `1.0` is the policy's own distribution). Steering uses `> 1` for more
    /// diverse candidates. Implementations check the temperature with the crate's rule (finite,
    /// > 0) and refuse one they cannot apply.
    fn propose_tempered(
        &self,
        latent: &Latent,
        task: &str,
        obs: &[f64],
        n: usize,
        temperature: f64,
        rng: &mut dyn RngCore,
    ) -> Result<Vec<ActionChunk>>;

    /// `n` independent samples from the policy's own distribution
    /// ([`Policy::propose_tempered`] at temperature 1).
    fn propose(
        &self,
        latent: &Latent,
        task: &str,
        obs: &[f64],
        n: usize,
        rng: &mut dyn RngCore,
    ) -> Result<Vec<ActionChunk>> {
        self.propose_tempered(latent, task, obs, n, 1.0, rng)
    }

    /// The deterministic chunk.
    fn act(&self, latent: &Latent, task: &str, obs: &[f64]) -> Result<ActionChunk>;

    /// Write the policy as a checkpoint folder (atomically).
    fn save(&self, dir: &Path) -> Result<()>;

    /// D_z.
    fn latent_dim(&self) -> usize {
        self.meta().latent_dim
    }

    /// Chunk length k.
    fn k(&self) -> usize {
        self.meta().k
    }

    /// Values per action.
    fn action_dim(&self) -> usize {
        self.meta().action_dim
    }
}

/// Set the number of CPU threads candle and rayon use (call once, before any tensor work).
///
/// `None` reads `DILLO_THREADS`, defaulting to 2. Sets `RAYON_NUM_THREADS` (which candle's matmul
/// reads) and builds rayon's global pool; returns the number in force.
pub fn set_threads(n: Option<usize>) -> usize {
    let n = n
        .or_else(|| {
            std::env::var("DILLO_THREADS")
                .ok()
                .and_then(|s| s.parse().ok())
        })
        .filter(|&n| n > 0)
        .unwrap_or(2);
    std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build_global();
    n
}

/// Check that a sampling temperature is a finite value > 0.
pub(crate) fn check_temperature(t: f64) -> Result<()> {
    if !(t.is_finite() && t > 0.0) {
        return Err(PolicyError::InvalidInput(format!(
            "sampling temperature must be a finite value > 0, got {t}"
        )));
    }
    Ok(())
}

/// Check that `task` is one the policy was trained on.
pub(crate) fn check_task(meta: &PolicyMeta, task: &str) -> Result<()> {
    if !meta.tasks.iter().any(|t| t == task) {
        return Err(PolicyError::InvalidInput(format!(
            "this {} policy was trained on {:?}, not {task}",
            meta.algo, meta.tasks
        )));
    }
    Ok(())
}

/// The sampling stream of one decision: episode `episode`, decision `decision` under `seed`.
///
/// Steering arms that share these streams differ only by which candidate they execute (common
/// random numbers): every arm draws its candidates of decision `j` of episode `i` from
/// `decision_rng(seed, i, j)`, whatever earlier decisions drew.
pub fn decision_rng(seed: u64, episode: u64, decision: u64) -> rand_chacha::ChaCha8Rng {
    use rand::SeedableRng;
    // SplitMix64 finalisers keep nearby (episode, decision) pairs far apart in seed space.
    let mix = |mut x: u64| {
        x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
        x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        x ^ (x >> 31)
    };
    rand_chacha::ChaCha8Rng::seed_from_u64(mix(mix(mix(seed) ^ episode) ^ decision))
}

#[cfg(test)]
mod decision_rng_tests {
    use super::decision_rng;
    use rand::RngCore;

    #[test]
    fn streams_repeat_per_key_and_differ_across_keys() {
        let a = decision_rng(7, 3, 11).next_u64();
        assert_eq!(a, decision_rng(7, 3, 11).next_u64());
        assert_ne!(a, decision_rng(7, 3, 12).next_u64());
        assert_ne!(a, decision_rng(7, 4, 11).next_u64());
        assert_ne!(a, decision_rng(8, 3, 11).next_u64());
        // (episode, decision) pairs that sum alike are distinct streams too
        assert_ne!(
            decision_rng(0, 1, 2).next_u64(),
            decision_rng(0, 2, 1).next_u64()
        );
    }
}
