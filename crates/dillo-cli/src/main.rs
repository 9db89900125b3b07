//! `dillo`: the command line of the DILLO safety layer.
use anyhow::Result;
use clap::{Parser, Subcommand};

mod cmd_eval;
mod cmd_sim;

/// dillo: describe-then-act steering for robot policies.
#[derive(Parser)]
#[command(name = "dillo", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// MetaWorld simulators: parity with Python MetaWorld, scripted rollouts, speed.
    Sim(cmd_sim::SimArgs),
    /// Evaluation metrics: parse descriptions into slots, fidelity.
    Eval(cmd_eval::EvalArgs),
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Sim(args) => cmd_sim::run(args),
        Command::Eval(args) => cmd_eval::run(args),
    }
}
