//! `dillo policy`: train chunked-SAC / ACT policies, select a run's best checkpoint and evaluate
//! checkpoints. One file per subcommand.
use anyhow::Result;
use clap::{Args, Subcommand};

mod eval;
mod select;
mod train;

/// Train and evaluate policies with readable latents.
#[derive(Args)]
pub struct PolicyArgs {
    #[command(subcommand)]
    command: PolicyCommand,
}

#[derive(Subcommand)]
enum PolicyCommand {
    /// Train a policy; resumes from OUT/resume when it exists.
    Train(train::TrainArgs),
    /// Pick a run's best checkpoint on validation variants (MT1 seed 2042), copy it to RUN/best and
    /// measure it on held-out variants: the periodic checkpoints with the highest recorded success
    /// and `final` are re-measured, so the reported number is not inflated by the choice.
    Select(select::SelectArgs),
    /// Evaluate a checkpoint on held-out variants: success rate with a 95 % Wilson interval.
    Eval(eval::EvalArgs),
}

/// Run `dillo policy ...`.
pub fn run(args: PolicyArgs) -> Result<()> {
    match args.command {
        PolicyCommand::Train(a) => train::run(a),
        PolicyCommand::Select(a) => select::run(a),
        PolicyCommand::Eval(a) => eval::run(a),
    }
}
