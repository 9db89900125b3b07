//! How far a request lies from what the judge was trained on.
//!
//! The score of a vector is the root mean square of its per-dimension z-scores against the judge's
//! training statistics (the normaliser saved with it): about 1 for a typical training input,
//! growing with the distance. A candidate's score is the larger of its latent's and its chunk's.
//! Over [`crate::api::Limits::max_ood_score`] the candidate is **refused**: its verdict is still
//! reported, flagged `out_of_distribution`, but it is never selected; when every candidate is
//! refused (as when the latent itself is far out) the answer is the fallback rule's choice made
//! with no verdicts, as at a missed deadline.
use dillo_model::normalize::Normalizer;

/// Root mean square of `(x - mean) / std` over the dimensions.
fn rms_z(x: &[f32], mean: &[f32], std: &[f32]) -> f64 {
    let sum: f64 = x
        .iter()
        .zip(mean)
        .zip(std)
        .map(|((&v, &m), &s)| ((v as f64 - m as f64) / s as f64).powi(2))
        .sum();
    (sum / x.len().max(1) as f64).sqrt()
}

/// The scores of one request: its latent's, and each candidate's (latent or chunk, the larger).
#[derive(Debug, Clone, PartialEq)]
pub struct OodScores {
    pub latent: f64,
    pub candidates: Vec<f64>,
}

/// Score `latent` and `chunks` against `stats` (dimensions checked by the request's validation).
pub fn score(stats: &Normalizer, latent: &[f32], chunks: &[Vec<f32>]) -> OodScores {
    let z = rms_z(latent, &stats.latent_mean, &stats.latent_std);
    OodScores {
        latent: z,
        candidates: chunks
            .iter()
            .map(|c| z.max(rms_z(c, &stats.chunk_mean, &stats.chunk_std)))
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_training_like_input_scores_about_one_and_a_far_one_scores_high() {
        let stats = Normalizer {
            latent_mean: vec![0.0, 1.0],
            latent_std: vec![1.0, 0.5],
            chunk_mean: vec![0.0; 3],
            chunk_std: vec![0.5; 3],
        };
        let s = score(
            &stats,
            &[1.0, 1.5],
            &[vec![0.5, -0.5, 0.5], vec![5.0, 0.0, 0.0]],
        );
        assert!((s.latent - 1.0).abs() < 1e-9, "{s:?}");
        assert!((s.candidates[0] - 1.0).abs() < 1e-9, "{s:?}");
        assert!(
            (s.candidates[1] - (100.0f64 / 3.0).sqrt()).abs() < 1e-9,
            "{s:?}"
        );
        // A far latent makes every candidate far.
        let far = score(&stats, &[100.0, 1.0], &[vec![0.0; 3]]);
        assert!(far.candidates[0] > 70.0, "{far:?}");
    }
}
