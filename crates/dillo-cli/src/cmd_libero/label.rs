//! `dillo libero label`: the counterfactual teacher through the bridge.
use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use dillo_bridge::libero;
use dillo_libero::suites;

use crate::cmd_counterfactual::label::{policy_for, LabelRunArgs};

#[derive(Args)]
pub(super) struct LabelArgs {
    /// Task, `<suite>/<task>`.
    #[arg(long)]
    task: String,
    /// The base policy's checkpoint.
    #[arg(long)]
    policy: PathBuf,
    /// First initial state (LIBERO's stored states; steering evaluates from 35 on).
    #[arg(long, default_value_t = suites::COLLECT_FIRST_INIT)]
    first_init: usize,
    /// Initial states to cycle through (episode i starts from first-init + i % states).
    #[arg(long, default_value_t = suites::STEER_FIRST_INIT - suites::COLLECT_FIRST_INIT)]
    states: usize,
    /// Seconds to wait for a process's first answer (imports, scene loading).
    #[arg(long, default_value_t = 300.0)]
    startup_timeout: f64,
    /// Seconds to wait for any other answer.
    #[arg(long, default_value_t = 120.0)]
    timeout: f64,
    #[command(flatten)]
    run: LabelRunArgs,
}

pub(super) fn run(a: LabelArgs) -> Result<()> {
    let policy = policy_for(&a.policy, &a.task)?;
    let mut cmd = libero::libero_command(Some(suites::suite_of(&a.task)))?;
    crate::cmd_bridge::set_timeouts(&mut cmd, a.startup_timeout, a.timeout)?;
    let provenance = serde_json::json!({
        "policy": dillo_collect::policy_id(&a.policy),
        "first_init": a.first_init,
        "states": a.states,
    });
    a.run.run(|cfg, progress| {
        Ok(dillo_libero::label::label(
            &a.run.out,
            &cmd,
            policy.as_ref(),
            &a.task,
            a.first_init,
            a.states,
            provenance,
            cfg,
            progress,
        )?)
    })
}
