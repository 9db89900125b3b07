//! The wire format of the service, and the validation of requests.
//!
//! `POST /v1/evaluate` takes
//!
//! ```json
//! {"task": "drawer-open-v3",              // optional when the service has one task
//!  "latent": [0.1, ...],                  // D_z finite numbers
//!  "candidates": [[...], ...],            // N chunks: k*action_dim numbers each, flat or as k rows
//!  "options": {"descriptions": "none",    // none | selected | all
//!              "deadline_ms": 50,         // answer within this many ms of arrival, whatever happens
//!              "selection": "first-positive", "fallback": "first-candidate", "threshold": 0.5}}
//! ```
//!
//! and answers with an [`EvaluateResponse`]. Every error is `{"error": {"message", "type", "param"}}`
//! with a message that names the offending field.
use dillo_steer::{Fallback, Selection};
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

/// Which candidates are described after the verdicts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Descriptions {
    /// Verdicts only (the default, the fastest).
    #[default]
    None,
    /// The selected candidate.
    Selected,
    /// Every candidate.
    All,
}

impl Descriptions {
    fn parse(s: &str) -> Option<Self> {
        match s {
            "none" => Some(Descriptions::None),
            "selected" => Some(Descriptions::Selected),
            "all" => Some(Descriptions::All),
            _ => None,
        }
    }
}

/// Defaults applied to options a request leaves out.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Defaults {
    /// Positive when p_positive >= threshold.
    pub threshold: f64,
    pub selection: Selection,
    pub fallback: Fallback,
    pub descriptions: Descriptions,
    /// Deadline of a request that gives none (None: no deadline).
    pub deadline_ms: Option<f64>,
}

impl Default for Defaults {
    /// threshold 0.5, max-p-positive, highest-p fallback, no descriptions, no deadline (the demo's
    /// rules; the paper's are first-positive and first-candidate, which a request may ask for).
    fn default() -> Self {
        Defaults {
            threshold: 0.5,
            selection: Selection::MaxPPositive,
            fallback: Fallback::HighestP,
            descriptions: Descriptions::None,
            deadline_ms: None,
        }
    }
}

/// Size limits of a request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Limits {
    /// Candidates per request. Default 64.
    pub max_candidates: usize,
    /// Bytes of a request body. Default 1 MiB.
    pub max_body_bytes: usize,
    /// Longest deadline a request may ask for. Default 60 000 ms.
    pub max_deadline_ms: f64,
    /// Largest |value| of a candidate's action. Default 1: the action box of MetaWorld's and
    /// LIBERO's (tanh-squashed) policies. A chunk outside it is refused, not judged: a judge's p
    /// far outside its training distribution means nothing, and a safety layer must not select it.
    #[serde(default = "default_max_abs_action")]
    pub max_abs_action: f64,
    /// Longest wait (ms) for a request's body once its headers are in; a client that sends less
    /// than it announced gets a 408 then, instead of holding its connection and a worker forever.
    /// Default 10 000.
    #[serde(default = "default_body_timeout_ms")]
    pub body_timeout_ms: f64,
    /// Largest out-of-distribution score (see [`crate::ood`]) of a candidate that may be
    /// selected. Default 20: on the validation variants of soccer and sweep-into (10 205
    /// candidates) the largest score seen was 10.4 and the 99.9th percentile 4.9 to 9.3.
    #[serde(default = "default_max_ood_score")]
    pub max_ood_score: f64,
}

fn default_max_abs_action() -> f64 {
    1.0
}

fn default_max_ood_score() -> f64 {
    20.0
}

fn default_body_timeout_ms() -> f64 {
    10_000.0
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_candidates: 64,
            max_body_bytes: 1 << 20,
            max_deadline_ms: 60_000.0,
            max_abs_action: default_max_abs_action(),
            body_timeout_ms: default_body_timeout_ms(),
            max_ood_score: default_max_ood_score(),
        }
    }
}

/// What the service judges with (`GET /v1/info`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ServiceInfo {
    /// Identity of the student (its weights' SHA-256 prefix, or a name).
    pub student_id: String,
    /// The backbone it runs on (e.g. `gemma-3-270m`).
    pub backbone: String,
    /// Verdict mode of the student (`token-first`, `after-description`, `head`) or the judge's kind.
    pub verdict_mode: String,
    /// D_z: numbers in `latent`.
    pub latent_dim: usize,
    /// Numbers in one candidate chunk (k x action_dim).
    pub chunk_dim: usize,
    /// Chunk length k, when known (then nested candidates are accepted).
    pub k: Option<usize>,
    /// Action dimension, when known.
    pub action_dim: Option<usize>,
    /// Tasks the student serves; a request may leave `task` out when there is exactly one.
    pub tasks: Vec<String>,
    /// Whether descriptions can be asked for.
    pub describes: bool,
    pub defaults: Defaults,
    pub limits: Limits,
    /// The judge's training statistics, when known: then every answer carries OOD scores and
    /// candidates over [`Limits::max_ood_score`] are refused. Not sent in `/v1/info`.
    #[serde(skip)]
    pub ood_stats: Option<std::sync::Arc<dillo_model::normalize::Normalizer>>,
}

impl ServiceInfo {
    /// Attach the judge's training statistics (their dimensions must be the service's).
    pub fn with_ood_stats(
        mut self,
        stats: dillo_model::normalize::Normalizer,
    ) -> crate::Result<Self> {
        if stats.latent_dim() != self.latent_dim || stats.chunk_dim() != self.chunk_dim {
            return Err(crate::ServeError::Invalid(format!(
                "the judge's training statistics are for D_z {} and chunks of {}, the service \
                 takes {} and {}",
                stats.latent_dim(),
                stats.chunk_dim(),
                self.latent_dim,
                self.chunk_dim
            )));
        }
        self.ood_stats = Some(std::sync::Arc::new(stats));
        Ok(self)
    }
}

/// A request's options, defaults filled in.
#[derive(Debug, Clone, PartialEq)]
pub struct Options {
    pub descriptions: Descriptions,
    pub deadline_ms: Option<f64>,
    pub selection: Selection,
    pub fallback: Fallback,
    pub threshold: f64,
}

/// A checked `POST /v1/evaluate` request.
#[derive(Debug, Clone, PartialEq)]
pub struct EvaluateRequest {
    /// The task's canonical registered name (`dillo_tasks`), e.g. `drawer-open-v3`.
    pub task: String,
    pub latent: Vec<f32>,
    /// Flattened chunks, each `chunk_dim` long.
    pub candidates: Vec<Vec<f32>>,
    pub options: Options,
}

/// A request the service refuses: HTTP status, error type, message, and the field at fault.
#[derive(Debug, Clone, PartialEq)]
pub struct ApiError {
    pub status: u16,
    pub kind: &'static str,
    pub message: String,
    pub param: Option<String>,
}

impl ApiError {
    /// 400 invalid_request.
    pub fn bad(message: impl Into<String>, param: Option<&str>) -> Self {
        ApiError {
            status: 400,
            kind: "invalid_request",
            message: message.into(),
            param: param.map(str::to_string),
        }
    }

    /// The JSON body of this error.
    pub fn body(&self) -> Value {
        serde_json::json!({"error": {"message": self.message, "type": self.kind, "param": self.param}})
    }
}

/// The verdict on one candidate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Verdict {
    Positive,
    Negative,
}

/// One candidate in the answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CandidateVerdict {
    /// Index in the request's `candidates`.
    pub index: usize,
    /// None when the deadline passed before the verdicts were ready.
    pub verdict: Option<Verdict>,
    pub p_positive: Option<f64>,
    /// When asked for and made in time.
    pub description: Option<String>,
    /// Distance from the judge's training inputs (see [`crate::ood`]); None when the service has
    /// no training statistics.
    #[serde(default)]
    pub ood_score: Option<f64>,
    /// The score is over the limit: this candidate was not eligible for selection.
    #[serde(default)]
    pub out_of_distribution: bool,
}

/// Where the request's time went, in milliseconds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    /// From arrival (body read and checked) until the verdict batch started.
    pub queue: f64,
    /// The verdict batch this request was part of (None when it did not finish in time).
    pub verdicts: Option<f64>,
    /// The description batch (None when nothing was described).
    pub descriptions: Option<f64>,
    /// From arrival to the answer.
    pub total: f64,
}

/// The batch a request's verdicts were computed in.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BatchInfo {
    /// Requests in the batch (from any client).
    pub requests: usize,
    /// Candidates in the batch.
    pub candidates: usize,
}

/// The answer of `POST /v1/evaluate`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvaluateResponse {
    pub student_id: String,
    pub task: String,
    /// The candidate to execute.
    pub selected: usize,
    /// No candidate was accepted (or the deadline passed first): the fallback rule chose.
    pub fallback: bool,
    /// The deadline passed before the verdicts (then every verdict is null) or before the descriptions
    /// (then the verdicts stand and the descriptions are null).
    pub deadline_missed: bool,
    pub candidates: Vec<CandidateVerdict>,
    pub timing_ms: Timing,
    /// None when the deadline passed before the verdicts.
    pub batch: Option<BatchInfo>,
    /// The latent's own OOD score (None without training statistics).
    #[serde(default)]
    pub latent_ood_score: Option<f64>,
}

/// A JSON parse error, said plainly (Python's `json.dumps` writes NaN/Infinity, which JSON has not).
fn parse_error(e: serde_json::Error, body: &[u8]) -> ApiError {
    let text = String::from_utf8_lossy(body);
    let hint = if text.contains("NaN") || text.contains("Infinity") {
        " (NaN and Infinity are not JSON numbers: every value must be finite)"
    } else {
        ""
    };
    ApiError::bad(format!("request body is not valid JSON: {e}{hint}"), None)
}

/// Finite f32s from a JSON array, or an error naming `field`.
fn numbers(v: &Value, field: &str) -> Result<Vec<f32>, ApiError> {
    let a = v.as_array().ok_or_else(|| {
        ApiError::bad(
            format!("`{field}` must be an array of numbers"),
            Some(field),
        )
    })?;
    a.iter()
        .enumerate()
        .map(|(i, x)| {
            let f = x.as_f64().ok_or_else(|| {
                ApiError::bad(format!("`{field}[{i}]` is not a number: {x}"), Some(field))
            })?;
            let g = f as f32;
            if !g.is_finite() {
                return Err(ApiError::bad(
                    format!("`{field}[{i}]` = {f} is not a finite 32-bit float"),
                    Some(field),
                ));
            }
            Ok(g)
        })
        .collect()
}

fn option_str<'a>(o: &'a Map<String, Value>, key: &str) -> Result<Option<&'a str>, ApiError> {
    match o.get(key) {
        None | Some(Value::Null) => Ok(None),
        Some(Value::String(s)) => Ok(Some(s)),
        Some(_) => Err(ApiError::bad(
            format!("`options.{key}` must be a string"),
            Some(key),
        )),
    }
}

fn option_f64(o: &Map<String, Value>, key: &str) -> Result<Option<f64>, ApiError> {
    match o.get(key) {
        None | Some(Value::Null) => Ok(None),
        Some(v) => v
            .as_f64()
            .map(Some)
            .ok_or_else(|| ApiError::bad(format!("`options.{key}` must be a number"), Some(key))),
    }
}

fn parse_options(v: Option<&Value>, info: &ServiceInfo) -> Result<Options, ApiError> {
    let d = &info.defaults;
    let empty = Map::new();
    let o = match v {
        None | Some(Value::Null) => &empty,
        Some(Value::Object(o)) => o,
        Some(_) => {
            return Err(ApiError::bad(
                "`options` must be an object",
                Some("options"),
            ))
        }
    };
    for key in o.keys() {
        if !matches!(
            key.as_str(),
            "descriptions" | "deadline_ms" | "selection" | "fallback" | "threshold"
        ) {
            return Err(ApiError::bad(
                format!(
                    "unknown option `{key}` (descriptions, deadline_ms, selection, fallback, threshold)"
                ),
                Some(key),
            ));
        }
    }
    let descriptions = match option_str(o, "descriptions")? {
        None => d.descriptions,
        Some(s) => Descriptions::parse(s).ok_or_else(|| {
            ApiError::bad(
                format!("`options.descriptions` is `{s}`: none, selected or all"),
                Some("descriptions"),
            )
        })?,
    };
    if descriptions != Descriptions::None && !info.describes {
        return Err(ApiError::bad(
            format!(
                "this service's judge ({}) gives no descriptions: use `descriptions: none`",
                info.verdict_mode
            ),
            Some("descriptions"),
        ));
    }
    let selection = match option_str(o, "selection")? {
        None => d.selection,
        Some(s) => s.parse().map_err(|e: dillo_steer::SteerError| {
            ApiError::bad(e.to_string(), Some("selection"))
        })?,
    };
    let fallback = match option_str(o, "fallback")? {
        None => d.fallback,
        Some(s) => s
            .parse()
            .map_err(|e: dillo_steer::SteerError| ApiError::bad(e.to_string(), Some("fallback")))?,
    };
    let threshold = option_f64(o, "threshold")?.unwrap_or(d.threshold);
    if !(0.0..=1.0).contains(&threshold) {
        return Err(ApiError::bad(
            format!("`options.threshold` = {threshold} is outside [0, 1]"),
            Some("threshold"),
        ));
    }
    let deadline_ms = match option_f64(o, "deadline_ms")? {
        None => d.deadline_ms,
        Some(ms) if ms > 0.0 && ms <= info.limits.max_deadline_ms => Some(ms),
        Some(ms) => {
            return Err(ApiError::bad(
                format!(
                    "`options.deadline_ms` = {ms} must be in (0, {}]",
                    info.limits.max_deadline_ms
                ),
                Some("deadline_ms"),
            ))
        }
    };
    Ok(Options {
        descriptions,
        deadline_ms,
        selection,
        fallback,
        threshold,
    })
}

/// One candidate: `chunk_dim` numbers, flat or as `k` rows of `action_dim`.
fn parse_candidate(v: &Value, i: usize, info: &ServiceInfo) -> Result<Vec<f32>, ApiError> {
    let field = format!("candidates[{i}]");
    let shape = match (info.k, info.action_dim) {
        (Some(k), Some(a)) => format!("{} (k={k} x action_dim={a})", info.chunk_dim),
        _ => info.chunk_dim.to_string(),
    };
    let rows = v
        .as_array()
        .ok_or_else(|| ApiError::bad(format!("`{field}` must be an array"), Some("candidates")))?;
    let flat = if rows.first().is_some_and(Value::is_array) {
        let (Some(k), Some(a)) = (info.k, info.action_dim) else {
            return Err(ApiError::bad(
                format!("`{field}` is nested, but this service does not know k and action_dim: send {} numbers flat", info.chunk_dim),
                Some("candidates"),
            ));
        };
        if rows.len() != k {
            return Err(ApiError::bad(
                format!("`{field}` has {} rows, expected k={k}", rows.len()),
                Some("candidates"),
            ));
        }
        let mut flat = Vec::with_capacity(info.chunk_dim);
        for (j, row) in rows.iter().enumerate() {
            let r = numbers(row, &format!("{field}[{j}]")).map_err(|e| ApiError {
                param: Some("candidates".into()),
                ..e
            })?;
            if r.len() != a {
                return Err(ApiError::bad(
                    format!(
                        "`{field}[{j}]` has {} values, expected action_dim={a}",
                        r.len()
                    ),
                    Some("candidates"),
                ));
            }
            flat.extend(r);
        }
        flat
    } else {
        numbers(v, &field).map_err(|e| ApiError {
            param: Some("candidates".into()),
            ..e
        })?
    };
    if flat.len() != info.chunk_dim {
        return Err(ApiError::bad(
            format!("`{field}` has {} values, expected {shape}", flat.len()),
            Some("candidates"),
        ));
    }
    let bound = info.limits.max_abs_action as f32;
    if let Some((j, x)) = flat.iter().enumerate().find(|(_, x)| x.abs() > bound) {
        // Well-formed but not an action this policy could take: 422, not 400.
        return Err(ApiError {
            status: 422,
            kind: "out_of_range",
            ..ApiError::bad(
                format!("`{field}` value {j} = {x} is outside the action box [-{bound}, {bound}]"),
                Some("candidates"),
            )
        });
    }
    Ok(flat)
}

impl EvaluateRequest {
    /// Parse and check a request body against the service.
    pub fn parse(body: &[u8], info: &ServiceInfo) -> Result<Self, ApiError> {
        let v: Value = serde_json::from_slice(body).map_err(|e| parse_error(e, body))?;
        let o = v
            .as_object()
            .ok_or_else(|| ApiError::bad("request body must be a JSON object", None))?;
        for key in o.keys() {
            if !matches!(key.as_str(), "task" | "latent" | "candidates" | "options") {
                return Err(ApiError::bad(
                    format!("unknown field `{key}` (task, latent, candidates, options)"),
                    Some(key),
                ));
            }
        }
        let task_name = match o.get("task") {
            Some(Value::String(s)) => s.clone(),
            Some(_) => return Err(ApiError::bad("`task` must be a string", Some("task"))),
            None if info.tasks.len() == 1 => info.tasks[0].clone(),
            None => {
                return Err(ApiError::bad(
                    format!("`task` is required (one of: {})", info.tasks.join(", ")),
                    Some("task"),
                ))
            }
        };
        // Any task of the registry (MetaWorld, LIBERO), by its canonical name or a MetaWorld
        // name without `-v3`.
        let task = dillo_tasks::canonical_name(&task_name)
            .map_err(|e| ApiError::bad(e.to_string(), Some("task")))?;
        if !info.tasks.is_empty() && !info.tasks.contains(&task) {
            return Err(ApiError::bad(
                format!("this student serves {}, not {task}", info.tasks.join(", ")),
                Some("task"),
            ));
        }
        let latent = numbers(
            o.get("latent")
                .ok_or_else(|| ApiError::bad("`latent` is required", Some("latent")))?,
            "latent",
        )?;
        if latent.len() != info.latent_dim {
            return Err(ApiError::bad(
                format!(
                    "`latent` has {} values, this student expects D_z={}",
                    latent.len(),
                    info.latent_dim
                ),
                Some("latent"),
            ));
        }
        let cands = o
            .get("candidates")
            .ok_or_else(|| ApiError::bad("`candidates` is required", Some("candidates")))?
            .as_array()
            .ok_or_else(|| {
                ApiError::bad(
                    "`candidates` must be an array of chunks",
                    Some("candidates"),
                )
            })?;
        if cands.is_empty() || cands.len() > info.limits.max_candidates {
            return Err(ApiError::bad(
                format!(
                    "`candidates` holds {} chunks: between 1 and {} are accepted",
                    cands.len(),
                    info.limits.max_candidates
                ),
                Some("candidates"),
            ));
        }
        let candidates = cands
            .iter()
            .enumerate()
            .map(|(i, c)| parse_candidate(c, i, info))
            .collect::<Result<Vec<_>, _>>()?;
        let options = parse_options(o.get("options"), info)?;
        Ok(EvaluateRequest {
            task,
            latent,
            candidates,
            options,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info() -> ServiceInfo {
        ServiceInfo {
            student_id: "test".into(),
            backbone: "tiny".into(),
            verdict_mode: "head".into(),
            latent_dim: 3,
            chunk_dim: 4,
            k: Some(2),
            action_dim: Some(2),
            tasks: vec!["drawer-open-v3".into()],
            describes: true,
            defaults: Defaults::default(),
            limits: Limits {
                max_candidates: 3,
                max_abs_action: 100.0,
                ..Limits::default()
            },
            ood_stats: None,
        }
    }

    fn parse(body: &str) -> Result<EvaluateRequest, ApiError> {
        EvaluateRequest::parse(body.as_bytes(), &info())
    }

    #[test]
    fn any_registered_task_is_served_not_only_metaworld() {
        let libero = "libero_object/pick_up_the_ketchup_and_place_it_in_the_basket";
        let body = format!(r#"{{"task":"{libero}","latent":[1,2,3],"candidates":[[1,2,3,4]]}}"#);
        let mut i = info();
        i.tasks = vec![libero.into()];
        assert_eq!(
            EvaluateRequest::parse(body.as_bytes(), &i).unwrap().task,
            libero
        );
        // A service without a task list takes any registered task, and refuses the rest by name.
        i.tasks.clear();
        assert_eq!(
            EvaluateRequest::parse(body.as_bytes(), &i).unwrap().task,
            libero
        );
        let unknown =
            br#"{"task":"libero_object/juggle","latent":[1,2,3],"candidates":[[1,2,3,4]]}"#;
        let e = EvaluateRequest::parse(unknown, &i).unwrap_err();
        assert!(e.message.contains("libero_object/juggle"), "{}", e.message);
        assert_eq!(e.param.as_deref(), Some("task"));
    }

    fn message(body: &str) -> String {
        parse(body).unwrap_err().message
    }

    #[test]
    fn a_good_request_takes_flat_or_nested_chunks_and_fills_defaults() {
        let r = parse(r#"{"latent":[1,2,3],"candidates":[[1,2,3,4],[[5,6],[7,8]]]}"#).unwrap();
        assert_eq!(r.task, "drawer-open-v3");
        assert_eq!(
            r.candidates,
            vec![vec![1., 2., 3., 4.], vec![5., 6., 7., 8.]]
        );
        assert_eq!(r.options.selection, Selection::MaxPPositive);
        assert_eq!(r.options.deadline_ms, None);
        let r = parse(
            r#"{"task":"drawer-open","latent":[1,2,3],"candidates":[[1,2,3,4]],
               "options":{"descriptions":"selected","deadline_ms":25,"selection":"first-positive",
               "fallback":"last-refused","threshold":0.7}}"#,
        )
        .unwrap();
        assert_eq!(r.options.descriptions, Descriptions::Selected);
        assert_eq!(r.options.deadline_ms, Some(25.0));
        assert_eq!(r.options.fallback, Fallback::LastRefused);
        assert_eq!(r.options.threshold, 0.7);
    }

    #[test]
    fn bad_requests_are_refused_with_the_field_named() {
        for (body, want) in [
            ("{", "not valid JSON"),
            (
                r#"{"latent":[NaN,1,2],"candidates":[[1,2,3,4]]}"#,
                "NaN and Infinity",
            ),
            ("[1]", "JSON object"),
            (r#"{"latent":[1,2],"candidates":[[1,2,3,4]]}"#, "D_z=3"),
            (
                r#"{"latent":[1,2,3],"candidates":[[1,2,3,4],[1,1e30,1,1]]}"#,
                "`candidates[1]` value 1 = 1000000000000000000000000000000 is outside the action box",
            ),
            (
                r#"{"latent":[1,2,"x"],"candidates":[[1,2,3,4]]}"#,
                "`latent[2]` is not a number",
            ),
            (
                r#"{"latent":[1,2,1e39],"candidates":[[1,2,3,4]]}"#,
                "not a finite 32-bit float",
            ),
            (
                r#"{"latent":[1,2,3],"candidates":[[1,2,3]]}"#,
                "`candidates[0]` has 3 values, expected 4 (k=2 x action_dim=2)",
            ),
            (
                r#"{"latent":[1,2,3],"candidates":[[1,2,3,4],[[1,2],[3]]]}"#,
                "`candidates[1][1]` has 1 values",
            ),
            (
                r#"{"latent":[1,2,3],"candidates":[[[1,2]]]}"#,
                "expected k=2",
            ),
            (r#"{"latent":[1,2,3],"candidates":[]}"#, "between 1 and 3"),
            (
                r#"{"latent":[1,2,3],"candidates":[[1,2,3,4],[1,2,3,4],[1,2,3,4],[1,2,3,4]]}"#,
                "holds 4 chunks",
            ),
            (r#"{"latent":[1,2,3]}"#, "`candidates` is required"),
            (r#"{"candidates":[[1,2,3,4]]}"#, "`latent` is required"),
            (
                r#"{"task":"soccer","latent":[1,2,3],"candidates":[[1,2,3,4]]}"#,
                "serves drawer-open-v3, not soccer-v3",
            ),
            (
                r#"{"task":"pick","latent":[1,2,3],"candidates":[[1,2,3,4]]}"#,
                "pick",
            ),
            (
                r#"{"latent":[1,2,3],"candidates":[[1,2,3,4]],"extra":1}"#,
                "unknown field `extra`",
            ),
            (
                r#"{"latent":[1,2,3],"candidates":[[1,2,3,4]],"options":{"deadline":5}}"#,
                "unknown option `deadline`",
            ),
            (
                r#"{"latent":[1,2,3],"candidates":[[1,2,3,4]],"options":{"deadline_ms":-1}}"#,
                "deadline_ms",
            ),
            (
                r#"{"latent":[1,2,3],"candidates":[[1,2,3,4]],"options":{"threshold":2}}"#,
                "outside [0, 1]",
            ),
            (
                r#"{"latent":[1,2,3],"candidates":[[1,2,3,4]],"options":{"selection":"best"}}"#,
                "unknown selection 'best'",
            ),
            (
                r#"{"latent":[1,2,3],"candidates":[[1,2,3,4]],"options":{"descriptions":"some"}}"#,
                "none, selected or all",
            ),
        ] {
            let m = message(body);
            assert!(m.contains(want), "{body}: {m}");
        }
    }

    #[test]
    fn an_action_outside_the_box_is_a_422_naming_the_candidate() {
        let e = EvaluateRequest::parse(
            br#"{"latent":[1,2,3],"candidates":[[1,2,3,4],[0,0,1e30,0]]}"#,
            &info(),
        )
        .unwrap_err();
        assert_eq!((e.status, e.kind), (422, "out_of_range"));
        assert_eq!(e.param.as_deref(), Some("candidates"));
        assert!(
            e.message.contains("`candidates[1]` value 2"),
            "{}",
            e.message
        );
    }

    #[test]
    fn descriptions_are_refused_when_the_judge_has_none() {
        let mut i = info();
        i.describes = false;
        let e = EvaluateRequest::parse(
            br#"{"latent":[1,2,3],"candidates":[[1,2,3,4]],"options":{"descriptions":"all"}}"#,
            &i,
        )
        .unwrap_err();
        assert!(e.message.contains("gives no descriptions"), "{}", e.message);
        assert_eq!(e.param.as_deref(), Some("descriptions"));
    }
}
