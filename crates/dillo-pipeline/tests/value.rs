//! The value-model variant of the counterfactual teacher on the shipped drawer-open policy: V is
//! fitted and scored on base episodes, and its labels are measured against a rollout-labelled
//! groups folder by replaying that run's base episodes (whose candidates must match the stored
//! ones exactly). The outcome cues replay it the same way.
use std::path::PathBuf;

use dillo_pipeline::value::{fit_value_model, value_agreement, ValueFitConfig};
use dillo_policy::{checkpoint, Device, Policy};
use dillo_sim::{Env, MetaWorldEnv, Task, TaskVariant};
use dillo_teacher::counterfactual::CounterfactualConfig;
use dillo_teacher::labelling::{label_run, LabelRunConfig};

fn policy() -> Box<dyn Policy> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shipped/drawer-open-v3/policy");
    checkpoint::load_any(&dir, &Device::Cpu).unwrap()
}

#[test]
fn the_value_model_fits_and_its_labels_replay_a_rollout_labelled_run() {
    let task = Task::DrawerOpen;
    let p = policy();
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = ValueFitConfig {
        episodes: 3,
        validation_episodes: 2,
        ..ValueFitConfig::default()
    };
    cfg.train.critic.epochs = 2;
    let (value, report) =
        fit_value_model(task, p.as_ref(), &cfg, &dir.path().join("v"), |_, _, _| {}).unwrap();
    assert!(
        report.samples > 3 && report.validation_samples > 2,
        "{report:?}"
    );
    assert!(dir.path().join("v/value.json").is_file());

    // A small rollout-labelled run on held-out variants, then the replay against it.
    let groups = dir.path().join("groups");
    let variants = TaskVariant::mt1_all(task, 2042);
    let run = LabelRunConfig {
        teacher: CounterfactualConfig {
            n: 3,
            finishes: 1,
            horizon: 20,
            stride: 2,
            label_until_step: Some(40),
            ..CounterfactualConfig::default()
        },
        episodes: 2,
        episodes_per_unit: 1,
        ..LabelRunConfig::default()
    };
    let make_env = || -> Result<Box<dyn Env>, dillo_teacher::TeacherError> {
        Ok(Box::new(MetaWorldEnv::new(task).unwrap()))
    };
    let labelled = label_run(
        &groups,
        &make_env,
        p.as_ref(),
        task.name(),
        &dillo_sim::Start::variants(&variants),
        serde_json::json!({"policy": "drawer-open-v3/policy", "variant_seed": 2042}),
        &run,
        &|_, _| {},
    )
    .unwrap();
    let ag = value_agreement(task, p.as_ref(), &value, &groups, |_, _| {}).unwrap();
    assert_eq!(ag.states, labelled.groups);
    assert_eq!(ag.metrics.groups, labelled.groups);
    // Only the chunks are simulated: at most N x k steps per state.
    assert!(ag.value_steps_per_state <= (3 * p.k()) as f64, "{ag:?}");

    // The same states labelled by V: a groups folder like any other, with the same candidates.
    let relabelled = dir.path().join("value-groups");
    dillo_pipeline::value::value_relabel(task, p.as_ref(), &value, &groups, &relabelled, |_, _| {})
        .unwrap();
    let open = |d: &std::path::Path| {
        dillo_data::groups::GroupsDir::open(d)
            .unwrap()
            .read_all()
            .unwrap()
    };
    let (before, after) = (open(&groups), open(&relabelled));
    assert_eq!(before.len(), after.len());
    for (a, b) in before.iter().zip(&after) {
        assert_eq!(
            (a.group_id(), a.candidate, &a.chunk),
            (b.group_id(), b.candidate, &b.chunk)
        );
        assert!((0.0..=1.0).contains(&b.q) && b.finishes == 0);
    }
    assert!(
        after.iter().any(|r| r.q > 0.0 && r.q < 1.0),
        "V's scores, not counts"
    );

    // The outcome cues of the same states: one ranking per cue, against the same q.
    let cues = dillo_pipeline::cues::cue_report(task, p.as_ref(), &groups, |_, _| {}).unwrap();
    assert_eq!(cues.states, labelled.groups);
    assert_eq!(cues.cues.len(), dillo_teacher::cues::CUES.len());
    assert_eq!(cues.states_with_spread, ag.metrics.groups_with_spread);
    assert_eq!(cues.steps_per_state, ag.value_steps_per_state);
    for c in &cues.cues {
        assert!(
            c.auc.is_nan() == (cues.pairs == 0) && (c.auc.is_nan() || (0.0..=1.0).contains(&c.auc)),
            "{c:?}"
        );
    }

    // Another seed in the folder's record: the replay's candidates differ, and it says so.
    let info_path = groups.join("meta/info.json");
    let mut info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    info["config"]["teacher"]["seed"] = serde_json::json!(7);
    std::fs::write(&info_path, info.to_string()).unwrap();
    let e = value_agreement(task, p.as_ref(), &value, &groups, |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("differ from the stored ones"), "{e}");
}
