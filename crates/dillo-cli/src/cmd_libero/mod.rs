//! `dillo libero`: the DILLO pipeline on LIBERO through the environment bridge — ACT from the
//! scripted demonstrations, success per checkpoint and suite, decision-step collection and paired
//! steering. Annotation, student training and evaluation are the usual `dillo annotate`,
//! `dillo train` and `dillo eval` on the collected dataset. One file per subcommand.
mod collect;
mod demos;
mod eval;
mod label;
mod report;
mod steer;
mod train_act;

use std::path::Path;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use dillo_bridge::{libero, BridgeCommand, BridgePool};
use dillo_libero::suites;
use dillo_policy::checkpoint;

#[derive(Args)]
pub struct LiberoArgs {
    #[command(subcommand)]
    command: LiberoCommand,
}

#[derive(Subcommand)]
enum LiberoCommand {
    /// Record scripted-expert demonstrations (as `dillo bridge demos --libero`) from sampled
    /// initial states (50 and above: fresh placements from LIBERO's own sampler), so that no
    /// demonstration starts where an evaluation, the collection or steering does.
    Demos(demos::DemosArgs),
    /// Train the ACT policy on all tasks of a demonstration folder (`dillo bridge demos --libero`),
    /// evaluating through the bridge on initial states no demonstration used; checkpoints at the
    /// success thresholds, every periodic evaluation's weights under OUT/evals, and OUT/final.
    TrainAct(train_act::TrainActArgs),
    /// Success of checkpoints per task and per suite, on held-out initial states.
    Eval(eval::EvalArgs),
    /// Roll out checkpoints x observation-noise levels on every task and write the decision steps
    /// as a dataset (one shard per checkpoint, noise level and task; a killed run resumes).
    Collect(collect::CollectArgs),
    /// The counterfactual teacher through the bridge: each state's N candidates simulated from a
    /// snapshot and finished by the base policy, q per candidate, as a groups folder (resumable,
    /// one process per worker, shards as `dillo counterfactual label`).
    Label(label::LabelArgs),
    /// Paired base vs steered episodes with a student (or the MLP critic) as the judge; one
    /// table per suite and one over all.
    Steer(steer::SteerArgs),
    /// The per-suite report (markdown and JSON) from what the other commands wrote.
    Report(report::ReportArgs),
}

/// Run `dillo libero ...`.
pub fn run(args: LiberoArgs) -> Result<()> {
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    match args.command {
        LiberoCommand::Demos(a) => demos::run(a, command),
        LiberoCommand::TrainAct(a) => train_act::run(a, command),
        LiberoCommand::Eval(a) => eval::run(a, command),
        LiberoCommand::Collect(a) => collect::run(a),
        LiberoCommand::Label(a) => label::run(a),
        LiberoCommand::Steer(a) => steer::run(a, command),
        LiberoCommand::Report(a) => report::run(a),
    }
}

/// The LIBERO processes to start.
#[derive(Args, Clone)]
struct Workers {
    /// Worker processes (each a LIBERO environment, ~2.5 GB of memory).
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Seconds to wait for a process's first answer (imports, scene loading).
    #[arg(long, default_value_t = 300.0)]
    startup_timeout: f64,
    /// Seconds to wait for any other answer (a new task's scene loads on first use).
    #[arg(long, default_value_t = 120.0)]
    timeout: f64,
}

impl Workers {
    /// A pool running the LIBERO adapter for `suites` (comma-separated).
    fn spawn_suites(&self, suites: &str) -> Result<BridgePool> {
        if self.workers == 0 {
            bail!("--workers must be at least 1");
        }
        let mut cmd: BridgeCommand = libero::libero_command(Some(suites))?;
        crate::cmd_bridge::set_timeouts(&mut cmd, self.startup_timeout, self.timeout)?;
        BridgePool::spawn(&cmd, self.workers, None).with_context(|| cmd.display())
    }

    /// A pool serving the suites of `tasks` only (fewer scenes to load).
    fn spawn(&self, tasks: &[String]) -> Result<BridgePool> {
        let mut names: Vec<&str> = tasks.iter().map(|t| suites::suite_of(t)).collect();
        names.sort_unstable();
        names.dedup();
        let mut pool = self.spawn_suites(&names.join(","))?;
        // every worker runs the same command: the first one's HELLO speaks for all
        let known = &pool.envs_mut()[0].hello().tasks;
        if let Some(t) = tasks.iter().find(|t| !known.contains(t)) {
            bail!("LIBERO has no task '{t}' (see `dillo bridge info --libero`)");
        }
        Ok(pool)
    }
}

fn progress(total: usize, what: &str) -> indicatif::ProgressBar {
    let pb = indicatif::ProgressBar::new(total as u64);
    pb.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{{elapsed_precise}} [{{bar:30}}] {{pos}}/{{len}} {what} (eta {{eta}}) {{msg}}"
        ))
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    pb
}

/// `tasks`, or every task of the policy at `path` when empty.
fn tasks_or_policy(tasks: Vec<String>, path: &Path) -> Result<Vec<String>> {
    if !tasks.is_empty() {
        return Ok(tasks);
    }
    Ok(checkpoint::read_meta(path)
        .with_context(|| format!("reading {}", path.display()))?
        .tasks)
}

fn ensure_parent(path: &Path) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    Ok(())
}
