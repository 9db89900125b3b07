//! `dillo counterfactual label`: the counterfactual teacher over the base policy's episodes. The
//! teacher's and the run's flags ([`LabelRunArgs`]) are shared with `dillo libero label`.
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use dillo_policy::{checkpoint, Device, Policy};
use dillo_sim::{Env, MetaWorldEnv, Start, Task, TaskVariant};
use dillo_teacher::counterfactual::{CounterfactualConfig, VerdictRule};
use dillo_teacher::labelling::{label_run, LabelRunConfig, LabelRunReport, Shard};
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
    /// MT1 seed of the variant list (42 is the training list; held-out lists are for evaluation).
    /// Episode i runs on variant i of the list.
    #[arg(long, default_value_t = 42)]
    variant_seed: u32,
    #[command(flatten)]
    run: LabelRunArgs,
}

/// The counterfactual teacher's settings and a labelling run's size, sharding and output.
#[derive(Args)]
pub(crate) struct LabelRunArgs {
    /// Episodes of the run.
    #[arg(long, default_value_t = LabelRunConfig::default().episodes)]
    episodes: usize,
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
    /// Worker threads, each with its own simulator (for a bridged environment, its own process).
    #[arg(long, default_value_t = 1)]
    pub(crate) workers: usize,
    /// This process's part of the run, `i/n` (units i, i+n, ...). Without it, a Slurm array task or
    /// a Kubernetes Indexed Job (with --shard-count) gives the part; otherwise the whole run.
    #[arg(long)]
    shard: Option<Shard>,
    /// Number of shards when the index comes from the scheduler (required for Kubernetes).
    #[arg(long)]
    shard_count: Option<usize>,
    /// Output groups folder.
    #[arg(long)]
    pub(crate) out: PathBuf,
    /// No progress bar.
    #[arg(long)]
    no_progress: bool,
}

impl LabelRunArgs {
    /// The run's configuration, its shard from the flags or the scheduler.
    pub(crate) fn config(&self) -> Result<LabelRunConfig> {
        let shard = match self.shard {
            Some(s) => s,
            None => Shard::from_scheduler(|k| std::env::var(k).ok(), self.shard_count)?
                .unwrap_or_default(),
        };
        Ok(LabelRunConfig {
            teacher: CounterfactualConfig {
                n: self.n,
                finishes: self.finishes,
                horizon: self.horizon,
                stride: self.stride,
                label_until_step: self.label_until_step,
                seed: self.seed,
                rule: VerdictRule {
                    margin: self.margin,
                    high: self.high,
                },
            },
            episodes: self.episodes,
            episodes_per_unit: self.episodes_per_unit,
            workers: self.workers,
            shard,
        })
    }

    /// Run `label` (given the configuration and a progress callback) with a progress bar, print
    /// what it labelled and what it cost, and keep that report as
    /// `OUT/meta/run-shard-i-of-n.json`.
    pub(crate) fn run(
        &self,
        label: impl FnOnce(
            &LabelRunConfig,
            &(dyn Fn(usize, usize) + Sync),
        ) -> std::result::Result<LabelRunReport, anyhow::Error>,
    ) -> Result<()> {
        let cfg = self.config()?;
        let pb = if self.no_progress {
            indicatif::ProgressBar::hidden()
        } else {
            indicatif::ProgressBar::new(0)
        };
        pb.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:40} {pos}/{len} units {elapsed} (eta {eta})",
            )
            .expect("progress template"),
        );
        let (shard, t) = (cfg.shard, &cfg.teacher);
        println!(
            "labelling shard {}/{} of {} episodes ({} per unit), {} worker(s), N = {}, M = {}, horizon {}, stride {}{}",
            shard.index, shard.count, cfg.episodes, cfg.episodes_per_unit, cfg.workers, t.n, t.finishes, t.horizon, t.stride,
            t.label_until_step.map_or(String::new(), |s| format!(", decisions before step {s}"))
        );
        let r = label(&cfg, &follow(&pb))?;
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
            cfg.workers
        );
        crate::write_json_atomically(
            &self.out.join(format!(
                "meta/run-shard-{}-of-{}.json",
                shard.index, shard.count
            )),
            &serde_json::to_value(&r)?,
        )
    }
}

/// The checkpoint at `path`, refused unless it was trained on `task`.
pub(crate) fn policy_for(path: &std::path::Path, task: &str) -> Result<Box<dyn Policy>> {
    dillo_policy::set_threads(Some(1));
    let policy = checkpoint::load_any(path, &Device::Cpu)
        .with_context(|| format!("loading the policy {}", path.display()))?;
    if !policy.meta().tasks.iter().any(|t| t == task) {
        bail!(
            "the policy {} was trained on {:?}, not {task}",
            path.display(),
            policy.meta().tasks,
        );
    }
    Ok(policy)
}

pub(super) fn run_label(a: LabelArgs) -> Result<()> {
    let policy = policy_for(&a.policy, a.task.name())?;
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
    a.run.run(|cfg, progress| {
        Ok(label_run(
            &a.run.out,
            &make_env,
            policy.as_ref(),
            task.name(),
            &Start::variants(&variants),
            provenance,
            cfg,
            progress,
        )?)
    })
}
