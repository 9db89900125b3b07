//! Student checkpoints: a folder with `config.json`, `weights.safetensors` (projectors, head, the
//! verdict-token embedding rows), `lora/` in the PEFT layout (`adapter_config.json` +
//! `adapter_model.safetensors`), `normalizer.json`, and the training log when there is one. Written to a
//! temporary folder and renamed into place; loading validates every part.
use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use candle_core::Tensor;
use dillo_lm::Backbone;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::config::{StudentConfig, VerdictMode};
use crate::normalize::Normalizer;
use crate::student::Student;
use crate::{ModelError, Result};

/// Layout version.
pub const FORMAT: &str = "dillo-student/1";

/// Identity of the backbone a student was trained on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BackboneIdentity {
    pub name: String,
    pub source: String,
    /// SHA-256 of the backbone file (None for directories and in-memory test models).
    pub sha256: Option<String>,
    pub hidden_size: usize,
    pub vocab_size: usize,
}

/// `config.json` of a student checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    pub format: String,
    pub student: StudentConfig,
    pub backbone: BackboneIdentity,
    pub verdict_ids: [u32; 2],
    pub vocab_ids: Vec<u32>,
    pub latent_dim: usize,
    pub chunk_dim: usize,
    /// Free-form provenance: dataset folder and id, split, annotation set, command, wall time.
    pub provenance: serde_json::Value,
}

/// SHA-256 of a file, hex.
pub fn sha256_file(path: &Path) -> Result<String> {
    let mut f = std::fs::File::open(path).map_err(|e| ModelError::io(path, e))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(|e| ModelError::io(path, e))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(format!("{:x}", h.finalize()))
}

/// The identity of a loaded backbone (hashing its file when it is one).
pub fn backbone_identity(bb: &Backbone) -> Result<BackboneIdentity> {
    let source = bb.info().source.clone();
    let p = PathBuf::from(&source);
    let sha256 = if !source.is_empty() && p.is_file() {
        Some(sha256_file(&p)?)
    } else {
        None
    };
    Ok(BackboneIdentity {
        name: bb.info().name.clone(),
        source,
        sha256,
        hidden_size: bb.hidden_size(),
        vocab_size: bb.config().vocab_size,
    })
}

fn ck_err(path: &Path, message: impl std::fmt::Display) -> ModelError {
    ModelError::Checkpoint {
        path: path.to_path_buf(),
        message: message.to_string(),
    }
}

impl Student {
    /// Save to `dir` (replaced atomically). `provenance` is recorded in `config.json`.
    pub fn save(&self, dir: &Path, provenance: serde_json::Value) -> Result<()> {
        let parent = dir.parent().unwrap_or(Path::new("."));
        std::fs::create_dir_all(parent).map_err(|e| ModelError::io(parent, e))?;
        let tmp = dir.with_extension(format!("tmp.{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).map_err(|e| ModelError::io(&tmp, e))?;
        let meta = CheckpointMeta {
            format: FORMAT.into(),
            student: self.cfg.clone(),
            backbone: backbone_identity(&self.backbone)?,
            verdict_ids: self.verdict_ids,
            vocab_ids: self.vocab_ids.clone(),
            latent_dim: self.norm.latent_dim(),
            chunk_dim: self.norm.chunk_dim(),
            provenance,
        };
        let write = |name: &str, text: String| -> Result<()> {
            let p = tmp.join(name);
            std::fs::write(&p, text).map_err(|e| ModelError::io(&p, e))
        };
        write(
            "config.json",
            serde_json::to_string_pretty(&meta).expect("serialisable"),
        )?;
        write(
            "normalizer.json",
            serde_json::to_string(&self.norm).expect("serialisable"),
        )?;
        let mut tensors: HashMap<String, Tensor> = self.proj_z.tensors("proj_z");
        tensors.extend(self.proj_a.tensors("proj_a"));
        if let Some(h) = &self.head {
            tensors.extend(h.tensors());
        }
        if let Some(e) = self.backbone.added_embeddings() {
            tensors.insert("added_embeddings".into(), e.as_tensor().clone());
        }
        candle_core::safetensors::save(&tensors, tmp.join("weights.safetensors"))?;
        self.backbone.save_lora(&tmp.join("lora"))?;
        if dir.exists() {
            let old = dir.with_extension(format!("old.{}", std::process::id()));
            std::fs::rename(dir, &old).map_err(|e| ModelError::io(dir, e))?;
            std::fs::rename(&tmp, dir).map_err(|e| ModelError::io(dir, e))?;
            let _ = std::fs::remove_dir_all(&old);
        } else {
            std::fs::rename(&tmp, dir).map_err(|e| ModelError::io(dir, e))?;
        }
        Ok(())
    }

    /// Read a checkpoint's `config.json`.
    pub fn read_meta(dir: &Path) -> Result<CheckpointMeta> {
        let p = dir.join("config.json");
        if !p.is_file() {
            return Err(ck_err(dir, "not a student checkpoint (no config.json)"));
        }
        let text = std::fs::read_to_string(&p).map_err(|e| ModelError::io(&p, e))?;
        let meta: CheckpointMeta = serde_json::from_str(&text).map_err(|e| ck_err(&p, e))?;
        if meta.format != FORMAT {
            return Err(ck_err(
                &p,
                format!("format '{}' is not '{FORMAT}'", meta.format),
            ));
        }
        Ok(meta)
    }

    /// Load a checkpoint onto `backbone` (which must be the one it was trained on: hidden size,
    /// vocabulary and, for files, the SHA-256 are checked).
    pub fn load(dir: &Path, backbone: Backbone) -> Result<Self> {
        Self::load_as(dir, backbone, None)
    }

    /// [`Student::load`], optionally switching the verdict mode: a checkpoint trained with one mode
    /// (e.g. a stage-2 checkpoint) continues with another. The verdict head is loaded only when the
    /// checkpoint has one; switching to `head` from another mode starts a freshly initialised head.
    pub fn load_as(dir: &Path, backbone: Backbone, verdict: Option<VerdictMode>) -> Result<Self> {
        let mut meta = Self::read_meta(dir)?;
        let trained_with_head = meta.student.verdict == VerdictMode::Head;
        if let Some(v) = verdict {
            meta.student.verdict = v;
        }
        let id = backbone_identity(&backbone)?;
        if (id.hidden_size, id.vocab_size) != (meta.backbone.hidden_size, meta.backbone.vocab_size)
        {
            return Err(ck_err(
                dir,
                format!(
                    "trained on a backbone with hidden size {} and vocabulary {}, given {} and {}",
                    meta.backbone.hidden_size,
                    meta.backbone.vocab_size,
                    id.hidden_size,
                    id.vocab_size
                ),
            ));
        }
        if let (Some(want), Some(got)) = (&meta.backbone.sha256, &id.sha256) {
            if want != got {
                return Err(ck_err(
                    dir,
                    format!(
                        "trained on backbone sha256 {want}, given {got} ({})",
                        id.source
                    ),
                ));
            }
        }
        let np = dir.join("normalizer.json");
        let norm: Normalizer = serde_json::from_str(
            &std::fs::read_to_string(&np).map_err(|e| ModelError::io(&np, e))?,
        )
        .map_err(|e| ck_err(&np, e))?;
        if (norm.latent_dim(), norm.chunk_dim()) != (meta.latent_dim, meta.chunk_dim) {
            return Err(ck_err(
                &np,
                "normaliser dimensions disagree with config.json",
            ));
        }
        let mut s = Student::new(backbone, meta.student.clone(), norm, Vec::new())?;
        if s.verdict_ids != meta.verdict_ids {
            return Err(ck_err(
                dir,
                "verdict token ids differ from the checkpoint's",
            ));
        }
        s.set_vocab(meta.vocab_ids.clone())?;
        let wp = dir.join("weights.safetensors");
        let tensors =
            candle_core::safetensors::load(&wp, s.backbone.device()).map_err(|e| ck_err(&wp, e))?;
        s.proj_z
            .load("proj_z", &tensors)
            .map_err(|e| ck_err(&wp, e))?;
        s.proj_a
            .load("proj_a", &tensors)
            .map_err(|e| ck_err(&wp, e))?;
        if let (Some(h), true) = (&s.head, trained_with_head) {
            h.load(&tensors).map_err(|e| ck_err(&wp, e))?;
        }
        if let (Some(var), Some(t)) = (
            s.backbone.added_embeddings(),
            tensors.get("added_embeddings"),
        ) {
            if var.dims() != t.dims() {
                return Err(ck_err(&wp, "added_embeddings has the wrong shape"));
            }
            // Shipped checkpoints store f16; the variable keeps the backbone's dtype.
            var.set(&t.to_dtype(var.dtype())?)?;
        }
        s.backbone
            .load_lora(&dir.join("lora"))
            .map_err(|e| ck_err(&dir.join("lora"), e))?;
        Ok(s)
    }
}
