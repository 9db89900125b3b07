//! `dillo lm`: the language-model backbone: perplexity, generation, speed, and an OpenAI-compatible server.
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use dillo_lm::bench::{run_bench, BenchConfig};
use dillo_lm::candle_core::quantized::GgmlDType;
use dillo_lm::generate::generate_from_ids;
use dillo_lm::serve::{serve_blocking, ServeConfig};
use dillo_lm::{
    apply_chat_template, default_model_path, load_backbone, Backbone, ChatMessage,
    GenerationConfig, LoadOptions, LoraConfig,
};

#[derive(Args)]
pub struct LmArgs {
    /// Model: a .gguf file or a Hugging Face checkpoint directory (default: Gemma-3-270M from the cache,
    /// fetched by scripts/setup-models.sh).
    #[arg(long, global = true)]
    model: Option<PathBuf>,
    /// CPU threads for the kernels (default: $DILLO_THREADS, else 2).
    #[arg(long, global = true)]
    threads: Option<usize>,
    /// Weights used by inference passes: f32 (dequantized), or an extra Q8_0 copy for faster decoding.
    #[arg(long, global = true, value_enum, default_value_t = Quant::F32)]
    quant: Quant,
    #[command(subcommand)]
    command: LmCommand,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Quant {
    /// f32 weights only.
    F32,
    /// Q8_0 copies of the projections and the head for inference (training stays f32).
    Q8,
}

#[derive(Subcommand)]
enum LmCommand {
    /// Perplexity of a text file (BOS prepended); prints one line `tokens=N ppl=X`.
    Ppl {
        /// The text file.
        #[arg(long)]
        text_file: PathBuf,
    },
    /// Generate a continuation (or a chat reply with --chat).
    Generate {
        /// The prompt text.
        #[arg(long)]
        prompt: String,
        /// Wrap the prompt as a user turn of the Gemma chat template.
        #[arg(long)]
        chat: bool,
        /// Maximum new tokens.
        #[arg(long, default_value_t = 64)]
        max_tokens: usize,
        /// Sampling temperature (0 = greedy).
        #[arg(long, default_value_t = 0.0)]
        temperature: f64,
        /// Nucleus sampling mass.
        #[arg(long, default_value_t = 1.0)]
        top_p: f64,
        /// Repetition penalty (1 = off).
        #[arg(long, default_value_t = 1.0)]
        repetition_penalty: f64,
        /// Forbid repeating n-grams of this size (0 = off).
        #[arg(long, default_value_t = 0)]
        no_repeat_ngram: usize,
        /// Number of sequences decoded together in one batch.
        #[arg(long, default_value_t = 1)]
        n: usize,
        /// Sampling seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Measure prefill, batched decoding, the N-candidate scoring pass and one LoRA training step.
    Bench {
        /// Timed decode steps per batch size.
        #[arg(long, default_value_t = 16)]
        decode_steps: usize,
        /// Output vocabulary of the training loss (0 = full 262k vocabulary: ~11 GB, ~25 s).
        #[arg(long, default_value_t = 2048)]
        train_vocab: usize,
        /// Training batch size (0 skips the training step).
        #[arg(long, default_value_t = 8)]
        train_batch: usize,
        /// Training sequence length.
        #[arg(long, default_value_t = 96)]
        train_len: usize,
    },
    /// Serve an OpenAI-compatible /v1/chat/completions and /v1/models until Ctrl-C.
    Serve {
        /// Listen address.
        #[arg(long, default_value = "127.0.0.1:8089")]
        addr: std::net::SocketAddr,
        /// Model id reported and accepted (default: the model file name).
        #[arg(long)]
        model_id: Option<String>,
        /// Generations running at once.
        #[arg(long, default_value_t = 1)]
        max_concurrency: usize,
        /// Requests allowed to wait; more get HTTP 429.
        #[arg(long, default_value_t = 8)]
        max_queue: usize,
    },
}

fn load(model: &Option<PathBuf>, quant: Quant) -> Result<Backbone> {
    let path = model.clone().unwrap_or_else(default_model_path);
    let mut bb = load_backbone(&path, &LoadOptions::default())
        .with_context(|| format!("loading the model from {}", path.display()))?;
    if quant == Quant::Q8 {
        bb.quantize_for_inference(GgmlDType::Q8_0)?;
    }
    Ok(bb)
}

/// The CPU model from /proc/cpuinfo, for benchmark headers.
pub(crate) fn cpu_name() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|x| x.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

pub fn run(args: LmArgs) -> Result<()> {
    let threads = args
        .threads
        .unwrap_or_else(|| dillo_lm::load::threads_from_env(2));
    dillo_lm::set_threads(threads);
    match args.command {
        LmCommand::Ppl { text_file } => {
            let text = std::fs::read_to_string(&text_file)
                .with_context(|| format!("reading {}", text_file.display()))?;
            let bb = load(&args.model, args.quant)?;
            let ids = bb.tokenizer().encode(text.trim_end(), true);
            let (n, ppl) = bb.perplexity(&ids, 256)?;
            println!("tokens={n} ppl={ppl:.3}");
        }
        LmCommand::Generate {
            prompt,
            chat,
            max_tokens,
            temperature,
            top_p,
            repetition_penalty,
            no_repeat_ngram,
            n,
            seed,
        } => {
            let bb = load(&args.model, args.quant)?;
            let text = if chat {
                apply_chat_template(&[ChatMessage::new("user", &prompt)], true)?
            } else {
                prompt.clone()
            };
            let ids = bb.tokenizer().encode(&text, !chat);
            let cfg = GenerationConfig {
                max_new_tokens: max_tokens,
                temperature,
                top_p,
                repetition_penalty,
                no_repeat_ngram_size: no_repeat_ngram,
                seed,
                ..Default::default()
            };
            let t0 = Instant::now();
            let out = generate_from_ids(&bb, &ids, n.max(1), None, &cfg)?;
            let dt = t0.elapsed().as_secs_f64();
            let total: usize = out.tokens.iter().map(|t| t.len()).sum();
            for (i, t) in out.tokens.iter().enumerate() {
                if n > 1 {
                    println!("--- {i}");
                }
                println!("{}", bb.tokenizer().decode(t, true));
            }
            eprintln!(
                "{total} tokens in {dt:.2} s ({} prompt tokens, batch {n}, {threads} threads)",
                ids.len()
            );
        }
        LmCommand::Bench {
            decode_steps,
            train_vocab,
            train_batch,
            train_len,
        } => {
            let t0 = Instant::now();
            let bb = load(&args.model, args.quant)?;
            println!(
                "machine: {} ({} logical CPUs); threads: {threads}; dtype {:?}; inference weights {}; model {}",
                cpu_name(),
                std::thread::available_parallelism()
                    .map(|n| n.get())
                    .unwrap_or(0),
                bb.dtype(),
                if args.quant == Quant::Q8 { "Q8_0" } else { "f32" },
                bb.info().source
            );
            println!("load: {:.2} s", t0.elapsed().as_secs_f64());
            let cfg = BenchConfig {
                decode_steps,
                train_vocab,
                train_batch,
                train_len,
                lora: LoraConfig::default(),
                ..Default::default()
            };
            run_bench(&bb, &cfg, |m| {
                println!("{}: {:.2} {}", m.label, m.value, m.unit)
            })?;
        }
        LmCommand::Serve {
            addr,
            model_id,
            max_concurrency,
            max_queue,
        } => {
            let bb = load(&args.model, args.quant)?;
            let model_id = model_id.unwrap_or_else(|| bb.info().name.clone());
            let cfg = ServeConfig {
                addr,
                model_id: model_id.clone(),
                max_concurrency,
                max_queue,
                ..Default::default()
            };
            serve_blocking(Arc::new(bb), cfg, |a| {
                eprintln!("dillo lm serve: model `{model_id}` on http://{a}/v1 (Ctrl-C stops)")
            })?;
        }
    }
    Ok(())
}
