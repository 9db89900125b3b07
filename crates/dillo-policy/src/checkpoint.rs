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
    Ok((upgrade_legacy_names(tensors)?, meta))
}

/// Checkpoints written before the policies moved onto the dillo-nn toolkit named a dense layer's
/// weights `X.w` with shape `[in, out]`, its bias `X.b` with shape `[1, out]`, and a LayerNorm's
/// gain and shift `X.g`, `X.b` with shape `[1, 1, d]`. Today's names are candle_nn's: `X.weight`
/// `(out, in)` and `X.bias`, `(d)` for a norm. This renames (and transposes or flattens) every
/// old-style tensor whose new name is absent, so that old checkpoints, the shipped ones among
/// them, load unchanged; other tensors pass through.
pub fn upgrade_legacy_names(tensors: HashMap<String, Tensor>) -> Result<HashMap<String, Tensor>> {
    let mut out = HashMap::with_capacity(tensors.len());
    let mut legacy = Vec::new();
    for (name, t) in tensors {
        let renamed = [(".w", ".weight"), (".g", ".weight"), (".b", ".bias")]
            .iter()
            .find_map(|(old, new)| {
                name.strip_suffix(old)
                    .map(|stem| (*old, format!("{stem}{new}")))
            });
        match renamed {
            Some(r) => legacy.push((name, r, t)),
            None => {
                out.insert(name, t);
            }
        }
    }
    for (name, (old, new), t) in legacy {
        if out.contains_key(&new) {
            out.insert(name, t);
            continue;
        }
        let t = if old == ".w" {
            t.t()?.contiguous()?
        } else {
            t.flatten_all()?
        };
        out.insert(new, t);
    }
    Ok(out)
}

/// Overwrite `params` from `tensors[prefix + name]`, every name, shape and value checked; errors
/// name `file`.
pub fn load_params(
    params: &dillo_nn::Params,
    tensors: &HashMap<String, Tensor>,
    prefix: &str,
    file: &Path,
) -> Result<()> {
    params
        .load(tensors, prefix)
        .map_err(|e| PolicyError::ckpt(file, e.to_string()))
}

/// Resume states written before the dillo-nn toolkit kept Adam's moments by parameter name
/// (`…m.<name>`, `…step`); those cannot continue a run exactly, so they are refused by name.
pub fn refuse_legacy_optimizer(tensors: &HashMap<String, Tensor>, file: &Path) -> Result<()> {
    if tensors.keys().any(|k| k.ends_with(".step")) {
        return Err(PolicyError::ckpt(
            file,
            "this resume state was written by an older dillo (optimiser moments by parameter \
             name); start the run again in a new folder, or finish it with the older build",
        ));
    }
    Ok(())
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
