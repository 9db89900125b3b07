//! `dillo policy select`: a run's best checkpoint on validation variants, measured on held-out
//! ones.
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use dillo_policy::select::{self, SelectConfig};

/// Pick a run's best checkpoint on validation variants (MT1 seed 2042), copy it to RUN/best and
/// measure it on held-out variants: the periodic checkpoints with the highest recorded success
/// and `final` are re-measured, so the reported number is not inflated by the choice.
#[derive(Args)]
pub(super) struct SelectArgs {
    /// Training run folder (holding evals/step-* and final).
    #[arg(long)]
    run: PathBuf,
    /// Periodic checkpoints re-measured (by recorded success), plus final.
    #[arg(long, default_value_t = SelectConfig::default().top)]
    top: usize,
    /// Validation episodes per candidate and task.
    #[arg(long, default_value_t = SelectConfig::default().validation_episodes)]
    validation_episodes: usize,
    /// Held-out episodes for the winner, per task.
    #[arg(long, default_value_t = SelectConfig::default().held_out_episodes)]
    episodes: usize,
    /// CPU threads (default: env DILLO_THREADS or 2).
    #[arg(long)]
    threads: Option<usize>,
}

pub(super) fn run(a: SelectArgs) -> Result<()> {
    let dev = dillo_policy::Device::Cpu;
    let SelectArgs {
        run,
        top,
        validation_episodes,
        episodes,
        threads,
    } = a;
    dillo_policy::set_threads(threads);
    let cfg = SelectConfig {
        top,
        validation_episodes,
        held_out_episodes: episodes,
        ..SelectConfig::default()
    };
    eprintln!(
        "selecting in {}: top {top} periodic checkpoints + final, {validation_episodes} \
             validation episodes each (MT1 seed {})",
        run.display(),
        cfg.validation_seed
    );
    let sel = select::select_best(&run, &cfg, &dev, |c| {
        eprintln!(
            "  {:<40} recorded {:>5}  validation {}",
            c.dir.display(),
            c.recorded
                .map_or("-".to_string(), |s| format!("{:.0} %", 100.0 * s.rate)),
            c.validation
        );
    })
    .with_context(|| format!("selecting in {}", run.display()))?;
    println!(
        "best: {} -> {}; held-out (MT1 seed {}): {}",
        sel.candidates[sel.winner].dir.display(),
        sel.best_dir.display(),
        cfg.held_out_seed,
        sel.held_out
    );
    for (t, st) in &sel.held_out_per_task {
        println!("  {t}: {st}");
    }
    Ok(())
}
