//! The algorithm's settings.
use serde::{Deserialize, Serialize};

/// SAC hyper-parameters (defaults in brackets).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SacConfig {
    /// Chunk length k [5]; see the module docs.
    pub k: usize,
    /// Hidden width of actor and critics; the actor's is D_z [256].
    pub hidden: usize,
    /// Per-env-step discount; a chunk is discounted by `gamma^k` [0.99].
    pub gamma: f64,
    /// Polyak rate of the target critics [0.005].
    pub tau: f64,
    /// Adam learning rate of actor, critics and temperature [3e-4].
    pub lr: f64,
    /// Batch size [256].
    pub batch_size: usize,
    /// Replay capacity in chunk transitions [200000].
    pub buffer_capacity: usize,
    /// Multiplies every env reward before summing over the chunk [0.1] (MetaWorld rewards are in [0, 10]).
    pub reward_scale: f64,
    /// Initial entropy temperature alpha [0.1].
    pub init_alpha: f64,
    /// Entropy target; `None` = `-(k * action_dim)` [None].
    pub target_entropy: Option<f64>,
    /// Decisions with uniformly random chunks before learning starts [1000].
    pub warmup_decisions: usize,
    /// Gradient updates per decision [1].
    pub updates_per_decision: usize,
    /// Scripted-expert episodes in the expert buffer; 0 = pure SAC [0].
    pub expert_episodes: usize,
    /// Std of the Gaussian noise on expert actions [0.1].
    pub expert_action_noise: f64,
    /// Fraction of each batch from the expert buffer when it is used [0.5].
    pub expert_fraction: f64,
    /// Behaviour-cloning updates of the actor mean on expert data before SAC [0].
    pub bc_warm_start_updates: usize,
    /// Weight of a behaviour-cloning term in every actor update [0 = none]: the actor loss becomes
    /// `(alpha * log pi - Q) / mean|Q| + bc_weight * mean (tanh(mu) - a_expert)^2` on an expert
    /// mini-batch (TD3+BC's normalisation; 0.4 matches its alpha = 2.5). Needs an expert buffer.
    #[serde(default)]
    pub bc_weight: f64,
    /// A training episode ends this many env steps after its first success (bootstrapped) [50].
    pub post_success_steps: usize,
    /// Seed of initialisation, exploration and sampling [0].
    pub seed: u64,
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            k: 5,
            hidden: 256,
            gamma: 0.99,
            tau: 0.005,
            lr: 3e-4,
            batch_size: 256,
            buffer_capacity: 200_000,
            reward_scale: 0.1,
            init_alpha: 0.1,
            target_entropy: None,
            warmup_decisions: 1000,
            updates_per_decision: 1,
            expert_episodes: 0,
            expert_action_noise: 0.1,
            expert_fraction: 0.5,
            bc_warm_start_updates: 0,
            bc_weight: 0.0,
            post_success_steps: 50,
            seed: 0,
        }
    }
}
