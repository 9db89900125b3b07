//! Metrics of a judge that ranks the N candidates of one state, against the counterfactual
//! teacher's q(s, a_j):
//! - **within-state AUC**: over the pairs of candidates of one state with different q, how often
//!   the judge's p orders them as q does (ties in p count one half); 0.5 is chance;
//! - **regret**: q of the state's best candidate minus q of the judge's argmax (ties in p to the
//!   earliest candidate, as the steerer breaks them), averaged over states; beside it the regret of
//!   candidate 0 (the base policy) and of a uniform choice;
//! - **calibration**: p against q in ten equal-width bins of p, with the mean absolute gap
//!   weighted by bin size;
//! - **verdict accuracy**: the verdict `p >= 0.5` against the teacher's majority `q > 0.5`, over
//!   the candidates whose finishes did not split evenly (`q != 0.5`).
use serde::{Deserialize, Serialize};

/// One state: the judge's p and the teacher's q for each candidate, in the same order.
#[derive(Debug, Clone, PartialEq)]
pub struct RankedGroup {
    pub p: Vec<f64>,
    pub q: Vec<f64>,
}

/// One bin of the calibration table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationBin {
    #[serde(deserialize_with = "null_as_nan")]
    pub p_lo: f64,
    #[serde(deserialize_with = "null_as_nan")]
    pub p_hi: f64,
    pub count: usize,
    #[serde(deserialize_with = "null_as_nan")]
    pub mean_p: f64,
    #[serde(deserialize_with = "null_as_nan")]
    pub mean_q: f64,
}

/// A number that JSON wrote as `null` (serde_json writes NaN so: no pairs, no states) reads
/// back as NaN.
fn null_as_nan<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// The ranking metrics of a set of states.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RankingMetrics {
    /// States scored.
    pub groups: usize,
    /// States with at least two different q (the only ones where a choice matters).
    pub groups_with_spread: usize,
    /// Candidate pairs of one state with different q.
    pub pairs: usize,
    /// Within-state AUC over those pairs (NaN when there are none).
    #[serde(deserialize_with = "null_as_nan")]
    pub within_state_auc: f64,
    /// Mean regret of the judge's argmax, over all states.
    #[serde(deserialize_with = "null_as_nan")]
    pub regret: f64,
    /// Mean regret of candidate 0 (the base policy's own sample).
    #[serde(deserialize_with = "null_as_nan")]
    pub regret_first: f64,
    /// Mean regret of a uniformly random candidate (its expectation).
    #[serde(deserialize_with = "null_as_nan")]
    pub regret_random: f64,
    /// Mean q of the best candidate, of the judge's argmax, of candidate 0.
    #[serde(deserialize_with = "null_as_nan")]
    pub q_best: f64,
    #[serde(deserialize_with = "null_as_nan")]
    pub q_chosen: f64,
    #[serde(deserialize_with = "null_as_nan")]
    pub q_first: f64,
    /// Calibration of p against q (ten bins of p).
    pub calibration: Vec<CalibrationBin>,
    /// Size-weighted mean |mean p - mean q| over the bins.
    #[serde(deserialize_with = "null_as_nan")]
    pub calibration_error: f64,
    /// Share of the candidates with `q != 0.5` whose verdict `p >= 0.5` agrees with `q > 0.5`
    /// (NaN when there are none, and in reports written before it was measured).
    #[serde(default = "nan", deserialize_with = "null_as_nan")]
    pub verdict_accuracy: f64,
}

fn nan() -> f64 {
    f64::NAN
}

/// One line: states, pairs, within-state AUC, regret against its two references, mean q of the
/// best / chosen / first candidate, calibration error.
impl std::fmt::Display for RankingMetrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} states ({} with differing q, {} pairs): within-state AUC {:.3}; regret {:.3} \
             (candidate 1: {:.3}, random: {:.3}); q best {:.3} / chosen {:.3} / candidate 1 {:.3}; \
             calibration error {:.3}",
            self.groups,
            self.groups_with_spread,
            self.pairs,
            self.within_state_auc,
            self.regret,
            self.regret_first,
            self.regret_random,
            self.q_best,
            self.q_chosen,
            self.q_first,
            self.calibration_error
        )
    }
}

/// The metrics of `groups` (see the module docs). Groups with no candidate are skipped.
pub fn ranking_metrics(groups: &[RankedGroup]) -> RankingMetrics {
    let (mut pairs, mut concordant) = (0usize, 0.0f64);
    let (mut spread, mut scored) = (0usize, 0usize);
    let (mut best_sum, mut chosen_sum, mut first_sum, mut random_sum) = (0.0, 0.0, 0.0, 0.0);
    let mut bins = vec![(0usize, 0.0f64, 0.0f64); 10];
    let (mut decided, mut agreed) = (0usize, 0usize);
    for g in groups
        .iter()
        .filter(|g| !g.q.is_empty() && g.p.len() == g.q.len())
    {
        scored += 1;
        let n = g.q.len();
        let best = g.q.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let chosen = (0..n).fold(0, |b, i| if g.p[i] > g.p[b] { i } else { b });
        best_sum += best;
        chosen_sum += g.q[chosen];
        first_sum += g.q[0];
        random_sum += g.q.iter().sum::<f64>() / n as f64;
        spread += g.q.iter().any(|&x| x != g.q[0]) as usize;
        for i in 0..n {
            for j in 0..n {
                if g.q[i] > g.q[j] {
                    pairs += 1;
                    concordant += if g.p[i] > g.p[j] {
                        1.0
                    } else if g.p[i] == g.p[j] {
                        0.5
                    } else {
                        0.0
                    };
                }
            }
            let b = ((g.p[i] * 10.0).floor().max(0.0) as usize).min(9);
            bins[b].0 += 1;
            bins[b].1 += g.p[i];
            bins[b].2 += g.q[i];
            if g.q[i] != 0.5 {
                decided += 1;
                agreed += ((g.p[i] >= 0.5) == (g.q[i] > 0.5)) as usize;
            }
        }
    }
    let s = scored.max(1) as f64;
    let total: usize = bins.iter().map(|b| b.0).sum();
    let calibration: Vec<CalibrationBin> = bins
        .iter()
        .enumerate()
        .map(|(i, &(count, sp, sq))| CalibrationBin {
            p_lo: i as f64 / 10.0,
            p_hi: (i + 1) as f64 / 10.0,
            count,
            mean_p: if count > 0 {
                sp / count as f64
            } else {
                f64::NAN
            },
            mean_q: if count > 0 {
                sq / count as f64
            } else {
                f64::NAN
            },
        })
        .collect();
    let calibration_error = calibration
        .iter()
        .filter(|b| b.count > 0)
        .map(|b| b.count as f64 * (b.mean_p - b.mean_q).abs())
        .sum::<f64>()
        / total.max(1) as f64;
    RankingMetrics {
        groups: scored,
        groups_with_spread: spread,
        pairs,
        within_state_auc: if pairs > 0 {
            concordant / pairs as f64
        } else {
            f64::NAN
        },
        regret: (best_sum - chosen_sum) / s,
        regret_first: (best_sum - first_sum) / s,
        regret_random: (best_sum - random_sum) / s,
        q_best: best_sum / s,
        q_chosen: chosen_sum / s,
        q_first: first_sum / s,
        calibration,
        calibration_error,
        verdict_accuracy: if decided > 0 {
            agreed as f64 / decided as f64
        } else {
            f64::NAN
        },
    }
}

/// `x` as a percentage with one decimal, or "–" when it was not measured (NaN).
pub fn percent_or_dash(x: f64) -> String {
    if x.is_nan() {
        "–".into()
    } else {
        crate::markdown::pct(x)
    }
}

/// The markdown table of judges' ranking metrics (`dillo counterfactual eval-critic` JSON files),
/// one row per `(label, metrics)`: within-state AUC, regret against candidate 1's and a random
/// candidate's, calibration and verdict accuracy.
pub fn ranking_table(rows: &[(String, RankingMetrics)]) -> String {
    let mut s = String::from(
        "| judge, states | states with differing q (pairs) | within-state AUC | regret (candidate 1 / random) | q best / chosen / candidate 1 | calibration error | verdict accuracy |\n|---|---|---|---|---|---|---|\n",
    );
    for (label, m) in rows {
        s.push_str(&format!(
            "| {label}, {} | {} ({}) | {:.3} | {:.3} ({:.3} / {:.3}) | {:.3} / {:.3} / {:.3} | {:.3} | {} |\n",
            m.groups,
            m.groups_with_spread,
            m.pairs,
            m.within_state_auc,
            m.regret,
            m.regret_first,
            m.regret_random,
            m.q_best,
            m.q_chosen,
            m.q_first,
            m.calibration_error,
            percent_or_dash(m.verdict_accuracy)
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ranking_table_has_one_row_per_judge_with_its_numbers() {
        let groups = [
            RankedGroup {
                p: vec![0.9, 0.1],
                q: vec![1.0, 0.0],
            },
            RankedGroup {
                p: vec![0.2, 0.6],
                q: vec![1.0, 0.0],
            },
        ];
        let m = ranking_metrics(&groups);
        // Verdicts: 0.9 / 0.1 agree with q 1 / 0; 0.2 against q 1 and 0.6 against q 0 do not.
        assert_eq!(m.verdict_accuracy, 0.5);
        let t = ranking_table(&[("drawer: critic".into(), m.clone()), ("x".into(), m)]);
        let rows: Vec<&str> = t.lines().collect();
        assert_eq!(rows.len(), 4, "{t}");
        assert!(rows[2].ends_with("| 50.0 % |"), "{t}");
        // Two states, both with differing q, one pair each, one of them ranked right.
        assert!(
            rows[2].starts_with("| drawer: critic, 2 | 2 (2) | 0.500 |"),
            "{t}"
        );
    }

    #[test]
    fn metrics_without_pairs_survive_a_json_round_trip() {
        let m = ranking_metrics(&[RankedGroup {
            p: vec![0.3, 0.7],
            q: vec![1.0, 1.0],
        }]);
        assert!(m.within_state_auc.is_nan());
        let back: RankingMetrics =
            serde_json::from_str(&serde_json::to_string(&m).unwrap()).unwrap();
        assert!(back.within_state_auc.is_nan());
        assert_eq!(back.groups, 1);
        assert_eq!(back.regret, m.regret);
        // A report written before verdict accuracy was measured reads it as NaN.
        let mut old = serde_json::to_value(&m).unwrap();
        old.as_object_mut().unwrap().remove("verdict_accuracy");
        let back: RankingMetrics = serde_json::from_value(old).unwrap();
        assert!(back.verdict_accuracy.is_nan());
    }

    #[test]
    fn a_perfect_ranker_has_auc_one_and_no_regret() {
        let g = vec![
            RankedGroup {
                p: vec![0.1, 0.9, 0.5],
                q: vec![0.0, 1.0, 0.5],
            },
            RankedGroup {
                p: vec![0.3, 0.3],
                q: vec![0.5, 0.5],
            },
        ];
        let m = ranking_metrics(&g);
        assert_eq!(m.groups, 2);
        assert_eq!(m.groups_with_spread, 1);
        assert_eq!(m.pairs, 3);
        assert_eq!(m.within_state_auc, 1.0);
        assert_eq!(m.regret, 0.0);
        assert_eq!(m.regret_first, 0.5);
        assert!((m.regret_random - 0.25).abs() < 1e-12);
        // The q = 0.5 candidates (finishes split evenly) have no majority verdict to score.
        assert_eq!(m.verdict_accuracy, 1.0);
    }

    #[test]
    fn a_reversed_ranker_has_auc_zero_and_ties_count_half() {
        let m = ranking_metrics(&[RankedGroup {
            p: vec![0.9, 0.1],
            q: vec![0.0, 1.0],
        }]);
        assert_eq!(m.within_state_auc, 0.0);
        assert_eq!(m.regret, 1.0);
        let m = ranking_metrics(&[RankedGroup {
            p: vec![0.4, 0.4],
            q: vec![0.0, 1.0],
        }]);
        assert_eq!(m.within_state_auc, 0.5);
        // a tie in p goes to the earliest candidate
        assert_eq!(m.regret, 1.0);
    }

    #[test]
    fn calibration_bins_hold_p_and_q() {
        let m = ranking_metrics(&[RankedGroup {
            p: vec![0.05, 0.95],
            q: vec![0.0, 1.0],
        }]);
        assert_eq!(m.calibration[0].count, 1);
        assert_eq!(m.calibration[9].count, 1);
        assert!((m.calibration_error - 0.05).abs() < 1e-12);
        assert!(ranking_metrics(&[]).within_state_auc.is_nan());
    }
}
