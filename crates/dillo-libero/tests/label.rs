//! The counterfactual teacher through the bridge, against `bridges/toy_env.py` (a real Python
//! process with SNAPSHOT/RESTORE): groups written per unit, the same labels whatever the number of
//! worker processes, a finished run skipped on resume.
use std::path::PathBuf;
use std::time::Duration;

use dillo_bridge::BridgeCommand;
use dillo_data::groups::GroupsDir;
use dillo_policy::act::{ActNet, ActPolicy};
use dillo_policy::{Device, Policy};
use dillo_teacher::counterfactual::CounterfactualConfig;
use dillo_teacher::labelling::LabelRunConfig;

fn toy() -> BridgeCommand {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../bridges/toy_env.py");
    let mut c = BridgeCommand::new("python3", &[script.to_str().unwrap()]);
    c.startup_timeout = Duration::from_secs(30);
    c.timeout = Duration::from_secs(10);
    c
}

/// An untrained ACT for the toy's 4-value observation and 2-value action: its candidates differ,
/// which is all the labelling needs.
fn policy() -> ActPolicy {
    let net = ActNet {
        embed: 8,
        heads: 2,
        enc_layers: 1,
        dec_layers: 1,
        ff: 16,
        chunk: 5,
        modes: 2,
        tasks: vec!["reach-far".into()],
        obs_dim: 4,
        action_dim: 2,
        tokens: vec![(0, 2), (2, 4)],
        obs_norm: None,
        rel: Vec::new(),
    };
    ActPolicy::new(net, 3, &Device::Cpu).unwrap()
}

fn config(workers: usize) -> LabelRunConfig {
    LabelRunConfig {
        teacher: CounterfactualConfig {
            n: 3,
            finishes: 1,
            horizon: 20,
            stride: 2,
            seed: 5,
            ..CounterfactualConfig::default()
        },
        episodes: 4,
        episodes_per_unit: 1,
        workers,
        ..LabelRunConfig::default()
    }
}

#[test]
fn bridged_episodes_are_labelled_from_stored_states_the_same_with_any_worker_count() {
    dillo_policy::set_threads(Some(1));
    let dir = tempfile::tempdir().unwrap();
    let p = policy();
    let label = |out: &std::path::Path, workers: usize| {
        dillo_libero::label::label(
            out,
            &toy(),
            &p,
            "reach-far",
            20,
            2,
            serde_json::json!({"policy": "untrained"}),
            &config(workers),
            &|_, _| {},
        )
        .unwrap()
    };
    let (one, two) = (dir.path().join("one"), dir.path().join("two"));
    let r = label(&one, 1);
    assert_eq!((r.units_labelled, r.episodes), (4, 4));
    assert!(r.groups > 0 && r.candidates == 3 * r.groups);
    assert!(
        r.finish_steps > 0,
        "candidates were simulated from snapshots"
    );
    label(&two, 2);
    let (a, b) = (
        GroupsDir::open(&one).unwrap().read_all().unwrap(),
        GroupsDir::open(&two).unwrap().read_all().unwrap(),
    );
    assert_eq!(a, b, "the labels do not depend on the worker count");
    // Episodes cycle through initial states 20 and 21.
    let mut starts: Vec<u32> = a.iter().map(|r| r.variant_index).collect();
    starts.sort_unstable();
    starts.dedup();
    assert_eq!(starts, [20, 21]);
    assert!(a.iter().all(|r| (0.0..=1.0).contains(&r.q)));
    assert!(a.iter().all(|r| r.latent.len() == p.latent_dim()));
    // The report counts the labelled states of each groups folder (the toy task has no suite
    // prefix, so it is its own suite), and reads a ranking file.
    let ranking = dir.path().join("ranking.json");
    let groups: Vec<dillo_eval::ranking::RankedGroup> = dillo_data::groups::by_group(&a)
        .into_iter()
        .map(|g| dillo_eval::ranking::RankedGroup {
            p: g.iter().map(|r| r.q).collect(),
            q: g.iter().map(|r| r.q).collect(),
        })
        .collect();
    let metrics = dillo_eval::ranking::ranking_metrics(&groups);
    std::fs::write(&ranking, serde_json::to_string(&metrics).unwrap()).unwrap();
    // An `expert_success.py` measurement: tasks without an expert are left out.
    let experts = dir.path().join("expert_goal.json");
    std::fs::write(
        &experts,
        r#"{"tasks": {"libero_goal/a": {"has_expert": true, "successes": 2, "episodes": 3},
                      "libero_goal/b": {"has_expert": false, "successes": 0, "episodes": 0}}}"#,
    )
    .unwrap();
    let report = dillo_libero::report::build(&dillo_libero::report::ReportInputs {
        expert_measurements: vec![experts],
        groups: vec![one.clone(), two.clone()],
        rankings: vec![("the oracle".into(), ranking)],
        ..Default::default()
    })
    .unwrap();
    let all = report.labels.last().unwrap();
    assert_eq!(all.suite, "all");
    assert_eq!(
        (all.states, all.candidates),
        (2 * r.groups, 2 * r.candidates)
    );
    assert_eq!(all.states_with_spread, 2 * metrics.groups_with_spread);
    let (name, rates) = &report.experts_measured[0];
    assert_eq!(name, "expert_goal");
    assert_eq!(
        (
            rates[0].suite.as_str(),
            rates[0].success.successes,
            rates[0].success.episodes
        ),
        ("libero_goal", 2, 3)
    );
    let md = dillo_libero::report::to_markdown(&report);
    assert!(md.contains("## Counterfactual labels"), "{md}");
    assert!(
        md.contains(&format!("| the oracle, {} |", r.groups)),
        "{md}"
    );
    // On a machine without the groups folders, a later report keeps the label rows of the last.
    let old = dir.path().join("report.json");
    std::fs::write(&old, serde_json::to_string(&report).unwrap()).unwrap();
    let kept = dillo_libero::report::build(&dillo_libero::report::ReportInputs {
        labels_from: Some(old.clone()),
        ..Default::default()
    })
    .unwrap();
    assert_eq!(kept.labels, report.labels);
    let groups_sources = |r: &dillo_libero::report::Report| -> Vec<String> {
        r.sources
            .iter()
            .filter(|s| s.starts_with("counterfactual groups: "))
            .cloned()
            .collect()
    };
    assert_eq!(groups_sources(&kept).len(), 2);
    assert_eq!(groups_sources(&kept), groups_sources(&report));
    // ... and refuses one that has none to keep.
    let none = dillo_libero::report::Report::default();
    std::fs::write(&old, serde_json::to_string(&none).unwrap()).unwrap();
    let e = dillo_libero::report::build(&dillo_libero::report::ReportInputs {
        labels_from: Some(old),
        ..Default::default()
    })
    .unwrap_err();
    assert!(
        e.to_string().contains("no counterfactual label rows"),
        "{e}"
    );
    // A finished run is skipped.
    let again = label(&one, 1);
    assert_eq!((again.units_labelled, again.units_skipped), (0, 4));
    // States outside LIBERO's 50 are refused before anything starts.
    let e = dillo_libero::label::label(
        &dir.path().join("bad"),
        &toy(),
        &p,
        "reach-far",
        45,
        10,
        serde_json::json!({}),
        &config(1),
        &|_, _| {},
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("45..55"), "{e}");
}
