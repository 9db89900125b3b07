//! Common random numbers in the paired evaluation: every arm draws decision j of episode i from the
//! same stream, so a judge that keeps the base policy's candidate reproduces the base arm exactly,
//! and the counterfactual teacher labels the very states the base arm visits.
use std::path::PathBuf;

use dillo_model::Prediction;
use dillo_policy::{checkpoint, Device, Policy};
use dillo_sim::{MetaWorldEnv, Start, Task, TaskVariant};
use dillo_steer::eval::{
    max_gripper, medoid, paired_eval, run_episode_pair, Control, NamedControl,
};
use dillo_steer::oracle::RolloutOracle;
use dillo_steer::{Judge, Selection, SteerConfig, SteerError, Steerer};
use dillo_teacher::counterfactual::{label_episode, CounterfactualConfig};

/// The shipped drawer-open policy (about 50 % success: its episodes differ by their streams).
fn policy() -> Box<dyn Policy> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shipped/drawer-open-v3/policy");
    checkpoint::load_any(&dir, &Device::Cpu).unwrap()
}

/// Prefers candidate 0 of every round.
struct KeepFirst;

impl Judge for KeepFirst {
    fn judge(&self, _: &str, _: &[f32], c: &[Vec<f32>]) -> Result<Vec<Prediction>, SteerError> {
        Ok((0..c.len())
            .map(|i| Prediction {
                positive: i == 0,
                p_positive: if i == 0 { 0.9 } else { 0.1 },
                description: None,
            })
            .collect())
    }
}

fn argmax() -> Steerer {
    Steerer::new(SteerConfig {
        selection: Selection::ArgMax,
        ..SteerConfig::default()
    })
    .unwrap()
}

#[test]
fn keeping_candidate_one_reproduces_the_base_arm_and_the_teachers_states() {
    let p = policy();
    let task = Task::DrawerOpen;
    let mut env = MetaWorldEnv::new(task).unwrap();
    let steerer = argmax();
    for i in 0..3 {
        let v = TaskVariant::mt1(task, 1042, i).unwrap();
        let pair = run_episode_pair(
            &mut env,
            p.as_ref(),
            &KeepFirst,
            &steerer,
            task.name(),
            &v,
            i,
            7,
            &[],
        )
        .unwrap();
        assert_eq!(pair.base_success, pair.steered_success, "episode {i}");
        assert_eq!(pair.base_steps, pair.steered_steps, "episode {i}");
        // the counterfactual teacher walks the same base episode and labels its states
        let cfg = CounterfactualConfig {
            finishes: 1,
            horizon: 10,
            stride: 7,
            seed: 7,
            ..CounterfactualConfig::default()
        };
        let labelled = label_episode(
            &mut env,
            p.as_ref(),
            task.name(),
            &Start::Variant(v.clone()),
            i as u64,
            &cfg,
        )
        .unwrap();
        assert_eq!(labelled.steps, pair.base_steps, "episode {i}");
        assert_eq!(labelled.success, pair.base_success, "episode {i}");
        for (g, d) in labelled.groups.iter().zip(pair.decisions.iter().step_by(7)) {
            let executed: Vec<f32> = d.decision.candidates[0].chunk.clone();
            assert_eq!(g.chunks[0], executed, "episode {i} decision {}", g.decision);
            assert_eq!(g.chunks.len(), 5);
            assert!(g.outcomes.iter().all(|o| (0.0..=1.0).contains(&o.q())));
        }
        // and labels it the same way twice
        let again = label_episode(
            &mut env,
            p.as_ref(),
            task.name(),
            &Start::Variant(v.clone()),
            i as u64,
            &cfg,
        )
        .unwrap();
        assert_eq!(again, labelled);
    }
}

#[test]
fn controls_run_on_the_same_episodes_and_are_reported() {
    let p = policy();
    let task = Task::DrawerOpen;
    let steerer = argmax();
    let oracle = RolloutOracle::new(
        Box::new(MetaWorldEnv::new(task).unwrap()),
        p.as_ref(),
        1,
        40,
        0,
    )
    .unwrap();
    let controls = [
        NamedControl {
            name: "deterministic",
            control: Control::Deterministic,
        },
        NamedControl {
            name: "medoid",
            control: Control::Medoid,
        },
        NamedControl {
            name: "random",
            control: Control::Random,
        },
        NamedControl {
            name: "keep-first",
            control: Control::Judged {
                judge: &KeepFirst,
                steerer: &steerer,
            },
        },
        NamedControl {
            name: "rollout-oracle",
            control: Control::Judged {
                judge: &oracle,
                steerer: &steerer,
            },
        },
    ];
    let variants: Vec<TaskVariant> = (0..2)
        .map(|i| TaskVariant::mt1(task, 1042, i).unwrap())
        .collect();
    let run = || {
        paired_eval(
            p.as_ref(),
            &KeepFirst,
            &steerer,
            task,
            &variants,
            3,
            &controls,
            &mut (),
        )
        .unwrap()
    };
    let r = run();
    assert!(r.common_random_numbers);
    assert_eq!(r.controls.len(), 5);
    for c in r.controls.values() {
        assert_eq!(c.arm.episodes, 2);
    }
    // a judged control that keeps candidate one is the base arm again
    let keep = &r.controls["keep-first"];
    assert_eq!(keep.arm.successes, r.base.successes);
    assert_eq!(keep.arm.mean_steps, r.base.mean_steps);
    // every episode's outcome per arm, in episode order, adds up to the arms' counts
    let indices: Vec<usize> = r.outcomes.iter().map(|o| o.index).collect();
    assert_eq!(indices, vec![0, 1]);
    let wins = |f: &dyn Fn(&dillo_steer::eval::EpisodeOutcomes) -> bool| {
        r.outcomes.iter().filter(|o| f(o)).count()
    };
    assert_eq!(wins(&|o| o.base), r.base.successes);
    assert_eq!(wins(&|o| o.steered), r.steered.successes);
    for (name, c) in &r.controls {
        assert_eq!(wins(&|o| o.controls[name]), c.arm.successes, "{name}");
    }
    for o in &r.outcomes {
        assert_eq!(o.controls["keep-first"], o.base, "episode {}", o.index);
    }
    // the outcomes are deterministic for the seed, random control and oracle included
    let outcomes = |r: &dillo_steer::eval::PairedReport| {
        let mut v = vec![
            (r.base.successes, r.base.mean_steps),
            (r.steered.successes, r.steered.mean_steps),
        ];
        v.extend(
            r.controls
                .values()
                .map(|c| (c.arm.successes, c.arm.mean_steps)),
        );
        v
    };
    assert_eq!(outcomes(&run()), outcomes(&r));
    let json = serde_json::to_value(&r).unwrap();
    assert!(json["controls"]["medoid"]["rate"].is_number());
    assert!(json["controls"]["rollout-oracle"]["successes"].is_number());
    // The run's file: what `dillo steer eval --out` writes is what the later stages read back.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("steer/run.json");
    let file = dillo_steer::eval::SteerRunFile {
        judge: "keep-first".into(),
        report: r,
    };
    file.write(&path).unwrap();
    let back = dillo_steer::eval::SteerRunFile::read(&path).unwrap();
    assert_eq!(back.judge, file.judge);
    assert_eq!(outcomes(&back.report), outcomes(&file.report));
    assert_eq!(back.report.outcomes, file.report.outcomes);
    std::fs::write(&path, "{\"judge\": 1}").unwrap();
    let e = dillo_steer::eval::SteerRunFile::read(&path)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("not a steering report") && e.contains("run.json"),
        "{e}"
    );
}

#[test]
fn medoid_and_gripper_choices() {
    let c = vec![
        vec![0.0, 0.0, 0.0, -1.0],
        vec![1.0, 0.0, 0.0, 0.5],
        vec![0.4, 0.0, 0.0, 0.0],
    ];
    // mean (0.467, 0, 0, -0.167): the third is nearest
    assert_eq!(medoid(&c), 2);
    assert_eq!(max_gripper(&c, 4), 1);
    // two actions per chunk: the gripper values are summed over the chunk
    let c = vec![vec![0.0, 1.0, 0.0, -1.0], vec![0.0, 0.2, 0.0, 0.2]];
    assert_eq!(max_gripper(&c, 2), 1);
}
