//! `dillo libero steer`.
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use dillo_libero::steer;
use dillo_libero::suites::{self, plan};
use dillo_policy::{checkpoint, Device, Policy};
use dillo_steer::{Describe, Judge};

use super::{ensure_parent, progress, tasks_or_policy, Workers};

#[derive(Args)]
pub(super) struct SteerArgs {
    /// Policy checkpoint.
    #[arg(long)]
    policy: PathBuf,
    /// Student checkpoint.
    #[arg(long, conflicts_with_all = ["critic_data", "critic"])]
    student: Option<PathBuf>,
    /// Instead of a student: the MLP critic trained on this dataset's train split (verdicts).
    #[arg(long, conflicts_with = "critic")]
    critic_data: Option<PathBuf>,
    /// Instead of a student: a critic trained on counterfactual groups (`dillo libero label`,
    /// `dillo counterfactual train-critic`); steering then takes the argmax of its q unless
    /// --selection says otherwise.
    #[arg(long)]
    critic: Option<PathBuf>,
    /// Judge-free arms on the same episodes and draws (comma-separated): deterministic, medoid,
    /// random, gripper.
    #[arg(long, value_delimiter = ',')]
    controls: Vec<String>,
    /// Tasks (comma-separated; default: every task of the policy).
    #[arg(long, value_delimiter = ',')]
    tasks: Vec<String>,
    /// Paired episodes per task.
    #[arg(long, default_value_t = 5)]
    episodes_per_task: usize,
    /// First initial state.
    #[arg(long, default_value_t = suites::STEER_FIRST_INIT)]
    first_init: usize,
    /// Seed of the policy's sampling (episode i uses seed + i in both arms).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    rule: crate::cmd_steer::RuleArgs,
    /// JSON report (a markdown table goes next to it, same path with .md).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    workers: Workers,
}

/// The judge of `--student`, `--critic-data` or `--critic`, and its name in the report.
fn judge(a: &SteerArgs, policy: &dyn Policy) -> Result<(Box<dyn Judge + Sync>, String)> {
    Ok(match (&a.student, &a.critic_data, &a.critic) {
        (Some(s), None, None) => (
            Box::new(dillo_pipeline::demo::load_student(s, policy)?),
            format!("student {}", s.display()),
        ),
        (None, None, Some(c)) => (
            Box::new(dillo_pipeline::demo::load_critic(c, policy)?),
            format!("counterfactual critic {}", c.display()),
        ),
        (None, Some(d), None) => {
            let ds = dillo_data::Dataset::open(d)?;
            let ex =
                dillo_model::example::load_examples(&ds, "geometric", dillo_data::Split::Train)?;
            let (critic, _) = dillo_model::critic::MlpCritic::train(&ex, &Default::default())?;
            (Box::new(critic), format!("mlp critic on {}", d.display()))
        }
        _ => bail!("give one of --student S, --critic DIR or --critic-data DIR"),
    })
}

pub(super) fn run(a: SteerArgs, command: String) -> Result<()> {
    dillo_policy::set_threads(Some(1));
    let default_rule = if a.critic.is_some() {
        dillo_steer::Selection::ArgMax
    } else {
        dillo_steer::Selection::FirstPositive
    };
    let steerer = a.rule.steerer(Describe::None, default_rule, None)?;
    let tasks = tasks_or_policy(a.tasks.clone(), &a.policy)?;
    let episodes = plan(&tasks, a.first_init, a.episodes_per_task)?;
    let p = checkpoint::load_any(&a.policy, &Device::Cpu)
        .with_context(|| format!("loading {}", a.policy.display()))?;
    let (judge, judge_name) = judge(&a, p.as_ref())?;
    let mut pool = a.workers.spawn(&tasks)?;
    let pb = progress(episodes.len(), "episode pairs");
    let t0 = Instant::now();
    let pairs = steer::paired(
        &mut pool,
        p.as_ref(),
        judge.as_ref(),
        &steerer,
        &episodes,
        a.seed,
        &a.controls,
        |_| pb.inc(1),
    )?;
    pb.finish_and_clear();
    let reports = steer::reports_by_suite(&steerer, &pairs);
    let md = steer::reports_markdown(&reports, &judge_name, steerer.config.n, a.rule.rounds);
    println!("{md}{:.0} s", t0.elapsed().as_secs_f64());
    ensure_parent(&a.out)?;
    let file = steer::SteerFile {
        command,
        judge: judge_name,
        policy: a.policy.clone(),
        first_init: a.first_init,
        episodes_per_task: a.episodes_per_task,
        steer: steerer.config.clone(),
        reports,
        pairs,
    };
    crate::write_json_atomically(&a.out, &serde_json::to_value(&file)?)?;
    crate::write_atomic(&a.out.with_extension("md"), md.as_bytes())?;
    Ok(())
}
