//! The paper's teleoperation safety filter, at the update rate (up to
//! 10 Hz), then a smooth interpolation to the servo rate.
//!
//! Per update, in this order (paper, data collection):
//! 1. clip each target to its actuator's limits;
//! 2. low-pass: `y <- y + alpha (x - y)`, alpha 0.30;
//! 3. step-limit: move `y` at most 0.10 rad from the previous output;
//! 4. the self-collision check over the whole J1/J2 interval: an update
//!    whose target collides is refused (not a knot) and the hand settles at
//!    the previous output;
//! 5. interpolate through the outputs with a **monotone cubic Hermite**
//!    curve ([`super::hermite`]), one segment per update period, one update
//!    behind the newest output (it never extrapolates): velocity is
//!    continuous and is not forced to zero at an update, each actuator
//!    stays between the segment's two knots (so it moves at most one step per
//!    update and stays within its limits), and the speed is at most
//!    `1.5 * step / period` ([`TeleopFilterConfig::peak_velocity`]).
//!
//! Earlier versions used a minimum-jerk segment from rest to rest per
//! update, which stopped the hand at every update (about 9 Hz stutter,
//! issue 25).
//!
//! **The rate conflict, resolved.** The paper's step limit (0.10 rad per
//! 0.1 s) averages 1 rad/s, the guard's default rate limit; any smooth
//! interpolation peaks above its average (this one at 1.5 rad/s), so the
//! guard would clip it and put the velocity jumps back. Teleop therefore
//! runs the guard's per-command rate limit at the hand's own velocity
//! limits (2 rad/s for J0, J3, J4, THJ2; 4 for THJ1, THJ4, THJ5): the filter's
//! peak, 1.5 rad/s, is below every one of them, so the guard never has to
//! clip a teleop command ([`TeleopFilterConfig::peak_velocity`] is checked
//! against them when the filter is built), and still refuses anything faster.
//! The servo loop samples the interpolation on a clock that advances by the
//! guard's own time step per tick, so servo jitter cannot push a tick's
//! change above the guard's either ([`crate::control::teleop`]).

use thiserror::Error;

use super::hermite::{HERMITE_PEAK, HermiteSegment, KnotCurve};
use crate::hand::{ACTUATOR_COUNT, Actuator, ActuatorVector, CollisionModel, Limits, actuator_limits};

/// The filter's constants; defaults are the paper's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TeleopFilterConfig {
    /// Low-pass weight of the new target.
    pub alpha: f64,
    /// Largest change per update (rad).
    pub max_step_rad: f64,
    /// Update period (s): 0.1 = the paper's 10 Hz.
    pub update_period_s: f64,
    /// Self-collision margin (m).
    pub collision_margin_m: f64,
}

impl Default for TeleopFilterConfig {
    fn default() -> Self {
        Self { alpha: 0.30, max_step_rad: 0.10, update_period_s: 0.1, collision_margin_m: 0.001 }
    }
}

impl TeleopFilterConfig {
    /// The bound on the interpolation's velocity (rad/s): 1.5 step / period.
    pub fn peak_velocity(&self) -> f64 {
        HERMITE_PEAK * self.max_step_rad / self.update_period_s
    }
}

/// Why a filter configuration was refused.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum TeleopFilterError {
    /// A constant out of range.
    #[error("teleop filter: {0}")]
    Invalid(String),
    /// The interpolation would move an actuator faster than the hand can.
    #[error(
        "teleop filter: max step {step} rad per {period} s peaks at {peak:.3} rad/s, above {actuator}'s velocity limit {limit} rad/s; lower the step or lengthen the period"
    )]
    TooFast {
        /// Step.
        step: f64,
        /// Period.
        period: f64,
        /// Peak velocity.
        peak: f64,
        /// The slowest actuator.
        actuator: &'static str,
        /// Its limit.
        limit: f64,
    },
}

/// What one update did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum UpdateOutcome {
    /// A new knot: this output. The next segment (towards the previous
    /// output) started.
    Moving(ActuatorVector),
    /// The filtered target collides: not a knot; the curve settles (comes
    /// to rest at the previous output).
    RefusedCollision,
    /// The segment in progress has not ended: nothing was done (at most one
    /// update per segment, so at most one per update period).
    NotDue,
}

/// The filter state of one teleop session.
#[derive(Debug, Clone)]
pub struct TeleopFilter {
    config: TeleopFilterConfig,
    limits: [Limits; ACTUATOR_COUNT],
    model: CollisionModel,
    /// The low-pass state (before the step limit), hand order.
    smoothed: ActuatorVector,
    /// The last accepted output (the curve's newest knot).
    output: ActuatorVector,
    curve: KnotCurve,
}

impl TeleopFilter {
    /// A filter starting at `start` (the measured hand), checked against the
    /// hand's velocity limits.
    pub fn new(config: TeleopFilterConfig, start: ActuatorVector) -> Result<Self, TeleopFilterError> {
        let c = &config;
        if !(c.alpha > 0.0 && c.alpha <= 1.0) {
            return Err(TeleopFilterError::Invalid(format!("alpha must be in (0, 1], got {}", c.alpha)));
        }
        if !(c.max_step_rad > 0.0 && c.max_step_rad.is_finite() && c.update_period_s > 0.0 && c.update_period_s.is_finite()) {
            return Err(TeleopFilterError::Invalid("max step and update period must be positive".into()));
        }
        if !(c.collision_margin_m >= 0.0 && c.collision_margin_m.is_finite()) {
            return Err(TeleopFilterError::Invalid("collision margin must be >= 0".into()));
        }
        let peak = c.peak_velocity();
        if let Some(slowest) = Actuator::ALL.iter().find(|a| a.velocity_limit() < peak) {
            return Err(TeleopFilterError::TooFast {
                step: c.max_step_rad,
                period: c.update_period_s,
                peak,
                actuator: slowest.name(),
                limit: slowest.velocity_limit(),
            });
        }
        let limits = actuator_limits();
        let start = std::array::from_fn(|a| limits[a].clamp(start[a]));
        let curve = KnotCurve::at_rest(start, c.update_period_s);
        Ok(Self { config, limits, model: CollisionModel::new(), smoothed: start, output: start, curve })
    }

    /// The constants.
    pub fn config(&self) -> &TeleopFilterConfig {
        &self.config
    }

    /// Stages 1-3 for a raw target `x`: the next output (not yet checked).
    pub fn filtered(&self, x: &ActuatorVector) -> (ActuatorVector, ActuatorVector) {
        let mut smoothed = self.smoothed;
        let mut out = self.output;
        for a in 0..ACTUATOR_COUNT {
            let clipped = self.limits[a].clamp(x[a]);
            smoothed[a] += self.config.alpha * (clipped - smoothed[a]);
            let step = (smoothed[a] - self.output[a]).clamp(-self.config.max_step_rad, self.config.max_step_rad);
            out[a] = self.output[a] + step;
        }
        (smoothed, out)
    }

    /// One update at time `now` (s) with the retargeted target `x`: stages
    /// 1-4, then the output becomes the curve's newest knot and the next
    /// segment starts. Only once the segment in progress has ended
    /// ([`Self::ready`]); a refused target settles the curve instead.
    pub fn update(&mut self, x: &ActuatorVector, now: f64) -> UpdateOutcome {
        if !self.ready(now) {
            return UpdateOutcome::NotDue;
        }
        let (smoothed, out) = self.filtered(x);
        if !matches!(self.model.collides_actuators(&out, self.config.collision_margin_m), Ok(false)) {
            self.settle(now);
            return UpdateOutcome::RefusedCollision;
        }
        self.smoothed = smoothed;
        self.output = out;
        self.curve.push(out, now);
        UpdateOutcome::Moving(out)
    }

    /// No new target when one is due (no frame, the operator lost, a refused
    /// or degenerate one): the segment it starts ends at the newest knot with
    /// zero velocity, as if the operator had stopped there, so the curve
    /// comes to rest one segment later without a velocity jump. Returns the new
    /// segment's start, or `None` when nothing started (not [`Self::ready`],
    /// or already [`Self::idle`]).
    pub fn settle(&mut self, now: f64) -> Option<f64> {
        if self.curve.idle(now) {
            return None;
        }
        self.curve.push(self.output, now)
    }

    /// True when the segment in progress has ended at `now` (s): the next
    /// update is due, and the caller must [`Self::update`] or
    /// [`Self::settle`] on this tick so that the curve goes on without a
    /// velocity jump.
    pub fn ready(&self, now: f64) -> bool {
        self.curve.ready(now)
    }

    /// True when the curve is at rest at `now` and stays there until an
    /// update: zero velocity, nothing pending (the teleop clock may catch up
    /// with the wall clock).
    pub fn idle(&self, now: f64) -> bool {
        self.curve.idle(now)
    }

    /// The segment in progress (for the recording).
    pub fn segment(&self) -> &HermiteSegment {
        self.curve.segment()
    }

    /// The interpolated command at time `now` (s).
    pub fn sample(&self, now: f64) -> ActuatorVector {
        self.curve.sample(now)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const REST: ActuatorVector = [0.0; ACTUATOR_COUNT];

    fn filter() -> TeleopFilter {
        TeleopFilter::new(TeleopFilterConfig::default(), REST).expect("paper constants fit the hand")
    }

    /// A step input of 1 rad on FFJ3, by hand: the low-pass state goes
    /// 0.3, 0.51, 0.657, ...; the step limit lets the output rise 0.1 per
    /// update: 0.1, 0.2, 0.3, 0.4, 0.5, then it follows the smoothed state
    /// once that is within 0.1 (0.657 - 0.5 > 0.1, so 0.6; 0.7599 -> 0.7).
    #[test]
    fn each_stage_on_a_step_input() {
        let mut f = filter();
        let mut x = REST;
        x[Actuator::FFJ3.index()] = 1.0;
        let mut smoothed = 0.0f64;
        let mut want_out = 0.0f64;
        for k in 0..12 {
            let UpdateOutcome::Moving(out) = f.update(&x, 0.1 * f64::from(k)) else { panic!("update {k} refused") };
            smoothed += 0.3 * (1.0 - smoothed);
            want_out += (smoothed - want_out).clamp(-0.1, 0.1);
            assert!((out[Actuator::FFJ3.index()] - want_out).abs() < 1e-12, "update {k}: {} vs {want_out}", out[1]);
        }
        // Hand-computed values of the first updates.
        let mut g = filter();
        let outs: Vec<f64> = (0..7)
            .map(|k| match g.update(&x, 0.1 * f64::from(k)) {
                UpdateOutcome::Moving(o) => o[Actuator::FFJ3.index()],
                UpdateOutcome::RefusedCollision | UpdateOutcome::NotDue => f64::NAN,
            })
            .collect();
        let want = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7];
        assert!(outs.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-12), "{outs:?}");
    }

    /// Issue 25: a step input is still step-limited where it is executed.
    /// On the servo clock (1 ms samples), each segment (one update period)
    /// moves FFJ3 from one knot to the next and stays between them: at most
    /// 0.10 rad per update, the knots being the hand-computed 0.1, 0.2, ...,
    /// one update behind (the segment update k starts runs from output
    /// k - 2 to output k - 1).
    #[test]
    fn a_step_input_is_step_limited_on_the_executed_curve() {
        let mut f = filter();
        let mut x = REST;
        let a = Actuator::FFJ3.index();
        x[a] = 1.0;
        let want = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7];
        let mut prev = 0.0f64;
        for k in 0..=want.len() {
            let now = 0.1 * k as f64;
            assert!(f.ready(now), "update {k} due");
            assert!(matches!(f.update(&x, now), UpdateOutcome::Moving(_)));
            // Segment k runs from output k - 2 to output k - 1 (0 before).
            let (from, to) = (if k >= 2 { want[k - 2] } else { 0.0 }, if k >= 1 { want[k - 1] } else { 0.0 });
            let seg = *f.segment();
            assert!((seg.from[a] - from).abs() < 1e-12 && (seg.to[a] - to).abs() < 1e-12, "segment {k}: {seg:?}");
            assert!((f.sample(now)[a] - prev).abs() < 1e-12, "segment {k} starts where the last ended");
            for i in 1..=100 {
                let q = f.sample(now + 0.001 * f64::from(i))[a];
                assert!(q >= from - 1e-12 && q <= to + 1e-12, "segment {k} at {i} ms: {q} outside [{from}, {to}]");
                assert!(q - prev >= -1e-12, "backwards at segment {k}");
                prev = q;
            }
            assert!((prev - to).abs() < 1e-12 && to - from <= 0.1 + 1e-12);
            // Not due again until the segment ends.
            assert_eq!(f.update(&x, now + 0.05), UpdateOutcome::NotDue);
        }
    }

    #[test]
    fn targets_are_clipped_to_the_limits_first() {
        let mut f = TeleopFilter::new(TeleopFilterConfig { alpha: 1.0, max_step_rad: 0.1, ..Default::default() }, REST).expect("valid");
        let mut x = REST;
        x[Actuator::FFJ3.index()] = 5.0; // limit pi/2
        for k in 0..20 {
            f.update(&x, f64::from(k) * 0.1);
        }
        let out = f.sample(10.0);
        assert!((out[Actuator::FFJ3.index()] - std::f64::consts::FRAC_PI_2).abs() < 1e-6, "{out:?}");
    }

    /// The curve ends where it should, velocity continuous (also at the
    /// updates, where it is not zero), peak below 1.5 step / period and
    /// every velocity limit. (The min-jerk curve this replaced peaked at
    /// exactly 1.875 step / period with zero velocity at each update; the
    /// Hermite curve here peaks at 4/3 on this input, in its first moving
    /// segment: from rest, into steady 0.10 rad steps.)
    #[test]
    fn interpolation_is_smooth_and_within_the_hand_limits() {
        let mut f = filter();
        let mut x = REST;
        x[Actuator::MFJ0.index()] = 2.0;
        let dt = 0.001;
        let mut prev = f.sample(0.0);
        let mut prev_v = 0.0f64;
        let mut peak = 0.0f64;
        let mut at_updates = Vec::new();
        for k in 0..30 {
            f.update(&x, 0.1 * f64::from(k));
            for i in 1..=100 {
                let t = 0.1 * f64::from(k) + dt * f64::from(i);
                let now = f.sample(t);
                let v = (now[Actuator::MFJ0.index()] - prev[Actuator::MFJ0.index()]) / dt;
                // Continuous velocity: per 1 ms it changes by at most the
                // curve's largest acceleration (6 step / period^2 = 60
                // rad/s^2) times 1 ms; linear interpolation would jump 1 rad/s.
                assert!((v - prev_v).abs() < 0.065, "velocity jump at {t}: {prev_v} -> {v}");
                peak = peak.max(v.abs());
                if i == 100 {
                    at_updates.push(v);
                }
                prev = now;
                prev_v = v;
            }
        }
        assert!((peak - 4.0 / 3.0).abs() < 0.01, "{peak}");
        assert!(
            peak <= TeleopFilterConfig::default().peak_velocity() && (TeleopFilterConfig::default().peak_velocity() - 1.5).abs() < 1e-12
        );
        assert!(Actuator::ALL.iter().all(|a| a.velocity_limit() > peak));
        // No stop at the updates while the output steps 0.10 rad each time.
        assert!(at_updates[3..15].iter().all(|v| *v > 0.9), "{at_updates:?}");
    }

    #[test]
    fn colliding_targets_are_refused_and_the_hand_stays() {
        let mut f =
            TeleopFilter::new(TeleopFilterConfig { alpha: 1.0, max_step_rad: 0.5, update_period_s: 0.5, ..Default::default() }, REST)
                .expect("valid");
        let mut x = REST;
        x[Actuator::FFJ4.index()] = 0.349; // FFJ4 +20 deg hits the middle finger
        let first = f.update(&x, 0.0);
        assert_eq!(first, UpdateOutcome::RefusedCollision);
        assert_eq!(f.sample(1.0), REST);
    }

    /// A target refused mid-motion is not a knot: the curve settles at the
    /// last accepted output (zero velocity there), without a velocity jump,
    /// never past it, every sample clear of self-collision over the split
    /// interval.
    #[test]
    fn a_target_refused_mid_motion_settles_at_the_last_output() {
        let model = CollisionModel::new();
        let a = Actuator::FFJ4.index();
        // From spread away from the middle finger towards it.
        let mut start = REST;
        start[a] = -0.3;
        let mut f = TeleopFilter::new(TeleopFilterConfig { alpha: 1.0, ..Default::default() }, start).expect("valid");
        let mut x = REST;
        x[a] = 0.349; // far enough to hit the middle finger
        let mut last_out = start;
        let mut refused_at = None;
        for k in 0..10 {
            match f.update(&x, 0.1 * f64::from(k)) {
                UpdateOutcome::Moving(out) => last_out = out,
                UpdateOutcome::RefusedCollision => {
                    refused_at = Some(k);
                    break;
                }
                UpdateOutcome::NotDue => panic!("update {k} not due"),
            }
        }
        let k = refused_at.expect("the target collides before it is reached");
        assert!(k >= 2 && last_out[a] > -0.15, "moving before the refusal: {k}, {last_out:?}");
        let (t0, dt) = (0.1 * f64::from(k), 0.001);
        let mut prev = f.sample(t0);
        let mut prev_v = f.segment().velocity(t0)[a];
        for i in 1..=300 {
            let t = t0 + dt * f64::from(i);
            if f.ready(t) {
                f.settle(t);
            }
            let q = f.sample(t);
            let v = (q[a] - prev[a]) / dt;
            assert!((v - prev_v).abs() < 0.065, "velocity jump at {t}: {prev_v} -> {v}");
            assert!(q[a] <= last_out[a] + 1e-12, "past the last output at {t}: {}", q[a]);
            assert_eq!(model.collides_actuators(&q, 0.001).ok(), Some(false), "{q:?} collides");
            prev = q;
            prev_v = v;
        }
        assert_eq!(prev, last_out);
        assert!(f.idle(t0 + 0.3));
    }

    #[test]
    fn constants_that_outrun_the_hand_are_refused() {
        let e = TeleopFilter::new(TeleopFilterConfig { max_step_rad: 0.2, ..Default::default() }, REST).unwrap_err();
        // 1.5 * 0.2 / 0.1 (the min-jerk curve this replaced: 1.875 * 2 = 3.750).
        assert!(e.to_string().contains("3.000 rad/s"), "{e}");
        assert!(TeleopFilter::new(TeleopFilterConfig { alpha: 0.0, ..Default::default() }, REST).is_err());
    }
}
