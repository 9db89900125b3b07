//! Decision-step latency of the student judge (`dillo bench steer`): the real
//! [`Student::evaluate`] / [`Student::describe_candidates`] calls on seeded random latents and chunks,
//! for verdicts only, verdicts + the executed candidate's description, and verdicts + every
//! candidate's description, each with the task prompt's KV cache on and off. Figures are reported,
//! never asserted.
use std::time::Instant;

use dillo_model::student::{DescribeWhich, EvalOptions};
use dillo_model::Student;
use dillo_sim::Task;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::SteerError;

/// What one decision does in a measured case.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BenchCase {
    /// N verdicts in one batched call.
    Verdicts,
    /// N verdicts, then the description of the executed candidate (first positive, else the first).
    VerdictsChosen,
    /// N verdicts and N descriptions in one call.
    VerdictsAll,
}

impl BenchCase {
    /// All cases, in table order.
    pub const ALL: [BenchCase; 3] = [
        BenchCase::Verdicts,
        BenchCase::VerdictsChosen,
        BenchCase::VerdictsAll,
    ];

    /// A table label.
    pub fn label(self) -> &'static str {
        match self {
            BenchCase::Verdicts => "verdicts only",
            BenchCase::VerdictsChosen => "verdicts + chosen description",
            BenchCase::VerdictsAll => "verdicts + all descriptions",
        }
    }
}

/// Bench settings.
#[derive(Debug, Clone)]
pub struct StudentBenchConfig {
    /// Candidates per decision. Default 5.
    pub n: usize,
    /// Timed decisions per case. Default 30.
    pub iters: usize,
    /// Untimed decisions before them. Default 3.
    pub warmup: usize,
    /// Seed of the random inputs (every case sees the same inputs). Default 0.
    pub seed: u64,
    /// The task whose prompt is used. Default drawer-open.
    pub task: Task,
    /// Inference options (threshold, decoding); `describe` and `prompt_cache` are set per case.
    pub options: EvalOptions,
    /// Cases to run. Default all three.
    pub cases: Vec<BenchCase>,
    /// Prompt-cache settings to run. Default `[true, false]`.
    pub prompt_cache: Vec<bool>,
}

impl Default for StudentBenchConfig {
    fn default() -> Self {
        Self {
            n: 5,
            iters: 30,
            warmup: 3,
            seed: 0,
            task: Task::DrawerOpen,
            options: EvalOptions::default(),
            cases: BenchCase::ALL.to_vec(),
            prompt_cache: vec![true, false],
        }
    }
}

/// One measured case.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchRow {
    /// Candidates per decision.
    pub n: usize,
    pub case: BenchCase,
    pub prompt_cache: bool,
    pub iters: usize,
    pub p50_ms: f64,
    pub p95_ms: f64,
    pub mean_ms: f64,
    pub min_ms: f64,
    /// Descriptions per decision (0, 1 or N).
    pub descriptions_per_decision: usize,
    /// Mean length of the descriptions in tokens (re-encoded text; None without descriptions).
    pub description_tokens_mean: Option<f64>,
    /// Fraction of candidates judged Positive.
    pub positive_rate: f64,
}

/// Inputs whose normalised values are uniform with unit variance (a random but plausible scale for any
/// student's normaliser).
fn inputs(student: &Student, n: usize, rng: &mut ChaCha8Rng) -> (Vec<f32>, Vec<Vec<f32>>) {
    let norm = student.normalizer();
    let r = 3f32.sqrt();
    let mut draw = |mean: &[f32], std: &[f32]| -> Vec<f32> {
        mean.iter()
            .zip(std)
            .map(|(m, s)| m + s * rng.gen_range(-r..r))
            .collect()
    };
    let z = draw(&norm.latent_mean, &norm.latent_std);
    let chunks = (0..n)
        .map(|_| draw(&norm.chunk_mean, &norm.chunk_std))
        .collect();
    (z, chunks)
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// Measures every case x prompt-cache setting of `cfg`; `progress` sees each row as it is done.
pub fn bench_student(
    student: &Student,
    cfg: &StudentBenchConfig,
    mut progress: impl FnMut(&BenchRow),
) -> Result<Vec<BenchRow>, SteerError> {
    if cfg.n == 0 || cfg.iters == 0 {
        return Err(SteerError::Config("n and iters must be at least 1".into()));
    }
    let judge = |e: dillo_model::ModelError| SteerError::Judge(e.to_string());
    let task = cfg.task.name();
    let tok = student.backbone().tokenizer();
    let mut rows = Vec::new();
    for &cache in &cfg.prompt_cache {
        for &case in &cfg.cases {
            let mut opts = cfg.options.clone();
            opts.prompt_cache = cache;
            opts.describe = match case {
                BenchCase::VerdictsAll => DescribeWhich::All,
                _ => DescribeWhich::None,
            };
            let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
            let (mut times, mut tokens, mut texts, mut positive) = (Vec::new(), 0usize, 0usize, 0);
            for it in 0..cfg.warmup + cfg.iters {
                let (z, chunks) = inputs(student, cfg.n, &mut rng);
                let t = Instant::now();
                let preds = student.evaluate(task, &z, &chunks, &opts).map_err(judge)?;
                let described: Vec<String> = match case {
                    BenchCase::Verdicts => Vec::new(),
                    BenchCase::VerdictsAll => {
                        preds.iter().filter_map(|p| p.description.clone()).collect()
                    }
                    BenchCase::VerdictsChosen => {
                        let chosen = preds.iter().position(|p| p.positive).unwrap_or(0);
                        student
                            .describe_candidates(
                                task,
                                &z,
                                std::slice::from_ref(&chunks[chosen]),
                                &[preds[chosen].positive],
                                &opts,
                            )
                            .map_err(judge)?
                    }
                };
                let ms = t.elapsed().as_secs_f64() * 1e3;
                if it >= cfg.warmup {
                    times.push(ms);
                    positive += preds.iter().filter(|p| p.positive).count();
                    texts += described.len();
                    tokens += described
                        .iter()
                        .map(|d| tok.encode(d, false).len())
                        .sum::<usize>();
                }
            }
            let mean = times.iter().sum::<f64>() / times.len() as f64;
            times.sort_by(f64::total_cmp);
            let row = BenchRow {
                n: cfg.n,
                case,
                prompt_cache: cache,
                iters: cfg.iters,
                p50_ms: percentile(&times, 0.5),
                p95_ms: percentile(&times, 0.95),
                mean_ms: mean,
                min_ms: times[0],
                descriptions_per_decision: texts / cfg.iters,
                description_tokens_mean: (texts > 0).then(|| tokens as f64 / texts as f64),
                positive_rate: positive as f64 / (cfg.iters * cfg.n) as f64,
            };
            progress(&row);
            rows.push(row);
        }
    }
    Ok(rows)
}

/// The rows as a markdown table.
pub fn markdown_table(rows: &[BenchRow]) -> String {
    let mut s = String::from(
        "| N | case | prompt cache | p50 ms | p95 ms | mean ms | min ms | descriptions / decision | tokens / description |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        s.push_str(&format!(
            "| {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {} | {} |\n",
            r.n,
            r.case.label(),
            if r.prompt_cache { "on" } else { "off" },
            r.p50_ms,
            r.p95_ms,
            r.mean_ms,
            r.min_ms,
            r.descriptions_per_decision,
            r.description_tokens_mean
                .map(|t| format!("{t:.1}"))
                .unwrap_or_else(|| "-".into())
        ));
    }
    s
}

/// The cost of one more candidate: between each pair of consecutive candidate counts measured for
/// the same case and prompt-cache setting, the p50 difference divided by the candidates added.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MarginalCost {
    pub case: BenchCase,
    pub prompt_cache: bool,
    /// The smaller and the larger N.
    pub from_n: usize,
    pub to_n: usize,
    /// Milliseconds (p50) per added candidate.
    pub ms_per_candidate: f64,
}

/// [`MarginalCost`]s of rows measured at several N (rows of one N, then the next, as
/// `dillo bench steer --n 5,20` gives them).
pub fn marginal_costs(rows: &[BenchRow]) -> Vec<MarginalCost> {
    let mut out = Vec::new();
    for (i, r) in rows.iter().enumerate() {
        // the next larger N of the same case and cache setting
        let next = rows[i + 1..]
            .iter()
            .filter(|q| q.case == r.case && q.prompt_cache == r.prompt_cache && q.n > r.n)
            .min_by_key(|q| q.n);
        if let Some(q) = next {
            out.push(MarginalCost {
                case: r.case,
                prompt_cache: r.prompt_cache,
                from_n: r.n,
                to_n: q.n,
                ms_per_candidate: (q.p50_ms - r.p50_ms) / (q.n - r.n) as f64,
            });
        }
    }
    out
}

/// The marginal costs as a markdown table (empty when there are none).
pub fn marginal_table(costs: &[MarginalCost]) -> String {
    if costs.is_empty() {
        return String::new();
    }
    let mut s = String::from(
        "| case | prompt cache | N | ms per added candidate (p50) |\n|---|---|---|---|\n",
    );
    for c in costs {
        s.push_str(&format!(
            "| {} | {} | {} -> {} | {:.2} |\n",
            c.case.label(),
            if c.prompt_cache { "on" } else { "off" },
            c.from_n,
            c.to_n,
            c.ms_per_candidate
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(n: usize, case: BenchCase, p50: f64) -> BenchRow {
        BenchRow {
            n,
            case,
            prompt_cache: true,
            iters: 1,
            p50_ms: p50,
            p95_ms: p50,
            mean_ms: p50,
            min_ms: p50,
            descriptions_per_decision: 0,
            description_tokens_mean: None,
            positive_rate: 0.0,
        }
    }

    #[test]
    fn the_marginal_cost_pairs_each_case_with_its_next_larger_n() {
        let v = BenchCase::Verdicts;
        let c = BenchCase::VerdictsChosen;
        let rows = [
            row(5, v, 20.0),
            row(5, c, 200.0),
            row(10, v, 30.0),
            row(20, v, 62.0),
            row(20, c, 230.0),
        ];
        let m = marginal_costs(&rows);
        let got: Vec<(BenchCase, usize, usize, f64)> = m
            .iter()
            .map(|x| (x.case, x.from_n, x.to_n, x.ms_per_candidate))
            .collect();
        assert_eq!(
            got,
            vec![(v, 5, 10, 2.0), (c, 5, 20, 2.0), (v, 10, 20, 3.2)]
        );
        assert!(marginal_table(&m).contains("| 5 -> 10 | 2.00 |"));
        assert!(marginal_costs(&rows[..2]).is_empty());
        assert_eq!(marginal_table(&[]), "");
    }
}
