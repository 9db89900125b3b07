//! The LLM judge score: a judge model splits the teacher's reference description into atomic facts
//! (lateral, depth, vertical, gripper, object state, intent) and scores how the candidate supports
//! each one, 1 (full) / 0.5 (partial) / 0 (missing or contradicted); the score of an example is the
//! mean over its facts (fact recall), and a method's score is the mean over its examples.
//!
//! Any OpenAI-compatible chat-completions server can judge (the paper: Qwen2.5-32B-Instruct at
//! temperature 0). Answers are cached on disk by [`dillo_openai::ChatClient`] (SHA-256 of model,
//! prompt and settings), so a killed run resumes for free. An answer that is not the requested JSON
//! is recorded as `unparseable` with the reason and the answer's start; a server that does not answer
//! stops the run with [`JudgeError::Server`] after the client's retries.
//!
//! Missing candidates (a method that produced no description) score 0; unparseable answers are
//! excluded from the means and counted.
use std::collections::{BTreeMap, HashMap};
use std::sync::atomic::{AtomicBool, Ordering};

use dillo_data::predictions::PredictionRow;
use dillo_openai::{parallel_map, ChatClient, ClientError};
use serde::{Deserialize, Serialize};
use serde_json::Value;

/// Errors of a judge run.
#[derive(Debug, thiserror::Error)]
pub enum JudgeError {
    /// The judge server failed (unreachable after retries, or refused the request).
    #[error(transparent)]
    Server(#[from] ClientError),
    /// Bad input (no items, too many candidates).
    #[error("{0}")]
    Config(String),
}

/// Why a judge answer could not be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AnswerError {
    /// No `{...}` in the answer.
    #[error("no JSON object in the answer")]
    NoJson,
    /// A `{...}` that is not valid JSON.
    #[error("invalid JSON: {0}")]
    Json(String),
    /// A required field is missing or has the wrong type.
    #[error("field `{field}`: {message}")]
    Field {
        /// The field.
        field: String,
        /// What is wrong.
        message: String,
    },
}

fn field(field: &str, message: impl Into<String>) -> AnswerError {
    AnswerError::Field {
        field: field.into(),
        message: message.into(),
    }
}

/// The first JSON object in a model's answer: code fences, text around it, `//` comments and
/// trailing commas are tolerated.
pub fn extract_json(text: &str) -> Result<Value, AnswerError> {
    let starts: Vec<usize> = text.match_indices('{').map(|(i, _)| i).take(8).collect();
    if starts.is_empty() {
        return Err(AnswerError::NoJson);
    }
    let mut first_error = None;
    for &i in &starts {
        for candidate in [text[i..].to_string(), relax_json(&text[i..])] {
            let mut it = serde_json::Deserializer::from_str(&candidate).into_iter::<Value>();
            match it.next() {
                Some(Ok(v)) if v.is_object() => return Ok(v),
                Some(Err(e)) => {
                    first_error.get_or_insert_with(|| e.to_string());
                }
                _ => {}
            }
        }
    }
    Err(AnswerError::Json(
        first_error.unwrap_or_else(|| "no object".into()),
    ))
}

/// Drops `//` comments outside strings and commas before `}` / `]`.
fn relax_json(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut in_str = false;
    let mut escaped = false;
    let mut chars = s.chars().peekable();
    while let Some(c) = chars.next() {
        if in_str {
            out.push(c);
            if escaped {
                escaped = false;
            } else if c == '\\' {
                escaped = true;
            } else if c == '"' {
                in_str = false;
            }
            continue;
        }
        match c {
            '"' => {
                in_str = true;
                out.push(c);
            }
            '/' if chars.peek() == Some(&'/') => {
                for d in chars.by_ref() {
                    if d == '\n' {
                        out.push('\n');
                        break;
                    }
                }
            }
            '}' | ']' => {
                let trimmed = out.trim_end().len();
                if out[..trimmed].ends_with(',') {
                    out.truncate(trimmed - 1);
                }
                out.push(c);
            }
            _ => out.push(c),
        }
    }
    out
}

/// What a fact is about.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Aspect {
    /// Left / right.
    Lateral,
    /// Forward / backward.
    Depth,
    /// Up / down.
    Vertical,
    /// Gripper opening, closing, steady.
    Gripper,
    /// The object's state or motion.
    Object,
    /// What the arm does or tries (approach, align, push, move away, misbehave).
    Intent,
    /// An aspect outside the six (kept and scored).
    Other(String),
}

impl Aspect {
    /// Reads an aspect name (case-insensitive, a few aliases).
    pub fn parse(s: &str) -> Aspect {
        let l = s.trim().to_ascii_lowercase().replace(['_', '-'], " ");
        match l.as_str() {
            "lateral" | "left/right" | "x" => Aspect::Lateral,
            "depth" | "forward/backward" | "y" => Aspect::Depth,
            "vertical" | "up/down" | "z" => Aspect::Vertical,
            "gripper" | "gripper state" | "openness" => Aspect::Gripper,
            "object" | "object state" | "object motion" => Aspect::Object,
            "intent" | "proximity" | "interaction" | "proximity/intent" => Aspect::Intent,
            _ => Aspect::Other(l),
        }
    }

    /// The name in reports.
    pub fn name(&self) -> String {
        match self {
            Aspect::Lateral => "lateral".into(),
            Aspect::Depth => "depth".into(),
            Aspect::Vertical => "vertical".into(),
            Aspect::Gripper => "gripper".into(),
            Aspect::Object => "object".into(),
            Aspect::Intent => "intent".into(),
            Aspect::Other(s) => s.clone(),
        }
    }
}

/// One atomic fact of the reference and the candidate's support for it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Fact {
    /// What it is about.
    pub aspect: Aspect,
    /// The fact as the judge wrote it.
    pub fact: String,
    /// 1, 0.5 or 0.
    pub score: f64,
}

/// The facts of one judged example.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FactJudgement {
    /// The reference's atomic facts with their scores (at least one).
    pub facts: Vec<Fact>,
}

impl FactJudgement {
    /// Mean fact recall.
    pub fn recall(&self) -> f64 {
        self.facts.iter().map(|f| f.score).sum::<f64>() / self.facts.len() as f64
    }
}

/// The fact-recall prompt.
pub fn fact_prompt(reference: &str, candidate: &str) -> String {
    format!(
        r#"You are a meticulous evaluator. You are given a REFERENCE (ground-truth description of what a robot arm and an object do) and a CANDIDATE description of the same event.

Step 1. Split the REFERENCE into atomic facts. Each fact states exactly one thing and has one aspect:
- "lateral": left/right motion (of the gripper or the object)
- "depth": forward/backward motion
- "vertical": up/down motion
- "gripper": the gripper opening, closing or staying steady, grasping or releasing
- "object": the object's state or motion (moving, stationary, reaching or leaving the target)
- "intent": what the arm is doing or trying (approaching, aligning, pushing, moving away, misbehaving)

Step 2. Score how well the CANDIDATE supports each fact:
- 1: fully supported (stated or clearly entailed)
- 0.5: partially supported or only implied
- 0: missing or contradicted (e.g., left vs right, open vs close)

## Output Format
Return ONLY valid JSON in this exact format:

{{"facts": [{{"aspect": "<aspect>", "fact": "<one atomic fact of the REFERENCE>", "score": <1, 0.5 or 0>}}]}}

REFERENCE:
{reference}

CANDIDATE:
{candidate}"#,
        reference = reference.trim(),
        candidate = candidate.trim()
    )
}

fn parse_score(v: &Value) -> Option<f64> {
    let x = match v {
        Value::Number(n) => n.as_f64()?,
        Value::String(s) => s.trim().parse().ok()?,
        _ => return None,
    };
    [0.0, 0.5, 1.0].into_iter().find(|s| (x - s).abs() < 1e-9)
}

/// Reads a fact-recall answer: `{"facts": [{"aspect", "fact", "score"}, ...]}` with scores 0, 0.5 or
/// 1 (numbers or numeric strings); at least one fact.
pub fn parse_fact_answer(text: &str) -> Result<FactJudgement, AnswerError> {
    let v = extract_json(text)?;
    let facts = v
        .get("facts")
        .ok_or_else(|| field("facts", "missing"))?
        .as_array()
        .ok_or_else(|| field("facts", "not an array"))?;
    if facts.is_empty() {
        return Err(field("facts", "empty: the reference has no facts"));
    }
    let mut out = Vec::with_capacity(facts.len());
    for (i, f) in facts.iter().enumerate() {
        let name = |k: &str| format!("facts[{i}].{k}");
        let score = f
            .get("score")
            .ok_or_else(|| field(&name("score"), "missing"))?;
        let score = parse_score(score)
            .ok_or_else(|| field(&name("score"), format!("{score} is not 0, 0.5 or 1")))?;
        let aspect = f
            .get("aspect")
            .and_then(Value::as_str)
            .ok_or_else(|| field(&name("aspect"), "missing or not a string"))?;
        let fact = f
            .get("fact")
            .and_then(Value::as_str)
            .unwrap_or_default()
            .to_string();
        out.push(Fact {
            aspect: Aspect::parse(aspect),
            fact,
            score,
        });
    }
    Ok(FactJudgement { facts: out })
}

/// Decoding settings of judge requests.
#[derive(Debug, Clone, PartialEq)]
pub struct JudgeSettings {
    /// Sampling temperature (the paper: 0).
    pub temperature: f64,
    /// Answer length limit.
    pub max_tokens: u32,
    /// Requests in flight at once.
    pub concurrency: usize,
}

impl Default for JudgeSettings {
    fn default() -> Self {
        JudgeSettings {
            temperature: 0.0,
            max_tokens: 400,
            concurrency: 1,
        }
    }
}

/// One candidate description to judge against its reference.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JudgeItem {
    /// Episode id.
    pub episode_id: u64,
    /// Decision index.
    pub decision_index: u32,
    /// The method that wrote the candidate.
    pub method: String,
    /// The teacher's description.
    pub reference: String,
    /// The method's description (`None`: it produced none).
    pub candidate: Option<String>,
}

/// Pairs predictions with references by `(episode_id, decision_index)`; returns the items and the
/// number of predictions without a reference (skipped).
pub fn judge_items(
    references: &HashMap<(u64, u32), String>,
    predictions: &[PredictionRow],
) -> (Vec<JudgeItem>, usize) {
    let mut missing = 0;
    let mut items = Vec::new();
    for p in predictions {
        match references.get(&(p.episode_id, p.decision_index)) {
            Some(r) => items.push(JudgeItem {
                episode_id: p.episode_id,
                decision_index: p.decision_index,
                method: p.method.clone(),
                reference: r.clone(),
                candidate: p.description.clone().filter(|d| !d.trim().is_empty()),
            }),
            None => missing += 1,
        }
    }
    (items, missing)
}

/// Outcome of one judged item.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ItemStatus {
    /// Scored.
    Ok,
    /// The judge's answer could not be read (see `error`).
    Unparseable,
    /// The method gave no description: recall 0, no request.
    NoCandidate,
}

/// The judge's verdict on one item.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JudgeRecord {
    /// Episode id.
    pub episode_id: u64,
    /// Decision index.
    pub decision_index: u32,
    /// Method.
    pub method: String,
    /// Outcome.
    pub status: ItemStatus,
    /// Fact recall (0 for a missing candidate, none when unparseable).
    pub recall: Option<f64>,
    /// The scored facts.
    pub facts: Vec<Fact>,
    /// Why the answer was unparseable.
    pub error: Option<String>,
    /// The judge's answer (its first 500 characters when unparseable, else omitted).
    pub answer: Option<String>,
    /// Served from the cache.
    pub cached: bool,
}

/// Judges every item (at most `settings.concurrency` requests at once; `on_progress(done)` after
/// each). Stops at the first server failure.
pub fn judge_facts(
    client: &ChatClient,
    items: &[JudgeItem],
    settings: &JudgeSettings,
    on_progress: impl Fn(usize) + Sync,
) -> Result<Vec<JudgeRecord>, JudgeError> {
    let abort = AtomicBool::new(false);
    let results = parallel_map(
        items,
        settings.concurrency,
        |it| -> Result<JudgeRecord, Option<ClientError>> {
            let mut rec = JudgeRecord {
                episode_id: it.episode_id,
                decision_index: it.decision_index,
                method: it.method.clone(),
                status: ItemStatus::NoCandidate,
                recall: Some(0.0),
                facts: Vec::new(),
                error: None,
                answer: None,
                cached: false,
            };
            let Some(candidate) = &it.candidate else {
                return Ok(rec);
            };
            if abort.load(Ordering::Relaxed) {
                return Err(None);
            }
            let body = client.user_request(
                &fact_prompt(&it.reference, candidate),
                settings.temperature,
                settings.max_tokens,
            );
            let c = client.complete_text(&body).map_err(|e| {
                abort.store(true, Ordering::Relaxed);
                Some(e)
            })?;
            rec.cached = c.cached;
            match parse_fact_answer(&c.content) {
                Ok(j) => {
                    rec.status = ItemStatus::Ok;
                    rec.recall = Some(j.recall());
                    rec.facts = j.facts;
                }
                Err(e) => {
                    rec.status = ItemStatus::Unparseable;
                    rec.recall = None;
                    rec.error = Some(e.to_string());
                    rec.answer = Some(c.content.chars().take(500).collect());
                }
            }
            Ok(rec)
        },
        on_progress,
    );
    // Items skipped after a failure (`Err(None)`) always come with the failure itself.
    let mut out = Vec::with_capacity(results.len());
    for r in results {
        match r {
            Ok(rec) => out.push(rec),
            Err(Some(e)) => return Err(JudgeError::Server(e)),
            Err(None) => {}
        }
    }
    Ok(out)
}

/// Mean and count.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Mean {
    /// The mean.
    pub mean: f64,
    /// Values averaged.
    pub n: usize,
}

/// Fact-recall summary of one method (or of all, `method = "all"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FactSummary {
    /// Method.
    pub method: String,
    /// Items judged.
    pub items: usize,
    /// Items the judge scored.
    pub scored: usize,
    /// Items whose answer was unparseable (excluded from the mean).
    pub unparseable: usize,
    /// Items without a candidate (recall 0, included in the mean).
    pub no_candidate: usize,
    /// Mean fact recall over scored and candidate-less items; `None` when there are none.
    pub mean_recall: Option<f64>,
    /// Mean score per aspect over the scored facts.
    pub per_aspect: BTreeMap<String, Mean>,
}

fn summary_of<'a>(method: &str, recs: impl Iterator<Item = &'a JudgeRecord>) -> FactSummary {
    let mut s = FactSummary {
        method: method.into(),
        items: 0,
        scored: 0,
        unparseable: 0,
        no_candidate: 0,
        mean_recall: None,
        per_aspect: BTreeMap::new(),
    };
    let (mut sum, mut n) = (0.0, 0usize);
    let mut aspects: BTreeMap<String, (f64, usize)> = BTreeMap::new();
    for r in recs {
        s.items += 1;
        match r.status {
            ItemStatus::Ok => s.scored += 1,
            ItemStatus::Unparseable => s.unparseable += 1,
            ItemStatus::NoCandidate => s.no_candidate += 1,
        }
        if let Some(x) = r.recall {
            sum += x;
            n += 1;
        }
        for f in &r.facts {
            let e = aspects.entry(f.aspect.name()).or_default();
            e.0 += f.score;
            e.1 += 1;
        }
    }
    s.mean_recall = (n > 0).then(|| sum / n as f64);
    s.per_aspect = aspects
        .into_iter()
        .map(|(k, (sum, n))| {
            (
                k,
                Mean {
                    mean: sum / n as f64,
                    n,
                },
            )
        })
        .collect();
    s
}

/// Per-method summaries (sorted by method) followed by the overall one (`"all"`).
pub fn summarize_facts(records: &[JudgeRecord]) -> Vec<FactSummary> {
    let methods: std::collections::BTreeSet<&str> =
        records.iter().map(|r| r.method.as_str()).collect();
    let mut out: Vec<FactSummary> = methods
        .iter()
        .map(|m| summary_of(m, records.iter().filter(|r| r.method == *m)))
        .collect();
    out.push(summary_of("all", records.iter()));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fact_answers_are_parsed_robustly() {
        let j = parse_fact_answer(
            r#"{"facts": [{"aspect": "lateral", "fact": "moves left", "score": 1},
                {"aspect": "Gripper", "fact": "closes", "score": 0.5},
                {"aspect": "object_state", "fact": "drawer still", "score": 0}]}"#,
        )
        .unwrap();
        assert_eq!(j.facts.len(), 3);
        assert_eq!(j.facts[1].aspect, Aspect::Gripper);
        assert_eq!(j.facts[2].aspect, Aspect::Object);
        assert!((j.recall() - 0.5).abs() < 1e-12);
        // fences, prose around, string scores, comments, trailing commas
        let j = parse_fact_answer(
            "Here you go:\n```json\n{\"facts\": [\n {\"aspect\": \"depth\", \"fact\": \"f\", \"score\": \"0.5\"}, // ok\n {\"aspect\": \"motion\", \"fact\": \"g\", \"score\": 1.0},\n]}\n```\nDone.",
        )
        .unwrap();
        assert_eq!(j.facts[1].aspect, Aspect::Other("motion".into()));
        assert!((j.recall() - 0.75).abs() < 1e-12);
    }

    #[test]
    fn bad_fact_answers_have_clear_errors() {
        let err = |t: &str| parse_fact_answer(t).unwrap_err().to_string();
        assert_eq!(
            err("I think it matches well."),
            "no JSON object in the answer"
        );
        assert!(err("{\"facts\": [").starts_with("invalid JSON"));
        assert_eq!(err("{\"score\": 1}"), "field `facts`: missing");
        assert!(err("{\"facts\": []}").contains("empty"));
        assert_eq!(
            err(r#"{"facts": [{"aspect": "depth", "fact": "f", "score": 0.7}]}"#),
            "field `facts[0].score`: 0.7 is not 0, 0.5 or 1"
        );
        assert!(err(r#"{"facts": [{"fact": "f", "score": 1}]}"#).contains("facts[0].aspect"));
        assert!(err(r#"{"facts": "many"}"#).contains("not an array"));
    }

    #[test]
    fn prompt_holds_both_texts_and_the_format() {
        let p = fact_prompt(" The arm moves left. ", "The arm goes right.");
        assert!(p.contains("REFERENCE:\nThe arm moves left.\n\nCANDIDATE:\nThe arm goes right."));
        assert!(p.contains(r#"{"facts": [{"aspect": "<aspect>""#));
        for a in [
            "lateral", "depth", "vertical", "gripper", "object", "intent",
        ] {
            assert!(p.contains(&format!("- \"{a}\":")), "{a}");
        }
    }

    #[test]
    fn items_join_references_and_summaries_count_everything() {
        let refs: HashMap<(u64, u32), String> = [((1, 0), "ref".to_string())].into();
        let row = |e: u64, d: Option<&str>| PredictionRow {
            episode_id: e,
            decision_index: 0,
            method: "zs".into(),
            positive: None,
            p_positive: None,
            description: d.map(String::from),
        };
        let (items, missing) = judge_items(
            &refs,
            &[row(1, Some("a")), row(1, Some(" ")), row(2, Some("b"))],
        );
        assert_eq!((items.len(), missing), (2, 1));
        assert_eq!(items[1].candidate, None);
        let rec = |m: &str, status, recall, facts: Vec<Fact>| JudgeRecord {
            episode_id: 0,
            decision_index: 0,
            method: m.into(),
            status,
            recall,
            facts,
            error: None,
            answer: None,
            cached: false,
        };
        let f = |a: Aspect, s: f64| Fact {
            aspect: a,
            fact: String::new(),
            score: s,
        };
        let recs = vec![
            rec(
                "fs",
                ItemStatus::Ok,
                Some(1.0),
                vec![f(Aspect::Lateral, 1.0)],
            ),
            rec("fs", ItemStatus::NoCandidate, Some(0.0), vec![]),
            rec("fs", ItemStatus::Unparseable, None, vec![]),
            rec(
                "zs",
                ItemStatus::Ok,
                Some(0.25),
                vec![f(Aspect::Lateral, 0.5), f(Aspect::Gripper, 0.0)],
            ),
        ];
        let s = summarize_facts(&recs);
        assert_eq!(s.len(), 3);
        assert_eq!(
            (
                s[0].method.as_str(),
                s[0].items,
                s[0].scored,
                s[0].unparseable,
                s[0].no_candidate
            ),
            ("fs", 3, 1, 1, 1)
        );
        assert_eq!(s[0].mean_recall, Some(0.5));
        assert_eq!(s[2].method, "all");
        assert!((s[2].mean_recall.unwrap() - 1.25 / 3.0).abs() < 1e-12);
        assert_eq!(s[2].per_aspect["lateral"], Mean { mean: 0.75, n: 2 });
    }
}
