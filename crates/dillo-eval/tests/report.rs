//! A tiny dataset with teacher labels, three methods' predictions and a steering result, through
//! the whole report: metrics.json and report.md hold the hand-checkable numbers.
use std::collections::BTreeSet;
use std::path::Path;

use dillo_data::annotations::{annotation_shard_path, write_annotations};
use dillo_data::{
    write_predictions, Annotation, AnnotationStatus, ChunkStates, Dataset, DatasetWriter,
    DecisionStep, Dims, PredictionRow, Split, SplitBy, SplitConfig, Splits, Verdict,
};
use dillo_eval::{write_report, ReportMetrics, SteerSummary, Truth};

const DIMS: Dims = Dims {
    latent: 4,
    chunk_len: 5,
    action_dim: 4,
    obs: 39,
};
const EPISODES: u64 = 4;
const DECISIONS: u32 = 3;

/// The hand moves 0.05 m right toward a still object; nothing else moves.
fn row(episode: u64, decision: u32) -> DecisionStep {
    let n = DIMS.chunk_len + 1;
    let hand: Vec<f64> = (0..n).flat_map(|i| [0.01 * i as f64, 0.6, 0.2]).collect();
    DecisionStep {
        episode_id: episode,
        decision_index: decision,
        env_step: decision * DIMS.chunk_len as u32,
        task: "soccer-v3".into(),
        variant_index: episode as u32,
        variant_seed: 1,
        policy_id: "test".into(),
        obs_noise: 0.0,
        latent: vec![0.5; DIMS.latent],
        chunk: vec![0.1; DIMS.chunk_len * DIMS.action_dim],
        obs_t: vec![0.0; DIMS.obs],
        obs_tk: vec![0.0; DIMS.obs],
        goal: [0.3, 0.9, 0.2],
        states: ChunkStates {
            hand: hand.clone(),
            tcp: hand,
            gripper: vec![0.5; n],
            object_pos: (0..n).flat_map(|_| [0.3, 0.6, 0.2]).collect(),
            object_quat: (0..n).flat_map(|_| [1.0, 0.0, 0.0, 0.0]).collect(),
            touching: vec![false; n],
            obj_to_target: vec![0.3; n],
        },
        steps_executed: DIMS.chunk_len as u32,
        chunk_reward: 0.0,
        chunk_success: false,
        episode_success: episode % 2 == 0,
        episode_success_step: -1,
        episode_length: 100,
    }
}

/// Teacher: positive for even episodes and for decision 0 of odd ones.
fn teacher_positive(episode: u64, decision: u32) -> bool {
    episode % 2 == 0 || decision == 0
}

fn make_dataset(root: &Path) -> Dataset {
    let mut w = DatasetWriter::create_or_resume(root, DIMS, serde_json::json!({})).unwrap();
    let rows: Vec<DecisionStep> = (0..EPISODES)
        .flat_map(|e| (0..DECISIONS).map(move |d| row(e, d)))
        .collect();
    w.write_shard(0, &rows).unwrap();
    let ds = w.finish().unwrap();
    let ann: Vec<Annotation> = rows
        .iter()
        .map(|r| Annotation {
            episode_id: r.episode_id,
            decision_index: r.decision_index,
            description: "The gripper moves right toward the ball.".into(),
            verdict: if teacher_positive(r.episode_id, r.decision_index) {
                Verdict::Positive
            } else {
                Verdict::Negative
            },
            teacher: "test".into(),
            status: AnnotationStatus::Ok,
            attempts: 1,
            error: String::new(),
        })
        .collect();
    let shard = &ds.info().shards[0];
    write_annotations(&annotation_shard_path(&ds, "geometric", shard), &ann).unwrap();
    let splits = Splits {
        config: SplitConfig {
            by: SplitBy::Episode,
            test_fraction: 0.5,
            seed: 0,
        },
        test_episodes: BTreeSet::from([2, 3]),
        test_variants: BTreeSet::new(),
        basis: None,
    };
    std::fs::write(
        root.join("meta/splits.json"),
        serde_json::to_string(&splits).unwrap(),
    )
    .unwrap();
    ds
}

fn test_keys() -> Vec<(u64, u32)> {
    (2..EPISODES)
        .flat_map(|e| (0..DECISIONS).map(move |d| (e, d)))
        .collect()
}

fn predictions() -> Vec<PredictionRow> {
    let mut rows = Vec::new();
    for (e, d) in test_keys() {
        let truth = teacher_positive(e, d);
        // dillo: perfect verdicts and faithful descriptions
        rows.push(PredictionRow {
            episode_id: e,
            decision_index: d,
            method: "dillo".into(),
            positive: Some(truth),
            p_positive: Some(if truth { 0.9 } else { 0.1 }),
            description: Some("The gripper moves right.".into()),
        });
        // zs: a constant probability and a wrong direction
        rows.push(PredictionRow {
            episode_id: e,
            decision_index: d,
            method: "zs".into(),
            positive: Some(true),
            p_positive: Some(0.5),
            description: Some("The gripper moves left.".into()),
        });
        // cap: descriptions only
        rows.push(PredictionRow {
            episode_id: e,
            decision_index: d,
            method: "cap".into(),
            positive: None,
            p_positive: None,
            description: Some("The arm moves right and up.".into()),
        });
    }
    rows
}

const STEER: &str = r#"{"judge": "student", "report": {"task": "soccer-v3",
  "base": {"successes": 13, "episodes": 20, "rate": 0.65, "wilson_lo": 0.433, "wilson_hi": 0.819},
  "steered": {"successes": 16, "episodes": 20, "rate": 0.8, "wilson_lo": 0.584, "wilson_hi": 0.919},
  "steered_only": 4, "base_only": 1, "mcnemar_p": 0.375}}"#;

#[test]
fn report_of_a_perfect_a_constant_and_a_caption_only_method() {
    let dir = tempfile::tempdir().unwrap();
    let ds = make_dataset(&dir.path().join("data"));
    let preds_path = dir.path().join("preds.parquet");
    write_predictions(&preds_path, &predictions()).unwrap();
    let preds = dillo_data::read_predictions(&preds_path).unwrap();

    let truth = Truth::load(&ds, Some(Split::Test), Some("geometric")).unwrap();
    assert_eq!(truth.rows.len(), 6);
    let steer = SteerSummary::parse(STEER, "steer.json").unwrap();
    let mut m = ReportMetrics::compute(&truth, &preds, vec![steer]).unwrap();
    let out = dir.path().join("results");
    let files = write_report(&out, &mut m).unwrap();

    // metrics.json holds what was computed
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&files.metrics).unwrap()).unwrap();
    let back: ReportMetrics = serde_json::from_value(json.clone()).unwrap();
    assert_eq!(back, m);
    let names: Vec<&str> = m.methods.iter().map(|r| r.method.as_str()).collect();
    assert_eq!(names, ["dillo", "zs", "cap"], "paper order");
    assert_eq!((m.decision_steps, m.episodes), (6, 2));
    // test split: episode 2 all positive, episode 3 positive only at decision 0
    assert_eq!((m.teacher_labelled, m.teacher_positive), (6, 4));

    let dillo = m.methods[0].verdict.as_ref().unwrap();
    assert_eq!(dillo.accuracy, Some(1.0));
    assert_eq!(dillo.balanced_accuracy, Some(1.0));
    assert_eq!(dillo.roc_auc, Some(1.0));
    assert_eq!(dillo.negative.f1, Some(1.0));
    // p 0.9 for 4 positives, 0.1 for 2 negatives: ECE = (4 * 0.1 + 2 * 0.1) / 6
    assert!((dillo.ece.unwrap() - 0.1).abs() < 1e-12);
    let zs = m.methods[1].verdict.as_ref().unwrap();
    assert_eq!(zs.roc_auc, Some(0.5));
    assert!((zs.accuracy.unwrap() - 4.0 / 6.0).abs() < 1e-12);
    assert_eq!(zs.balanced_accuracy, Some(0.5));
    assert_eq!(zs.negative.recall, Some(0.0));
    assert_eq!(json["methods"][1]["verdict"]["roc_auc"], 0.5);
    assert!(m.methods[2].verdict.is_none(), "cap gives no verdicts");

    // fidelity: dillo's "right" is true and matches the teacher; zs's "left" is neither
    let f = m.methods[0].fidelity.as_ref().unwrap();
    assert_eq!(f.improved.t2o.overall, Some(1.0));
    assert_eq!(f.reference.t2o.overall, Some(1.0));
    assert_eq!(f.improved.t2t.as_ref().unwrap().overall, Some(1.0));
    let f = m.methods[1].fidelity.as_ref().unwrap();
    assert_eq!(f.improved.t2o.overall, Some(0.0));
    assert_eq!(f.improved.t2t.as_ref().unwrap().overall, Some(0.0));
    // cap: right (true), up (false: z static) -> 0.5 per example
    let f = m.methods[2].fidelity.as_ref().unwrap();
    assert_eq!(f.improved.t2o.mean_example, Some(0.5));
    // the teacher's own text: right + approaching, both true
    let t = m.teacher_fidelity.as_ref().unwrap();
    assert_eq!(t.improved.t2o.overall, Some(1.0));
    assert!(t.improved.t2t.is_none());

    // report.md
    let md = std::fs::read_to_string(&files.markdown).unwrap();
    assert!(md.starts_with("# dillo evaluation: soccer-v3"), "{md}");
    assert!(md.contains("| Task | Fidelity | g_parse | dillo | zs | cap | teacher |"));
    assert!(md.contains("| soccer-v3 | T2O | improved | 1.000 | 0.000 | 0.500 | 1.000 |"));
    assert!(md.contains("| soccer-v3 | T2T | reference | 1.000 | 0.000 | "));
    assert!(
        md.contains("| `robot.x` | 1.000 (6) | 1.000 (6) | 0.000 (6) |"),
        "{md}"
    );
    assert!(
        md.contains(
            "| dillo | 6 | 1.000 | 1.000 | 1.000 | 1.000 | 1.000 | 1.000 | 0.100 | 4 / 2 / 0 / 0 |"
        ),
        "{md}"
    );
    assert!(
        md.contains("| zs | 6 | 0.667 | 0.500 | – | 0.000 | – | 0.500 |"),
        "{md}"
    );
    assert!(md.contains("| [0.9, 1.0] | 4 | 0.900 | 1.000 |"));
    assert!(md.contains("| `robot.z` | – | – | – | – | 0.000 (6) | 0.000 (6) | – | – |"));
    assert!(md.contains(
        "| soccer-v3 | student | 20 | 65.0 % [43.3, 81.9] (13/20) | 80.0 % [58.4, 91.9] (16/20) | +15.0 | 4 / 1 | 0.375 |"
    ), "{md}");
    for plot in [
        "calibration.svg",
        "roc.svg",
        "t2o_slots.svg",
        "steering.svg",
    ] {
        let svg = std::fs::read_to_string(out.join(plot)).unwrap();
        assert!(svg.starts_with("<svg"), "{plot}");
        assert!(md.contains(&format!("]({plot})")), "{plot} linked");
    }
    assert_eq!(m.plots.len(), 4);
    // nothing but the report's files, no temporaries
    let mut listed: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    listed.sort();
    assert_eq!(
        listed,
        [
            "calibration.svg",
            "metrics.json",
            "report.md",
            "roc.svg",
            "steering.svg",
            "t2o_slots.svg"
        ]
    );
}

#[test]
fn mismatched_and_empty_inputs_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let ds = make_dataset(&dir.path().join("data"));
    let truth = Truth::load(&ds, Some(Split::Test), Some("geometric")).unwrap();

    let e = ReportMetrics::compute(&truth, &[], vec![])
        .unwrap_err()
        .to_string();
    assert!(e.contains("no predictions"), "{e}");

    // a train-split key
    let mut preds = predictions();
    preds.insert(
        3,
        PredictionRow {
            episode_id: 0,
            decision_index: 1,
            ..preds[0].clone()
        },
    );
    let e = ReportMetrics::compute(&truth, &preds, vec![])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("'dillo' for (episode 0, decision 1) is not a decision step of the test split"),
        "{e}"
    );

    let mut preds = predictions();
    preds.push(preds[0].clone());
    let e = ReportMetrics::compute(&truth, &preds, vec![])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("two predictions for (episode 2, decision 0)"),
        "{e}"
    );

    // no splits.json for a split; unknown annotation set
    std::fs::remove_file(ds.root().join("meta/splits.json")).unwrap();
    let e = Truth::load(&ds, Some(Split::Test), None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("dillo data split"), "{e}");
    let all = Truth::load(&ds, None, None).unwrap();
    assert_eq!(all.rows.len(), 12);
    assert!(all.rows.values().all(|r| r.teacher.is_none()));
    assert!(Truth::load(&ds, None, Some("nope")).is_err());

    // without teacher labels: fidelity T2O only, no verdicts
    let m = ReportMetrics::compute(&all, &predictions(), vec![]).unwrap();
    assert!(m.methods.iter().all(|r| r.verdict.is_none()));
    assert!(m.methods[0]
        .fidelity
        .as_ref()
        .unwrap()
        .improved
        .t2t
        .is_none());
    let md = dillo_eval::markdown::render(&m);
    assert!(md.contains("No method gave verdicts"), "{md}");
}
