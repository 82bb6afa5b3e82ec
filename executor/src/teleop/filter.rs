//! The paper's teleoperation safety filter, at the update rate (up to
//! 10 Hz), then a smooth interpolation to the servo rate.
//!
//! Per update, in this order (paper, data collection):
//! 1. clip each target to its actuator's limits;
//! 2. low-pass: `y <- y + alpha (x - y)`, alpha 0.30;
//! 3. step-limit: move `y` at most 0.10 rad from the previous output;
//! 4. interpolate from the previous output to the new one over one update
//!    period with a **minimum-jerk (quintic) segment**,
//!    `s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5`: position, velocity and
//!    acceleration are continuous (velocity and acceleration are zero at
//!    every update), and the peak velocity is exactly `1.875 * step / period`;
//! 5. the self-collision check over the whole J1/J2 interval: an update
//!    whose target collides is refused and the hand stays at the previous one.
//!
//! **The rate conflict, resolved.** The paper's step limit (0.10 rad per
//! 0.1 s) averages 1 rad/s, the guard's default rate limit; any smooth
//! interpolation peaks above its average (min-jerk at 1.875 rad/s), so the
//! guard would clip it and put the velocity jumps back. Teleop therefore
//! runs the guard's per-command rate limit at the hand's own velocity
//! limits (2 rad/s for J0, J3, J4, THJ2; 4 for THJ1, THJ4, THJ5): the filter's
//! peak, 1.875 rad/s, is below every one of them, so the guard never has to
//! clip a teleop command ([`TeleopFilterConfig::peak_velocity`] is checked
//! against them when the filter is built), and still refuses anything faster.
//! The servo loop samples the interpolation on a clock that advances by the
//! guard's own time step per tick, so servo jitter cannot push a tick's
//! change above the guard's either ([`crate::control::teleop`]).

use thiserror::Error;

use crate::hand::{ACTUATOR_COUNT, Actuator, ActuatorVector, CollisionModel, Limits, actuator_limits};

/// Peak of the min-jerk velocity profile, in units of `step / period`.
pub const MIN_JERK_PEAK: f64 = 1.875;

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
    /// The interpolation's peak velocity (rad/s).
    pub fn peak_velocity(&self) -> f64 {
        MIN_JERK_PEAK * self.max_step_rad / self.update_period_s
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

/// One interpolation segment.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Segment {
    from: ActuatorVector,
    to: ActuatorVector,
    /// Start time (s, on the caller's clock).
    start: f64,
}

/// What one update did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum UpdateOutcome {
    /// A new segment towards this target.
    Moving(ActuatorVector),
    /// The filtered target collides: the hand stays at the previous one.
    RefusedCollision,
}

/// The filter state of one teleop session.
#[derive(Debug, Clone)]
pub struct TeleopFilter {
    config: TeleopFilterConfig,
    limits: [Limits; ACTUATOR_COUNT],
    model: CollisionModel,
    /// The low-pass state (before the step limit), hand order.
    smoothed: ActuatorVector,
    /// The last accepted output (the current segment's end).
    output: ActuatorVector,
    segment: Option<Segment>,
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
        Ok(Self { config, limits, model: CollisionModel::new(), smoothed: start, output: start, segment: None })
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
    /// 1-3, the collision check, and a new segment from where the hand is
    /// commanded now.
    pub fn update(&mut self, x: &ActuatorVector, now: f64) -> UpdateOutcome {
        let (smoothed, out) = self.filtered(x);
        if !matches!(self.model.collides_actuators(&out, self.config.collision_margin_m), Ok(false)) {
            return UpdateOutcome::RefusedCollision;
        }
        let from = self.sample(now);
        self.smoothed = smoothed;
        self.output = out;
        self.segment = Some(Segment { from, to: out, start: now });
        UpdateOutcome::Moving(out)
    }

    /// True when the segment in progress has reached its end at `now` (s),
    /// or there is none: the interpolation is at rest (zero velocity), so the
    /// next update may start without a velocity jump.
    pub fn at_rest(&self, now: f64) -> bool {
        self.segment.is_none_or(|seg| now >= seg.start + self.config.update_period_s)
    }

    /// The interpolated command at time `now` (s).
    pub fn sample(&self, now: f64) -> ActuatorVector {
        let Some(seg) = self.segment else { return self.output };
        let tau = ((now - seg.start) / self.config.update_period_s).clamp(0.0, 1.0);
        let s = min_jerk(tau);
        std::array::from_fn(|a| seg.from[a] + s * (seg.to[a] - seg.from[a]))
    }
}

/// The min-jerk profile `10 t^3 - 15 t^4 + 6 t^5` on `[0, 1]`.
pub fn min_jerk(tau: f64) -> f64 {
    let t = tau.clamp(0.0, 1.0);
    t * t * t * (10.0 + t * (-15.0 + 6.0 * t))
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
                UpdateOutcome::RefusedCollision => f64::NAN,
            })
            .collect();
        let want = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7];
        assert!(outs.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-12), "{outs:?}");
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

    /// Min-jerk: ends where it should, velocity continuous and zero at the
    /// updates, peak exactly 1.875 step / period, below every velocity limit.
    #[test]
    fn interpolation_is_smooth_and_within_the_hand_limits() {
        assert_eq!((min_jerk(0.0), min_jerk(1.0), min_jerk(0.5)), (0.0, 1.0, 0.5));
        let mut f = filter();
        let mut x = REST;
        x[Actuator::MFJ0.index()] = 2.0;
        let dt = 0.001;
        let mut prev = f.sample(0.0);
        let mut prev_v = 0.0f64;
        let mut peak = 0.0f64;
        for k in 0..30 {
            f.update(&x, 0.1 * f64::from(k));
            for i in 1..=100 {
                let t = 0.1 * f64::from(k) + dt * f64::from(i);
                let now = f.sample(t);
                let v = (now[Actuator::MFJ0.index()] - prev[Actuator::MFJ0.index()]) / dt;
                // Continuous velocity: per 1 ms it changes by at most the
                // profile's peak acceleration (5.77 step / period^2 = 57.7
                // rad/s^2) times 1 ms; linear interpolation would jump 1 rad/s.
                assert!((v - prev_v).abs() < 0.065, "velocity jump at {t}: {prev_v} -> {v}");
                peak = peak.max(v.abs());
                prev = now;
                prev_v = v;
            }
        }
        assert!((peak - 1.875).abs() < 0.01, "{peak}");
        assert!(Actuator::ALL.iter().all(|a| a.velocity_limit() > peak));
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

    #[test]
    fn constants_that_outrun_the_hand_are_refused() {
        let e = TeleopFilter::new(TeleopFilterConfig { max_step_rad: 0.2, ..Default::default() }, REST).unwrap_err();
        assert!(e.to_string().contains("3.750 rad/s"), "{e}");
        assert!(TeleopFilter::new(TeleopFilterConfig { alpha: 0.0, ..Default::default() }, REST).is_err());
    }
}
