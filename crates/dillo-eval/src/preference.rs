//! The AI preference study (paper, appendix "AI-Based Study"): for one reference, the judge sees the
//! descriptions of K methods as numbered responses and names the best match, with the appendix
//! prompt verbatim.
//!
//! Position bias is controlled: the responses are shown in a seeded random order per example
//! ([`PositionMode::Random`]) or in every order ([`PositionMode::AllPermutations`], K! queries per
//! example); the shown order is recorded with each answer. The report gives each method's win rate
//! and the pick rate of each position (1/K each for an unbiased judge).
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::sync::atomic::{AtomicBool, Ordering};

use dillo_data::predictions::PredictionRow;
use dillo_openai::{parallel_map, ChatClient, ClientError};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::judge::{extract_json, AnswerError, JudgeError, JudgeSettings};

/// Most candidates per query with [`PositionMode::AllPermutations`] (5! = 120 queries per example).
pub const MAX_PERMUTED: usize = 5;

/// The preference prompt of the paper's appendix.
pub fn preference_prompt(example_id: &str, reference: &str, responses: &[&str]) -> String {
    let listed: Vec<String> = responses
        .iter()
        .enumerate()
        .map(|(i, r)| format!("{}. {}", i + 1, r.trim()))
        .collect();
    format!(
        r#"You are a meticulous evaluator. You are given a REFERENCE (ground-truth description)
and several MODEL RESPONSES describing the same event. Compare them carefully and decide
which numbered response best matches the REFERENCE at the level of atomic actions
(motion, direction, gripper state, object behavior, etc.).

## Rules
- Focus on how accurately each response reflects the REFERENCE.
- Ignore harmless extra details.
- Penalize contradictions (e.g., left vs right, open vs close).
- Choose exactly ONE winner (the best match).
- If two are equally good, choose the more precise one.

## Output Format
Return ONLY valid JSON in this exact format:

{{
  "example_id": "<EXAMPLE_ID>",
  "winner_index": <int>,  // index of the best response (1-based)
  "reason": "<short justification>"
}}

Now evaluate this case.

EXAMPLE_ID: {example_id}

REFERENCE:
{reference}

RESPONSES:
{responses}"#,
        reference = reference.trim(),
        responses = listed.join("\n")
    )
}

/// Reads a preference answer: `winner_index` (an integer, or a numeric string) in `1..=k`.
pub fn parse_preference_answer(text: &str, k: usize) -> Result<usize, AnswerError> {
    let v = extract_json(text)?;
    let w = v.get("winner_index").ok_or_else(|| AnswerError::Field {
        field: "winner_index".into(),
        message: "missing".into(),
    })?;
    let i = match w {
        Value::Number(n) => n.as_u64(),
        Value::String(s) => s.trim().parse().ok(),
        _ => None,
    };
    match i {
        Some(i) if (1..=k as u64).contains(&i) => Ok(i as usize),
        _ => Err(AnswerError::Field {
            field: "winner_index".into(),
            message: format!("{w} is not an integer in 1..={k}"),
        }),
    }
}

/// How responses are ordered.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PositionMode {
    /// One query per example, in an order drawn from `seed` and the example's key.
    Random {
        /// Seed of the shuffles.
        seed: u64,
    },
    /// One query per order (K! per example).
    AllPermutations,
}

/// One example of the study: the reference and one description per method.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PreferenceItem {
    /// Episode id.
    pub episode_id: u64,
    /// Decision index.
    pub decision_index: u32,
    /// The teacher's description.
    pub reference: String,
    /// `(method, description)`, sorted by method.
    pub candidates: Vec<(String, String)>,
}

/// The examples where every method in `predictions` has a non-empty description and a reference
/// exists, in key order; also returns how many keys were dropped.
pub fn preference_items(
    references: &HashMap<(u64, u32), String>,
    predictions: &[PredictionRow],
) -> (Vec<PreferenceItem>, usize) {
    let methods: BTreeSet<&str> = predictions.iter().map(|p| p.method.as_str()).collect();
    let mut by_key: BTreeMap<(u64, u32), BTreeMap<&str, &str>> = BTreeMap::new();
    for p in predictions {
        let e = by_key.entry((p.episode_id, p.decision_index)).or_default();
        if let Some(d) = p.description.as_deref().filter(|d| !d.trim().is_empty()) {
            e.insert(p.method.as_str(), d);
        }
    }
    let mut dropped = 0;
    let mut items = Vec::new();
    for (key, cands) in by_key {
        match references.get(&key) {
            Some(r) if cands.len() == methods.len() => items.push(PreferenceItem {
                episode_id: key.0,
                decision_index: key.1,
                reference: r.clone(),
                candidates: cands
                    .into_iter()
                    .map(|(m, d)| (m.to_string(), d.to_string()))
                    .collect(),
            }),
            _ => dropped += 1,
        }
    }
    (items, dropped)
}

/// One query and the judge's pick.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PreferenceRecord {
    /// Episode id.
    pub episode_id: u64,
    /// Decision index.
    pub decision_index: u32,
    /// The `EXAMPLE_ID` of the prompt.
    pub example_id: String,
    /// Methods in the order shown (position 1 first).
    pub order: Vec<String>,
    /// The picked position (1-based), when the answer was readable.
    pub winner_position: Option<usize>,
    /// The picked method.
    pub winner: Option<String>,
    /// Why the answer was unreadable.
    pub error: Option<String>,
    /// Served from the cache.
    pub cached: bool,
}

/// Win and position statistics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PreferenceReport {
    /// Queries sent.
    pub queries: usize,
    /// Readable answers.
    pub parsed: usize,
    /// Unreadable answers (excluded from the rates).
    pub unparseable: usize,
    /// Wins per method.
    pub wins: BTreeMap<String, usize>,
    /// Wins / readable answers per method.
    pub win_rate: BTreeMap<String, f64>,
    /// Picks per position (index 0 = position 1).
    pub position_picks: Vec<usize>,
    /// Picks / readable answers per position.
    pub position_rate: Vec<f64>,
    /// The pick rate of every position for an unbiased judge (1/K).
    pub unbiased_position_rate: f64,
    /// How orders were chosen.
    pub mode: PositionMode,
}

fn permutations(k: usize) -> Vec<Vec<usize>> {
    if k == 0 {
        return vec![Vec::new()];
    }
    let mut out = Vec::new();
    for p in permutations(k - 1) {
        for i in 0..=p.len() {
            let mut q = p.clone();
            q.insert(i, k - 1);
            out.push(q);
        }
    }
    out.sort();
    out
}

struct Query<'a> {
    item: &'a PreferenceItem,
    order: Vec<usize>,
    example_id: String,
}

/// Runs the study. All items must have the same number K >= 2 of candidates.
pub fn run_preference(
    client: &ChatClient,
    items: &[PreferenceItem],
    mode: PositionMode,
    settings: &JudgeSettings,
    on_progress: impl Fn(usize, usize) + Sync,
) -> Result<(Vec<PreferenceRecord>, PreferenceReport), JudgeError> {
    let k = items.first().map(|i| i.candidates.len()).unwrap_or(0);
    if k < 2 {
        return Err(JudgeError::Config(
            "the preference study needs at least 2 methods with descriptions for the same examples"
                .into(),
        ));
    }
    if items.iter().any(|i| i.candidates.len() != k) {
        return Err(JudgeError::Config(
            "every example needs the same number of candidates".into(),
        ));
    }
    if mode == PositionMode::AllPermutations && k > MAX_PERMUTED {
        return Err(JudgeError::Config(format!(
            "{k} candidates make {k}! orders per example: use random positions (at most {MAX_PERMUTED} for all)"
        )));
    }
    let mut queries = Vec::new();
    for it in items {
        let key = format!("{}-{}", it.episode_id, it.decision_index);
        match mode {
            PositionMode::Random { seed } => {
                let mut order: Vec<usize> = (0..k).collect();
                let s = seed
                    ^ it.episode_id.wrapping_mul(0x9E37_79B9_7F4A_7C15)
                    ^ (it.decision_index as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
                order.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(s));
                queries.push(Query {
                    item: it,
                    order,
                    example_id: key,
                });
            }
            PositionMode::AllPermutations => {
                for (j, order) in permutations(k).into_iter().enumerate() {
                    queries.push(Query {
                        item: it,
                        order,
                        example_id: format!("{key}-p{j}"),
                    });
                }
            }
        }
    }
    let total = queries.len();
    let abort = AtomicBool::new(false);
    let results = parallel_map(
        &queries,
        settings.concurrency,
        |q| -> Result<PreferenceRecord, Option<ClientError>> {
            if abort.load(Ordering::Relaxed) {
                return Err(None);
            }
            let shown: Vec<&str> = q
                .order
                .iter()
                .map(|&i| q.item.candidates[i].1.as_str())
                .collect();
            let body = client.user_request(
                &preference_prompt(&q.example_id, &q.item.reference, &shown),
                settings.temperature,
                settings.max_tokens,
            );
            let c = client.complete_text(&body).map_err(|e| {
                abort.store(true, Ordering::Relaxed);
                Some(e)
            })?;
            let order: Vec<String> = q
                .order
                .iter()
                .map(|&i| q.item.candidates[i].0.clone())
                .collect();
            let (winner_position, winner, error) = match parse_preference_answer(&c.content, k) {
                Ok(p) => (Some(p), Some(order[p - 1].clone()), None),
                Err(e) => (
                    None,
                    None,
                    Some(format!(
                        "{e}: '{}'",
                        c.content.chars().take(300).collect::<String>()
                    )),
                ),
            };
            Ok(PreferenceRecord {
                episode_id: q.item.episode_id,
                decision_index: q.item.decision_index,
                example_id: q.example_id.clone(),
                order,
                winner_position,
                winner,
                error,
                cached: c.cached,
            })
        },
        |d| on_progress(d, total),
    );
    let mut records = Vec::with_capacity(total);
    for r in results {
        match r {
            Ok(rec) => records.push(rec),
            Err(Some(e)) => return Err(JudgeError::Server(e)),
            Err(None) => {}
        }
    }
    let methods: Vec<String> = items[0].candidates.iter().map(|c| c.0.clone()).collect();
    let report = summarize_preference(&records, &methods, mode);
    Ok((records, report))
}

/// Win rates per method and pick rates per position of `records` (K = `methods.len()`).
pub fn summarize_preference(
    records: &[PreferenceRecord],
    methods: &[String],
    mode: PositionMode,
) -> PreferenceReport {
    let k = methods.len();
    let mut wins: BTreeMap<String, usize> = methods.iter().map(|m| (m.clone(), 0)).collect();
    let mut position_picks = vec![0usize; k];
    let mut parsed = 0;
    for r in records {
        if let (Some(p), Some(w)) = (r.winner_position, &r.winner) {
            parsed += 1;
            *wins.entry(w.clone()).or_default() += 1;
            if p >= 1 && p <= k {
                position_picks[p - 1] += 1;
            }
        }
    }
    let rate = |n: usize| {
        if parsed == 0 {
            0.0
        } else {
            n as f64 / parsed as f64
        }
    };
    PreferenceReport {
        queries: records.len(),
        parsed,
        unparseable: records.len() - parsed,
        win_rate: wins.iter().map(|(m, &n)| (m.clone(), rate(n))).collect(),
        wins,
        position_rate: position_picks.iter().map(|&n| rate(n)).collect(),
        position_picks,
        unbiased_position_rate: 1.0 / k.max(1) as f64,
        mode,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_prompt_is_the_appendix_prompt() {
        let p = preference_prompt("7-3", "The arm moves left.", &["Left.", "Right."]);
        assert!(p.starts_with("You are a meticulous evaluator. You are given a REFERENCE (ground-truth description)\nand several MODEL RESPONSES"));
        assert!(p.contains("{\n  \"example_id\": \"<EXAMPLE_ID>\",\n  \"winner_index\": <int>,  // index of the best response (1-based)"));
        assert!(p.ends_with(
            "EXAMPLE_ID: 7-3\n\nREFERENCE:\nThe arm moves left.\n\nRESPONSES:\n1. Left.\n2. Right."
        ));
    }

    #[test]
    fn preference_answers_are_parsed() {
        assert_eq!(
            parse_preference_answer(
                r#"{"example_id": "1", "winner_index": 2, "reason": "x"}"#,
                3
            )
            .unwrap(),
            2
        );
        assert_eq!(
            parse_preference_answer(
                "```json\n{\n \"winner_index\": \"3\", // best\n \"reason\": \"r\",\n}\n```",
                3
            )
            .unwrap(),
            3
        );
        let err = |t: &str| parse_preference_answer(t, 3).unwrap_err().to_string();
        assert_eq!(
            err(r#"{"winner_index": 4}"#),
            "field `winner_index`: 4 is not an integer in 1..=3"
        );
        assert_eq!(
            err(r#"{"winner_index": 0}"#),
            "field `winner_index`: 0 is not an integer in 1..=3"
        );
        assert_eq!(err(r#"{"winner": 1}"#), "field `winner_index`: missing");
        assert_eq!(err("Response 2 is best."), "no JSON object in the answer");
    }

    #[test]
    fn permutations_are_complete() {
        let p = permutations(3);
        assert_eq!(p.len(), 6);
        let set: BTreeSet<Vec<usize>> = p.into_iter().collect();
        assert_eq!(set.len(), 6);
        assert_eq!(permutations(4).len(), 24);
    }

    #[test]
    fn items_need_every_method_and_summaries_count_positions() {
        let refs: HashMap<(u64, u32), String> =
            [((1, 0), "r".to_string()), ((2, 0), "r".to_string())].into();
        let row = |e: u64, m: &str, d: Option<&str>| PredictionRow {
            episode_id: e,
            decision_index: 0,
            method: m.into(),
            positive: None,
            p_positive: None,
            description: d.map(String::from),
        };
        let preds = vec![
            row(1, "zs", Some("a")),
            row(1, "fs", Some("b")),
            row(2, "zs", Some("c")),
            row(2, "fs", None),
            row(3, "zs", Some("d")),
            row(3, "fs", Some("e")),
        ];
        let (items, dropped) = preference_items(&refs, &preds);
        assert_eq!((items.len(), dropped), (1, 2));
        assert_eq!(
            items[0].candidates,
            vec![("fs".into(), "b".into()), ("zs".into(), "a".into())]
        );
        let rec = |order: [&str; 2], p: Option<usize>| PreferenceRecord {
            episode_id: 0,
            decision_index: 0,
            example_id: String::new(),
            order: order.iter().map(|s| s.to_string()).collect(),
            winner_position: p,
            winner: p.map(|p| order[p - 1].to_string()),
            error: None,
            cached: false,
        };
        let methods = vec!["fs".to_string(), "zs".to_string()];
        let r = summarize_preference(
            &[
                rec(["fs", "zs"], Some(1)),
                rec(["zs", "fs"], Some(1)),
                rec(["zs", "fs"], Some(2)),
                rec(["fs", "zs"], None),
            ],
            &methods,
            PositionMode::AllPermutations,
        );
        assert_eq!((r.queries, r.parsed, r.unparseable), (4, 3, 1));
        assert_eq!(r.wins["fs"], 2);
        assert_eq!(r.position_picks, vec![2, 1]);
        assert!((r.win_rate["zs"] - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(r.unbiased_position_rate, 0.5);
    }
}
