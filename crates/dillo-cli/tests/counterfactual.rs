//! `dillo counterfactual label` split into shards run as separate processes, then merged, gives the
//! same candidate groups as one process with two worker threads; a resumed run and the
//! schedulers' array indices give them too.
use std::path::{Path, PathBuf};
use std::process::Command;

use dillo_data::groups::GroupsDir;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// `dillo counterfactual label` on 4 short-horizon episodes, one unit each, with `extra` flags.
fn label(out: &Path, extra: &[&str], envs: &[(&str, &str)]) {
    let policy = root().join("shipped/drawer-open-v3/policy");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_dillo"));
    cmd.args([
        "counterfactual",
        "label",
        "--task",
        "drawer-open-v3",
        "--policy",
    ])
    .arg(&policy)
    .args([
        "--episodes",
        "4",
        "--episodes-per-unit",
        "1",
        "--finishes",
        "1",
    ])
    .args([
        "--horizon",
        "15",
        "--stride",
        "9",
        "--seed",
        "5",
        "--no-progress",
        "--out",
    ])
    .arg(out)
    .args(extra);
    for k in ["SLURM_ARRAY_TASK_ID", "JOB_COMPLETION_INDEX"] {
        cmd.env_remove(k);
    }
    for (k, v) in envs {
        cmd.env(k, v);
    }
    let o = cmd.output().unwrap();
    assert!(
        o.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

fn rows(dir: &Path) -> Vec<dillo_data::groups::CandidateRow> {
    GroupsDir::open(dir).unwrap().read_all().unwrap()
}

#[test]
fn shards_in_separate_processes_merge_into_the_single_process_run() {
    let t = tempfile::tempdir().unwrap();
    let whole = t.path().join("whole");
    label(&whole, &["--workers", "2"], &[]);
    let expect = rows(&whole);
    assert!(!expect.is_empty());
    assert!(expect.iter().all(|r| (0.0..=1.0).contains(&r.q)));

    // two shards, each its own process and folder, then merged
    let (a, b) = (t.path().join("a"), t.path().join("b"));
    label(&a, &["--shard", "0/2"], &[]);
    label(
        &b,
        &[],
        &[
            ("SLURM_ARRAY_TASK_ID", "1"),
            ("SLURM_ARRAY_TASK_COUNT", "2"),
        ],
    );
    assert_eq!(GroupsDir::open(&a).unwrap().done_units(), vec![0, 2]);
    assert_eq!(GroupsDir::open(&b).unwrap().done_units(), vec![1, 3]);
    assert!(
        GroupsDir::open(&a).unwrap().read_all().is_err(),
        "a shard alone is unfinished"
    );
    let merged = t.path().join("merged");
    let o = Command::new(env!("CARGO_BIN_EXE_dillo"))
        .args(["counterfactual", "merge", "--out"])
        .arg(&merged)
        .arg(&a)
        .arg(&b)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(rows(&merged), expect);

    // a Kubernetes Indexed Job writes into one shared folder; a lost unit is labelled again
    let shared = t.path().join("shared");
    label(
        &shared,
        &["--shard-count", "2"],
        &[("JOB_COMPLETION_INDEX", "0")],
    );
    label(
        &shared,
        &["--shard-count", "2"],
        &[("JOB_COMPLETION_INDEX", "1")],
    );
    std::fs::remove_file(GroupsDir::open(&shared).unwrap().unit_path(2)).unwrap();
    label(&shared, &[], &[]);
    assert_eq!(rows(&shared), expect);

    // another configuration into the same folder is refused
    let o = Command::new(env!("CARGO_BIN_EXE_dillo"))
        .args([
            "counterfactual",
            "label",
            "--task",
            "drawer-open-v3",
            "--policy",
        ])
        .arg(root().join("shipped/drawer-open-v3/policy"))
        .args([
            "--episodes",
            "4",
            "--episodes-per-unit",
            "1",
            "--finishes",
            "2",
            "--out",
        ])
        .arg(&shared)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("another configuration"));

    // labelling only the start of each episode gives the same rows there, and none after
    let early = t.path().join("early");
    label(&early, &["--label-until-step", "100"], &[]);
    let want: Vec<_> = expect
        .iter()
        .filter(|r| r.env_step < 100)
        .cloned()
        .collect();
    assert!(!want.is_empty() && want.len() < expect.len());
    assert_eq!(rows(&early), want);
}
