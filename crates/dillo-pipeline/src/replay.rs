//! Replaying a labelled groups folder: its base episodes run again with the labelling run's
//! recorded seed, N, stride, window and variants, and at each labelled state a caller's scorer
//! simulates the N candidates from a snapshot. The replayed candidates must equal the stored ones,
//! so a scorer's numbers line up with the stored q state by state. The value-model teacher
//! ([`crate::value`]) and the outcome cues ([`crate::cues`]) are such scorers.
use std::path::Path;

use dillo_policy::Policy;
use dillo_sim::{Env, MetaWorldEnv, Reset, Snapshot, Task, TaskVariant};

use crate::{PipelineError, Result};

/// One labelled state met again by a replay.
#[derive(Debug, Clone)]
pub struct ReplayedState {
    /// `(episode_id, decision_index)` of the state.
    pub key: (u64, u32),
    /// The stored q of its candidates, in candidate order.
    pub q: Vec<f64>,
    /// The scorer's values for each candidate (one vector per candidate).
    pub scores: Vec<Vec<f64>>,
}

/// What [`replay_groups`] met.
#[derive(Debug, Clone)]
pub struct Replay {
    pub states: Vec<ReplayedState>,
    /// Environment steps the scorer reported (its candidates' simulation).
    pub candidate_steps: u64,
}

fn config_u64(c: &serde_json::Value, path: &[&str]) -> Option<u64> {
    path.iter().try_fold(c, |v, k| v.get(k))?.as_u64()
}

/// Replay the base episodes of the labelling run behind `groups` and call `score(env, snapshot,
/// chunks)` at each labelled state, with a second simulator for the candidates (`env` is left as
/// the scorer leaves it; the base episode runs on its own). `score` returns one vector per
/// candidate and the environment steps it took. Errors name `stage`; a state that does not
/// replay to its stored candidates is an error naming it.
pub fn replay_groups(
    task: Task,
    policy: &dyn Policy,
    groups: &Path,
    stage: &'static str,
    mut score: impl FnMut(&mut dyn Env, &Snapshot, &[Vec<f32>]) -> Result<(Vec<Vec<f64>>, u64)>,
    mut progress: impl FnMut(usize, usize),
) -> Result<Replay> {
    use dillo_data::groups::{by_group, GroupsDir};
    let dir = GroupsDir::open(groups).map_err(|e| PipelineError::artifact(groups, e))?;
    let c = &dir.info().config;
    let missing = |what: &str| PipelineError::artifact(groups, format!("its config has no {what}"));
    let episodes = config_u64(c, &["episodes"]).ok_or_else(|| missing("episodes"))? as usize;
    let variant_seed =
        config_u64(c, &["inputs", "variant_seed"]).ok_or_else(|| missing("inputs.variant_seed"))?;
    let seed = config_u64(c, &["teacher", "seed"]).ok_or_else(|| missing("teacher.seed"))?;
    let n = config_u64(c, &["teacher", "n"]).ok_or_else(|| missing("teacher.n"))? as usize;
    let stride = config_u64(c, &["teacher", "stride"]).unwrap_or(1).max(1) as usize;
    let until = config_u64(c, &["teacher", "label_until_step"]).map(|v| v as usize);
    let rows = dir
        .read_all()
        .map_err(|e| PipelineError::artifact(groups, e))?;
    let mut stored = std::collections::HashMap::new();
    for g in by_group(&rows) {
        stored.insert((g[0].episode_id, g[0].decision_index), g);
    }
    let variants = TaskVariant::mt1_all(task, variant_seed as u32);
    let mut env = MetaWorldEnv::new(task).map_err(|e| PipelineError::stage(stage, e))?;
    let mut judge_env = MetaWorldEnv::new(task).map_err(|e| PipelineError::stage(stage, e))?;
    let sim = |e: dillo_sim::SimError| PipelineError::stage(stage, e);
    let pol = |e: dillo_policy::PolicyError| PipelineError::stage(stage, e);
    let max_steps = env.spec().max_episode_steps;
    let (mut states, mut candidate_steps) = (Vec::new(), 0u64);
    for episode in 0..episodes {
        let mut obs = env
            .reset(&Reset::variant(&variants[episode % variants.len()]))
            .map_err(sim)?;
        let (mut steps, mut decision) = (0usize, 0u32);
        while steps < max_steps {
            let mut rng = dillo_policy::decision_rng(seed, episode as u64, decision as u64);
            let z = policy.encode(task.name(), &obs).map_err(pol)?;
            let chunks: Vec<Vec<f32>> = policy
                .propose(&z, task.name(), &obs, n, &mut rng)
                .map_err(pol)?
                .into_iter()
                .map(dillo_policy::ActionChunk::into_vec)
                .collect();
            let in_window = until.is_none_or(|u| steps < u);
            if in_window && decision as usize % stride == 0 {
                let key = (episode as u64, decision);
                let group = stored.get(&key).ok_or_else(|| {
                    PipelineError::artifact(
                        groups,
                        format!("no stored state for episode {episode} decision {decision}"),
                    )
                })?;
                if group.iter().map(|r| &r.chunk).ne(chunks.iter()) {
                    return Err(PipelineError::artifact(
                        groups,
                        format!(
                            "episode {episode} decision {decision}: the replayed candidates differ \
                             from the stored ones (another policy or settings)"
                        ),
                    ));
                }
                let snap = env.snapshot().map_err(sim)?;
                let (scores, steps) = score(&mut judge_env, &snap, &chunks)?;
                candidate_steps += steps;
                states.push(ReplayedState {
                    key,
                    q: group.iter().map(|r| r.q).collect(),
                    scores,
                });
            }
            decision += 1;
            let end = dillo_sim::step_chunk(&mut env, &chunks[0], policy.action_dim(), usize::MAX)
                .map_err(sim)?;
            steps += end.steps;
            // Past the labelling window nothing more is labelled: the rest of the episode can go.
            if end.success || end.ended || until.is_some_and(|u| steps >= u) {
                break;
            }
            obs = end.obs;
        }
        progress(episode + 1, episodes);
    }
    if states.len() != stored.len() {
        return Err(PipelineError::artifact(
            groups,
            format!(
                "the replay met {} labelled states, the folder holds {}",
                states.len(),
                stored.len()
            ),
        ));
    }
    Ok(Replay {
        states,
        candidate_steps,
    })
}
