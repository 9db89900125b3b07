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
                steps_to_success: group.iter().map(|r| r.mean_steps_to_success).collect(),
            });
        }
    }
    Ok(out)
}

/// Train a critic on the groups of `train` and save it to `out`; returns it with its final loss and
/// its ranking metrics on those same training groups (read once).
pub fn train_critic(
    train: &[&Path],
    cfg: &GroupTrainConfig,
    out: &Path,
) -> Result<(MlpCritic, f64, RankingMetrics)> {
    let groups = load_groups(train)?;
    let (critic, loss) = MlpCritic::train_on_groups(&groups, cfg)
        .map_err(|e| PipelineError::stage("train critic", e))?;
    critic
        .save(out)
        .map_err(|e| PipelineError::artifact(out, e))?;
    let metrics = rank_groups(&critic, groups)?;
    Ok((critic, loss, metrics))
}

/// Within-state AUC, regret and calibration of `critic` on the groups of `dirs`.
pub fn evaluate_critic(critic: &MlpCritic, dirs: &[&Path]) -> Result<RankingMetrics> {
    rank_groups(critic, load_groups(dirs)?)
}

fn rank_groups(critic: &MlpCritic, groups: Vec<QGroup>) -> Result<RankingMetrics> {
    let mut ranked = Vec::with_capacity(groups.len());
    for g in groups {
        let p = critic
            .p_positive(&g.latent, &g.chunks)
            .map_err(|e| PipelineError::stage("evaluate critic", e))?;
        ranked.push(RankedGroup { p, q: g.q });
    }
    Ok(ranking_metrics(&ranked))
}

/// One steering evaluation for [`steering_table`]: its label (e.g. the variant set) and the report
/// `dillo steer eval` wrote.
#[derive(Debug, Clone)]
pub struct SteeringRun {
    pub label: String,
    pub judge: String,
    pub report: dillo_steer::eval::PairedReport,
}

/// Read a `dillo steer eval` JSON file (`{"judge": ..., "report": PairedReport}`).
pub fn read_steering(label: &str, path: &Path) -> Result<SteeringRun> {
    #[derive(serde::Deserialize)]
    struct File {
        judge: String,
        report: dillo_steer::eval::PairedReport,
    }
    let text = std::fs::read_to_string(path).map_err(|e| PipelineError::io(path, e))?;
    let f: File = serde_json::from_str(&text)
        .map_err(|e| PipelineError::artifact(path, format!("not a steering report: {e}")))?;
    Ok(SteeringRun {
        label: label.into(),
        judge: f.judge,
        report: f.report,
    })
}

fn pct_ci(a: &dillo_steer::eval::ArmReport) -> String {
    format!(
        "{:.1} % [{:.1}, {:.1}] ({}/{})",
        100.0 * a.rate,
        100.0 * a.wilson_lo,
        100.0 * a.wilson_hi,
        a.successes,
        a.episodes
    )
}

/// The markdown table of several steering runs: base, steered (gain, exact McNemar p), then every
/// control with the p of steered against it; each run's arms share its episodes and streams.
pub fn steering_table(runs: &[SteeringRun]) -> String {
    let mut s = String::from(
        "| task | variants | judge | base | steered | gain, steered-only / base-only, p | control: success (steered vs control: p) |\n|---|---|---|---|---|---|---|\n",
    );
    for r in runs {
        let p = &r.report;
        let controls: Vec<String> = p
            .controls
            .iter()
            .map(|(name, c)| {
                format!(
                    "{name} {:.1} % [{:.1}, {:.1}] ({:.1e})",
                    100.0 * c.arm.rate,
                    100.0 * c.arm.wilson_lo,
                    100.0 * c.arm.wilson_hi,
                    c.steered_vs_p
                )
            })
            .collect();
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {:+.1} pp, {} / {}, {:.1e} | {} |\n",
            p.task,
            r.label,
            r.judge,
            pct_ci(&p.base),
            pct_ci(&p.steered),
            100.0 * (p.steered.rate - p.base.rate),
            p.steered_only,
            p.base_only,
            p.mcnemar_p,
            if controls.is_empty() {
                "–".to_string()
            } else {
                controls.join("; ")
            }
        ));
    }
    s
}

/// Success with Wilson intervals of every run's base, steered and control arms, grouped by run
/// label (e.g. `N=5`), as an SVG bar chart.
pub fn steering_svg(title: &str, runs: &[SteeringRun]) -> Result<String> {
    use dillo_eval::plots::{interval_bars_svg, IntervalBar};
    let mut bars = Vec::new();
    for r in runs {
        let mut push = |series: &str, a: &dillo_steer::eval::ArmReport| {
            bars.push(IntervalBar {
                group: r.label.clone(),
                series: series.to_string(),
                value: a.rate,
                lo: a.wilson_lo,
                hi: a.wilson_hi,
            })
        };
        push("base", &r.report.base);
        push("steered", &r.report.steered);
        for (name, c) in &r.report.controls {
            push(name, &c.arm);
        }
    }
    interval_bars_svg(title, "success rate (Wilson 95 %)", &bars)
        .map_err(|e| PipelineError::stage("plot", e.to_string()))
}
