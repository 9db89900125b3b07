#!/usr/bin/env python3
"""The PyTorch + transformers + PEFT peer of `dillo lm bench-peer` (issue 20).

Loads Gemma-3 270M from the same GGUF file dillo uses (transformers dequantizes it to float32), and
measures on CPU, with `torch.set_num_threads(--threads)`:

- prefill: tokens/s of one forward pass over a --prompt-tokens prompt (batch 1, KV cache filled);
- decode: ms per token at batch 1 with the KV cache (greedy argmax over the full vocabulary), over
  --decode-tokens steps after the prompt;
- one LoRA training step (PEFT: r --r, alpha --alpha, dropout 0, on --targets), forward with the
  full-vocabulary next-token cross-entropy over a fixed random batch --batch x --seq, backward, AdamW
  step (lr 1e-3, betas 0.9/0.999, eps 1e-8, weight decay 0.01: candle's ParamsAdamW defaults), with
  --warmup untimed steps and then --steps timed ones, each split into forward / backward / optimizer.

Prefill and decode run on the base model before the adapters are attached (dillo measures them on its
base backbone too). Prints one JSON object on stdout (schema "dillo-peer-torch/1"); progress goes to
stderr. Exits 2 with a message when the GGUF file is missing.
"""
import argparse
import json
import os
import platform
import statistics
import sys
import time


def log(msg):
    print(f"bench_torch: {msg}", file=sys.stderr, flush=True)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--gguf", required=True, help="path of the Gemma-3 270M GGUF file")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--steps", type=int, default=3, help="timed training steps")
    p.add_argument("--warmup", type=int, default=1, help="untimed training steps first")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--seq", type=int, default=96)
    p.add_argument("--r", type=int, default=16)
    p.add_argument("--alpha", type=float, default=32.0)
    p.add_argument("--targets", default="q_proj,v_proj")
    p.add_argument("--prompt-tokens", type=int, default=80)
    p.add_argument("--decode-tokens", type=int, default=16)
    p.add_argument("--prefill-repeats", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()

    gguf = os.path.abspath(a.gguf)
    if not os.path.isfile(gguf):
        print(
            f"bench_torch: the GGUF file {gguf} does not exist "
            "(fetch it with scripts/setup-models.sh, or pass --gguf)",
            file=sys.stderr,
        )
        sys.exit(2)
    if a.threads < 1 or a.steps < 1 or a.warmup < 0 or a.batch < 1 or a.seq < 2:
        print("bench_torch: --threads, --steps, --batch must be >= 1, --seq >= 2", file=sys.stderr)
        sys.exit(2)

    import torch
    import torch.nn.functional as F
    import transformers
    import peft
    from transformers import AutoModelForCausalLM

    torch.set_num_threads(a.threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass
    torch.manual_seed(a.seed)

    t0 = time.perf_counter()
    model = AutoModelForCausalLM.from_pretrained(
        os.path.dirname(gguf), gguf_file=os.path.basename(gguf), dtype=torch.float32
    )
    load_s = time.perf_counter() - t0
    vocab = model.config.vocab_size
    log(f"loaded {gguf} in {load_s:.1f} s (vocab {vocab}, attention {model.config._attn_implementation})")
    g = torch.Generator().manual_seed(a.seed)
    lo = min(300, vocab // 2)

    # prefill and decode, batch 1, base model
    model.eval()
    prompt = torch.randint(lo, vocab, (1, a.prompt_tokens), generator=g)
    prefill = []
    with torch.inference_mode():
        for i in range(a.prefill_repeats + 1):
            t = time.perf_counter()
            out = model(input_ids=prompt, use_cache=True)
            dt = time.perf_counter() - t
            if i > 0:
                prefill.append(dt)
        decode_runs = []
        for _ in range(2):  # the first run is a warm-up
            out = model(input_ids=prompt, use_cache=True)
            past = out.past_key_values
            cur = out.logits[:, -1].argmax(-1, keepdim=True)
            times = []
            for step in range(a.decode_tokens + 1):
                t = time.perf_counter()
                out = model(input_ids=cur, past_key_values=past, use_cache=True)
                past = out.past_key_values
                cur = out.logits[:, -1].argmax(-1, keepdim=True)
                _ = cur.tolist()
                if step > 0:
                    times.append(time.perf_counter() - t)
            decode_runs.append(times)
    decode_ms = 1e3 * statistics.fmean(decode_runs[-1])
    prefill_s = statistics.median(prefill)
    log(f"prefill {a.prompt_tokens / prefill_s:.1f} tok/s, decode {decode_ms:.2f} ms/token")

    # LoRA training step
    cfg = peft.LoraConfig(
        r=a.r,
        lora_alpha=a.alpha,
        lora_dropout=0.0,
        target_modules=[t for t in a.targets.split(",") if t],
        bias="none",
        task_type="CAUSAL_LM",
    )
    pm = peft.get_peft_model(model, cfg)
    pm.train()
    trainable = sum(p.numel() for p in pm.parameters() if p.requires_grad)
    opt = torch.optim.AdamW(
        [p for p in pm.parameters() if p.requires_grad],
        lr=1e-3,
        betas=(0.9, 0.999),
        eps=1e-8,
        weight_decay=0.01,
    )
    seq = torch.randint(lo, vocab, (a.batch, a.seq + 1), generator=g)
    inp, tgt = seq[:, :-1].contiguous(), seq[:, 1:].contiguous()
    steps = []
    for i in range(a.warmup + a.steps):
        t = time.perf_counter()
        logits = pm(input_ids=inp, use_cache=False).logits
        loss = F.cross_entropy(logits.float().reshape(-1, logits.shape[-1]), tgt.reshape(-1))
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        opt.step()
        opt.zero_grad(set_to_none=True)
        t3 = time.perf_counter()
        del logits
        rec = {
            "forward_s": t1 - t,
            "backward_s": t2 - t1,
            "optimizer_s": t3 - t2,
            "total_s": t3 - t,
            "loss": loss.item(),
        }
        log(
            ("warm-up " if i < a.warmup else "")
            + f"step {i}: {rec['total_s']:.2f} s (fwd {rec['forward_s']:.2f}, bwd {rec['backward_s']:.2f}, "
            f"opt {rec['optimizer_s']:.3f}), loss {rec['loss']:.3f}"
        )
        if i >= a.warmup:
            steps.append(rec)

    # VmHWM, not getrusage's ru_maxrss: on Linux the latter keeps the parent's peak across fork + exec,
    # so under `dillo bench peer` it would report dillo's memory.
    peak_rss_gib = None
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    peak_rss_gib = int(line.split()[1]) / (1 << 20)
    except OSError:
        pass
    print(
        json.dumps(
            {
                "schema": "dillo-peer-torch/1",
                "versions": {
                    "python": platform.python_version(),
                    "torch": torch.__version__,
                    "transformers": transformers.__version__,
                    "peft": peft.__version__,
                },
                "threads": torch.get_num_threads(),
                "model": gguf,
                "attention": model.config._attn_implementation,
                "vocab": vocab,
                "load_s": load_s,
                "prefill": {"tokens": a.prompt_tokens, "seconds": prefill, "tok_per_s": a.prompt_tokens / prefill_s},
                "decode": {"batch": 1, "prompt_tokens": a.prompt_tokens, "tokens": a.decode_tokens, "ms_per_token": decode_ms},
                "train": {
                    "batch": a.batch,
                    "seq": a.seq,
                    "lora_r": a.r,
                    "lora_alpha": a.alpha,
                    "targets": cfg.target_modules and sorted(cfg.target_modules),
                    "trainable_params": trainable,
                    "output_vocab": vocab,
                    "warmup": a.warmup,
                    "steps": steps,
                },
                "peak_rss_gib": peak_rss_gib,
            }
        ),
        flush=True,
    )


if __name__ == "__main__":
    main()
