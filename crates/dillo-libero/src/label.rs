//! The counterfactual teacher on LIBERO: the same labelling run as MetaWorld's
//! ([`dillo_teacher::labelling::label_run`]: units, resume, workers, shards), each worker with its
//! own bridge process, each episode starting from one of LIBERO's stored initial states. The
//! bridge's SNAPSHOT/RESTORE lets every candidate be simulated from the decision state.
use std::path::Path;

use dillo_bridge::{BridgeCommand, BridgeEnv};
use dillo_policy::Policy;
use dillo_sim::{Env, Start};
use dillo_teacher::labelling::{label_run, LabelRunConfig, LabelRunReport};
use dillo_teacher::TeacherError;

use crate::suites::INIT_STATES;
use crate::{LiberoError, Result};

/// Label `cfg.episodes` episodes of `task` with `policy` into the groups folder `out`, episode `i`
/// starting from initial state `first_init + i % states`. `cmd` starts one environment process
/// per worker (it must serve `task` and support snapshots); `provenance` names the inputs in
/// `meta/info.json`; `progress(done, total)` follows the units.
#[allow(clippy::too_many_arguments)]
pub fn label(
    out: &Path,
    cmd: &BridgeCommand,
    policy: &dyn Policy,
    task: &str,
    first_init: usize,
    states: usize,
    provenance: serde_json::Value,
    cfg: &LabelRunConfig,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<LabelRunReport> {
    if states == 0 || first_init + states > INIT_STATES {
        return Err(LiberoError::Invalid(format!(
            "initial states {first_init}..{} are not inside LIBERO's 0..{INIT_STATES}",
            first_init + states
        )));
    }
    let make_env = || -> std::result::Result<Box<dyn Env>, TeacherError> {
        let env = BridgeEnv::spawn(cmd, Some(task))
            .map_err(|e| TeacherError::Config(format!("{}: {e}", cmd.display())))?;
        if !env.hello().can_snapshot {
            return Err(TeacherError::Config(format!(
                "environment `{}` cannot snapshot, so candidates cannot be simulated from a state",
                env.hello().name
            )));
        }
        Ok(Box::new(env))
    };
    let starts: Vec<Start> = (first_init..first_init + states)
        .map(Start::InitState)
        .collect();
    Ok(label_run(
        out, &make_env, policy, task, &starts, provenance, cfg, progress,
    )?)
}
