//! Describing a saved student as a service ([`ServiceInfo`]).
use std::path::Path;

use dillo_model::Student;

use crate::api::{Defaults, Limits, ServiceInfo};
use crate::{Result, ServeError};

/// The chunk's shape and the tasks, which the student checkpoint does not record (they come from
/// the policy it was distilled from).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PolicyShape {
    /// Chunk length k.
    pub k: Option<usize>,
    /// Action dimension.
    pub action_dim: Option<usize>,
    /// Tasks served (empty: any MetaWorld task).
    pub tasks: Vec<String>,
}

/// The service info of the student saved in `dir`: its id is the folder's name and the first 12 hex
/// digits of its weights' SHA-256.
pub fn student_info(
    dir: &Path,
    shape: PolicyShape,
    defaults: Defaults,
    limits: Limits,
) -> Result<ServiceInfo> {
    let meta = Student::read_meta(dir).map_err(|e| ServeError::Invalid(e.to_string()))?;
    if let (Some(k), Some(a)) = (shape.k, shape.action_dim) {
        if k * a != meta.chunk_dim {
            return Err(ServeError::Invalid(format!(
                "{}: the student takes chunks of {} values, not k={k} x action_dim={a}",
                dir.display(),
                meta.chunk_dim
            )));
        }
    }
    let weights = dir.join("weights.safetensors");
    let sha = dillo_model::checkpoint::sha256_file(&weights)
        .map_err(|e| ServeError::Invalid(e.to_string()))?;
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "student".into());
    let verdict_mode = serde_json::to_value(meta.student.verdict)
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_default();
    Ok(ServiceInfo {
        student_id: format!("{name}-{}", &sha[..12]),
        backbone: meta.backbone.name.clone(),
        verdict_mode,
        latent_dim: meta.latent_dim,
        chunk_dim: meta.chunk_dim,
        k: shape.k,
        action_dim: shape.action_dim,
        tasks: shape.tasks,
        describes: true,
        defaults,
        limits,
        ood_stats: None,
    })
}

/// What `/v1/info` says about the counterfactual critic saved in `dir` (no descriptions; its p is
/// the predicted q(s, a), ranked by the `argmax` selection), with its training statistics for the
/// OOD scores.
pub fn critic_info(
    dir: &Path,
    critic: &dillo_model::critic::MlpCritic,
    shape: PolicyShape,
    defaults: Defaults,
    limits: Limits,
) -> Result<ServiceInfo> {
    let (latent_dim, chunk_dim) = critic.dims();
    if let (Some(k), Some(a)) = (shape.k, shape.action_dim) {
        if k * a != chunk_dim {
            return Err(ServeError::Invalid(format!(
                "{}: the critic takes chunks of {chunk_dim} values, not k={k} x action_dim={a}",
                dir.display()
            )));
        }
    }
    let sha = dillo_model::checkpoint::sha256_file(&dir.join("weights.safetensors"))
        .map_err(|e| ServeError::Invalid(e.to_string()))?;
    ServiceInfo {
        student_id: format!("critic-{}", &sha[..12]),
        backbone: "none (MLP critic)".into(),
        verdict_mode: "critic-q".into(),
        latent_dim,
        chunk_dim,
        k: shape.k,
        action_dim: shape.action_dim,
        tasks: shape.tasks,
        describes: false,
        defaults,
        limits,
        ood_stats: None,
    }
    .with_ood_stats(critic.normalizer().clone())
}
