//! What `dillo serve` and `dillo bench serve` serve: the judge of a shipped folder (its critic or
//! its student) or of a student checkpoint, with the service's defaults and limits checked.
use std::path::{Path, PathBuf};
use std::sync::Arc;

use dillo_serve::api::{Defaults, Descriptions, Limits, ServiceInfo};
use dillo_serve::engine::{EngineConfig, SharedJudge};
use dillo_serve::student::{critic_info, student_info, PolicyShape};
use dillo_steer::{Fallback, Selection};

use crate::{PipelineError, Result};

/// Which judge of a shipped folder to serve.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JudgeChoice {
    /// The counterfactual critic (p = predicted q).
    Critic,
    /// The student.
    Student,
}

impl std::str::FromStr for JudgeChoice {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "critic" => Ok(Self::Critic),
            "student" => Ok(Self::Student),
            other => Err(format!("unknown judge '{other}' (critic or student)")),
        }
    }
}

/// What to serve and how (defaults in brackets).
#[derive(Debug, Clone)]
pub struct ServiceSpec {
    /// A shipped folder, checksums verified before loading [`shipped/drawer-open-v3`].
    pub shipped: PathBuf,
    /// A student checkpoint to serve instead of a shipped folder's judge [none].
    pub student: Option<PathBuf>,
    /// The policy that student was distilled from (its k, action size and tasks) [none].
    pub policy: Option<PathBuf>,
    /// The shipped folder's judge [the critic when it ships one, else the student].
    pub judge: Option<JudgeChoice>,
    /// Selection rule of a request that names none [argmax for the critic, max-p-positive for
    /// a student].
    pub selection: Option<Selection>,
    /// Fallback rule of a request that names none [first-candidate for the critic, highest-p for
    /// a student].
    pub fallback: Option<Fallback>,
    /// Verdict threshold on p_positive [`SteerConfig`'s].
    pub threshold: f64,
    /// Deadline (ms) of a request that gives none [none].
    pub deadline_ms: Option<f64>,
    /// What a request may ask for [`Limits::default`].
    pub limits: Limits,
    /// Batching of the judge [`EngineConfig::default`].
    pub engine: EngineConfig,
    /// Fast inference of a student judge (faster, not exact) [both off].
    pub fast: dillo_model::FastInference,
}

impl Default for ServiceSpec {
    fn default() -> Self {
        Self {
            shipped: PathBuf::from("shipped/drawer-open-v3"),
            student: None,
            policy: None,
            judge: None,
            selection: None,
            fallback: None,
            threshold: dillo_steer::SteerConfig::default().threshold,
            deadline_ms: None,
            limits: Limits::default(),
            engine: EngineConfig::default(),
            fast: dillo_model::FastInference::default(),
        }
    }
}

impl ServiceSpec {
    /// Refuse settings the service cannot honour, naming each by its `dillo serve` flag.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(PipelineError::Config(m));
        let l = &self.limits;
        if !(0.0..=1.0).contains(&self.threshold) {
            return bad(format!("--threshold {} is outside [0, 1]", self.threshold));
        }
        if self.deadline_ms.is_some_and(|d| !d.is_finite() || d <= 0.0) {
            return bad("--deadline-ms must be a finite number of ms > 0".into());
        }
        if !(l.max_abs_action.is_finite() && l.max_abs_action > 0.0) {
            return bad(format!(
                "--max-abs-action {} must be a finite value > 0",
                l.max_abs_action
            ));
        }
        if !(l.max_ood_score.is_finite() && l.max_ood_score > 0.0) {
            return bad(format!(
                "--max-ood-score {}: must be finite and > 0",
                l.max_ood_score
            ));
        }
        if !(l.body_timeout_ms.is_finite() && l.body_timeout_ms > 0.0) {
            return bad(format!(
                "--body-timeout-ms {}: must be finite and > 0",
                l.body_timeout_ms
            ));
        }
        if l.max_candidates == 0
            || l.max_body_bytes == 0
            || self.engine.max_batch_candidates == 0
            || self.engine.max_queue == 0
        {
            return bad(
                "--max-candidates, --max-body-kib, --max-batch-candidates and --max-queue must be at least 1"
                    .into(),
            );
        }
        if self.student.is_some() && self.judge == Some(JudgeChoice::Critic) {
            return bad(
                "--judge critic serves a shipped folder's critic: leave out --student".into(),
            );
        }
        if self.policy.is_some() && self.student.is_none() {
            return bad(
                "--policy describes the policy of a --student checkpoint: give --student too"
                    .into(),
            );
        }
        Ok(())
    }
}

/// The loaded judge, what `/v1/info` says about it, and the engine settings.
pub struct Service {
    /// The judge every request is answered by.
    pub judge: SharedJudge,
    /// What `/v1/info` reports.
    pub info: ServiceInfo,
    /// Batching settings.
    pub engine: EngineConfig,
}

fn policy_shape(dir: &Path) -> Result<PolicyShape> {
    let meta = dillo_policy::checkpoint::read_meta(dir)
        .map_err(|e| PipelineError::artifact(dir, format!("reading the policy: {e}")))?;
    Ok(PolicyShape {
        k: Some(meta.k),
        action_dim: Some(meta.action_dim),
        tasks: meta.tasks.clone(),
    })
}

/// Load the judge `spec` names and describe it.
pub fn load_service(spec: &ServiceSpec) -> Result<Service> {
    spec.validate()?;
    let (student_dir, shape) = match &spec.student {
        Some(s) => (
            s.clone(),
            match &spec.policy {
                Some(p) => policy_shape(p)?,
                None => PolicyShape::default(),
            },
        ),
        None => {
            crate::manifest::verify(&spec.shipped)?;
            (
                spec.shipped.join("student"),
                policy_shape(&spec.shipped.join("policy"))?,
            )
        }
    };
    let critic_dir = spec.shipped.join("critic");
    let use_critic = match spec.judge {
        Some(choice) => choice == JudgeChoice::Critic,
        None => spec.student.is_none() && critic_dir.is_dir(),
    };
    let defaults = Defaults {
        threshold: spec.threshold,
        selection: spec.selection.unwrap_or(if use_critic {
            Selection::ArgMax
        } else {
            Selection::MaxPPositive
        }),
        fallback: spec.fallback.unwrap_or(if use_critic {
            Fallback::FirstCandidate
        } else {
            Fallback::HighestP
        }),
        descriptions: Descriptions::None,
        deadline_ms: spec.deadline_ms,
    };
    let served = |e: dillo_serve::ServeError| PipelineError::stage("serve", e);
    let (judge, info): (SharedJudge, ServiceInfo) = if use_critic {
        let critic = dillo_model::critic::MlpCritic::load(&critic_dir)
            .map_err(|e| PipelineError::artifact(&critic_dir, e))?;
        let info = critic_info(&critic_dir, &critic, shape, defaults, spec.limits.clone())
            .map_err(served)?;
        (Arc::new(critic), info)
    } else {
        let mut student = crate::demo::load_saved_student(&student_dir)?;
        student
            .use_fast_inference(spec.fast)
            .map_err(|e| PipelineError::artifact(&student_dir, e))?;
        let info = student_info(&student_dir, shape, defaults, spec.limits.clone())
            .and_then(|i| i.with_ood_stats(student.normalizer().clone()))
            .map_err(served)?;
        (Arc::new(student), info)
    };
    Ok(Service {
        judge,
        info,
        engine: spec.engine.clone(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_settings_are_refused_by_name() {
        assert!(ServiceSpec::default().validate().is_ok());
        let with = |f: &dyn Fn(&mut ServiceSpec)| {
            let mut s = ServiceSpec::default();
            f(&mut s);
            s.validate().unwrap_err().to_string()
        };
        assert!(with(&|s| s.threshold = 1.5).contains("threshold"));
        assert!(with(&|s| s.deadline_ms = Some(f64::NAN)).contains("deadline"));
        assert!(with(&|s| s.limits.max_abs_action = 0.0).contains("max-abs-action"));
        assert!(with(&|s| s.limits.max_ood_score = f64::INFINITY).contains("max-ood-score"));
        assert!(with(&|s| s.engine.max_queue = 0).contains("max-queue"));
        assert!(with(&|s| {
            s.student = Some("x".into());
            s.judge = Some(JudgeChoice::Critic);
        })
        .contains("critic"));
        assert!("oracle".parse::<JudgeChoice>().is_err());
        // A shipped folder that is not there is named.
        let e = load_service(&ServiceSpec {
            shipped: "no/such/folder".into(),
            ..ServiceSpec::default()
        })
        .err()
        .unwrap()
        .to_string();
        assert!(e.contains("no/such/folder"), "{e}");
    }
}
