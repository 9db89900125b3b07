//! The data types the whole pipeline shares: latents, action chunks, policy metadata.
use serde::{Deserialize, Serialize};

use crate::error::{PolicyError, Result};

/// A policy latent z_t = E(o_t): a flat, finite f32 vector of length D_z.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Latent {
    data: Vec<f32>,
}

impl Latent {
    /// A latent from its values; fails on an empty vector or non-finite values.
    pub fn new(data: Vec<f32>) -> Result<Self> {
        if data.is_empty() {
            return Err(PolicyError::InvalidInput(
                "a latent needs at least one value".into(),
            ));
        }
        check_finite("latent", &data)?;
        Ok(Self { data })
    }

    /// D_z, the number of values.
    pub fn dim(&self) -> usize {
        self.data.len()
    }

    /// The values.
    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }

    /// The values, consumed.
    pub fn into_vec(self) -> Vec<f32> {
        self.data
    }

    /// Fails unless the latent has `dim` values.
    pub fn expect_dim(&self, dim: usize) -> Result<()> {
        if self.data.len() != dim {
            return Err(PolicyError::InvalidInput(format!(
                "latent has {} values, the policy's D_z is {dim}",
                self.data.len()
            )));
        }
        Ok(())
    }
}

/// An action chunk a_{t:t+k}: `k` actions of `action_dim` values each, row-major (action after
/// action), finite and within `[-1, 1]` (MetaWorld's action box).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionChunk {
    k: usize,
    action_dim: usize,
    data: Vec<f32>,
}

impl ActionChunk {
    /// A chunk from `k * action_dim` row-major values; fails on a shape mismatch, non-finite values
    /// or values outside `[-1, 1]`.
    pub fn new(k: usize, action_dim: usize, data: Vec<f32>) -> Result<Self> {
        if k == 0 || action_dim == 0 {
            return Err(PolicyError::InvalidInput(format!(
                "an action chunk needs k >= 1 and action_dim >= 1 (got {k} x {action_dim})"
            )));
        }
        if data.len() != k * action_dim {
            return Err(PolicyError::InvalidInput(format!(
                "action chunk {k} x {action_dim} needs {} values, got {}",
                k * action_dim,
                data.len()
            )));
        }
        check_finite("action chunk", &data)?;
        if let Some(i) = data.iter().position(|a| a.abs() > 1.0) {
            return Err(PolicyError::InvalidInput(format!(
                "action chunk value {i} is {} (actions lie in [-1, 1])",
                data[i]
            )));
        }
        Ok(Self {
            k,
            action_dim,
            data,
        })
    }

    /// Chunk length k (env steps executed open-loop).
    pub fn k(&self) -> usize {
        self.k
    }

    /// Values per action (4 for MetaWorld: xyz hand displacement, gripper effort).
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// `[k, action_dim]`.
    pub fn shape(&self) -> [usize; 2] {
        [self.k, self.action_dim]
    }

    /// Action `i` of the chunk.
    ///
    /// # Panics
    /// If `i >= k`.
    pub fn action(&self, i: usize) -> &[f32] {
        &self.data[i * self.action_dim..(i + 1) * self.action_dim]
    }

    /// The actions in order.
    pub fn actions(&self) -> impl Iterator<Item = &[f32]> {
        self.data.chunks_exact(self.action_dim)
    }

    /// All values, flattened row-major (the student projects this vector to one token).
    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }

    /// The values, consumed.
    pub fn into_vec(self) -> Vec<f32> {
        self.data
    }
}

pub(crate) fn check_finite(what: &str, data: &[f32]) -> Result<()> {
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        return Err(PolicyError::InvalidInput(format!(
            "{what} value {i} is {} (values must be finite)",
            data[i]
        )));
    }
    Ok(())
}

/// Check an observation: `obs_dim` finite values.
pub fn validate_obs(obs: &[f64], obs_dim: usize) -> Result<()> {
    if obs.len() != obs_dim {
        return Err(PolicyError::InvalidInput(format!(
            "observation has {} values, expected {obs_dim}",
            obs.len()
        )));
    }
    if let Some(i) = obs.iter().position(|v| !v.is_finite()) {
        return Err(PolicyError::InvalidInput(format!(
            "observation value {i} is {} (values must be finite)",
            obs[i]
        )));
    }
    Ok(())
}

/// Which learning algorithm produced a policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Algo {
    /// Soft actor-critic over action chunks ([`crate::sac`]).
    Sac,
    /// ACT-style imitation policy ([`crate::act`]).
    Act,
}

impl std::fmt::Display for Algo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Algo::Sac => "sac",
            Algo::Act => "act",
        })
    }
}

/// A success rate measured over evaluation episodes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SuccessStats {
    /// Successful episodes.
    pub successes: usize,
    /// Episodes run.
    pub episodes: usize,
    /// `successes / episodes`.
    pub rate: f64,
    /// Lower end of the 95 % Wilson interval.
    pub wilson_lo: f64,
    /// Upper end of the 95 % Wilson interval.
    pub wilson_hi: f64,
    /// Standard deviation of the Gaussian observation noise used.
    pub obs_noise: f64,
    /// MT1 seed of the (held-out) variants evaluated on.
    pub variant_seed: u32,
}

impl std::fmt::Display for SuccessStats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:.1} % ({}/{}), 95 % Wilson [{:.1}, {:.1}] %",
            100.0 * self.rate,
            self.successes,
            self.episodes,
            100.0 * self.wilson_lo,
            100.0 * self.wilson_hi
        )
    }
}

/// How expert data entered training (recorded in every checkpoint).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExpertSeeding {
    /// Scripted-expert episodes used (replay-buffer seed for SAC, demonstrations for ACT).
    pub episodes: usize,
    /// Std of the Gaussian noise added to expert actions.
    pub action_noise: f64,
    /// Fraction of each SAC batch drawn from the expert buffer (0 for ACT).
    pub batch_fraction: f64,
    /// Whether the actor was warm-started by behaviour cloning.
    pub bc_warm_start: bool,
    /// Weight of the behaviour-cloning term in every SAC actor update (0: none).
    #[serde(default)]
    pub bc_weight: f64,
}

/// What every policy says about itself; stored as the JSON half of a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyMeta {
    /// Checkpoint format tag, `dillo-policy/1`.
    pub format: String,
    /// The algorithm.
    pub algo: Algo,
    /// Names of the tasks the policy was trained on, as the environment calls them (one MetaWorld
    /// task such as `drawer-open-v3` for SAC; three for the MetaWorld ACT; LIBERO's
    /// `"<suite>/<task>"` names for an ACT trained through the bridge).
    pub tasks: Vec<String>,
    /// Observation length (39 for MetaWorld, 24 for the LIBERO adapter).
    pub obs_dim: usize,
    /// Values per action (4 for MetaWorld, 7 for LIBERO).
    pub action_dim: usize,
    /// Chunk length k.
    pub k: usize,
    /// D_z, the latent length.
    pub latent_dim: usize,
    /// Environment steps of training behind this checkpoint.
    pub train_env_steps: u64,
    /// Gradient updates behind this checkpoint.
    pub train_updates: u64,
    /// Training wall time, seconds (summed over resumed runs).
    pub train_wall_s: f64,
    /// Success measured when the checkpoint was written, if any.
    pub measured_success: Option<SuccessStats>,
    /// Expert data in training, `None` for pure RL.
    pub expert_seeding: Option<ExpertSeeding>,
    /// The command line that trained it.
    pub command: String,
    /// Why it was written: `threshold-0.50`, `final`, ...
    pub label: String,
    /// Algorithm-specific network configuration (JSON object).
    pub net: serde_json::Value,
}

/// Current checkpoint format tag.
pub const FORMAT: &str = "dillo-policy/1";

impl PolicyMeta {
    /// The metadata of a freshly initialised, untrained policy (label `init`, no training counts).
    pub fn untrained(
        algo: Algo,
        tasks: Vec<String>,
        shape: (usize, usize, usize, usize),
        net: serde_json::Value,
    ) -> Self {
        let (obs_dim, action_dim, k, latent_dim) = shape;
        Self {
            format: FORMAT.to_string(),
            algo,
            tasks,
            obs_dim,
            action_dim,
            k,
            latent_dim,
            train_env_steps: 0,
            train_updates: 0,
            train_wall_s: 0.0,
            measured_success: None,
            expert_seeding: None,
            command: String::new(),
            label: "init".into(),
            net,
        }
    }
}
