//! The LIBERO pipeline's stages end to end on `bridges/toy_env.py` (a point mass that must reach a
//! goal, served over the same bridge protocol as LIBERO): demonstrations -> ACT trained with
//! evaluation through the bridge -> success per task -> a decision-step dataset (resumable) ->
//! paired steering.
use std::path::PathBuf;
use std::time::Duration;

use dillo_bridge::demos::{self, DemoConfig};
use dillo_bridge::{BridgeCommand, BridgePool};
use dillo_data::annotations::{annotation_shard_path, write_annotations};
use dillo_data::{Annotation, AnnotationStatus, PredictionRow, Verdict};
use dillo_libero::report::{build, to_markdown, ReportInputs, SuiteSuccess};
use dillo_libero::rollout::{evaluate, success_by_task, CheckpointEval, EvalFile, RolloutSettings};
use dillo_libero::suites::plan;
use dillo_libero::{act, collect, steer};
use dillo_policy::act::{ActConfig, ActNet};
use dillo_policy::sac::PolicyTrainConfig;
use dillo_policy::{checkpoint, Device};
use dillo_steer::{Judge, Prediction, SteerConfig, SteerError, Steerer};

fn toy_pool(n: usize) -> BridgePool {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../bridges/toy_env.py");
    let mut c = BridgeCommand::new("python3", &[script.to_str().unwrap()]);
    c.startup_timeout = Duration::from_secs(30);
    c.timeout = Duration::from_secs(10);
    BridgePool::spawn(&c, n, None).unwrap()
}

fn tasks() -> Vec<String> {
    vec!["reach-far".into(), "reach-near".into()]
}

fn act_config() -> ActConfig {
    ActConfig {
        net: ActNet {
            embed: 16,
            heads: 2,
            enc_layers: 1,
            dec_layers: 1,
            ff: 32,
            chunk: 5,
            modes: 2,
            tasks: tasks(),
            obs_dim: 4,
            action_dim: 2,
            tokens: vec![(0, 2), (2, 4)],
            obs_norm: None,
            rel: Vec::new(),
        },
        updates: 40,
        batch_size: 32,
        lr: 3e-3,
        warmup_updates: 5,
        ..ActConfig::default()
    }
}

/// Accepts every candidate: with one candidate per decision the steered arm is the base arm.
struct AcceptAll;

impl Judge for AcceptAll {
    fn judge(
        &self,
        _: &str,
        _: &[f32],
        chunks: &[Vec<f32>],
    ) -> Result<Vec<Prediction>, SteerError> {
        Ok(chunks
            .iter()
            .map(|_| Prediction {
                positive: true,
                p_positive: 1.0,
                description: None,
            })
            .collect())
    }
}

#[test]
fn demonstrations_train_act_which_is_evaluated_collected_and_steered_through_the_bridge() {
    dillo_policy::set_threads(Some(1));
    let dir = tempfile::tempdir().unwrap();
    let mut pool = toy_pool(2);

    // scripted demonstrations, as `dillo bridge demos` records them
    let demo_cfg = DemoConfig {
        tasks: tasks(),
        episodes_per_task: 4,
        ..DemoConfig::default()
    };
    let episodes = demos::record(&mut pool, &demo_cfg, |_| {}).unwrap();
    let hello = pool.envs_mut()[0].hello().clone();
    let demo_dir = dir.path().join("demos");
    demos::save(&demo_dir, &hello, &demo_cfg, &episodes, "test").unwrap();

    // ACT from them; a network that does not fit the demonstrations is refused by name
    let mut cfg = act_config();
    let (demo_set, index) = act::load_demos(&demo_dir, &cfg).unwrap();
    cfg.net.obs_norm = demo_set.feature_normalization(&cfg.net);
    let (mean, std) = cfg.net.obs_norm.clone().unwrap();
    assert!(mean.len() == 4 && std.iter().all(|&s| s > 0.0));
    assert_eq!(act::demo_tasks(&index), tasks());
    assert_eq!(demo_set.episodes, 8, "the expert solves every toy episode");
    let mut wrong = act_config();
    wrong.net.action_dim = 7;
    let e = act::load_demos(&demo_dir, &wrong).unwrap_err().to_string();
    assert!(
        e.contains("2-value actions") && e.contains("takes 4 and 7"),
        "{e}"
    );
    // `dillo libero train-act`'s preparation sizes LIBERO's network (24 / 7 values), which the
    // toy's demonstrations do not fit; bad settings are refused before the folder is read
    let e = act::prepare_training(&demo_dir, &act::TrainOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("2-value actions"), "{e}");
    let zero = act::TrainOptions {
        updates: 0,
        ..Default::default()
    };
    let e = act::prepare_training(&dir.path().join("absent"), &zero)
        .unwrap_err()
        .to_string();
    assert!(e.contains("at least one update"), "{e}");

    let run = dir.path().join("act");
    let tc = PolicyTrainConfig {
        out: run.clone(),
        eval_every: 20,
        eval_episodes: 1,
        final_eval_episodes: 2,
        thresholds: vec![],
        resume_every: 20,
        progress: false,
        ..PolicyTrainConfig::default()
    };
    let per_task = act::train(&mut pool, cfg, &tc, &demo_set, true, &Device::Cpu).unwrap();
    assert_eq!(per_task.len(), 2);
    assert!(per_task.iter().all(|(_, s)| s.episodes == 2));
    let evals = std::fs::read_to_string(run.join("evals.jsonl")).unwrap();
    assert_eq!(evals.lines().count(), 2, "evaluated at updates 20 and 40");
    let policy = checkpoint::load_any(&run.join("final"), &Device::Cpu).unwrap();
    assert_eq!(policy.meta().tasks, tasks());
    assert_eq!((policy.meta().obs_dim, policy.meta().action_dim), (4, 2));
    assert!(
        policy.meta().net.get("obs_norm").is_some(),
        "the normalisation is saved"
    );

    // evaluation: the same outcomes whatever the number of processes
    let episodes = plan(&tasks(), 10, 2).unwrap();
    let settings = RolloutSettings::default();
    let two = evaluate(&mut pool, policy.as_ref(), &episodes, &settings, |_| {}).unwrap();
    let mut single = toy_pool(1);
    let one = evaluate(&mut single, policy.as_ref(), &episodes, &settings, |_| {}).unwrap();
    assert_eq!(one, two);
    assert_eq!(two[2].task, "reach-near");
    let (by_task, pooled) = success_by_task(&two, 0.0);
    assert_eq!(by_task.len(), 2);
    assert_eq!(pooled.episodes, 4);

    // collection into a dataset; a second run finds every shard written
    let data = dir.path().join("data");
    let ccfg = collect::CollectConfig {
        episodes_per_task: 2,
        obs_noise: vec![0.0, 0.05],
        ..collect::CollectConfig::new(vec![run.join("final")], tasks())
    };
    let r = collect::collect(&mut pool, &ccfg, &data, |_| {}).unwrap();
    assert_eq!((r.units_written, r.episodes), (4, 8));
    let ds = dillo_data::Dataset::open(&data).unwrap();
    let rows = ds.read_all().unwrap();
    assert_eq!(rows.len(), r.tuples);
    assert!(rows
        .iter()
        .all(|s| s.chunk.len() == 5 * 2 && s.latent.len() == 16));
    assert!(rows.iter().any(|s| s.task == "reach-near"));
    assert!(
        rows.iter().all(|s| s.states.hand.len() == 3 * 6),
        "k + 1 states per chunk"
    );
    let again = collect::collect(&mut pool, &ccfg, &data, |_| {}).unwrap();
    assert_eq!((again.units_written, again.units_skipped), (0, 4));
    let mut other = ccfg.clone();
    other.seed = 9;
    let e = collect::collect(&mut pool, &other, &data, |_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("another configuration"), "{e}");

    // paired steering: one candidate that is always accepted reproduces the base arm
    let steerer = Steerer::new(SteerConfig {
        n: 1,
        ..SteerConfig::default()
    })
    .unwrap();
    let pairs = steer::paired(
        &mut pool,
        policy.as_ref(),
        &AcceptAll,
        &steerer,
        &episodes,
        3,
        &["deterministic".to_string(), "medoid".to_string()],
        |_| {},
    )
    .unwrap();
    assert_eq!(pairs.len(), 4);
    // the controls ran on the same episodes: with one candidate the medoid is the base arm
    for p in &pairs {
        assert_eq!(p.controls["medoid"].success, p.base_success, "{p:?}");
        assert!(p.controls.contains_key("deterministic"));
    }
    for p in &pairs {
        assert_eq!(p.base_success, p.steered_success, "{p:?}");
        assert_eq!(p.base_steps, p.steered_steps, "{p:?}");
        assert!(!p.decisions.is_empty());
    }
    let reports = steer::reports_by_suite(&steerer, &pairs);
    assert_eq!(
        reports.iter().map(|r| r.task.as_str()).collect::<Vec<_>>(),
        ["reach-far", "reach-near", "all"]
    );
    assert_eq!(reports[2].base.episodes, 4);
    assert_eq!(reports[2].steered_only + reports[2].base_only, 0);
    assert_eq!(reports[2].controls["medoid"].arm.episodes, 4);
    let unknown = steer::paired(
        &mut pool,
        policy.as_ref(),
        &AcceptAll,
        &steerer,
        &episodes,
        3,
        &["oracle".to_string()],
        |_| {},
    );
    assert!(unknown
        .unwrap_err()
        .to_string()
        .contains("unknown control 'oracle'"));

    // the report reads what the stages wrote: evaluation and steering files, the demonstrations,
    // the dataset with its annotations, a predictions table
    let eval_path = dir.path().join("eval.json");
    let eval_file = EvalFile {
        command: "test".into(),
        first_init: 10,
        episodes_per_task: 2,
        settings,
        results: vec![CheckpointEval {
            policy: run.join("final"),
            label: "final".into(),
            train_updates: 40,
            pooled,
            per_suite: vec![],
            per_task: by_task,
            episodes: two.clone(),
            wall_s: 0.0,
        }],
    };
    std::fs::write(&eval_path, serde_json::to_string(&eval_file).unwrap()).unwrap();
    let steer_path = dir.path().join("steer.json");
    let steer_file = steer::SteerFile {
        command: "test".into(),
        judge: "accept-all".into(),
        policy: run.join("final"),
        first_init: 10,
        episodes_per_task: 2,
        steer: steerer.config.clone(),
        reports,
        pairs,
    };
    std::fs::write(&steer_path, serde_json::to_string(&steer_file).unwrap()).unwrap();
    // teacher verdicts: Positive on even decision indices; the method says Positive everywhere
    let mut preds = Vec::new();
    for shard in &ds.info().shards {
        let rows = ds.read_shard(shard).unwrap();
        let ann: Vec<Annotation> = rows
            .iter()
            .map(|s| Annotation {
                episode_id: s.episode_id,
                decision_index: s.decision_index,
                description: "The arm moves.".into(),
                verdict: if s.decision_index % 2 == 0 {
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
        write_annotations(&annotation_shard_path(&ds, "geometric", shard), &ann).unwrap();
        preds.extend(rows.iter().map(|s| PredictionRow {
            episode_id: s.episode_id,
            decision_index: s.decision_index,
            method: "always-positive".into(),
            positive: Some(true),
            p_positive: Some(0.9),
            description: None,
        }));
    }
    let pred_path = dir.path().join("preds.parquet");
    dillo_data::write_predictions(&pred_path, &preds).unwrap();
    let report = build(&ReportInputs {
        demos: Some(demo_dir),
        act_run: Some(run.clone()),
        act_eval: vec![eval_path],
        data: Some(data.clone()),
        annotations: "geometric".into(),
        predictions: vec![pred_path],
        steer: vec![steer_path],
        bench: None,
        ..ReportInputs::default()
    })
    .unwrap();
    let all = |v: &[SuiteSuccess]| v.iter().find(|s| s.suite == "all").unwrap().success;
    assert_eq!(
        (
            all(&report.experts).successes,
            all(&report.experts).episodes
        ),
        (8, 8)
    );
    assert_eq!(all(&report.act[0].suites).episodes, 4);
    let steps: Vec<u64> = report
        .act_training
        .iter()
        .map(|a| a.train_updates)
        .collect();
    assert_eq!(steps, [20, 40]);
    assert_eq!(
        all(&report.act_training[0].suites).episodes,
        2,
        "1 episode per task"
    );
    let data_all = report.data.iter().find(|d| d.suite == "all").unwrap();
    assert_eq!(data_all.tuples, rows.len());
    let even = rows.iter().filter(|s| s.decision_index % 2 == 0).count();
    assert!((data_all.positive_share - even as f64 / rows.len() as f64).abs() < 1e-12);
    let v = report
        .verdicts
        .iter()
        .find(|v| v.suite == "all" && v.method == "always-positive")
        .unwrap();
    assert_eq!(v.n as usize, rows.len());
    assert!((v.accuracy.unwrap() - data_all.positive_share).abs() < 1e-12);
    assert_eq!(report.steering.len(), 3);
    assert_eq!(
        report.collected_success.len(),
        1,
        "one checkpoint collected"
    );
    let (policy_id, rates) = &report.collected_success[0];
    assert!(policy_id.ends_with("final"), "{policy_id}");
    assert_eq!(all(rates).episodes, r.episodes);
    assert_eq!(all(rates).successes, r.successes);
    let md = to_markdown(&report);
    for heading in [
        "## Scripted experts",
        "## ACT per checkpoint",
        "## ACT while it trained",
        "## Collected decision steps",
        "## ACT per checkpoint, on the collection's episodes",
        "## Verdicts against the teacher",
        "## Steering",
        "| reach-far |",
    ] {
        assert!(md.contains(heading), "{heading} missing from\n{md}");
    }
}
