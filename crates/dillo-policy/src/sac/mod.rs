//! Soft actor-critic over action chunks.
//!
//! One decision executes a whole chunk of k actions open-loop, so SAC's "action" is the flattened
//! `k x 4` chunk: the critics read `(o_t, a_{t:t+k})`, the reward of a transition is the (scaled) sum
//! of the k env rewards, and the bootstrap discount is `gamma^k` (`gamma^len` for a chunk cut short by
//! the episode end; truncation is bootstrapped, MetaWorld never terminates). Entropy is tuned
//! automatically towards `-(k * 4)`. The actor is a tanh-squashed Gaussian whose trunk
//! (`obs -> hidden -> hidden`, ReLU) ends in the latent z_t (D_z = `hidden`); the mean and log-std
//! heads read only z_t, so [`Policy::propose`] needs nothing but the latent.
//!
//! ## Default k = 5
//! 500 env steps become 100 decisions. Longer chunks shorten the horizon (gamma^k = 0.951 per decision
//! with gamma = 0.99) and make each critic update cover more env time, which matters on a 2-core CPU
//! where gradient updates, not physics, dominate the cost (one update per decision); but the action
//! space grows as 4k and open-loop execution loses reactivity (the drawer handle and the soccer ball
//! need corrections within ~10 steps, the scripted experts re-plan every step). k = 5 keeps a 20-value
//! chunk that SAC handles, moves the hand at most 5 cm open-loop, and runs 5x fewer updates per env
//! step than k = 1.
//!
//! ## Expert seeding
//! With `expert_episodes > 0`, scripted-expert episodes (with Gaussian action noise, chunked the same
//! way) fill a separate buffer and a fraction `expert_fraction` of every batch comes from it (as in
//! RLPD); `bc_warm_start_updates > 0` also pre-trains the actor mean by behaviour cloning. Both are
//! recorded in the checkpoint metadata ([`crate::ExpertSeeding`]). `expert_episodes = 0` is pure SAC.
//!
//! One file per concern: [`config`] (the algorithm's settings), [`net`] (actor and twin critics),
//! [`policy`] (the trained policy behind [`Policy`]), [`train`] (the trainer and its resume state).
//! The run settings both algorithms share are [`crate::run`].

mod config;
pub(crate) mod net;
mod policy;
mod train;

pub use crate::run::PolicyTrainConfig;
pub(crate) use crate::run::{log_line, progress_bar};
pub use config::SacConfig;
pub use net::SacNet;
pub use policy::SacPolicy;
pub use train::{EvalRecord, SacTrainer, UpdateStats};
