//! `dillo counterfactual fit-value` and `value-label`: the cheap variant of the teacher, a value
//! model V(privileged state) fitted on the base policy's own outcomes; and `cues`, which replays
//! labelled states the same way to ask which describable quantities of the outcome rank the
//! candidates.
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use dillo_model::critic::{CriticConfig, GroupTrainConfig, MlpCritic};
use dillo_model::groups::GroupLoss;
use dillo_policy::{checkpoint, Device};
use dillo_sim::Task;

use super::follow;

#[derive(Args)]
pub(super) struct FitValueArgs {
    /// Task.
    #[arg(long)]
    task: Task,
    /// The base policy's checkpoint. Default shipped/<task>/policy.
    #[arg(long)]
    policy: Option<PathBuf>,
    /// Base-policy episodes to fit on.
    #[arg(long, default_value_t = dillo_pipeline::value::ValueFitConfig::default().episodes)]
    episodes: usize,
    /// MT1 seed of their variants (42: the training list).
    #[arg(long, default_value_t = dillo_pipeline::value::ValueFitConfig::default().variant_seed)]
    variant_seed: u32,
    /// Episodes on other variants to score the fit on.
    #[arg(long, default_value_t = dillo_pipeline::value::ValueFitConfig::default().validation_episodes)]
    validation_episodes: usize,
    /// MT1 seed of those (2042: the validation variants).
    #[arg(long, default_value_t = dillo_pipeline::value::ValueFitConfig::default().validation_variant_seed)]
    validation_variant_seed: u32,
    /// Discount per environment step to success of the target (1: the plain success).
    #[arg(long, default_value_t = GroupLoss::default().discount)]
    discount: f64,
    /// Epochs.
    #[arg(long, default_value_t = CriticConfig::default().epochs)]
    epochs: usize,
    /// Seed of the policy's sampling.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Groups folders labelled by rollouts (held-out variants) to measure the value labels
    /// against: their base episodes are replayed, and each state's candidates scored by V after
    /// their chunks only (written to OUT/agreement.json).
    #[arg(long, value_delimiter = ',')]
    agreement: Vec<PathBuf>,
    /// The saved model's folder.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
pub(super) struct ValueLabelArgs {
    /// Task.
    #[arg(long)]
    task: Task,
    /// The base policy's checkpoint (the one the groups were labelled with). Default
    /// shipped/<task>/policy.
    #[arg(long)]
    policy: Option<PathBuf>,
    /// The value model (`dillo counterfactual fit-value`).
    #[arg(long)]
    value_model: PathBuf,
    /// The rollout-labelled groups folder whose states to label.
    #[arg(long)]
    groups: PathBuf,
    /// The value-labelled copy.
    #[arg(long)]
    out: PathBuf,
}

pub(super) fn run_value_label(a: ValueLabelArgs) -> Result<()> {
    let policy = base_policy(a.task, a.policy.as_deref())?;
    let value = MlpCritic::load(&a.value_model)
        .with_context(|| format!("loading the value model {}", a.value_model.display()))?;
    let pb = indicatif::ProgressBar::new(0);
    let ag = dillo_pipeline::value::value_relabel(
        a.task,
        policy.as_ref(),
        &value,
        &a.groups,
        &a.out,
        follow(&pb),
    )?;
    pb.finish_and_clear();
    println!(
        "{} states of {} labelled by the value model -> {} (within-state AUC against the \
         rollouts {:.3}; {:.0} environment steps per state; {:.1} s)",
        ag.states,
        a.groups.display(),
        a.out.display(),
        ag.metrics.within_state_auc,
        ag.value_steps_per_state,
        ag.wall_s
    );
    Ok(())
}

#[derive(Args)]
pub(super) struct CuesArgs {
    /// Task.
    #[arg(long)]
    task: Task,
    /// The base policy's checkpoint (the one the groups were labelled with). Default
    /// shipped/<task>/policy.
    #[arg(long)]
    policy: Option<PathBuf>,
    /// The rollout-labelled groups folder whose states to replay.
    #[arg(long)]
    groups: PathBuf,
    /// The report (JSON, written atomically); the table is printed.
    #[arg(long)]
    out: PathBuf,
}

pub(super) fn run_cues(a: CuesArgs) -> Result<()> {
    let policy = base_policy(a.task, a.policy.as_deref())?;
    let pb = indicatif::ProgressBar::new(0);
    let r = dillo_pipeline::cues::cue_report(a.task, policy.as_ref(), &a.groups, follow(&pb))?;
    pb.finish_and_clear();
    print!(
        "{}",
        dillo_pipeline::cues::cue_table(std::slice::from_ref(&r))
    );
    println!(
        "{} states replayed, {:.0} environment steps per state, {:.1} s",
        r.states, r.steps_per_state, r.wall_s
    );
    crate::write_json_atomically(&a.out, &serde_json::to_value(&r)?)
}

#[derive(Args)]
pub(super) struct CueTableArgs {
    /// Reports written by `dillo counterfactual cues`.
    #[arg(long = "report", required = true)]
    reports: Vec<PathBuf>,
    /// Markdown output (written atomically); printed too.
    #[arg(long)]
    out: PathBuf,
}

pub(super) fn run_cue_table(a: CueTableArgs) -> Result<()> {
    let reports = a
        .reports
        .iter()
        .map(|p| crate::read_json_file(p, "a cue report"))
        .collect::<Result<Vec<dillo_pipeline::cues::CueReport>>>()?;
    let table = dillo_pipeline::cues::cue_table(&reports);
    print!("{table}");
    crate::write_atomic(&a.out, table.as_bytes())
}

/// The base policy at `dir`, else `shipped/<task>/policy`, on one CPU thread (simulation runs
/// beside it).
fn base_policy(task: Task, dir: Option<&std::path::Path>) -> Result<Box<dyn dillo_policy::Policy>> {
    dillo_policy::set_threads(Some(1));
    let dir = dir
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(format!("shipped/{}/policy", task.name())));
    checkpoint::load_any(&dir, &Device::Cpu)
        .with_context(|| format!("loading the policy {}", dir.display()))
}

pub(super) fn run_fit_value(a: FitValueArgs) -> Result<()> {
    let policy = base_policy(a.task, a.policy.as_deref())?;
    let defaults = dillo_pipeline::value::ValueFitConfig::default();
    let cfg = dillo_pipeline::value::ValueFitConfig {
        episodes: a.episodes,
        variant_seed: a.variant_seed,
        validation_episodes: a.validation_episodes,
        validation_variant_seed: a.validation_variant_seed,
        seed: a.seed,
        train: GroupTrainConfig {
            critic: CriticConfig {
                epochs: a.epochs,
                ..defaults.train.critic.clone()
            },
            loss: GroupLoss {
                discount: a.discount,
                ..defaults.train.loss
            },
            ..defaults.train.clone()
        },
    };
    let pb = indicatif::ProgressBar::new(0);
    let (value, r) = dillo_pipeline::value::fit_value_model(
        a.task,
        policy.as_ref(),
        &cfg,
        &a.out,
        |what, i, n| {
            pb.set_length(n as u64);
            pb.set_position(i as u64);
            pb.set_message(what.to_string());
        },
    )?;
    pb.finish_and_clear();
    println!(
        "value model of {} -> {}: {} states of {} episodes (base success {:.1} %); on {} states of \
         {} other episodes (base success {:.1} %), AUC {} for the episode's success, Brier {:.3}; \
         {:.1} s",
        r.task,
        a.out.display(),
        r.samples,
        r.episodes,
        100.0 * r.base_success,
        r.validation_samples,
        r.validation_episodes,
        100.0 * r.validation_base_success,
        r.validation_auc
            .map_or("n/a".to_string(), |v| format!("{v:.3}")),
        r.validation_brier,
        r.wall_s
    );
    let mut agreements = Vec::new();
    for groups in &a.agreement {
        let pb = indicatif::ProgressBar::new(0);
        let ag = dillo_pipeline::value::value_agreement(
            a.task,
            policy.as_ref(),
            &value,
            groups,
            follow(&pb),
        )?;
        pb.finish_and_clear();
        println!(
            "against the rollouts of {}: {} states, within-state AUC {:.3} over {} pairs, regret \
             {:.3} (candidate 0: {:.3}, random: {:.3}); {:.0} environment steps per state; {:.1} s",
            groups.display(),
            ag.states,
            ag.metrics.within_state_auc,
            ag.metrics.pairs,
            ag.metrics.regret,
            ag.metrics.regret_first,
            ag.metrics.regret_random,
            ag.value_steps_per_state,
            ag.wall_s
        );
        agreements.push(serde_json::json!({"groups": groups, "agreement": ag}));
    }
    if !agreements.is_empty() {
        crate::write_json_atomically(
            &a.out.join("agreement.json"),
            &serde_json::Value::Array(agreements),
        )?;
    }
    Ok(())
}
