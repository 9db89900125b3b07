//! `dillo steer eval`: paired base vs steered episodes on held-out task variants.
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Result};
use clap::{Args, Subcommand};
use dillo_pipeline::steer_eval::{run_steer_eval, JudgeSpec, RuleSpec, SteerEvalSpec};
use dillo_sim::Task;
use dillo_steer::eval::EvalObserver;
use dillo_steer::records::{DecisionRecord, RecordWriter};
use dillo_steer::{Describe, Fallback, Selection, SteerConfig, SteerError, Steerer};

#[derive(Args)]
pub struct SteerArgs {
    #[command(subcommand)]
    command: SteerCommand,
}

#[derive(Subcommand)]
enum SteerCommand {
    /// Run base and steered episodes on the same variants and seeds; print a table, write JSON.
    Eval(EvalArgs),
}

#[derive(Args)]
struct EvalArgs {
    /// Task.
    #[arg(long)]
    task: Task,
    /// Policy checkpoint. Default shipped/<task>/policy.
    #[arg(long)]
    policy: Option<PathBuf>,
    /// Student checkpoint (the DILLO judge).
    #[arg(long, conflicts_with_all = ["critic_data", "critic"])]
    student: Option<PathBuf>,
    /// A critic saved by `dillo counterfactual train-critic` (p = predicted q; steer it with
    /// `--selection argmax`).
    #[arg(long, conflicts_with_all = ["critic_data", "oracle"])]
    critic: Option<PathBuf>,
    /// Instead of a student: train the MLP critic ablation on this dataset's train split and use it.
    #[arg(long, conflicts_with = "oracle")]
    critic_data: Option<PathBuf>,
    /// Diagnostic instead of a student: the oracle simulates every candidate and gives the geometric
    /// teacher's verdict on what happened (an upper bound for students distilled from that teacher).
    #[arg(long, conflicts_with = "student")]
    oracle: bool,
    /// Paired episodes.
    #[arg(long, default_value_t = 50)]
    episodes: usize,
    /// Seed of the policy's sampling (episode i uses seed + i in both arms).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// MT1 seed of the held-out variants (42 is the training list).
    #[arg(long, default_value_t = dillo_policy::eval::HELD_OUT_VARIANT_SEED)]
    variant_seed: u32,
    #[command(flatten)]
    rule: RuleArgs,
    /// Control arms on the same episodes and decision streams: deterministic (the mean action),
    /// medoid, random, gripper (largest gripper command), rollout-oracle (each candidate
    /// simulated and finished by the base policy: the ceiling) and value-oracle (each candidate
    /// simulated for its k steps and scored by --value-model: the teacher's cheap variant).
    #[arg(long, value_delimiter = ',')]
    controls: Vec<String>,
    /// The value model of the value-oracle control (`dillo counterfactual fit-value`).
    #[arg(long)]
    value_model: Option<PathBuf>,
    /// Base-policy finishes per candidate of the rollout-oracle control (M).
    #[arg(long, default_value_t = 1)]
    oracle_finishes: usize,
    /// Steps a rollout-oracle finish may take after the candidate chunk.
    #[arg(long, default_value_t = dillo_teacher::counterfactual::CounterfactualConfig::default().horizon)]
    oracle_horizon: usize,
    /// With --student: round the backbone's inputs to int8 in its int8 kernels (faster verdicts for
    /// several candidates; probabilities change by the rounding).
    #[arg(long)]
    int8_inputs: bool,
    /// With --student: fold its LoRA adapters into 8-bit copies of its weights first (two matmuls
    /// less per projection; the weights move by their rounding).
    #[arg(long)]
    merge_adapters: bool,
    /// Describe candidates after each decision: none, chosen (the executed one) or all (timed apart
    /// from the verdicts; the MLP critic has no descriptions).
    #[arg(long, default_value = "none")]
    describe: Describe,
    /// Write every steered decision as JSONL here (written to a temporary file, renamed when done).
    #[arg(long)]
    records: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    no_progress: bool,
    /// JSON report path (a markdown table goes next to it, same path with .md).
    #[arg(long, default_value = "runs/steer-eval.json")]
    out: PathBuf,
}

/// The steering rule, shared by `dillo steer eval` and `dillo libero steer`.
#[derive(Args, Clone)]
pub(crate) struct RuleArgs {
    /// Candidates per round. Default: the N recorded with the critic (`dillo counterfactual ship
    /// --candidates`), else 10 with the argmax selection (chosen on validation variants), else 5
    /// (the paper).
    #[arg(long)]
    pub n: Option<usize>,
    /// Rounds.
    #[arg(long, default_value_t = SteerConfig::default().rounds)]
    pub rounds: usize,
    /// Selection rule: first-positive, max-p-positive or argmax (the highest p, no threshold, no
    /// fallback: for critics whose p predicts q). Default argmax for a critic, else first-positive
    /// (the paper).
    #[arg(long)]
    selection: Option<String>,
    /// Fallback: first-candidate, last-refused or highest-p.
    #[arg(long, default_value = SteerConfig::default().fallback.name())]
    fallback: String,
    /// Deadline per decision in milliseconds.
    #[arg(long)]
    deadline_ms: Option<u64>,
    /// Scale of the policy's sampling spread for every candidate but the first of each round
    /// (1 = the policy's own samples, the paper; > 1 = more diverse candidates to choose from).
    #[arg(long, default_value_t = SteerConfig::default().proposal_temperature)]
    proposal_temperature: f64,
}

impl RuleArgs {
    /// The rule these settings name, parsed and checked.
    pub(crate) fn spec(&self) -> Result<RuleSpec> {
        Ok(RuleSpec {
            n: self.n,
            rounds: self.rounds,
            selection: self
                .selection
                .as_deref()
                .map(str::parse::<Selection>)
                .transpose()?,
            fallback: self.fallback.parse::<Fallback>()?,
            deadline: self.deadline_ms.map(Duration::from_millis),
            proposal_temperature: self.proposal_temperature,
        })
    }

    /// The steerer these settings (and `describe`) make, `default_selection` when none is given;
    /// every value is checked.
    pub(crate) fn steerer(
        &self,
        describe: Describe,
        default_selection: Selection,
        default_n: Option<usize>,
    ) -> Result<Steerer> {
        Ok(self
            .spec()?
            .steerer(describe, default_selection, default_n)?)
    }
}

/// Progress bar and decision records.
struct Observer {
    pb: indicatif::ProgressBar,
    records: Option<RecordWriter>,
}

impl EvalObserver for Observer {
    fn decision(&mut self, r: &DecisionRecord) -> Result<(), SteerError> {
        match &mut self.records {
            Some(w) => w.write(r),
            None => Ok(()),
        }
    }
    fn episode_done(&mut self, done: usize) {
        self.pb.set_position(done as u64);
    }
}

pub fn run(a: SteerArgs) -> Result<()> {
    let SteerCommand::Eval(a) = a.command;
    dillo_policy::set_threads(Some(1));
    let judge = match (&a.critic, &a.student, &a.critic_data, a.oracle) {
        (Some(c), ..) => JudgeSpec::Critic(c.clone()),
        (None, Some(s), None, _) => JudgeSpec::Student(s.clone()),
        (None, None, Some(d), _) => JudgeSpec::CriticData(d.clone()),
        (None, None, None, true) => JudgeSpec::Oracle,
        (None, None, None, false) => JudgeSpec::Shipped,
        _ => bail!("give one of --student S, --critic C, --critic-data DIR or --oracle"),
    };
    let spec = SteerEvalSpec {
        task: a.task,
        policy: a.policy.clone(),
        judge,
        shipped: PathBuf::from("shipped").join(a.task.name()),
        episodes: a.episodes,
        seed: a.seed,
        variant_seed: a.variant_seed,
        rule: a.rule.spec()?,
        describe: a.describe,
        controls: a.controls.clone(),
        value_model: a.value_model.clone(),
        oracle_finishes: a.oracle_finishes,
        oracle_horizon: a.oracle_horizon,
        fast: dillo_model::FastInference {
            int8_inputs: a.int8_inputs,
            merge_adapters: a.merge_adapters,
        },
    };
    let mut obs = Observer {
        pb: crate::progress_bar_unless(a.no_progress, a.episodes, "steer"),
        records: a.records.as_deref().map(RecordWriter::create).transpose()?,
    };
    let run = run_steer_eval(&spec, &mut obs, |n| eprintln!("note: {n}"))?;
    obs.pb.finish_and_clear();
    println!("{}", run.table);
    println!("{:.1} s", run.wall_s);
    if let (Some(w), Some(path)) = (obs.records.take(), &a.records) {
        let n = w.finish()?;
        println!("{n} decision records -> {}", path.display());
    }
    run.file.write(&a.out)?;
    crate::write_atomic(&a.out.with_extension("md"), run.table.as_bytes())?;
    Ok(())
}
