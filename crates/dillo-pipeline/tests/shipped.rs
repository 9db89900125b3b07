//! Shipping a student and a policy in f16, then loading them back through the manifest.
use candle_core::{DType, Device};
use dillo_lm::hf::random_backbone;
use dillo_lm::GemmaConfig;
use dillo_model::student::EvalOptions;
use dillo_model::{Example, Normalizer, Student, StudentConfig};
use dillo_pipeline::demo::load_student;
use dillo_pipeline::manifest::{ship, verify, Provenance, ShipRequest};
use dillo_policy::sac::{SacNet, SacPolicy};
use dillo_policy::{checkpoint, Policy};
use dillo_sim::Task;

fn examples(latent: usize, chunk: usize) -> Vec<Example> {
    (0..4)
        .map(|i| Example {
            task: "drawer-open-v3".into(),
            latent: (0..latent)
                .map(|j| ((i * 7 + j) as f32 * 0.37).sin())
                .collect(),
            chunk: (0..chunk)
                .map(|j| ((i * 3 + j) as f32 * 0.91).cos())
                .collect(),
            description: ["arm goes left", "arm stays"][i % 2].into(),
            positive: i % 2 == 0,
            episode_id: i as u64,
            decision_index: 0,
        })
        .collect()
}

fn tiny_backbone() -> dillo_lm::Backbone {
    random_backbone(&GemmaConfig::tiny(), 7, DType::F32, &Device::Cpu).unwrap()
}

fn policy(hidden: usize) -> SacPolicy {
    let net = SacNet {
        obs_dim: 39,
        action_dim: 4,
        k: 5,
        hidden,
    };
    SacPolicy::new(Task::DrawerOpen.name(), net, 3, &Device::Cpu).unwrap()
}

#[test]
fn a_shipped_f16_student_loads_and_predicts_like_the_original() {
    let root = tempfile::tempdir().unwrap();
    let p = policy(16);
    p.save(&root.path().join("policy")).unwrap();
    let ex = examples(p.latent_dim(), 20);
    let bb = tiny_backbone();
    let vocab = Student::description_vocab(&bb, ex.iter().map(|e| e.description.clone()));
    let cfg = StudentConfig {
        lora_r: 4,
        ..StudentConfig::default()
    };
    let s = Student::new(bb, cfg, Normalizer::fit(&ex).unwrap(), vocab).unwrap();
    s.save(&root.path().join("student"), serde_json::json!({}))
        .unwrap();

    let out = root.path().join("shipped");
    ship(
        &ShipRequest {
            task: "drawer-open-v3".into(),
            policy_dir: root.path().join("policy"),
            student: Some((root.path().join("student"), Provenance::default())),
            policy: Provenance::default(),
        },
        &out,
    )
    .unwrap();
    verify(&out).unwrap();

    let shipped_policy = checkpoint::load_any(&out.join("policy"), &Device::Cpu).unwrap();
    assert_eq!(shipped_policy.latent_dim(), p.latent_dim());
    // The student's backbone identity (no file: a random model) and shapes are checked at load.
    let meta = Student::read_meta(&out.join("student")).unwrap();
    assert_eq!(meta.latent_dim, 16);
    let shipped = Student::load(&out.join("student"), tiny_backbone()).unwrap();
    let chunks: Vec<Vec<f32>> = ex.iter().map(|e| e.chunk.clone()).collect();
    let a = s
        .evaluate(
            "drawer-open-v3",
            &ex[0].latent,
            &chunks,
            &EvalOptions::default(),
        )
        .unwrap();
    let b = shipped
        .evaluate(
            "drawer-open-v3",
            &ex[0].latent,
            &chunks,
            &EvalOptions::default(),
        )
        .unwrap();
    for (x, y) in a.iter().zip(&b) {
        assert!(
            (x.p_positive - y.p_positive).abs() < 2e-2,
            "f16 weights changed p from {} to {}",
            x.p_positive,
            y.p_positive
        );
    }

    // A policy whose latent the student was not trained on is refused by name.
    let other = policy(24);
    let e = load_student(&out.join("student"), &other)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("D_z=16") && e.contains("D_z=24"), "{e}");
}

/// Copy `from` (a folder of plain files and folders) to `to`.
fn copy_tree(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dst = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_tree(&e.path(), &dst);
        } else {
            std::fs::copy(e.path(), dst).unwrap();
        }
    }
}

#[test]
fn a_critic_ships_with_its_steering_n_and_a_broken_one_changes_nothing() {
    let repo = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let root = tempfile::tempdir().unwrap();
    let shipped = root.path().join("drawer-open-v3");
    copy_tree(&repo.join("shipped/drawer-open-v3"), &shipped);
    let critic_dir = repo.join("shipped/drawer-open-v3/critic");
    let provenance = || Provenance {
        command: "test".into(),
        commit: "test".into(),
        data: "test".into(),
        wall_s: 0.0,
        source: critic_dir.display().to_string(),
    };
    let m = dillo_pipeline::manifest::ship_critic(&shipped, &critic_dir, Some(7), provenance())
        .unwrap();
    assert!(m.files.keys().any(|k| k.starts_with("critic/")));
    let shipped_critic = dillo_model::critic::MlpCritic::load(&shipped.join("critic")).unwrap();
    assert_eq!(shipped_critic.steer_candidates(), Some(7));
    assert!(!shipped.join("critic.tmp").exists());
    verify(&shipped).unwrap();

    // A folder that is no critic is refused before anything changes.
    let before = std::fs::read(shipped.join("MANIFEST.json")).unwrap();
    let broken = root.path().join("broken");
    std::fs::create_dir_all(&broken).unwrap();
    std::fs::write(broken.join("config.json"), "{").unwrap();
    assert!(dillo_pipeline::manifest::ship_critic(&shipped, &broken, None, provenance()).is_err());
    assert_eq!(
        std::fs::read(shipped.join("MANIFEST.json")).unwrap(),
        before
    );
    verify(&shipped).unwrap();
    // N = 0 is refused too.
    assert!(
        dillo_pipeline::manifest::ship_critic(&shipped, &critic_dir, Some(0), provenance())
            .is_err()
    );
    verify(&shipped).unwrap();
}

/// A shipped LIBERO ACT (`shipped/<folder>`, measured in `results/libero/act-notes.md`)
/// verifies, loads without LIBERO, and proposes chunks of its declared shape for every task it
/// lists; a task of another suite is refused.
fn check_shipped_libero_policy(folder: &str, suite: &str, tasks: usize, other_task: &str) {
    let dir = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../shipped")
        .join(folder);
    let m = verify(&dir).unwrap();
    assert_eq!(m.task, suite);
    assert!(
        m.policy.data.starts_with("imitation of"),
        "{}",
        m.policy.data
    );
    let policy = checkpoint::load_any(&dir.join("policy"), &Device::Cpu).unwrap();
    let meta = policy.meta().clone();
    assert_eq!(meta.tasks.len(), tasks);
    let prefix = format!("{suite}/");
    assert!(meta.tasks.iter().all(|t| t.starts_with(&prefix)));
    let obs = vec![0.0; meta.obs_dim];
    let mut rng = dillo_policy::decision_rng(7, 0, 0);
    for task in &meta.tasks {
        let z = policy.encode(task, &obs).unwrap();
        let chunks = policy.propose(&z, task, &obs, 2, &mut rng).unwrap();
        assert_eq!(chunks.len(), 2);
        assert_eq!(chunks[0].as_slice().len(), meta.k * meta.action_dim);
        assert!(chunks[0].as_slice().iter().all(|x| x.is_finite()));
    }
    assert!(policy.encode(other_task, &obs).is_err());
}

/// The shipped LIBERO-Object ACT (`shipped/libero-object`).
#[test]
fn the_shipped_libero_object_policy_verifies_and_loads() {
    check_shipped_libero_policy(
        "libero-object",
        "libero_object",
        10,
        "libero_spatial/pick_up_x",
    );
}

/// The shipped LIBERO-Spatial ACT (`shipped/libero-spatial`): 9 of the suite's 10 tasks, since
/// the expert recorded no demonstration of the bowl on the stove.
#[test]
fn the_shipped_libero_spatial_policy_verifies_and_loads() {
    check_shipped_libero_policy(
        "libero-spatial",
        "libero_spatial",
        9,
        "libero_object/pick_up_x",
    );
}

#[test]
fn the_shipped_libero_goal_policy_verifies_and_loads() {
    check_shipped_libero_policy("libero-goal", "libero_goal", 10, "libero_spatial/pick_up_x");
}

#[test]
fn a_group_trained_student_ships_with_its_record_and_others_are_refused() {
    use dillo_pipeline::counterfactual::{GroupStudentRecord, GROUP_STUDENT_DATA};
    let repo = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let root = tempfile::tempdir().unwrap();
    let shipped = root.path().join("drawer-open-v3");
    copy_tree(&repo.join("shipped/drawer-open-v3"), &shipped);
    let before = std::fs::read(shipped.join("MANIFEST.json")).unwrap();

    // The shipped student was trained by `dillo train`: not a group-trained one.
    let e = dillo_pipeline::manifest::ship_student(
        &shipped,
        &repo.join("shipped/drawer-open-v3/student"),
        "test".into(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("train-student"), "{e}");
    assert_eq!(
        std::fs::read(shipped.join("MANIFEST.json")).unwrap(),
        before
    );

    // The same weights with a group-training record, and a log that must not ship.
    let student = root.path().join("group-student");
    copy_tree(&repo.join("shipped/drawer-open-v3/student"), &student);
    let record = GroupStudentRecord {
        trained_on: GROUP_STUDENT_DATA.into(),
        groups: vec!["runs/cf/train-42".into()],
        states: 3372,
        start: "fresh".into(),
        epochs: 5,
        lr: 1e-3,
        rank_weight: 1.0,
        q_weight: 1.0,
        discount: 1.0,
        wall_s: 12.5,
    };
    let write_config = |latent_dim: usize| {
        let path = repo.join("shipped/drawer-open-v3/student/config.json");
        let mut config: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        config["provenance"] = serde_json::to_value(&record).unwrap();
        config["latent_dim"] = latent_dim.into();
        std::fs::write(student.join("config.json"), config.to_string()).unwrap();
    };
    write_config(256);
    std::fs::write(student.join("train_log.jsonl"), "{}\n").unwrap();
    let m = dillo_pipeline::manifest::ship_student(&shipped, &student, "train it".into()).unwrap();
    let p = m.student.as_ref().unwrap();
    assert_eq!(p.command, "train it");
    assert_eq!(p.wall_s, 12.5);
    assert!(
        p.data.contains("3372 states") && p.data.contains("runs/cf/train-42"),
        "{}",
        p.data
    );
    assert!(!shipped.join("student/train_log.jsonl").exists());
    assert!(!shipped.join("student.tmp").exists());
    verify(&shipped).unwrap();
    let meta = Student::read_meta(&shipped.join("student")).unwrap();
    assert_eq!(
        GroupStudentRecord::of(&meta.provenance),
        Some(record.clone())
    );

    // A student for another latent size is refused by name, and nothing changes.
    let shipped_manifest = std::fs::read(shipped.join("MANIFEST.json")).unwrap();
    write_config(128);
    let e = dillo_pipeline::manifest::ship_student(&shipped, &student, "x".into())
        .unwrap_err()
        .to_string();
    assert!(e.contains("D_z=128") && e.contains("D_z=256"), "{e}");
    assert_eq!(
        std::fs::read(shipped.join("MANIFEST.json")).unwrap(),
        shipped_manifest
    );
    verify(&shipped).unwrap();
}
