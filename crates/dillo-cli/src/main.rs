//! `dillo`: the command line of the DILLO safety layer.
use anyhow::Result;
use clap::{Parser, Subcommand};

mod cmd_bench;
mod cmd_bridge;
mod cmd_counterfactual;
mod cmd_data;
mod cmd_demo;
mod cmd_eval;
mod cmd_eval_llm;
mod cmd_libero;
mod cmd_lm;
mod cmd_model;
mod cmd_policy;
mod cmd_reproduce;
mod cmd_review;
mod cmd_serve;
mod cmd_sim;
mod cmd_steer;
mod cmd_viz;

/// dillo: describe-then-act steering for robot policies.
#[derive(Parser)]
#[command(name = "dillo", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The main job: describe-then-act end to end on one task with the shipped checkpoints.
    Demo(cmd_demo::DemoArgs),
    /// Pack a policy and a student checkpoint for the demo (f16, checksummed, with provenance).
    Ship(cmd_demo::ShipArgs),
    /// MetaWorld simulators: parity with Python MetaWorld, scripted rollouts, speed.
    Sim(cmd_sim::SimArgs),
    /// Roll out policy checkpoints x observation noise and record decision steps as a dataset.
    Collect(cmd_data::CollectArgs),
    /// Annotate a dataset with a privileged teacher (geometric or OpenAI-compatible).
    Annotate(cmd_data::AnnotateArgs),
    /// Inspect or split a dataset.
    Data(cmd_data::DataArgs),
    /// Train the DILLO student (3-stage curriculum) from a TOML configuration.
    Train(cmd_model::TrainArgs),
    /// Verdicts and descriptions of a trained student on a dataset split.
    Predict(cmd_model::PredictArgs),
    /// The MLP-critic ablation: latent + chunk -> verdict, trained and tested on a dataset split.
    Critic(cmd_model::CriticArgs),
    /// Steering: paired base vs steered evaluation.
    Steer(cmd_steer::SteerArgs),
    /// The counterfactual teacher: label the N candidates of a state with q (success when the chunk
    /// runs and the base policy finishes), merge shards, train and score a critic on the groups.
    Counterfactual(cmd_counterfactual::CounterfactualArgs),
    /// Evaluation metrics: parse descriptions into slots, fidelity.
    Eval(cmd_eval::EvalArgs),
    /// Policies with readable latents: train chunked SAC / ACT, evaluate checkpoints.
    Policy(cmd_policy::PolicyArgs),
    /// Language-model backbone: perplexity, generation, speed, OpenAI-compatible server.
    Lm(cmd_lm::LmArgs),
    /// Latency benchmarks: `bench steer` (one steering decision with the student judge), `bench serve`
    /// (load test of the service), `bench train`, `bench peer` (dillo against PyTorch + PEFT).
    Bench(cmd_bench::BenchArgs),
    /// The steering service: judge candidate chunks over HTTP/JSON for policies outside this repo.
    Serve(cmd_serve::ServeArgs),
    /// The review page in the browser: decision steps with frames, descriptions and verdicts,
    /// steered episodes, and the rating mode of the human validation study.
    Review(cmd_review::ReviewArgs),
    /// Qualitative figures: contact sheets of episodes with frames and descriptions.
    Viz(cmd_viz::VizArgs),
    /// Rebuild the paper's tables: `reproduce metaworld` (all stages, cached, resumable).
    Reproduce(cmd_reproduce::ReproduceArgs),
    /// Environments in another process (LIBERO in Python): inspect them, time the bridge.
    Bridge(cmd_bridge::BridgeArgs),
    /// The pipeline on LIBERO through the bridge: ACT from scripted demonstrations, success per
    /// suite, decision-step collection, paired steering.
    Libero(cmd_libero::LiberoArgs),
}

/// Let a closed pipe end the process quietly, as it ends `cat` or `grep` (`dillo ... | head`):
/// Rust ignores SIGPIPE, so without this a print to a closed stdout panics with a backtrace.
fn die_quietly_on_closed_pipes() {
    #[cfg(unix)]
    // SAFETY: resetting one signal's disposition to the default, before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn main() -> std::process::ExitCode {
    die_quietly_on_closed_pipes();
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", error_line(&e));
            std::process::ExitCode::FAILURE
        }
    }
}

/// The whole cause chain on one line, without a backtrace, each message once: a library error
/// that already quotes its cause (`{path}: {source}`) is not followed by that cause again.
fn error_line(e: &anyhow::Error) -> String {
    let mut parts: Vec<String> = Vec::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if parts.iter().any(|p| p.contains(&text)) {
            continue;
        }
        parts.push(text);
    }
    parts.join(": ")
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Demo(args) => cmd_demo::run_demo_cmd(args),
        Command::Bridge(args) => cmd_bridge::run(args),
        Command::Libero(args) => cmd_libero::run(args),
        Command::Ship(args) => cmd_demo::run_ship(args),
        Command::Sim(args) => cmd_sim::run(args),
        Command::Collect(args) => cmd_data::run_collect(args),
        Command::Annotate(args) => cmd_data::run_annotate(args),
        Command::Data(args) => cmd_data::run_data(args),
        Command::Train(args) => cmd_model::run_train(args),
        Command::Predict(args) => cmd_model::run_predict(args),
        Command::Critic(args) => cmd_model::run_critic(args),
        Command::Steer(args) => cmd_steer::run(args),
        Command::Counterfactual(args) => cmd_counterfactual::run(args),
        Command::Eval(args) => cmd_eval::run(args),
        Command::Policy(args) => cmd_policy::run(args),
        Command::Lm(args) => cmd_lm::run(args),
        Command::Bench(args) => cmd_bench::run(args),
        Command::Serve(args) => cmd_serve::run(args),
        Command::Review(args) => cmd_review::run(args),
        Command::Viz(args) => cmd_viz::run(args),
        Command::Reproduce(args) => cmd_reproduce::run(args),
    }
}

/// Write `bytes` to `path` through a temporary sibling and a rename (parents created): a crash leaves
/// the old file or none, never half of one ([`dillo_sim::atomic::write_file`]).
pub(crate) fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> Result<()> {
    Ok(dillo_sim::atomic::write_file(path, bytes)?)
}

/// A progress bar of `len` items labelled `what`, with elapsed time and an estimate.
pub(crate) fn progress_bar(len: usize, what: &str) -> indicatif::ProgressBar {
    let b = indicatif::ProgressBar::new(len as u64).with_message(what.to_string());
    b.set_style(
        indicatif::ProgressStyle::with_template("{msg} {bar:30} {pos}/{len} [{elapsed} < {eta}]")
            .expect("valid template"),
    );
    b
}

/// [`progress_bar`], or a hidden one when `hidden` (a command's `--no-progress`).
pub(crate) fn progress_bar_unless(hidden: bool, len: usize, what: &str) -> indicatif::ProgressBar {
    if hidden {
        indicatif::ProgressBar::hidden()
    } else {
        progress_bar(len, what)
    }
}

/// A `LABEL=PATH` argument of `flag` (the label may hold `=`; the path is after the last one).
pub(crate) fn label_and_path(flag: &str, arg: &str) -> Result<(String, std::path::PathBuf)> {
    match arg.rsplit_once('=') {
        Some((label, path)) => Ok((label.to_string(), path.into())),
        None => anyhow::bail!("{flag} '{arg}': expected LABEL=PATH"),
    }
}

/// The JSON file at `path` read as a `T`; `what` names it in the error ("a cue report").
pub(crate) fn read_json_file<T: serde::de::DeserializeOwned>(
    path: &std::path::Path,
    what: &str,
) -> Result<T> {
    use anyhow::Context;
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading {what} {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not {what}", path.display()))
}

/// [`write_atomic`] of pretty JSON.
pub(crate) fn write_json_atomically(path: &std::path::Path, v: &serde_json::Value) -> Result<()> {
    write_atomic(path, serde_json::to_string_pretty(v)?.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("{path}: {source}")]
    struct QuotesItsCause {
        path: String,
        source: std::io::Error,
    }

    #[test]
    fn each_message_of_the_chain_appears_once() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "No such file");
        let e = anyhow::Error::new(QuotesItsCause {
            path: "/x".into(),
            source: io,
        })
        .context("loading the policy");
        assert_eq!(error_line(&e), "loading the policy: /x: No such file");
        let plain = anyhow::anyhow!("inner").context("outer");
        assert_eq!(error_line(&plain), "outer: inner");
    }
}
