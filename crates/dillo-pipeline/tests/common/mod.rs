//! What several integration tests of this crate share.
use std::path::PathBuf;

use dillo_pipeline::steer_eval::{JudgeSpec, RuleSpec, SteerEvalSpec};
use dillo_sim::Task;
use dillo_steer::{Describe, Fallback};

/// The shipped drawer-open folder (policy, critic, student).
pub fn shipped_drawer() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shipped/drawer-open-v3")
}

/// A short steering run with the shipped drawer-open critic: N = 3, one round, no controls.
pub fn shipped_critic_run(episodes: usize, seed: u64) -> SteerEvalSpec {
    SteerEvalSpec {
        task: Task::DrawerOpen,
        policy: None,
        judge: JudgeSpec::Shipped,
        shipped: shipped_drawer(),
        episodes,
        seed,
        variant_seed: 1042,
        rule: RuleSpec {
            n: Some(3),
            rounds: 1,
            selection: None,
            fallback: Fallback::FirstCandidate,
            deadline: None,
            proposal_temperature: 1.0,
        },
        describe: Describe::None,
        controls: vec![],
        value_model: None,
        oracle_finishes: 1,
        oracle_horizon: 100,
        fast: Default::default(),
    }
}
