//! Writing, resuming, reading back and validating datasets.
use dillo_data::annotations::{
    annotation_shard_path, load_annotations, read_annotations, write_annotations,
};
use dillo_data::{
    Annotation, AnnotationStatus, ChunkStates, DataError, Dataset, DatasetWriter, DecisionStep,
    Dims, SamplingMode, SplitBy, SplitConfig, Splits, Verdict,
};

const DIMS: Dims = Dims {
    latent: 8,
    chunk_len: 5,
    action_dim: 4,
    obs: 39,
};

fn row(episode: u64, decision: u32, success: bool) -> DecisionStep {
    let n = DIMS.chunk_len + 1;
    let f = |len: usize, base: f64| (0..len).map(|i| base + i as f64 * 0.01).collect::<Vec<_>>();
    DecisionStep {
        episode_id: episode,
        decision_index: decision,
        env_step: decision * DIMS.chunk_len as u32,
        task: "drawer-open-v3".into(),
        variant_index: (episode % 7) as u32,
        variant_seed: 42,
        policy_id: "sac-drawer@0.5".into(),
        obs_noise: 0.01,
        latent: (0..DIMS.latent)
            .map(|i| i as f32 * 0.5 - decision as f32)
            .collect(),
        chunk: (0..DIMS.chunk_len * DIMS.action_dim)
            .map(|i| (i as f32).sin())
            .collect(),
        obs_t: f(39, episode as f64),
        obs_tk: f(39, episode as f64 + 0.5),
        goal: [0.1, 0.54, 0.09],
        states: ChunkStates {
            hand: f(3 * n, 0.0),
            tcp: f(3 * n, 0.1),
            gripper: f(n, 0.5),
            object_pos: f(3 * n, 0.2),
            object_quat: f(4 * n, 0.0),
            touching: (0..n).map(|i| i % 2 == 0).collect(),
            obj_to_target: f(n, 0.3),
        },
        steps_executed: DIMS.chunk_len as u32,
        chunk_reward: 1.25,
        chunk_success: success && decision >= 3,
        episode_success: success,
        episode_success_step: if success { 17 } else { -1 },
        episode_length: 500,
    }
}

fn episode(id: u64, decisions: u32, success: bool) -> Vec<DecisionStep> {
    (0..decisions).map(|d| row(id, d, success)).collect()
}

#[test]
fn shards_round_trip_exactly_and_resume_skips_done_units() {
    let dir = tempfile::tempdir().unwrap();
    let config = serde_json::json!({"task": "drawer-open-v3"});
    let mut w = DatasetWriter::create_or_resume(dir.path(), DIMS, config.clone()).unwrap();
    let shard0: Vec<_> = [episode(0, 6, true), episode(1, 4, false)].concat();
    w.write_shard(0, &shard0).unwrap();
    drop(w); // as if the run were killed here

    let mut w = DatasetWriter::create_or_resume(dir.path(), DIMS, config).unwrap();
    assert_eq!(w.done_units(), vec![0]);
    assert!(w.write_shard(0, &shard0).is_err(), "a unit is written once");
    let shard1 = episode(2, 3, true);
    w.write_shard(1, &shard1).unwrap();
    let ds = w.finish().unwrap();

    assert_eq!(ds.info().total_tuples, 13);
    assert_eq!(ds.info().total_episodes, 3);
    let back = ds.read_all().unwrap();
    assert_eq!(back, [shard0, shard1].concat());
    let stats = ds.stats().unwrap().expect("stats written by finish");
    assert_eq!(stats.tuples, 13);
    assert_eq!(stats.latent.mean.len(), DIMS.latent);
    // Nothing temporary is left behind.
    for entry in std::fs::read_dir(dir.path().join("data")).unwrap() {
        let name = entry.unwrap().file_name().into_string().unwrap();
        assert!(name.ends_with(".parquet"), "{name}");
    }
}

#[test]
fn bad_rows_are_rejected_before_anything_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let mut w = DatasetWriter::create_or_resume(dir.path(), DIMS, serde_json::json!({})).unwrap();
    let mut bad = row(0, 0, true);
    bad.latent.pop();
    let e = w.write_shard(0, &[bad]).unwrap_err().to_string();
    assert!(
        e.contains("latent has 7 values") && e.contains("need 8"),
        "{e}"
    );
    let mut nan = row(0, 0, true);
    nan.chunk[3] = f32::NAN;
    let e = w.write_shard(0, &[nan]).unwrap_err().to_string();
    assert!(e.contains("chunk[3] is NaN"), "{e}");
    let mut inf = row(0, 0, true);
    inf.states.object_pos[2] = f64::INFINITY;
    let e = w.write_shard(0, &[inf]).unwrap_err().to_string();
    assert!(e.contains("states.object_pos[2] is inf"), "{e}");
    assert!(w.done_units().is_empty());
    assert!(!dir.path().join("data/shard-00000.parquet").exists());
}

#[test]
fn resuming_with_other_dimensions_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    DatasetWriter::create_or_resume(dir.path(), DIMS, serde_json::json!({})).unwrap();
    let other = Dims { latent: 16, ..DIMS };
    let e = DatasetWriter::create_or_resume(dir.path(), other, serde_json::json!({}))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("existing dataset has dimensions"), "{e}");
}

#[test]
fn corrupt_missing_or_foreign_files_give_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let e = Dataset::open(dir.path()).unwrap_err();
    assert!(matches!(e, DataError::NotADataset(_)), "{e}");

    let mut w = DatasetWriter::create_or_resume(dir.path(), DIMS, serde_json::json!({})).unwrap();
    w.write_shard(0, &episode(0, 3, true)).unwrap();
    let shard = dir.path().join("data/shard-00000.parquet");
    let bytes = std::fs::read(&shard).unwrap();
    std::fs::write(&shard, &bytes[..bytes.len() / 2]).unwrap();
    let ds = Dataset::open(dir.path()).unwrap();
    let e = ds.read_all().unwrap_err().to_string();
    // Cut in half: its recorded checksum no longer matches (checked before Parquet reads it).
    assert!(
        e.contains("shard-00000.parquet") && e.contains("checksum mismatch"),
        "{e}"
    );

    std::fs::remove_file(&shard).unwrap();
    let e = Dataset::open(dir.path()).unwrap_err().to_string();
    assert!(e.contains("listed but missing"), "{e}");

    std::fs::write(dir.path().join("meta/info.json"), "{ not json").unwrap();
    let e = Dataset::open(dir.path()).unwrap_err().to_string();
    assert!(
        e.contains("info.json") && e.contains("invalid metadata"),
        "{e}"
    );
}

#[test]
fn authors_sampling_keeps_two_chunks_past_success_and_windows_failures() {
    let mode = SamplingMode::default();
    let kept = mode.select(episode(0, 20, true), 1);
    // first chunk_success at decision 3 -> keep 0..=5
    assert_eq!(
        kept.iter().map(|r| r.decision_index).collect::<Vec<_>>(),
        vec![0, 1, 2, 3, 4, 5]
    );
    let kept = mode.select(episode(1, 40, false), 7);
    assert_eq!(kept.len(), 10);
    let idx: Vec<u32> = kept.iter().map(|r| r.decision_index).collect();
    assert!(idx.windows(2).all(|w| w[1] == w[0] + 1), "{idx:?}");
    assert_eq!(mode.select(episode(1, 40, false), 7), kept, "seeded");
    assert_eq!(
        SamplingMode::KeepAll.select(episode(2, 40, false), 7).len(),
        40
    );
}

#[test]
fn variant_splits_hold_out_whole_variants() {
    let rows: Vec<_> = (0..30).flat_map(|e| episode(e, 2, e % 3 == 0)).collect();
    let cfg = SplitConfig {
        by: SplitBy::Variant,
        test_fraction: 0.3,
        seed: 5,
    };
    let s = Splits::make(&rows, cfg).unwrap();
    assert_eq!(s.test_variants.len(), 2); // round(7 * 0.3)
    for r in &rows {
        let held = s.test_variants.contains(&(r.variant_seed, r.variant_index));
        assert_eq!(s.test_episodes.contains(&r.episode_id), held);
    }
    assert_eq!(Splits::make(&rows, cfg).unwrap(), s, "seeded");
    let by_episode = Splits::make(
        &rows,
        SplitConfig {
            by: SplitBy::Episode,
            ..cfg
        },
    )
    .unwrap();
    assert_eq!(by_episode.test_episodes.len(), 9);
    assert!(Splits::make(
        &rows,
        SplitConfig {
            test_fraction: 1.0,
            ..cfg
        }
    )
    .is_err());
}

#[test]
fn annotations_round_trip_and_incomplete_sets_are_reported() {
    let dir = tempfile::tempdir().unwrap();
    let mut w = DatasetWriter::create_or_resume(dir.path(), DIMS, serde_json::json!({})).unwrap();
    w.write_shard(0, &episode(0, 2, true)).unwrap();
    w.write_shard(1, &episode(1, 2, false)).unwrap();
    let ds = w.finish().unwrap();
    let e = load_annotations(&ds, "geometric").unwrap_err().to_string();
    assert!(e.contains("incomplete"), "{e}");
    let ann = |ep, d, v| Annotation {
        episode_id: ep,
        decision_index: d,
        description: format!("The gripper moves forward ({ep},{d})."),
        verdict: v,
        teacher: "geometric".into(),
        status: AnnotationStatus::Ok,
        attempts: 1,
        error: String::new(),
    };
    for (i, shard) in ds.info().shards.iter().enumerate() {
        let rows = vec![
            ann(i as u64, 0, Verdict::Positive),
            ann(i as u64, 1, Verdict::Negative),
        ];
        let p = annotation_shard_path(&ds, "geometric", shard);
        write_annotations(&p, &rows).unwrap();
        assert_eq!(read_annotations(&p).unwrap(), rows);
    }
    let all = load_annotations(&ds, "geometric").unwrap();
    assert_eq!(all.len(), 4);
    assert_eq!(all[&(1, 1)].verdict, Verdict::Negative);
    // A changed byte in an annotation shard is caught by its checksum.
    let p = annotation_shard_path(&ds, "geometric", &ds.info().shards[0]);
    let mut bytes = std::fs::read(&p).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x04;
    std::fs::write(&p, bytes).unwrap();
    let e = read_annotations(&p).unwrap_err().to_string();
    assert!(e.contains("checksum mismatch"), "{e}");
}

/// pyarrow (the field's tool; pandas and LeRobot read through it) opens the shards. `make test` points
/// DILLO_PYTHON at the set-up's venv; without one the test fails, saying so (deselect it on purpose
/// with `--skip pyarrow`).
#[test]
fn pyarrow_reads_the_dataset() {
    let Some(python) =
        std::env::var_os("DILLO_PYTHON").filter(|p| std::path::Path::new(p).exists())
    else {
        panic!(
            "DILLO_PYTHON is not set to a Python with pyarrow: run through `make test` (its set-up \
             makes one), or pass --skip pyarrow"
        );
    };
    let dir = tempfile::tempdir().unwrap();
    let mut w = DatasetWriter::create_or_resume(dir.path(), DIMS, serde_json::json!({})).unwrap();
    w.write_shard(0, &episode(0, 3, true)).unwrap();
    w.write_shard(1, &episode(1, 2, false)).unwrap();
    w.finish().unwrap();
    let script = "import sys, pyarrow.dataset as ds\n\
        t = ds.dataset(sys.argv[1] + '/data', format='parquet').to_table()\n\
        assert t.num_rows == 5, t.num_rows\n\
        lat = t.column('latent').combine_chunks()\n\
        assert lat.type.list_size == 8, lat.type\n\
        row = t.slice(0, 1).to_pylist()[0]\n\
        assert row['task'] == 'drawer-open-v3' and len(row['chunk']) == 20 and len(row['state_hand']) == 18\n\
        print('pyarrow ok', t.num_rows, 'rows', len(t.schema), 'columns')\n";
    let out = std::process::Command::new(python)
        .arg("-c")
        .arg(script)
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("pyarrow ok 5 rows 26 columns"));
}

/// A split made before a collection resumed is refused by every reader, naming what changed; the
/// split made again reads.
#[test]
fn a_split_goes_stale_when_the_dataset_grows_and_readers_refuse_it() {
    let dir = tempfile::tempdir().unwrap();
    let config = serde_json::json!({});
    let mut w = DatasetWriter::create_or_resume(dir.path(), DIMS, config.clone()).unwrap();
    w.write_shard(0, &[episode(0, 3, true), episode(1, 3, false)].concat())
        .unwrap();
    let ds = w.finish().unwrap();
    let split = |ds: &Dataset| {
        let cfg = SplitConfig {
            by: SplitBy::Episode,
            test_fraction: 0.5,
            seed: 1,
        };
        let (s, _) = Splits::make_for(ds, cfg).unwrap();
        dillo_data::dataset::write_atomic(
            &ds.root().join("meta/splits.json"),
            serde_json::to_string(&s).unwrap().as_bytes(),
        )
        .unwrap();
        s
    };
    let made = split(&ds);
    assert_eq!(Splits::read(&ds).unwrap(), Some(made));
    // The collection resumes: one more shard.
    let mut w = DatasetWriter::create_or_resume(dir.path(), DIMS, config).unwrap();
    w.write_shard(1, &episode(2, 3, true)).unwrap();
    let ds = w.finish().unwrap();
    let e = Splits::read(&ds).unwrap_err().to_string();
    assert!(
        e.contains("stale split") && e.contains("6 rows") && e.contains("9 rows"),
        "{e}"
    );
    let e = Splits::test_episodes_of(&ds, dillo_data::Split::Train)
        .unwrap_err()
        .to_string();
    assert!(e.contains("stale split"), "{e}");
    split(&ds);
    assert_eq!(
        Splits::test_episodes_of(&ds, dillo_data::Split::Test)
            .unwrap()
            .len(),
        2
    );
    // Same shards and counts, other content (a shard replaced and re-recorded): stale too.
    let info_path = dir.path().join("meta/info.json");
    let mut info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    info["shards"][0]["sha256"] = serde_json::json!("0".repeat(64));
    std::fs::write(&info_path, serde_json::to_string(&info).unwrap()).unwrap();
    let ds = Dataset::open(dir.path()).unwrap();
    let e = Splits::read(&ds).unwrap_err().to_string();
    assert!(
        e.contains("stale split") && e.contains("content changed"),
        "{e}"
    );
}

/// Two writers of one folder: the second fails (after a short wait), naming the folder; once the first is done
/// the folder opens again.
#[test]
fn a_second_writer_of_a_folder_fails() {
    let dir = tempfile::tempdir().unwrap();
    let first = DatasetWriter::create_or_resume(dir.path(), DIMS, serde_json::json!({})).unwrap();
    let e = DatasetWriter::create_or_resume(dir.path(), DIMS, serde_json::json!({}))
        .err()
        .expect("the folder is locked")
        .to_string();
    assert!(e.contains("being written by another run"), "{e}");
    drop(first);
    DatasetWriter::create_or_resume(dir.path(), DIMS, serde_json::json!({})).unwrap();
}

/// A byte changed inside a shard after it was written: reading it fails, naming the shard and the
/// checksums; `verify` says so too.
#[test]
fn a_flipped_byte_inside_a_shard_is_caught_by_its_checksum() {
    let dir = tempfile::tempdir().unwrap();
    let mut w = DatasetWriter::create_or_resume(dir.path(), DIMS, serde_json::json!({})).unwrap();
    w.write_shard(0, &episode(0, 4, true)).unwrap();
    let ds = w.finish().unwrap();
    let shard = ds.info().shards[0].clone();
    assert_eq!(shard.sha256.as_deref().map(str::len), Some(64));
    let r = ds.verify().unwrap();
    assert_eq!((r.shards, r.rows, r.checksummed, r.split), (1, 4, 1, false));
    let path = dir.path().join("data").join(&shard.file);
    let mut bytes = std::fs::read(&path).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x10;
    std::fs::write(&path, bytes).unwrap();
    for e in [
        ds.read_shard(&shard).unwrap_err().to_string(),
        ds.verify().unwrap_err().to_string(),
    ] {
        assert!(
            e.contains("checksum mismatch") && e.contains(&shard.file),
            "{e}"
        );
    }
}

/// A writer dropped and reopened while another thread keeps starting child processes: each child
/// shares the lock's descriptor between its fork and its exec, so without the short wait the
/// reopen could fail as if another run held the folder.
#[cfg(unix)]
#[test]
fn reopening_a_folder_while_children_are_spawned_does_not_see_a_stale_lock() {
    use std::sync::atomic::{AtomicBool, Ordering};
    let dir = tempfile::tempdir().unwrap();
    let stop = std::sync::Arc::new(AtomicBool::new(false));
    let spawner = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            while !stop.load(Ordering::Relaxed) {
                let _ = std::process::Command::new("true").status();
            }
        })
    };
    for _ in 0..40 {
        let w = DatasetWriter::create_or_resume(dir.path(), DIMS, serde_json::json!({}));
        assert!(w.is_ok(), "{}", w.err().unwrap());
    }
    stop.store(true, Ordering::Relaxed);
    spawner.join().unwrap();
}

#[test]
fn the_summary_counts_episodes_successes_and_positive_shares_per_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let mut w = DatasetWriter::create_or_resume(dir.path(), DIMS, serde_json::json!({})).unwrap();
    w.write_shard(0, &episode(0, 2, true)).unwrap();
    let mut other = episode(1, 3, false);
    for r in &mut other {
        r.policy_id = "sac-drawer@0.2".into();
    }
    w.write_shard(1, &other).unwrap();
    let ds = w.finish().unwrap();
    let ann = |ep, d, v| Annotation {
        episode_id: ep,
        decision_index: d,
        description: "The gripper moves forward.".into(),
        verdict: v,
        teacher: "geometric".into(),
        status: AnnotationStatus::Ok,
        attempts: 1,
        error: String::new(),
    };
    let shards = ds.info().shards.clone();
    write_annotations(
        &annotation_shard_path(&ds, "geometric", &shards[0]),
        &[ann(0, 0, Verdict::Positive), ann(0, 1, Verdict::Positive)],
    )
    .unwrap();
    write_annotations(
        &annotation_shard_path(&ds, "geometric", &shards[1]),
        &[
            ann(1, 0, Verdict::Positive),
            ann(1, 1, Verdict::Negative),
            ann(1, 2, Verdict::Negative),
        ],
    )
    .unwrap();
    let s = dillo_data::summary::summarize(&ds, dir.path()).unwrap();
    assert_eq!((s.episodes, s.tuples, s.shards), (2, 5, 2));
    assert_eq!((s.success_episodes, s.success_rows), (1, 2));
    assert_eq!(s.policies.len(), 2);
    let weak = &s.policies[0];
    assert_eq!(weak.policy, "sac-drawer@0.2");
    assert_eq!(
        (weak.episodes, weak.success_episodes, weak.tuples),
        (1, 0, 3)
    );
    assert_eq!(weak.positive["geometric"], (1, 3));
    assert_eq!(s.policies[1].positive["geometric"], (2, 2));
    assert_eq!(
        s.annotations["geometric"],
        dillo_data::summary::AnnotationSummary::Read {
            rows: 5,
            positive: 3,
            failed: 0
        }
    );
    assert!(s.stats.is_some());
    let text = s.to_string();
    assert!(text.contains("successful episodes 1 (50.0 %)"), "{text}");
    assert!(text.contains("geometric 33.3 % of 3"), "{text}");
    assert!(
        text.contains("annotations 'geometric': 5 rows, 3 positive, 2 negative, 0 failed"),
        "{text}"
    );
}
