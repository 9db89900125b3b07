//! The LIBERO pipeline against the real LIBERO (ignored in `make test`; `make test-libero` runs it
//! after setting up the LIBERO venv): an ACT policy's episode is collected through the bridge and
//! the geometric teacher describes every decision step from LIBERO's privileged state.
use std::time::Duration;

use dillo_bridge::{libero, BridgePool};
use dillo_libero::{act_net, collect};
use dillo_policy::act::ActPolicy;
use dillo_policy::{Device, Policy};
use dillo_teacher::{GeometricTeacher, Teacher, VerdictRule};

#[test]
#[ignore = "needs the LIBERO venv: make test-libero"]
fn a_libero_episode_is_collected_and_described_by_the_teacher() {
    dillo_policy::set_threads(Some(1));
    let mut cmd = libero::libero_command(Some("libero_object")).unwrap();
    cmd.startup_timeout = Duration::from_secs(300);
    cmd.timeout = Duration::from_secs(120);
    let mut pool = BridgePool::spawn(&cmd, 1, None).unwrap();
    let task = pool.envs_mut()[0].hello().tasks[0].clone();
    let dir = tempfile::tempdir().unwrap();
    let policy_dir = dir.path().join("act");
    ActPolicy::new(act_net(vec![task.clone()]), 0, &Device::Cpu)
        .unwrap()
        .save(&policy_dir)
        .unwrap();
    let cfg = collect::CollectConfig {
        episodes_per_task: 1,
        ..collect::CollectConfig::new(vec![policy_dir], vec![task.clone()])
    };
    let data = dir.path().join("data");
    let r = collect::collect(&mut pool, &cfg, &data, |_| {}).unwrap();
    let rows = dillo_data::Dataset::open(&data)
        .unwrap()
        .read_all()
        .unwrap();
    assert_eq!(rows.len(), r.tuples);
    assert_eq!(
        rows.len(),
        300 / 20,
        "an untrained policy runs to the step limit"
    );
    let teacher = GeometricTeacher::new(VerdictRule::Progress, 42);
    for s in &rows {
        assert_eq!((s.obs_t.len(), s.chunk.len()), (24, 20 * 7));
        assert!(
            s.goal.iter().any(|g| *g != 0.0),
            "the target's position is known"
        );
        assert_eq!(s.states.object_pos.len(), 3 * 21);
        let out = teacher.annotate(s).unwrap();
        assert!(
            out.description.contains("alphabet soup"),
            "the teacher names the task's object: {}",
            out.description
        );
    }
}
