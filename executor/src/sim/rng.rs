//! The simulator's seeded random streams: SplitMix64 (Steele, Lea, Flood
//! 2014) from `rand_xoshiro`, so the simulator is deterministic for a seed on
//! any machine. What is ours is how a stream is seeded from `(seed, stream)`
//! and the few shapes the sim draws.

use rand_core::{Rng, SeedableRng};

/// A SplitMix64 stream seeded by `(seed, stream)`.
#[derive(Debug, Clone)]
pub(crate) struct SplitMix64(rand_xoshiro::SplitMix64);

impl SplitMix64 {
    /// A generator for `seed`; `stream` separates independent sequences
    /// drawn from the same seed (offsets vs noise).
    pub(crate) fn new(seed: u64, stream: u64) -> Self {
        let state = seed ^ stream.wrapping_mul(0xD1B5_4A32_D192_ED03);
        let mut g = Self(rand_xoshiro::SplitMix64::seed_from_u64(state));
        // Decorrelate nearby seeds.
        g.next_u64();
        g
    }

    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }

    /// Uniform in [0, 1): the top 53 bits, as `rand` makes an `f64`.
    pub(crate) fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [-1, 1).
    pub(crate) fn symmetric(&mut self) -> f64 {
        2.0 * self.next_f64() - 1.0
    }

    /// Triangular in (-1, 1): bounded, bell-ish (mean of two uniforms).
    pub(crate) fn triangular(&mut self) -> f64 {
        0.5 * (self.symmetric() + self.symmetric())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_values_and_ranges() {
        // Reference output of SplitMix64 for state 0 (first value after one
        // increment), as published with the algorithm.
        let mut raw = rand_xoshiro::SplitMix64::seed_from_u64(0);
        assert_eq!(raw.next_u64(), 0xE220_A839_7B1D_CDAF);
        // The sim's seeding: state 7 ^ (1 * 0xD1B5_4A32_D192_ED03), one value
        // discarded, then this (worked out apart, in Python); the figures
        // published from seeded sim runs rest on it.
        assert_eq!(SplitMix64::new(7, 1).next_u64(), 0xD11F_5A75_F721_5B2A);
        let mut g = SplitMix64::new(7, 1);
        let mut h = SplitMix64::new(7, 1);
        let mut other = SplitMix64::new(7, 2);
        let mut differs = false;
        for _ in 0..1000 {
            let (a, b) = (g.next_f64(), h.next_f64());
            assert_eq!(a, b);
            assert!((0.0..1.0).contains(&a));
            differs |= other.next_f64() != a;
            let t = g.triangular();
            h.triangular();
            assert!(t > -1.0 && t < 1.0);
        }
        assert!(differs);
    }
}
