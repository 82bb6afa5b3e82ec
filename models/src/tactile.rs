//! Causal tactile features: per-taxel magnitude now, and its peak and mean over
//! the window of samples at or before now (paper, Method; `models/FORMAT.md`).

use crate::error::InputError;
use crate::manifest::TactileSection;

/// Computes the tactile feature vector the tactile encoder consumes.
#[derive(Debug, Clone)]
pub struct TactileFeatures {
    taxels: usize,
    axes: usize,
    window: usize,
    scale: f32,
    baseline: Option<Vec<f32>>,
    sample_rate_hz: Option<f64>,
}

impl TactileFeatures {
    /// From a checked `[tactile]` section.
    pub fn new(section: &TactileSection) -> Self {
        Self {
            taxels: section.taxels(),
            axes: section.axes,
            window: section.window,
            scale: section.scale,
            baseline: section.baseline.clone(),
            sample_rate_hz: section.sample_rate_hz,
        }
    }

    /// Rate the window's samples are at (`tactile.sample_rate_hz`), when the
    /// package declares one; the caller builds the window at that rate
    /// (`models/FORMAT.md`, "Tactile sample rate").
    pub fn sample_rate_hz(&self) -> Option<f64> {
        self.sample_rate_hz
    }

    /// Raw values per sample.
    pub fn channels(&self) -> usize {
        self.taxels * self.axes
    }

    /// Largest number of samples that is used (W).
    pub fn window(&self) -> usize {
        self.window
    }

    /// Length of the feature vector (3 x taxels).
    pub fn len(&self) -> usize {
        3 * self.taxels
    }

    /// Always false: a layout has at least one taxel.
    pub fn is_empty(&self) -> bool {
        self.taxels == 0
    }

    /// Writes `[magnitude now; causal peak; causal mean] * scale` into `out`.
    ///
    /// `samples` are raw samples of [`channels`](Self::channels) values, oldest first,
    /// the last one current; only the last `window` are used. The caller has
    /// checked lengths and finiteness; `out.len()` must be [`len`](Self::len).
    pub fn compute<'a, I>(&self, samples: I, out: &mut [f32])
    where
        I: DoubleEndedIterator<Item = &'a [f32]>,
    {
        debug_assert_eq!(out.len(), self.len());
        let (now, rest) = out.split_at_mut(self.taxels);
        let (peak, mean) = rest.split_at_mut(self.taxels);
        peak.fill(0.0);
        mean.fill(0.0);
        let mut count = 0usize;
        // Newest first, so the first sample seen is "now" and the window is the last W.
        for (i, sample) in samples.rev().take(self.window).enumerate() {
            for k in 0..self.taxels {
                let m = self.magnitude(sample, k);
                if i == 0 {
                    now[k] = m;
                }
                peak[k] = peak[k].max(m);
                mean[k] += m;
            }
            count += 1;
        }
        if count == 0 {
            now.fill(0.0);
            return;
        }
        let inv = 1.0 / count as f32;
        for m in mean.iter_mut() {
            *m *= inv;
        }
        for v in out.iter_mut() {
            *v *= self.scale;
        }
    }

    /// Checks that one raw sample (of [`channels`](Self::channels) finite
    /// values) cannot make [`compute`](Self::compute) overflow, even when it
    /// fills the whole window: each taxel's magnitude (a sum of squares), its
    /// sum over W samples and its scaled value stay finite, with a factor of 2
    /// to spare for rounding. Errors name `tactile[c]`, the first channel of
    /// the taxel.
    pub fn check_sample(&self, sample: &[f32]) -> Result<(), InputError> {
        let summed = (2 * self.window.max(1)) as f32;
        let scaled = 2.0 * self.scale.abs();
        for k in 0..self.taxels.min(sample.len() / self.axes.max(1)) {
            let m = self.magnitude(sample, k);
            if !(m * summed).is_finite() || !(m * scaled).is_finite() {
                return Err(InputError::new(
                    format!("tactile[{}]", k * self.axes),
                    format!("taxel {k} reads values so large that its magnitude overflows; check the sensor's units"),
                ));
            }
        }
        Ok(())
    }

    fn magnitude(&self, sample: &[f32], taxel: usize) -> f32 {
        let start = taxel * self.axes;
        let raw = &sample[start..start + self.axes];
        let sum: f32 = match &self.baseline {
            Some(b) => raw.iter().zip(&b[start..start + self.axes]).map(|(r, o)| (r - o) * (r - o)).sum(),
            None => raw.iter().map(|r| r * r).sum(),
        };
        sum.sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn features(taxels_per_tip: usize, window: usize, scale: f32, baseline: Option<Vec<f32>>) -> TactileFeatures {
        TactileFeatures::new(&TactileSection {
            tips: vec!["a".into()],
            taxels_per_tip,
            axes: 3,
            window,
            scale,
            baseline,
            sample_rate_hz: None,
        })
    }

    fn run(f: &TactileFeatures, samples: &[Vec<f32>]) -> Vec<f32> {
        let mut out = vec![f32::NAN; f.len()];
        f.compute(samples.iter().map(Vec::as_slice), &mut out);
        out
    }

    #[test]
    fn magnitude_of_one_sample_is_the_euclidean_norm() {
        let f = features(2, 4, 1.0, None);
        // taxel 0: (3, 4, 0) -> 5; taxel 1: (1, 2, 2) -> 3
        let out = run(&f, &[vec![3.0, 4.0, 0.0, 1.0, 2.0, 2.0]]);
        assert_eq!(out, vec![5.0, 3.0, 5.0, 3.0, 5.0, 3.0]);
    }

    #[test]
    fn peak_and_mean_are_causal_over_the_window() {
        let f = features(1, 3, 1.0, None);
        // magnitudes oldest..newest: 10, 2, 6, 4 ; window 3 keeps 2, 6, 4
        let samples = [vec![0.0, 0.0, 10.0], vec![0.0, 2.0, 0.0], vec![6.0, 0.0, 0.0], vec![0.0, 0.0, -4.0]];
        let out = run(&f, &samples);
        assert_eq!(out[0], 4.0, "now is the last sample");
        assert_eq!(out[1], 6.0, "peak ignores the sample that left the window");
        assert!((out[2] - 4.0).abs() < 1e-6, "mean of 2, 6, 4");
    }

    #[test]
    fn shorter_history_uses_the_samples_there_are() {
        let f = features(1, 8, 1.0, None);
        let out = run(&f, &[vec![0.0, 3.0, 4.0], vec![1.0, 0.0, 0.0]]);
        assert_eq!(out, vec![1.0, 5.0, 3.0]);
    }

    #[test]
    fn baseline_is_subtracted_per_axis_before_the_magnitude() {
        let f = features(1, 2, 1.0, Some(vec![100.0, -50.0, 7.0]));
        let out = run(&f, &[vec![103.0, -46.0, 7.0]]);
        assert_eq!(out[0], 5.0);
    }

    #[test]
    fn scale_applies_to_every_feature() {
        let f = features(1, 2, 0.5, None);
        let out = run(&f, &[vec![0.0, 0.0, 2.0], vec![0.0, 0.0, 4.0]]);
        assert_eq!(out, vec![2.0, 2.0, 1.5]);
    }

    #[test]
    fn a_sample_that_passes_the_check_never_overflows_a_full_window() {
        // (scale, raw value on one axis = the magnitude, accepted?)
        let cases = [
            (1.0, 1.0, true),
            (1.0, 1e19, true),
            // Its square overflows.
            (1.0, 2e19, false),
            (1e-3, 1e19, true),
            // The scaled features overflow, not the magnitude.
            (1e36, 100.0, true),
            (1e36, 1000.0, false),
        ];
        for (scale, value, ok) in cases {
            let f = features(2, 8, scale, None);
            let sample = vec![value, 0.0, 0.0, 1.0, 2.0, 2.0];
            let checked = f.check_sample(&sample);
            assert_eq!(checked.is_ok(), ok, "scale {scale}, value {value}: {checked:?}");
            let out = run(&f, &vec![sample; 8]);
            if ok {
                assert!(out.iter().all(|v| v.is_finite()), "scale {scale}, value {value}: {out:?}");
            } else {
                assert_eq!(checked.unwrap_err().field, "tactile[0]");
                assert!(out.iter().any(|v| !v.is_finite()), "refused, yet the window is finite: scale {scale}, value {value}");
            }
        }
        // The taxel at fault is named by its first channel.
        let f = features(2, 8, 1.0, None);
        assert_eq!(f.check_sample(&[0.0, 0.0, 0.0, 0.0, 1e30, 0.0]).unwrap_err().field, "tactile[3]");
    }
}
