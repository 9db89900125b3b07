//! The student as a judge on a tiny random backbone: descriptions inside the loop (`chosen` gives exactly
//! one per decision), decision records through a paired evaluation, the MLP critic without descriptions,
//! and the latency bench's bookkeeping (no timing thresholds).
use candle_core::{DType, Device};
use dillo_lm::hf::random_backbone;
use dillo_lm::GemmaConfig;
use dillo_model::critic::{CriticConfig, MlpCritic};
use dillo_model::{Example, Normalizer, Student, StudentConfig};
use dillo_policy::sac::{SacNet, SacPolicy};
use dillo_policy::{Device as PolicyDevice, Policy};
use dillo_sim::{Env, MetaWorldEnv, Reset, Task, TaskVariant};
use dillo_steer::bench::{bench_student, BenchCase, StudentBenchConfig};
use dillo_steer::eval::{paired_eval, EvalObserver};
use dillo_steer::records::{read_records, DecisionRecord, RecordWriter};
use dillo_steer::{Describe, Judge, SteerConfig, SteerError, Steerer};
use rand::SeedableRng;

fn policy() -> SacPolicy {
    let net = SacNet {
        obs_dim: 39,
        action_dim: 4,
        k: 5,
        hidden: 16,
    };
    SacPolicy::new(Task::DrawerOpen.name(), net, 3, &PolicyDevice::Cpu).unwrap()
}

fn obs() -> Vec<f64> {
    let mut env = MetaWorldEnv::new(Task::DrawerOpen).unwrap();
    env.reset(&Reset::variant(
        &TaskVariant::mt1(Task::DrawerOpen, 42, 0).unwrap(),
    ))
    .unwrap()
}

fn student(p: &SacPolicy) -> Student {
    let dz = p.encode(Task::DrawerOpen.name(), &obs()).unwrap().dim();
    let bb = random_backbone(&GemmaConfig::tiny(), 7, DType::F32, &Device::Cpu).unwrap();
    let vocab = Student::description_vocab(&bb, ["the arm goes left".to_string()].into_iter());
    let cfg = StudentConfig {
        lora_r: 2,
        max_description_tokens: 3,
        ..StudentConfig::default()
    };
    Student::new(bb, cfg, Normalizer::identity(dz, 20), vocab).unwrap()
}

#[test]
fn describe_chosen_gives_exactly_one_description_per_decision() {
    let p = policy();
    let s = student(&p);
    let o = obs();
    for (describe, expect) in [
        (Describe::None, Some(0)),
        (Describe::Chosen, Some(1)),
        (Describe::All, None),
    ] {
        let steerer = Steerer::new(SteerConfig {
            rounds: 2,
            describe,
            ..SteerConfig::default()
        })
        .unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let d = steerer
            .decide(&p, &s, Task::DrawerOpen.name(), &o, &mut rng)
            .unwrap();
        let described: Vec<usize> = (0..d.candidates.len())
            .filter(|&i| d.candidates[i].description.is_some())
            .collect();
        match expect {
            Some(0) => assert!(described.is_empty() && d.describe_ms.is_none()),
            Some(_) => {
                assert_eq!(described, vec![d.chosen]);
                assert!(d.describe_ms.is_some());
            }
            None => assert_eq!(described.len(), d.candidates.len()),
        }
    }
}

#[test]
fn the_chosen_description_equals_the_batched_one() {
    // describe_candidates with the verdict evaluate found gives evaluate's own description
    let p = policy();
    let s = student(&p);
    let z = p.encode(Task::DrawerOpen.name(), &obs()).unwrap();
    let chunks: Vec<Vec<f32>> = (0..3)
        .map(|i| (0..20).map(|j| ((i * 20 + j) as f32 * 0.3).sin()).collect())
        .collect();
    let opts = dillo_model::EvalOptions {
        describe: dillo_model::DescribeWhich::All,
        ..Default::default()
    };
    let all = s
        .evaluate("drawer-open-v3", z.as_slice(), &chunks, &opts)
        .unwrap();
    let positive: Vec<bool> = all.iter().map(|p| p.positive).collect();
    let one = s
        .describe_candidates(
            "drawer-open-v3",
            z.as_slice(),
            &chunks[1..2],
            &positive[1..2],
            &opts,
        )
        .unwrap();
    assert_eq!(Some(&one[0]), all[1].description.as_ref());
    // and without the prompt cache the same verdicts and descriptions come out
    let off = s
        .evaluate(
            "drawer-open-v3",
            z.as_slice(),
            &chunks,
            &dillo_model::EvalOptions {
                prompt_cache: false,
                ..opts.clone()
            },
        )
        .unwrap();
    for (a, b) in all.iter().zip(&off) {
        assert!((a.p_positive - b.p_positive).abs() < 1e-5);
        assert_eq!(a.description, b.description);
    }
    assert!(s
        .describe_candidates("drawer-open-v3", z.as_slice(), &chunks, &[true], &opts)
        .is_err());
}

struct Collect(RecordWriter, usize);

impl EvalObserver for Collect {
    fn decision(&mut self, r: &DecisionRecord) -> Result<(), SteerError> {
        self.1 += 1;
        self.0.write(r)
    }
}

#[test]
fn paired_eval_records_every_decision_with_its_description() {
    let p = policy();
    let s = student(&p);
    let steerer = Steerer::new(SteerConfig {
        describe: Describe::Chosen,
        ..SteerConfig::default()
    })
    .unwrap();
    let variants = vec![TaskVariant::mt1(Task::DrawerOpen, 1042, 0).unwrap()];
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("records.jsonl");
    let mut obs = Collect(RecordWriter::create(&path).unwrap(), 0);
    let r = paired_eval(
        &p,
        &s,
        &steerer,
        Task::DrawerOpen,
        &variants,
        0,
        &[],
        &mut obs,
    )
    .unwrap();
    assert_eq!(obs.0.finish().unwrap(), r.decisions);
    let recs = read_records(&path).unwrap();
    assert_eq!(recs.len(), r.decisions);
    assert_eq!(r.descriptions, r.decisions);
    assert!(r.describe_ms.is_some());
    for (i, rec) in recs.iter().enumerate() {
        assert_eq!((rec.episode, rec.arm.as_str()), (0, "steered"));
        assert_eq!(rec.step, 5 * i, "decisions every k = 5 steps");
        assert_eq!(rec.decision.candidates.len(), 5);
        let described: Vec<usize> = (0..5)
            .filter(|&j| rec.decision.candidates[j].description.is_some())
            .collect();
        assert_eq!(described, vec![rec.decision.chosen]);
    }
    let md = r.to_markdown("tiny student", 5, 1);
    assert!(
        md.contains("descriptions (chosen)") && md.contains("McNemar"),
        "{md}"
    );
}

#[test]
fn the_mlp_critic_judges_without_descriptions() {
    let p = policy();
    let o = obs();
    let dz = p.encode(Task::DrawerOpen.name(), &o).unwrap().dim();
    let ex: Vec<Example> = (0..16)
        .map(|i| Example {
            task: "drawer-open-v3".into(),
            latent: (0..dz).map(|j| ((i * 3 + j) as f32).sin()).collect(),
            chunk: (0..20).map(|j| ((i + j) as f32).cos()).collect(),
            description: String::new(),
            positive: i % 2 == 0,
            episode_id: i as u64,
            decision_index: 0,
        })
        .collect();
    let (critic, _) = MlpCritic::train(
        &ex,
        &CriticConfig {
            epochs: 1,
            ..CriticConfig::default()
        },
    )
    .unwrap();
    assert!(!critic.describes());
    let steerer = Steerer::new(SteerConfig {
        describe: Describe::All,
        ..SteerConfig::default()
    })
    .unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let d = steerer
        .decide(&p, &critic, Task::DrawerOpen.name(), &o, &mut rng)
        .unwrap();
    assert!(d.candidates.iter().all(|c| c.description.is_none()));
    assert!(d.describe_ms.is_none());
}

#[test]
fn the_bench_measures_every_case_with_and_without_the_prompt_cache() {
    let p = policy();
    let s = student(&p);
    let cfg = StudentBenchConfig {
        n: 3,
        iters: 2,
        warmup: 1,
        ..StudentBenchConfig::default()
    };
    let mut seen = 0;
    let rows = bench_student(&s, &cfg, |_| seen += 1).unwrap();
    assert_eq!((rows.len(), seen), (6, 6));
    for r in &rows {
        assert!(r.p50_ms > 0.0 && r.p95_ms >= r.p50_ms && r.min_ms <= r.p50_ms);
        let want = match r.case {
            BenchCase::Verdicts => 0,
            BenchCase::VerdictsChosen => 1,
            BenchCase::VerdictsAll => 3,
        };
        assert_eq!(r.descriptions_per_decision, want, "{:?}", r.case);
    }
    assert!(bench_student(
        &s,
        &StudentBenchConfig {
            iters: 0,
            ..cfg.clone()
        },
        |_| {}
    )
    .is_err());
}
