//! Fitting the value model of the counterfactual teacher's cheap variant
//! ([`dillo_teacher::value`]): V(privileged state) on the Monte-Carlo outcomes of the base policy's
//! own episodes, scored on episodes of other variants.
use std::path::Path;
use std::time::Instant;

use dillo_model::critic::{CriticConfig, GroupTrainConfig, MlpCritic, QGroup};
use dillo_model::groups::GroupLoss;
use dillo_policy::Policy;
use dillo_sim::{Env, MetaWorldEnv, Task, TaskVariant};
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
    progress: impl FnMut(usize, usize),
) -> Result<(ValueAgreement, Scores)> {
    let start = Instant::now();
    let action_dim = policy.action_dim();
    let replay = crate::replay::replay_groups(
        task,
        policy,
        groups,
        "value agreement",
        |env, snap, chunks| {
            let (p, steps) =
                dillo_steer::oracle::value_after_chunks(env, snap, value, action_dim, chunks)
                    .map_err(|e| PipelineError::stage("value agreement", e))?;
            Ok((p.into_iter().map(|v| vec![v]).collect(), steps))
        },
        progress,
    )?;
    let ranked: Vec<_> = replay
        .states
        .iter()
        .map(|s| dillo_eval::ranking::RankedGroup {
            p: s.scores.iter().map(|c| c[0]).collect(),
            q: s.q.clone(),
        })
        .collect();
    let agreement = ValueAgreement {
        metrics: dillo_eval::ranking::ranking_metrics(&ranked),
        value_steps_per_state: replay.candidate_steps as f64 / ranked.len().max(1) as f64,
        states: ranked.len(),
        wall_s: start.elapsed().as_secs_f64(),
    };
    let scores = replay
        .states
        .into_iter()
        .map(|s| (s.key, s.scores.into_iter().map(|c| c[0]).collect()))
        .collect();
    Ok((agreement, scores))
}
