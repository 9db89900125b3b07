//! The bridge against the real LIBERO (`make test-libero`; needs `scripts/setup.sh libero`).
//! Ignored in `make test`: the venv is 2.1 GB and a LIBERO episode takes seconds.
use dillo_bridge::{libero, BridgeEnv};
use dillo_sim::{Env, Reset};

fn libero_object() -> BridgeEnv {
    let cmd = libero::libero_command(Some("libero_object")).expect("run scripts/setup.sh libero");
    BridgeEnv::spawn(&cmd, None).expect("the LIBERO adapter starts")
}

#[test]
#[ignore = "needs the LIBERO venv (make test-libero)"]
fn libero_object_resets_steps_snapshots_and_renders() {
    let mut env = libero_object();
    let h = env.hello().clone();
    assert_eq!(h.name, "libero");
    assert_eq!(h.action_dim, 7);
    assert_eq!(h.tasks.len(), 10, "{:?}", h.tasks);
    assert!(h.tasks.iter().all(|t| t.starts_with("libero_object/")));
    let task = h.tasks[0].clone();
    let obs = env.reset_task(&task, 0).unwrap();
    assert_eq!(obs.len(), h.obs_dim);
    assert!(obs.iter().all(|x| x.is_finite()));
    let raw = env.privileged_json().unwrap();
    assert!(
        raw["objects"].as_object().is_some_and(|o| !o.is_empty()),
        "{raw}"
    );
    assert!(
        raw["language"].as_str().is_some_and(|s| !s.is_empty()),
        "{raw}"
    );
    // Reset is deterministic for a given initial state.
    assert_eq!(env.reset_task(&task, 0).unwrap(), obs);
    assert_ne!(env.reset_task(&task, 1).unwrap(), obs);

    env.reset(&Reset::init_state(0)).unwrap();
    let a = [0.3, -0.2, 0.1, 0.0, 0.0, 0.0, -1.0];
    env.step(&a).unwrap();
    let snap = env.snapshot().unwrap();
    let next: Vec<_> = (0..3).map(|_| env.step(&a).unwrap().obs).collect();
    env.restore(&snap).unwrap();
    let again: Vec<_> = (0..3).map(|_| env.step(&a).unwrap().obs).collect();
    for (x, y) in next.iter().zip(&again) {
        let d = x
            .iter()
            .zip(y)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0, f64::max);
        assert!(
            d < 1e-9,
            "restore then the same actions: max difference {d}"
        );
    }
    if h.can_render {
        let cam = h.cameras[0].clone();
        let f = env.render(&cam, 64, 64).unwrap();
        assert_eq!(f.rgb.len(), 64 * 64 * 3);
        assert!(
            f.rgb.iter().any(|&b| b != f.rgb[0]),
            "the frame is not blank"
        );
    }
}

#[test]
#[ignore = "needs the LIBERO venv (make test-libero)"]
fn the_libero_object_expert_succeeds_through_the_bridge() {
    use dillo_bridge::demos::{record_episode, DemoConfig};
    let mut env = libero_object();
    assert!(env.hello().has_expert);
    let task = env.hello().tasks[0].clone();
    let cfg = DemoConfig {
        action_noise: 0.0,
        ..DemoConfig::default()
    };
    let wins = (0..3)
        .filter(|&i| record_episode(&mut env, &task, i, &cfg).unwrap().success)
        .count();
    assert!(
        wins >= 2,
        "the scripted expert succeeded in {wins} of 3 episodes of {task}"
    );
}

/// LIBERO-10's goals have several predicates: the adapter works on one at a time (the observation's
/// object and target are the active subgoal's) and its expert composes a primitive per subgoal.
#[test]
#[ignore = "needs the LIBERO venv (make test-libero)"]
fn a_libero_10_two_object_goal_is_reached_one_subgoal_at_a_time() {
    let cmd = libero::libero_command(Some("libero_10")).expect("run scripts/setup.sh libero");
    let mut env = BridgeEnv::spawn(&cmd, None).expect("the LIBERO adapter starts");
    assert_eq!(env.hello().tasks.len(), 10);
    assert_eq!(
        env.hello().max_steps,
        520,
        "LIBERO's own horizon for LIBERO-10"
    );
    let task = env
        .hello()
        .tasks
        .iter()
        .find(|t| t.ends_with("put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket"))
        .expect("the task is in LIBERO-10")
        .clone();
    let first = env.reset_task(&task, 1).unwrap();
    let subgoal = |env: &BridgeEnv| env.privileged_json().unwrap()["subgoal"].as_u64().unwrap();
    assert_eq!(subgoal(&env), 0);
    let mut snap = None;
    let mut success = false;
    for _ in 0..env.hello().max_steps {
        let a = env.expert_action().unwrap();
        let (obs, _, flags) = env.step_raw(&a).unwrap();
        if snap.is_none() && subgoal(&env) == 1 {
            // the first object is in the basket: the observation now names the second one
            assert_ne!(
                obs[9..12],
                first[9..12],
                "the manipulated object's position"
            );
            snap = Some(env.snapshot().unwrap());
        }
        if flags & 1 != 0 {
            success = true;
            break;
        }
    }
    assert!(
        success,
        "the compound expert put both objects in the basket"
    );
    // A snapshot taken on the second subgoal restores it, expert included.
    let snap = snap.expect("the first subgoal was reached");
    let run = |env: &mut BridgeEnv| -> Vec<Vec<f64>> {
        env.restore(&snap).unwrap();
        (0..5)
            .map(|_| {
                let a = env.expert_action().unwrap();
                env.step_raw(&a).unwrap().0
            })
            .collect()
    };
    let a = run(&mut env);
    assert_eq!(subgoal(&env), 1);
    let b = run(&mut env);
    let d = a
        .iter()
        .flatten()
        .zip(b.iter().flatten())
        .map(|(p, q)| (p - q).abs())
        .fold(0.0, f64::max);
    assert!(
        d < 1e-9,
        "restore then the expert again: max difference {d}"
    );
}
