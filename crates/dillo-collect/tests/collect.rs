//! Collection end to end with small untrained policies: shards, resumption, determinism, validation.
use std::path::{Path, PathBuf};

use dillo_collect::{collect, CollectConfig};
use dillo_data::{Dataset, SamplingMode};
use dillo_policy::sac::{SacNet, SacPolicy};
use dillo_policy::{Device, Policy};
use dillo_sim::Task;

fn tiny_policy(dir: &Path, name: &str, seed: u64, k: usize) -> PathBuf {
    let net = SacNet {
        obs_dim: 39,
        action_dim: 4,
        k,
        hidden: 16,
    };
    let p = SacPolicy::new(Task::DrawerOpen.name(), net, seed, &Device::Cpu).unwrap();
    let path = dir.join(name);
    p.save(&path).unwrap();
    path
}

fn config(policies: Vec<PathBuf>) -> CollectConfig {
    let mut cfg = CollectConfig::new(Task::DrawerOpen, policies, 3);
    cfg.obs_noise = vec![0.0, 0.05];
    cfg.episodes_per_shard = 2;
    cfg.sampling = SamplingMode::Authors {
        after_success: 2,
        failed_window: 4,
    };
    cfg.workers = 1;
    cfg
}

#[test]
fn collection_writes_a_valid_dataset_and_resumes_identically() {
    let tmp = tempfile::tempdir().unwrap();
    let a = tiny_policy(tmp.path(), "a", 1, 10);
    let b = tiny_policy(tmp.path(), "b", 2, 10);
    let cfg = config(vec![a, b]);
    // 2 policies x 2 noise levels x ceil(3 / 2) blocks
    assert_eq!(cfg.units().len(), 8);

    let full = tmp.path().join("full");
    let report = collect(&cfg, &full, |_| true).unwrap();
    assert_eq!(report.units_written, 8);
    assert_eq!(report.episodes, 12);
    let ds = Dataset::open(&full).unwrap();
    assert!(
        dillo_collect::stored_cameras(&ds).is_empty(),
        "collected without frames"
    );
    let rows = ds.read_all().unwrap();
    assert_eq!(rows.len(), ds.info().total_tuples);
    // Untrained policies fail: each episode contributes a window of 4 chunks.
    assert_eq!(rows.len(), 12 * 4);
    let r = &rows[0];
    assert_eq!(
        (r.latent.len(), r.chunk.len(), r.states.len()),
        (16, 40, 11)
    );
    assert_eq!(r.obs_t.len(), 39);
    // obs_tk of a decision is obs_t of the next one in the same episode.
    for w in rows.windows(2) {
        if w[0].episode_id == w[1].episode_id {
            assert_eq!(w[1].decision_index, w[0].decision_index + 1);
            assert_eq!(w[0].obs_tk, w[1].obs_t);
            assert_eq!(w[1].env_step, w[0].env_step + 10);
        }
    }
    assert!(rows.iter().any(|r| r.obs_noise == 0.05));
    assert!(ds.stats().unwrap().is_some());

    // A run stopped after 3 units (as if killed), then resumed, gives the same data.
    let resumed = tmp.path().join("resumed");
    let partial = collect(&cfg, &resumed, |p| p.done < 3).unwrap();
    assert!(
        partial.units_written >= 3 && partial.units_written < 8,
        "{partial:?}"
    );
    assert!(Dataset::open(&resumed).unwrap().stats().unwrap().is_none());
    let report = collect(&cfg, &resumed, |_| true).unwrap();
    assert_eq!(report.units_skipped, partial.units_written);
    assert_eq!(Dataset::open(&resumed).unwrap().read_all().unwrap(), rows);

    // Resuming with another plan is refused.
    let mut other = cfg.clone();
    other.episodes = 5;
    let err = collect(&other, &resumed, |_| true).unwrap_err().to_string();
    assert!(err.contains("another configuration"), "{err}");
}

#[test]
fn same_config_gives_the_same_rows() {
    let tmp = tempfile::tempdir().unwrap();
    let a = tiny_policy(tmp.path(), "a", 1, 10);
    let mut cfg = config(vec![a]);
    cfg.obs_noise = vec![0.01];
    cfg.workers = 2;
    let x = tmp.path().join("x");
    let y = tmp.path().join("y");
    collect(&cfg, &x, |_| true).unwrap();
    collect(&cfg, &y, |_| true).unwrap();
    let rx = Dataset::open(&x).unwrap().read_all().unwrap();
    let ry = Dataset::open(&y).unwrap().read_all().unwrap();
    assert_eq!(rx, ry);
}

#[test]
fn policies_of_different_shapes_or_tasks_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let a = tiny_policy(tmp.path(), "a", 1, 10);
    let b = tiny_policy(tmp.path(), "b", 2, 5);
    let err = collect(&config(vec![a.clone(), b]), &tmp.path().join("o"), |_| true)
        .unwrap_err()
        .to_string();
    assert!(err.contains("one dataset needs one shape"), "{err}");
    let mut cfg = config(vec![a]);
    cfg.task = Task::Soccer;
    let err = collect(&cfg, &tmp.path().join("o2"), |_| true)
        .unwrap_err()
        .to_string();
    assert!(err.contains("was not trained on soccer-v3"), "{err}");
    let mut cfg = config(vec![tmp.path().join("missing")]);
    cfg.obs_noise = vec![f64::NAN];
    assert!(collect(&cfg, &tmp.path().join("o3"), |_| true).is_err());
}

/// Frames of kept decisions are rendered by replaying each chunk from its snapshot: the last frame of
/// a decision is the first of the next one (same state), and a decision has k + 1 frames per camera.
#[test]
fn frames_replay_each_chunk_and_join_up_between_decisions() {
    // A missing renderer fails here rather than passing unchecked: `make setup` installs it, and
    // `cargo test -- --skip frames_` deselects this test on purpose.
    if let Err(e) = dillo_sim::render::probe() {
        panic!(
            "offscreen rendering is unavailable ({e}): run `make setup`, or pass --skip frames_"
        );
    }
    let tmp = tempfile::tempdir().unwrap();
    let a = tiny_policy(tmp.path(), "a", 1, 5);
    let mut cfg = CollectConfig::new(Task::DrawerOpen, vec![a], 1);
    cfg.sampling = SamplingMode::Authors {
        after_success: 2,
        failed_window: 3,
    };
    cfg.workers = 1;
    cfg.frames = Some(dillo_collect::FrameConfig {
        cameras: vec!["corner3".into(), "topview".into()],
        width: 64,
        height: 48,
        ..Default::default()
    });
    let out = tmp.path().join("ds");
    collect(&cfg, &out, |_| true).unwrap();
    let rows = Dataset::open(&out).unwrap().read_all().unwrap();
    assert_eq!(rows.len(), 3);
    for r in &rows {
        for cam in ["corner3", "topview"] {
            let f = dillo_data::frames::decision_frames(&out, r.episode_id, r.decision_index, cam);
            assert_eq!(
                f.iter().map(|x| x.0).collect::<Vec<_>>(),
                (0..=r.steps_executed).collect::<Vec<_>>()
            );
        }
    }
    for w in rows.windows(2) {
        if w[1].decision_index == w[0].decision_index + 1 {
            let last = dillo_data::frames::frame_path(
                &out,
                w[0].episode_id,
                w[0].decision_index,
                w[0].steps_executed,
                "corner3",
            );
            let first = dillo_data::frames::frame_path(
                &out,
                w[1].episode_id,
                w[1].decision_index,
                0,
                "corner3",
            );
            assert_eq!(std::fs::read(last).unwrap(), std::fs::read(first).unwrap());
        }
    }
    // The frame settings are recorded with the collection.
    let info = Dataset::open(&out).unwrap().info().clone();
    assert_eq!(info.config["collect"]["frames"]["cameras"][1], "topview");
    assert_eq!(
        dillo_collect::stored_cameras(&Dataset::open(&out).unwrap()),
        ["corner3", "topview"]
    );
}

#[test]
fn an_episode_rolls_out_again_as_stored_with_the_decisions_the_sampling_dropped() {
    let tmp = tempfile::tempdir().unwrap();
    let a = tiny_policy(tmp.path(), "a", 1, 10);
    let b = tiny_policy(tmp.path(), "b", 2, 10);
    let cfg = config(vec![a, b.clone()]);
    let out = tmp.path().join("data");
    collect(&cfg, &out, |_| true).unwrap();
    let ds = Dataset::open(&out).unwrap();
    let rows = ds.read_all().unwrap();
    // Episode ids are unit * 2 + j: episode 5 is policy a at noise 0.05 (unit 2, its second
    // episode), episode 9 policy b at noise 0 (unit 4); unit 3 holds one episode, so 7 is none.
    for episode in [5u64, 9] {
        let again = dillo_collect::regenerate_episode(&ds, episode).unwrap();
        assert_eq!(again.rows.len(), again.snapshots.len());
        let stored: Vec<_> = rows.iter().filter(|r| r.episode_id == episode).collect();
        assert!(!stored.is_empty() && stored.len() < again.rows.len());
        for s in stored {
            assert_eq!(&again.rows[s.decision_index as usize], s);
        }
    }
    assert!(dillo_collect::regenerate_episode(&ds, 7)
        .unwrap_err()
        .to_string()
        .contains("not in the collection plan"));
    // A policy that changed since collection is caught.
    tiny_policy(tmp.path(), "b", 3, 10);
    let e = dillo_collect::regenerate_episode(&ds, 9)
        .expect_err("a changed policy")
        .to_string();
    assert!(e.contains("does not roll out again"), "{e}");
    std::fs::remove_dir_all(&b).unwrap();
    let e = dillo_collect::regenerate_episode(&ds, 9)
        .expect_err("a missing policy")
        .to_string();
    assert!(e.contains("is not there"), "{e}");
}
