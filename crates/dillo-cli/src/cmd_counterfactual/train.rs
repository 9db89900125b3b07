//! `dillo counterfactual train-critic` and `train-student`: judges trained on candidate groups.
use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use dillo_model::critic::{CriticConfig, GroupTrainConfig};
use dillo_model::groups::GroupLoss;
use dillo_model::student_groups::StudentGroupConfig;
use dillo_model::VerdictMode;

#[derive(Args)]
pub(super) struct TrainCriticArgs {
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
pub(super) struct TrainStudentArgs {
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

pub(super) fn run_train(a: TrainCriticArgs) -> Result<()> {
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
    println!("train: {train_m}");
    if !validation.is_empty() {
        let val: Vec<&std::path::Path> = validation.iter().map(PathBuf::as_path).collect();
        let m = evaluate(&val)?;
        println!("validation: {m}");
        crate::write_json_atomically(
            &out.join("validation.json"),
            &serde_json::json!({"train": train_m, "validation": m, "rank_weight": rank_weight}),
        )?;
    }
    Ok(())
}

pub(super) fn run_train_student(a: TrainStudentArgs) -> Result<()> {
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
