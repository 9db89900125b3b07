//! The human validation study (`dillo eval human`): how often raters agree with each method's
//! verdicts and how they score its descriptions' atomic facts, and how much the raters agree with
//! each other.
//!
//! - **Verdict agreement** of a method: the share of its rated items whose shown verdict the rater
//!   agreed with (Wilson 95 % interval). **Positive agreement**, the paper's figure (84.1 % on 60
//!   MetaWorld episodes): among the items the rater judged positive, the share the method also
//!   called positive.
//! - **Fact score**: the mean of the raters' 0 / 0.5 / 1 scores of the description's atomic facts
//!   (the slots its parse mentions).
//! - **Cohen's kappa** between each pair of raters, over the items both rated, on their own verdicts
//!   (positive or not), with a 95 % percentile bootstrap interval over items (seeded).
use std::collections::{BTreeMap, HashMap};

use dillo_data::Rating;
use dillo_stats::wilson_interval;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Bootstrap resamples of the kappa interval.
pub const KAPPA_BOOTSTRAP: usize = 2000;

/// One method's agreement with the raters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MethodAgreement {
    pub method: String,
    /// Ratings of this method's items.
    pub ratings: usize,
    /// Ratings that agreed with the shown verdict.
    pub verdict_agree: usize,
    pub verdict_agreement: f64,
    /// Wilson 95 % interval of `verdict_agreement`.
    pub verdict_lo: f64,
    pub verdict_hi: f64,
    /// Ratings whose rater judged the chunk positive, and of those the method's positives.
    pub rater_positive: usize,
    pub positive_agree: usize,
    /// `positive_agree / rater_positive` (None without a rater-positive item).
    pub positive_agreement: Option<f64>,
    /// Mean fact score over the ratings with scored facts (None without any).
    pub fact_score: Option<f64>,
    /// Facts scored.
    pub facts: usize,
}

/// Cohen's kappa of two raters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RaterPair {
    pub a: String,
    pub b: String,
    /// Items both rated.
    pub items: usize,
    /// Share of those on which their own verdicts agree.
    pub observed: f64,
    /// Cohen's kappa (None when chance agreement is 1: both always gave one answer).
    pub kappa: Option<f64>,
    /// 95 % percentile bootstrap interval over items (None with fewer than 2 items).
    pub kappa_lo: Option<f64>,
    pub kappa_hi: Option<f64>,
}

/// The study's results.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HumanReport {
    pub ratings: usize,
    pub raters: Vec<String>,
    /// Items rated at least once.
    pub items: usize,
    /// One row per method, by name.
    pub methods: Vec<MethodAgreement>,
    /// One row per pair of raters with a shared item.
    pub pairs: Vec<RaterPair>,
    /// The bootstrap's seed.
    pub seed: u64,
}

/// Cohen's kappa of paired binary answers (None when chance agreement is 1).
pub fn cohen_kappa(pairs: &[(bool, bool)]) -> Option<f64> {
    if pairs.is_empty() {
        return None;
    }
    let n = pairs.len() as f64;
    let po = pairs.iter().filter(|(a, b)| a == b).count() as f64 / n;
    let pa = pairs.iter().filter(|(a, _)| *a).count() as f64 / n;
    let pb = pairs.iter().filter(|(_, b)| *b).count() as f64 / n;
    let pe = pa * pb + (1.0 - pa) * (1.0 - pb);
    (pe < 1.0 - 1e-12).then(|| (po - pe) / (1.0 - pe))
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i]
}

impl HumanReport {
    /// The report of `ratings`. A rater's later rating of an item replaces an earlier one (a
    /// corrected answer). `seed` fixes the bootstrap.
    pub fn compute(ratings: &[Rating], seed: u64) -> Self {
        // The last rating of each (rater, item).
        let mut latest: BTreeMap<(String, u32), &Rating> = BTreeMap::new();
        for r in ratings {
            latest.insert((r.rater.clone(), r.item_id), r);
        }
        let mut by_method: BTreeMap<&str, Vec<&Rating>> = BTreeMap::new();
        for r in latest.values() {
            by_method.entry(r.method.as_str()).or_default().push(r);
        }
        let methods = by_method
            .into_iter()
            .map(|(method, rs)| {
                let agree = rs.iter().filter(|r| r.verdict_agree).count();
                let (lo, hi) = wilson_interval(agree, rs.len());
                let rater_pos: Vec<_> = rs.iter().filter(|r| r.rater_positive()).collect();
                let pos_agree = rater_pos.iter().filter(|r| r.shown_positive).count();
                let scores: Vec<f64> = rs
                    .iter()
                    .flat_map(|r| r.facts.iter().map(|f| f.score))
                    .collect();
                MethodAgreement {
                    method: method.to_string(),
                    ratings: rs.len(),
                    verdict_agree: agree,
                    verdict_agreement: agree as f64 / rs.len() as f64,
                    verdict_lo: lo,
                    verdict_hi: hi,
                    rater_positive: rater_pos.len(),
                    positive_agree: pos_agree,
                    positive_agreement: (!rater_pos.is_empty())
                        .then(|| pos_agree as f64 / rater_pos.len() as f64),
                    fact_score: (!scores.is_empty())
                        .then(|| scores.iter().sum::<f64>() / scores.len() as f64),
                    facts: scores.len(),
                }
            })
            .collect();
        let mut per_rater: BTreeMap<&str, HashMap<u32, bool>> = BTreeMap::new();
        for ((rater, item), r) in &latest {
            per_rater
                .entry(rater.as_str())
                .or_default()
                .insert(*item, r.rater_positive());
        }
        let raters: Vec<String> = per_rater.keys().map(|s| s.to_string()).collect();
        let mut pairs = Vec::new();
        let names: Vec<&str> = per_rater.keys().copied().collect();
        for (i, a) in names.iter().enumerate() {
            for b in &names[i + 1..] {
                let (ra, rb) = (&per_rater[a], &per_rater[b]);
                let mut shared: Vec<u32> =
                    ra.keys().filter(|k| rb.contains_key(k)).copied().collect();
                if shared.is_empty() {
                    continue;
                }
                shared.sort_unstable();
                let answers: Vec<(bool, bool)> = shared.iter().map(|k| (ra[k], rb[k])).collect();
                let kappa = cohen_kappa(&answers);
                let (kappa_lo, kappa_hi) = if answers.len() >= 2 && kappa.is_some() {
                    let mut rng = ChaCha8Rng::seed_from_u64(seed);
                    // A resample in which one rater gave one answer throughout has no kappa
                    // (all of its agreement is chance): it counts as 0.
                    let mut draws: Vec<f64> = (0..KAPPA_BOOTSTRAP)
                        .map(|_| {
                            let sample: Vec<(bool, bool)> = (0..answers.len())
                                .map(|_| answers[rng.gen_range(0..answers.len())])
                                .collect();
                            cohen_kappa(&sample).unwrap_or(0.0)
                        })
                        .collect();
                    draws.sort_by(f64::total_cmp);
                    (
                        Some(percentile(&draws, 0.025)),
                        Some(percentile(&draws, 0.975)),
                    )
                } else {
                    (None, None)
                };
                pairs.push(RaterPair {
                    a: a.to_string(),
                    b: b.to_string(),
                    items: answers.len(),
                    observed: answers.iter().filter(|(x, y)| x == y).count() as f64
                        / answers.len() as f64,
                    kappa,
                    kappa_lo,
                    kappa_hi,
                });
            }
        }
        let items = latest
            .keys()
            .map(|(_, item)| *item)
            .collect::<std::collections::BTreeSet<_>>()
            .len();
        HumanReport {
            ratings: latest.len(),
            raters,
            items,
            methods,
            pairs,
            seed,
        }
    }

    /// The report as markdown tables.
    pub fn to_markdown(&self) -> String {
        let pct = |x: f64| format!("{:.1} %", 100.0 * x);
        let opt = |x: Option<f64>, f: &dyn Fn(f64) -> String| x.map_or("–".to_string(), f);
        let mut s = format!(
            "### Human validation\n\n{} ratings of {} items by {} rater(s) ({}).\n\n\
             | method | ratings | verdict agreement [95 % CI] | positive agreement | fact score (facts) |\n\
             |---|---|---|---|---|\n",
            self.ratings,
            self.items,
            self.raters.len(),
            self.raters.join(", ")
        );
        for m in &self.methods {
            s += &format!(
                "| {} | {} | {} [{:.1}, {:.1}] ({}/{}) | {} | {} ({}) |\n",
                m.method,
                m.ratings,
                pct(m.verdict_agreement),
                100.0 * m.verdict_lo,
                100.0 * m.verdict_hi,
                m.verdict_agree,
                m.ratings,
                m.positive_agreement.map_or("–".to_string(), |p| format!(
                    "{} ({}/{})",
                    pct(p),
                    m.positive_agree,
                    m.rater_positive
                )),
                opt(m.fact_score, &|x| format!("{x:.3}")),
                m.facts,
            );
        }
        if !self.pairs.is_empty() {
            s += "\n| raters | shared items | observed agreement | Cohen's kappa [95 % bootstrap CI] |\n|---|---|---|---|\n";
            for p in &self.pairs {
                let ci = match (p.kappa_lo, p.kappa_hi) {
                    (Some(lo), Some(hi)) => format!(" [{lo:.2}, {hi:.2}]"),
                    _ => String::new(),
                };
                s += &format!(
                    "| {} / {} | {} | {} | {}{} |\n",
                    p.a,
                    p.b,
                    p.items,
                    pct(p.observed),
                    opt(p.kappa, &|k| format!("{k:.2}")),
                    ci
                );
            }
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dillo_data::FactScore;

    fn r(rater: &str, item: u32, method: &str, shown: bool, agree: bool, score: f64) -> Rating {
        Rating {
            rater: rater.into(),
            session: "s".into(),
            item_id: item,
            episode_id: 0,
            decision_index: item,
            method: method.into(),
            shown_positive: shown,
            verdict_agree: agree,
            facts: vec![FactScore {
                slot: "robot.x".into(),
                label: "left".into(),
                score,
            }],
            given_at_ms: 0,
        }
    }

    #[test]
    fn kappa_matches_a_worked_example() {
        // 20 items: both yes 7, a yes b no 3, a no b yes 2, both no 8:
        // po = 0.75, pa = 0.5, pb = 0.45, pe = 0.5 -> kappa = 0.5.
        let mut v = vec![(true, true); 7];
        v.extend(vec![(true, false); 3]);
        v.extend(vec![(false, true); 2]);
        v.extend(vec![(false, false); 8]);
        assert!((cohen_kappa(&v).unwrap() - 0.5).abs() < 1e-12);
        assert_eq!(cohen_kappa(&[(true, true), (true, true)]), None);
        assert!((cohen_kappa(&[(true, true), (false, false)]).unwrap() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn agreement_per_method_and_the_last_answer_counts() {
        let ratings = vec![
            r("ann", 0, "dillo", true, false, 0.0),
            r("ann", 0, "dillo", true, true, 1.0), // corrected
            r("ann", 1, "dillo", false, true, 0.5),
            r("ann", 2, "geometric", true, true, 1.0),
            r("ann", 3, "geometric", true, false, 0.0),
        ];
        let rep = HumanReport::compute(&ratings, 1);
        assert_eq!(rep.ratings, 4);
        let d = &rep.methods[0];
        assert_eq!(
            (d.method.as_str(), d.ratings, d.verdict_agree),
            ("dillo", 2, 2)
        );
        assert_eq!((d.rater_positive, d.positive_agree), (1, 1));
        assert!((d.fact_score.unwrap() - 0.75).abs() < 1e-12);
        let g = &rep.methods[1];
        assert_eq!((g.verdict_agree, g.ratings), (1, 2));
        assert!(g.verdict_lo < 0.5 && g.verdict_hi > 0.5);
        assert!(rep.pairs.is_empty());
        assert!(rep.to_markdown().contains("| dillo | 2 | 100.0 %"));
    }

    #[test]
    fn rater_pairs_get_kappa_with_a_reproducible_interval() {
        let mut ratings = Vec::new();
        for i in 0..30u32 {
            let truth = i % 3 != 0;
            ratings.push(r("ann", i, "dillo", true, truth, 1.0));
            // bob disagrees with ann on every fifth item.
            let b = if i % 5 == 0 { !truth } else { truth };
            ratings.push(r("bob", i, "dillo", true, b, 1.0));
        }
        let rep = HumanReport::compute(&ratings, 7);
        let p = &rep.pairs[0];
        assert_eq!(p.items, 30);
        assert!((p.observed - 0.8).abs() < 1e-12);
        let k = p.kappa.unwrap();
        assert!(p.kappa_lo.unwrap() <= k && k <= p.kappa_hi.unwrap());
        assert_eq!(rep, HumanReport::compute(&ratings, 7));
        assert!(rep.to_markdown().contains("ann / bob | 30 | 80.0 %"));
    }
}
