//! LIBERO's tasks and initial states as the pipeline uses them.
use dillo_policy::act::ActNet;

/// Length of the LIBERO adapter's observation (`bridges/libero/libero_adapter.py`).
pub const OBS_DIM: usize = 24;
/// Length of a LIBERO action (OSC_POSE delta: xyz, axis-angle, gripper).
pub const ACTION_DIM: usize = 7;
/// The observation's slices that become one ACT token each: the robot (end-effector position,
/// orientation and finger joints), the manipulated object's pose, the target's pose, and the
/// articulation joint (drawer slide or stove knob; 0 for the other tasks).
pub const OBS_TOKENS: [(usize, usize); 4] = [(0, 9), (9, 16), (16, 23), (23, 24)];

/// The observation's relative features `(a, b, n)` ([`ActNet::rel`]): the object's position
/// minus the end effector's, and the target's minus the object's. Where to go next is a
/// difference of positions; as raw differences (normalised afterwards) they keep the centimetre
/// precision a grasp needs.
pub const REL_FEATURES: [(usize, usize, usize); 2] = [(9, 0, 3), (16, 9, 3)];

/// LIBERO keeps 50 fixed initial states per task. The scripted demonstrations use the first
/// ten (`dillo bridge demos --episodes-per-task 10`) or, with `dillo libero demos`, sampled
/// placements from [`SAMPLED_FIRST_INIT`] on; every later stage starts from states no earlier
/// stage used:
///
/// | stage | initial states |
/// |---|---|
/// | demonstrations | 0-9, or sampled ones from 50 |
/// | ACT evaluation while training and per checkpoint | from 10 |
/// | decision-step collection | from 20 |
/// | steering (base vs steered) | from 35 |
pub const INIT_STATES: usize = 50;
/// First sampled initial state: from here on the adapter draws a fresh placement with LIBERO's
/// own sampler (seeded by the index) instead of loading a fixed state.
pub const SAMPLED_FIRST_INIT: usize = INIT_STATES;
/// First initial state of the ACT evaluations.
pub const EVAL_FIRST_INIT: usize = 10;
/// First initial state of the collection.
pub const COLLECT_FIRST_INIT: usize = 20;
/// First initial state of the steering episodes.
pub const STEER_FIRST_INIT: usize = 35;

/// The suite of a LIBERO task name (`libero_object/pick_up_...` -> `libero_object`).
pub fn suite_of(task: &str) -> &str {
    task.split_once('/').map_or(task, |(suite, _)| suite)
}

/// The ACT network for LIBERO's tasks: the MetaWorld defaults (64-wide, 2 + 2 layers, 20-step
/// chunks, 5 mixture modes) on the adapter's observation and action, plus the relative-position
/// tokens of [`REL_FEATURES`].
pub fn act_net(tasks: Vec<String>) -> ActNet {
    ActNet {
        tasks,
        obs_dim: OBS_DIM,
        action_dim: ACTION_DIM,
        tokens: OBS_TOKENS.to_vec(),
        rel: REL_FEATURES.to_vec(),
        ..ActNet::default()
    }
}

/// One episode of a plan: a task and the initial state it starts from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Episode {
    /// Task name, `"<suite>/<task>"`.
    pub task: String,
    /// Initial-state index (0..50).
    pub init_state: usize,
}

/// Every task from initial states `first .. first + per_task`, task by task; fails when that
/// runs past LIBERO's 50.
pub fn plan(tasks: &[String], first: usize, per_task: usize) -> crate::Result<Vec<Episode>> {
    if tasks.is_empty() || per_task == 0 {
        return Err(crate::LiberoError::Invalid(
            "an episode plan needs at least one task and one episode per task".into(),
        ));
    }
    if first + per_task > INIT_STATES {
        return Err(crate::LiberoError::Invalid(format!(
            "initial states {first}..{} run past LIBERO's {INIT_STATES} per task",
            first + per_task
        )));
    }
    Ok(tasks
        .iter()
        .flat_map(|t| {
            (first..first + per_task).map(move |i| Episode {
                task: t.clone(),
                init_state: i,
            })
        })
        .collect())
}

/// Group `(task, value)` pairs by suite, suites in order of first appearance.
pub fn by_suite<T>(items: impl IntoIterator<Item = (String, T)>) -> Vec<(String, Vec<T>)> {
    let mut out: Vec<(String, Vec<T>)> = Vec::new();
    for (task, v) in items {
        let suite = suite_of(&task);
        match out.iter_mut().find(|(s, _)| s == suite) {
            Some((_, vs)) => vs.push(v),
            None => out.push((suite.to_string(), vec![v])),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plans_stay_inside_the_fifty_initial_states() {
        let tasks = vec!["libero_object/a".to_string(), "libero_goal/b".to_string()];
        let p = plan(&tasks, 48, 2).unwrap();
        assert_eq!(p.len(), 4);
        assert_eq!((p[0].init_state, p[3].init_state), (48, 49));
        assert_eq!(p[2].task, "libero_goal/b");
        let e = plan(&tasks, 49, 2).unwrap_err().to_string();
        assert!(e.contains("49..51") && e.contains("50"), "{e}");
        assert!(plan(&[], 0, 1).is_err());
        assert!(plan(&tasks, 0, 0).is_err());
    }

    #[test]
    fn suites_group_in_order_of_appearance() {
        assert_eq!(suite_of("libero_spatial/pick_up_x"), "libero_spatial");
        assert_eq!(suite_of("plain"), "plain");
        let g = by_suite([
            ("libero_goal/a".to_string(), 1),
            ("libero_object/b".to_string(), 2),
            ("libero_goal/c".to_string(), 3),
        ]);
        assert_eq!(
            g,
            vec![
                ("libero_goal".to_string(), vec![1, 3]),
                ("libero_object".to_string(), vec![2])
            ]
        );
    }

    #[test]
    fn the_act_network_reads_the_whole_observation() {
        let net = act_net(vec!["libero_object/a".into()]);
        let covered: usize = net.tokens.iter().map(|(a, b)| b - a).sum();
        assert_eq!(covered, OBS_DIM);
        assert_eq!(net.tokens.last().unwrap().1, net.obs_dim);
        assert_eq!(net.action_dim, ACTION_DIM);
        // the relative features read the positions: hand [0:3], object [9:12], target [16:19]
        let mut obs = [0f32; OBS_DIM];
        obs[0..3].copy_from_slice(&[0.1, 0.2, 0.3]);
        obs[9..12].copy_from_slice(&[0.5, 0.2, 0.0]);
        obs[16..19].copy_from_slice(&[0.5, 0.6, 0.1]);
        let f = net.raw_features(&obs);
        assert_eq!(f.len(), OBS_DIM + 6);
        let rel: Vec<f32> = f[OBS_DIM..]
            .iter()
            .map(|x| (x * 1e4).round() / 1e4)
            .collect();
        assert_eq!(rel, vec![0.4, 0.0, -0.3, 0.0, 0.4, 0.1]);
        assert_eq!(net.token_ranges().len(), OBS_TOKENS.len() + 2);
        assert!(dillo_policy::act::ActPolicy::new(net, 0, &dillo_policy::Device::Cpu).is_ok());
    }
}
