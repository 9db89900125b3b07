//! NumPy's legacy `RandomState` generator (MT19937 with `init_genrand` seeding and 53-bit doubles).
//!
//! MetaWorld's MT1 benchmark draws its 50 task variants with `np.random.seed(seed)` followed by
//! `np.random.uniform(low, high)`; reproducing that stream lets [`crate::TaskVariant::mt1`] give the
//! exact variants Python MetaWorld uses.

const N: usize = 624;
const M: usize = 397;

/// The Mersenne Twister as NumPy's `RandomState` uses it.
#[derive(Clone)]
pub struct Mt19937 {
    state: [u32; N],
    index: usize,
}

impl Mt19937 {
    /// `np.random.seed(seed)` for an integer seed.
    pub fn new(seed: u32) -> Self {
        let mut state = [0u32; N];
        state[0] = seed;
        for i in 1..N {
            let prev = state[i - 1];
            state[i] = 1_812_433_253u32
                .wrapping_mul(prev ^ (prev >> 30))
                .wrapping_add(i as u32);
        }
        Self { state, index: N }
    }

    fn twist(&mut self) {
        for i in 0..N {
            let y = (self.state[i] & 0x8000_0000) | (self.state[(i + 1) % N] & 0x7fff_ffff);
            let mut next = self.state[(i + M) % N] ^ (y >> 1);
            if y & 1 != 0 {
                next ^= 0x9908_b0df;
            }
            self.state[i] = next;
        }
        self.index = 0;
    }

    /// Next 32-bit output.
    pub fn next_u32(&mut self) -> u32 {
        if self.index >= N {
            self.twist();
        }
        let mut y = self.state[self.index];
        self.index += 1;
        y ^= y >> 11;
        y ^= (y << 7) & 0x9d2c_5680;
        y ^= (y << 15) & 0xefc6_0000;
        y ^= y >> 18;
        y
    }

    /// `random_sample()`: a double in `[0, 1)` from two outputs (53 random bits).
    pub fn next_f64(&mut self) -> f64 {
        let a = (self.next_u32() >> 5) as f64;
        let b = (self.next_u32() >> 6) as f64;
        (a * 67_108_864.0 + b) / 9_007_199_254_740_992.0
    }

    /// `uniform(low, high)` element-wise: `low + (high - low) * random_sample()`.
    pub fn uniform(&mut self, low: &[f64], high: &[f64]) -> Vec<f64> {
        low.iter()
            .zip(high)
            .map(|(&l, &h)| l + (h - l) * self.next_f64())
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_reference_mersenne_twister() {
        // Reference outputs of init_genrand(5489), the generator's canonical default seed.
        let mut mt = Mt19937::new(5489);
        assert_eq!(mt.next_u32(), 3_499_211_612);
        assert_eq!(mt.next_u32(), 581_869_302);
        assert_eq!(mt.next_u32(), 3_890_346_734);
        // The 10000th output of the reference implementation.
        let mut mt = Mt19937::new(5489);
        let mut last = 0;
        for _ in 0..10_000 {
            last = mt.next_u32();
        }
        assert_eq!(last, 4_123_659_995);
    }

    #[test]
    fn doubles_are_in_unit_interval() {
        let mut mt = Mt19937::new(42);
        for _ in 0..1000 {
            let x = mt.next_f64();
            assert!((0.0..1.0).contains(&x));
        }
        // np.random.seed(42); np.random.random_sample() == 0.3745401188473625
        assert_eq!(Mt19937::new(42).next_f64(), 0.374_540_118_847_362_5);
    }
}
