//! Baseline runs on a small synthetic dataset: prompts from the right split, resumption, the
//! predictions table, and the real (tiny random) backbone end to end.
use std::cell::RefCell;
use std::path::Path;

use dillo_baselines::run::{load_baseline_data, prompt_for, run_method, BaselineConfig};
use dillo_baselines::{BackboneDescriber, BaselineError, Describer, Method};
use dillo_data::annotations::{annotation_shard_path, write_annotations};
use dillo_data::predictions::read_predictions;
use dillo_data::{
    Annotation, AnnotationStatus, ChunkStates, Dataset, DatasetWriter, DecisionStep, Dims, Split,
    SplitBy, SplitConfig, Splits, Verdict,
};
use serde_json::{json, Value};

const DIMS: Dims = Dims {
    latent: 2,
    chunk_len: 2,
    action_dim: 1,
    obs: 3,
};

fn row(episode: u64, decision: u32) -> DecisionStep {
    let n = DIMS.chunk_len + 1;
    let e = episode as f64 * 0.01;
    let lin = |len: usize, base: f64| (0..len).map(|i| base + i as f64 * 0.001).collect();
    DecisionStep {
        episode_id: episode,
        decision_index: decision,
        env_step: decision * 2,
        task: "drawer-open-v3".into(),
        variant_index: 0,
        variant_seed: 0,
        policy_id: "p".into(),
        obs_noise: 0.0,
        latent: vec![0.0; 2],
        chunk: vec![0.0; 2],
        obs_t: vec![0.0; 3],
        obs_tk: vec![0.0; 3],
        goal: [0.0, 0.539, 0.09],
        states: ChunkStates {
            hand: lin(3 * n, e + decision as f64 * 0.1),
            tcp: lin(3 * n, 0.0),
            gripper: vec![1.0, 0.9, 0.8],
            object_pos: lin(3 * n, 0.5),
            object_quat: vec![1.0; 4 * n],
            touching: vec![false; n],
            obj_to_target: vec![0.1; n],
        },
        steps_executed: 2,
        chunk_reward: 0.0,
        chunk_success: false,
        episode_success: false,
        episode_success_step: -1,
        episode_length: 10,
    }
}

/// 6 episodes x 3 decisions; episodes 4 and 5 are test; episode 5's decision 2 has a failed annotation.
fn dataset(dir: &Path) -> Dataset {
    let mut w = DatasetWriter::create_or_resume(dir, DIMS, json!({})).unwrap();
    let rows: Vec<DecisionStep> = (0..6)
        .flat_map(|e| (0..3).map(move |d| row(e, d)))
        .collect();
    w.write_shard(0, &rows).unwrap();
    let ds = w.finish().unwrap();
    let ann: Vec<Annotation> = rows
        .iter()
        .map(|r| {
            let failed = r.episode_id == 5 && r.decision_index == 2;
            Annotation {
                episode_id: r.episode_id,
                decision_index: r.decision_index,
                description: format!("Teacher says e{} d{}.", r.episode_id, r.decision_index),
                verdict: Verdict::Positive,
                teacher: "t".into(),
                status: if failed {
                    AnnotationStatus::Failed
                } else {
                    AnnotationStatus::Ok
                },
                attempts: 1,
                error: String::new(),
            }
        })
        .collect();
    let shard = ds.info().shards[0].clone();
    write_annotations(&annotation_shard_path(&ds, "geometric", &shard), &ann).unwrap();
    let splits = Splits {
        config: SplitConfig {
            by: SplitBy::Episode,
            test_fraction: 0.3,
            seed: 0,
        },
        test_episodes: [4u64, 5].into_iter().collect(),
        test_variants: Default::default(),
        basis: None,
    };
    std::fs::write(
        dir.join("meta/splits.json"),
        serde_json::to_string(&splits).unwrap(),
    )
    .unwrap();
    Dataset::open(dir).unwrap()
}

/// Echoes a fixed text and records the prompts; fails after `fail_after` calls (a "killed" run).
struct Stub {
    prompts: RefCell<Vec<String>>,
    fail_after: usize,
}

impl Describer for Stub {
    fn id(&self) -> String {
        "stub".into()
    }
    fn settings(&self) -> Value {
        json!({})
    }
    fn describe(&self, prompt: &str) -> Result<Option<String>, BaselineError> {
        let mut p = self.prompts.borrow_mut();
        if p.len() >= self.fail_after {
            return Err(BaselineError::Config("killed".into()));
        }
        p.push(prompt.to_string());
        Ok((p.len() % 2 == 1).then(|| format!("The gripper moves {}.", p.len())))
    }
}

#[test]
fn examples_come_from_the_split_and_demos_from_train() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dataset(dir.path());
    let data = load_baseline_data(&ds, "geometric", Split::Test).unwrap();
    let keys: Vec<(u64, u32)> = data
        .examples
        .iter()
        .map(|e| (e.episode_id, e.decision_index))
        .collect();
    assert_eq!(keys, vec![(4, 0), (4, 1), (4, 2), (5, 0), (5, 1)]);
    assert_eq!(data.train_by_task["drawer-open-v3"].len(), 12);
    let ex = &data.examples[0];
    let fs = prompt_for(&data, ex, Method::Fs, 7).unwrap();
    let cap = prompt_for(&data, ex, Method::Cap, 7).unwrap();
    assert_eq!(fs.matches("Teacher says e").count(), 3);
    for e in 4..6 {
        assert!(
            !fs.contains(&format!("Teacher says e{e} ")),
            "test leaked: {fs}"
        );
    }
    // FS and CAP share their demonstrations; the seed changes them (most likely)
    let demos = |p: &str| -> Vec<String> {
        p.lines()
            .filter(|l| l.starts_with("- Description:"))
            .map(String::from)
            .collect()
    };
    assert_eq!(demos(&fs), demos(&cap));
    assert_eq!(
        demos(&fs),
        demos(&prompt_for(&data, ex, Method::Fs, 7).unwrap())
    );
    // CAP's input line holds the true o_{t+k}: hand at instant 2 of episode 4, decision 0
    assert!(
        cap.contains("- Oracular Info Gripper: [0.046, 0.047, 0.048, 0.800]"),
        "{cap}"
    );
    assert!(fs.contains("- Obs 1 Gripper: [0.040, 0.041, 0.042, 1.000]"));
    assert!(load_baseline_data(&ds, "nope", Split::Test).is_err());
}

#[test]
fn runs_resume_and_write_predictions() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dataset(dir.path());
    let data = load_baseline_data(&ds, "geometric", Split::Test).unwrap();
    let out = dir.path().join("out");
    let cfg = BaselineConfig::default();
    let killed = Stub {
        prompts: RefCell::new(Vec::new()),
        fail_after: 2,
    };
    let err = run_method(&data, Method::Fs, &killed, &cfg, &out, |_, _| {}).unwrap_err();
    assert!(err.to_string().contains("killed"));
    // a torn line from the kill is dropped on resume
    let partial = out.join("fs.partial.jsonl");
    let mut text = std::fs::read_to_string(&partial).unwrap();
    assert_eq!(text.lines().count(), 2);
    text.push_str("{\"episode_id\": 5, \"decisi");
    std::fs::write(&partial, text).unwrap();

    let stub = Stub {
        prompts: RefCell::new(Vec::new()),
        fail_after: usize::MAX,
    };
    let mut seen = Vec::new();
    let rep = run_method(&data, Method::Fs, &stub, &cfg, &out, |d, t| {
        seen.push((d, t))
    })
    .unwrap();
    assert_eq!((rep.examples, rep.resumed, rep.generated), (5, 2, 3));
    assert_eq!(seen.last(), Some(&(5, 5)));
    assert_eq!(stub.prompts.borrow().len(), 3);
    let rows = read_predictions(&rep.predictions).unwrap();
    assert_eq!(rows.len(), 5);
    assert!(rows
        .iter()
        .all(|r| r.method == "fs" && r.positive.is_none() && r.p_positive.is_none()));
    assert_eq!(rows[0].description.as_deref(), Some("The gripper moves 1."));
    assert_eq!(rows[1].description, None);
    assert_eq!(
        rep.empty,
        rows.iter().filter(|r| r.description.is_none()).count()
    );
    assert!(out.join("fs.prompt.txt").is_file());

    // a finished run is not paid again; --limit caps it
    let again = Stub {
        prompts: RefCell::new(Vec::new()),
        fail_after: 0,
    };
    let small = BaselineConfig {
        limit: 2,
        ..cfg.clone()
    };
    let rep = run_method(&data, Method::Fs, &again, &small, &out, |_, _| {}).unwrap();
    assert_eq!((rep.examples, rep.generated), (2, 0));
    // other settings in the same folder are refused
    let other = BaselineConfig { seed: 9, ..cfg };
    let err = run_method(&data, Method::Fs, &again, &other, &out, |_, _| {}).unwrap_err();
    assert!(err.to_string().contains("other settings"), "{err}");
}

#[test]
fn the_tiny_backbone_runs_all_methods() {
    dillo_lm::set_threads(1);
    let mut cfg = dillo_lm::GemmaConfig::tiny();
    cfg.max_position_embeddings = 8192;
    let bb = dillo_lm::hf::random_backbone(
        &cfg,
        3,
        dillo_lm::candle_core::DType::F32,
        &dillo_lm::candle_core::Device::Cpu,
    )
    .unwrap();
    let mut describer = BackboneDescriber::new(&bb, false);
    describer.gen.max_new_tokens = 8;
    let dir = tempfile::tempdir().unwrap();
    let ds = dataset(dir.path());
    let data = load_baseline_data(&ds, "geometric", Split::Test).unwrap();
    let cfg = BaselineConfig {
        limit: 1,
        ..Default::default()
    };
    for m in Method::ALL {
        let rep = run_method(
            &data,
            m,
            &describer,
            &cfg,
            &dir.path().join("out"),
            |_, _| {},
        )
        .unwrap();
        assert_eq!(rep.examples, 1);
        assert_eq!(
            read_predictions(&rep.predictions).unwrap()[0].method,
            m.as_str()
        );
    }
    // the default 512-token context of GemmaConfig::tiny is too small: a clear error
    let small = dillo_lm::hf::random_backbone(
        &dillo_lm::GemmaConfig::tiny(),
        3,
        dillo_lm::candle_core::DType::F32,
        &dillo_lm::candle_core::Device::Cpu,
    )
    .unwrap();
    let err = BackboneDescriber::new(&small, true)
        .describe(&"x".repeat(600))
        .unwrap_err();
    assert!(
        err.to_string().contains("exceeds the model's context"),
        "{err}"
    );
}
