//! Quantized (Q8_0) inference copies: close to f32 for inference, never used on autograd paths.

mod common;

use candle_core::quantized::GgmlDType;
use candle_core::{DType, Device, Var};
use common::{ids, max_diff};
use dillo_lm::GemmaConfig;

fn cfg() -> GemmaConfig {
    // Q8_0 needs input widths that are multiples of 32
    GemmaConfig {
        hidden_size: 32,
        intermediate_size: 64,
        head_dim: 32,
        ..GemmaConfig::tiny()
    }
}

#[test]
fn q8_inference_is_close_and_training_stays_f32() {
    dillo_lm::set_threads(1);
    let f = dillo_lm::hf::random_backbone(&cfg(), 41, DType::F32, &Device::Cpu).unwrap();
    let mut q = f.clone();
    q.quantize_for_inference(GgmlDType::Q8_0).unwrap();
    let x = f.embed_ids(&ids(7, 2, 263, 300)).unwrap();
    let hf = f.forward_embeds(&x, None).unwrap();
    let hq = q.forward_embeds(&x, None).unwrap();
    let rel = max_diff(&hf, &hq)
        / hf.abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap() as f64;
    assert!(rel > 0.0 && rel < 0.1, "relative error {rel}");
    let lf = f.logits(&hf, None).unwrap();
    let lq = q.logits(&hf, None).unwrap();
    let rel = max_diff(&lf, &lq)
        / lf.abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap() as f64;
    assert!(rel > 0.0 && rel < 0.05, "head relative error {rel}");
    // inputs inside autograd use the f32 weights: identical outputs and a gradient
    let v = Var::from_tensor(&x).unwrap();
    let tf = f.forward_embeds(v.as_tensor(), None).unwrap();
    let tq = q.forward_embeds(v.as_tensor(), None).unwrap();
    assert_eq!(max_diff(&tf, &tq), 0.0);
    let g = tq.sum_all().unwrap().backward().unwrap();
    assert!(g.get(v.as_tensor()).is_some());
    // f64 models refuse quantization
    let mut d = dillo_lm::hf::random_backbone(&cfg(), 41, DType::F64, &Device::Cpu).unwrap();
    assert!(d.quantize_for_inference(GgmlDType::Q8_0).is_err());
}
