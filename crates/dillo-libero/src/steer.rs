//! Paired steering on LIBERO: base and steered arms of every episode from the same initial state
//! and policy seed, spread over a pool of environment processes.
use dillo_bridge::BridgePool;
use dillo_policy::Policy;
use dillo_sim::TaskVariant;
use dillo_steer::eval::{
    run_episode_pair, summarize_pairs, Control, EpisodePair, NamedControl, PairedReport,
};
use dillo_steer::{Judge, Steerer};

use serde::{Deserialize, Serialize};

use crate::suites::{by_suite, Episode};
use crate::Result;

/// What `dillo libero steer` writes.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SteerFile {
    /// The command line.
    pub command: String,
    /// Which judge steered (`student <path>`, `mlp critic on <data>`).
    pub judge: String,
    /// Policy checkpoint.
    pub policy: std::path::PathBuf,
    /// First initial state of every task.
    pub first_init: usize,
    /// Paired episodes per task.
    pub episodes_per_task: usize,
    /// Candidates per round, rounds, selection and fallback.
    pub steer: dillo_steer::SteerConfig,
    /// One report per suite, then one over all (`all`).
    pub reports: Vec<PairedReport>,
    /// Every pair (decisions not included).
    pub pairs: Vec<EpisodePair>,
}

/// Run both arms of every episode of `plan` (episode `i` seeds the policy with `seed + i`, so
/// the pairs do not depend on the number of processes), and the judge-free `controls`
/// (`deterministic`, `medoid`, `random`, `gripper`) on the same episodes and draws; pairs come
/// back in plan order, and `on_pair` sees each as it finishes.
#[allow(clippy::too_many_arguments)]
pub fn paired(
    pool: &mut BridgePool,
    policy: &dyn Policy,
    judge: &(dyn Judge + Sync),
    steerer: &Steerer,
    plan: &[Episode],
    seed: u64,
    controls: &[String],
    on_pair: impl Fn(&EpisodePair) + Sync,
) -> Result<Vec<EpisodePair>> {
    for c in controls {
        Control::simple(c)?;
    }
    let items: Vec<_> = plan.iter().cloned().enumerate().collect();
    pool.map(items, |env, (i, ep)| -> Result<EpisodePair> {
        let controls = controls
            .iter()
            .map(|name| {
                Ok(NamedControl {
                    name,
                    control: Control::simple(name)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        env.set_task(&ep.task)?;
        let variant = TaskVariant::from_params(ep.init_state, Vec::new());
        let pair = run_episode_pair(
            env, policy, judge, steerer, &ep.task, &variant, i, seed, &controls,
        )?;
        on_pair(&pair);
        Ok(pair)
    })
}

/// One report per suite (named after it), then one over every pair (named `all`).
pub fn reports_by_suite(steerer: &Steerer, pairs: &[EpisodePair]) -> Vec<PairedReport> {
    let mut out: Vec<PairedReport> = by_suite(pairs.iter().map(|p| (p.task.clone(), p.clone())))
        .into_iter()
        .map(|(suite, of_suite)| summarize_pairs(&suite, steerer, &of_suite))
        .collect();
    out.push(summarize_pairs("all", steerer, pairs));
    out
}

/// The per-suite tables of [`reports_by_suite`] as markdown, one section per suite.
pub fn reports_markdown(reports: &[PairedReport], judge: &str, n: usize, rounds: usize) -> String {
    let mut md = String::new();
    for r in reports {
        md.push_str(&format!("## {}\n\n", r.task));
        md.push_str(&r.to_markdown(judge, n, rounds));
        md.push('\n');
    }
    md
}
