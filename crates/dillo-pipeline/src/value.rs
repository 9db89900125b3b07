//! Fitting the value model of the counterfactual teacher's cheap variant
//! ([`dillo_teacher::value`]): V(privileged state) on the Monte-Carlo outcomes of the base policy's
//! own episodes, scored on episodes of other variants.
use std::path::Path;
use std::time::Instant;

use dillo_model::critic::{CriticConfig, GroupTrainConfig, MlpCritic, QGroup};
use dillo_model::groups::GroupLoss;
use dillo_policy::Policy;
use dillo_sim::{Env, MetaWorldEnv, Reset, Task, TaskVariant};
use dillo_teacher::value::{value_samples, ValueSample};
use serde::Serialize;

use crate::{PipelineError, Result};

/// Settings of a value-model fit.
#[derive(Debug, Clone)]
pub struct ValueFitConfig {
    /// Base-policy episodes to fit on. Default 200.
    pub episodes: usize,
    /// MT1 seed of their variants. Default 42 (the training list).
    pub variant_seed: u32,
    /// Episodes on other variants to score the fit on. Default 100.
    pub validation_episodes: usize,
    /// MT1 seed of those. Default 2042 (the validation variants).
    pub validation_variant_seed: u32,
    /// Seed of the policy's sampling (episode i uses the streams of `seed`, as steering does).
    /// Default 0.
    pub seed: u64,
    /// The network, its optimiser and the target's discount per step to success. Default: the
    /// critic's, with 64 states per batch.
    pub train: GroupTrainConfig,
}

impl Default for ValueFitConfig {
    fn default() -> Self {
        Self {
            episodes: 200,
            variant_seed: 42,
            validation_episodes: 100,
            validation_variant_seed: 2042,
            seed: 0,
            train: GroupTrainConfig {
                critic: CriticConfig::default(),
                loss: GroupLoss::default(),
                groups_per_batch: 64,
                members: 1,
            },
        }
    }
}

/// What a fit did and how well V separates the states of episodes that succeeded.
#[derive(Debug, Clone, Serialize)]
pub struct ValueFitReport {
    pub task: String,
    pub episodes: usize,
    pub samples: usize,
    /// Base-policy success on the fitting episodes.
    pub base_success: f64,
    pub validation_episodes: usize,
    pub validation_samples: usize,
    /// Base-policy success on the validation episodes.
    pub validation_base_success: f64,
    /// ROC AUC of V(s) for "the episode succeeded from s", over the validation states.
    pub validation_auc: Option<f64>,
    /// Mean squared error of V(s) against that outcome.
    pub validation_brier: f64,
    pub final_loss: f64,
    pub wall_s: f64,
}

fn samples_of(
    env: &mut dyn Env,
    policy: &dyn Policy,
    task: Task,
    variant_seed: u32,
    episodes: usize,
    seed: u64,
    progress: &mut impl FnMut(usize, usize),
) -> Result<(Vec<ValueSample>, f64)> {
    let variants = TaskVariant::mt1_all(task, variant_seed);
    let mut out = Vec::new();
    let mut wins = 0usize;
    for i in 0..episodes {
        let v = &variants[i % variants.len()];
        let s = value_samples(env, policy, task.name(), v, i as u64, seed)
            .map_err(|e| PipelineError::stage("value samples", e))?;
        wins += s.first().is_some_and(|x| x.success) as usize;
        out.extend(s);
        progress(i + 1, episodes);
    }
    Ok((out, wins as f64 / episodes.max(1) as f64))
}

/// A one-candidate group per state: the features, no chunk, the episode's outcome as q.
fn as_groups(samples: &[ValueSample]) -> Vec<QGroup> {
    samples
        .iter()
        .map(|s| QGroup {
            latent: s.features.clone(),
            chunks: vec![vec![0.0]],
            q: vec![s.success as u8 as f64],
            steps_to_success: vec![s.steps_to_success.map(|t| t as f64)],
        })
        .collect()
}

/// Fit V for `task` with `policy` as the base policy, save it to `out` (a critic folder whose
/// latent is the privileged state's features) with `value.json` (the report), and score it.
pub fn fit_value_model(
    task: Task,
    policy: &dyn Policy,
    cfg: &ValueFitConfig,
    out: &Path,
    mut progress: impl FnMut(&str, usize, usize),
) -> Result<(MlpCritic, ValueFitReport)> {
    if cfg.episodes == 0 || cfg.validation_episodes == 0 {
        return Err(PipelineError::stage(
            "value fit",
            "episodes and validation episodes must be at least 1",
        ));
    }
    let start = Instant::now();
    let mut env = MetaWorldEnv::new(task).map_err(|e| PipelineError::stage("value fit", e))?;
    let (train, base_success) = samples_of(
        &mut env,
        policy,
        task,
        cfg.variant_seed,
        cfg.episodes,
        cfg.seed,
        &mut |i, n| progress("fit episodes", i, n),
    )?;
    let (val, val_success) = samples_of(
        &mut env,
        policy,
        task,
        cfg.validation_variant_seed,
        cfg.validation_episodes,
        cfg.seed,
        &mut |i, n| progress("validation episodes", i, n),
    )?;
    let (critic, loss) = MlpCritic::train_on_groups(&as_groups(&train), &cfg.train)
        .map_err(|e| PipelineError::stage("value fit", e))?;
    let mut scored = Vec::with_capacity(val.len());
    for s in &val {
        let p = critic
            .p_positive(&s.features, &[vec![0.0]])
            .map_err(|e| PipelineError::stage("value fit", e))?[0];
        scored.push((p, s.success));
    }
    let brier = scored
        .iter()
        .map(|(p, y)| (p - *y as u8 as f64).powi(2))
        .sum::<f64>()
        / scored.len().max(1) as f64;
    let report = ValueFitReport {
        task: task.name().into(),
        episodes: cfg.episodes,
        samples: train.len(),
        base_success,
        validation_episodes: cfg.validation_episodes,
        validation_samples: val.len(),
        validation_base_success: val_success,
        validation_auc: dillo_eval::verdict::roc_auc(&scored),
        validation_brier: brier,
        final_loss: loss,
        wall_s: start.elapsed().as_secs_f64(),
    };
    critic
        .save(out)
        .map_err(|e| PipelineError::artifact(out, e))?;
    let json = serde_json::to_vec_pretty(&report).expect("report serialises");
    dillo_sim::atomic::write_file(&out.join("value.json"), &json)
        .map_err(|e| PipelineError::artifact(out, e))?;
    Ok((critic, report))
}

/// How well the value model's cheap labels agree with the rollouts' q on a labelled groups folder,
/// and what each cost.
#[derive(Debug, Clone, Serialize)]
pub struct ValueAgreement {
    /// Within-state AUC, regret and calibration of V(s_{t+k}) against the stored q.
    pub metrics: dillo_eval::ranking::RankingMetrics,
    /// Environment steps the value labels took per labelled state (the candidates' chunks).
    pub value_steps_per_state: f64,
    /// Labelled states replayed.
    pub states: usize,
    pub wall_s: f64,
}

fn config_u64(c: &serde_json::Value, path: &[&str]) -> Option<u64> {
    path.iter().try_fold(c, |v, k| v.get(k))?.as_u64()
}

/// Replay the base episodes of the labelling run behind `groups` (its recorded seed, N, stride,
/// window and variants), and at each labelled state score the N candidates with `value` after
/// simulating only their chunks. The replayed candidates must equal the stored ones (else the
/// folder was labelled with another policy or settings, and this is an error naming the state).
pub fn value_agreement(
    task: Task,
    policy: &dyn Policy,
    value: &MlpCritic,
    groups: &Path,
    progress: impl FnMut(usize, usize),
) -> Result<ValueAgreement> {
    Ok(replay_value_scores(task, policy, value, groups, progress)?.0)
}

/// [`value_agreement`], and a copy of `groups` at `out` whose q are the value model's scores (the
/// verdicts recomputed with the folder's rule; counts and steps to success dropped): training
/// labels from V at the cost of the candidates' chunks.
pub fn value_relabel(
    task: Task,
    policy: &dyn Policy,
    value: &MlpCritic,
    groups: &Path,
    out: &Path,
    progress: impl FnMut(usize, usize),
) -> Result<ValueAgreement> {
    use dillo_data::groups::GroupsDir;
    let (agreement, scores) = replay_value_scores(task, policy, value, groups, progress)?;
    let src = GroupsDir::open(groups).map_err(|e| PipelineError::artifact(groups, e))?;
    let mut info = src.info().clone();
    info.config["value_labels"] = serde_json::json!({
        "from": groups, "value_model_features": dillo_teacher::value::STATE_FEATURES,
    });
    let rule: dillo_teacher::counterfactual::VerdictRule =
        serde_json::from_value(info.config["teacher"]["rule"].clone()).unwrap_or_default();
    let dst =
        GroupsDir::create_or_resume(out, info).map_err(|e| PipelineError::artifact(out, e))?;
    for unit in 0..src.info().units {
        let mut rows = src
            .read_unit(unit)
            .map_err(|e| PipelineError::artifact(groups, e))?;
        let mut at = 0;
        while at < rows.len() {
            let key = (rows[at].episode_id, rows[at].decision_index);
            let p = scores.get(&key).ok_or_else(|| {
                PipelineError::artifact(groups, format!("state {key:?} was not replayed"))
            })?;
            let verdicts = rule.verdicts(p);
            for (j, (q, positive)) in p.iter().zip(verdicts).enumerate() {
                let r = rows.get_mut(at + j).filter(|r| {
                    (r.episode_id, r.decision_index, r.candidate as usize) == (key.0, key.1, j)
                });
                let Some(r) = r else {
                    return Err(PipelineError::artifact(
                        groups,
                        format!("unit {unit}: the candidates of state {key:?} are not in order"),
                    ));
                };
                r.q = *q;
                r.positive = positive;
                r.successes = 0;
                r.finishes = 0;
                r.mean_steps_to_success = None;
            }
            at += p.len();
        }
        dst.write_unit(unit, &rows)
            .map_err(|e| PipelineError::artifact(out, e))?;
    }
    Ok(agreement)
}

type Scores = std::collections::HashMap<(u64, u32), Vec<f64>>;

fn replay_value_scores(
    task: Task,
    policy: &dyn Policy,
    value: &MlpCritic,
    groups: &Path,
    mut progress: impl FnMut(usize, usize),
) -> Result<(ValueAgreement, Scores)> {
    use dillo_data::groups::{by_group, GroupsDir};
    let start = Instant::now();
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
    let mut env =
        MetaWorldEnv::new(task).map_err(|e| PipelineError::stage("value agreement", e))?;
    let mut judge_env =
        MetaWorldEnv::new(task).map_err(|e| PipelineError::stage("value agreement", e))?;
    let sim = |e: dillo_sim::SimError| PipelineError::stage("value agreement", e);
    let pol = |e: dillo_policy::PolicyError| PipelineError::stage("value agreement", e);
    let max_steps = env.spec().max_episode_steps;
    let (mut ranked, mut value_steps) = (Vec::new(), 0u64);
    let mut scores = Scores::new();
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
                let (p, steps) = dillo_steer::oracle::value_after_chunks(
                    &mut judge_env,
                    &snap,
                    value,
                    policy.action_dim(),
                    &chunks,
                )
                .map_err(|e| PipelineError::stage("value agreement", e))?;
                value_steps += steps;
                ranked.push(dillo_eval::ranking::RankedGroup {
                    p: p.clone(),
                    q: group.iter().map(|r| r.q).collect(),
                });
                scores.insert(key, p);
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
    if ranked.len() != stored.len() {
        return Err(PipelineError::artifact(
            groups,
            format!(
                "the replay met {} labelled states, the folder holds {}",
                ranked.len(),
                stored.len()
            ),
        ));
    }
    let agreement = ValueAgreement {
        metrics: dillo_eval::ranking::ranking_metrics(&ranked),
        value_steps_per_state: value_steps as f64 / ranked.len().max(1) as f64,
        states: ranked.len(),
        wall_s: start.elapsed().as_secs_f64(),
    };
    Ok((agreement, scores))
}
