//! The oracle judge simulates each candidate from the state it was shown: a chunk of the scripted
//! expert's actions (toward the drawer handle) is Positive, holding still is Negative, and judging
//! leaves the caller's simulator untouched.
use dillo_sim::experts::ScriptedExpert;
use dillo_sim::{Env, MetaWorldEnv, Reset, Task, TaskVariant};
use dillo_steer::oracle::OracleJudge;
use dillo_steer::Judge;

#[test]
fn the_oracle_accepts_progress_and_refuses_standing_still() {
    let task = Task::DrawerOpen;
    let mut env = MetaWorldEnv::new(task).unwrap();
    let obs = env
        .reset(&Reset::variant(&TaskVariant::mt1(task, 42, 3).unwrap()))
        .unwrap();
    let oracle = OracleJudge::new(task, 5, 4).unwrap();
    assert!(
        oracle.judge(task.name(), &[0.0], &[vec![0.0; 20]]).is_err(),
        "no state shown yet"
    );
    oracle.observe(&env).unwrap();
    // The expert's first action, held for the five steps of a chunk: it heads for the handle.
    let a = ScriptedExpert::new(task).act(&obs);
    let toward: Vec<f32> = (0..5).flat_map(|_| a.iter().copied()).collect();
    let still = vec![0.0f32; 20];
    let before = env.privileged_state().unwrap();
    let v = oracle.judge(task.name(), &[0.0], &[toward, still]).unwrap();
    assert!(v[0].positive && v[0].p_positive == 1.0, "{v:?}");
    assert!(!v[1].positive && v[1].p_positive == 0.0, "{v:?}");
    assert_eq!(
        env.privileged_state().unwrap(),
        before,
        "the caller's simulator is untouched"
    );
}
