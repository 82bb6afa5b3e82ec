//! SplitMix64: a tiny, seedable, portable PRNG (Steele, Lea, Flood 2014), so
//! the simulator is deterministic for a seed without an extra dependency.

/// SplitMix64 generator.
#[derive(Debug, Clone)]
pub(crate) struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    /// A generator for `seed`; `stream` separates independent sequences
    /// drawn from the same seed (offsets vs noise).
    pub(crate) fn new(seed: u64, stream: u64) -> Self {
        let mut g = Self { state: seed ^ stream.wrapping_mul(0xD1B5_4A32_D192_ED03) };
        // Decorrelate nearby seeds.
        g.next_u64();
        g
    }

    pub(crate) fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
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
        let mut raw = SplitMix64 { state: 0 };
        assert_eq!(raw.next_u64(), 0xE220_A839_7B1D_CDAF);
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
