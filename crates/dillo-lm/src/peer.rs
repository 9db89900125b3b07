//! dillo against its PyTorch peer on the same configuration, in one run (`dillo bench peer`).
//!
//! The peer is `scripts/peer/bench_torch.py`: PyTorch + transformers + PEFT loading the same GGUF
//! (dequantized to f32), LoRA on the same projections, the same batch and the full-vocabulary loss, an
//! AdamW step; plus prefill and batch-1 decoding with a KV cache. [`run_peer_bench`] alternates rounds,
//! dillo's measurement then one peer process, so drift of a shared machine falls on both stacks, and
//! reports per stack the medians and the ratios dillo / peer. The peer's stdout is one JSON object
//! ([`parse_peer_output`] checks it against the configuration); the process runs under a timeout and its
//! stderr is quoted when it fails. Figures are reported, never asserted.

use std::io::Read;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use candle_core::{DType, Tensor};
use candle_nn::Optimizer;
use serde::{Deserialize, Serialize};

use crate::bench::{ids, peak_rss_bytes, training_batch};
use crate::cache::KvCache;
use crate::error::{LmError, Result};
use crate::lora::LoraConfig;
use crate::model::Backbone;

/// The schema tag the peer script prints.
pub const PEER_SCHEMA: &str = "dillo-peer-torch/1";

/// Settings of the comparison (defaults: the peer configuration of issue 20: LoRA r 16, alpha 32,
/// dropout 0 on q_proj and v_proj, batch 8 x 96, full vocabulary, 80-token prompt, 16 decode
/// tokens, 3 rounds of 2 timed steps per stack, 1 thread, 20 minutes per peer process).
#[derive(Debug, Clone, Serialize)]
pub struct PeerConfig {
    /// The peer's Python (the venv of `scripts/setup.sh peer`).
    pub python: PathBuf,
    /// The peer script, `scripts/peer/bench_torch.py`.
    pub script: PathBuf,
    /// The GGUF both stacks load.
    pub gguf: PathBuf,
    /// CPU threads of each stack.
    pub threads: usize,
    /// Alternating rounds.
    pub rounds: usize,
    /// Timed training steps per round and stack.
    pub steps: usize,
    /// Untimed training steps first in each peer process (dillo warms up once, before round 1).
    pub peer_warmup: usize,
    /// Training batch.
    pub batch: usize,
    /// Training sequence length.
    pub seq: usize,
    /// LoRA settings (both stacks).
    pub lora: LoraConfig,
    /// Prompt of the prefill and decode measurements.
    pub prompt_tokens: usize,
    /// Timed decode steps at batch 1.
    pub decode_tokens: usize,
    /// Longest a peer process may run.
    #[serde(serialize_with = "secs")]
    pub timeout: Duration,
}

fn secs<S: serde::Serializer>(d: &Duration, s: S) -> std::result::Result<S::Ok, S::Error> {
    s.serialize_f64(d.as_secs_f64())
}

impl Default for PeerConfig {
    fn default() -> Self {
        PeerConfig {
            python: crate::load::cache_dir().join("peer-venv/bin/python"),
            script: PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("../../scripts/peer/bench_torch.py"),
            gguf: crate::load::default_model_path(),
            threads: 1,
            rounds: 3,
            steps: 2,
            peer_warmup: 1,
            batch: 8,
            seq: 96,
            lora: LoraConfig {
                r: 16,
                alpha: 32.0,
                dropout: 0.0,
                target_modules: vec!["q_proj".into(), "v_proj".into()],
                seed: 0,
            },
            prompt_tokens: 80,
            decode_tokens: 16,
            timeout: Duration::from_secs(1200),
        }
    }
}

impl PeerConfig {
    /// Checks the settings and that the peer's Python, its script and the GGUF exist.
    pub fn validate(&self) -> Result<()> {
        self.lora.validate()?;
        if self.threads == 0
            || self.rounds == 0
            || self.steps == 0
            || self.batch == 0
            || self.seq < 2
            || self.prompt_tokens == 0
            || self.decode_tokens == 0
        {
            return Err(LmError::Invalid(
                "threads, rounds, steps, batch, prompt and decode tokens must be positive, seq >= 2"
                    .into(),
            ));
        }
        if self.lora.dropout != 0.0 {
            return Err(LmError::Invalid(
                "the peer runs LoRA without dropout: set dropout 0".into(),
            ));
        }
        if !self.python.is_file() {
            return Err(LmError::Invalid(format!(
                "the peer's Python {} does not exist: run `scripts/setup.sh peer` (PyTorch, \
                 transformers, PEFT, hash-pinned by scripts/peer/requirements.txt) or pass its path",
                self.python.display()
            )));
        }
        if !self.script.is_file() {
            return Err(LmError::Invalid(format!(
                "the peer script {} does not exist",
                self.script.display()
            )));
        }
        if !self.gguf.is_file() {
            return Err(LmError::ModelNotFound(self.gguf.display().to_string()));
        }
        Ok(())
    }
}

/// One training step, split into its parts (seconds).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepTimes {
    /// Forward pass and loss.
    pub forward_s: f64,
    /// Backward pass.
    pub backward_s: f64,
    /// Optimizer step (and, for the peer, clearing the gradients).
    pub optimizer_s: f64,
    /// The whole step.
    pub total_s: f64,
    /// The loss of the step.
    pub loss: f64,
}

/// One stack's measurements in one round.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StackRound {
    /// Timed training steps.
    pub steps: Vec<StepTimes>,
    /// Batch-1 decoding with the KV cache, ms per token.
    pub decode_ms_per_token: f64,
    /// Prefill of the prompt, tokens per second.
    pub prefill_tok_per_s: f64,
}

/// What the peer process reported, checked.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PeerOutput {
    /// Package versions (python, torch, transformers, peft).
    pub versions: std::collections::BTreeMap<String, String>,
    /// Threads torch ran with.
    pub threads: usize,
    /// Attention implementation transformers picked.
    pub attention: String,
    /// Trainable parameters of the adapter.
    pub trainable_params: u64,
    /// Model load time, seconds (not part of any figure).
    pub load_s: f64,
    /// Peak RSS of the process, GiB, if reported.
    pub peak_rss_gib: Option<f64>,
    /// The measurements.
    pub round: StackRound,
}

fn field<'a>(v: &'a serde_json::Value, path: &str) -> Result<&'a serde_json::Value> {
    let mut cur = v;
    for k in path.split('.') {
        cur = cur
            .get(k)
            .ok_or_else(|| LmError::Invalid(format!("the peer's JSON has no `{path}`")))?;
    }
    Ok(cur)
}

fn num(v: &serde_json::Value, path: &str) -> Result<f64> {
    let x = field(v, path)?
        .as_f64()
        .ok_or_else(|| LmError::Invalid(format!("the peer's `{path}` is not a number")))?;
    if !x.is_finite() || x <= 0.0 {
        return Err(LmError::Invalid(format!(
            "the peer's `{path}` is {x}, not a positive number"
        )));
    }
    Ok(x)
}

fn count(v: &serde_json::Value, path: &str) -> Result<u64> {
    field(v, path)?
        .as_u64()
        .ok_or_else(|| LmError::Invalid(format!("the peer's `{path}` is not a count")))
}

/// Parses the peer's stdout: its last line that starts with `{` must be a JSON object of schema
/// [`PEER_SCHEMA`] whose settings (threads, batch, length, rank, targets, prompt and decode lengths,
/// step count) are those of `cfg`, with `vocab` as its output vocabulary, and whose times are positive.
pub fn parse_peer_output(stdout: &str, cfg: &PeerConfig, vocab: usize) -> Result<PeerOutput> {
    let line = stdout
        .lines()
        .rev()
        .map(str::trim)
        .find(|l| l.starts_with('{'))
        .ok_or_else(|| {
            LmError::Invalid(format!(
                "the peer printed no JSON object on stdout (got {} bytes: {:?})",
                stdout.len(),
                tail(stdout, 400)
            ))
        })?;
    let v: serde_json::Value = serde_json::from_str(line).map_err(|e| {
        LmError::Invalid(format!(
            "the peer's output is not JSON ({e}): {:?}",
            tail(line, 400)
        ))
    })?;
    if !v.is_object() {
        return Err(LmError::Invalid("the peer's JSON is not an object".into()));
    }
    let schema = field(&v, "schema")?.as_str().unwrap_or_default();
    if schema != PEER_SCHEMA {
        return Err(LmError::Invalid(format!(
            "the peer's schema is {schema:?}, expected {PEER_SCHEMA:?}"
        )));
    }
    let expect = |path: &str, want: u64| -> Result<()> {
        let got = count(&v, path)?;
        if got != want {
            return Err(LmError::Invalid(format!(
                "the peer ran with {path} = {got}, expected {want}"
            )));
        }
        Ok(())
    };
    expect("threads", cfg.threads as u64)?;
    expect("train.batch", cfg.batch as u64)?;
    expect("train.seq", cfg.seq as u64)?;
    expect("train.lora_r", cfg.lora.r as u64)?;
    expect("train.output_vocab", vocab as u64)?;
    expect("prefill.tokens", cfg.prompt_tokens as u64)?;
    expect("decode.tokens", cfg.decode_tokens as u64)?;
    expect("decode.batch", 1)?;
    let alpha = num(&v, "train.lora_alpha")?;
    if alpha != cfg.lora.alpha {
        return Err(LmError::Invalid(format!(
            "the peer ran with LoRA alpha {alpha}, expected {}",
            cfg.lora.alpha
        )));
    }
    let mut targets: Vec<String> = field(&v, "train.targets")?
        .as_array()
        .ok_or_else(|| LmError::Invalid("the peer's `train.targets` is not a list".into()))?
        .iter()
        .map(|t| t.as_str().unwrap_or_default().to_string())
        .collect();
    targets.sort();
    let mut want = cfg.lora.target_modules.clone();
    want.sort();
    if targets != want {
        return Err(LmError::Invalid(format!(
            "the peer's LoRA targets are {targets:?}, expected {want:?}"
        )));
    }
    let steps_v = field(&v, "train.steps")?
        .as_array()
        .ok_or_else(|| LmError::Invalid("the peer's `train.steps` is not a list".into()))?;
    if steps_v.len() != cfg.steps {
        return Err(LmError::Invalid(format!(
            "the peer timed {} steps, expected {}",
            steps_v.len(),
            cfg.steps
        )));
    }
    let mut steps = Vec::new();
    for (i, s) in steps_v.iter().enumerate() {
        let st: StepTimes = serde_json::from_value(s.clone())
            .map_err(|e| LmError::Invalid(format!("the peer's step {i} is malformed: {e}")))?;
        let parts = [st.forward_s, st.backward_s, st.optimizer_s, st.total_s];
        if parts.iter().any(|x| !x.is_finite() || *x < 0.0)
            || st.total_s <= 0.0
            || !st.loss.is_finite()
        {
            return Err(LmError::Invalid(format!(
                "the peer's step {i} has a non-finite or non-positive time or loss: {st:?}"
            )));
        }
        steps.push(st);
    }
    let versions = field(&v, "versions")?
        .as_object()
        .ok_or_else(|| LmError::Invalid("the peer's `versions` is not an object".into()))?
        .iter()
        .map(|(k, x)| (k.clone(), x.as_str().unwrap_or_default().to_string()))
        .collect();
    Ok(PeerOutput {
        versions,
        threads: cfg.threads,
        attention: v
            .get("attention")
            .and_then(|a| a.as_str())
            .unwrap_or("?")
            .to_string(),
        trainable_params: count(&v, "train.trainable_params")?,
        load_s: num(&v, "load_s")?,
        peak_rss_gib: v.get("peak_rss_gib").and_then(|x| x.as_f64()),
        round: StackRound {
            steps,
            decode_ms_per_token: num(&v, "decode.ms_per_token")?,
            prefill_tok_per_s: num(&v, "prefill.tok_per_s")?,
        },
    })
}

fn tail(s: &str, n: usize) -> &str {
    let start = s.len().saturating_sub(n);
    let start = (start..=s.len())
        .find(|&i| s.is_char_boundary(i))
        .unwrap_or(s.len());
    &s[start..]
}

/// Runs one peer process with the settings of `cfg` (its BLAS and OpenMP pools held to
/// `cfg.threads`) and parses its output; kills it past `cfg.timeout`. A failure quotes the tail of its
/// stderr.
pub fn run_peer_process(cfg: &PeerConfig, vocab: usize) -> Result<PeerOutput> {
    let n = cfg.threads.to_string();
    let mut cmd = Command::new(&cfg.python);
    cmd.arg(&cfg.script)
        .arg("--gguf")
        .arg(&cfg.gguf)
        .args(["--threads", &n])
        .args(["--steps", &cfg.steps.to_string()])
        .args(["--warmup", &cfg.peer_warmup.to_string()])
        .args(["--batch", &cfg.batch.to_string()])
        .args(["--seq", &cfg.seq.to_string()])
        .args(["--r", &cfg.lora.r.to_string()])
        .args(["--alpha", &cfg.lora.alpha.to_string()])
        .args(["--targets", &cfg.lora.target_modules.join(",")])
        .args(["--prompt-tokens", &cfg.prompt_tokens.to_string()])
        .args(["--decode-tokens", &cfg.decode_tokens.to_string()])
        .env("PYTHONUNBUFFERED", "1")
        .env("TOKENIZERS_PARALLELISM", "false")
        .env("HF_HUB_OFFLINE", "1")
        .env("TRANSFORMERS_OFFLINE", "1")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    for k in [
        "OMP_NUM_THREADS",
        "MKL_NUM_THREADS",
        "OPENBLAS_NUM_THREADS",
        "RAYON_NUM_THREADS",
    ] {
        cmd.env(k, &n);
    }
    let (stdout, stderr, status) = run_with_timeout(cmd, cfg.timeout, &cfg.python)?;
    let status = match status {
        Some(s) => s,
        None => {
            return Err(LmError::Invalid(format!(
                "the peer ran past its timeout of {:.0} s and was killed; its stderr ends:\n{}",
                cfg.timeout.as_secs_f64(),
                tail(&stderr, 3000)
            )))
        }
    };
    if !status.success() {
        return Err(LmError::Invalid(format!(
            "the peer `{} {}` failed ({status}); its stderr ends:\n{}",
            cfg.python.display(),
            cfg.script.display(),
            tail(&stderr, 3000)
        )));
    }
    parse_peer_output(&stdout, cfg, vocab)
}

type Finished = (String, String, Option<std::process::ExitStatus>);

/// Runs `cmd`, collecting stdout and stderr; `None` as status when it was killed at `timeout`.
fn run_with_timeout(
    mut cmd: Command,
    timeout: Duration,
    what: &std::path::Path,
) -> Result<Finished> {
    let mut child = cmd.spawn().map_err(|e| LmError::io(what, e))?;
    let mut out = child.stdout.take().expect("piped stdout");
    let mut err = child.stderr.take().expect("piped stderr");
    let ho = std::thread::spawn(move || {
        let mut s = Vec::new();
        let _ = out.read_to_end(&mut s);
        String::from_utf8_lossy(&s).into_owned()
    });
    let he = std::thread::spawn(move || {
        let mut s = Vec::new();
        let _ = err.read_to_end(&mut s);
        String::from_utf8_lossy(&s).into_owned()
    });
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().map_err(|e| LmError::io(what, e))? {
            break Some(s);
        }
        if t0.elapsed() >= timeout {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let stdout = ho.join().unwrap_or_default();
    let stderr = he.join().unwrap_or_default();
    Ok((stdout, stderr, status))
}

/// dillo's side: the base backbone for prefill and decoding, a LoRA copy with its AdamW and a fixed
/// random batch for the training step.
pub struct DilloSide<'a> {
    base: &'a Backbone,
    train: Backbone,
    opt: candle_nn::AdamW,
    inp: Tensor,
    tgt: Tensor,
    mask: Tensor,
    prompt: Vec<u32>,
}

impl<'a> DilloSide<'a> {
    /// Attaches the adapter to a copy of `bb` and builds the batch (full-vocabulary targets).
    pub fn new(bb: &'a Backbone, cfg: &PeerConfig) -> Result<Self> {
        let mut train = bb.clone();
        train.attach_lora(&cfg.lora)?;
        train.set_training(true);
        let v = bb.config().vocab_size as u32;
        let lo = 300.min(v / 2);
        let (b, t) = (cfg.batch, cfg.seq);
        let (inp, tgt) = training_batch(b, t, lo, v);
        let dev = bb.device().clone();
        let opt = candle_nn::AdamW::new(train.lora_vars(), candle_nn::ParamsAdamW::default())?;
        Ok(DilloSide {
            base: bb,
            inp: Tensor::from_vec(inp, (b, t), &dev)?,
            tgt: Tensor::from_vec(tgt, (b, t), &dev)?,
            mask: Tensor::ones((b, t), train.dtype(), &dev)?,
            train,
            opt,
            prompt: ids(cfg.prompt_tokens, lo, v, 1),
        })
    }

    /// Trainable parameters of the adapter.
    pub fn trainable_params(&self) -> usize {
        self.train.lora_vars().iter().map(|v| v.elem_count()).sum()
    }

    /// One training step: forward with the full-vocabulary loss, backward, AdamW.
    pub fn step(&mut self) -> Result<StepTimes> {
        let t0 = Instant::now();
        let x = self.train.embed_tokens(&self.inp)?;
        let loss = self.train.loss(&x, &self.tgt, &self.mask, None)?;
        let lv = loss.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        let t1 = Instant::now();
        let grads = loss.backward()?;
        let t2 = Instant::now();
        self.opt.step(&grads)?;
        let t3 = Instant::now();
        drop(grads);
        Ok(StepTimes {
            forward_s: (t1 - t0).as_secs_f64(),
            backward_s: (t2 - t1).as_secs_f64(),
            optimizer_s: (t3 - t2).as_secs_f64(),
            total_s: (t3 - t0).as_secs_f64(),
            loss: lv,
        })
    }

    /// Prefill tokens/s (median of 3 after a warm-up) and batch-1 decode ms/token (full-vocabulary
    /// logits and argmax per step, after a warm-up step), as `dillo lm bench` measures them.
    pub fn inference(&self, decode_tokens: usize) -> Result<(f64, f64)> {
        let bb = self.base;
        let x = bb.embed_ids(&self.prompt)?;
        let mut pre = Vec::new();
        for i in 0..4 {
            let t0 = Instant::now();
            let (pc, _) = bb.prompt_cache(&x)?;
            let dt = t0.elapsed().as_secs_f64();
            drop(pc);
            if i > 0 {
                pre.push(dt);
            }
        }
        let (pc, _) = bb.prompt_cache(&x)?;
        let mut cache: KvCache = pc.expand(1)?;
        let mut cur =
            Tensor::new(vec![self.prompt[self.prompt.len() - 1]], bb.device())?.reshape((1, 1))?;
        let mut times = Vec::new();
        for step in 0..decode_tokens + 1 {
            let t0 = Instant::now();
            let h = bb.forward_inference(&bb.embed_tokens(&cur)?, Some(&mut cache))?;
            let next = bb.logits(&h, None)?.argmax(candle_core::D::Minus1)?;
            cur = next.to_dtype(DType::U32)?.reshape((1, 1))?;
            let _ = cur.to_vec2::<u32>()?;
            if step > 0 {
                times.push(t0.elapsed().as_secs_f64());
            }
        }
        let ms = 1e3 * times.iter().sum::<f64>() / times.len() as f64;
        Ok((self.prompt.len() as f64 / median(&pre), ms))
    }

    /// One round: prefill and decode, then `steps` timed training steps.
    pub fn round(&mut self, steps: usize, decode_tokens: usize) -> Result<StackRound> {
        let (prefill, decode) = self.inference(decode_tokens)?;
        let mut s = Vec::new();
        for _ in 0..steps {
            s.push(self.step()?);
        }
        Ok(StackRound {
            steps: s,
            decode_ms_per_token: decode,
            prefill_tok_per_s: prefill,
        })
    }
}

/// Median of a non-empty slice (mean of the middle two for an even length).
pub fn median(xs: &[f64]) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// One stack's figures over all rounds: medians of each step part over all timed steps, of decode
/// ms/token and prefill tok/s over the rounds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StackSummary {
    /// Median step time, s.
    pub step_s: f64,
    /// Median forward (with loss), s.
    pub forward_s: f64,
    /// Median backward, s.
    pub backward_s: f64,
    /// Median optimizer step, s.
    pub optimizer_s: f64,
    /// Fastest and slowest timed step, s.
    pub step_range_s: (f64, f64),
    /// Median decode, ms per token.
    pub decode_ms_per_token: f64,
    /// Median prefill, tokens/s.
    pub prefill_tok_per_s: f64,
    /// Timed steps behind the medians.
    pub timed_steps: usize,
}

impl StackSummary {
    /// Summarises the rounds of one stack.
    pub fn of(rounds: &[&StackRound]) -> Self {
        let all: Vec<&StepTimes> = rounds.iter().flat_map(|r| r.steps.iter()).collect();
        let m = |f: fn(&StepTimes) -> f64| median(&all.iter().map(|s| f(s)).collect::<Vec<_>>());
        let totals: Vec<f64> = all.iter().map(|s| s.total_s).collect();
        StackSummary {
            step_s: m(|s| s.total_s),
            forward_s: m(|s| s.forward_s),
            backward_s: m(|s| s.backward_s),
            optimizer_s: m(|s| s.optimizer_s),
            step_range_s: (
                totals.iter().copied().fold(f64::INFINITY, f64::min),
                totals.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            ),
            decode_ms_per_token: median(
                &rounds
                    .iter()
                    .map(|r| r.decode_ms_per_token)
                    .collect::<Vec<_>>(),
            ),
            prefill_tok_per_s: median(
                &rounds
                    .iter()
                    .map(|r| r.prefill_tok_per_s)
                    .collect::<Vec<_>>(),
            ),
            timed_steps: all.len(),
        }
    }
}

/// Ratios dillo / peer of each figure (step times and decode ms: above 1 = dillo slower; prefill
/// tok/s: above 1 = dillo faster).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Ratios {
    /// Step time.
    pub step: f64,
    /// Forward.
    pub forward: f64,
    /// Backward.
    pub backward: f64,
    /// Optimizer.
    pub optimizer: f64,
    /// Decode ms/token.
    pub decode_ms: f64,
    /// Prefill tok/s.
    pub prefill_tok_per_s: f64,
}

impl Ratios {
    /// dillo / peer.
    pub fn of(d: &StackSummary, p: &StackSummary) -> Self {
        Ratios {
            step: d.step_s / p.step_s,
            forward: d.forward_s / p.forward_s,
            backward: d.backward_s / p.backward_s,
            optimizer: d.optimizer_s / p.optimizer_s,
            decode_ms: d.decode_ms_per_token / p.decode_ms_per_token,
            prefill_tok_per_s: d.prefill_tok_per_s / p.prefill_tok_per_s,
        }
    }
}

/// One alternating round.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Round {
    /// dillo's measurements (taken first).
    pub dillo: StackRound,
    /// The peer's (taken right after, in its own process).
    pub peer: StackRound,
    /// Seconds the peer process ran (load included).
    pub peer_wall_s: f64,
}

/// The comparison: settings, each round, the summaries and ratios.
#[derive(Debug, Clone, Serialize)]
pub struct PeerReport {
    /// The settings.
    pub config: PeerConfig,
    /// A description of the machine (CPU, logical CPUs, what else ran).
    pub machine: String,
    /// The dillo build's model source and dtype.
    pub dillo_model: String,
    /// The output vocabulary of the loss (the full one).
    pub vocab: usize,
    /// Trainable adapter parameters (dillo).
    pub dillo_trainable_params: usize,
    /// The peer's versions, attention and trainable parameters (last round).
    pub peer_versions: std::collections::BTreeMap<String, String>,
    /// The peer's attention implementation.
    pub peer_attention: String,
    /// Trainable adapter parameters (peer).
    pub peer_trainable_params: u64,
    /// Peak RSS of the dillo process, GiB.
    pub dillo_peak_rss_gib: Option<f64>,
    /// Largest peak RSS of a peer process, GiB.
    pub peer_peak_rss_gib: Option<f64>,
    /// Each round.
    pub rounds: Vec<Round>,
    /// dillo's summary.
    pub dillo: StackSummary,
    /// The peer's summary.
    pub peer: StackSummary,
    /// dillo / peer.
    pub ratios: Ratios,
}

/// Runs the comparison: dillo warms up one step, then `cfg.rounds` times dillo's round then one peer
/// process. `progress` gets a line per event.
pub fn run_peer_bench(
    bb: &Backbone,
    cfg: &PeerConfig,
    machine: &str,
    mut progress: impl FnMut(&str),
) -> Result<PeerReport> {
    cfg.validate()?;
    let vocab = bb.config().vocab_size;
    let mut side = DilloSide::new(bb, cfg)?;
    let w = side.step()?;
    progress(&format!(
        "dillo warm-up step: {:.2} s (loss {:.3})",
        w.total_s, w.loss
    ));
    let mut rounds = Vec::new();
    let mut last_peer = None;
    let mut peer_rss: Option<f64> = None;
    for r in 0..cfg.rounds {
        let d = side.round(cfg.steps, cfg.decode_tokens)?;
        progress(&format!(
            "round {}/{} dillo: {}",
            r + 1,
            cfg.rounds,
            line(&d)
        ));
        let t0 = Instant::now();
        let p = run_peer_process(cfg, vocab)?;
        let wall = t0.elapsed().as_secs_f64();
        progress(&format!(
            "round {}/{} peer:  {} ({:.0} s with load)",
            r + 1,
            cfg.rounds,
            line(&p.round),
            wall
        ));
        peer_rss = match (peer_rss, p.peak_rss_gib) {
            (Some(a), Some(b)) => Some(a.max(b)),
            (a, b) => a.or(b),
        };
        rounds.push(Round {
            dillo: d,
            peer: p.round.clone(),
            peer_wall_s: wall,
        });
        last_peer = Some(p);
    }
    let p = last_peer.expect("at least one round");
    let dillo = StackSummary::of(&rounds.iter().map(|r| &r.dillo).collect::<Vec<_>>());
    let peer = StackSummary::of(&rounds.iter().map(|r| &r.peer).collect::<Vec<_>>());
    Ok(PeerReport {
        config: cfg.clone(),
        machine: machine.to_string(),
        dillo_model: format!("{} ({:?})", bb.info().source, bb.dtype()),
        vocab,
        dillo_trainable_params: side.trainable_params(),
        peer_versions: p.versions,
        peer_attention: p.attention,
        peer_trainable_params: p.trainable_params,
        dillo_peak_rss_gib: peak_rss_bytes().map(|b| b as f64 / (1u64 << 30) as f64),
        peer_peak_rss_gib: peer_rss,
        ratios: Ratios::of(&dillo, &peer),
        rounds,
        dillo,
        peer,
    })
}

fn line(r: &StackRound) -> String {
    let steps: Vec<String> = r
        .steps
        .iter()
        .map(|s| {
            format!(
                "{:.2} s (fwd {:.2} / bwd {:.2} / opt {:.3})",
                s.total_s, s.forward_s, s.backward_s, s.optimizer_s
            )
        })
        .collect();
    format!(
        "steps {}; decode {:.2} ms/token; prefill {:.1} tok/s",
        steps.join(", "),
        r.decode_ms_per_token,
        r.prefill_tok_per_s
    )
}

impl PeerReport {
    /// The report as a markdown table (with the settings and the machine).
    pub fn to_markdown(&self) -> String {
        let c = &self.config;
        let (d, p, r) = (&self.dillo, &self.peer, &self.ratios);
        let v = |k: &str| {
            self.peer_versions
                .get(k)
                .cloned()
                .unwrap_or_else(|| "?".into())
        };
        let mut s = String::new();
        s.push_str("# dillo against PyTorch + transformers + PEFT, same configuration\n\n");
        s.push_str(&format!(
            "Gemma-3 270M from `{}` (both dequantized to f32); LoRA r {} alpha {} dropout 0 on {}; \
             batch {} x {} with the full-vocabulary ({} tokens) next-token cross-entropy, AdamW step; decode at \
             batch 1 after a {}-token prompt ({} tokens, KV cache, greedy over the full vocabulary); \
             prefill of the {}-token prompt. {} thread(s) per stack; {} alternating rounds (dillo, then \
             one peer process), {} timed steps per round and stack (dillo warmed up once; each peer \
             process {} warm-up step(s)).\n\n",
            c.gguf.file_name().unwrap_or_default().to_string_lossy(),
            c.lora.r,
            c.lora.alpha,
            c.lora.target_modules.join(", "),
            c.batch,
            c.seq,
            self.vocab,
            c.prompt_tokens,
            c.decode_tokens,
            c.prompt_tokens,
            c.threads,
            c.rounds,
            c.steps,
            c.peer_warmup,
        ));
        s.push_str(&format!("Machine: {}.\n\n", self.machine));
        s.push_str(&format!(
            "Peer: Python {}, torch {}, transformers {}, peft {}, attention `{}`; trainable parameters: \
             dillo {}, peer {}.\n\n",
            v("python"),
            v("torch"),
            v("transformers"),
            v("peft"),
            self.peer_attention,
            self.dillo_trainable_params,
            self.peer_trainable_params
        ));
        s.push_str(
            "| measure | dillo (candle) | PyTorch peer | dillo / peer |\n|---|---:|---:|---:|\n",
        );
        let row = |s: &mut String,
                   name: &str,
                   a: f64,
                   b: f64,
                   ratio: f64,
                   fmt: &dyn Fn(f64) -> String| {
            s.push_str(&format!(
                "| {name} | {} | {} | {ratio:.2} |\n",
                fmt(a),
                fmt(b)
            ));
        };
        let sec = |x: f64| format!("{x:.2} s");
        row(
            &mut s,
            "LoRA step, median",
            d.step_s,
            p.step_s,
            r.step,
            &sec,
        );
        row(
            &mut s,
            "  forward + loss",
            d.forward_s,
            p.forward_s,
            r.forward,
            &sec,
        );
        row(
            &mut s,
            "  backward",
            d.backward_s,
            p.backward_s,
            r.backward,
            &sec,
        );
        row(
            &mut s,
            "  optimizer (AdamW)",
            d.optimizer_s,
            p.optimizer_s,
            r.optimizer,
            &|x| format!("{:.1} ms", 1e3 * x),
        );
        s.push_str(&format!(
            "| LoRA step, fastest - slowest | {:.2} - {:.2} s | {:.2} - {:.2} s | |\n",
            d.step_range_s.0, d.step_range_s.1, p.step_range_s.0, p.step_range_s.1
        ));
        row(
            &mut s,
            "decode b1, ms/token",
            d.decode_ms_per_token,
            p.decode_ms_per_token,
            r.decode_ms,
            &|x| format!("{x:.2}"),
        );
        row(
            &mut s,
            &format!("prefill {} tokens, tok/s", c.prompt_tokens),
            d.prefill_tok_per_s,
            p.prefill_tok_per_s,
            r.prefill_tok_per_s,
            &|x| format!("{x:.1}"),
        );
        let gib = |x: Option<f64>| {
            x.map(|x| format!("{x:.1} GiB"))
                .unwrap_or_else(|| "?".into())
        };
        s.push_str(&format!(
            "| peak RSS | {} | {} | |\n\n",
            gib(self.dillo_peak_rss_gib),
            gib(self.peer_peak_rss_gib)
        ));
        s.push_str(
            "Medians over all timed steps of all rounds (each part's median on its own, so the parts need \
             not sum to the step); decode and prefill: medians over the rounds. Ratios above 1 mean dillo \
             takes longer, except prefill (tok/s), where above 1 means dillo is faster.\n\n",
        );
        s.push_str("| round | dillo step (s) | peer step (s) | dillo decode (ms/tok) | peer decode (ms/tok) | dillo prefill (tok/s) | peer prefill (tok/s) |\n|---:|---|---|---:|---:|---:|---:|\n");
        for (i, rd) in self.rounds.iter().enumerate() {
            let st = |x: &StackRound| {
                x.steps
                    .iter()
                    .map(|s| format!("{:.2}", s.total_s))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            s.push_str(&format!(
                "| {} | {} | {} | {:.2} | {:.2} | {:.1} | {:.1} |\n",
                i + 1,
                st(&rd.dillo),
                st(&rd.peer),
                rd.dillo.decode_ms_per_token,
                rd.peer.decode_ms_per_token,
                rd.dillo.prefill_tok_per_s,
                rd.peer.prefill_tok_per_s
            ));
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> PeerConfig {
        PeerConfig {
            steps: 2,
            ..Default::default()
        }
    }

    fn good() -> serde_json::Value {
        let step = serde_json::json!({"forward_s": 10.0, "backward_s": 12.0, "optimizer_s": 0.01, "total_s": 22.01, "loss": 12.5});
        serde_json::json!({
            "schema": PEER_SCHEMA,
            "versions": {"python": "3.11.7", "torch": "2.15.0", "transformers": "5.23.0", "peft": "0.21.2"},
            "threads": 1,
            "attention": "sdpa",
            "vocab": 262144,
            "load_s": 30.0,
            "prefill": {"tokens": 80, "seconds": [0.5], "tok_per_s": 160.0},
            "decode": {"batch": 1, "prompt_tokens": 80, "tokens": 16, "ms_per_token": 40.0},
            "train": {"batch": 8, "seq": 96, "lora_r": 16, "lora_alpha": 32.0,
                      "targets": ["q_proj", "v_proj"], "trainable_params": 737280,
                      "output_vocab": 262144, "warmup": 1, "steps": [step, step]},
            "peak_rss_gib": 6.5
        })
    }

    #[test]
    fn parses_the_peer_json_after_other_output() {
        let text = format!("some warning on stdout\n{}\n", good());
        let p = parse_peer_output(&text, &cfg(), 262_144).unwrap();
        assert_eq!(p.round.steps.len(), 2);
        assert_eq!(p.round.decode_ms_per_token, 40.0);
        assert_eq!(p.round.prefill_tok_per_s, 160.0);
        assert_eq!(p.versions["torch"], "2.15.0");
        assert_eq!(p.trainable_params, 737_280);
        assert_eq!(p.peak_rss_gib, Some(6.5));
    }

    fn err_of(v: serde_json::Value) -> String {
        parse_peer_output(&v.to_string(), &cfg(), 262_144)
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn rejects_output_that_is_not_the_configuration_or_not_json() {
        let e = parse_peer_output("Traceback ...\n", &cfg(), 262_144)
            .unwrap_err()
            .to_string();
        assert!(e.contains("no JSON object"), "{e}");
        let e = parse_peer_output("{not json", &cfg(), 262_144)
            .unwrap_err()
            .to_string();
        assert!(e.contains("not JSON"), "{e}");
        let mut v = good();
        v["schema"] = "other/1".into();
        assert!(err_of(v).contains("schema"));
        let mut v = good();
        v["threads"] = 2.into();
        assert!(err_of(v).contains("threads = 2"));
        let mut v = good();
        v["train"]["output_vocab"] = 2048.into();
        assert!(err_of(v).contains("output_vocab"));
        let mut v = good();
        v["train"]["targets"] = serde_json::json!(["q_proj"]);
        assert!(err_of(v).contains("targets"));
        let mut v = good();
        v["train"]["lora_alpha"] = 16.0.into();
        assert!(err_of(v).contains("alpha"));
        let mut v = good();
        v["train"]["steps"].as_array_mut().unwrap().pop();
        assert!(err_of(v).contains("timed 1 steps"));
        let mut v = good();
        v["train"]["steps"][0]["total_s"] = (-1.0).into();
        assert!(err_of(v).contains("step 0"));
        let mut v = good();
        v["train"]["steps"][1] = serde_json::json!({"forward_s": 1.0});
        assert!(err_of(v).contains("malformed"));
        let mut v = good();
        v["decode"]["ms_per_token"] = 0.0.into();
        assert!(err_of(v).contains("decode.ms_per_token"));
        let mut v = good();
        v["prefill"].as_object_mut().unwrap().remove("tok_per_s");
        assert!(err_of(v).contains("prefill.tok_per_s"));
    }

    #[test]
    fn validation_names_the_missing_python_and_script() {
        let dir = tempfile::tempdir().unwrap();
        let gguf = dir.path().join("m.gguf");
        std::fs::write(&gguf, b"x").unwrap();
        let c = PeerConfig {
            python: dir.path().join("no-python"),
            script: gguf.clone(),
            gguf: gguf.clone(),
            ..Default::default()
        };
        let e = c.validate().unwrap_err().to_string();
        assert!(
            e.contains("no-python") && e.contains("setup.sh peer"),
            "{e}"
        );
        let c = PeerConfig {
            python: gguf.clone(),
            script: dir.path().join("no-script.py"),
            gguf: gguf.clone(),
            ..Default::default()
        };
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("no-script.py"));
        let c = PeerConfig {
            python: gguf.clone(),
            script: gguf.clone(),
            gguf: dir.path().join("absent.gguf"),
            ..Default::default()
        };
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("absent.gguf"));
    }

    #[cfg(unix)]
    #[test]
    fn a_failing_or_slow_peer_is_reported_with_its_stderr() {
        let dir = tempfile::tempdir().unwrap();
        let gguf = dir.path().join("m.gguf");
        std::fs::write(&gguf, b"x").unwrap();
        let fail = dir.path().join("fail.sh");
        std::fs::write(&fail, "echo 'ModuleNotFoundError: torch' >&2; exit 3\n").unwrap();
        let c = PeerConfig {
            python: "/bin/sh".into(),
            script: fail,
            gguf: gguf.clone(),
            ..Default::default()
        };
        let e = run_peer_process(&c, 262_144).unwrap_err().to_string();
        assert!(
            e.contains("ModuleNotFoundError: torch") && e.contains("failed"),
            "{e}"
        );
        let slow = dir.path().join("slow.sh");
        std::fs::write(&slow, "echo loading >&2; exec sleep 5\n").unwrap();
        let c = PeerConfig {
            python: "/bin/sh".into(),
            script: slow,
            gguf,
            timeout: Duration::from_millis(300),
            ..Default::default()
        };
        let t0 = Instant::now();
        let e = run_peer_process(&c, 262_144).unwrap_err().to_string();
        assert!(e.contains("timeout") && e.contains("loading"), "{e}");
        assert!(t0.elapsed() < Duration::from_secs(4));
    }

    #[test]
    fn summaries_and_ratios() {
        let st = |t: f64| StepTimes {
            forward_s: t / 2.0,
            backward_s: t / 2.0,
            optimizer_s: 0.01,
            total_s: t,
            loss: 1.0,
        };
        let a = StackRound {
            steps: vec![st(10.0), st(12.0)],
            decode_ms_per_token: 20.0,
            prefill_tok_per_s: 100.0,
        };
        let b = StackRound {
            steps: vec![st(14.0)],
            decode_ms_per_token: 30.0,
            prefill_tok_per_s: 300.0,
        };
        let s = StackSummary::of(&[&a, &b]);
        assert_eq!(s.step_s, 12.0);
        assert_eq!(s.step_range_s, (10.0, 14.0));
        assert_eq!(s.decode_ms_per_token, 25.0);
        assert_eq!(s.timed_steps, 3);
        let r = Ratios::of(&s, &StackSummary::of(&[&a]));
        assert!((r.step - 12.0 / 11.0).abs() < 1e-12);
        assert_eq!(r.prefill_tok_per_s, 2.0);
    }
}
