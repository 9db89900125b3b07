//! `dillo eval judge`: LLM-judge fact recall and the AI preference study.
use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use dillo_data::annotations::load_annotations;
use dillo_data::{read_predictions, AnnotationStatus, Dataset, PredictionRow};
use dillo_eval::judge::{judge_facts, judge_items, summarize_facts, JudgeSettings};
use dillo_eval::preference::{preference_items, run_preference, PositionMode};
use dillo_openai::{ChatClient, ClientConfig};
use serde_json::json;

use super::{to_values, write_jsonl};
use crate::write_atomic;

#[derive(Clone, Copy, ValueEnum)]
enum Positions {
    /// One query per example in a seeded random order (recorded).
    Random,
    /// Every order of the candidates (K! queries per example).
    All,
}

/// `dillo eval judge`: LLM-judge fact recall of prediction tables against the teacher's
/// descriptions, and optionally the AI preference study.
#[derive(Args)]
pub struct JudgeArgs {
    /// The judge's OpenAI-compatible base URL, e.g. http://127.0.0.1:8089/v1 (`/v1` is added to a
    /// bare host:port).
    #[arg(long)]
    server: String,
    /// Model name sent to the server.
    #[arg(long)]
    model: String,
    /// Dataset folder (the references: the annotation set's descriptions).
    #[arg(long)]
    data: PathBuf,
    /// Annotation set of the references.
    #[arg(long, default_value = "geometric")]
    annotations: String,
    /// Predictions tables (Parquet, shared schema); rows without a description score 0.
    #[arg(long, num_args = 1.., required = true)]
    predictions: Vec<PathBuf>,
    /// Also run the preference study over the examples every method described.
    #[arg(long)]
    preference: bool,
    /// Preference study: candidate orders.
    #[arg(long, value_enum, default_value_t = Positions::Random)]
    positions: Positions,
    /// Seed of the random orders.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// At most this many predictions per method, the first in table order (0 = all).
    #[arg(long, default_value_t = 0)]
    limit: usize,
    /// Report (JSON); per-example records go next to it (FILE.facts.jsonl, FILE.preference.jsonl).
    #[arg(long)]
    out: PathBuf,
    /// Answer cache (keyed by SHA-256 of model, prompt and settings; makes runs resumable).
    #[arg(long, default_value = ".cache/dillo/judge")]
    cache: PathBuf,
    /// Requests in flight at once.
    #[arg(long, default_value_t = 1)]
    concurrency: usize,
    /// Attempts per request (network errors, 429, 5xx).
    #[arg(long, default_value_t = 3)]
    attempts: u32,
    /// Per-request timeout in seconds.
    #[arg(long, default_value_t = 300)]
    timeout: u64,
    /// Answer length limit (tokens).
    #[arg(long, default_value_t = 400)]
    max_tokens: u32,
    /// Environment variable with the API key (unset: no Authorization header).
    #[arg(long, default_value = "OPENAI_API_KEY")]
    api_key_env: String,
}

fn base_url(s: &str) -> String {
    let t = s.trim_end_matches('/');
    let after_scheme = t.split_once("://").map(|x| x.1).unwrap_or(t);
    if after_scheme.contains('/') {
        t.to_string()
    } else {
        format!("{t}/v1")
    }
}

/// Run `dillo eval judge`.
pub fn run_judge(a: JudgeArgs) -> Result<()> {
    let ds = Dataset::open(&a.data)?;
    let refs: HashMap<(u64, u32), String> = load_annotations(&ds, &a.annotations)?
        .into_iter()
        .filter(|(_, v)| v.status == AnnotationStatus::Ok)
        .map(|(k, v)| (k, v.description))
        .collect();
    let mut preds: Vec<PredictionRow> = Vec::new();
    for p in &a.predictions {
        let mut rows = read_predictions(p).with_context(|| format!("reading {}", p.display()))?;
        if a.limit > 0 {
            let mut per: HashMap<String, usize> = HashMap::new();
            rows.retain(|r| {
                let c = per.entry(r.method.clone()).or_default();
                *c += 1;
                *c <= a.limit
            });
        }
        preds.extend(rows);
    }
    let client = ChatClient::new(ClientConfig {
        base_url: base_url(&a.server),
        model: a.model.clone(),
        api_key_env: a.api_key_env.clone(),
        timeout: Duration::from_secs(a.timeout),
        attempts: a.attempts,
        backoff: Duration::from_secs(2),
        cache_dir: Some(a.cache.clone()),
    })?;
    let settings = JudgeSettings {
        max_tokens: a.max_tokens,
        concurrency: a.concurrency.max(1),
        ..Default::default()
    };
    let (items, no_reference) = judge_items(&refs, &preds);
    if items.is_empty() {
        bail!(
            "no prediction has a reference in {} (annotations '{}'): wrong dataset?",
            a.data.display(),
            a.annotations
        );
    }
    let b = crate::progress_bar(items.len(), "fact recall");
    let records = judge_facts(&client, &items, &settings, |d| b.set_position(d as u64))
        .with_context(|| format!("judging with {} at {}", a.model, base_url(&a.server)))?;
    b.finish();
    let facts_path = a.out.with_extension("facts.jsonl");
    write_jsonl(&facts_path, &to_values(&records)?)?;
    let summaries = summarize_facts(&records);
    for s in &summaries {
        println!(
            "{:>6}: fact recall {} over {} items ({} scored, {} unparseable, {} without a description)",
            s.method,
            s.mean_recall
                .map(|x| format!("{x:.3}"))
                .unwrap_or_else(|| "n/a".into()),
            s.items,
            s.scored,
            s.unparseable,
            s.no_candidate
        );
    }
    let mut report = json!({
        "server": base_url(&a.server), "model": a.model, "data": a.data, "annotations": a.annotations,
        "predictions": a.predictions, "predictions_without_reference": no_reference,
        "fact_recall": summaries, "facts_records": facts_path,
    });
    if a.preference {
        let (pitems, dropped) = preference_items(&refs, &preds);
        let mode = match a.positions {
            Positions::Random => PositionMode::Random { seed: a.seed },
            Positions::All => PositionMode::AllPermutations,
        };
        let b = crate::progress_bar(0, "preference");
        let (precs, prep) = run_preference(&client, &pitems, mode, &settings, |d, t| {
            b.set_length(t as u64);
            b.set_position(d as u64)
        })?;
        b.finish();
        let pref_path = a.out.with_extension("preference.jsonl");
        write_jsonl(&pref_path, &to_values(&precs)?)?;
        println!(
            "preference: {} queries over {} examples ({} unparseable); win rate {}; pick rate per position {:?} (unbiased {:.3})",
            prep.queries,
            pitems.len(),
            prep.unparseable,
            prep.win_rate
                .iter()
                .map(|(m, r)| format!("{m} {r:.3}"))
                .collect::<Vec<_>>()
                .join(", "),
            prep.position_rate
                .iter()
                .map(|r| (r * 1000.0).round() / 1000.0)
                .collect::<Vec<_>>(),
            prep.unbiased_position_rate
        );
        report["preference"] = json!({
            "examples": pitems.len(), "examples_dropped": dropped, "report": prep,
            "records": pref_path,
        });
    }
    let (sent, hits) = client.counters();
    report["requests"] = json!({"sent": sent, "cache_hits": hits});
    write_atomic(&a.out, serde_json::to_string_pretty(&report)?.as_bytes())?;
    println!(
        "report -> {} ({sent} requests, {hits} from the cache)",
        a.out.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::base_url;

    #[test]
    fn bare_servers_get_v1() {
        assert_eq!(
            base_url("http://127.0.0.1:8089"),
            "http://127.0.0.1:8089/v1"
        );
        assert_eq!(
            base_url("http://127.0.0.1:8089/"),
            "http://127.0.0.1:8089/v1"
        );
        assert_eq!(base_url("http://h/v1/"), "http://h/v1");
        assert_eq!(
            base_url("https://api.x/openai/v1"),
            "https://api.x/openai/v1"
        );
    }
}
