//! `dillo bench steer`: the latency of one steering decision with the student judge.
use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;
use dillo_model::{Normalizer, Student, StudentConfig};
use dillo_sim::Task;
use dillo_steer::bench::{
    bench_student, marginal_costs, marginal_table, markdown_table, BenchCase, StudentBenchConfig,
};

use super::saved_or_fresh;

#[derive(Args)]
pub(super) struct SteerBenchArgs {
    /// Student checkpoint; without it, an untrained student on the default Gemma-3 270M backbone
    /// (D_z 256, k 5, action_dim 4, identity normaliser).
    #[arg(long)]
    student: Option<PathBuf>,
    /// Candidates per decision; several (`--n 5,20`) also print the marginal cost of one more
    /// candidate between consecutive values.
    #[arg(long, value_delimiter = ',', default_values_t = [StudentBenchConfig::default().n])]
    n: Vec<usize>,
    /// Timed decisions per case.
    #[arg(long, default_value_t = StudentBenchConfig::default().iters)]
    iters: usize,
    /// Untimed decisions before them.
    #[arg(long, default_value_t = StudentBenchConfig::default().warmup)]
    warmup: usize,
    /// Seed of the random inputs.
    #[arg(long, default_value_t = StudentBenchConfig::default().seed)]
    seed: u64,
    /// Task whose prompt is used.
    #[arg(long, default_value_t = StudentBenchConfig::default().task)]
    task: Task,
    /// CPU threads (default $DILLO_THREADS, else 2).
    #[arg(long)]
    threads: Option<usize>,
    /// Longest description generated (tokens; also capped by the student's max_description_tokens).
    #[arg(long, default_value_t = 64)]
    max_tokens: usize,
    /// Cases: verdicts, verdicts-chosen, verdicts-all (comma-separated).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "verdicts,verdicts-chosen,verdicts-all"
    )]
    cases: Vec<String>,
    /// Prompt cache settings: on, off or both.
    #[arg(long, default_value = "both")]
    prompt_cache: String,
    /// Round the backbone's inputs to int8 in the int8 kernels (faster verdicts for several
    /// candidates; probabilities change by the rounding: `Backbone::set_int8_inputs`).
    #[arg(long)]
    int8_inputs: bool,
    /// Fold the student's LoRA adapters into 8-bit copies of its weights first
    /// (`Student::merge_adapters`: two matmuls less per projection; weights move by their rounding).
    #[arg(long)]
    merge_adapters: bool,
    /// Write the settings and rows as JSON here.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub(super) fn run_steer_bench(a: SteerBenchArgs) -> Result<()> {
    let threads = a
        .threads
        .unwrap_or_else(|| dillo_lm::load::threads_from_env(2));
    dillo_lm::set_threads(threads);
    dillo_policy::set_threads(Some(threads));
    let cases = a
        .cases
        .iter()
        .map(|c| match c.as_str() {
            "verdicts" => Ok(BenchCase::Verdicts),
            "verdicts-chosen" => Ok(BenchCase::VerdictsChosen),
            "verdicts-all" => Ok(BenchCase::VerdictsAll),
            other => bail!("unknown case '{other}' (verdicts, verdicts-chosen, verdicts-all)"),
        })
        .collect::<Result<Vec<_>>>()?;
    let prompt_cache = match a.prompt_cache.as_str() {
        "on" => vec![true],
        "off" => vec![false],
        "both" => vec![true, false],
        s => bail!("--prompt-cache must be on, off or both, not '{s}'"),
    };
    let (mut student, which) = saved_or_fresh(a.student.as_deref(), |bb| {
        {
            // A restricted vocabulary like a trained student's: the tokens of a few MetaWorld-style
            // descriptions.
            let vocab =
                Student::description_vocab(&bb, SAMPLE_DESCRIPTIONS.iter().map(|s| s.to_string()));
            let n_vocab = vocab.len();
            let s = Student::new(
                bb,
                StudentConfig::default(),
                Normalizer::identity(256, 5 * 4),
                vocab,
            )?;
            Ok((
                s,
                format!(
                    "UNTRAINED student (default config, D_z 256, k 5 x action_dim 4, identity normaliser, {n_vocab}+ token vocabulary from sample phrases)"
                ),
            ))
        }
    })?;
    if a.n.is_empty() || a.n.contains(&0) {
        anyhow::bail!("--n needs candidate counts of at least 1 (got {:?})", a.n);
    }
    let fast = dillo_model::FastInference {
        int8_inputs: a.int8_inputs,
        merge_adapters: a.merge_adapters,
    };
    student.use_fast_inference(fast)?;
    let mut cfg = StudentBenchConfig {
        n: a.n[0],
        iters: a.iters,
        warmup: a.warmup,
        seed: a.seed,
        task: a.task,
        cases,
        prompt_cache,
        ..StudentBenchConfig::default()
    };
    cfg.options.generation.max_new_tokens = a.max_tokens;
    let bb = student.backbone();
    let max_desc = a
        .max_tokens
        .min(student.config().max_description_tokens + 1);
    let cpus = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(0);
    let settings = serde_json::json!({
        "judge": which,
        "backbone": bb.info().name,
        "backbone_source": bb.info().source,
        "dtype": format!("{:?}", bb.dtype()),
        "verdict": student.config().verdict,
        "placement": student.config().placement,
        "threads": threads,
        "cpus": cpus,
        "n": &a.n,
        "iters": a.iters,
        "warmup": a.warmup,
        "seed": a.seed,
        "task": a.task.name(),
        "description_max_tokens": max_desc,
        "int8_inputs": a.int8_inputs,
        "merge_adapters": a.merge_adapters,
    });
    println!(
        "dillo bench steer: {which}\nbackbone {} ({}), dtype {:?}, {} inputs to the int8 kernels{}, verdict {:?}, placement {:?}; {threads} threads on {cpus} CPUs; N = {:?}, {} iters after {} warm-up, description max {max_desc} tokens, task {}",
        bb.info().name,
        bb.info().source,
        bb.dtype(),
        if bb.int8_inputs() { "int8" } else { "f32" },
        if a.merge_adapters { ", adapters merged into 8-bit weights" } else { "" },
        student.config().verdict,
        student.config().placement,
        a.n,
        a.iters,
        a.warmup,
        a.task.name()
    );
    let mut rows = Vec::new();
    for &n in &a.n {
        cfg.n = n;
        rows.extend(bench_student(&student, &cfg, |r| {
            eprintln!(
                "  N = {n}, {} (prompt cache {}): p50 {:.1} ms",
                r.case.label(),
                if r.prompt_cache { "on" } else { "off" },
                r.p50_ms
            )
        })?);
    }
    print!("{}", markdown_table(&rows));
    let marginal = marginal_costs(&rows);
    print!("{}", marginal_table(&marginal));
    if let Some(out) = &a.out {
        crate::write_json_atomically(
            out,
            &serde_json::json!({"settings": settings, "rows": rows, "marginal": marginal}),
        )?;
    }
    Ok(())
}

/// Phrases whose tokens make the untrained student's restricted vocabulary.
const SAMPLE_DESCRIPTIONS: [&str; 6] = [
    "The gripper moves toward the drawer handle and slows down above it.",
    "The arm pulls the handle back, and the drawer slides open a few centimetres.",
    "The end effector drifts to the left, away from the handle; the drawer does not move.",
    "The robot pushes the ball forward toward the goal but it rolls off to the right.",
    "The arm sweeps the puck across the table into the hole.",
    "The gripper stays in place and nothing changes.",
];
