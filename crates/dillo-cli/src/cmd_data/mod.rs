//! `dillo collect`, `dillo annotate` and `dillo data inspect|split`: the distillation dataset.
//! One file per command: [`collect`], [`annotate`]; `dillo data` and the shared helpers here.
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use dillo_data::{Dataset, SplitBy, SplitConfig, Splits};

mod annotate;
mod collect;

pub use annotate::{run_annotate, AnnotateArgs};
pub use collect::{run_collect, CollectArgs};

/// The first camera a dataset stores frames of, if it stores any.
fn stored_frame_camera(ds: &dillo_data::Dataset) -> Option<String> {
    dillo_collect::stored_cameras(ds).into_iter().next()
}

/// `WIDTHxHEIGHT`.
pub(crate) fn parse_size(s: &str) -> Result<(u32, u32)> {
    let (w, h) = s
        .split_once('x')
        .ok_or_else(|| anyhow::anyhow!("size '{s}' must look like 320x240"))?;
    Ok((
        w.trim()
            .parse()
            .with_context(|| format!("width in '{s}'"))?,
        h.trim()
            .parse()
            .with_context(|| format!("height in '{s}'"))?,
    ))
}

/// `dillo data ...`
#[derive(Args)]
pub struct DataArgs {
    #[command(subcommand)]
    command: DataCommand,
}

#[derive(Subcommand)]
enum DataCommand {
    /// Summarise a dataset: episodes, tuples, success share and label balance per checkpoint.
    Inspect {
        /// Dataset folder.
        dir: PathBuf,
    },
    /// Check a whole dataset: every shard's checksum, schema, row count and values, and that its
    /// split still matches the data. Exits non-zero on the first problem, naming it.
    Verify {
        /// Dataset folder.
        dir: PathBuf,
    },
    /// Write meta/splits.json: held-out task variants (or episodes) for evaluation.
    Split {
        /// Dataset folder.
        dir: PathBuf,
        /// Split by variant (held-out placements) or by episode.
        #[arg(long, default_value = "variant")]
        by: String,
        /// Test fraction.
        #[arg(long, default_value_t = 0.1)]
        test_fraction: f64,
        /// Shuffle seed.
        #[arg(long, default_value_t = 42)]
        seed: u64,
    },
}

pub fn run_data(a: DataArgs) -> Result<()> {
    match a.command {
        DataCommand::Inspect { dir } => inspect(&dir),
        DataCommand::Verify { dir } => {
            let r = Dataset::open(&dir)?.verify()?;
            println!(
                "{}: {} shards, {} rows read and checked ({} with a recorded SHA-256){}",
                dir.display(),
                r.shards,
                r.rows,
                r.checksummed,
                if r.split {
                    "; the split matches the data"
                } else {
                    "; no split"
                }
            );
            Ok(())
        }
        DataCommand::Split {
            dir,
            by,
            test_fraction,
            seed,
        } => {
            let ds = Dataset::open(&dir)?;
            let by = match by.as_str() {
                "variant" => SplitBy::Variant,
                "episode" => SplitBy::Episode,
                other => bail!("--by must be variant or episode, not '{other}'"),
            };
            let (splits, test_rows, train_rows) = Splits::write_for(
                &ds,
                SplitConfig {
                    by,
                    test_fraction,
                    seed,
                },
            )?;
            println!(
                "test: {} episodes, {} variants, {test_rows} tuples; train: {train_rows} tuples -> {}",
                splits.test_episodes.len(),
                splits.test_variants.len(),
                dir.join(dillo_data::dataset::SPLITS_FILE).display()
            );
            Ok(())
        }
    }
}

/// Print the summary of a dataset ([`dillo_data::summary`]).
pub fn inspect(dir: &std::path::Path) -> Result<()> {
    let ds = Dataset::open(dir)?;
    print!(
        "{}",
        dillo_data::summary::summarize(&ds, dir).context("reading the dataset")?
    );
    Ok(())
}
