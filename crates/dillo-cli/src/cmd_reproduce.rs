//! `dillo reproduce metaworld`: the MetaWorld protocol for all three tasks (the stages and the
//! report are `dillo_pipeline::reproduce`).
use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand, ValueEnum};
use dillo_pipeline::commands::DilloCommand;
use dillo_pipeline::reproduce::{self, ReproduceConfig};
use dillo_sim::Task;

#[derive(Args)]
pub struct ReproduceArgs {
    #[command(subcommand)]
    command: ReproduceCommand,
}

#[derive(Subcommand)]
enum ReproduceCommand {
    /// Soccer, Sweep-Into and Drawer-Open end to end, then results/metaworld/report.md.
    Metaworld(MetaworldArgs),
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Budget {
    /// Minutes per task: a smoke run of every stage (numbers are not meaningful).
    Small,
    /// The protocol: 200k-250k SAC steps, 200 episodes per checkpoint and noise level, 3 head epochs,
    /// 50 paired episodes per steering run, 200 for the counterfactual critic's (hours on a 2-core
    /// CPU).
    Full,
}

#[derive(Args)]
struct MetaworldArgs {
    /// Budget.
    #[arg(long, value_enum, default_value_t = Budget::Full)]
    budget: Budget,
    /// Tasks (comma-separated).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "soccer-v3,sweep-into-v3,drawer-open-v3"
    )]
    tasks: Vec<Task>,
    /// Folder of the runs (one sub-folder per task).
    #[arg(long, default_value = "runs/reproduce")]
    runs: PathBuf,
    /// Folder of the report.
    #[arg(long, default_value = "results/metaworld")]
    out: PathBuf,
    /// Only write the report from the runs that exist (no stage is run).
    #[arg(long)]
    report_only: bool,
}

impl From<Budget> for reproduce::Budget {
    fn from(b: Budget) -> Self {
        match b {
            Budget::Small => reproduce::Budget::Small,
            Budget::Full => reproduce::Budget::Full,
        }
    }
}

pub fn run(a: ReproduceArgs) -> Result<()> {
    let ReproduceCommand::Metaworld(a) = a.command;
    let cfg = ReproduceConfig {
        budget: a.budget.into(),
        tasks: a.tasks,
        runs: a.runs,
        out: a.out,
        report_only: a.report_only,
    };
    let report = reproduce::run_metaworld(&cfg, &DilloCommand::current()?)?;
    println!("{report}");
    Ok(())
}
