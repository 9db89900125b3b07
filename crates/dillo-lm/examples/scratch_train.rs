use candle_core::{Device, Tensor};
use std::time::Instant;
fn main() {
    dillo_lm::set_threads(2);
    let mut bb = dillo_lm::load_default(&Default::default()).unwrap();
    bb.attach_lora(&dillo_lm::LoraConfig::default()).unwrap();
    bb.set_training(true);
    let (b, t) = (8usize, 96usize);
    let ids: Vec<u32> = (0..b * t)
        .map(|i| 300 + (i as u32 * 7919) % 20000)
        .collect();
    let inp = Tensor::from_vec(ids.clone(), (b, t), &Device::Cpu).unwrap();
    let sub = bb.vocab_subset(&(0..2048u32).collect::<Vec<_>>()).unwrap();
    let tgt = Tensor::from_vec(
        ids.iter().map(|&x| x % 2048).collect::<Vec<u32>>(),
        (b, t),
        &Device::Cpu,
    )
    .unwrap();
    let mask = Tensor::ones((b, t), candle_core::DType::F32, &Device::Cpu).unwrap();
    for _ in 0..2 {
        let t0 = Instant::now();
        let x = bb.embed_tokens(&inp).unwrap();
        let h = bb.forward_embeds(&x, None).unwrap();
        let t1 = t0.elapsed();
        let logits = bb
            .logits(&h, Some(&sub))
            .unwrap()
            .reshape((b * t, 2048))
            .unwrap();
        let loss = dillo_lm::ops::masked_cross_entropy(
            &logits,
            &tgt.flatten_all().unwrap(),
            &mask.flatten_all().unwrap(),
        )
        .unwrap();
        let t2 = t0.elapsed();
        let g = loss.backward().unwrap();
        let t3 = t0.elapsed();
        println!(
            "fwd {t1:?} head+loss {:?} bwd {:?} ngrads {}",
            t2 - t1,
            t3 - t2,
            bb.lora_vars()
                .iter()
                .filter(|v| g.get(v.as_tensor()).is_some())
                .count()
        );
    }
}
