//! `meta/stats.json`: per-dimension statistics, the student's input normalisation comes from these.
use serde::{Deserialize, Serialize};

use crate::record::DecisionStep;

/// Mean, standard deviation, minimum and maximum per dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureStats {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    pub min: Vec<f64>,
    pub max: Vec<f64>,
}

impl FeatureStats {
    /// Statistics of equally long vectors (population standard deviation, two-pass).
    pub fn of<'a, I>(vectors: I, dim: usize) -> Self
    where
        I: Iterator<Item = Vec<f64>> + Clone + 'a,
    {
        let mut n = 0usize;
        let mut sum = vec![0.0; dim];
        let mut min = vec![f64::INFINITY; dim];
        let mut max = vec![f64::NEG_INFINITY; dim];
        for v in vectors.clone() {
            n += 1;
            for i in 0..dim {
                sum[i] += v[i];
                min[i] = min[i].min(v[i]);
                max[i] = max[i].max(v[i]);
            }
        }
        let nf = n.max(1) as f64;
        let mean: Vec<f64> = sum.iter().map(|s| s / nf).collect();
        let mut var = vec![0.0; dim];
        for v in vectors {
            for i in 0..dim {
                var[i] += (v[i] - mean[i]).powi(2);
            }
        }
        let std = var.iter().map(|s| (s / nf).sqrt()).collect();
        if n == 0 {
            min = vec![0.0; dim];
            max = vec![0.0; dim];
        }
        Self {
            mean,
            std,
            min,
            max,
        }
    }
}

/// Statistics of a dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    pub tuples: usize,
    pub latent: FeatureStats,
    pub chunk: FeatureStats,
    pub obs_t: FeatureStats,
}

impl Stats {
    /// Compute over all rows.
    pub fn compute(rows: &[DecisionStep]) -> Self {
        let dim = |f: fn(&DecisionStep) -> usize| rows.first().map_or(0, f);
        let latent = rows
            .iter()
            .map(|r| r.latent.iter().map(|&x| x as f64).collect());
        let chunk = rows
            .iter()
            .map(|r| r.chunk.iter().map(|&x| x as f64).collect());
        let obs = rows.iter().map(|r| r.obs_t.clone());
        Self {
            tuples: rows.len(),
            latent: FeatureStats::of(latent, dim(|r| r.latent.len())),
            chunk: FeatureStats::of(chunk, dim(|r| r.chunk.len())),
            obs_t: FeatureStats::of(obs, dim(|r| r.obs_t.len())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn feature_stats_of_known_values() {
        let v = vec![vec![1.0, 10.0], vec![3.0, 10.0]];
        let s = FeatureStats::of(v.into_iter(), 2);
        assert_eq!(s.mean, vec![2.0, 10.0]);
        assert_eq!(s.std, vec![1.0, 0.0]);
        assert_eq!(s.min, vec![1.0, 10.0]);
        assert_eq!(s.max, vec![3.0, 10.0]);
    }
}
