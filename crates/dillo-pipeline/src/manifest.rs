//! Shipped checkpoints: a policy and a student for one task, stored in half precision next to a
//! `MANIFEST.json` that records every file's SHA-256 and where each checkpoint came from (the
//! command, the commit, the data, the wall time). [`verify`] re-hashes every file before anything
//! is loaded, so a truncated or edited checkpoint is refused with the name of the file.
//!
//! Layout of a shipped folder:
//! ```text
//! shipped/<task>/
//!   MANIFEST.json
//!   policy/   meta.json, weights.safetensors              (dillo-policy checkpoint, f16)
//!   student/  config.json, normalizer.json, weights.safetensors, lora/...   (dillo-model, f16)
//!   critic/   config.json, normalizer.json, weights.safetensors  (optional: the counterfactual
//!             critic, f32, added by `dillo counterfactual ship`; steering's default judge
//!             when present)
//! ```
//! The student comes from `dillo ship` (trained by `dillo train`) or is added later by `dillo
//! counterfactual ship --student` (trained on candidate groups).
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use serde::{Deserialize, Serialize};

use crate::{PipelineError, Result};

/// Format tag of [`Manifest`].
pub const MANIFEST_FORMAT: &str = "dillo-shipped/1";
/// File name of the manifest inside a shipped folder.
pub const MANIFEST_FILE: &str = "MANIFEST.json";

/// Where a shipped checkpoint came from.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// The command that produced the original checkpoint.
    pub command: String,
    /// Git commit of the tree that shipped it (`dillo ship` reads `git rev-parse HEAD`; training
    /// metadata does not record its own commit).
    pub commit: String,
    /// The data it was trained on (dataset folder and id, or the environment for RL).
    pub data: String,
    /// Wall time of the training run, seconds (over all its resumed parts).
    pub wall_s: f64,
    /// Path of the original (full-precision) checkpoint.
    pub source: String,
}

/// The contents of `MANIFEST.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Always [`MANIFEST_FORMAT`].
    pub format: String,
    /// Task name, e.g. `drawer-open-v3`.
    pub task: String,
    /// Floating-point type of the stored weights (`f16`).
    pub dtype: String,
    /// SHA-256 (hex) of every file, by path relative to the folder.
    pub files: BTreeMap<String, String>,
    /// Provenance of `policy/`.
    pub policy: Provenance,
    /// Provenance of `student/` (None when the folder ships no student: the demo then steers with
    /// the critic and measures no verdicts or descriptions).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub student: Option<Provenance>,
    /// Provenance of `critic/`, when the folder ships one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub critic: Option<Provenance>,
}

/// SHA-256 of a file, hex.
pub fn sha256_file(path: &Path) -> Result<String> {
    dillo_model::checkpoint::sha256_file(path).map_err(|e| PipelineError::artifact(path, e))
}

/// Every file under `root`, as sorted relative paths with `/` separators.
fn list_files(root: &Path) -> Result<Vec<String>> {
    fn walk(root: &Path, dir: &Path, out: &mut Vec<String>) -> Result<()> {
        let entries = std::fs::read_dir(dir).map_err(|e| PipelineError::io(dir, e))?;
        for entry in entries {
            let p = entry.map_err(|e| PipelineError::io(dir, e))?.path();
            if p.is_dir() {
                walk(root, &p, out)?;
            } else {
                let rel = p.strip_prefix(root).expect("below root");
                out.push(rel.to_string_lossy().replace('\\', "/"));
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    walk(root, root, &mut out)?;
    out.sort();
    Ok(out)
}

/// Copy `src` to `dst` file by file, rewriting every `.safetensors` file with its floating-point
/// tensors cast to `dtype` (integer tensors are kept).
fn copy_converted(src: &Path, dst: &Path, dtype: DType) -> Result<()> {
    for rel in list_files(src)? {
        let from = src.join(&rel);
        let to = dst.join(&rel);
        if let Some(dir) = to.parent() {
            std::fs::create_dir_all(dir).map_err(|e| PipelineError::io(dir, e))?;
        }
        if rel.ends_with(".safetensors") {
            let tensors = candle_core::safetensors::load(&from, &Device::Cpu).map_err(|e| {
                PipelineError::artifact(&from, format!("unreadable safetensors: {e}"))
            })?;
            let mut cast = std::collections::HashMap::new();
            for (name, t) in tensors {
                let t = if t.dtype().is_float() {
                    t.to_dtype(dtype)
                        .map_err(|e| PipelineError::artifact(&from, e))?
                } else {
                    t
                };
                cast.insert(name, t);
            }
            candle_core::safetensors::save(&cast, &to)
                .map_err(|e| PipelineError::artifact(&to, e))?;
        } else {
            std::fs::copy(&from, &to).map_err(|e| PipelineError::io(&from, e))?;
        }
    }
    Ok(())
}

/// What [`ship`] packs.
#[derive(Debug, Clone)]
pub struct ShipRequest {
    pub task: String,
    pub policy_dir: PathBuf,
    /// The student checkpoint with its provenance (None: a policy-only folder, for a critic).
    pub student: Option<(PathBuf, Provenance)>,
    pub policy: Provenance,
}

/// The task name a shipped folder is for: one the policy was trained on (MetaWorld names also
/// without `-v3`), or a benchmark suite whose name prefixes every task of a multi-task policy
/// (`libero_object` for a LIBERO-Object ACT). Anything else is an error listing the policy's tasks.
pub fn shipped_task(name: &str, meta: &dillo_policy::PolicyMeta) -> Result<String> {
    let canonical =
        dillo_tasks::metaworld_name(name).map_or_else(|| name.trim().to_string(), str::to_string);
    if meta.tasks.contains(&canonical) {
        return Ok(canonical);
    }
    let prefix = format!("{canonical}/");
    if !meta.tasks.is_empty() && meta.tasks.iter().all(|t| t.starts_with(&prefix)) {
        return Ok(canonical);
    }
    Err(PipelineError::Config(format!(
        "the policy was trained on {:?}: '{name}' is none of them, nor the suite of all of them",
        meta.tasks
    )))
}

/// The provenance of the student at `dir` for its manifest: `command` and `commit` as given, the
/// data and wall time from the record its training saved with it, a `dillo train` run's or a
/// `dillo counterfactual train-student` run's (`wall_s` overrides the wall time, e.g. the sum
/// over resumed parts).
pub fn student_provenance(
    dir: &Path,
    command: String,
    commit: String,
    wall_s: Option<f64>,
) -> Result<Provenance> {
    let meta = dillo_model::Student::read_meta(dir).map_err(|e| PipelineError::artifact(dir, e))?;
    provenance_of(dir, &meta, command, commit, wall_s)
}

/// [`student_provenance`] from the already-read `config.json` of the student at `dir`.
fn provenance_of(
    dir: &Path,
    meta: &dillo_model::checkpoint::CheckpointMeta,
    command: String,
    commit: String,
    wall_s: Option<f64>,
) -> Result<Provenance> {
    let (data, recorded_wall_s) =
        if let Some(record) = dillo_model::train_run::RunRecord::of(&meta.provenance) {
            let p = &record.provenance;
            (
                format!(
                    "{} (annotations {}, {} train examples)",
                    p.data, p.annotations, p.train_examples
                ),
                record.wall_s,
            )
        } else if let Some(r) = crate::counterfactual::GroupStudentRecord::of(&meta.provenance) {
            (
                format!(
                    "{} of {} states in {} ({} epoch(s), start {})",
                    r.trained_on,
                    r.states,
                    r.groups.join(", "),
                    r.epochs,
                    r.start
                ),
                r.wall_s,
            )
        } else {
            return Err(PipelineError::artifact(
                dir,
                "its provenance is neither a `dillo train` run's record nor a `dillo \
                 counterfactual train-student` one",
            ));
        };
    Ok(Provenance {
        command,
        commit,
        data,
        wall_s: wall_s.unwrap_or(recorded_wall_s),
        source: dir.display().to_string(),
    })
}

/// What a policy checkpoint was trained on, in words, for its manifest: online RL for SAC (with
/// the environment steps and any expert seeding), imitation of scripted demonstrations for ACT.
pub fn policy_data(task: &str, meta: &dillo_policy::PolicyMeta) -> String {
    match meta.algo {
        dillo_policy::Algo::Sac => format!(
            "online RL on {task} ({} env steps{})",
            meta.train_env_steps,
            if meta.expert_seeding.is_some() {
                ", replay seeded with scripted-expert episodes"
            } else {
                ""
            }
        ),
        dillo_policy::Algo::Act => match &meta.expert_seeding {
            Some(e) => format!(
                "imitation of {} scripted-expert demonstrations on {task} (action noise {}), {} updates",
                e.episodes, e.action_noise, meta.train_updates
            ),
            None => format!(
                "imitation of scripted-expert demonstrations on {task}, {} updates",
                meta.train_updates
            ),
        },
    }
}

/// Pack a policy and a student checkpoint into `out` (replaced atomically): weights in f16, the
/// manifest with checksums and provenance. Training-only files (`train_log.jsonl`, resume state)
/// are not shipped.
pub fn ship(req: &ShipRequest, out: &Path) -> Result<Manifest> {
    let mut dirs = vec![("policy", &req.policy_dir)];
    if let Some((dir, _)) = &req.student {
        dirs.push(("student", dir));
    }
    for (what, dir) in dirs {
        if !dir.is_dir() {
            return Err(PipelineError::artifact(
                dir,
                format!("the {what} checkpoint folder does not exist"),
            ));
        }
    }
    let tmp = out.with_extension("tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| PipelineError::io(&tmp, e))?;
    }
    copy_converted(&req.policy_dir, &tmp.join("policy"), DType::F16)?;
    if let Some((dir, _)) = &req.student {
        copy_converted(dir, &tmp.join("student"), DType::F16)?;
    }
    for junk in ["student/train_log.jsonl", "policy/resume.json"] {
        let p = tmp.join(junk);
        if p.exists() {
            std::fs::remove_file(&p).map_err(|e| PipelineError::io(&p, e))?;
        }
    }
    let mut files = BTreeMap::new();
    for rel in list_files(&tmp)? {
        files.insert(rel.clone(), sha256_file(&tmp.join(&rel))?);
    }
    let manifest = Manifest {
        format: MANIFEST_FORMAT.into(),
        task: req.task.clone(),
        dtype: "f16".into(),
        files,
        policy: req.policy.clone(),
        student: req.student.as_ref().map(|(_, p)| p.clone()),
        critic: None,
    };
    let text = serde_json::to_string_pretty(&manifest).expect("serialisable manifest");
    let mp = tmp.join(MANIFEST_FILE);
    std::fs::write(&mp, text).map_err(|e| PipelineError::io(&mp, e))?;
    if out.exists() {
        std::fs::remove_dir_all(out).map_err(|e| PipelineError::io(out, e))?;
    }
    std::fs::rename(&tmp, out).map_err(|e| PipelineError::io(out, e))?;
    Ok(manifest)
}

/// Add (or replace) the counterfactual critic saved in `critic_dir` to the verified shipped folder
/// `shipped`, as `critic/` (copied as saved, f32), and rewrite the manifest with its checksums and
/// `provenance`. `steer_candidates` sets the N the shipped critic steers with (it travels in the
/// critic's own config); `None` ships the critic as saved. The critic is loaded first, so a broken
/// one is refused before anything changes.
pub fn ship_critic(
    shipped: &Path,
    critic_dir: &Path,
    steer_candidates: Option<usize>,
    provenance: Provenance,
) -> Result<Manifest> {
    let mut m = verify(shipped)?;
    let mut critic = dillo_model::critic::MlpCritic::load(critic_dir)
        .map_err(|e| PipelineError::artifact(critic_dir, e))?;
    let tmp = shipped.join("critic.tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| PipelineError::io(&tmp, e))?;
    }
    match steer_candidates {
        Some(n) => {
            critic
                .set_steer_candidates(Some(n))
                .and_then(|()| critic.save(&tmp))
                .map_err(|e| PipelineError::artifact(critic_dir, e))?;
        }
        None => {
            std::fs::create_dir_all(&tmp).map_err(|e| PipelineError::io(&tmp, e))?;
            for name in ["config.json", "normalizer.json", "weights.safetensors"] {
                let from = critic_dir.join(name);
                std::fs::copy(&from, tmp.join(name)).map_err(|e| PipelineError::io(&from, e))?;
            }
        }
    }
    m.critic = Some(provenance);
    install_component(shipped, m, "critic", &tmp)
}

/// Add (or replace) a student trained on candidate groups (`dillo counterfactual
/// train-student`, saved in `student_dir`) to the verified shipped folder `shipped`, as
/// `student/` in half precision, with `command` and the data and wall time its saved record
/// holds. The student must fit the shipped policy (latent and chunk sizes); one that does not, or
/// that is no group-trained student, is refused before anything changes.
pub fn ship_student(shipped: &Path, student_dir: &Path, command: String) -> Result<Manifest> {
    let mut m = verify(shipped)?;
    let meta = dillo_model::Student::read_meta(student_dir)
        .map_err(|e| PipelineError::artifact(student_dir, e))?;
    if crate::counterfactual::GroupStudentRecord::of(&meta.provenance).is_none() {
        return Err(PipelineError::artifact(
            student_dir,
            "its provenance is not a `dillo counterfactual train-student` record",
        ));
    }
    let provenance = provenance_of(
        student_dir,
        &meta,
        command,
        crate::commands::git_commit(),
        None,
    )?;
    let policy = dillo_policy::checkpoint::read_meta(&shipped.join("policy"))
        .map_err(|e| PipelineError::artifact(shipped, e))?;
    crate::demo::check_student_fits(
        student_dir,
        &meta,
        policy.latent_dim,
        policy.k * policy.action_dim,
    )?;
    let tmp = shipped.join("student.tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| PipelineError::io(&tmp, e))?;
    }
    if let Err(e) = copy_converted(student_dir, &tmp, DType::F16) {
        // Leave nothing unlisted behind: `verify` would refuse the folder.
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    for junk in ["train_log.jsonl", "validation.json"] {
        let p = tmp.join(junk);
        if p.exists() {
            std::fs::remove_file(&p).map_err(|e| PipelineError::io(&p, e))?;
        }
    }
    m.student = Some(provenance);
    install_component(shipped, m, "student", &tmp)
}

/// Replace `shipped/<name>` by the finished folder `tmp`, list its files in the manifest `m`
/// (whose provenance for it is already set), write the manifest atomically and verify the result.
fn install_component(shipped: &Path, mut m: Manifest, name: &str, tmp: &Path) -> Result<Manifest> {
    let prefix = format!("{name}/");
    m.files.retain(|k, _| !k.starts_with(&prefix));
    for rel in list_files(tmp)? {
        m.files
            .insert(format!("{prefix}{rel}"), sha256_file(&tmp.join(&rel))?);
    }
    let dst = shipped.join(name);
    if dst.exists() {
        std::fs::remove_dir_all(&dst).map_err(|e| PipelineError::io(&dst, e))?;
    }
    std::fs::rename(tmp, &dst).map_err(|e| PipelineError::io(&dst, e))?;
    let text = serde_json::to_string_pretty(&m).expect("serialisable manifest");
    dillo_data::dataset::write_atomic(&shipped.join(MANIFEST_FILE), text.as_bytes())
        .map_err(|e| PipelineError::artifact(shipped, e))?;
    verify(shipped)
}

/// Read `dir/MANIFEST.json` and check every listed file's SHA-256; files that are present but not
/// listed are refused too (nothing unverified is loaded).
pub fn verify(dir: &Path) -> Result<Manifest> {
    let mp = dir.join(MANIFEST_FILE);
    let text = std::fs::read_to_string(&mp).map_err(|e| PipelineError::io(&mp, e))?;
    let m: Manifest = serde_json::from_str(&text)
        .map_err(|e| PipelineError::artifact(&mp, format!("not a shipped manifest: {e}")))?;
    if m.format != MANIFEST_FORMAT {
        return Err(PipelineError::artifact(
            &mp,
            format!("format '{}', expected '{MANIFEST_FORMAT}'", m.format),
        ));
    }
    for rel in list_files(dir)? {
        if rel != MANIFEST_FILE && !m.files.contains_key(&rel) {
            return Err(PipelineError::artifact(
                &dir.join(&rel),
                "not listed in MANIFEST.json (refusing unverified files)",
            ));
        }
    }
    for (rel, want) in &m.files {
        let p = dir.join(rel);
        if !p.is_file() {
            return Err(PipelineError::artifact(
                &p,
                "listed in MANIFEST.json but missing",
            ));
        }
        let got = sha256_file(&p)?;
        if &got != want {
            return Err(PipelineError::artifact(
                &p,
                format!("checksum mismatch: sha256 {got}, MANIFEST.json says {want}"),
            ));
        }
    }
    Ok(m)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_shipped_folder_is_named_for_a_task_of_the_policy_or_its_suite() {
        use dillo_policy::{Algo, PolicyMeta};
        let sac = PolicyMeta::untrained(
            Algo::Sac,
            vec!["drawer-open-v3".into()],
            (39, 4, 5, 256),
            serde_json::Value::Null,
        );
        assert_eq!(shipped_task("drawer-open", &sac).unwrap(), "drawer-open-v3");
        let e = shipped_task("soccer-v3", &sac).unwrap_err().to_string();
        assert!(
            e.contains("drawer-open-v3") && e.contains("soccer-v3"),
            "{e}"
        );
        assert!(policy_data("drawer-open-v3", &sac).starts_with("online RL on drawer-open-v3"));
        let act = PolicyMeta::untrained(
            Algo::Act,
            vec![
                "libero_object/pick_up_the_ketchup_and_place_it_in_the_basket".into(),
                "libero_object/pick_up_the_milk_and_place_it_in_the_basket".into(),
            ],
            (24, 7, 10, 64),
            serde_json::Value::Null,
        );
        assert_eq!(
            shipped_task("libero_object", &act).unwrap(),
            "libero_object"
        );
        assert!(shipped_task("libero_spatial", &act).is_err());
        assert!(
            shipped_task("libero", &act).is_err(),
            "a prefix of the suite is not the suite"
        );
        assert!(policy_data("libero_object", &act).starts_with("imitation of"));
    }
    use candle_core::Tensor;

    fn fake_checkpoint(dir: &Path) {
        std::fs::create_dir_all(dir.join("lora")).unwrap();
        std::fs::write(dir.join("meta.json"), "{}").unwrap();
        let t = Tensor::new(&[1.0f32, 2.5, -3.0], &Device::Cpu).unwrap();
        let ids = Tensor::new(&[7u32, 9], &Device::Cpu).unwrap();
        let map = std::collections::HashMap::from([("w".to_string(), t), ("ids".to_string(), ids)]);
        candle_core::safetensors::save(&map, dir.join("lora/adapter_model.safetensors")).unwrap();
        std::fs::write(dir.join("train_log.jsonl"), "{}\n").unwrap();
    }

    fn request(root: &Path) -> ShipRequest {
        fake_checkpoint(&root.join("p"));
        fake_checkpoint(&root.join("s"));
        ShipRequest {
            task: "drawer-open-v3".into(),
            policy_dir: root.join("p"),
            student: Some((
                root.join("s"),
                Provenance {
                    command: "dillo train --config x.toml".into(),
                    ..Provenance::default()
                },
            )),
            policy: Provenance::default(),
        }
    }

    #[test]
    fn ship_casts_floats_to_f16_and_verifies() {
        let root = tempfile::tempdir().unwrap();
        let out = root.path().join("shipped");
        let m = ship(&request(root.path()), &out).unwrap();
        assert!(m
            .files
            .contains_key("student/lora/adapter_model.safetensors"));
        assert!(!m.files.contains_key("student/train_log.jsonl"));
        let t = candle_core::safetensors::load(
            out.join("policy/lora/adapter_model.safetensors"),
            &Device::Cpu,
        )
        .unwrap();
        assert_eq!(t["w"].dtype(), DType::F16);
        assert_eq!(t["ids"].dtype(), DType::U32);
        assert_eq!(
            t["w"]
                .to_dtype(DType::F32)
                .unwrap()
                .to_vec1::<f32>()
                .unwrap(),
            vec![1.0, 2.5, -3.0]
        );
        assert_eq!(verify(&out).unwrap(), m);
    }

    #[test]
    fn verify_names_the_tampered_missing_or_unlisted_file() {
        let root = tempfile::tempdir().unwrap();
        let out = root.path().join("shipped");
        ship(&request(root.path()), &out).unwrap();
        std::fs::write(out.join("student/meta.json"), "{\"x\":1}").unwrap();
        let e = verify(&out).unwrap_err().to_string();
        assert!(
            e.contains("student/meta.json") && e.contains("checksum mismatch"),
            "{e}"
        );

        ship(&request(root.path()), &out).unwrap();
        std::fs::remove_file(out.join("policy/meta.json")).unwrap();
        let e = verify(&out).unwrap_err().to_string();
        assert!(
            e.contains("policy/meta.json") && e.contains("missing"),
            "{e}"
        );

        ship(&request(root.path()), &out).unwrap();
        std::fs::write(out.join("policy/extra.bin"), "x").unwrap();
        let e = verify(&out).unwrap_err().to_string();
        assert!(e.contains("extra.bin") && e.contains("not listed"), "{e}");
    }
}
