//! `dillo eval baselines` (text-observation Zero-Shot / Few-Shot / Few-Shot Captioning baselines on
//! the Gemma backbone) and `dillo eval judge` (LLM-judge fact recall and the AI preference study
//! through an OpenAI-compatible server): one file each.
use std::io::Write;
use std::path::Path;

use anyhow::Result;

use crate::write_atomic;

mod baselines;
mod judge;

pub use baselines::{run_baselines, BaselinesArgs};
pub use judge::{run_judge, JudgeArgs};

fn write_jsonl(path: &Path, rows: &[serde_json::Value]) -> Result<()> {
    let mut buf = Vec::new();
    for r in rows {
        serde_json::to_writer(&mut buf, r)?;
        buf.write_all(b"\n")?;
    }
    write_atomic(path, &buf)
}

fn to_values<T: serde::Serialize>(rows: &[T]) -> Result<Vec<serde_json::Value>> {
    Ok(rows
        .iter()
        .map(serde_json::to_value)
        .collect::<std::result::Result<_, _>>()?)
}
