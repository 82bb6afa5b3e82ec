//! The paper's privileged targets (Eq. 3-4 of the TacSushi paper; see `docs/dataset-targets.md`),
//! computed per episode from its tactile samples.
//!
//! For an episode of `T` samples `r_1..r_T` (`3K` values each) and outcome `m`, at the
//! 1-based sample `t` (`t = frame_index + 1`):
//!
//! - `tau_s[k] = ||r_s[3k..3k+3]||_2`, `u_s = max_k tau_s[k]`;
//! - window `S_t = {t+1, ..., t+H_c}`;
//! - `rho_t = min((t + H_c) / T, 1)`;
//! - `y_risk_t = clip(max_{s in S_t} u_s / (Q_alpha(u_1..u_T) + eps), 0, 1)`;
//! - `y_value_t = m rho_t (1 - y_risk_t)`;
//! - `b_tac_t = [tau_{t+H_c}; mean_{s in S_t} tau_s; y_risk_t; rho_t]` (`2K + 2` values);
//! - imitation mask `m_t = m`.
//!
//! The paper leaves two choices open; this crate's are [`QUANTILE_RULE`] and
//! [`WINDOW_RULE`] (both written into `info.json`).

use thiserror::Error;

/// Window length `H_c` in samples (1.10 s at 30 Hz).
pub const H_C: usize = 33;
/// Quantile level of the risk normaliser.
pub const ALPHA: f64 = 0.90;
/// Added to the quantile so an episode without contact gives risk 0, not 0/0.
pub const EPS: f64 = 1e-6;
/// Sample rate the targets assume: `H_c = 33` samples is the paper's 1.10 s at 30 Hz.
pub const TARGET_HZ: f64 = 30.0;

/// How `Q_alpha` is computed (the paper does not say).
pub const QUANTILE_RULE: &str = "linear interpolation between order statistics (Hyndman-Fan type 7, numpy.quantile's default \
     method='linear'): sort u_1..u_T ascending into v_0..v_{T-1}, h = (T - 1) * alpha, \
     Q = v_floor(h) + (h - floor(h)) * (v_floor(h)+1 - v_floor(h)); over every sample of the episode";

/// What a window that runs past the episode end holds (the paper does not say).
pub const WINDOW_RULE: &str = "hold the last sample: a sample index s > T in S_t stands for s = T (the hand's state at the \
     end of the episode persists), so every window has H_c samples, mean_t divides by H_c, and tau_{t+H_c} is tau_T when \
     t + H_c > T; the last frame (t = T) gets H_c copies of sample T. Column window_inside counts the samples of S_t inside \
     the episode (H_c down to 0) for a trainer that prefers to mask or weight those frames";

/// The constants of Eq. 3-4. [`Params::PAPER`] is the paper's; tests use small windows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Params {
    /// Window length in samples.
    pub h_c: usize,
    /// Quantile level.
    pub alpha: f64,
    /// Added to the quantile.
    pub eps: f64,
}

impl Params {
    /// `H_c = 33`, `alpha = 0.90`, `eps = 1e-6`.
    pub const PAPER: Params = Params { h_c: H_C, alpha: ALPHA, eps: EPS };
}

/// The outcome of an episode as the targets see it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Label {
    /// `m = 1`.
    Success,
    /// `m = 0`: every consequence target kept, actions excluded from imitation.
    Failure,
    /// Not judged (only converted with `--allow-unlabelled`): `m = 0` (never imitated)
    /// and `y_value = NaN` (the outcome it depends on is unknown: mask it).
    Unlabelled,
}

/// Targets of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameTargets {
    /// `y_risk_t` in [0, 1].
    pub y_risk: f64,
    /// `y_value_t`; NaN for [`Label::Unlabelled`].
    pub y_value: f64,
    /// `rho_t` in (0, 1].
    pub rho: f64,
    /// `b_tac_t`: `2K + 2` values (endpoint magnitudes, window means, risk, rho).
    pub b_tac: Vec<f64>,
    /// Imitation mask `m_t`.
    pub m: f64,
    /// Samples of `S_t` inside the episode (`H_c` down to 0).
    pub window_inside: usize,
}

/// Targets of one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeTargets {
    /// `Q_alpha(u_1..u_T)`.
    pub quantile: f64,
    /// One per sample, in order.
    pub frames: Vec<FrameTargets>,
}

/// Inputs the targets are not defined for.
#[derive(Debug, Error, PartialEq)]
pub enum TargetError {
    /// `T = 0`.
    #[error("the episode has no samples")]
    Empty,
    /// A sample's length is not `3K` with the first sample's `K`.
    #[error("sample {index} has {len} tactile values; expected {expected} (3 axes per taxel, as the first sample)")]
    Length {
        /// 0-based sample.
        index: usize,
        /// Its length.
        len: usize,
        /// The first sample's length.
        expected: usize,
    },
    /// A value is NaN or infinite.
    #[error("sample {index}, channel {channel} is not finite ({value})")]
    NotFinite {
        /// 0-based sample.
        index: usize,
        /// Channel.
        channel: usize,
        /// The value.
        value: f32,
    },
    /// `H_c = 0`, `alpha` outside [0, 1] or a negative `eps`.
    #[error("invalid parameters {0:?}")]
    Params(Params),
}

/// Per-taxel magnitudes `tau[k] = ||r[3k..3k+3]||_2` (in f64).
pub fn magnitudes(r: &[f32]) -> Vec<f64> {
    r.chunks_exact(3).map(|a| (f64::from(a[0]).powi(2) + f64::from(a[1]).powi(2) + f64::from(a[2]).powi(2)).sqrt()).collect()
}

/// `Q_alpha` by [`QUANTILE_RULE`]. `values` must not be empty.
pub fn quantile_linear(values: &[f64], alpha: f64) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    quantile_sorted(v.len() as u64, alpha, |k| v[k as usize])
}

/// `numpy.quantile(x, q)` (method `linear`, [`QUANTILE_RULE`]) of `n >= 1` values in
/// ascending order, given as `at(k)` = the k-th smallest (0-based): [`quantile_linear`] on
/// its sorted copy, and the dataset statistics on sorted columns and pixel histograms.
pub(crate) fn quantile_sorted(n: u64, q: f64, at: impl Fn(u64) -> f64) -> f64 {
    let h = (n - 1) as f64 * q;
    let lo = (h.floor() as u64).min(n - 1);
    let hi = (lo + 1).min(n - 1);
    lerp(at(lo), at(hi), h - lo as f64)
}

/// Linear interpolation as numpy's `_lerp` does it (from `b` backwards when `t >= 0.5`).
fn lerp(a: f64, b: f64, t: f64) -> f64 {
    let d = b - a;
    if t >= 0.5 { b - d * (1.0 - t) } else { a + d * t }
}

/// The targets of every sample of an episode (`samples[i]` is `r_{i+1}`).
pub fn episode_targets<S: AsRef<[f32]>>(samples: &[S], label: Label, p: Params) -> Result<EpisodeTargets, TargetError> {
    if p.h_c == 0 || !(0.0..=1.0).contains(&p.alpha) || p.eps.is_nan() || p.eps < 0.0 {
        return Err(TargetError::Params(p));
    }
    let first = samples.first().ok_or(TargetError::Empty)?.as_ref().len();
    let mut tau = Vec::with_capacity(samples.len());
    for (index, s) in samples.iter().enumerate() {
        let s = s.as_ref();
        if s.len() != first || !s.len().is_multiple_of(3) {
            return Err(TargetError::Length { index, len: s.len(), expected: first });
        }
        if let Some((channel, &value)) = s.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(TargetError::NotFinite { index, channel, value });
        }
        tau.push(magnitudes(s));
    }
    let k = first / 3;
    let t_len = samples.len();
    let u: Vec<f64> = tau.iter().map(|t| t.iter().copied().fold(0.0, f64::max)).collect();
    let quantile = quantile_linear(&u, p.alpha);
    let m = match label {
        Label::Success => 1.0,
        Label::Failure | Label::Unlabelled => 0.0,
    };
    // 1-based sample s -> 0-based index, held at the last sample past the end.
    let at = |s: usize| s.min(t_len) - 1;
    let frames = (1..=t_len)
        .map(|t| {
            let window = t + 1..=t + p.h_c;
            let peak = window.clone().map(|s| u[at(s)]).fold(0.0, f64::max);
            let y_risk = (peak / (quantile + p.eps)).clamp(0.0, 1.0);
            let rho = ((t + p.h_c) as f64 / t_len as f64).min(1.0);
            let y_value = match label {
                Label::Unlabelled => f64::NAN,
                _ => m * rho * (1.0 - y_risk),
            };
            let mut b_tac = Vec::with_capacity(2 * k + 2);
            b_tac.extend_from_slice(&tau[at(t + p.h_c)]);
            let mut mean = vec![0.0; k];
            for s in window {
                for (acc, v) in mean.iter_mut().zip(&tau[at(s)]) {
                    *acc += v;
                }
            }
            b_tac.extend(mean.iter().map(|v| v / p.h_c as f64));
            b_tac.push(y_risk);
            b_tac.push(rho);
            let window_inside = t_len.saturating_sub(t).min(p.h_c);
            FrameTargets { y_risk, y_value, rho, b_tac, m, window_inside }
        })
        .collect();
    Ok(EpisodeTargets { quantile, frames })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One sample of `K` taxels from their (x, y, z).
    fn sample(taxels: &[[f32; 3]]) -> Vec<f32> {
        taxels.iter().flatten().copied().collect()
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    fn assert_frame(f: &FrameTargets, y_risk: f64, rho: f64, y_value: f64, b_tac: &[f64], inside: usize) {
        assert!(close(f.y_risk, y_risk), "y_risk {} != {y_risk}", f.y_risk);
        assert!(close(f.rho, rho), "rho {} != {rho}", f.rho);
        assert!(close(f.y_value, y_value), "y_value {} != {y_value}", f.y_value);
        assert_eq!(f.b_tac.len(), b_tac.len());
        for (i, (got, want)) in f.b_tac.iter().zip(b_tac).enumerate() {
            assert!(close(*got, *want), "b_tac[{i}] {got} != {want}");
        }
        assert_eq!(f.window_inside, inside);
    }

    /// K = 2 taxels, T = 5, H_c = 2, alpha = 0.9, eps = 2 (so Q + eps is a round 10).
    ///
    /// tau (taxel 0, taxel 1) and u = max:
    ///   s1: (0,6,8) -> 10, (0,0,0) -> 0   u = 10
    ///   s2: (0,0,0) -> 0,  (2,0,0) -> 2   u = 2
    ///   s3: (3,4,0) -> 5,  (0,0,1) -> 1   u = 5
    ///   s4: (1,2,2) -> 3,  (0,4,3) -> 5   u = 5
    ///   s5: (0,0,0) -> 0,  (0,0,1) -> 1   u = 1
    /// sorted u = 1 2 5 5 10; h = 4 * 0.9 = 3.6; Q = v3 + 0.6 (v4 - v3) = 5 + 0.6 * 5 = 8;
    /// Q + eps = 10. Samples past T = 5 stand for s5 (hold the last sample).
    ///   t=1: S={2,3}  peak 5 -> risk 0.5; rho 3/5 = 0.6; end tau_3 = (5,1);
    ///        mean ((0+5)/2, (2+1)/2) = (2.5, 1.5); value 0.6 * 0.5 = 0.3; inside 2
    ///   t=2: S={3,4}  peak 5 -> 0.5; rho 4/5 = 0.8; end tau_4 = (3,5); mean (4, 3); value 0.4
    ///   t=3: S={4,5}  peak 5 -> 0.5; rho 1; end tau_5 = (0,1); mean (1.5, 3); value 0.5
    ///   t=4: S={5,5'} peak 1 -> 0.1; rho 1; end tau_5 = (0,1); mean (0, 1); value 0.9; inside 1
    ///   t=5: S={5',5'} peak 1 -> 0.1; rho 1; end (0,1); mean (0,1); value 0.9; inside 0
    /// (s1, the episode's peak, is in no window: S_t starts after t.)
    #[test]
    fn hand_computed_small_episode() {
        let samples = [
            sample(&[[0.0, 6.0, 8.0], [0.0, 0.0, 0.0]]),
            sample(&[[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]]),
            sample(&[[3.0, 4.0, 0.0], [0.0, 0.0, 1.0]]),
            sample(&[[1.0, 2.0, 2.0], [0.0, 4.0, 3.0]]),
            sample(&[[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
        ];
        let p = Params { h_c: 2, alpha: 0.9, eps: 2.0 };
        let got = episode_targets(&samples, Label::Success, p).unwrap();
        assert!(close(got.quantile, 8.0), "{}", got.quantile);
        let f = &got.frames;
        assert_eq!(f.len(), 5);
        assert_frame(&f[0], 0.5, 0.6, 0.3, &[5.0, 1.0, 2.5, 1.5, 0.5, 0.6], 2);
        assert_frame(&f[1], 0.5, 0.8, 0.4, &[3.0, 5.0, 4.0, 3.0, 0.5, 0.8], 2);
        assert_frame(&f[2], 0.5, 1.0, 0.5, &[0.0, 1.0, 1.5, 3.0, 0.5, 1.0], 2);
        assert_frame(&f[3], 0.1, 1.0, 0.9, &[0.0, 1.0, 0.0, 1.0, 0.1, 1.0], 1);
        assert_frame(&f[4], 0.1, 1.0, 0.9, &[0.0, 1.0, 0.0, 1.0, 0.1, 1.0], 0);
        assert!(f.iter().all(|f| f.m == 1.0));

        // A failure keeps every consequence target but value 0 and mask 0.
        let failed = episode_targets(&samples, Label::Failure, p).unwrap();
        for (a, b) in failed.frames.iter().zip(f) {
            assert_eq!((a.y_risk, a.rho, &a.b_tac, a.m, a.y_value), (b.y_risk, b.rho, &b.b_tac, 0.0, 0.0));
        }
        // Unlabelled: never imitated, value unknown.
        let unknown = episode_targets(&samples, Label::Unlabelled, p).unwrap();
        assert!(unknown.frames.iter().all(|f| f.m == 0.0 && f.y_value.is_nan()));
    }

    /// K = 1, T = 3, H_c = 1, eps = 0: u = 0, 20, 0; sorted 0 0 20; h = 2 * 0.9 = 1.8;
    /// Q = 0 + 0.8 * 20 = 16. t=1: S={2}: 20/16 = 1.25, clipped to 1; value 0.
    /// t=2: S={3}: 0; rho 1; value 1. t=3: S={3'}: 0.
    #[test]
    fn risk_is_clipped_to_one() {
        let samples = [vec![0.0, 0.0, 0.0], vec![0.0, 0.0, 20.0], vec![0.0, 0.0, 0.0]];
        let got = episode_targets(&samples, Label::Success, Params { h_c: 1, alpha: 0.9, eps: 0.0 }).unwrap();
        assert!(close(got.quantile, 16.0));
        assert_frame(&got.frames[0], 1.0, 2.0 / 3.0, 0.0, &[20.0, 20.0, 1.0, 2.0 / 3.0], 1);
        assert_frame(&got.frames[1], 0.0, 1.0, 1.0, &[0.0, 0.0, 0.0, 1.0], 1);
        assert_frame(&got.frames[2], 0.0, 1.0, 1.0, &[0.0, 0.0, 0.0, 1.0], 0);
    }

    /// The paper's constants, T = 40, one taxel whose z is s at sample s (tau = u = s).
    /// Q_0.9 of 1..40: h = 39 * 0.9 = 35.1 -> v35 + 0.1 (v36 - v35) = 36 + 0.1 = 36.1.
    /// t=1: S = 2..34, peak 34 -> 34 / 36.100001 = 0.941828...; rho = 34/40 = 0.85;
    ///      end tau_34 = 34; mean (2+...+34)/33 = 18.
    /// t=3: peak 36 -> 36 / 36.100001 = 0.997229...; t=4: peak 37 > Q -> 1.
    /// t=8: S = 9..41, 41 held at 40: mean (9+...+40 + 40)/33 = (784 + 40)/33 = 24.969696...;
    ///      end tau_41 -> tau_40 = 40; rho 1; inside 32.
    #[test]
    fn paper_constants_on_a_ramp() {
        let samples: Vec<Vec<f32>> = (1..=40).map(|s| vec![0.0, 0.0, s as f32]).collect();
        let got = episode_targets(&samples, Label::Success, Params::PAPER).unwrap();
        assert!(close(got.quantile, 36.1), "{}", got.quantile);
        let f = &got.frames;
        let q = 36.1 + 1e-6;
        assert_frame(&f[0], 34.0 / q, 0.85, 0.85 * (1.0 - 34.0 / q), &[34.0, 18.0, 34.0 / q, 0.85], 33);
        assert!((f[0].y_risk - 0.941828).abs() < 1e-6);
        assert!((f[2].y_risk - 0.997229).abs() < 1e-6, "{}", f[2].y_risk);
        assert_eq!(f[3].y_risk, 1.0);
        assert_frame(&f[7], 1.0, 1.0, 0.0, &[40.0, 824.0 / 33.0, 1.0, 1.0], 32);
        assert_eq!(f[39].window_inside, 0);
        assert_eq!(f[0].b_tac.len(), 4);
    }

    /// No contact at all: Q = 0, and eps keeps the risk 0 (not 0/0 = NaN).
    #[test]
    fn no_contact_gives_zero_risk() {
        let samples = vec![vec![0.0f32; 204]; 50];
        let got = episode_targets(&samples, Label::Success, Params::PAPER).unwrap();
        assert!(got.frames.iter().all(|f| f.y_risk == 0.0 && f.b_tac.len() == 138));
        assert_eq!(got.frames[0].y_value, 34.0 / 50.0);
    }

    #[test]
    fn refuses_what_is_undefined() {
        let none: [Vec<f32>; 0] = [];
        assert_eq!(episode_targets(&none, Label::Success, Params::PAPER), Err(TargetError::Empty));
        let ragged = [vec![0.0; 6], vec![0.0; 3]];
        assert_eq!(episode_targets(&ragged, Label::Success, Params::PAPER), Err(TargetError::Length { index: 1, len: 3, expected: 6 }));
        let nan = [vec![0.0, f32::NAN, 0.0]];
        assert!(matches!(episode_targets(&nan, Label::Success, Params::PAPER), Err(TargetError::NotFinite { index: 0, channel: 1, .. })));
    }
}
