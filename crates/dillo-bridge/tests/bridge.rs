//! The bridge against `bridges/toy_env.py`, a real Python process speaking the protocol.
use std::path::PathBuf;
use std::time::{Duration, Instant};

use dillo_bridge::{BridgeCommand, BridgeEnv, BridgeError, BridgePool};
use dillo_sim::{Env, Reset, TaskVariant};

fn toy(env: &[(&str, &str)]) -> BridgeCommand {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../bridges/toy_env.py");
    let mut c = BridgeCommand::new("python3", &[script.to_str().unwrap()]);
    c.env = env
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    c.startup_timeout = Duration::from_secs(30);
    c.timeout = Duration::from_secs(5);
    c
}

/// Steer the point mass toward the goal until success or the step limit.
fn run_to_goal(env: &mut BridgeEnv, init_state: usize) -> (bool, usize) {
    let mut obs = env.reset(&Reset::init_state(init_state)).unwrap();
    for t in 1..=100 {
        let a = [
            ((obs[2] - obs[0]) * 5.0) as f32,
            ((obs[3] - obs[1]) * 5.0) as f32,
        ];
        let s = env.step(&a).unwrap();
        if s.success {
            return (true, t);
        }
        obs = s.obs;
    }
    (false, 100)
}

#[test]
fn hello_reset_step_privileged_and_render_work_end_to_end() {
    let mut env = BridgeEnv::spawn(&toy(&[]), Some("reach-far")).unwrap();
    let h = env.hello().clone();
    assert_eq!(
        (h.name.as_str(), h.obs_dim, h.action_dim),
        ("toy-reach", 4, 2)
    );
    assert_eq!(h.tasks, ["reach-far", "reach-near"]);
    assert_eq!(env.spec().obs_dim, 4);
    let (ok, steps) = run_to_goal(&mut env, 3);
    assert!(ok, "the controller reaches the goal");
    assert!(
        (14..=20).contains(&steps),
        "0.8 m at 0.05 m a step: {steps}"
    );
    let p = env.privileged_state().unwrap();
    assert!(p.success && p.obj_to_target < 0.05, "{p:?}");
    assert_eq!(p.step, steps);
    let raw = env.privileged_json().unwrap();
    assert!(raw["objects"]["mass"].is_array(), "{raw}");
    let f = env.render("top", 16, 8).unwrap();
    assert_eq!((f.width, f.height, f.rgb.len()), (16, 8, 16 * 8 * 3));
    assert_eq!(
        f.rgb.iter().filter(|&&b| b == 255).count(),
        3,
        "one white pixel"
    );
    assert!(env
        .render("side", 16, 8)
        .unwrap_err()
        .to_string()
        .contains("no camera 'side'"));
    assert!(env.bench_in_process(100).unwrap() > 0.0);
    // The scripted expert drives the point mass to the goal by itself.
    env.reset_task("reach-near", 5).unwrap();
    let mut reached = false;
    for _ in 0..20 {
        let a = env.expert_action().unwrap();
        if env.step_raw(&a).unwrap().2 & 1 != 0 {
            reached = true;
            break;
        }
    }
    assert!(reached, "the toy expert reaches the goal");
    env.close();
}

#[test]
fn snapshot_and_restore_replay_identically() {
    let mut env = BridgeEnv::spawn(&toy(&[]), Some("reach-near")).unwrap();
    env.reset(&Reset::init_state(1)).unwrap();
    env.step(&[0.3, -0.2]).unwrap();
    let snap = env.snapshot().unwrap();
    let a = env.step(&[1.0, 1.0]).unwrap();
    env.step(&[-1.0, 0.0]).unwrap();
    env.restore(&snap).unwrap();
    assert_eq!(env.step(&[1.0, 1.0]).unwrap(), a);
    let other = BridgeEnv::spawn(&toy(&[]), Some("reach-far")).unwrap();
    let mut other = other;
    let e = other.restore(&snap).unwrap_err().to_string();
    assert!(e.contains("taken on toy-reach/reach-near"), "{e}");
}

#[test]
fn bad_requests_get_clear_errors_and_the_process_keeps_serving() {
    let mut env = BridgeEnv::spawn(&toy(&[]), None).unwrap();
    assert_eq!(env.task(), "reach-far");
    let e = env.set_task("fly").unwrap_err().to_string();
    assert!(
        e.contains("no task 'fly'") && e.contains("reach-near"),
        "{e}"
    );
    let e = env.step_raw(&[0.0, 0.0]).unwrap_err().to_string();
    assert!(e.contains("step before reset"), "{e}");
    env.reset_task("reach-near", 0).unwrap();
    let e = env.step(&[0.0, 0.0, 0.0]).unwrap_err().to_string();
    assert!(
        e.contains("action of 3 values") && e.contains("takes 2"),
        "{e}"
    );
    let e = env.step(&[f32::NAN, 0.0]).unwrap_err().to_string();
    assert!(e.contains("value 0 is NaN"), "{e}");
    // A Python exception comes back as a refusal; the process answers the next request.
    let e = env.restore_state(&[1.0]).unwrap_err();
    assert!(matches!(e, BridgeError::Refused { .. }), "{e}");
    assert!(e.to_string().contains("refused 'restore'"), "{e}");
    env.reset_task("reach-near", 2).unwrap();
    assert!(env.step(&[0.1, 0.1]).is_ok());
    // Through the Env trait: a stored initial state (or a variant naming one by its index), a
    // seed sent along, and a reset vector refused by name.
    let by_state = env.reset(&Reset::init_state(2)).unwrap();
    let by_index = env
        .reset(&Reset::variant(&TaskVariant::from_params(2, vec![])))
        .unwrap();
    let seeded = env.reset(&Reset::init_state(2).with_seed(11)).unwrap();
    assert_eq!(by_state, by_index);
    assert_eq!(by_state, seeded);
    let e = env
        .reset(&Reset::variant(&TaskVariant::from_params(
            0,
            vec![0.1, 0.2],
        )))
        .unwrap_err()
        .to_string();
    assert!(e.contains("not from a reset vector"), "{e}");
    assert!(env.step(&[0.1, 0.1]).is_ok());
}

#[test]
fn a_crash_names_the_exit_status_and_quotes_stderr() {
    let mut env =
        BridgeEnv::spawn(&toy(&[("TOY_CRASH_AT_STEP", "3")]), Some("reach-near")).unwrap();
    env.reset(&Reset::init_state(0)).unwrap();
    env.step(&[0.0, 0.0]).unwrap();
    env.step(&[0.0, 0.0]).unwrap();
    let e = env.step(&[0.0, 0.0]).unwrap_err().to_string();
    assert!(
        e.contains("ended during 'step'") && e.contains("exit status: 3"),
        "{e}"
    );
    assert!(e.contains("toy env starting"), "stderr is quoted: {e}");
    // Every later request fails the same way instead of hanging.
    let e = env.privileged_state().unwrap_err().to_string();
    assert!(e.contains("ended during 'privileged'"), "{e}");
}

#[test]
fn a_hung_process_is_killed_at_the_deadline() {
    let mut cmd = toy(&[("TOY_HANG_AT_STEP", "1")]);
    cmd.timeout = Duration::from_millis(600);
    let mut env = BridgeEnv::spawn(&cmd, Some("reach-near")).unwrap();
    env.reset(&Reset::init_state(0)).unwrap();
    let t0 = Instant::now();
    let e = env.step(&[0.0, 0.0]).unwrap_err().to_string();
    assert!(t0.elapsed() < Duration::from_secs(5), "{:?}", t0.elapsed());
    assert!(
        e.contains("did not answer 'step' within 600ms") && e.contains("killed"),
        "{e}"
    );
    let mut slow = toy(&[("TOY_SLOW_HELLO", "5")]);
    slow.startup_timeout = Duration::from_millis(500);
    let e = BridgeEnv::spawn(&slow, None).err().unwrap().to_string();
    assert!(e.contains("did not answer 'hello'"), "{e}");
}

#[test]
fn a_missing_program_or_a_non_bridge_program_fails_clearly() {
    let e = BridgeEnv::spawn(&BridgeCommand::new("/nonexistent/python", &[]), None)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("cannot start environment process `/nonexistent/python`"),
        "{e}"
    );
    // `true` exits at once without answering.
    let e = BridgeEnv::spawn(&BridgeCommand::new("true", &[]), None)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("ended during 'hello'"), "{e}");
}

#[test]
fn a_pool_spreads_episodes_over_processes_in_order() {
    let items: Vec<usize> = (0..6).collect();
    let mut pool = BridgePool::spawn(&toy(&[]), 2, Some("reach-far")).unwrap();
    assert_eq!(pool.len(), 2);
    let parallel = pool
        .map(items.clone(), |env, i| -> Result<_, String> {
            Ok((i, run_to_goal(env, i)))
        })
        .unwrap();
    let mut one = BridgeEnv::spawn(&toy(&[]), Some("reach-far")).unwrap();
    let serial: Vec<_> = items
        .iter()
        .map(|&i| (i, run_to_goal(&mut one, i)))
        .collect();
    assert_eq!(parallel, serial);
    let e = pool
        .map(items, |_, i| {
            if i == 4 {
                Err(format!("item {i}"))
            } else {
                Ok(i)
            }
        })
        .unwrap_err();
    assert_eq!(e, "item 4");
}

#[test]
fn expert_demonstrations_are_recorded_deterministically_and_saved() {
    use dillo_bridge::demos::{self, DemoConfig, DemoIndex};
    let cfg = DemoConfig {
        tasks: vec!["reach-near".into(), "reach-far".into()],
        episodes_per_task: 3,
        action_noise: 0.3,
        post_success_steps: 2,
        seed: 5,
    };
    let mut one = BridgePool::spawn(&toy(&[]), 1, None).unwrap();
    let mut two = BridgePool::spawn(&toy(&[]), 2, None).unwrap();
    let a = demos::record(&mut one, &cfg, |_| {}).unwrap();
    let b = demos::record(&mut two, &cfg, |_| {}).unwrap();
    let facts = |v: &[demos::DemoEpisode]| -> Vec<_> {
        v.iter()
            .map(|e| {
                (
                    e.task.clone(),
                    e.init_state,
                    e.success_step,
                    e.obs.clone(),
                    e.actions.clone(),
                )
            })
            .collect()
    };
    assert!(
        facts(&a) == facts(&b),
        "the same episodes whatever the number of workers"
    );
    assert_eq!(a.len(), 6);
    assert!(
        a.iter().all(|e| e.success),
        "the toy expert always succeeds"
    );
    let e = &a[0];
    assert_eq!(
        e.steps,
        e.success_step.unwrap() + 3,
        "2 steps recorded after success"
    );
    assert_eq!((e.obs.len(), e.actions.len()), (e.steps, e.steps));
    // Labels are the clean expert actions; the noise moved the executed ones off them.
    let clean_first = [
        (e.obs[0][2] * 5.0).clamp(-1.0, 1.0),
        (e.obs[0][3] * 5.0).clamp(-1.0, 1.0),
    ];
    assert!((e.actions[0][0] - clean_first[0]).abs() < 1e-12);
    assert!((e.actions[0][1] - clean_first[1]).abs() < 1e-12);
    let no_noise = demos::record(
        &mut one,
        &DemoConfig {
            action_noise: 0.0,
            ..cfg.clone()
        },
        |_| {},
    )
    .unwrap();
    assert_ne!(no_noise[0].obs, e.obs);

    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demos");
    let hello = BridgeEnv::spawn(&toy(&[]), None).unwrap().hello().clone();
    demos::save(&out, &hello, &cfg, &a, "test").unwrap();
    let index: DemoIndex =
        serde_json::from_str(&std::fs::read_to_string(out.join("demos.json")).unwrap()).unwrap();
    let rows: usize = a.iter().map(|e| e.steps).sum();
    assert_eq!(
        std::fs::metadata(out.join("obs.f64")).unwrap().len() as usize,
        rows * 4 * 8
    );
    assert_eq!(
        std::fs::metadata(out.join("actions.f64")).unwrap().len() as usize,
        rows * 2 * 8
    );
    assert_eq!(
        index.per_task,
        [
            ("reach-near".to_string(), 3, 3),
            ("reach-far".to_string(), 3, 3)
        ]
    );
    assert_eq!(index.episodes[1].offset, Some(a[0].steps));
    let bad = DemoConfig {
        action_noise: f64::NAN,
        ..cfg
    };
    assert!(demos::record(&mut one, &bad, |_| {})
        .unwrap_err()
        .to_string()
        .contains("finite"));
}

#[test]
fn the_benchmark_times_both_ways_and_its_report_reads_back() {
    let r = dillo_bridge::bench::run_bench(&toy(&[]), None, 30, 2).unwrap();
    assert_eq!((r.steps, r.workers), (30, 2));
    assert!(r.bridged_ms_per_step > 0.0 && r.in_process_ms_per_step >= 0.0);
    let d = r.bridged_ms_per_step - r.in_process_ms_per_step;
    assert!((r.overhead_ms_per_step - d).abs() < 1e-9);
    assert!(r.pool_steps_per_s.is_some_and(|s| s > 0.0));
    let back: dillo_bridge::bench::BenchReport =
        serde_json::from_str(&serde_json::to_string(&r).unwrap()).unwrap();
    assert_eq!(back, r);
    assert!(r.to_string().contains("bridge overhead"));
    assert!(dillo_bridge::bench::run_bench(&toy(&[]), None, 0, 0).is_err());
}
