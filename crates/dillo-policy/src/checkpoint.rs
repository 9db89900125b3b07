//! Checkpoints: a folder holding `weights.safetensors` and `meta.json` ([`PolicyMeta`] plus the
//! algorithm's network configuration), written atomically.
//!
//! A checkpoint is written into a sibling temporary folder which is then renamed into place (an older
//! checkpoint of the same name is renamed aside first and removed afterwards), so a kill at any moment
//! leaves either the old or the new checkpoint, never a mixture. [`load_any`] opens either kind.
use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};

use crate::error::{PolicyError, Result};
use crate::types::{Algo, PolicyMeta, FORMAT};
use crate::Policy;

/// File name of the weights inside a checkpoint folder.
pub const WEIGHTS: &str = "weights.safetensors";
/// File name of the metadata inside a checkpoint folder.
pub const META: &str = "meta.json";

/// Fill a fresh temporary sibling of `dir` with `write`, then rename it into place
/// ([`dillo_sim::atomic::replace_dir`]).
pub(crate) fn write_dir_atomically(
    dir: &Path,
    write: impl FnOnce(&Path) -> Result<()>,
) -> Result<()> {
    dillo_sim::atomic::replace_dir(dir, write)
}

/// Save named tensors and a JSON value into checkpoint folder `dir`, atomically.
pub fn save_folder(
    dir: &Path,
    tensors: &HashMap<String, Tensor>,
    meta: &serde_json::Value,
) -> Result<()> {
    write_dir_atomically(dir, |tmp| {
        let w = tmp.join(WEIGHTS);
        candle_core::safetensors::save(tensors, &w)
            .map_err(|e| PolicyError::ckpt(&w, format!("cannot write weights: {e}")))?;
        let m = tmp.join(META);
        let text = serde_json::to_string_pretty(meta)?;
        std::fs::write(&m, text).map_err(|e| PolicyError::io(&m, e))?;
        Ok(())
    })
}

/// Write `value` as pretty JSON to `path` through a temporary sibling and a rename.
pub fn write_json_atomically(path: &Path, value: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(value)?;
    Ok(dillo_sim::atomic::write_file(path, text.as_bytes())?)
}

/// Read a checkpoint folder: its tensors and its JSON metadata.
pub fn load_folder(
    dir: &Path,
    dev: &Device,
) -> Result<(HashMap<String, Tensor>, serde_json::Value)> {
    if !dir.is_dir() {
        return Err(PolicyError::ckpt(
            dir,
            "not a checkpoint folder (expected a folder with meta.json and weights.safetensors)",
        ));
    }
    let m = dir.join(META);
    let text = std::fs::read_to_string(&m)
        .map_err(|e| PolicyError::ckpt(&m, format!("cannot read: {e}")))?;
    let meta: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| PolicyError::ckpt(&m, format!("invalid JSON: {e}")))?;
    let w = dir.join(WEIGHTS);
    if !w.is_file() {
        return Err(PolicyError::ckpt(&w, "weights file is missing"));
    }
    let tensors = candle_core::safetensors::load(&w, dev)
        .map_err(|e| PolicyError::ckpt(&w, format!("corrupt or unreadable safetensors: {e}")))?;
    Ok((tensors, meta))
}

/// Parse and check the policy metadata of a checkpoint's JSON.
pub fn parse_meta(dir: &Path, meta: &serde_json::Value) -> Result<PolicyMeta> {
    let pm: PolicyMeta = serde_json::from_value(meta.clone())
        .map_err(|e| PolicyError::ckpt(dir, format!("meta.json is not policy metadata: {e}")))?;
    if pm.format != FORMAT {
        return Err(PolicyError::ckpt(
            dir,
            format!("format '{}' is not '{FORMAT}'", pm.format),
        ));
    }
    Ok(pm)
}

fn check_is_folder(dir: &Path) -> Result<()> {
    if !dir.is_dir() {
        return Err(PolicyError::ckpt(
            dir,
            "not a checkpoint folder (expected a folder with meta.json and weights.safetensors)",
        ));
    }
    Ok(())
}

/// Read only the metadata of a policy checkpoint.
pub fn read_meta(dir: &Path) -> Result<PolicyMeta> {
    check_is_folder(dir)?;
    let m = dir.join(META);
    let text = std::fs::read_to_string(&m)
        .map_err(|e| PolicyError::ckpt(&m, format!("cannot read: {e}")))?;
    let v: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| PolicyError::ckpt(&m, format!("invalid JSON: {e}")))?;
    parse_meta(dir, &v)
}

/// The competency spectrum a training run saved in `run_dir`: its `threshold-*` checkpoints and
/// `final`, sorted by name (not the resume state or the periodic evaluations).
pub fn spectrum(run_dir: &Path) -> Result<Vec<std::path::PathBuf>> {
    let mut v: Vec<std::path::PathBuf> = std::fs::read_dir(run_dir)
        .map_err(|e| PolicyError::io(run_dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let name = p
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            (name == "final" || name.starts_with("threshold-")) && p.join("meta.json").is_file()
        })
        .collect();
    v.sort();
    Ok(v)
}

/// Load a policy checkpoint of any algorithm.
pub fn load_any(dir: &Path, dev: &Device) -> Result<Box<dyn Policy>> {
    let meta = read_meta(dir)?;
    Ok(match meta.algo {
        Algo::Sac => Box::new(crate::sac::SacPolicy::load(dir, dev)?),
        Algo::Act => crate::act::ActPolicy::load(dir, dev)?,
    })
}
