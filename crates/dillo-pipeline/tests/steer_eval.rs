//! `dillo steer eval` as a library, on the shipped drawer-open policy and critic.
use std::path::PathBuf;

use dillo_pipeline::steer_eval::{run_steer_eval, JudgeSpec, SteerEvalSpec};
use dillo_steer::Describe;

mod common;

fn spec() -> SteerEvalSpec {
    SteerEvalSpec {
        controls: vec!["deterministic".into(), "medoid".into()],
        ..common::shipped_critic_run(2, 0)
    }
}

#[test]
fn the_shipped_critic_steers_paired_episodes_beside_its_controls() {
    dillo_policy::set_threads(Some(1));
    let mut notes = Vec::new();
    let run = run_steer_eval(&spec(), &mut (), |n| notes.push(n.to_string())).unwrap();
    let r = &run.file.report;
    assert!(run.file.judge.starts_with("critic "), "{}", run.file.judge);
    assert_eq!((r.base.episodes, r.steered.episodes), (2, 2));
    assert!(r.common_random_numbers);
    assert_eq!(
        r.controls.keys().cloned().collect::<Vec<_>>(),
        ["deterministic", "medoid"]
    );
    assert!(run.table.contains("medoid"), "{}", run.table);
    assert!(notes.is_empty(), "{notes:?}");
    // The critic has no descriptions: asking for them is noted, not an error.
    let described = SteerEvalSpec {
        describe: Describe::Chosen,
        episodes: 1,
        controls: vec![],
        ..spec()
    };
    run_steer_eval(&described, &mut (), |n| notes.push(n.to_string())).unwrap();
    assert!(
        notes.iter().any(|n| n.contains("no descriptions")),
        "{notes:?}"
    );
}

#[test]
fn bad_runs_are_refused_before_any_episode() {
    let err = |s: SteerEvalSpec| match run_steer_eval(&s, &mut (), |_| {}) {
        Ok(_) => panic!("accepted"),
        Err(e) => e.to_string(),
    };
    let e = err(SteerEvalSpec {
        episodes: 0,
        ..spec()
    });
    assert!(e.contains("at least 1"), "{e}");
    let e = err(SteerEvalSpec {
        controls: vec!["value-oracle".into()],
        ..spec()
    });
    assert!(e.contains("needs a value model"), "{e}");
    let e = err(SteerEvalSpec {
        controls: vec!["clairvoyant".into()],
        ..spec()
    });
    assert!(e.contains("clairvoyant"), "{e}");
    let e = err(SteerEvalSpec {
        judge: JudgeSpec::Critic(PathBuf::from("/nonexistent/critic")),
        ..spec()
    });
    assert!(e.contains("/nonexistent/critic"), "{e}");
    let e = err(SteerEvalSpec {
        shipped: PathBuf::from("/nonexistent/shipped"),
        ..spec()
    });
    assert!(e.contains("loading the policy"), "{e}");
}

#[test]
fn a_student_judge_runs_with_fast_inference_when_asked() {
    dillo_policy::set_threads(Some(1));
    dillo_lm::set_threads(1);
    let run = run_steer_eval(
        &SteerEvalSpec {
            judge: JudgeSpec::Student(common::shipped_drawer().join("student")),
            episodes: 1,
            controls: vec![],
            fast: dillo_model::FastInference {
                int8_inputs: true,
                merge_adapters: true,
            },
            ..spec()
        },
        &mut (),
        |_| {},
    )
    .unwrap();
    assert!(
        run.file.judge.ends_with("(int8 inputs, adapters merged)"),
        "{}",
        run.file.judge
    );
    assert_eq!(run.file.report.steered.episodes, 1);
    assert!(run.file.report.decisions > 0);
}
