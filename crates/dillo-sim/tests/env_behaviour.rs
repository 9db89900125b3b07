//! Behaviour of the MetaWorld environments beyond parity: input validation, observation layout,
//! snapshots, privileged state, rewards and the scripted experts.
use dillo_sim::experts::ScriptedExpert;
use dillo_sim::{Env, MetaWorldEnv, Reset, SimError, Task, TaskVariant};

fn env_and_variant(task: Task, index: usize) -> (MetaWorldEnv, TaskVariant) {
    let env = MetaWorldEnv::new(task).expect("scene loads (run scripts/setup.sh first)");
    (env, TaskVariant::mt1(task, 42, index).unwrap())
}

#[test]
fn bad_actions_are_rejected_with_a_clear_error() {
    let (mut env, v) = env_and_variant(Task::Soccer, 0);
    let err = env.step(&[0.0; 4]).unwrap_err();
    assert!(matches!(err, SimError::NotReady(_)), "{err}");
    env.reset(&Reset::variant(&v)).unwrap();
    let err = env.step(&[0.0; 3]).unwrap_err().to_string();
    assert!(err.contains("expected 4 values, got 3"), "{err}");
    let err = env
        .step(&[0.0, 0.0, f32::NAN, 0.0])
        .unwrap_err()
        .to_string();
    assert!(err.contains("NaN"), "{err}");
    // The rejected actions did not advance the episode.
    assert_eq!(env.privileged_state().unwrap().step, 0);
}

#[test]
fn bad_variants_are_rejected() {
    let (mut env, _) = env_and_variant(Task::Soccer, 0);
    let short = TaskVariant::from_params(0, vec![0.0, 0.6, 0.03]);
    let err = env.reset(&Reset::variant(&short)).unwrap_err().to_string();
    assert!(err.contains("needs a reset vector of 6 values"), "{err}");
    let too_close = TaskVariant::from_params(0, vec![0.0, 0.7, 0.03, 0.0, 0.8, 0.0]);
    let err = env
        .reset(&Reset::variant(&too_close))
        .unwrap_err()
        .to_string();
    assert!(err.contains("within 0.15 m"), "{err}");
    let nan = TaskVariant::from_params(0, vec![f64::NAN, 0.7, 0.03, 0.0, 0.8, 0.0]);
    assert!(env.reset(&Reset::variant(&nan)).is_err());
    assert!(TaskVariant::mt1(Task::Soccer, 42, 50).is_err());
    // MetaWorld has no stored initial states to start from.
    let err = env.reset(&Reset::init_state(3)).unwrap_err().to_string();
    assert!(err.contains("not from a stored initial state"), "{err}");
}

#[test]
fn a_reset_seed_changes_nothing_on_metaworld() {
    let (mut env, v) = env_and_variant(Task::DrawerOpen, 2);
    let plain = env.reset(&Reset::variant(&v)).unwrap();
    let seeded = env.reset(&Reset::variant(&v).with_seed(7)).unwrap();
    assert_eq!(plain, seeded);
}

#[test]
fn observation_layout_matches_metaworld() {
    for task in Task::ALL {
        let (mut env, v) = env_and_variant(task, 3);
        let obs = env.reset(&Reset::variant(&v)).unwrap();
        assert_eq!(obs.len(), 39);
        // Reset: the previous frame is a copy of the current one.
        assert_eq!(obs[0..18], obs[18..36], "{task}");
        // Unused second-object slots are zero.
        assert!(obs[11..18].iter().all(|&x| x == 0.0));
        let p = env.privileged_state().unwrap();
        assert_eq!(obs[0..3], p.hand);
        assert_eq!(obs[4..7], p.object_pos);
        assert_eq!(obs[36..39], p.goal);
        assert!((0.0..=1.0).contains(&obs[3]));
        // The object quaternion is a unit quaternion.
        let qn: f64 = obs[7..11].iter().map(|q| q * q).sum();
        assert!((qn - 1.0).abs() < 1e-9, "{task}: |q|^2 = {qn}");

        let step = env.step(&[0.5, 0.0, 0.0, -1.0]).unwrap();
        // After a step, [18:36] holds the previous frame.
        assert_eq!(step.obs[18..36], obs[0..18], "{task}");
        // The hand moved right (+x) under a +x action.
        assert!(step.obs[0] > obs[0], "{task}");
        assert!(!step.terminated && !step.truncated);
    }
}

#[test]
fn drawer_goal_is_in_front_of_the_closed_drawer() {
    let (mut env, v) = env_and_variant(Task::DrawerOpen, 0);
    let obs = env.reset(&Reset::variant(&v)).unwrap();
    let p = &v.params;
    assert!((obs[36] - p[0]).abs() < 1e-12);
    assert!((obs[37] - (p[1] - 0.36)).abs() < 1e-12);
    assert!((obs[38] - 0.09).abs() < 1e-12);
    // The closed drawer's handle is about 0.19 m behind the goal: not a success yet.
    let s = env.privileged_state().unwrap();
    assert!(!s.success && (s.obj_to_target - 0.19).abs() < 0.01, "{s:?}");
}

#[test]
fn episodes_truncate_at_500_steps_and_then_refuse_to_step() {
    let (mut env, v) = env_and_variant(Task::DrawerOpen, 1);
    env.reset(&Reset::variant(&v)).unwrap();
    for t in 1..=500 {
        let s = env.step(&[0.0, 0.0, 0.0, 0.0]).unwrap();
        assert_eq!(s.truncated, t == 500);
    }
    let err = env.step(&[0.0; 4]).unwrap_err().to_string();
    assert!(err.contains("call reset"), "{err}");
}

#[test]
fn snapshot_and_restore_replay_bit_for_bit() {
    for task in Task::ALL {
        let (mut env, v) = env_and_variant(task, 5);
        let expert = ScriptedExpert::new(task);
        let mut obs = env.reset(&Reset::variant(&v)).unwrap();
        for _ in 0..40 {
            obs = env.step(&expert.act(&obs)).unwrap().obs;
        }
        let snap = env.snapshot().unwrap();
        let mut first = Vec::new();
        let mut o = obs.clone();
        for _ in 0..60 {
            let s = env.step(&expert.act(&o)).unwrap();
            o = s.obs.clone();
            first.push((s.obs, s.reward, s.success));
        }
        // Restore into a different, freshly reset environment of the same task.
        let (mut other, v2) = env_and_variant(task, 9);
        other.reset(&Reset::variant(&v2)).unwrap();
        other.restore(&snap).unwrap();
        assert_eq!(other.last_obs().unwrap(), obs.as_slice());
        let mut o = obs.clone();
        for (i, want) in first.iter().enumerate() {
            let s = other.step(&expert.act(&o)).unwrap();
            o = s.obs.clone();
            assert_eq!(
                (s.obs, s.reward, s.success),
                *want,
                "{task} step {i} after restore"
            );
        }
        // Snapshots survive JSON.
        let json = serde_json::to_string(&snap).unwrap();
        let back: dillo_sim::Snapshot = serde_json::from_str(&json).unwrap();
        assert_eq!(back, snap);
    }
}

#[test]
fn snapshots_of_another_task_are_refused() {
    let (mut soccer, v) = env_and_variant(Task::Soccer, 0);
    soccer.reset(&Reset::variant(&v)).unwrap();
    let snap = soccer.snapshot().unwrap();
    let (mut drawer, _) = env_and_variant(Task::DrawerOpen, 0);
    let err = drawer.restore(&snap).unwrap_err().to_string();
    assert!(err.contains("snapshot is of soccer-v3"), "{err}");
    let mut bad = snap.clone();
    bad.physics.pop();
    let err = soccer.restore(&bad).unwrap_err().to_string();
    assert!(err.contains("physics state has"), "{err}");
}

#[test]
fn rewards_rise_as_the_expert_works_and_success_is_reported() {
    for task in Task::ALL {
        let (mut env, v) = env_and_variant(task, 0);
        let expert = ScriptedExpert::new(task);
        let mut obs = env.reset(&Reset::variant(&v)).unwrap();
        let first = env.step(&expert.act(&obs)).unwrap();
        obs = first.obs.clone();
        let mut best = first.reward;
        let mut succeeded_at = None;
        for t in 2..=500 {
            let s = env.step(&expert.act(&obs)).unwrap();
            assert!(
                (0.0..=10.0).contains(&s.reward),
                "{task}: reward {}",
                s.reward
            );
            best = best.max(s.reward);
            obs = s.obs;
            if s.success {
                succeeded_at.get_or_insert(t);
                assert!(env.privileged_state().unwrap().success);
            }
        }
        assert!(succeeded_at.is_some(), "{task}: expert failed variant 0");
        assert!(best > first.reward, "{task}: reward never improved");
    }
}

#[test]
fn pushing_the_ball_moves_it_and_the_teacher_can_see_contact_state() {
    let (mut env, v) = env_and_variant(Task::Soccer, 2);
    let expert = ScriptedExpert::new(Task::Soccer);
    let mut obs = env.reset(&Reset::variant(&v)).unwrap();
    let start = env.privileged_state().unwrap().object_pos;
    for _ in 0..150 {
        obs = env.step(&expert.act(&obs)).unwrap().obs;
    }
    let s = env.privileged_state().unwrap();
    let moved =
        ((s.object_pos[0] - start[0]).powi(2) + (s.object_pos[1] - start[1]).powi(2)).sqrt();
    assert!(moved > 0.02, "ball moved only {moved} m");
    let qn: f64 = s.object_quat.iter().map(|q| q * q).sum();
    assert!((qn - 1.0).abs() < 1e-9);
}
