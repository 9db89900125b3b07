//! `dillo counterfactual`: label candidate groups with the counterfactual teacher (q under the base
//! policy), merge shards, train and score a critic on them.
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use dillo_model::critic::{CriticConfig, GroupTrainConfig, MlpCritic};
use dillo_model::groups::GroupLoss;
use dillo_model::student_groups::StudentGroupConfig;
use dillo_model::VerdictMode;
use dillo_policy::{checkpoint, Device};
use dillo_sim::{Env, MetaWorldEnv, Task, TaskVariant};
use dillo_teacher::counterfactual::{CounterfactualConfig, VerdictRule};
use dillo_teacher::labelling::{label_run, merge, LabelRunConfig, Shard};
use dillo_teacher::TeacherError;

#[derive(Args)]
pub struct CounterfactualArgs {
    #[command(subcommand)]
    command: CfCommand,
}

#[derive(Subcommand)]
enum CfCommand {
    /// Roll out the base policy and label the N candidates of its states with q (success fraction of
    /// M base-policy finishes after each candidate). Resumable; parallel with --workers; one part of
    /// a bigger run with --shard i/n or a Slurm / Kubernetes array index.
    Label(LabelArgs),
    /// Join the groups folders of one run's shards into one folder.
    Merge(MergeArgs),
    /// Train the MLP critic on candidate groups (soft-target BCE on q + within-state ranking).
    TrainCritic(TrainCriticArgs),
    /// Train the student's verdict (head, or the token-first verdict over the task prompt) on
    /// candidate groups with the critic's loss; steer with it by `dillo steer eval --student OUT
    /// --selection argmax`.
    TrainStudent(TrainStudentArgs),
    /// Within-state AUC, regret and calibration of a saved critic (or student) on candidate groups.
    EvalCritic(EvalCriticArgs),
    /// The cheap variant of the teacher: fit V(privileged state) on the base policy's own episode
    /// outcomes (a critic over the state's features), scored on other variants; steer with it by
    /// `dillo steer eval --controls value-oracle --value-model OUT`.
    FitValue(FitValueArgs),
    /// Label a groups folder's states with a value model instead of rollouts: its base episodes
    /// are replayed, each candidate simulated for its chunk only and scored by V; the copy at OUT
    /// trains a critic like any groups folder.
    ValueLabel(ValueLabelArgs),
    /// Add a trained critic to a shipped folder (`shipped/<task>/critic`, listed in its manifest).
    Ship(ShipCriticArgs),
    /// The markdown table of steering runs (`dillo steer eval` JSON files), arms and controls.
    Report(ReportArgs),
}

#[derive(Args)]
struct ReportArgs {
    /// `LABEL=PATH` of each steering JSON (the label names its variant set).
    #[arg(long = "run", required = true)]
    runs: Vec<String>,
    /// Markdown output (written atomically); printed too.
    #[arg(long)]
    out: PathBuf,
    /// Also draw the runs' arms as an SVG bar chart here (groups: the labels).
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Title of the plot.
    #[arg(long, default_value = "steering")]
    title: String,
}

#[derive(Args)]
struct ShipCriticArgs {
    /// Task.
    #[arg(long)]
    task: Task,
    /// The critic folder written by `train-critic`.
    #[arg(long)]
    critic: PathBuf,
    /// The command that trained it (recorded in the manifest).
    #[arg(long)]
    command: String,
    /// What it was trained on (recorded in the manifest).
    #[arg(long)]
    data: String,
    /// Training wall time in seconds (recorded in the manifest).
    #[arg(long)]
    wall_s: f64,
    /// The shipped folder (default shipped/<task>).
    #[arg(long)]
    shipped: Option<PathBuf>,
    /// Candidates per decision chosen for steering with this critic on validation variants,
    /// recorded in its config.json: `dillo steer eval` and `dillo demo` take it when `--n` is not
    /// given (default: none recorded; they use 10 with argmax).
    #[arg(long)]
    candidates: Option<usize>,
}

#[derive(Args)]
struct LabelArgs {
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

#[derive(Args)]
struct FitValueArgs {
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
struct ValueLabelArgs {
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

#[derive(Args)]
struct MergeArgs {
    /// The shards' groups folders.
    #[arg(required = true)]
    parts: Vec<PathBuf>,
    /// The merged folder.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct TrainCriticArgs {
    /// Groups folders to train on.
    #[arg(long, required = true, value_delimiter = ',')]
    groups: Vec<PathBuf>,
    /// Groups folders to score the critic on after training (held-out variants).
    #[arg(long, value_delimiter = ',')]
    validation: Vec<PathBuf>,
    /// Weight of the within-state pairwise ranking loss (0: the plain soft-target loss).
    #[arg(long, default_value_t = GroupLoss::default().rank_weight)]
    rank_weight: f64,
    /// Discount per environment step to success of the training target, in (0, 1]: q times
    /// discount^steps, so that among equally successful candidates the faster ranks higher (1: q).
    #[arg(long, default_value_t = GroupLoss::default().discount)]
    discount: f64,
    /// Networks in the critic's ensemble (seeds `seed, seed + 1, ...`; p from their mean logit).
    #[arg(long, default_value_t = GroupTrainConfig::default().members)]
    members: usize,
    /// Epochs.
    #[arg(long, default_value_t = CriticConfig::default().epochs)]
    epochs: usize,
    /// Hidden width.
    #[arg(long, default_value_t = CriticConfig::default().hidden)]
    hidden: usize,
    /// Learning rate.
    #[arg(long, default_value_t = CriticConfig::default().lr)]
    lr: f64,
    /// Seed of initialisation and batch order.
    #[arg(long, default_value_t = CriticConfig::default().seed)]
    seed: u64,
    /// The saved critic's folder.
    #[arg(long)]
    out: PathBuf,
}

/// The verdict modes that train on groups without a description.
#[derive(Clone, Copy, clap::ValueEnum)]
enum GroupVerdict {
    /// The verdict head on the projector output (no LLM pass).
    Head,
    /// The LLM's verdict token right after the prefix, over the task prompt's KV cache.
    TokenFirst,
}

impl From<GroupVerdict> for VerdictMode {
    fn from(v: GroupVerdict) -> Self {
        match v {
            GroupVerdict::Head => VerdictMode::Head,
            GroupVerdict::TokenFirst => VerdictMode::TokenFirst,
        }
    }
}

#[derive(Args)]
struct TrainStudentArgs {
    /// Groups folders to train on (one task).
    #[arg(long, required = true, value_delimiter = ',')]
    groups: Vec<PathBuf>,
    /// Groups folders to score the student on after training (held-out variants).
    #[arg(long, value_delimiter = ',')]
    validation: Vec<PathBuf>,
    /// Verdict mode.
    #[arg(long, value_enum, default_value_t = GroupVerdict::Head)]
    verdict: GroupVerdict,
    /// Start from this saved student (its projectors, adapters and normaliser); default a fresh
    /// student on the cached Gemma-3 270M.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Weight of the within-state pairwise ranking loss (0: the plain soft-target loss).
    #[arg(long, default_value_t = GroupLoss::default().rank_weight)]
    rank_weight: f64,
    /// Discount per environment step to success of the training target, in (0, 1].
    #[arg(long, default_value_t = GroupLoss::default().discount)]
    discount: f64,
    /// Epochs.
    #[arg(long, default_value_t = StudentGroupConfig::default().epochs)]
    epochs: usize,
    /// Peak learning rate.
    #[arg(long, default_value_t = StudentGroupConfig::default().lr)]
    lr: f64,
    /// Seed of the batch order.
    #[arg(long, default_value_t = StudentGroupConfig::default().seed)]
    seed: u64,
    /// Token-first verdicts: train the LoRA adapters too (the prompt runs in every step's packed
    /// pass instead of from its cache).
    #[arg(long)]
    train_adapters: bool,
    /// Threads of the backbone's matrix products (default: DILLO_THREADS, else 2).
    #[arg(long)]
    threads: Option<usize>,
    /// The saved student's folder.
    #[arg(long)]
    out: PathBuf,
    /// No progress bar.
    #[arg(long)]
    no_progress: bool,
}

#[derive(Args)]
struct EvalCriticArgs {
    /// A critic saved by `train-critic`.
    #[arg(long, required_unless_present = "student", conflicts_with = "student")]
    critic: Option<PathBuf>,
    /// Or a student saved by `train-student` (or any student: its p is scored against q).
    #[arg(long)]
    student: Option<PathBuf>,
    /// Groups folders to score on.
    #[arg(long, required = true, value_delimiter = ',')]
    groups: Vec<PathBuf>,
    /// Write the metrics as JSON here.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(a: CounterfactualArgs) -> Result<()> {
    match a.command {
        CfCommand::Label(a) => run_label(a),
        CfCommand::Merge(a) => {
            let parts: Vec<&std::path::Path> = a.parts.iter().map(PathBuf::as_path).collect();
            let units = merge(&parts, &a.out)?;
            println!("{units} units -> {}", a.out.display());
            Ok(())
        }
        CfCommand::TrainCritic(a) => run_train(a),
        CfCommand::FitValue(a) => run_fit_value(a),
        CfCommand::ValueLabel(a) => {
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
        CfCommand::Report(a) => {
            let mut runs = Vec::new();
            for r in &a.runs {
                let Some((label, path)) = r.rsplit_once('=') else {
                    bail!("--run '{r}': expected LABEL=PATH");
                };
                runs.push(dillo_pipeline::counterfactual::read_steering(
                    label,
                    std::path::Path::new(path),
                )?);
            }
            let table = dillo_pipeline::counterfactual::steering_table(&runs);
            print!("{table}");
            if let Some(p) = &a.plot {
                let svg = dillo_pipeline::counterfactual::steering_svg(&a.title, &runs)?;
                crate::write_atomic(p, svg.as_bytes())?;
            }
            crate::write_atomic(&a.out, table.as_bytes())
        }
        CfCommand::Ship(a) => {
            let shipped = a
                .shipped
                .unwrap_or_else(|| PathBuf::from("shipped").join(a.task.name()));
            // The chosen N travels in the critic's own config.json, so the copy is made first.
            let staged = std::env::temp_dir().join(format!("dillo-ship-{}", std::process::id()));
            let source = match a.candidates {
                Some(n) => {
                    let mut c = MlpCritic::load(&a.critic)?;
                    c.set_steer_candidates(Some(n))?;
                    c.save(&staged)?;
                    staged.clone()
                }
                None => a.critic.clone(),
            };
            let m = dillo_pipeline::manifest::ship_critic(
                &shipped,
                &source,
                dillo_pipeline::manifest::Provenance {
                    command: a.command,
                    commit: dillo_pipeline::commands::git_commit(),
                    data: a.data,
                    wall_s: a.wall_s,
                    source: a.critic.display().to_string(),
                },
            );
            let _ = std::fs::remove_dir_all(&staged);
            let m = m?;
            println!("{} files verified in {}", m.files.len(), shipped.display());
            Ok(())
        }
        CfCommand::TrainStudent(a) => run_train_student(a),
        CfCommand::EvalCritic(a) => {
            let dirs: Vec<&std::path::Path> = a.groups.iter().map(PathBuf::as_path).collect();
            let m = match (&a.critic, &a.student) {
                (Some(c), _) => {
                    dillo_pipeline::counterfactual::evaluate_critic(&MlpCritic::load(c)?, &dirs)?
                }
                (None, Some(s)) => {
                    dillo_lm::set_threads(dillo_lm::load::threads_from_env(2));
                    let student = dillo_pipeline::demo::load_saved_student(s)?;
                    dillo_pipeline::counterfactual::evaluate_student(&student, &dirs)?
                }
                (None, None) => bail!("name --critic or --student"),
            };
            print_metrics(&m);
            if let Some(out) = &a.out {
                crate::write_json_atomically(out, &serde_json::to_value(&m)?)?;
            }
            Ok(())
        }
    }
}

fn print_metrics(m: &dillo_eval::ranking::RankingMetrics) {
    println!(
        "{} states ({} with differing q, {} pairs): within-state AUC {:.3}; regret {:.3} \
         (candidate 1: {:.3}, random: {:.3}); q best {:.3} / chosen {:.3} / candidate 1 {:.3}; \
         calibration error {:.3}",
        m.groups,
        m.groups_with_spread,
        m.pairs,
        m.within_state_auc,
        m.regret,
        m.regret_first,
        m.regret_random,
        m.q_best,
        m.q_chosen,
        m.q_first,
        m.calibration_error
    );
}

fn run_label(a: LabelArgs) -> Result<()> {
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

/// A progress callback `(done, total)` that moves `pb`.
fn follow(pb: &indicatif::ProgressBar) -> impl Fn(usize, usize) + Sync + '_ {
    move |done, total| {
        pb.set_length(total as u64);
        pb.set_position(done as u64);
    }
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

fn run_fit_value(a: FitValueArgs) -> Result<()> {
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

fn run_train(a: TrainCriticArgs) -> Result<()> {
    dillo_policy::set_threads(None);
    let cfg = GroupTrainConfig {
        critic: CriticConfig {
            hidden: a.hidden,
            epochs: a.epochs,
            lr: a.lr,
            seed: a.seed,
            ..CriticConfig::default()
        },
        loss: GroupLoss {
            rank_weight: a.rank_weight,
            discount: a.discount,
            ..GroupLoss::default()
        },
        members: a.members,
        ..GroupTrainConfig::default()
    };
    let t = std::time::Instant::now();
    let train: Vec<&std::path::Path> = a.groups.iter().map(PathBuf::as_path).collect();
    let (critic, loss, train_m) =
        dillo_pipeline::counterfactual::train_critic(&train, &cfg, &a.out)?;
    report_training(
        "critic",
        t.elapsed(),
        loss,
        &train_m,
        &a.validation,
        a.rank_weight,
        &a.out,
        |val| {
            Ok(dillo_pipeline::counterfactual::evaluate_critic(
                &critic, val,
            )?)
        },
    )
}

/// Print what a judge trained on groups scores on its training groups and, when given, on the
/// validation groups (then also written to `OUT/validation.json`).
#[allow(clippy::too_many_arguments)]
fn report_training(
    what: &str,
    took: std::time::Duration,
    loss: f64,
    train_m: &dillo_eval::ranking::RankingMetrics,
    validation: &[PathBuf],
    rank_weight: f64,
    out: &std::path::Path,
    evaluate: impl FnOnce(&[&std::path::Path]) -> Result<dillo_eval::ranking::RankingMetrics>,
) -> Result<()> {
    println!(
        "{what} trained on {} states in {:.1} s (final loss {loss:.4}) -> {}",
        train_m.groups,
        took.as_secs_f64(),
        out.display()
    );
    print!("train: ");
    print_metrics(train_m);
    if !validation.is_empty() {
        let val: Vec<&std::path::Path> = validation.iter().map(PathBuf::as_path).collect();
        let m = evaluate(&val)?;
        print!("validation: ");
        print_metrics(&m);
        crate::write_json_atomically(
            &out.join("validation.json"),
            &serde_json::json!({"train": train_m, "validation": m, "rank_weight": rank_weight}),
        )?;
    }
    Ok(())
}

fn run_train_student(a: TrainStudentArgs) -> Result<()> {
    dillo_lm::set_threads(
        a.threads
            .unwrap_or_else(|| dillo_lm::load::threads_from_env(2)),
    );
    let cfg = StudentGroupConfig {
        loss: GroupLoss {
            rank_weight: a.rank_weight,
            discount: a.discount,
            ..GroupLoss::default()
        },
        epochs: a.epochs,
        lr: a.lr,
        seed: a.seed,
        train_adapters: a.train_adapters,
        ..StudentGroupConfig::default()
    };
    let start = match &a.init {
        Some(p) => dillo_pipeline::counterfactual::StudentStart::From(p.clone()),
        None => dillo_pipeline::counterfactual::StudentStart::Fresh,
    };
    let t = std::time::Instant::now();
    let train: Vec<&std::path::Path> = a.groups.iter().map(PathBuf::as_path).collect();
    let bar = if a.no_progress {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(0)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} steps {msg} {elapsed} (eta {eta})",
        )
        .expect("progress template"),
    );
    let (student, loss, train_m) = dillo_pipeline::counterfactual::train_student(
        &train,
        &start,
        a.verdict.into(),
        &cfg,
        &a.out,
        |st| {
            bar.set_length(st.steps as u64);
            bar.set_position(st.step as u64);
            bar.set_message(format!("epoch {} loss {:.4}", st.epoch + 1, st.loss));
            // One line per tenth of the run too, for logs (the bar draws only on a terminal).
            let tenth = st.steps.div_ceil(10).max(1);
            if st.step % tenth == 0 || st.step == st.steps {
                bar.suspend(|| {
                    eprintln!(
                        "step {}/{} (epoch {}): loss {:.4}, {:.0} s",
                        st.step,
                        st.steps,
                        st.epoch + 1,
                        st.loss,
                        st.elapsed_s
                    )
                });
            }
        },
    )?;
    bar.finish_and_clear();
    report_training(
        &format!("student ({:?} verdict)", VerdictMode::from(a.verdict)),
        t.elapsed(),
        loss,
        &train_m,
        &a.validation,
        a.rank_weight,
        &a.out,
        |val| {
            Ok(dillo_pipeline::counterfactual::evaluate_student(
                &student, val,
            )?)
        },
    )
}
