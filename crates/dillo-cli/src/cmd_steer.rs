//! `dillo steer eval`: paired base vs steered episodes on held-out task variants.
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use dillo_data::{Dataset, Split};
use dillo_model::example::load_examples;
use dillo_policy::{checkpoint, Device};
use dillo_sim::{Task, TaskVariant};
use dillo_steer::eval::{paired_eval, Control, EvalObserver, NamedControl};
use dillo_steer::records::{DecisionRecord, RecordWriter};
use dillo_steer::{Describe, Fallback, Judge, Selection, SteerConfig, SteerError, Steerer};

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
    #[arg(long, default_value_t = 1042)]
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
    /// Describe candidates after each decision: none, chosen (the executed one) or all (timed apart
    /// from the verdicts; the MLP critic has no descriptions).
    #[arg(long, default_value = "none")]
    describe: Describe,
    /// Write every steered decision as JSONL here (written to a temporary file, renamed when done).
    #[arg(long)]
    records: Option<PathBuf>,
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
    #[arg(long, default_value_t = 1)]
    pub rounds: usize,
    /// Selection rule: first-positive, max-p-positive or argmax (the highest p, no threshold, no
    /// fallback: for critics whose p predicts q). Default argmax for a critic, else first-positive
    /// (the paper).
    #[arg(long)]
    selection: Option<String>,
    /// Fallback: first-candidate, last-refused or highest-p.
    #[arg(long, default_value = "first-candidate")]
    fallback: String,
    /// Deadline per decision in milliseconds.
    #[arg(long)]
    deadline_ms: Option<u64>,
    /// Scale of the policy's sampling spread for every candidate but the first of each round
    /// (1 = the policy's own samples, the paper; > 1 = more diverse candidates to choose from).
    #[arg(long, default_value_t = 1.0)]
    proposal_temperature: f64,
}

impl RuleArgs {
    /// The steerer these settings (and `describe`) make, `default_selection` when none is given;
    /// every value is checked.
    pub(crate) fn steerer(
        &self,
        describe: Describe,
        default_selection: Selection,
        default_n: Option<usize>,
    ) -> Result<Steerer> {
        let selection = match &self.selection {
            Some(s) => s.parse::<Selection>()?,
            None => default_selection,
        };
        Ok(Steerer::new(SteerConfig {
            n: self
                .n
                .or(default_n)
                .unwrap_or(SteerConfig::default_n(selection)),
            rounds: self.rounds,
            selection,
            fallback: self.fallback.parse::<Fallback>()?,
            deadline: self.deadline_ms.map(Duration::from_millis),
            describe,
            proposal_temperature: self.proposal_temperature,
            ..SteerConfig::default()
        })?)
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
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let shipped = PathBuf::from("shipped").join(a.task.name());
    let policy_dir = a.policy.clone().unwrap_or_else(|| shipped.join("policy"));
    let policy = checkpoint::load_any(&policy_dir, &Device::Cpu)
        .with_context(|| format!("loading the policy {}", policy_dir.display()))?;
    // No judge named: the task's shipped critic, the best measured judge.
    let critic_path = match (&a.critic, &a.student, &a.critic_data, a.oracle) {
        (Some(c), ..) => Some(c.clone()),
        (None, None, None, false) => Some(shipped.join("critic")),
        _ => None,
    };
    // The critic is loaded (and checked against the policy) before the steerer is built: the N
    // chosen for it on validation variants, when it records one, is the steerer's default.
    let critic = match &critic_path {
        Some(path) => {
            let critic = dillo_model::critic::MlpCritic::load(path).with_context(|| {
                format!(
                    "no judge given (--critic, --student, --critic-data or --oracle), and the shipped critic {} does not load",
                    path.display()
                )
            })?;
            let (dz, da) = critic.dims();
            if dz != policy.latent_dim() || da != policy.k() * policy.action_dim() {
                bail!(
                    "the critic {} takes latents of {dz} and chunks of {da} values; the policy gives {} and {}",
                    path.display(),
                    policy.latent_dim(),
                    policy.k() * policy.action_dim()
                );
            }
            Some((critic, path))
        }
        None => None,
    };
    let steerer = a.rule.steerer(
        a.describe,
        if critic.is_some() {
            Selection::ArgMax
        } else {
            Selection::FirstPositive
        },
        critic.as_ref().and_then(|(c, _)| c.steer_candidates()),
    )?;
    let (judge, judge_name): (Box<dyn Judge>, String) = match (critic, &a.student, &a.critic_data) {
        (Some((critic, path)), ..) => (Box::new(critic), format!("critic {}", path.display())),
        _ if a.oracle => (
            Box::new(dillo_steer::oracle::OracleJudge::new(
                a.task,
                policy.k(),
                policy.action_dim(),
            )?),
            "oracle (simulated outcome, geometric teacher's progress rule)".into(),
        ),
        (None, Some(s), None) => (
            // the same loader as the demo: backbone from the student's config, shapes checked
            Box::new(dillo_pipeline::demo::load_student(s, policy.as_ref())?),
            format!("student {}", s.display()),
        ),
        (None, None, Some(d)) => {
            let ds = Dataset::open(d)?;
            let ex = load_examples(&ds, "geometric", Split::Train)?;
            let t = Instant::now();
            let (critic, _) = dillo_model::critic::MlpCritic::train(&ex, &Default::default())?;
            eprintln!(
                "trained the MLP critic on {} examples in {:.1} s",
                ex.len(),
                t.elapsed().as_secs_f64()
            );
            (Box::new(critic), format!("mlp critic on {}", d.display()))
        }
        _ => bail!("give --student S, --critic C, --critic-data DIR or --oracle"),
    };
    if a.describe != Describe::None && !judge.describes() {
        eprintln!(
            "note: the judge ({judge_name}) has no descriptions; --describe {} is ignored",
            a.describe.name()
        );
    }
    let variants: Vec<TaskVariant> = TaskVariant::mt1_all(a.task, a.variant_seed)
        .into_iter()
        .cycle()
        .take(a.episodes)
        .collect();
    let mut obs = Observer {
        pb: indicatif::ProgressBar::new(a.episodes as u64),
        records: a.records.as_deref().map(RecordWriter::create).transpose()?,
    };
    let oracle_steerer = Steerer::new(SteerConfig {
        selection: Selection::ArgMax,
        ..steerer.config.clone()
    })?;
    let mut oracle = None;
    let value_model = match (
        &a.value_model,
        a.controls.iter().any(|c| c == "value-oracle"),
    ) {
        (Some(dir), true) => Some(
            dillo_model::critic::MlpCritic::load(dir)
                .with_context(|| format!("loading the value model {}", dir.display()))?,
        ),
        (None, true) => bail!("the value-oracle control needs --value-model DIR"),
        (Some(_), false) => bail!("--value-model is read only by --controls value-oracle"),
        (None, false) => None,
    };
    let mut value_oracle = None;
    let mut simple = Vec::new();
    for name in &a.controls {
        if name == "value-oracle" {
            let env = dillo_sim::MetaWorldEnv::new(a.task)?;
            value_oracle = Some(dillo_steer::oracle::ValueOracle::new(
                Box::new(env),
                value_model.as_ref().expect("loaded above"),
                policy.action_dim(),
            )?);
        } else if name == "rollout-oracle" {
            let env = dillo_sim::MetaWorldEnv::new(a.task)?;
            oracle = Some(dillo_steer::oracle::RolloutOracle::new(
                Box::new(env),
                policy.as_ref(),
                a.oracle_finishes,
                a.oracle_horizon,
                a.seed,
            )?);
        } else {
            simple.push((name.as_str(), Control::simple(name)?));
        }
    }
    let mut controls: Vec<NamedControl> = simple
        .into_iter()
        .map(|(name, control)| NamedControl { name, control })
        .collect();
    if let Some(o) = &value_oracle {
        controls.push(NamedControl {
            name: "value-oracle",
            control: Control::Judged {
                judge: o,
                steerer: &oracle_steerer,
            },
        });
    }
    if let Some(o) = &oracle {
        controls.push(NamedControl {
            name: "rollout-oracle",
            control: Control::Judged {
                judge: o,
                steerer: &oracle_steerer,
            },
        });
    }
    let start = Instant::now();
    let r = paired_eval(
        policy.as_ref(),
        judge.as_ref(),
        &steerer,
        a.task,
        &variants,
        a.seed,
        &controls,
        &mut obs,
    )?;
    obs.pb.finish_and_clear();
    let table = r.to_markdown(&judge_name, steerer.config.n, a.rule.rounds);
    println!("{table}");
    println!("{:.1} s", start.elapsed().as_secs_f64());
    if let (Some(w), Some(path)) = (obs.records.take(), &a.records) {
        let n = w.finish()?;
        println!("{n} decision records -> {}", path.display());
    }
    dillo_steer::eval::SteerRunFile {
        judge: judge_name,
        report: r,
    }
    .write(&a.out)?;
    crate::write_atomic(&a.out.with_extension("md"), table.as_bytes())?;
    Ok(())
}
