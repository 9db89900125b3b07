//! The student's verdict trained on candidate groups: with the head and with the token-first verdict
//! over the prompt cache, p learns to rank each state's candidates by q, and what it learnt survives
//! a save and a load; bad settings are refused.
use candle_core::{DType, Device};
use dillo_lm::hf::random_backbone;
use dillo_lm::GemmaConfig;
use dillo_model::groups::{GroupLoss, QGroup};
use dillo_model::student::EvalOptions;
use dillo_model::student_groups::{normalizer_for_groups, train_on_groups, StudentGroupConfig};
use dillo_model::{Student, StudentConfig, VerdictMode};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const TASK: &str = "drawer-open-v3";

/// States whose good candidates have a positive first chunk value.
fn groups(count: usize, seed: u64) -> Vec<QGroup> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..count)
        .map(|_| {
            let latent: Vec<f32> = (0..6).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let chunks: Vec<Vec<f32>> = (0..4)
                .map(|_| (0..8).map(|_| rng.gen_range(-1.0f32..1.0)).collect())
                .collect();
            let q = chunks
                .iter()
                .map(|c| if c[0] > 0.0 { 1.0 } else { 0.0 })
                .collect();
            QGroup {
                latent,
                chunks,
                q,
                steps_to_success: vec![None; 4],
            }
        })
        .collect()
}

fn student(mode: VerdictMode, train: &[QGroup]) -> Student {
    let cfg = StudentConfig {
        verdict: mode,
        lora_r: 4,
        lora_dropout: 0.0,
        ..StudentConfig::default()
    };
    let bb = random_backbone(&GemmaConfig::tiny(), 7, DType::F32, &Device::Cpu).unwrap();
    Student::new(bb, cfg, normalizer_for_groups(train).unwrap(), Vec::new()).unwrap()
}

/// Within-state pairwise accuracy of p on `groups`: over pairs with different q.
fn pair_accuracy(s: &Student, groups: &[QGroup]) -> f64 {
    let (mut right, mut pairs) = (0usize, 0usize);
    for g in groups {
        let p: Vec<f64> = s
            .evaluate(TASK, &g.latent, &g.chunks, &EvalOptions::default())
            .unwrap()
            .iter()
            .map(|p| p.p_positive)
            .collect();
        for i in 0..p.len() {
            for j in 0..p.len() {
                if g.q[i] > g.q[j] {
                    pairs += 1;
                    right += (p[i] > p[j]) as usize;
                }
            }
        }
    }
    right as f64 / pairs as f64
}

fn learns_to_rank(mode: VerdictMode, epochs: usize, train_adapters: bool) {
    let train = groups(96, 1);
    let held_out = groups(40, 2);
    let mut s = student(mode, &train);
    let before = pair_accuracy(&s, &held_out);
    let lora_before: Vec<f32> = s.backbone().lora_vars()[1]
        .as_tensor()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let cfg = StudentGroupConfig {
        epochs,
        lr: 1e-2,
        train_adapters,
        ..StudentGroupConfig::default()
    };
    let mut losses = Vec::new();
    train_on_groups(&mut s, TASK, &train, &cfg, |st| losses.push(st.loss)).unwrap();
    assert_eq!(
        losses.len(),
        6 * epochs,
        "96 groups / 16 per batch per epoch"
    );
    let after = pair_accuracy(&s, &held_out);
    assert!(
        after > 0.85 && after > before + 0.2,
        "{mode:?}: pairwise accuracy {before:.2} -> {after:.2}"
    );
    let first: f64 = losses[..6].iter().sum();
    let last: f64 = losses[losses.len() - 6..].iter().sum();
    assert!(last < first, "loss {first} -> {last}");
    // The adapters moved exactly when they were trained.
    let lora_after: Vec<f32> = s.backbone().lora_vars()[1]
        .as_tensor()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert_eq!(
        lora_after != lora_before,
        train_adapters && mode == VerdictMode::TokenFirst
    );

    let dir = tempfile::tempdir().unwrap();
    s.save(&dir.path().join("s"), serde_json::json!({}))
        .unwrap();
    let bb = random_backbone(&GemmaConfig::tiny(), 7, DType::F32, &Device::Cpu).unwrap();
    let loaded = Student::load(&dir.path().join("s"), bb).unwrap();
    let g = &held_out[0];
    let opts = EvalOptions::default();
    let a = s.evaluate(TASK, &g.latent, &g.chunks, &opts).unwrap();
    let b = loaded.evaluate(TASK, &g.latent, &g.chunks, &opts).unwrap();
    for (a, b) in a.iter().zip(&b) {
        assert!((a.p_positive - b.p_positive).abs() < 1e-5);
    }
}

#[test]
fn the_verdict_head_learns_to_rank_candidates_by_q() {
    learns_to_rank(VerdictMode::Head, 20, false);
}

#[test]
fn the_token_verdict_learns_to_rank_candidates_by_q_over_the_prompt_cache() {
    learns_to_rank(VerdictMode::TokenFirst, 20, false);
}

#[test]
fn the_token_verdict_learns_to_rank_with_its_adapters_trained_too() {
    learns_to_rank(VerdictMode::TokenFirst, 20, true);
}

#[test]
fn group_training_refuses_bad_settings_and_modes_it_cannot_train() {
    let train = groups(8, 3);
    let mut s = student(VerdictMode::Head, &train);
    let bad = StudentGroupConfig {
        loss: GroupLoss {
            discount: 1.5,
            ..GroupLoss::default()
        },
        ..StudentGroupConfig::default()
    };
    let e = train_on_groups(&mut s, TASK, &train, &bad, |_| {}).unwrap_err();
    assert!(e.to_string().contains("discount"), "{e}");
    let zero = StudentGroupConfig {
        epochs: 0,
        ..StudentGroupConfig::default()
    };
    assert!(train_on_groups(&mut s, TASK, &train, &zero, |_| {}).is_err());
    let mut wrong = train.clone();
    wrong[2].chunks[1] = vec![0.0; 3];
    let e =
        train_on_groups(&mut s, TASK, &wrong, &StudentGroupConfig::default(), |_| {}).unwrap_err();
    assert!(e.to_string().contains("group 2"), "{e}");
    let mut after = student(VerdictMode::AfterDescription, &train);
    let e = train_on_groups(
        &mut after,
        TASK,
        &train,
        &StudentGroupConfig::default(),
        |_| {},
    )
    .unwrap_err();
    assert!(e.to_string().contains("verdict head"), "{e}");
}
