//! `dillo bench peer`: dillo's LoRA step, batch-1 decoding and prefill against the PyTorch +
//! transformers + PEFT stack (`scripts/peer/bench_torch.py`) on the same configuration, alternating in
//! one run (`dillo_lm::peer`). Writes a markdown table and a JSON report.
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Args;
use dillo_lm::peer::{run_peer_bench, PeerConfig};
use dillo_lm::LoraConfig;

#[derive(Args)]
pub(super) struct PeerBenchArgs {
    /// The peer's Python (default: <cache>/peer-venv/bin/python, made by `scripts/setup.sh peer`).
    #[arg(long)]
    python: Option<PathBuf>,
    /// The peer script (default: scripts/peer/bench_torch.py of this checkout).
    #[arg(long)]
    script: Option<PathBuf>,
    /// The GGUF both stacks load (default: the cached Gemma-3 270M).
    #[arg(long)]
    model: Option<PathBuf>,
    /// CPU threads of each stack.
    #[arg(long, default_value_t = PeerConfig::default().threads)]
    threads: usize,
    /// Alternating rounds (dillo, then one peer process).
    #[arg(long, default_value_t = PeerConfig::default().rounds)]
    rounds: usize,
    /// Timed training steps per round and stack.
    #[arg(long, default_value_t = PeerConfig::default().steps)]
    steps: usize,
    /// Untimed training steps at the start of each peer process.
    #[arg(long, default_value_t = PeerConfig::default().peer_warmup)]
    peer_warmup: usize,
    /// Training batch.
    #[arg(long, default_value_t = PeerConfig::default().batch)]
    batch: usize,
    /// Training sequence length.
    #[arg(long, default_value_t = PeerConfig::default().seq)]
    seq: usize,
    /// LoRA rank (alpha = 2 r, dropout 0).
    #[arg(long, default_value_t = PeerConfig::default().lora.r)]
    r: usize,
    /// LoRA target projections (PEFT names, comma-separated).
    #[arg(long, value_delimiter = ',', default_values_t = PeerConfig::default().lora.target_modules)]
    targets: Vec<String>,
    /// Prompt tokens of the prefill and decode measurements.
    #[arg(long, default_value_t = PeerConfig::default().prompt_tokens)]
    prompt_tokens: usize,
    /// Timed decode tokens at batch 1.
    #[arg(long, default_value_t = PeerConfig::default().decode_tokens)]
    decode_tokens: usize,
    /// Longest one peer process may run, seconds.
    #[arg(long, default_value_t = PeerConfig::default().timeout.as_secs())]
    peer_timeout_s: u64,
    /// What else ran on the machine, for the report (e.g. "a training job on the other core").
    #[arg(long, default_value = "")]
    note: String,
    /// Write the report here as FOLDER/peer.md and FOLDER/peer.json.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub(super) fn run_peer_bench_cmd(a: PeerBenchArgs) -> Result<()> {
    dillo_lm::set_threads(a.threads.max(1));
    let d = PeerConfig::default();
    let cfg = PeerConfig {
        python: a.python.unwrap_or(d.python),
        script: a.script.unwrap_or(d.script),
        gguf: a.model.unwrap_or(d.gguf),
        threads: a.threads,
        rounds: a.rounds,
        steps: a.steps,
        peer_warmup: a.peer_warmup,
        batch: a.batch,
        seq: a.seq,
        lora: LoraConfig {
            r: a.r,
            alpha: 2.0 * a.r as f64,
            dropout: 0.0,
            target_modules: a.targets,
            seed: 0,
        },
        prompt_tokens: a.prompt_tokens,
        decode_tokens: a.decode_tokens,
        timeout: Duration::from_secs(a.peer_timeout_s.max(1)),
    };
    cfg.validate()?;
    let bb = dillo_lm::load_backbone(&cfg.gguf, &dillo_lm::LoadOptions::default())
        .with_context(|| format!("loading {}", cfg.gguf.display()))?;
    let mut machine = format!(
        "{} ({} logical CPUs, {:.0} GiB RAM)",
        crate::cmd_lm::cpu_name(),
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(0),
        mem_total_gib()
    );
    if !a.note.is_empty() {
        machine.push_str("; ");
        machine.push_str(&a.note);
    }
    eprintln!(
        "dillo bench peer: {} rounds x {} steps per stack, {} thread(s); machine: {machine}",
        cfg.rounds, cfg.steps, cfg.threads
    );
    let report = run_peer_bench(&bb, &cfg, &machine, |l| eprintln!("  {l}"))?;
    let md = report.to_markdown();
    println!("{md}");
    if let Some(dir) = a.out {
        crate::write_atomic(&dir.join("peer.md"), md.as_bytes())?;
        crate::write_json_atomically(&dir.join("peer.json"), &serde_json::to_value(&report)?)?;
        eprintln!("wrote {0}/peer.md and {0}/peer.json", dir.display());
    }
    Ok(())
}

fn mem_total_gib() -> f64 {
    std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("MemTotal:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|k| k.parse::<f64>().ok())
        })
        .map(|kb| kb / (1u64 << 20) as f64)
        .unwrap_or(0.0)
}
