//! `dillo steer eval` as a library: the judge and the control arms a run names, built and checked
//! against the policy, then paired base vs steered episodes on held-out MetaWorld variants
//! ([`dillo_steer::eval::paired_eval`]).
use std::path::PathBuf;
use std::time::{Duration, Instant};

use dillo_data::{Dataset, Split};
use dillo_model::critic::MlpCritic;
use dillo_model::example::load_examples;
use dillo_policy::{checkpoint, Device, Policy};
use dillo_sim::{MetaWorldEnv, Task, TaskVariant};
use dillo_steer::eval::{paired_eval, Control, EvalObserver, NamedControl, SteerRunFile};
use dillo_steer::oracle::{OracleJudge, RolloutOracle, ValueOracle};
use dillo_steer::{Describe, Fallback, Judge, Selection, SteerConfig, Steerer};

use crate::{PipelineError, Result};

/// Who judges the candidates.
#[derive(Debug, Clone, PartialEq)]
pub enum JudgeSpec {
    /// The task's shipped critic (`<shipped>/critic`), the best measured judge.
    Shipped,
    /// A critic saved by `dillo counterfactual train-critic` (p = predicted q).
    Critic(PathBuf),
    /// A DILLO student checkpoint.
    Student(PathBuf),
    /// The MLP critic ablation, trained here on this dataset's train split.
    CriticData(PathBuf),
    /// The diagnostic oracle: every candidate simulated, the geometric teacher's verdict.
    Oracle,
}

/// The steering rule as a run names it; [`RuleSpec::steerer`] fills what it leaves open.
#[derive(Debug, Clone, PartialEq)]
pub struct RuleSpec {
    /// Candidates per round; `None`: the N recorded with the critic, else
    /// [`SteerConfig::default_n`] of the selection.
    pub n: Option<usize>,
    /// Rounds.
    pub rounds: usize,
    /// Selection rule; `None`: argmax for a critic, else first-positive (the paper).
    pub selection: Option<Selection>,
    /// What runs when no candidate is accepted.
    pub fallback: Fallback,
    /// Deadline per decision.
    pub deadline: Option<Duration>,
    /// Scale of the policy's sampling spread for every candidate but the first of each round.
    pub proposal_temperature: f64,
}

impl RuleSpec {
    /// The steerer of this rule with `describe`, `default_selection` and `default_n` where the
    /// rule names none; every value is checked.
    pub fn steerer(
        &self,
        describe: Describe,
        default_selection: Selection,
        default_n: Option<usize>,
    ) -> Result<Steerer> {
        let selection = self.selection.unwrap_or(default_selection);
        Steerer::new(SteerConfig {
            n: self
                .n
                .or(default_n)
                .unwrap_or(SteerConfig::default_n(selection)),
            rounds: self.rounds,
            selection,
            fallback: self.fallback,
            deadline: self.deadline,
            describe,
            proposal_temperature: self.proposal_temperature,
            ..SteerConfig::default()
        })
        .map_err(|e| PipelineError::Config(e.to_string()))
    }
}

/// Everything one `dillo steer eval` run needs.
#[derive(Debug, Clone, PartialEq)]
pub struct SteerEvalSpec {
    pub task: Task,
    /// Policy checkpoint; `None`: `<shipped>/policy`.
    pub policy: Option<PathBuf>,
    pub judge: JudgeSpec,
    /// The task's shipped folder (default judge and policy).
    pub shipped: PathBuf,
    /// Paired episodes (at least 1), cycling over the 50 variants.
    pub episodes: usize,
    /// Seed of the policy's sampling (common to every arm).
    pub seed: u64,
    /// MT1 seed of the held-out variants.
    pub variant_seed: u32,
    pub rule: RuleSpec,
    pub describe: Describe,
    /// Control arms by name: any of [`Control::simple`]'s, `rollout-oracle`, `value-oracle`.
    pub controls: Vec<String>,
    /// The value model of the `value-oracle` control (required by it, refused without it).
    pub value_model: Option<PathBuf>,
    /// Base-policy finishes per candidate of the rollout oracle, and their step cap.
    pub oracle_finishes: usize,
    pub oracle_horizon: usize,
    /// Fast inference of a student judge (faster, not exact); other judges ignore it.
    pub fast: dillo_model::FastInference,
}

/// What a run produced.
pub struct SteerEvalOutcome {
    /// What `--out` holds: the judge's name and the paired report.
    pub file: SteerRunFile,
    /// The markdown table of the run.
    pub table: String,
    /// Wall time of the paired episodes.
    pub wall_s: f64,
}

fn cfg_err(e: impl std::fmt::Display) -> PipelineError {
    PipelineError::Config(e.to_string())
}

/// The critic the spec names (explicitly or as the shipped default), checked against the policy.
fn named_critic(spec: &SteerEvalSpec, policy: &dyn Policy) -> Result<Option<(MlpCritic, PathBuf)>> {
    let path = match &spec.judge {
        JudgeSpec::Critic(p) => p.clone(),
        JudgeSpec::Shipped => spec.shipped.join("critic"),
        _ => return Ok(None),
    };
    let critic = crate::demo::load_critic_for(&path, policy).map_err(|e| match spec.judge {
        JudgeSpec::Shipped => PipelineError::artifact(
            &path,
            format!(
                "no judge named (--critic, --student, --critic-data or --oracle), and the shipped critic does not load: {e}"
            ),
        ),
        _ => e,
    })?;
    Ok(Some((critic, path)))
}

/// Run `spec`: load the policy and the judge, build the controls, play the paired episodes
/// (`observer` sees every decision and finished pair), and return the report. `note` hears
/// remarks worth printing (a judge trained here, an ignored option).
pub fn run_steer_eval(
    spec: &SteerEvalSpec,
    observer: &mut dyn EvalObserver,
    mut note: impl FnMut(&str),
) -> Result<SteerEvalOutcome> {
    if spec.episodes == 0 {
        return Err(cfg_err("episodes must be at least 1"));
    }
    let policy_dir = spec
        .policy
        .clone()
        .unwrap_or_else(|| spec.shipped.join("policy"));
    let policy = checkpoint::load_any(&policy_dir, &Device::Cpu)
        .map_err(|e| PipelineError::artifact(&policy_dir, format!("loading the policy: {e}")))?;
    // The critic is loaded before the steerer is built: the N chosen for it on validation
    // variants, when it records one, is the steerer's default.
    let critic = named_critic(spec, policy.as_ref())?;
    let steerer = spec.rule.steerer(
        spec.describe,
        if critic.is_some() {
            Selection::ArgMax
        } else {
            Selection::FirstPositive
        },
        critic.as_ref().and_then(|(c, _)| c.steer_candidates()),
    )?;
    let (judge, judge_name): (Box<dyn Judge>, String) = match (critic, &spec.judge) {
        (Some((critic, path)), _) => (Box::new(critic), format!("critic {}", path.display())),
        (None, JudgeSpec::Oracle) => (
            Box::new(
                OracleJudge::new(spec.task, policy.k(), policy.action_dim()).map_err(cfg_err)?,
            ),
            "oracle (simulated outcome, geometric teacher's progress rule)".into(),
        ),
        // The same loader as the demo: the backbone from the student's config, shapes checked.
        (None, JudgeSpec::Student(s)) => {
            let mut student = crate::demo::load_student(s, policy.as_ref())?;
            student
                .use_fast_inference(spec.fast)
                .map_err(|e| PipelineError::artifact(s, e))?;
            let name = format!("student {}{}", s.display(), spec.fast.label());
            (Box::new(student), name)
        }
        (None, JudgeSpec::CriticData(d)) => {
            let ds = Dataset::open(d).map_err(|e| PipelineError::artifact(d, e))?;
            let ex = load_examples(&ds, "geometric", Split::Train)
                .map_err(|e| PipelineError::artifact(d, e))?;
            let t = Instant::now();
            let (critic, _) = MlpCritic::train(&ex, &Default::default())
                .map_err(|e| PipelineError::artifact(d, e))?;
            note(&format!(
                "trained the MLP critic on {} examples in {:.1} s",
                ex.len(),
                t.elapsed().as_secs_f64()
            ));
            (Box::new(critic), format!("mlp critic on {}", d.display()))
        }
        // named_critic loads these or fails; kept as an error rather than a panic.
        (None, JudgeSpec::Shipped | JudgeSpec::Critic(_)) => {
            return Err(cfg_err("the named critic was not loaded"))
        }
    };
    if spec.describe != Describe::None && !judge.describes() {
        note(&format!(
            "the judge ({judge_name}) has no descriptions; describe {} is ignored",
            spec.describe.name()
        ));
    }
    let value_model = match (
        &spec.value_model,
        spec.controls.iter().any(|c| c == "value-oracle"),
    ) {
        (Some(dir), true) => Some(
            MlpCritic::load(dir)
                .map_err(|e| PipelineError::artifact(dir, format!("the value model: {e}")))?,
        ),
        (None, true) => return Err(cfg_err("the value-oracle control needs a value model")),
        (Some(_), false) => {
            return Err(cfg_err(
                "a value model is read only by the value-oracle control",
            ))
        }
        (None, false) => None,
    };
    let oracle_steerer = Steerer::new(SteerConfig {
        selection: Selection::ArgMax,
        ..steerer.config.clone()
    })
    .map_err(cfg_err)?;
    let (mut rollout_oracle, mut value_oracle, mut simple) = (None, None, Vec::new());
    for name in &spec.controls {
        match name.as_str() {
            "value-oracle" => {
                let env = MetaWorldEnv::new(spec.task).map_err(cfg_err)?;
                value_oracle = Some(
                    ValueOracle::new(
                        Box::new(env),
                        value_model.as_ref().expect("loaded above"),
                        policy.action_dim(),
                    )
                    .map_err(cfg_err)?,
                );
            }
            "rollout-oracle" => {
                let env = MetaWorldEnv::new(spec.task).map_err(cfg_err)?;
                rollout_oracle = Some(
                    RolloutOracle::new(
                        Box::new(env),
                        policy.as_ref(),
                        spec.oracle_finishes,
                        spec.oracle_horizon,
                        spec.seed,
                    )
                    .map_err(cfg_err)?,
                );
            }
            _ => simple.push(NamedControl {
                name: name.as_str(),
                control: Control::simple(name).map_err(cfg_err)?,
            }),
        }
    }
    let mut controls = simple;
    if let Some(o) = &value_oracle {
        controls.push(NamedControl {
            name: "value-oracle",
            control: Control::Judged {
                judge: o,
                steerer: &oracle_steerer,
            },
        });
    }
    if let Some(o) = &rollout_oracle {
        controls.push(NamedControl {
            name: "rollout-oracle",
            control: Control::Judged {
                judge: o,
                steerer: &oracle_steerer,
            },
        });
    }
    let variants: Vec<TaskVariant> = TaskVariant::mt1_all(spec.task, spec.variant_seed)
        .into_iter()
        .cycle()
        .take(spec.episodes)
        .collect();
    let start = Instant::now();
    let report = paired_eval(
        policy.as_ref(),
        judge.as_ref(),
        &steerer,
        spec.task,
        &variants,
        spec.seed,
        &controls,
        observer,
    )
    .map_err(|e| PipelineError::stage("steer", e))?;
    let table = report.to_markdown(&judge_name, steerer.config.n, spec.rule.rounds);
    Ok(SteerEvalOutcome {
        file: SteerRunFile {
            judge: judge_name,
            report,
        },
        table,
        wall_s: start.elapsed().as_secs_f64(),
    })
}
