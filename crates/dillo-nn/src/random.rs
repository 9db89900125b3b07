//! Standard normal draws from a caller's generator, so that every random number of a run comes
//! from its seeds (candle's `Tensor::randn` draws from an unseeded one).
use rand::{Rng, RngCore};

/// A standard normal sample (Box–Muller).
pub fn randn(rng: &mut dyn RngCore) -> f32 {
    randn_f64(rng) as f32
}

/// `n` standard normal samples.
pub fn randn_vec(rng: &mut dyn RngCore, n: usize) -> Vec<f32> {
    (0..n).map(|_| randn(rng)).collect()
}

/// [`randn`] at full precision.
pub(crate) fn randn_f64(rng: &mut dyn RngCore) -> f64 {
    let u1: f64 = rng.gen::<f64>().max(1e-300);
    let u2: f64 = rng.gen::<f64>();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn draws_are_standard_normal_and_repeat_for_a_seed() {
        let v = randn_vec(&mut ChaCha8Rng::seed_from_u64(3), 20_000);
        let mean = v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
        let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / v.len() as f64;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "variance {var}");
        assert_eq!(v, randn_vec(&mut ChaCha8Rng::seed_from_u64(3), 20_000));
    }
}
