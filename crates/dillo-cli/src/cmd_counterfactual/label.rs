//! `dillo counterfactual label`: the counterfactual teacher over the base policy's episodes.
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use dillo_policy::{checkpoint, Device};
use dillo_sim::{Env, MetaWorldEnv, Task, TaskVariant};
use dillo_teacher::counterfactual::{CounterfactualConfig, VerdictRule};
use dillo_teacher::labelling::{label_run, LabelRunConfig, Shard};
use dillo_teacher::TeacherError;

use super::follow;

#[derive(Args)]
pub(super) struct LabelArgs {
    /// Task.
    #[arg(long)]
    task: Task,
    /// The base policy's checkpoint.
    #[arg(long)]
    policy: PathBuf,
    /// Episodes of the run (episode i runs on variant i of the list).
    #[arg(long, default_value_t = LabelRunConfig::default().episodes)]
    episodes: usize,
    /// MT1 seed of the variant list (42 is the training list; held-out lists are for evaluation).
    #[arg(long, default_value_t = 42)]
    variant_seed: u32,
    /// Candidates per state (steering's N).
    #[arg(long, default_value_t = CounterfactualConfig::default().n)]
    n: usize,
    /// Base-policy finishes per candidate (M).
    #[arg(long, default_value_t = CounterfactualConfig::default().finishes)]
    finishes: usize,
    /// Steps a finish may take after the candidate chunk.
    #[arg(long, default_value_t = CounterfactualConfig::default().horizon)]
    horizon: usize,
    /// Label one decision in this many.
    #[arg(long, default_value_t = CounterfactualConfig::default().stride)]
    stride: usize,
    /// Label only decisions before this environment step (the base episode still runs to its end);
    /// default: every decision.
    #[arg(long)]
    label_until_step: Option<usize>,
    /// Seed of every random stream (base episodes, candidates, finishes).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Verdict rule: Positive when q beats the group's mean by this margin...
    #[arg(long, default_value_t = VerdictRule::default().margin)]
    margin: f64,
    /// ... or reaches this value while not below the mean.
    #[arg(long, default_value_t = VerdictRule::default().high)]
    high: f64,
    /// Episodes per output file (the unit of resumption and of sharding).
    #[arg(long, default_value_t = LabelRunConfig::default().episodes_per_unit)]
    episodes_per_unit: usize,
    /// Worker threads, each with its own simulator.
    #[arg(long, default_value_t = 1)]
    workers: usize,
    /// This process's part of the run, `i/n` (units i, i+n, ...). Without it, a Slurm array task or
    /// a Kubernetes Indexed Job (with --shard-count) gives the part; otherwise the whole run.
    #[arg(long)]
    shard: Option<Shard>,
    /// Number of shards when the index comes from the scheduler (required for Kubernetes).
    #[arg(long)]
    shard_count: Option<usize>,
    /// Output groups folder.
    #[arg(long)]
    out: PathBuf,
    /// No progress bar.
    #[arg(long)]
    no_progress: bool,
}

pub(super) fn run_label(a: LabelArgs) -> Result<()> {
    dillo_policy::set_threads(Some(1));
    let shard = match a.shard {
        Some(s) => s,
        None => {
            Shard::from_scheduler(|k| std::env::var(k).ok(), a.shard_count)?.unwrap_or_default()
        }
    };
    let cfg = LabelRunConfig {
        teacher: CounterfactualConfig {
            n: a.n,
            finishes: a.finishes,
            horizon: a.horizon,
            stride: a.stride,
            label_until_step: a.label_until_step,
            seed: a.seed,
            rule: VerdictRule {
                margin: a.margin,
                high: a.high,
            },
        },
        episodes: a.episodes,
        episodes_per_unit: a.episodes_per_unit,
        workers: a.workers,
        shard,
    };
    let policy = checkpoint::load_any(&a.policy, &Device::Cpu)
        .with_context(|| format!("loading the policy {}", a.policy.display()))?;
    if !policy.meta().tasks.iter().any(|t| t == a.task.name()) {
        bail!(
            "the policy {} was trained on {:?}, not {}",
            a.policy.display(),
            policy.meta().tasks,
            a.task.name()
        );
    }
    let variants = TaskVariant::mt1_all(a.task, a.variant_seed);
    let task = a.task;
    let make_env = move || -> Result<Box<dyn Env>, TeacherError> {
        MetaWorldEnv::new(task)
            .map(|e| Box::new(e) as Box<dyn Env>)
            .map_err(|e| TeacherError::Config(e.to_string()))
    };
    let provenance = serde_json::json!({
        "policy": dillo_collect::policy_id(&a.policy),
        "variant_seed": a.variant_seed,
    });
    let pb = if a.no_progress {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(0)
    };
    pb.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} units {elapsed} (eta {eta})")
            .expect("progress template"),
    );
    let progress = follow(&pb);
    println!(
        "labelling shard {}/{} of {} episodes ({} per unit), {} worker(s), N = {}, M = {}, horizon {}, stride {}{}",
        shard.index, shard.count, a.episodes, a.episodes_per_unit, a.workers, a.n, a.finishes, a.horizon, a.stride,
        a.label_until_step.map_or(String::new(), |s| format!(", decisions before step {s}"))
    );
    let r = label_run(
        &a.out,
        &make_env,
        policy.as_ref(),
        task.name(),
        &variants,
        provenance,
        &cfg,
        &progress,
    )?;
    pb.finish_and_clear();
    println!(
        "{} units labelled, {} already there, of {}; {} states, {} candidates; base policy {}/{} episodes; \
         {} of the states have candidates with different q",
        r.units_labelled,
        r.units_skipped,
        r.units_total,
        r.groups,
        r.candidates,
        r.base_successes,
        r.episodes,
        r.groups_with_spread
    );
    println!(
        "cost: {:.0} env steps per labelled state ({} base + {} finish steps), {:.3} s per state, {:.1} s wall with {} worker(s)",
        r.steps_per_group(),
        r.base_steps,
        r.finish_steps,
        r.seconds_per_group(),
        r.wall_s,
        a.workers
    );
    crate::write_json_atomically(
        &a.out.join(format!(
            "meta/run-shard-{}-of-{}.json",
            shard.index, shard.count
        )),
        &serde_json::to_value(&r)?,
    )?;
    Ok(())
}
