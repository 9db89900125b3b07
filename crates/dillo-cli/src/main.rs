//! `dillo`: the command line of the DILLO safety layer.
use anyhow::Result;
use clap::{Parser, Subcommand};

mod cmd_eval;
mod cmd_lm;
mod cmd_policy;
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
    /// Policies with readable latents: train chunked SAC / ACT, evaluate checkpoints.
    Policy(cmd_policy::PolicyArgs),
    /// Language-model backbone: perplexity, generation, speed, OpenAI-compatible server.
    Lm(cmd_lm::LmArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            // `{:#}` prints the whole cause chain on one line, without a backtrace.
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Sim(args) => cmd_sim::run(args),
        Command::Eval(args) => cmd_eval::run(args),
        Command::Policy(args) => cmd_policy::run(args),
        Command::Lm(args) => cmd_lm::run(args),
    }
}
