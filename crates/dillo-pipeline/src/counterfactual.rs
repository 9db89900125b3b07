//! The counterfactual stages after labelling: a critic trained on candidate groups, and its
//! ranking metrics on held-out groups.
use std::path::Path;

use dillo_data::groups::{by_group, GroupsDir};
use dillo_eval::ranking::{ranking_metrics, RankedGroup, RankingMetrics};
use dillo_model::critic::{GroupTrainConfig, MlpCritic, QGroup};

use crate::{PipelineError, Result};

/// The states of one or more groups folders, as training groups.
pub fn load_groups(dirs: &[&Path]) -> Result<Vec<QGroup>> {
    let mut out = Vec::new();
    let mut dims = None;
    for d in dirs {
        let g = GroupsDir::open(d).map_err(|e| PipelineError::artifact(d, e))?;
        let these = (g.info().latent_dim, g.info().chunk_dim);
        if *dims.get_or_insert(these) != these {
            return Err(PipelineError::artifact(
                d,
                format!("latent/chunk sizes {these:?} differ from the first folder's {dims:?}"),
            ));
        }
        let rows = g.read_all().map_err(|e| PipelineError::artifact(d, e))?;
        for group in by_group(&rows) {
            out.push(QGroup {
                latent: group[0].latent.clone(),
                chunks: group.iter().map(|r| r.chunk.clone()).collect(),
                q: group.iter().map(|r| r.q).collect(),
            });
        }
    }
    Ok(out)
}

/// Train a critic on the groups of `train` and save it to `out`; returns it with its final loss.
pub fn train_critic(
    train: &[&Path],
    cfg: &GroupTrainConfig,
    out: &Path,
) -> Result<(MlpCritic, f64, usize)> {
    let groups = load_groups(train)?;
    let (critic, loss) = MlpCritic::train_on_groups(&groups, cfg)
        .map_err(|e| PipelineError::stage("train critic", e))?;
    critic
        .save(out)
        .map_err(|e| PipelineError::artifact(out, e))?;
    Ok((critic, loss, groups.len()))
}

/// Within-state AUC, regret and calibration of `critic` on the groups of `dirs`.
pub fn evaluate_critic(critic: &MlpCritic, dirs: &[&Path]) -> Result<RankingMetrics> {
    let groups = load_groups(dirs)?;
    let mut ranked = Vec::with_capacity(groups.len());
    for g in groups {
        let p = critic
            .p_positive(&g.latent, &g.chunks)
            .map_err(|e| PipelineError::stage("evaluate critic", e))?;
        ranked.push(RankedGroup { p, q: g.q });
    }
    Ok(ranking_metrics(&ranked))
}
