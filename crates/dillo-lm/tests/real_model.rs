//! Tests on the real Gemma-3-270M GGUF from the cache. Where the file is absent they fail, naming it:
//! `make setup` (or `scripts/setup-models.sh`) fetches it, and `--skip gemma3` deselects them on purpose.

use dillo_lm::{default_model_path, load_backbone, Backbone, LoadOptions};

fn model() -> Backbone {
    dillo_lm::set_threads(1);
    let p = default_model_path();
    assert!(
        p.exists(),
        "{} not found: run `make setup` (or scripts/setup-models.sh) to fetch Gemma-3-270M, or pass \
         --skip gemma3",
        p.display()
    );
    load_backbone(&p, &LoadOptions::default()).expect("load GGUF")
}

const PARAGRAPH: &str = include_str!("data/paragraph.txt");

#[test]
fn gemma3_270m_perplexity_and_tokenizer() {
    let bb = model();
    let tok = bb.tokenizer();
    // tokenizer facts of the GGUF vocabulary
    assert_eq!(tok.bos_id(), 2);
    assert_eq!(tok.eos_id(), 1);
    assert_eq!(tok.token_id("<start_of_turn>"), Some(105));
    assert_eq!(tok.token_id("<end_of_turn>"), Some(106));
    assert_eq!(tok.encode("\n", false), vec![107]);
    let ids = tok.encode(PARAGRAPH.trim_end(), true);
    assert_eq!(tok.decode(&ids, true), PARAGRAPH.trim_end());
    let (n, ppl) = bb.perplexity(&ids, 128).unwrap();
    eprintln!("tokens={n} ppl={ppl:.3}");
    assert!(n > 80 && n < 120, "paragraph has {n} tokens");
    // Reference: 12.07 for this 91-token paragraph with the dequantized f32 model (this code, 2026-12).
    // The known-broken variant (SiLU instead of GELU-tanh, as in candle's quantized_gemma3) gives 25.2 on
    // the same text; a wrong norm offset or RoPE gives far more. ±15 % separates them.
    const REFERENCE_PPL: f64 = 12.07;
    assert!(
        (ppl - REFERENCE_PPL).abs() < 0.15 * REFERENCE_PPL,
        "perplexity {ppl}, expected {REFERENCE_PPL} ± 15 %"
    );
    // the same vocabulary through tokenizer.json (merges derived from the scores) gives the same ids
    let t0 = std::time::Instant::now();
    let json = tok.to_tokenizer_json().to_string();
    let tj = dillo_lm::Tokenizer::from_tokenizer_json_str(&json).unwrap();
    eprintln!("tokenizer.json: {} bytes, {:?}", json.len(), t0.elapsed());
    for text in [
        PARAGRAPH,
        "<start_of_turn>user\nHello,  world!\t\tÜber naïve café 東京 🤖<end_of_turn>\n",
    ] {
        assert_eq!(tj.encode(text, true), tok.encode(text, true), "{text}");
        assert_eq!(tok.decode(&tok.encode(text, false), false), text);
    }
}

#[test]
fn gemma3_270m_int8_inputs_keep_the_perplexity() {
    let mut bb = model();
    let ids = bb.tokenizer().encode(PARAGRAPH.trim_end(), true);
    // chunks of 16 rows go through the few-row int8 kernels, where the setting applies
    let (_, exact) = bb.perplexity(&ids, 16).unwrap();
    assert!(!bb.int8_inputs());
    bb.set_int8_inputs(true);
    assert!(bb.int8_inputs());
    let (_, rounded) = bb.perplexity(&ids, 16).unwrap();
    eprintln!("perplexity with f32 inputs {exact:.4}, with int8 inputs {rounded:.4}");
    assert_ne!(rounded, exact, "the setting took no effect");
    assert!(
        (rounded - exact).abs() < 0.02 * exact,
        "int8 inputs moved the perplexity from {exact} to {rounded}"
    );
    bb.set_int8_inputs(false);
    assert_eq!(bb.perplexity(&ids, 16).unwrap().1, exact);
}
