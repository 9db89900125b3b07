//! Verdict metrics: how well predicted verdicts (and probabilities) match the teacher's.
//!
//! The positive class of the confusion matrix is the teacher's `Positive`; the class of interest
//! for a safety filter is `Negative` (a chunk to reject), so precision / recall / F1 are given for
//! it. Probability metrics use the samples that have a `p_positive`:
//!
//! - **ROC-AUC**: the Mann-Whitney statistic with mid-ranks, i.e. the probability that a random
//!   positive scores higher than a random negative, ties counting one half.
//! - **ROC curve**: one point per distinct score (thresholds from high to low), from (0, 0) to
//!   (1, 1); tied scores move diagonally, so the trapezoidal area equals the AUC.
//! - **Calibration**: [`CALIBRATION_BINS`] equal-width bins of `p_positive` over `[0, 1]` (bin `i`
//!   holds `i/10 <= p < (i+1)/10`, the last also `p = 1`), each with its count, mean `p` and
//!   empirical positive rate; **ECE** = sum over bins of `count / n * |mean p - rate|`.
use serde::{Deserialize, Serialize};

/// Number of equal-width bins of the calibration curve.
pub const CALIBRATION_BINS: usize = 10;

/// One scored decision: the teacher's verdict, the predicted one and its probability.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VerdictSample {
    /// Teacher verdict, true = Positive.
    pub truth: bool,
    /// Predicted verdict, true = Positive.
    pub predicted: bool,
    /// Predicted probability of Positive, if the method gives one.
    pub p_positive: Option<f64>,
}

/// Confusion counts (positive class = `Positive`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Confusion {
    /// Predicted positive, truly positive.
    pub tp: u64,
    /// Predicted negative, truly negative.
    pub tn: u64,
    /// Predicted positive, truly negative.
    pub fp: u64,
    /// Predicted negative, truly positive.
    pub fn_: u64,
}

impl Confusion {
    /// Count the verdicts of `samples`.
    pub fn of(samples: &[VerdictSample]) -> Self {
        let mut c = Self::default();
        for s in samples {
            match (s.predicted, s.truth) {
                (true, true) => c.tp += 1,
                (false, false) => c.tn += 1,
                (true, false) => c.fp += 1,
                (false, true) => c.fn_ += 1,
            }
        }
        c
    }

    /// All samples.
    pub fn total(&self) -> u64 {
        self.tp + self.tn + self.fp + self.fn_
    }
}

/// Precision, recall and F1 of one class (`None` where the denominator is 0).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ClassMetrics {
    /// Correct predictions of the class / predictions of the class.
    pub precision: Option<f64>,
    /// Correct predictions of the class / true members of the class.
    pub recall: Option<f64>,
    /// Harmonic mean of precision and recall (0 when both are 0).
    pub f1: Option<f64>,
}

/// One calibration bin.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CalibrationBin {
    /// Lower edge (inclusive).
    pub lo: f64,
    /// Upper edge (exclusive, inclusive for the last bin).
    pub hi: f64,
    /// Samples whose `p_positive` falls in the bin.
    pub count: u64,
    /// Mean `p_positive` of those samples.
    pub mean_p: Option<f64>,
    /// Fraction of those samples whose teacher verdict is Positive.
    pub positive_rate: Option<f64>,
}

/// A point of the ROC curve.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RocPoint {
    /// Predict Positive when `p_positive >= threshold`; `None` for the start point (0, 0), whose
    /// threshold lies above every score.
    pub threshold: Option<f64>,
    /// False positive rate (negatives predicted positive).
    pub fpr: f64,
    /// True positive rate (positives predicted positive).
    pub tpr: f64,
}

/// All verdict metrics of one method.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct VerdictMetrics {
    /// Samples scored.
    pub n: u64,
    /// Teacher-positive samples.
    pub truth_positive: u64,
    /// Teacher-negative samples.
    pub truth_negative: u64,
    /// The confusion matrix.
    pub confusion: Confusion,
    /// Correct / all.
    pub accuracy: Option<f64>,
    /// Mean of the recalls of the classes present in the truth (= accuracy reweighted so both
    /// classes count equally; with one class present, that class's recall).
    pub balanced_accuracy: Option<f64>,
    /// Precision / recall / F1 of the Negative class.
    pub negative: ClassMetrics,
    /// Samples with a probability (the ones the metrics below use).
    pub n_with_probability: u64,
    /// Rank-based ROC-AUC (`None` without both classes among the samples with a probability).
    pub roc_auc: Option<f64>,
    /// The ROC curve (empty when `roc_auc` is `None`).
    pub roc: Vec<RocPoint>,
    /// The calibration curve, [`CALIBRATION_BINS`] bins.
    pub calibration: Vec<CalibrationBin>,
    /// Expected calibration error over the bins (`None` without probabilities).
    pub ece: Option<f64>,
}

fn ratio(num: u64, den: u64) -> Option<f64> {
    (den > 0).then(|| num as f64 / den as f64)
}

/// Precision, recall and F1 from the class's true positives, false positives and false negatives.
pub fn class_metrics(hit: u64, false_alarm: u64, miss: u64) -> ClassMetrics {
    let precision = ratio(hit, hit + false_alarm);
    let recall = ratio(hit, hit + miss);
    let f1 = match (precision, recall) {
        (Some(p), Some(r)) if p + r > 0.0 => Some(2.0 * p * r / (p + r)),
        (Some(_), Some(_)) => Some(0.0),
        _ => None,
    };
    ClassMetrics {
        precision,
        recall,
        f1,
    }
}

/// Mid-ranks (1-based) of `scores`: tied values share the mean of their ranks.
pub fn midranks(scores: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[a].total_cmp(&scores[b]));
    let mut ranks = vec![0.0; scores.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && scores[order[j + 1]] == scores[order[i]] {
            j += 1;
        }
        // positions i..=j hold ranks i+1..=j+1
        let rank = (i + j + 2) as f64 / 2.0;
        for &k in &order[i..=j] {
            ranks[k] = rank;
        }
        i = j + 1;
    }
    ranks
}

/// Rank-based ROC-AUC of `(score, truth)` pairs; `None` unless both classes occur.
pub fn roc_auc(pairs: &[(f64, bool)]) -> Option<f64> {
    let n_pos = pairs.iter().filter(|p| p.1).count() as f64;
    let n_neg = pairs.len() as f64 - n_pos;
    if n_pos == 0.0 || n_neg == 0.0 {
        return None;
    }
    let scores: Vec<f64> = pairs.iter().map(|p| p.0).collect();
    let ranks = midranks(&scores);
    let rank_sum: f64 = ranks
        .iter()
        .zip(pairs)
        .filter(|(_, p)| p.1)
        .map(|(r, _)| r)
        .sum();
    Some((rank_sum - n_pos * (n_pos + 1.0) / 2.0) / (n_pos * n_neg))
}

/// The ROC curve of `(score, truth)` pairs; empty unless both classes occur.
pub fn roc_curve(pairs: &[(f64, bool)]) -> Vec<RocPoint> {
    let n_pos = pairs.iter().filter(|p| p.1).count();
    let n_neg = pairs.len() - n_pos;
    if n_pos == 0 || n_neg == 0 {
        return Vec::new();
    }
    let mut sorted = pairs.to_vec();
    sorted.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut points = vec![RocPoint {
        threshold: None,
        fpr: 0.0,
        tpr: 0.0,
    }];
    let (mut tp, mut fp) = (0usize, 0usize);
    let mut i = 0;
    while i < sorted.len() {
        let t = sorted[i].0;
        while i < sorted.len() && sorted[i].0 == t {
            if sorted[i].1 {
                tp += 1;
            } else {
                fp += 1;
            }
            i += 1;
        }
        points.push(RocPoint {
            threshold: Some(t),
            fpr: fp as f64 / n_neg as f64,
            tpr: tp as f64 / n_pos as f64,
        });
    }
    points
}

/// Trapezoidal area under a ROC curve.
pub fn curve_area(points: &[RocPoint]) -> f64 {
    points
        .windows(2)
        .map(|w| (w[1].fpr - w[0].fpr) * (w[1].tpr + w[0].tpr) / 2.0)
        .sum()
}

/// The calibration curve of `(p, truth)` pairs and its ECE (`None` without pairs).
pub fn calibration(pairs: &[(f64, bool)]) -> (Vec<CalibrationBin>, Option<f64>) {
    let nb = CALIBRATION_BINS;
    let mut count = [0u64; CALIBRATION_BINS];
    let mut sum_p = [0.0f64; CALIBRATION_BINS];
    let mut pos = [0u64; CALIBRATION_BINS];
    for &(p, truth) in pairs {
        let b = ((p * nb as f64).floor().max(0.0) as usize).min(nb - 1);
        count[b] += 1;
        sum_p[b] += p;
        pos[b] += truth as u64;
    }
    let n = pairs.len() as f64;
    let mut ece = 0.0;
    let bins = (0..nb)
        .map(|b| {
            let mean_p = (count[b] > 0).then(|| sum_p[b] / count[b] as f64);
            let positive_rate = ratio(pos[b], count[b]);
            if let (Some(m), Some(r)) = (mean_p, positive_rate) {
                ece += count[b] as f64 / n * (m - r).abs();
            }
            CalibrationBin {
                lo: b as f64 / nb as f64,
                hi: (b + 1) as f64 / nb as f64,
                count: count[b],
                mean_p,
                positive_rate,
            }
        })
        .collect();
    (bins, (!pairs.is_empty()).then_some(ece))
}

impl VerdictMetrics {
    /// All metrics of `samples`.
    pub fn compute(samples: &[VerdictSample]) -> Self {
        let c = Confusion::of(samples);
        let truth_positive = c.tp + c.fn_;
        let truth_negative = c.tn + c.fp;
        let recalls: Vec<f64> = [ratio(c.tp, truth_positive), ratio(c.tn, truth_negative)]
            .into_iter()
            .flatten()
            .collect();
        let balanced_accuracy =
            (!recalls.is_empty()).then(|| recalls.iter().sum::<f64>() / recalls.len() as f64);
        let pairs: Vec<(f64, bool)> = samples
            .iter()
            .filter_map(|s| s.p_positive.map(|p| (p, s.truth)))
            .collect();
        let (calibration, ece) = calibration(&pairs);
        Self {
            n: c.total(),
            truth_positive,
            truth_negative,
            confusion: c,
            accuracy: ratio(c.tp + c.tn, c.total()),
            balanced_accuracy,
            negative: class_metrics(c.tn, c.fn_, c.fp),
            n_with_probability: pairs.len() as u64,
            roc_auc: roc_auc(&pairs),
            roc: roc_curve(&pairs),
            calibration,
            ece,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: Option<f64>, b: f64) -> bool {
        a.is_some_and(|a| (a - b).abs() < 1e-12)
    }

    fn s(truth: bool, predicted: bool, p: f64) -> VerdictSample {
        VerdictSample {
            truth,
            predicted,
            p_positive: Some(p),
        }
    }

    /// 4 positives, 3 negatives; by hand: tp 3, fn 1, tn 2, fp 1.
    fn mixed() -> Vec<VerdictSample> {
        vec![
            s(true, true, 0.9),
            s(true, true, 0.8),
            s(true, true, 0.6),
            s(true, false, 0.4),
            s(false, true, 0.7),
            s(false, false, 0.3),
            s(false, false, 0.1),
        ]
    }

    #[test]
    fn confusion_and_class_metrics_by_hand() {
        let m = VerdictMetrics::compute(&mixed());
        assert_eq!(
            m.confusion,
            Confusion {
                tp: 3,
                tn: 2,
                fp: 1,
                fn_: 1
            }
        );
        assert_eq!((m.n, m.truth_positive, m.truth_negative), (7, 4, 3));
        assert!(close(m.accuracy, 5.0 / 7.0));
        // TPR 3/4, TNR 2/3
        assert!(close(m.balanced_accuracy, (0.75 + 2.0 / 3.0) / 2.0));
        // Negative class: predicted negative 3 (2 right), truly negative 3 (2 found)
        assert!(close(m.negative.precision, 2.0 / 3.0));
        assert!(close(m.negative.recall, 2.0 / 3.0));
        assert!(close(m.negative.f1, 2.0 / 3.0));
    }

    #[test]
    fn auc_by_hand() {
        // positive scores 0.9 0.8 0.6 0.4, negative 0.7 0.3 0.1: pairs won = 4+4+3+... :
        // 0.9 beats 3, 0.8 beats 3, 0.6 beats 2, 0.4 beats 2 -> 10 of 12
        let m = VerdictMetrics::compute(&mixed());
        assert!(close(m.roc_auc, 10.0 / 12.0));
        assert!((curve_area(&m.roc) - 10.0 / 12.0).abs() < 1e-12);
        assert_eq!(m.roc.first().unwrap().fpr, 0.0);
        assert_eq!(m.roc.last().unwrap().tpr, 1.0);
        assert_eq!(m.roc.len(), 8);
    }

    #[test]
    fn auc_ties_count_half() {
        // one positive and one negative at 0.5, one positive at 0.9, one negative at 0.2:
        // pairs (0.9>0.5, 0.9>0.2, 0.5=0.5 -> 1/2, 0.5>0.2) = 3.5 of 4
        let pairs = [(0.9, true), (0.5, true), (0.5, false), (0.2, false)];
        assert!(close(roc_auc(&pairs), 3.5 / 4.0));
        let curve = roc_curve(&pairs);
        // thresholds inf, 0.9, 0.5, 0.2
        let pts: Vec<(f64, f64)> = curve.iter().map(|p| (p.fpr, p.tpr)).collect();
        assert_eq!(pts, vec![(0.0, 0.0), (0.0, 0.5), (0.5, 1.0), (1.0, 1.0)]);
        assert!((curve_area(&curve) - 0.875).abs() < 1e-12);
        assert_eq!(midranks(&[0.5, 0.2, 0.5, 0.9]), vec![2.5, 1.0, 2.5, 4.0]);
    }

    #[test]
    fn constant_and_perfect_scores() {
        let constant: Vec<(f64, bool)> = (0..10).map(|i| (0.7, i % 3 == 0)).collect();
        assert!(close(roc_auc(&constant), 0.5));
        let perfect: Vec<(f64, bool)> = (0..10).map(|i| (i as f64 / 10.0, i >= 4)).collect();
        assert!(close(roc_auc(&perfect), 1.0));
        let reversed: Vec<(f64, bool)> = (0..10).map(|i| (i as f64 / 10.0, i < 4)).collect();
        assert!(close(roc_auc(&reversed), 0.0));
        assert_eq!(roc_auc(&[(0.3, true), (0.9, true)]), None);
        assert!(roc_curve(&[(0.3, false)]).is_empty());
    }

    #[test]
    fn calibration_bins_and_ece_by_hand() {
        let pairs = [
            (0.05, false),
            (0.15, false),
            (0.15, true),
            (0.95, true),
            (1.0, true),
            (0.1, false), // edge: bin 1
        ];
        let (bins, ece) = calibration(&pairs);
        assert_eq!(bins.len(), 10);
        assert_eq!(bins[0].count, 1);
        assert_eq!(bins[1].count, 3);
        assert_eq!(bins[9].count, 2);
        assert!(close(bins[1].mean_p, (0.15 + 0.15 + 0.1) / 3.0));
        assert!(close(bins[1].positive_rate, 1.0 / 3.0));
        assert!(close(bins[9].mean_p, 0.975));
        assert_eq!(bins[5].mean_p, None);
        assert!((bins[3].lo - 0.3).abs() < 1e-12 && (bins[3].hi - 0.4).abs() < 1e-12);
        // |0.05-0|*1 + |0.4/3 - 1/3|*3 + |0.975-1|*2, over 6
        let want = (0.05 + (0.4f64 / 3.0 - 1.0 / 3.0).abs() * 3.0 + 0.025 * 2.0) / 6.0;
        assert!(close(ece, want));
        assert_eq!(calibration(&[]).1, None);
    }

    #[test]
    fn perfectly_calibrated_bins_have_zero_ece() {
        // bin 2 at p 0.25: 1 of 4 positive; bin 7 at p 0.75: 3 of 4 positive
        let mut pairs = vec![(0.25, true), (0.25, false), (0.25, false), (0.25, false)];
        pairs.extend([(0.75, true), (0.75, true), (0.75, true), (0.75, false)]);
        assert!(close(calibration(&pairs).1, 0.0));
    }

    #[test]
    fn missing_probabilities_and_one_class() {
        let samples = [
            VerdictSample {
                truth: true,
                predicted: true,
                p_positive: None,
            },
            VerdictSample {
                truth: true,
                predicted: false,
                p_positive: None,
            },
        ];
        let m = VerdictMetrics::compute(&samples);
        assert!(close(m.accuracy, 0.5));
        // only the positive class is present: balanced accuracy = its recall
        assert!(close(m.balanced_accuracy, 0.5));
        // no negatives at all: negative precision 0/1, recall undefined
        assert!(close(m.negative.precision, 0.0));
        assert_eq!(m.negative.recall, None);
        assert_eq!(m.negative.f1, None);
        assert_eq!(m.n_with_probability, 0);
        assert_eq!((m.roc_auc, m.ece), (None, None));
        assert!(m.roc.is_empty());
        let empty = VerdictMetrics::compute(&[]);
        assert_eq!((empty.accuracy, empty.balanced_accuracy), (None, None));
    }

    #[test]
    fn f1_is_zero_when_nothing_is_right() {
        let m = class_metrics(0, 2, 3);
        assert!(close(m.precision, 0.0) && close(m.recall, 0.0) && close(m.f1, 0.0));
        let m = class_metrics(2, 1, 3);
        // P 2/3, R 2/5 -> F1 = 2 * (4/15) / (16/15) = 0.5
        assert!(close(m.f1, 0.5));
    }
}
