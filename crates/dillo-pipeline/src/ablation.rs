//! The paper's ablation table on the counterfactual labels: judges that differ in what they were
//! trained on (descriptions or not, a language model or not), each steered on the same paired
//! episodes (one `dillo steer eval` report each) and scored on the same held-out groups (one
//! `dillo counterfactual eval-critic` report each).
//!
//! Every report must come from the same episodes and decision streams: the same task, the same
//! number of episodes and the same base arm, episode by episode where the reports record their
//! outcomes. Two judges' steered arms are then paired too, and the table gives the exact McNemar p
//! of each judge against the first one listed.
use dillo_eval::ranking::{percent_or_dash, RankingMetrics};
use dillo_steer::eval::{mcnemar_exact, EpisodeOutcomes};

use crate::counterfactual::{pct_ci, SteeringRun};
use crate::{PipelineError, Result};

/// One judge of the ablation: its steering run and, when scored, its ranking metrics.
pub struct AblationArm {
    /// What the judge is (the row's name), e.g. "multistage student (descriptions, then q)".
    pub label: String,
    pub run: SteeringRun,
    pub score: Option<RankingMetrics>,
}

/// Episodes that `a` solved and `b` did not, and the reverse, when both record their outcomes on
/// the same episodes.
fn discordant(a: &[EpisodeOutcomes], b: &[EpisodeOutcomes]) -> Option<(usize, usize)> {
    if a.is_empty() || a.len() != b.len() {
        return None;
    }
    let mut only = (0, 0);
    for (x, y) in a.iter().zip(b) {
        only.0 += (x.steered && !y.steered) as usize;
        only.1 += (y.steered && !x.steered) as usize;
    }
    Some(only)
}

/// Refuse reports that do not share their episodes: another task, episode count or base arm.
fn check_same_episodes(arms: &[AblationArm]) -> Result<()> {
    let Some(first) = arms.first() else {
        return Err(PipelineError::Config(
            "the ablation table needs at least one judge".into(),
        ));
    };
    let f = &first.run.report;
    for arm in &arms[1..] {
        let r = &arm.run.report;
        let differs = |what: &str, a: String, b: String| {
            PipelineError::Config(format!(
                "{} and {} are not on the same episodes: {what} {a} against {b}",
                first.label, arm.label
            ))
        };
        if r.task != f.task {
            return Err(differs("task", f.task.clone(), r.task.clone()));
        }
        if (r.base.episodes, r.base.successes) != (f.base.episodes, f.base.successes) {
            return Err(differs(
                "base arm",
                format!("{}/{}", f.base.successes, f.base.episodes),
                format!("{}/{}", r.base.successes, r.base.episodes),
            ));
        }
        if !r.outcomes.is_empty() && !f.outcomes.is_empty() {
            let key = |o: &EpisodeOutcomes| (o.index, o.variant_index, o.base);
            if let Some((a, b)) = f
                .outcomes
                .iter()
                .zip(&r.outcomes)
                .find(|(a, b)| key(a) != key(b))
            {
                return Err(differs(
                    "episode",
                    format!("{} (base {})", a.index, a.base),
                    format!("{} (base {})", b.index, b.base),
                ));
            }
        }
    }
    Ok(())
}

/// The markdown ablation table: the base arm, then one row per judge with its steered success
/// (Wilson 95 %), its gain over the base (exact McNemar), its comparison with the first judge on
/// the same episodes, its within-state AUC, regret and verdict accuracy on held-out groups, and
/// its verdict latency in the run.
pub fn ablation_table(arms: &[AblationArm]) -> Result<String> {
    check_same_episodes(arms)?;
    let first = &arms[0];
    let base = &first.run.report.base;
    let mut s = format!(
        "| judge | steered success | gain over the base: steered-only / base-only, p | against the first judge: this-only / that-only, p | within-state AUC | regret | verdict accuracy | verdicts p50 |\n|---|---|---|---|---|---|---|---|\n| base policy (candidate 1) | {} | | | | | | |\n",
        pct_ci(base)
    );
    for (i, arm) in arms.iter().enumerate() {
        let r = &arm.run.report;
        let against = if i == 0 {
            "(the first judge)".to_string()
        } else {
            match discordant(&r.outcomes, &first.run.report.outcomes) {
                Some((this, that)) => format!(
                    "{:+.1} pp, {this} / {that}, {:.1e}",
                    100.0 * (r.steered.rate - first.run.report.steered.rate),
                    mcnemar_exact(this, that)
                ),
                None => "– (no per-episode outcomes)".into(),
            }
        };
        let (auc, regret, accuracy) = match &arm.score {
            Some(m) => (
                format!("{:.3}", m.within_state_auc),
                format!("{:.3}", m.regret),
                percent_or_dash(m.verdict_accuracy),
            ),
            None => ("–".into(), "–".into(), "–".into()),
        };
        s.push_str(&format!(
            "| {} | {} | {:+.1} pp, {} / {}, {:.1e} | {against} | {auc} | {regret} | {accuracy} | {:.2} ms |\n",
            arm.label,
            pct_ci(&r.steered),
            100.0 * (r.steered.rate - r.base.rate),
            r.steered_only,
            r.base_only,
            r.mcnemar_p,
            r.judge_ms.p50
        ));
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use dillo_steer::eval::{ArmReport, PairedReport};

    fn arm(successes: usize, episodes: usize) -> ArmReport {
        ArmReport {
            episodes,
            successes,
            rate: successes as f64 / episodes as f64,
            wilson_lo: 0.0,
            wilson_hi: 1.0,
            mean_steps: 0.0,
        }
    }

    /// A judge's run over four episodes: base outcomes fixed, the steered ones given.
    fn judge(label: &str, steered: [bool; 4]) -> AblationArm {
        let base = [true, false, false, true];
        let outcomes: Vec<EpisodeOutcomes> = (0..4)
            .map(|i| EpisodeOutcomes {
                index: i,
                variant_index: i,
                base: base[i],
                steered: steered[i],
                controls: Default::default(),
            })
            .collect();
        let wins = steered.iter().filter(|&&x| x).count();
        let report = PairedReport {
            task: "drawer-open-v3".into(),
            base: arm(2, 4),
            steered: arm(wins, 4),
            steered_only: (0..4).filter(|&i| steered[i] && !base[i]).count(),
            base_only: (0..4).filter(|&i| base[i] && !steered[i]).count(),
            mcnemar_p: 1.0,
            outcomes,
            ..PairedReport::default()
        };
        AblationArm {
            label: label.into(),
            run: SteeringRun {
                label: "MT1 1042".into(),
                judge: label.into(),
                report,
            },
            score: None,
        }
    }

    #[test]
    fn judges_are_compared_with_the_first_on_the_same_episodes() {
        let arms = [
            judge("critic", [true, true, true, true]),
            judge("student", [true, true, false, false]),
        ];
        let t = ablation_table(&arms).unwrap();
        let rows: Vec<&str> = t.lines().collect();
        assert_eq!(rows.len(), 5, "{t}");
        assert!(
            rows[2].starts_with("| base policy (candidate 1) | 50.0 %"),
            "{t}"
        );
        // the student solves no episode the critic missed; the critic solves two it missed
        assert!(rows[4].contains("| -50.0 pp, 0 / 2, 5.0e-1 |"), "{t}");
        assert!(rows[4].ends_with("| – | – | – | 0.00 ms |"), "{t}");
    }

    #[test]
    fn reports_on_other_episodes_are_refused() {
        let mut other = judge("student", [true; 4]);
        other.run.report.outcomes[1].base = true;
        let e = ablation_table(&[judge("critic", [true; 4]), other])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("not on the same episodes") && e.contains("episode 1"),
            "{e}"
        );
        let mut other = judge("student", [true; 4]);
        other.run.report.task = "soccer-v3".into();
        let e = ablation_table(&[judge("critic", [true; 4]), other])
            .unwrap_err()
            .to_string();
        assert!(e.contains("task drawer-open-v3 against soccer-v3"), "{e}");
        assert!(ablation_table(&[]).is_err());
    }

    #[test]
    fn reports_without_outcomes_get_no_paired_comparison() {
        let mut old = judge("student", [true; 4]);
        old.run.report.outcomes.clear();
        let t = ablation_table(&[judge("critic", [true; 4]), old]).unwrap();
        assert!(t.contains("– (no per-episode outcomes)"), "{t}");
    }
}
