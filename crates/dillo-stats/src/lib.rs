//! # dillo-stats
//!
//! The statistics behind every success rate and paired comparison dillo reports, in one leaf
//! crate so that the policy evaluation, the steering evaluation and the human-rating tables use
//! the same formulas: the Wilson score interval of a proportion and the exact McNemar test of
//! paired binary outcomes.

/// The 95 % normal quantile used by [`wilson_interval`].
pub const Z_95: f64 = 1.959_963_984_540_054;

/// The 95 % Wilson score interval of `successes` out of `n` (z = 1.959964); `(0, 1)` for `n = 0`.
pub fn wilson_interval(successes: usize, n: usize) -> (f64, f64) {
    wilson_interval_z(successes, n, Z_95)
}

/// The Wilson score interval for a given normal quantile `z`; `(0, 1)` for `n = 0`.
pub fn wilson_interval_z(successes: usize, n: usize, z: f64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let n_f = n as f64;
    let p = successes as f64 / n_f;
    let z2 = z * z;
    let denom = 1.0 + z2 / n_f;
    let centre = (p + z2 / (2.0 * n_f)) / denom;
    let half = z * (p * (1.0 - p) / n_f + z2 / (4.0 * n_f * n_f)).sqrt() / denom;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// Exact two-sided McNemar test: the binomial test of `b` against `c` discordant pairs at
/// p = 1/2 (1 when there are none).
pub fn mcnemar_exact(b: usize, c: usize) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    let k = b.min(c);
    // P(X <= k) for X ~ Bin(n, 1/2), computed in logs so that large n does not overflow.
    let ln_choose = |n: usize, k: usize| -> f64 {
        (1..=k)
            .map(|i| ((n - k + i) as f64).ln() - (i as f64).ln())
            .sum()
    };
    let tail: f64 = (0..=k)
        .map(|i| (ln_choose(n, i) - n as f64 * std::f64::consts::LN_2).exp())
        .sum();
    (2.0 * tail).min(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_known_values() {
        // Reference values from statsmodels' proportion_confint(method="wilson").
        let (lo, hi) = wilson_interval(8, 10);
        assert!(
            (lo - 0.490_162).abs() < 1e-5 && (hi - 0.943_318).abs() < 1e-5,
            "{lo} {hi}"
        );
        let (lo, hi) = wilson_interval(0, 20);
        assert!(lo == 0.0 && (hi - 0.161_125).abs() < 1e-5, "{lo} {hi}");
        let (lo, hi) = wilson_interval(50, 50);
        assert!((lo - 0.928_652).abs() < 1e-5 && hi == 1.0, "{lo} {hi}");
        let (lo, hi) = wilson_interval(1, 2);
        assert!(
            (lo - 0.094_531).abs() < 1e-5 && (hi - 0.905_469).abs() < 1e-5,
            "{lo} {hi}"
        );
        assert_eq!(wilson_interval(0, 0), (0.0, 1.0));
        // A wider quantile gives a wider interval around the same centre.
        let (l90, h90) = wilson_interval_z(8, 10, 1.644_854);
        assert!(l90 > 0.490_162 && h90 < 0.943_318, "{l90} {h90}");
    }

    #[test]
    fn mcnemar_exact_matches_known_values() {
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        // 10 vs 0 discordant: 2 * 0.5^10
        assert!((mcnemar_exact(10, 0) - 2.0 / 1024.0).abs() < 1e-12);
        // symmetric
        assert_eq!(mcnemar_exact(3, 7), mcnemar_exact(7, 3));
        assert!((mcnemar_exact(5, 5) - 1.0).abs() < 1e-12);
        // scipy.stats.binomtest(2, 20, 0.5).pvalue
        assert!((mcnemar_exact(2, 18) - 0.000_402_45).abs() < 1e-7);
        // Large counts stay finite.
        assert!(mcnemar_exact(400, 600) < 1e-9);
    }
}
