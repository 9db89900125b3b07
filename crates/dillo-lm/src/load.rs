//! Loading a backbone from a GGUF file or a Hugging Face directory, and locating the default model.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};

use crate::error::{LmError, Result};
use crate::model::{Backbone, ModelInfo};

/// File name of the default model inside `<cache>/models/`.
pub const DEFAULT_GGUF: &str = "gemma-3-270m-q4_k_m.gguf";

/// The cache root: `$DILLO_CACHE`, else the first `.cache/dillo` found walking up from the current
/// directory, else `<workspace>/.cache/dillo` (relative to this crate's sources).
pub fn cache_dir() -> PathBuf {
    if let Ok(c) = std::env::var("DILLO_CACHE") {
        if !c.is_empty() {
            return PathBuf::from(c);
        }
    }
    if let Ok(mut d) = std::env::current_dir() {
        loop {
            let c = d.join(".cache").join("dillo");
            if c.is_dir() {
                return c;
            }
            if !d.pop() {
                break;
            }
        }
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.cache/dillo")
}

/// Path of the default Gemma-3-270M GGUF in the cache (it may not exist: see `scripts/setup-models.sh`).
pub fn default_model_path() -> PathBuf {
    cache_dir().join("models").join(DEFAULT_GGUF)
}

/// Options of [`load_backbone`].
#[derive(Debug, Clone)]
pub struct LoadOptions {
    /// Device of the weights (default CPU).
    pub device: Device,
    /// Dtype of weights and activations (default F32; F64 for gradient checks).
    pub dtype: DType,
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions {
            device: Device::Cpu,
            dtype: DType::F32,
        }
    }
}

/// Loads a backbone: a `.gguf` file (dequantized) or a Hugging Face checkpoint directory.
pub fn load_backbone(path: &Path, opts: &LoadOptions) -> Result<Backbone> {
    if !path.exists() {
        return Err(LmError::ModelNotFound(path.display().to_string()));
    }
    let (cfg, tok, tensors) = if path.is_dir() {
        crate::hf::read_hf_dir(path, &opts.device)?
    } else {
        let m = crate::gguf::read_gguf(path, &opts.device)?;
        (m.config, m.tokenizer, m.tensors)
    };
    let mut bb = Backbone::from_tensors(cfg, tok, &tensors, &opts.device, opts.dtype)?;
    if !path.is_dir()
        && opts.device.is_cpu()
        && opts.dtype == DType::F32
        && crate::kernels::enabled()
    {
        // exact int8 copies of the quantized projections for the few-row inference kernel
        crate::gguf::attach_packed_weights(&mut bb, path)?;
    }
    let name = path
        .file_name()
        .map(|s| s.to_string_lossy().trim_end_matches(".gguf").to_string())
        .unwrap_or_default();
    bb.set_info(ModelInfo {
        name,
        source: path.display().to_string(),
    });
    Ok(bb)
}

/// Loads the default model from the cache; `ModelNotFound` if it is not there.
pub fn load_default(opts: &LoadOptions) -> Result<Backbone> {
    load_backbone(&default_model_path(), opts)
}

/// Sets the number of CPU threads candle's kernels use (it reads `RAYON_NUM_THREADS` on every call).
/// Call it before the first tensor operation for rayon-based ops to follow too.
pub fn set_threads(n: usize) {
    let n = n.max(1);
    std::env::set_var("RAYON_NUM_THREADS", n.to_string());
}

/// The thread count from `DILLO_THREADS`, else `default`.
pub fn threads_from_env(default: usize) -> usize {
    std::env::var("DILLO_THREADS")
        .ok()
        .and_then(|s| s.parse().ok())
        .filter(|&n| n > 0)
        .unwrap_or(default)
}
