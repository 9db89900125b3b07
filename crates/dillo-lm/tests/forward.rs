//! Forward-pass properties on tiny random models: KV cache, sliding window, prompt cache with batches,
//! soft prefixes, restricted vocabulary, added tokens, batched generation.

mod common;

use candle_core::{DType, Device, Tensor};
use common::{ids, max_diff, tiny};
use dillo_lm::generate::generate_from_ids;
use dillo_lm::{generate, GemmaConfig, GenerationConfig, KvCache};

#[test]
fn kv_cache_matches_full_forward_past_the_window() {
    let bb = tiny(DType::F64, 1);
    // window 4, 12 positions: sliding layers must mask old keys in cached decoding too
    let toks = ids(12, 3, 263, 300);
    let x = bb.embed_ids(&toks).unwrap();
    let full = bb.forward_embeds(&x, None).unwrap();
    let mut cache = KvCache::new();
    let mut parts = Vec::new();
    for (s, l) in [(0, 5), (5, 1), (6, 3), (9, 1), (10, 2)] {
        parts.push(
            bb.forward_embeds(&x.narrow(1, s, l).unwrap(), Some(&mut cache))
                .unwrap(),
        );
    }
    assert_eq!(cache.len(), 12);
    let chunked = Tensor::cat(&parts, 1).unwrap();
    assert!(max_diff(&full, &chunked) < 1e-10);
}

#[test]
fn sliding_window_limits_the_receptive_field() {
    // all layers sliding with window 2: position p sees back at most 3 layers x 1 = 3 positions
    let cfg = GemmaConfig {
        sliding_window: 2,
        layer_types: Some(vec!["sliding_attention".into(); 3]),
        ..GemmaConfig::tiny()
    };
    let bb = dillo_lm::hf::random_backbone(&cfg, 2, DType::F64, &Device::Cpu).unwrap();
    let mut a = ids(8, 5, 263, 300);
    let ha = bb.forward_embeds(&bb.embed_ids(&a).unwrap(), None).unwrap();
    a[0] = if a[0] == 270 { 271 } else { 270 };
    let hb = bb.forward_embeds(&bb.embed_ids(&a).unwrap(), None).unwrap();
    let d_near = max_diff(&ha.narrow(1, 3, 1).unwrap(), &hb.narrow(1, 3, 1).unwrap());
    let d_far = max_diff(&ha.narrow(1, 4, 4).unwrap(), &hb.narrow(1, 4, 4).unwrap());
    assert!(d_near > 1e-6, "position 3 should see position 0");
    assert!(
        d_far < 1e-12,
        "positions >= 4 must not see position 0 ({d_far})"
    );
    // with a global layer the change propagates
    let bb2 = tiny(DType::F64, 2);
    let a2 = ids(8, 5, 263, 300);
    let mut b2 = a2.clone();
    b2[0] = if b2[0] == 270 { 271 } else { 270 };
    let h1 = bb2
        .forward_embeds(&bb2.embed_ids(&a2).unwrap(), None)
        .unwrap();
    let h2 = bb2
        .forward_embeds(&bb2.embed_ids(&b2).unwrap(), None)
        .unwrap();
    assert!(max_diff(&h1.narrow(1, 7, 1).unwrap(), &h2.narrow(1, 7, 1).unwrap()) > 1e-6);
}

#[test]
fn prompt_cache_serves_a_batch_of_soft_candidates() {
    let bb = tiny(DType::F64, 4);
    let h = bb.hidden_size();
    let prompt = bb.embed_ids(&ids(6, 7, 263, 300)).unwrap();
    let (pc, _) = bb.prompt_cache(&prompt).unwrap();
    // 3 candidates of 2 soft (unscaled) tokens each
    let soft = Tensor::randn(0f64, 1.0, (3, 2, h), &Device::Cpu).unwrap();
    let (hb, cache) = bb.forward_after_prompt(&pc, &soft).unwrap();
    assert_eq!(hb.dims(), &[3, 2, h]);
    assert_eq!(cache.len(), 8);
    assert_eq!(cache.batch(), 3);
    for i in 0..3 {
        let seq = Tensor::cat(&[&prompt, &soft.narrow(0, i, 1).unwrap()], 1).unwrap();
        let full = bb.forward_embeds(&seq, None).unwrap();
        let d = max_diff(&full.narrow(1, 6, 2).unwrap(), &hb.narrow(0, i, 1).unwrap());
        assert!(d < 1e-10, "candidate {i}: {d}");
    }
    // the prompt cache is unchanged and reusable
    assert_eq!(pc.len(), 6);
    let (hb2, _) = bb.forward_after_prompt(&pc, &soft).unwrap();
    assert!(max_diff(&hb, &hb2) < 1e-12);
}

#[test]
fn sibling_rows_after_one_prompt_equal_each_candidate_alone() {
    // A prompt longer than the sliding window (4), candidates of 1 and of 3 rows: the one-sequence
    // pass with the sibling mask must give every candidate exactly what it gets on its own.
    let bb = tiny(DType::F64, 4);
    let h = bb.hidden_size();
    let prompt = bb.embed_ids(&ids(6, 7, 263, 300)).unwrap();
    let (pc, _) = bb.prompt_cache(&prompt).unwrap();
    for (n, t) in [(5, 1), (3, 3), (1, 2)] {
        let soft = Tensor::randn(0f64, 1.0, (n, t, h), &Device::Cpu).unwrap();
        let (alone, _) = bb.forward_after_prompt(&pc, &soft).unwrap();
        let together = bb.forward_siblings(&pc, &soft).unwrap();
        assert_eq!(together.dims(), &[n, t, h]);
        let d = max_diff(&alone, &together);
        assert!(d < 1e-10, "n {n}, t {t}: {d}");
    }
    // A candidate's result does not depend on its siblings.
    let soft = Tensor::randn(0f64, 1.0, (4, 1, h), &Device::Cpu).unwrap();
    let all = bb.forward_siblings(&pc, &soft).unwrap();
    let first = bb
        .forward_siblings(&pc, &soft.narrow(0, 0, 1).unwrap())
        .unwrap();
    assert!(max_diff(&all.narrow(0, 0, 1).unwrap(), &first) < 1e-10);
    assert_eq!(pc.len(), 6);
    assert!(bb
        .forward_siblings(
            &pc,
            &Tensor::zeros((2, 1, h + 1), DType::F64, &Device::Cpu).unwrap()
        )
        .is_err());
}

#[test]
fn packed_sequences_after_a_shared_prompt_equal_each_sequence_alone() {
    // A shared prompt longer than the window, then three sequences of 2, 4 and 1 rows in one pass.
    let bb = tiny(DType::F64, 6);
    let h = bb.hidden_size();
    let prompt = bb.embed_ids(&ids(6, 11, 263, 300)).unwrap();
    let lens = [2usize, 4, 1];
    let seqs: Vec<Tensor> = lens
        .iter()
        .map(|&l| Tensor::randn(0f64, 1.0, (1, l, h), &Device::Cpu).unwrap())
        .collect();
    let mut parts = vec![prompt.clone()];
    let mut rows: Vec<(u32, usize)> = (0..6).map(|i| (0, i)).collect();
    for (i, (sq, &l)) in seqs.iter().zip(&lens).enumerate() {
        parts.push(sq.clone());
        rows.extend((0..l).map(|j| (i as u32 + 1, 6 + j)));
    }
    let x = Tensor::cat(&parts, 1).unwrap();
    let packed = bb.forward_packed(&x, &rows).unwrap();
    let alone_prompt = bb.forward_embeds(&prompt, None).unwrap();
    assert!(max_diff(&packed.narrow(1, 0, 6).unwrap(), &alone_prompt) < 1e-10);
    let mut at = 6;
    for (sq, &l) in seqs.iter().zip(&lens) {
        let full = bb
            .forward_embeds(&Tensor::cat(&[&prompt, sq], 1).unwrap(), None)
            .unwrap();
        let d = max_diff(
            &full.narrow(1, 6, l).unwrap(),
            &packed.narrow(1, at, l).unwrap(),
        );
        assert!(d < 1e-10, "sequence of {l}: {d}");
        at += l;
    }
    // Gradients flow through the packed pass.
    let v = candle_core::Var::from_tensor(&x).unwrap();
    let loss = bb
        .forward_packed(v.as_tensor(), &rows)
        .unwrap()
        .sqr()
        .unwrap()
        .sum_all()
        .unwrap();
    let g = loss.backward().unwrap();
    assert!(g.get(v.as_tensor()).is_some());
    assert!(bb.forward_packed(&x, &rows[1..]).is_err());
}

#[test]
fn text_embeddings_are_scaled_soft_ones_are_not() {
    let bb = tiny(DType::F64, 5);
    let t = [270u32, 280];
    let e = bb.embed_ids(&t).unwrap();
    // logits of the tied head give <e_row, e_row'>; recover the unscaled rows through a one-hot trick
    let sub = bb.vocab_subset(&t).unwrap();
    let raw = bb
        .logits(
            &Tensor::eye(bb.hidden_size(), DType::F64, &Device::Cpu).unwrap(),
            Some(&sub),
        )
        .unwrap();
    // raw: (H, 2) = rows^T
    let rows = raw.t().unwrap().unsqueeze(0).unwrap();
    let scaled = (rows * (bb.hidden_size() as f64).sqrt()).unwrap();
    assert!(max_diff(&e, &scaled) < 1e-10);
}

#[test]
fn restricted_vocab_logits_are_a_column_subset() {
    let bb = tiny(DType::F64, 6);
    let x = bb.embed_ids(&ids(5, 9, 263, 300)).unwrap();
    let h = bb.forward_embeds(&x, None).unwrap();
    let full = bb.logits(&h, None).unwrap();
    assert_eq!(full.dims(), &[1, 5, 300]);
    let keep = [1u32, 290, 7, 263];
    let sub = bb.vocab_subset(&keep).unwrap();
    let part = bb.logits(&h, Some(&sub)).unwrap();
    let idx = Tensor::new(&keep, &Device::Cpu).unwrap();
    let want = full.index_select(&idx, 2).unwrap();
    assert!(max_diff(&part, &want) < 1e-10);
    assert!(bb.vocab_subset(&[300]).is_err());
}

#[test]
fn added_special_tokens_get_embedding_rows() {
    let mut bb = tiny(DType::F64, 7);
    let new = bb.add_special_tokens(&["<success>", "<failure>"]).unwrap();
    assert_eq!(new, vec![300, 301]);
    assert_eq!(bb.vocab_size(), 302);
    let enc = bb.tokenizer().encode("<success>ab", false);
    assert_eq!(enc[0], 300);
    let x = bb.embed_ids(&enc).unwrap();
    let h = bb.forward_embeds(&x, None).unwrap();
    assert_eq!(bb.logits(&h, None).unwrap().dims(), &[1, enc.len(), 302]);
    let sub = bb.vocab_subset(&new).unwrap();
    let l = bb.logits(&h, Some(&sub)).unwrap();
    let full = bb.logits(&h, None).unwrap().narrow(2, 300, 2).unwrap();
    assert!(max_diff(&l, &full) < 1e-10);
    assert_eq!(bb.added_embeddings().unwrap().dims(), &[2, 16]);
}

#[test]
fn batched_generation_equals_one_at_a_time() {
    let bb = tiny(DType::F32, 8);
    let prompt = bb.embed_ids(&ids(5, 11, 263, 300)).unwrap();
    let (pc, _) = bb.prompt_cache(&prompt).unwrap();
    let starts: Vec<Vec<u32>> = (0..4).map(|i| ids(2, 20 + i, 263, 300)).collect();
    let flat: Vec<u32> = starts.concat();
    let ids_t = Tensor::from_vec(flat, (4, 2), &Device::Cpu).unwrap();
    let start = bb.embed_tokens(&ids_t).unwrap();
    let cfg = GenerationConfig {
        max_new_tokens: 6,
        repetition_penalty: 1.15,
        no_repeat_ngram_size: 2,
        ..Default::default()
    };
    let out = generate(&bb, &pc, &start, &starts, None, &cfg).unwrap();
    for (i, s) in starts.iter().enumerate() {
        let one = generate(
            &bb,
            &pc,
            &bb.embed_ids(s).unwrap(),
            std::slice::from_ref(s),
            None,
            &cfg,
        )
        .unwrap();
        assert_eq!(one.tokens[0], out.tokens[i], "sequence {i}");
    }
    // no-repeat-2-gram holds in each history
    for (i, t) in out.tokens.iter().enumerate() {
        let h: Vec<u32> = starts[i].iter().chain(t.iter()).copied().collect();
        let mut seen = std::collections::HashSet::new();
        for w in h.windows(2) {
            assert!(seen.insert((w[0], w[1])), "repeated bigram in {h:?}");
        }
    }
}

#[test]
fn restricted_generation_only_emits_allowed_tokens() {
    let bb = tiny(DType::F32, 9);
    let allowed = [263u32, 264, 265, 1];
    let sub = bb.vocab_subset(&allowed).unwrap();
    let cfg = GenerationConfig {
        max_new_tokens: 8,
        temperature: 1.0,
        seed: 3,
        ..Default::default()
    };
    let out = generate_from_ids(&bb, &ids(4, 1, 263, 300), 3, Some(&sub), &cfg).unwrap();
    assert_eq!(out.tokens.len(), 3);
    for (t, stopped) in out.tokens.iter().zip(&out.stopped) {
        assert!(t.iter().all(|x| allowed[..3].contains(x)), "{t:?}");
        assert!(*stopped || t.len() == 8);
    }
}
