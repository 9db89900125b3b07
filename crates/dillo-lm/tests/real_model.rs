//! Tests on the real Gemma-3-270M GGUF from the cache. Each test skips (with a message) when the file is
//! absent: run `scripts/setup-models.sh` to fetch it.

use dillo_lm::{default_model_path, load_backbone, Backbone, LoadOptions};

fn model() -> Option<Backbone> {
    dillo_lm::set_threads(1);
    let p = default_model_path();
    if !p.exists() {
        eprintln!(
            "SKIP: {} not found (run scripts/setup-models.sh to fetch Gemma-3-270M)",
            p.display()
        );
        return None;
    }
    Some(load_backbone(&p, &LoadOptions::default()).expect("load GGUF"))
}

const PARAGRAPH: &str = include_str!("data/paragraph.txt");

#[test]
fn gemma3_270m_perplexity_and_tokenizer() {
    let Some(bb) = model() else { return };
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
    println!("ids {:?}", ids);
    assert!(n > 60 && n < 120, "paragraph has {n} tokens");
    assert!(ppl > 5.0 && ppl < 30.0, "perplexity {ppl}");
}
