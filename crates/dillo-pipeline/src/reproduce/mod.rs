//! The MetaWorld protocol (`dillo reproduce metaworld`) for all three tasks with the project's own
//! commands (each a child process a user can rerun), every stage skipped when its output is complete,
//! then `results/metaworld/report.md` in the paper's layout next to the paper's numbers.
//!
//! Per task, under `RUNS/<task>/`:
//! - `policy/`: SAC, checkpoints at 20/50/80 % + final, and `best/` chosen on validation variants;
//! - `data/`: the spectrum x observation noise 0 and 0.05, geometric annotations, split by variant;
//! - `student-main/` (the paper's 3-stage curriculum, token-first verdicts), `student-head/` (the
//!   verdict head trained verdict-only from `student-main/after-stage2`: the "verdict only" ablation
//!   and the fast judge), `student-stage3-only/` (the "stage-3 only" ablation);
//! - `eval/`: the students' and the MLP critic's predictions on the test split (the generating
//!   students describe an evenly spread sample); `baselines/`: ZS / FS / CAP on the same backbone;
//! - `steer/`: paired base vs steered episodes on held-out variants with the multistage student, the
//!   head (also with the max-p rule) and the MLP critic, and the oracle diagnostic;
//! - `cf/`: the counterfactual teacher's candidate groups on the training variants (`cf/train`), the
//!   critic trained on them (`cf/critic`), and `steer/counterfactual-critic.json`: argmax steering
//!   with it beside the deterministic, medoid and random controls on the same episodes;
//! - `report/`: `dillo eval report` over all of it.
//!
//! A stage folder may be a link to an earlier run of the same command; the report names such links.
use std::path::PathBuf;
use std::time::Instant;

use dillo_sim::Task;

use crate::commands::DilloCommand;
use crate::PipelineError;

mod plan;
mod report;
mod stages;

pub use plan::sac_train_args;

/// How much of the protocol to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Budget {
    /// Minutes per task: a smoke run of every stage (numbers are not meaningful).
    Small,
    /// The protocol (hours on a 2-core CPU; the numbers are on `Plan::of(Budget::Full)`).
    Full,
}

/// A reproduction run.
#[derive(Debug, Clone)]
pub struct ReproduceConfig {
    /// The budget. Default [`Budget::Full`].
    pub budget: Budget,
    /// Tasks, in order. Default soccer, sweep-into, drawer-open.
    pub tasks: Vec<Task>,
    /// Folder of the runs (one sub-folder per task). Default `runs/reproduce`.
    pub runs: PathBuf,
    /// Folder of the report. Default `results/metaworld`.
    pub out: PathBuf,
    /// Only write the report from the runs that exist (no stage is run). Default false.
    pub report_only: bool,
}

impl Default for ReproduceConfig {
    fn default() -> Self {
        ReproduceConfig {
            budget: Budget::Full,
            tasks: vec![Task::Soccer, Task::SweepInto, Task::DrawerOpen],
            runs: PathBuf::from("runs/reproduce"),
            out: PathBuf::from("results/metaworld"),
            report_only: false,
        }
    }
}

/// Runs every stage of every task that is not complete yet (each a `dillo` child process through
/// `cmd`), then writes the report; returns its markdown.
pub fn run_metaworld(cfg: &ReproduceConfig, cmd: &DilloCommand) -> Result<String, PipelineError> {
    if cfg.tasks.is_empty() {
        return Err(PipelineError::Config(
            "name at least one task to reproduce".into(),
        ));
    }
    let plan = plan::Plan::of(cfg.budget);
    let t0 = Instant::now();
    if !cfg.report_only {
        for &task in &cfg.tasks {
            let dir = cfg.runs.join(task.name());
            let t = Instant::now();
            stages::run_task(task, &dir, &plan, cmd).map_err(|e| {
                PipelineError::stage("reproduce", format!("reproducing {}: {e}", task.name()))
            })?;
            eprintln!(
                "{}: done in {:.0} s",
                task.name(),
                t.elapsed().as_secs_f64()
            );
        }
    }
    report::write_report(
        &cfg.tasks,
        &cfg.runs,
        &cfg.out,
        &plan,
        t0.elapsed().as_secs_f64(),
    )
}
