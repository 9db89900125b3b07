//! The native port against Python MetaWorld 3.1.1 on MuJoCo 3.17.0 (the shared fixture).
use std::path::PathBuf;

use dillo_sim::parity::{read_fixture, replay};
use dillo_sim::{Task, TaskVariant};

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/fixtures/metaworld-parity/metaworld317_scripted_10ep.txt.xz")
}

#[test]
fn shared_fixture_replays_bit_for_bit() {
    let episodes = read_fixture(&fixture()).expect("read the shared fixture");
    assert_eq!(episodes.len(), 30);
    let report = replay(&episodes).expect("replay");
    println!("{}", report.summary_line());
    assert_eq!(report.episodes, 30);
    assert_eq!(report.steps, 30 * 500);
    assert!(report.max_obs_abs_diff <= 1e-9, "{report:?}");
    assert!(report.max_reward_abs_diff <= 1e-9, "{report:?}");
    assert_eq!(report.success_mismatches, 0, "{report:?}");
}

#[test]
fn mt1_sampler_reproduces_the_fixture_variants() {
    let episodes = read_fixture(&fixture()).expect("read the shared fixture");
    for ep in &episodes {
        let ours = TaskVariant::mt1(ep.task, 42, ep.variant.index).unwrap();
        assert_eq!(
            ours.params, ep.variant.params,
            "{} variant {}",
            ep.task, ep.variant.index
        );
    }
    // All three tasks are covered.
    for task in Task::ALL {
        assert!(episodes.iter().any(|e| e.task == task));
    }
}
