//! The teleop interpolation: a monotone cubic Hermite curve through the
//! filter's outputs (the knots), one segment per update period, one update
//! behind the newest output so that it never extrapolates.
//!
//! Segment `k` runs from knot `p[k]` to `p[k + 1]` over one period `T`:
//! `H(tau) = p0 + (p1 - p0) (3 tau^2 - 2 tau^3) + T m0 (tau^3 - 2 tau^2 + tau) + T m1 (tau^3 - tau^2)`,
//! with `m0`, `m1` (rad/s) the tangents at its two knots. The tangent at a
//! knot is Fritsch and Carlson's from the secant slopes on either side
//! ([`monotone_tangent`]): zero where the slopes differ in sign or one is
//! zero, else their mean, limited to three times the smaller one. So the
//! tangent at `p[k + 1]` needs `p[k + 2]`: segment `k` starts when `p[k + 2]`
//! is known, one update after min-jerk would have started it.
//!
//! What that buys, per actuator and segment (proved below, tested in
//! `tests`):
//! - **within its knots**: `m0 / d` and `m1 / d` (`d` the segment's slope)
//!   lie in `[0, 3]`, inside Fritsch and Carlson's monotonicity region, so
//!   `H` is monotone and stays between `p0` and `p1`: at most one step per
//!   segment, within the actuator limits (a box) when the knots are.
//!   [`HermiteSegment::at`] also clamps to that interval, so rounding cannot
//!   leave it either;
//! - **continuous velocity**: consecutive segments share the tangent at
//!   their common knot and the second starts exactly when the first ends;
//! - **bounded speed**: every secant slope and (being a mean of two, or
//!   less) every tangent is at most `step / T`. `H'` is linear in `(d, m0,
//!   m1)`, each in `[0, step / T]`, so its largest value is at a corner:
//!   `max(4/3, 3/2) step / T` ([`HERMITE_PEAK`], at `tau = 1/2` with both
//!   tangents zero), against min-jerk's 1.875;
//! - **no stop at a knot** unless the operator's direction changes there
//!   or the operator stops (a zero or sign-changing slope).

use crate::hand::{ACTUATOR_COUNT, ActuatorVector};

/// Largest speed of a segment, in units of `step / period`: the bound on
/// `|H'|` when every slope and tangent is at most `step / period`.
pub const HERMITE_PEAK: f64 = 1.5;

/// A segment counts as ended this close (s) to its end, so that a clock
/// summing periods and one multiplying them agree.
const END_SLACK_S: f64 = 1e-9;

/// Fritsch-Carlson tangent (rad/s) at a knot between the secant slopes
/// `before` and `after` (rad/s): zero at an extremum or next to a flat
/// segment, else the mean of the two, limited to `3 min(|before|, |after|)`.
/// Decided from the two neighbouring slopes only (the square part of their
/// monotonicity region), so a tangent never needs a later knot than the one
/// after it.
pub fn monotone_tangent(before: f64, after: f64) -> f64 {
    if before * after <= 0.0 || !before.is_finite() || !after.is_finite() {
        return 0.0;
    }
    let cap = 3.0 * before.abs().min(after.abs());
    (0.5 * (before + after)).clamp(-cap, cap)
}

/// One segment of the curve: from knot `from` to knot `to` over `period`
/// seconds from `start` (the caller's clock).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HermiteSegment {
    /// Its first knot.
    pub from: ActuatorVector,
    /// Its last knot.
    pub to: ActuatorVector,
    /// Tangent at `from` (rad/s).
    pub m_from: ActuatorVector,
    /// Tangent at `to` (rad/s).
    pub m_to: ActuatorVector,
    /// Start time (s).
    pub start: f64,
    /// Duration (s): the update period.
    pub period: f64,
}

impl HermiteSegment {
    /// A segment that stays at `at` with zero velocity.
    pub fn still(at: ActuatorVector, start: f64, period: f64) -> Self {
        let zero = [0.0; ACTUATOR_COUNT];
        Self { from: at, to: at, m_from: zero, m_to: zero, start, period }
    }

    /// End time (s).
    pub fn end(&self) -> f64 {
        self.start + self.period
    }

    /// The curve's value at `now`, before the clamp to the knots' interval
    /// (for tests of the monotonicity argument).
    pub fn unclamped(&self, now: f64) -> ActuatorVector {
        let t = ((now - self.start) / self.period).clamp(0.0, 1.0);
        let (t2, t3) = (t * t, t * t * t);
        let (h01, h10, h11) = (3.0 * t2 - 2.0 * t3, t3 - 2.0 * t2 + t, t3 - t2);
        std::array::from_fn(|a| {
            self.from[a] + (self.to[a] - self.from[a]) * h01 + self.period * (self.m_from[a] * h10 + self.m_to[a] * h11)
        })
    }

    /// The curve's value at `now` (clamped to the segment's time span), each
    /// actuator clamped to the interval between its two knots.
    pub fn at(&self, now: f64) -> ActuatorVector {
        let raw = self.unclamped(now);
        std::array::from_fn(|a| raw[a].clamp(self.from[a].min(self.to[a]), self.from[a].max(self.to[a])))
    }

    /// The curve's velocity (rad/s) at `now`.
    pub fn velocity(&self, now: f64) -> ActuatorVector {
        let t = ((now - self.start) / self.period).clamp(0.0, 1.0);
        let (d01, d10, d11) = (6.0 * t - 6.0 * t * t, 3.0 * t * t - 4.0 * t + 1.0, 3.0 * t * t - 2.0 * t);
        std::array::from_fn(|a| (self.to[a] - self.from[a]) / self.period * d01 + self.m_from[a] * d10 + self.m_to[a] * d11)
    }

    /// True when nothing moves: equal knots (the tangents are then zero).
    fn is_still(&self) -> bool {
        self.from == self.to
    }
}

/// The curve through the knots given so far: the segment in progress and
/// the newest knot, which the next segment will end at.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KnotCurve {
    segment: HermiteSegment,
    newest: ActuatorVector,
}

impl KnotCurve {
    /// At rest at `at`: nothing to do until a knot comes.
    pub fn at_rest(at: ActuatorVector, period: f64) -> Self {
        Self { segment: HermiteSegment::still(at, f64::NEG_INFINITY, period), newest: at }
    }

    /// The segment in progress (or the last one, once it has ended).
    pub fn segment(&self) -> &HermiteSegment {
        &self.segment
    }

    /// The newest knot (the end of the next segment).
    pub fn newest(&self) -> &ActuatorVector {
        &self.newest
    }

    /// True when the segment in progress has ended at `now`: the next one
    /// must start now (see [`Self::push`]), or the curve would stop at a
    /// knot it reached with velocity.
    pub fn ready(&self, now: f64) -> bool {
        now >= self.segment.end() - END_SLACK_S
    }

    /// True when the curve is at rest at `now` and will stay there until a
    /// new knot: the last segment has ended, stood still, and the newest
    /// knot is where it stands.
    pub fn idle(&self, now: f64) -> bool {
        self.ready(now) && self.segment.is_still() && self.newest == self.segment.to
    }

    /// Takes `knot` as the newest knot and starts the next segment, from the
    /// last segment's end to the previous newest knot, with the tangent there
    /// from its two neighbours. Chained: it starts when the last one ended;
    /// from rest, at `now`. Returns the new segment's start, or `None` (and
    /// changes nothing) when the segment in progress has not ended at `now`.
    pub fn push(&mut self, knot: ActuatorVector, now: f64) -> Option<f64> {
        if !self.ready(now) {
            return None;
        }
        let start = if self.idle(now) { now } else { self.segment.end() };
        let period = self.segment.period;
        let (from, to) = (self.segment.to, self.newest);
        let m_to = std::array::from_fn(|a| monotone_tangent((to[a] - from[a]) / period, (knot[a] - to[a]) / period));
        self.segment = HermiteSegment { from, to, m_from: self.segment.m_to, m_to, start, period };
        self.newest = knot;
        Some(start)
    }

    /// The curve at `now`: the segment in progress (its end once it has ended).
    pub fn sample(&self, now: f64) -> ActuatorVector {
        self.segment.at(now)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const T: f64 = 0.1;

    /// Tangents by hand: mean of the slopes; zero at an extremum or a flat
    /// side; limited to three times the smaller slope.
    #[test]
    fn monotone_tangents_by_hand() {
        let cases = [
            (1.0, 1.0, 1.0),
            (1.0, 3.0, 2.0),
            (-0.5, -0.7, -0.6),
            (0.1, 1.0, 0.3), // mean 0.55, limited to 3 * 0.1
            (-1.0, -0.2, -0.6),
            (-1.0, -0.1, -0.3),
            (1.0, -1.0, 0.0),
            (0.0, 1.0, 0.0),
            (1.0, 0.0, 0.0),
            (0.0, 0.0, 0.0),
        ];
        for (before, after, want) in cases {
            let got = monotone_tangent(before, after);
            assert!((got - want).abs() < 1e-12, "tangent({before}, {after}) = {got}, want {want}");
        }
    }

    /// A deterministic pseudo-random sequence in [0, 1) (no dependency).
    fn lcg(state: &mut u64) -> f64 {
        *state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (*state >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Knots the way the filter makes them: each within `step` of the last,
    /// with runs of repeats (a settling curve), sign changes, tiny steps next
    /// to full ones (the tangent limiter) and full steps (the speed bound).
    fn knots(n: usize, step: f64, seed: u64) -> Vec<ActuatorVector> {
        let mut state = seed;
        let mut p = [0.0; ACTUATOR_COUNT];
        let mut out = vec![p];
        for _ in 0..n {
            for (a, v) in p.iter_mut().enumerate() {
                let r = lcg(&mut state);
                *v += match (a + out.len()) % 5 {
                    0 => 0.0,
                    1 => step * (2.0 * r - 1.0),
                    2 => step * if r < 0.5 { 1.0 } else { 0.001 },
                    3 => step * if r < 0.3 { -1.0 } else { 1.0 },
                    _ => step * r * r,
                };
            }
            out.push(p);
        }
        out
    }

    /// The monotonicity argument, checked: on every segment of many knot
    /// sequences, each actuator stays between its two knots before the clamp
    /// (so the clamp only ever absorbs rounding), moves at most one step,
    /// never faster than 1.5 step / period, and its velocity is continuous
    /// across every knot. Also with the knots fed at rest times (`push` from
    /// idle starts at `now`).
    #[test]
    fn every_segment_stays_within_its_knots_below_the_speed_bound_with_continuous_velocity() {
        let step = 0.1;
        let mut checked = 0;
        for seed in 0..40u64 {
            let ks = knots(60, step, seed);
            let mut curve = KnotCurve::at_rest(ks[0], T);
            let mut prev: Option<HermiteSegment> = None;
            let mut now = 0.25;
            for knot in &ks[1..] {
                now = curve.segment().end().max(now);
                curve.push(*knot, now).expect("ended");
                let seg = *curve.segment();
                if let Some(p) = prev
                    && !p.is_still()
                {
                    // Chained: starts when the last ended, same tangent at the knot.
                    assert_eq!(seg.start, p.end(), "seed {seed}: a gap between segments");
                    assert_eq!((seg.from, seg.m_from), (p.to, p.m_to));
                    let (left, right) = (p.velocity(p.end()), seg.velocity(seg.start));
                    assert!((0..ACTUATOR_COUNT).all(|a| (left[a] - right[a]).abs() < 1e-9), "seed {seed}: {left:?} vs {right:?}");
                }
                for i in 0..=200 {
                    let t = seg.start + seg.period * f64::from(i) / 200.0;
                    let (raw, v) = (seg.unclamped(t), seg.velocity(t));
                    for a in 0..ACTUATOR_COUNT {
                        let (lo, hi) = (seg.from[a].min(seg.to[a]), seg.from[a].max(seg.to[a]));
                        assert!(raw[a] >= lo - 1e-12 && raw[a] <= hi + 1e-12, "seed {seed}, actuator {a}: {} outside [{lo}, {hi}]", raw[a]);
                        assert!(hi - lo <= step + 1e-12);
                        assert!(v[a].abs() <= HERMITE_PEAK * step / T + 1e-9, "seed {seed}, actuator {a}: {} rad/s", v[a]);
                        // Monotone: the velocity never has the wrong sign.
                        assert!(v[a] * (seg.to[a] - seg.from[a]) >= -1e-12, "seed {seed}, actuator {a}: backwards");
                    }
                    checked += 1;
                }
                prev = Some(seg);
            }
        }
        assert!(checked > 40 * 60 * 200);
    }

    /// The bound is reached: a full step from rest with full steps after it
    /// peaks at 4/3 step / period, a full step between two still knots at
    /// 3/2 (the smoothstep), steady full steps move at exactly step / period.
    #[test]
    fn the_speed_bound_is_tight() {
        let peak = |ks: &[f64]| {
            let mut curve = KnotCurve::at_rest([ks[0]; ACTUATOR_COUNT], T);
            let mut best = 0.0f64;
            for v in &ks[1..] {
                let now = curve.segment().end().max(0.0);
                curve.push([*v; ACTUATOR_COUNT], now).expect("ended");
                let seg = *curve.segment();
                for i in 0..=1000 {
                    best = best.max(seg.velocity(seg.start + T * f64::from(i) / 1000.0)[0].abs());
                }
            }
            best
        };
        assert!((peak(&[0.0, 0.1, 0.2, 0.3, 0.4]) - 4.0 / 3.0).abs() < 1e-4);
        assert!((peak(&[0.0, 0.1, 0.1, 0.1]) - 1.5).abs() < 1e-4);
        let mut steady = KnotCurve::at_rest([0.0; ACTUATOR_COUNT], T);
        for v in [0.1, 0.2, 0.3, 0.4] {
            steady.push([v; ACTUATOR_COUNT], steady.segment().end().max(0.0));
        }
        let seg = *steady.segment();
        assert_eq!((seg.from[0], seg.to[0]), (0.2, 0.3));
        assert!((0..=10).all(|i| (seg.velocity(seg.start + 0.01 * f64::from(i))[0] - 1.0).abs() < 1e-9));
    }

    /// One update behind: after knot k is pushed, the segment in progress
    /// ends at knot k - 1; the curve never goes past a knot it was given.
    #[test]
    fn the_curve_runs_one_knot_behind_and_waits_at_rest() {
        let mut curve = KnotCurve::at_rest([0.0; ACTUATOR_COUNT], T);
        assert!(curve.idle(0.0));
        // From rest, the first knot starts a still segment (the wait).
        assert_eq!(curve.push([0.1; ACTUATOR_COUNT], 5.0), Some(5.0));
        assert_eq!((curve.segment().from, curve.segment().to), ([0.0; ACTUATOR_COUNT], [0.0; ACTUATOR_COUNT]));
        assert!(!curve.idle(5.1) && curve.ready(5.1));
        // Not before it ends.
        assert_eq!(curve.push([0.2; ACTUATOR_COUNT], 5.05), None);
        assert_eq!(curve.push([0.2; ACTUATOR_COUNT], 5.1), Some(5.1));
        assert_eq!(curve.segment().to, [0.1; ACTUATOR_COUNT]);
        assert_eq!(curve.sample(5.2), [0.1; ACTUATOR_COUNT]);
        // Repeating the newest knot settles: two segments to rest at it.
        curve.push([0.2; ACTUATOR_COUNT], 5.2);
        assert_eq!(curve.segment().m_to, [0.0; ACTUATOR_COUNT]);
        assert!(!curve.idle(5.3));
        curve.push([0.2; ACTUATOR_COUNT], 5.3);
        assert!(curve.idle(5.4) && curve.sample(9.0) == [0.2; ACTUATOR_COUNT]);
    }
}
