//! A tiny random Gemma-3 student: it overfits a handful of tuples (loss falls, verdicts become right),
//! and save -> load gives identical predictions.
use candle_core::{DType, Device};
use dillo_lm::hf::random_backbone;
use dillo_lm::GemmaConfig;
use dillo_model::config::StageConfig;
use dillo_model::critic::{CriticConfig, MlpCritic};
use dillo_model::student::{DescribeWhich, EvalOptions};
use dillo_model::train::train;
use dillo_model::{Example, Normalizer, Student, StudentConfig, TrainConfig, VerdictMode};

fn examples() -> Vec<Example> {
    let texts = [
        ("arm goes left", true),
        ("arm goes up", false),
        ("ball rolls on", true),
        ("arm stays", false),
    ];
    texts
        .iter()
        .enumerate()
        .map(|(i, (d, p))| Example {
            task: "soccer-v3".into(),
            latent: (0..6).map(|j| ((i * 7 + j) as f32 * 0.37).sin()).collect(),
            chunk: (0..8).map(|j| ((i * 3 + j) as f32 * 0.91).cos()).collect(),
            description: d.to_string(),
            positive: *p,
            episode_id: i as u64,
            decision_index: 0,
        })
        .collect()
}

fn backbone() -> dillo_lm::Backbone {
    random_backbone(&GemmaConfig::tiny(), 7, DType::F32, &Device::Cpu).unwrap()
}

fn student(mode: VerdictMode, ex: &[Example]) -> Student {
    student_with_dropout(mode, ex, 0.0)
}

fn student_with_dropout(mode: VerdictMode, ex: &[Example], lora_dropout: f64) -> Student {
    let cfg = StudentConfig {
        verdict: mode,
        lora_r: 4,
        lora_dropout,
        ..StudentConfig::default()
    };
    let bb = backbone();
    let vocab = Student::description_vocab(&bb, ex.iter().map(|e| e.description.clone()));
    Student::new(bb, cfg, Normalizer::fit(ex).unwrap(), vocab).unwrap()
}

fn quick(epochs: f64) -> TrainConfig {
    TrainConfig {
        stage1: StageConfig { epochs, lr: 1e-2 },
        stage2: StageConfig { epochs, lr: 1e-2 },
        stage3: StageConfig { epochs, lr: 1e-2 },
        batch_size: 4,
        grad_accumulation: 2,
        warmup_ratio: 0.0,
        checkpoint_every: 0,
        ..TrainConfig::default()
    }
}

fn overfit(mode: VerdictMode) {
    let ex = examples();
    let mut s = student(mode, &ex);
    let mut log = Vec::new();
    let reports = train(
        &mut s,
        &ex,
        &[],
        &quick(60.0),
        None,
        |_, _, _| Ok(()),
        |l| log.push(l.clone()),
    )
    .unwrap();
    assert_eq!(reports.len(), 3);
    let s2: Vec<_> = log
        .iter()
        .filter(|l| l.stage == 2 && l.val_desc_loss.is_none())
        .collect();
    let (first, last) = (s2.first().unwrap().desc_loss, s2.last().unwrap().desc_loss);
    assert!(
        last < first * 0.5,
        "{mode:?}: description loss {first} -> {last}"
    );
    let preds: Vec<_> = ex
        .iter()
        .map(|e| {
            s.evaluate(
                &e.task,
                &e.latent,
                std::slice::from_ref(&e.chunk),
                &EvalOptions::default(),
            )
            .unwrap()
            .remove(0)
        })
        .collect();
    for (p, e) in preds.iter().zip(&ex) {
        assert_eq!(p.positive, e.positive, "{mode:?}: p = {}", p.p_positive);
    }
}

#[test]
fn token_first_student_overfits_a_handful_of_tuples() {
    overfit(VerdictMode::TokenFirst);
}

#[test]
fn head_student_overfits_a_handful_of_tuples() {
    overfit(VerdictMode::Head);
}

#[test]
fn save_then_load_gives_identical_predictions_and_bad_inputs_are_refused() {
    let ex = examples();
    let mut s = student(VerdictMode::TokenFirst, &ex);
    train(
        &mut s,
        &ex,
        &[],
        &quick(10.0),
        None,
        |_, _, _| Ok(()),
        |_| {},
    )
    .unwrap();
    let opts = EvalOptions {
        describe: DescribeWhich::All,
        ..EvalOptions::default()
    };
    let chunks: Vec<Vec<f32>> = ex.iter().map(|e| e.chunk.clone()).collect();
    let before = s
        .evaluate("soccer-v3", &ex[0].latent, &chunks, &opts)
        .unwrap();
    assert_eq!(before.len(), 4);
    assert!(before.iter().all(|p| p.description.is_some()));

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("student");
    s.save(&path, serde_json::json!({"test": true})).unwrap();
    for f in [
        "config.json",
        "weights.safetensors",
        "normalizer.json",
        "lora/adapter_config.json",
        "lora/adapter_model.safetensors",
    ] {
        assert!(path.join(f).is_file(), "{f} missing");
    }
    let loaded = Student::load(&path, backbone()).unwrap();
    let after = loaded
        .evaluate("soccer-v3", &ex[0].latent, &chunks, &opts)
        .unwrap();
    assert_eq!(before, after);

    // Wrong dimensions and non-finite values name the problem.
    let e = s
        .evaluate("soccer-v3", &ex[0].latent[..5], &chunks, &opts)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("latent has 5 values") && e.contains("trained on 6"),
        "{e}"
    );
    let mut bad = chunks.clone();
    bad[2][1] = f32::NAN;
    let e = s
        .evaluate("soccer-v3", &ex[0].latent, &bad, &opts)
        .unwrap_err()
        .to_string();
    assert!(e.contains("candidate 2") && e.contains("NaN"), "{e}");
    assert!(s.evaluate("soccer-v3", &ex[0].latent, &[], &opts).is_err());

    // A backbone of another shape is refused.
    let mut other = GemmaConfig::tiny();
    other.hidden_size = 32;
    other.head_dim = 16;
    let bb = random_backbone(&other, 7, DType::F32, &Device::Cpu).unwrap();
    let e = Student::load(&path, bb).err().unwrap().to_string();
    assert!(e.contains("hidden size 16"), "{e}");
    // A corrupt checkpoint is refused.
    std::fs::write(path.join("weights.safetensors"), b"garbage").unwrap();
    assert!(Student::load(&path, backbone()).is_err());
}

#[test]
fn batched_verdicts_equal_one_by_one_verdicts() {
    let ex = examples();
    let mut s = student(VerdictMode::TokenFirst, &ex);
    train(
        &mut s,
        &ex,
        &[],
        &quick(5.0),
        None,
        |_, _, _| Ok(()),
        |_| {},
    )
    .unwrap();
    let chunks: Vec<Vec<f32>> = ex.iter().map(|e| e.chunk.clone()).collect();
    let batched = s
        .evaluate("soccer-v3", &ex[1].latent, &chunks, &EvalOptions::default())
        .unwrap();
    for (i, c) in chunks.iter().enumerate() {
        let one = s
            .evaluate(
                "soccer-v3",
                &ex[1].latent,
                std::slice::from_ref(c),
                &EvalOptions::default(),
            )
            .unwrap();
        assert!(
            (one[0].p_positive - batched[i].p_positive).abs() < 1e-5,
            "{i}"
        );
    }
}

#[test]
fn groups_of_several_decisions_batch_like_one_call_per_decision() {
    let ex = examples();
    let mut s = student(VerdictMode::TokenFirst, &ex);
    train(
        &mut s,
        &ex,
        &[],
        &quick(3.0),
        None,
        |_, _, _| Ok(()),
        |_| {},
    )
    .unwrap();
    let opts = EvalOptions::default();
    let chunks: Vec<Vec<f32>> = ex.iter().map(|e| e.chunk.clone()).collect();
    // Three decisions with different latents and candidate counts.
    let groups: Vec<(&[f32], &[Vec<f32>])> = vec![
        (&ex[0].latent, &chunks[..1]),
        (&ex[2].latent, &chunks[..]),
        (&ex[3].latent, &chunks[1..3]),
    ];
    let many = s.evaluate_many("soccer-v3", &groups, &opts).unwrap();
    assert_eq!(many.iter().map(Vec::len).collect::<Vec<_>>(), vec![1, 4, 2]);
    let mut distinct = std::collections::BTreeSet::new();
    for (g, (z, c)) in groups.iter().enumerate() {
        let one = s.evaluate("soccer-v3", z, c, &opts).unwrap();
        for (a, b) in one.iter().zip(&many[g]) {
            assert!((a.p_positive - b.p_positive).abs() < 1e-5, "group {g}");
            distinct.insert((a.p_positive * 1e6) as i64);
        }
    }
    assert!(distinct.len() > 1, "latents must matter");
    // Descriptions, batched over groups, equal per-decision descriptions.
    let pos = [true, false, true, false];
    let dgroups: Vec<dillo_model::DescribeGroup<'_>> = vec![
        (&ex[0].latent, &chunks[..2], &pos[..2]),
        (&ex[1].latent, &chunks[2..], &pos[2..]),
    ];
    let texts = s.describe_many("soccer-v3", &dgroups, &opts).unwrap();
    for (g, (z, c, p)) in dgroups.iter().enumerate() {
        assert_eq!(
            s.describe_candidates("soccer-v3", z, c, p, &opts).unwrap(),
            texts[g]
        );
    }
    // A bad group is named.
    let bad: Vec<(&[f32], &[Vec<f32>])> = vec![
        (&ex[0].latent, &chunks[..1]),
        (&ex[0].latent[..3], &chunks[..1]),
    ];
    let err = s
        .evaluate_many("soccer-v3", &bad, &opts)
        .unwrap_err()
        .to_string();
    assert!(err.contains("group 1"), "{err}");
}

#[test]
fn mlp_critic_learns_separable_verdicts() {
    let mut ex = Vec::new();
    for i in 0..64 {
        let positive = i % 2 == 0;
        let s = if positive { 1.0 } else { -1.0 };
        ex.push(Example {
            task: "soccer-v3".into(),
            latent: (0..6)
                .map(|j| s * 0.5 + ((i * 5 + j) as f32 * 0.7).sin() * 0.3)
                .collect(),
            chunk: (0..8).map(|j| ((i + j) as f32).cos() * 0.2).collect(),
            description: String::new(),
            positive,
            episode_id: i as u64,
            decision_index: 0,
        });
    }
    let (critic, loss) = MlpCritic::train(
        &ex,
        &CriticConfig {
            epochs: 30,
            batch_size: 16,
            ..CriticConfig::default()
        },
    )
    .unwrap();
    assert!(loss < 0.3, "{loss}");
    let p = critic.predict(&ex).unwrap();
    let acc = p
        .iter()
        .zip(&ex)
        .filter(|(p, e)| (**p >= 0.5) == e.positive)
        .count();
    assert!(acc >= 60, "{acc}/64");
}

#[test]
fn words_outside_the_training_vocabulary_carry_no_loss_instead_of_failing() {
    let ex = examples();
    let s = student(VerdictMode::TokenFirst, &ex[..2]);
    let mut unseen = ex[3].clone();
    unseen.description = "zebra quartz".into();
    let (loss, acc) = dillo_model::train::validate(&s, &[unseen], &quick(1.0)).unwrap();
    assert!(
        loss.is_finite() && (0.0..=1.0).contains(&acc),
        "{loss} {acc}"
    );
}

#[test]
fn a_checkpoint_continues_with_another_verdict_mode_and_the_head_trains_without_the_llm() {
    let ex = examples();
    let mut s = student(VerdictMode::TokenFirst, &ex);
    train(
        &mut s,
        &ex,
        &[],
        &quick(2.0),
        None,
        |_, _, _| Ok(()),
        |_| {},
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("stage2");
    s.save(&path, serde_json::json!({})).unwrap();

    let mut h = Student::load_as(&path, backbone(), Some(VerdictMode::Head)).unwrap();
    assert_eq!(h.config().verdict, VerdictMode::Head);
    assert!(
        !h.head_vars().is_empty(),
        "switching to head creates a head"
    );
    // "verdict only" stage 3: description weight 0, so the loss needs no LLM pass.
    let cfg = TrainConfig {
        stage1: StageConfig {
            epochs: 0.0,
            lr: 1e-2,
        },
        stage2: StageConfig {
            epochs: 0.0,
            lr: 1e-2,
        },
        desc_weight: 0.0,
        ..quick(80.0)
    };
    let mut log = Vec::new();
    train(
        &mut h,
        &ex,
        &[],
        &cfg,
        None,
        |_, _, _| Ok(()),
        |l| log.push(l.clone()),
    )
    .unwrap();
    let steps: Vec<_> = log.iter().filter(|l| l.val_desc_loss.is_none()).collect();
    assert!(!steps.is_empty());
    assert!(
        steps
            .iter()
            .all(|l| l.stage == 3 && l.desc_loss == 0.0 && l.verdict_loss > 0.0),
        "{steps:?}"
    );
    for e in &ex {
        let p = h
            .evaluate(
                &e.task,
                &e.latent,
                std::slice::from_ref(&e.chunk),
                &EvalOptions::default(),
            )
            .unwrap()
            .remove(0);
        assert_eq!(p.positive, e.positive, "p = {}", p.p_positive);
    }
    // The saved head round-trips.
    let hp = dir.path().join("head");
    h.save(&hp, serde_json::json!({})).unwrap();
    let back = Student::load(&hp, backbone()).unwrap();
    let a = h.evaluate(
        &ex[0].task,
        &ex[0].latent,
        &[ex[0].chunk.clone()],
        &EvalOptions::default(),
    );
    let b = back.evaluate(
        &ex[0].task,
        &ex[0].latent,
        &[ex[0].chunk.clone()],
        &EvalOptions::default(),
    );
    assert_eq!(a.unwrap()[0].p_positive, b.unwrap()[0].p_positive);
}

#[test]
fn a_fractional_epoch_is_still_validated_at_the_end_of_its_stage() {
    let ex = examples();
    let mut s = student(VerdictMode::TokenFirst, &ex);
    let mut log = Vec::new();
    train(
        &mut s,
        &ex,
        &ex,
        &quick(0.5),
        None,
        |_, _, _| Ok(()),
        |l| log.push(l.clone()),
    )
    .unwrap();
    for stage in 1..=3 {
        let val: Vec<_> = log
            .iter()
            .filter(|l| l.stage == stage && l.val_desc_loss.is_some())
            .collect();
        assert_eq!(val.len(), 1, "stage {stage}: {log:?}");
        assert!(val[0].val_desc_loss.unwrap().is_finite());
    }
}

/// A run interrupted inside a stage and resumed from its checkpoint (the student, the state and
/// the optimiser's moments) ends with the same weights as a run that was never interrupted;
/// resumed without the moments, it does not.
#[test]
fn a_resumed_run_equals_an_uninterrupted_one() {
    resumed_run_equals_an_uninterrupted_one(0.0);
}

/// The same with LoRA dropout: every step draws its masks from the run's seed and the step (and
/// the masks do change what the run learns).
#[test]
fn a_resumed_run_with_dropout_equals_an_uninterrupted_one() {
    let with = resumed_run_equals_an_uninterrupted_one(0.2);
    assert_ne!(with, resumed_run_equals_an_uninterrupted_one(0.0));
}

/// Checks the resumed runs and returns the uninterrupted run's predictions.
fn resumed_run_equals_an_uninterrupted_one(lora_dropout: f64) -> Vec<f64> {
    use dillo_model::train::{Resume, TrainState};
    use dillo_nn::OptimizerState;
    let ex = examples();
    let cfg = TrainConfig {
        stage1: StageConfig {
            epochs: 0.0,
            lr: 1e-2,
        },
        stage2: StageConfig {
            epochs: 0.0,
            lr: 1e-2,
        },
        checkpoint_every: 2,
        ..quick(3.0)
    };
    let predictions = |s: &Student| -> Vec<f64> {
        ex.iter()
            .map(|e| {
                s.evaluate(
                    &e.task,
                    &e.latent,
                    std::slice::from_ref(&e.chunk),
                    &EvalOptions::default(),
                )
                .unwrap()[0]
                    .p_positive
            })
            .collect()
    };
    let mut straight = student_with_dropout(VerdictMode::TokenFirst, &ex, lora_dropout);
    train(
        &mut straight,
        &ex,
        &[],
        &cfg,
        None,
        |_, _, _| Ok(()),
        |_| {},
    )
    .unwrap();
    let want = predictions(&straight);

    let dir = tempfile::tempdir().unwrap();
    let saved = std::cell::RefCell::new(None::<(TrainState, OptimizerState)>);
    let mut first = student_with_dropout(VerdictMode::TokenFirst, &ex, lora_dropout);
    let stopped = train(
        &mut first,
        &ex,
        &[],
        &cfg,
        None,
        |s, state, opt| {
            s.save(&dir.path().join("ckpt"), serde_json::json!({}))?;
            *saved.borrow_mut() = Some((state, opt.clone()));
            Err(dillo_model::ModelError::Invalid("interrupted".into()))
        },
        |_| {},
    );
    assert!(stopped.is_err());
    let (state, opt) = saved.into_inner().unwrap();
    assert_eq!((state.stage, state.step), (3, 2));
    let path = dir.path().join("optimizer.safetensors");
    opt.save(&path).unwrap();
    for keep_moments in [true, false] {
        let mut resumed = Student::load(&dir.path().join("ckpt"), backbone()).unwrap();
        let optimizer =
            keep_moments.then(|| OptimizerState::load(&path, resumed.device()).unwrap());
        train(
            &mut resumed,
            &ex,
            &[],
            &cfg,
            Some(Resume { state, optimizer }),
            |_, _, _| Ok(()),
            |_| {},
        )
        .unwrap();
        let got = predictions(&resumed);
        if keep_moments {
            assert_eq!(got, want, "resumed with its moments");
        } else {
            assert_ne!(got, want, "resumed without them, AdamW restarts and drifts");
        }
    }
    want
}

#[test]
fn a_training_run_lays_out_its_folder_and_a_second_run_resumes_it() {
    use dillo_model::train_run::{run_training, RunFolder, RunStart};
    let ex = examples();
    let dir = tempfile::tempdir().unwrap();
    let cfg = TrainConfig {
        out: dir.path().join("run").display().to_string(),
        checkpoint_every: 1,
        student: StudentConfig {
            lora_r: 4,
            lora_dropout: 0.0,
            ..StudentConfig::default()
        },
        ..quick(1.0)
    };
    let load = |_: &str| Ok(backbone());
    let mut lines = 0;
    let mut started = None;
    let first = run_training(
        &cfg,
        &ex,
        &ex[..2],
        load,
        |s| started = Some(s.clone()),
        |_| lines += 1,
    )
    .unwrap();
    assert_eq!(started, Some(RunStart::Fresh));
    assert_eq!(first.start, RunStart::Fresh);
    assert_eq!(first.stages.len(), 3);
    assert_eq!((first.train_examples, first.val_examples), (4, 2));
    let folder = RunFolder::new(&cfg.out);
    for p in [
        folder.checkpoint().join("config.json"),
        folder.after_stage(1).join("config.json"),
        folder.after_stage(2).join("config.json"),
        folder.student().join("config.json"),
        folder.optimizer(),
        folder.state(),
    ] {
        assert!(p.is_file(), "{} missing", p.display());
    }
    let log = std::fs::read_to_string(folder.log()).unwrap();
    assert_eq!(log.lines().count(), lines);
    assert!(lines > 0);
    let opts = EvalOptions::default();
    let chunks: Vec<Vec<f32>> = ex.iter().map(|e| e.chunk.clone()).collect();
    let before = Student::load(&folder.student(), backbone())
        .unwrap()
        .evaluate("soccer-v3", &ex[0].latent, &chunks, &opts)
        .unwrap();

    // A second run finds the finished state and resumes instead of starting over.
    let second = run_training(&cfg, &ex, &ex[..2], load, |_| {}, |_| {}).unwrap();
    assert!(
        matches!(second.start, RunStart::Resumed(s) if s.stage == 4),
        "{:?}",
        second.start
    );
    let after = Student::load(&folder.student(), backbone())
        .unwrap()
        .evaluate("soccer-v3", &ex[0].latent, &chunks, &opts)
        .unwrap();
    for (a, b) in before.iter().zip(&after) {
        assert_eq!(a.p_positive, b.p_positive);
    }
    // No dataset named: a clear error.
    let e = dillo_model::train_run::load_run_examples(&TrainConfig::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("needs `data"), "{e}");
}
