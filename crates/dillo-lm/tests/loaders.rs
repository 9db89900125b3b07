//! Both loaders on the same tiny random weights: a Hugging Face directory (config.json, model.safetensors,
//! tokenizer.json) and a GGUF written from it must give the same logits and the same token ids.

mod common;

use candle_core::quantized::GgmlDType;
use candle_core::{DType, Device};
use common::max_diff;
use dillo_lm::hf::{random_weights, test_tokenizer, write_gguf, write_hf_dir};
use dillo_lm::{load_backbone, GemmaConfig, LoadOptions};

#[test]
fn hf_dir_and_gguf_give_the_same_logits() {
    dillo_lm::set_threads(1);
    let cfg = GemmaConfig::tiny();
    let w = random_weights(&cfg, 21, DType::F32, &Device::Cpu).unwrap();
    let tok = test_tokenizer(cfg.vocab_size).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let hf = dir.path().join("hf");
    write_hf_dir(&hf, &cfg, &tok, &w).unwrap();
    let gguf = dir.path().join("tiny.gguf");
    write_gguf(&gguf, &cfg, &tok, &w, GgmlDType::F32).unwrap();

    let a = load_backbone(&hf, &LoadOptions::default()).unwrap();
    let b = load_backbone(&gguf, &LoadOptions::default()).unwrap();
    assert_eq!(a.config().hidden_size, b.config().hidden_size);
    assert_eq!(a.config().num_hidden_layers, b.config().num_hidden_layers);
    assert_eq!(a.config().sliding_window, b.config().sliding_window);
    let text = "<start_of_turn>the quick brown fox\njumps over étoiles";
    let ia = a.tokenizer().encode(text, true);
    let ib = b.tokenizer().encode(text, true);
    assert_eq!(ia, ib);
    assert_eq!(ia, tok.encode(text, true));
    let la = a
        .logits(
            &a.forward_embeds(&a.embed_ids(&ia).unwrap(), None).unwrap(),
            None,
        )
        .unwrap();
    let lb = b
        .logits(
            &b.forward_embeds(&b.embed_ids(&ib).unwrap(), None).unwrap(),
            None,
        )
        .unwrap();
    let d = max_diff(&la, &lb);
    assert!(d < 1e-4, "logits differ by {d}");
    // a direct in-memory build agrees as well
    let c = dillo_lm::Backbone::from_tensors(cfg, tok, &w, &Device::Cpu, DType::F32).unwrap();
    let lc = c
        .logits(
            &c.forward_embeds(&c.embed_ids(&ia).unwrap(), None).unwrap(),
            None,
        )
        .unwrap();
    assert!(max_diff(&la, &lc) < 1e-5);
}

#[test]
fn quantized_gguf_is_close_and_multimodal_names_load() {
    dillo_lm::set_threads(1);
    let cfg = GemmaConfig {
        hidden_size: 32,
        intermediate_size: 64,
        head_dim: 32,
        ..GemmaConfig::tiny()
    };
    let w = random_weights(&cfg, 22, DType::F32, &Device::Cpu).unwrap();
    let tok = test_tokenizer(cfg.vocab_size).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let gguf = dir.path().join("q8.gguf");
    write_gguf(&gguf, &cfg, &tok, &w, GgmlDType::Q8_0).unwrap();
    let q = load_backbone(&gguf, &LoadOptions::default()).unwrap();
    // HF copy under the Gemma-3-4B multimodal layout (language_model.model.*) plus a vision tensor
    let mut mm: std::collections::HashMap<String, candle_core::Tensor> = w
        .iter()
        .map(|(k, v)| (k.replacen("model.", "language_model.model.", 1), v.clone()))
        .collect();
    mm.insert(
        "vision_tower.vision_model.embeddings.patch.weight".into(),
        candle_core::Tensor::zeros((2, 2), DType::F32, &Device::Cpu).unwrap(),
    );
    let hf = dir.path().join("mm");
    write_hf_dir(&hf, &cfg, &tok, &mm).unwrap();
    let f = load_backbone(&hf, &LoadOptions::default()).unwrap();
    let ids = tok.encode("the cat sat on the mat", true);
    let direct =
        dillo_lm::Backbone::from_tensors(cfg.clone(), tok, &w, &Device::Cpu, DType::F32).unwrap();
    let ld = direct
        .logits(
            &direct
                .forward_embeds(&direct.embed_ids(&ids).unwrap(), None)
                .unwrap(),
            None,
        )
        .unwrap();
    let lf = f
        .logits(
            &f.forward_embeds(&f.embed_ids(&ids).unwrap(), None).unwrap(),
            None,
        )
        .unwrap();
    assert!(max_diff(&ld, &lf) < 1e-5, "multimodal names");
    // Q8_0 weights dequantize to within the block quantization error
    for (name, t) in [
        ("emb", (q.embedding(), &w["model.embed_tokens.weight"])),
        (
            "q0",
            (
                q.base_weight(0, "q_proj").unwrap(),
                &w["model.layers.0.self_attn.q_proj.weight"],
            ),
        ),
        (
            "d2",
            (
                q.base_weight(2, "down_proj").unwrap(),
                &w["model.layers.2.mlp.down_proj.weight"],
            ),
        ),
    ] {
        let (a, b) = t;
        let amax = b
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap() as f64;
        let d = max_diff(a, b);
        assert!(d > 0.0 && d <= amax / 127.0, "{name}: {d} vs max {amax}");
    }
    let lq = q
        .logits(
            &q.forward_embeds(&q.embed_ids(&ids).unwrap(), None).unwrap(),
            None,
        )
        .unwrap();
    assert_eq!(lq.dims(), lf.dims());
}
