//! `dillo eval`: evaluation metrics (description parsing into slots; fidelity).
use anyhow::Result;
use clap::{Args, Subcommand, ValueEnum};
use dillo_eval::{g_parse, ParseMode};

/// Evaluation metrics: parse descriptions into slots, fidelity.
#[derive(Args)]
pub struct EvalArgs {
    #[command(subcommand)]
    command: EvalCommand,
}

#[derive(Subcommand)]
enum EvalCommand {
    /// Parse a description into the T2O/T2T slots; prints one JSON line
    /// {"robot":{"x","y","z","gripper","approach"},"object":{"x","y","z","target"}}, null where unmentioned.
    Parse(ParseArgs),
}

#[derive(Args)]
struct ParseArgs {
    /// Parser: `reference` (the paper's, traps included) or `improved` (traps fixed).
    #[arg(long, value_enum, default_value_t = ModeArg::Improved)]
    mode: ModeArg,
    /// The description (several arguments are joined with spaces).
    #[arg(required = true, num_args = 1..)]
    text: Vec<String>,
}

#[derive(Clone, Copy, ValueEnum)]
enum ModeArg {
    Reference,
    Improved,
}

impl From<ModeArg> for ParseMode {
    fn from(m: ModeArg) -> Self {
        match m {
            ModeArg::Reference => ParseMode::Reference,
            ModeArg::Improved => ParseMode::Improved,
        }
    }
}

/// Run `dillo eval ...`.
pub fn run(args: EvalArgs) -> Result<()> {
    match args.command {
        EvalCommand::Parse(p) => {
            let text = p.text.join(" ");
            println!("{}", g_parse(&text, p.mode.into()).to_json());
            Ok(())
        }
    }
}
