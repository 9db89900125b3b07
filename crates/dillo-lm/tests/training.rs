//! Training paths on tiny random models: finite-difference gradient checks through the whole decoder
//! (soft prefix and LoRA), LoRA memorisation, frozen base, PEFT save/load, merge.

mod common;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::Optimizer;
use common::{check_var_grad, ids, max_diff, seeded, tiny};
use dillo_lm::LoraConfig;

fn batch(bb: &dillo_lm::Backbone, seqs: &[Vec<u32>]) -> (Tensor, Tensor, Tensor) {
    let t = seqs[0].len() - 1;
    let inp: Vec<u32> = seqs.iter().flat_map(|s| s[..t].to_vec()).collect();
    let tgt: Vec<u32> = seqs.iter().flat_map(|s| s[1..].to_vec()).collect();
    let inp = Tensor::from_vec(inp, (seqs.len(), t), &Device::Cpu).unwrap();
    let tgt = Tensor::from_vec(tgt, (seqs.len(), t), &Device::Cpu).unwrap();
    let mask = Tensor::ones((seqs.len(), t), bb.dtype(), &Device::Cpu).unwrap();
    (bb.embed_tokens(&inp).unwrap(), tgt, mask)
}

#[test]
fn gradient_of_soft_prefix_through_the_decoder() {
    let bb = tiny(DType::F64, 11);
    let h = bb.hidden_size();
    // soft prefix of 2 rows + 6 text tokens (window 4: sliding and global layers both used)
    let prefix = Var::from_tensor(&seeded(&[1, 2, h], 1.0, 3, DType::F64)).unwrap();
    let toks = ids(7, 4, 263, 300);
    let text = bb.embed_ids(&toks[..6]).unwrap();
    let tg: Vec<u32> = [vec![0u32, 0], toks[1..].to_vec()].concat();
    let mask: Vec<f64> = [vec![0.0, 0.0], vec![1.0; 6]].concat();
    let tg = Tensor::from_vec(tg, (1, 8), &Device::Cpu).unwrap();
    let mask = Tensor::from_vec(mask, (1, 8), &Device::Cpu).unwrap();
    let loss = || {
        let x = Tensor::cat(&[prefix.as_tensor(), &text], 1).unwrap();
        bb.loss(&x, &tg, &mask, None).unwrap()
    };
    check_var_grad(&prefix, &loss, 24);
}

#[test]
fn gradient_of_lora_and_added_rows_with_restricted_vocab() {
    let mut bb = tiny(DType::F64, 12);
    let new = bb.add_special_tokens(&["<success>", "<failure>"]).unwrap();
    bb.attach_lora(&LoraConfig {
        r: 2,
        dropout: 0.0,
        ..Default::default()
    })
    .unwrap();
    // B starts at zero: give every B a value so that gradients wrt A are non-zero too. Seeded: candle's
    // `Tensor::randn` draws from an unseeded generator, which made this check flaky.
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(5);
    for v in bb.lora_vars().iter().skip(1).step_by(2) {
        let n = v.elem_count();
        let vals: Vec<f64> = (0..n)
            .map(|_| 0.3 * (rand::Rng::gen_range(&mut rng, -1.0..1.0f64)))
            .collect();
        v.set(&Tensor::from_vec(vals, v.shape(), &Device::Cpu).unwrap())
            .unwrap();
    }
    let seqs = vec![
        [ids(5, 1, 263, 300), vec![new[0]]].concat(),
        [ids(5, 2, 263, 300), vec![new[1]]].concat(),
    ];
    let (x, tgt, mask) = batch(&bb, &seqs);
    let mut allowed: Vec<u32> = (263..300).collect();
    allowed.extend(&new);
    let sub = bb.vocab_subset(&allowed).unwrap();
    let tpos: Vec<u32> = tgt
        .flatten_all()
        .unwrap()
        .to_vec1::<u32>()
        .unwrap()
        .iter()
        .map(|&t| sub.position(t).unwrap() as u32)
        .collect();
    let tpos = Tensor::from_vec(tpos, tgt.shape(), &Device::Cpu).unwrap();
    let vars = bb.trainable_vars();
    // check an A and a B of q_proj (layer 0), of down_proj (layer 2) and the added rows
    let loss = || bb.loss(&x, &tpos, &mask, Some(&sub)).unwrap();
    for v in [
        &vars[0],
        &vars[1],
        &vars[vars.len() - 3],
        vars.last().unwrap(),
    ] {
        check_var_grad(v, &loss, 10);
    }
    // the embedding of new tokens receives gradient when used as input
    let e = bb.added_embeddings().unwrap().clone();
    let loss2 = || {
        let ids = Tensor::new(&[[new[0], 270, new[1]]], &Device::Cpu).unwrap();
        let x = bb.embed_tokens(&ids).unwrap();
        let tg = Tensor::new(&[[1u32, 2, 3]], &Device::Cpu).unwrap();
        let m = Tensor::ones((1, 3), DType::F64, &Device::Cpu).unwrap();
        bb.loss(&x, &tg, &m, None).unwrap()
    };
    check_var_grad(&e, &loss2, 10);
}

#[test]
fn lora_memorises_and_keeps_the_base_frozen() {
    let mut bb = tiny(DType::F32, 13);
    bb.attach_lora(&LoraConfig {
        r: 4,
        alpha: 8.0,
        dropout: 0.05,
        ..Default::default()
    })
    .unwrap();
    bb.set_training(true);
    let seqs: Vec<Vec<u32>> = (0..2).map(|i| ids(10, 40 + i, 263, 300)).collect();
    let (x, tgt, mask) = batch(&bb, &seqs);
    let vars = bb.lora_vars();
    assert_eq!(vars.len(), 3 * 7 * 2);
    let mut opt = candle_nn::AdamW::new(
        vars,
        candle_nn::ParamsAdamW {
            lr: 2e-2,
            weight_decay: 0.0,
            ..Default::default()
        },
    )
    .unwrap();
    let first = bb
        .loss(&x, &tgt, &mask, None)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let mut last = first;
    for _ in 0..40 {
        let l = bb.loss(&x, &tgt, &mask, None).unwrap();
        let g = l.backward().unwrap();
        // only adapters get gradients: no frozen weight appears in the gradient store
        assert!(g.get(bb.base_weight(0, "q_proj").unwrap()).is_none());
        assert!(g.get(bb.base_weight(2, "down_proj").unwrap()).is_none());
        assert!(g.get(bb.embedding()).is_none());
        opt.step(&g).unwrap();
        last = l.to_scalar::<f32>().unwrap();
    }
    bb.set_training(false);
    let eval = bb
        .loss(&x, &tgt, &mask, None)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    eprintln!("memorisation loss {first:.3} -> {last:.3} (eval {eval:.3})");
    assert!(eval < 0.3 * first, "loss {first} -> {eval}");
}

#[test]
fn peft_save_load_and_merge_preserve_logits() {
    let mut bb = tiny(DType::F32, 14);
    let cfg = LoraConfig {
        r: 3,
        alpha: 6.0,
        dropout: 0.0,
        target_modules: vec!["q_proj".into(), "v_proj".into(), "down_proj".into()],
        seed: 5,
    };
    bb.attach_lora(&cfg).unwrap();
    for v in bb.lora_vars().iter().skip(1).step_by(2) {
        v.set(&seeded(v.dims(), 0.5, 4, DType::F32)).unwrap();
    }
    let x = bb.embed_ids(&ids(6, 3, 263, 300)).unwrap();
    let want = bb
        .logits(&bb.forward_embeds(&x, None).unwrap(), None)
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    bb.save_lora(dir.path()).unwrap();
    // PEFT layout
    let conf: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("adapter_config.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(conf["peft_type"], "LORA");
    assert_eq!(conf["r"], 3);
    assert_eq!(conf["lora_alpha"], 6.0);
    let t =
        candle_core::safetensors::load(dir.path().join("adapter_model.safetensors"), &Device::Cpu)
            .unwrap();
    let a = &t["base_model.model.model.layers.1.self_attn.q_proj.lora_A.weight"];
    assert_eq!(a.dims(), &[3, 16]);
    assert_eq!(
        t["base_model.model.model.layers.2.mlp.down_proj.lora_B.weight"].dims(),
        &[16, 3]
    );
    assert_eq!(t.len(), 3 * 3 * 2);
    // reload into a fresh copy of the base
    let mut bb2 = tiny(DType::F32, 14);
    let base = bb2
        .logits(&bb2.forward_embeds(&x, None).unwrap(), None)
        .unwrap();
    assert!(
        max_diff(&base, &want) > 1e-4,
        "adapters should change the output"
    );
    bb2.load_lora(dir.path()).unwrap();
    assert_eq!(bb2.lora_config().unwrap().r, 3);
    let got = bb2
        .logits(&bb2.forward_embeds(&x, None).unwrap(), None)
        .unwrap();
    assert!(max_diff(&got, &want) < 1e-5);
    bb2.merge_lora().unwrap();
    assert!(bb2.lora_vars().is_empty());
    let merged = bb2
        .logits(&bb2.forward_embeds(&x, None).unwrap(), None)
        .unwrap();
    assert!(max_diff(&merged, &want) < 1e-4);
}
