//! Guard configuration and its validation.

use thiserror::Error;

use crate::{ACTUATOR_COUNT, Actuator, Limits, actuator_limits};

/// Default chunk horizon H_a (paper: 16 steps).
pub const DEFAULT_HORIZON: usize = 16;
/// Default step period: a 16-step chunk spans 33 frames at 30 Hz = 1.1 s.
pub const DEFAULT_STEP_PERIOD_S: f64 = 1.1 / 16.0;
/// Default rate limit: the paper's teleoperation filter allows 0.10 rad per
/// update at up to 10 Hz, i.e. 1.0 rad/s (also Shadow's MoveIt template).
pub const DEFAULT_MAX_RATE_RAD_S: f64 = 1.0;
/// The paper's teleoperation low-pass coefficient, for when it is enabled.
pub const PAPER_LOW_PASS_ALPHA: f64 = 0.30;
/// Default collision margin (m). Must stay below the 2.8 mm between
/// neighbouring fingertips at q = 0, or the open hand would count as colliding.
pub const DEFAULT_COLLISION_MARGIN_M: f64 = 0.001;

/// Slowest servo rate the executor runs at (Hz). Below it a position-
/// controlled hand would get few, large commands, each run at its
/// controller's full speed.
pub const SERVO_HZ_MIN: f64 = 10.0;
/// Fastest servo rate (Hz): above Shadow's 1 kHz motor loop nothing is gained.
pub const SERVO_HZ_MAX: f64 = 1000.0;
/// Largest change of any actuator between two consecutive servo commands
/// (rad), whatever the rate limit and the servo period allow. A position-
/// controlled hand runs each command's step at its controller's full speed,
/// so the step itself must stay small: 0.05 rad is above the 0.04 rad the
/// fastest URDF velocity (4 rad/s) allows at the default 100 Hz, so it binds
/// only at low servo rates (below 40 Hz for the finger actuators at 2 rad/s).
pub const MAX_COMMAND_STEP_RAD: f64 = 0.05;

/// The hand's fastest URDF velocity (rad/s), over every actuator (4 rad/s
/// for the thumb's THJ1, THJ4, THJ5): no rate limit may exceed it.
pub fn fastest_velocity() -> f64 {
    Actuator::ALL.iter().map(|a| a.velocity_limit()).fold(0.0, f64::max)
}

/// Smallest signed distance (m) between any two checked bodies of the open
/// hand (every actuator at 0): the neighbouring fingertips, about 2.8 mm. A
/// collision margin at or above it makes the rest pose itself collide, so
/// the guard would cut every chunk at step 0 and the hand would never move.
pub fn rest_clearance_m() -> f64 {
    // A constant of the geometry table: computed once per process.
    static CLEARANCE: std::sync::OnceLock<f64> = std::sync::OnceLock::new();
    *CLEARANCE.get_or_init(|| {
        // The open hand has no J1/J2 split freedom (J0 = 0): one check suffices.
        match crate::CollisionModel::new().check(&[0.0; crate::JOINT_COUNT], 0.0) {
            Ok(report) => report.min_distance,
            // Unreachable (finite joints, margin 0); 0 refuses every margin > 0.
            Err(_) => 0.0,
        }
    })
}

/// What the guard enforces. Actuator arrays are in hand order
/// ([`Actuator::ALL`]); the chunk's own order comes from the `ActuatorMap`.
#[derive(Debug, Clone, PartialEq)]
pub struct GuardConfig {
    /// Steps per chunk the server declared. The guard accepts chunks of 1 to
    /// `horizon` steps, so an executor can pass only the steps left after
    /// skipping those executed during inference.
    pub horizon: usize,
    /// Values per step the server declared; must be 13 for this hand.
    pub action_dim: usize,
    /// Time between chunk steps (s); turns the rate into a per-step bound.
    pub step_period_s: f64,
    /// Largest actuator speed allowed (rad/s). Each actuator's bound is the
    /// smaller of this and its own URDF velocity limit.
    pub max_rate_rad_s: f64,
    /// Exponential low-pass coefficient in (0, 1], or `None` (the default).
    ///
    /// Off by default: the paper's 0.30 smooths noisy 10 Hz teleoperation
    /// input, but policy chunks are already smooth, and at one update per
    /// 68.75 ms step it lags a step change by about (1 - a)/a = 2.3 steps
    /// (160 ms), which bends the trajectory the policy planned. Enable it with
    /// [`PAPER_LOW_PASS_ALPHA`] to reproduce the data-collection filter.
    pub low_pass_alpha: Option<f64>,
    /// A pair closer than this (m) counts as colliding.
    pub collision_margin_m: f64,
    /// Position limits; may narrow the hand's limits, never widen them.
    pub limits: [Limits; ACTUATOR_COUNT],
}

impl Default for GuardConfig {
    fn default() -> Self {
        Self {
            horizon: DEFAULT_HORIZON,
            action_dim: ACTUATOR_COUNT,
            step_period_s: DEFAULT_STEP_PERIOD_S,
            max_rate_rad_s: DEFAULT_MAX_RATE_RAD_S,
            low_pass_alpha: None,
            collision_margin_m: DEFAULT_COLLISION_MARGIN_M,
            limits: actuator_limits(),
        }
    }
}

/// Why a configuration was refused.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum GuardConfigError {
    /// Horizon of zero.
    #[error("horizon must be at least 1")]
    ZeroHorizon,
    /// Action dimension other than 13.
    #[error("action_dim is {0}, but this hand has {ACTUATOR_COUNT} actuators")]
    ActionDim(usize),
    /// Step period not finite and positive.
    #[error("step_period_s must be finite and > 0, got {0}")]
    StepPeriod(f64),
    /// Rate not finite and positive.
    #[error("max_rate_rad_s must be finite and > 0, got {0}")]
    MaxRate(f64),
    /// Low-pass coefficient outside (0, 1].
    #[error("low_pass_alpha must be in (0, 1], got {0}")]
    LowPassAlpha(f64),
    /// Margin not finite and non-negative.
    #[error("collision_margin_m must be finite and >= 0, got {0}")]
    Margin(f64),
    /// Limits wider than the hand's, inverted, or not finite.
    #[error("limits for {} are [{}, {}], outside the hand's [{}, {}]", actuator.name(), limits.lower, limits.upper, hand.lower, hand.upper)]
    Limits {
        /// The actuator.
        actuator: Actuator,
        /// The configured limits.
        limits: Limits,
        /// The hand's limits.
        hand: Limits,
    },
}

impl GuardConfig {
    /// Checks every field; see [`GuardConfigError`].
    pub fn validate(&self) -> Result<(), GuardConfigError> {
        if self.horizon == 0 {
            return Err(GuardConfigError::ZeroHorizon);
        }
        if self.action_dim != ACTUATOR_COUNT {
            return Err(GuardConfigError::ActionDim(self.action_dim));
        }
        if !(self.step_period_s.is_finite() && self.step_period_s > 0.0) {
            return Err(GuardConfigError::StepPeriod(self.step_period_s));
        }
        if !(self.max_rate_rad_s.is_finite() && self.max_rate_rad_s > 0.0) {
            return Err(GuardConfigError::MaxRate(self.max_rate_rad_s));
        }
        if let Some(alpha) = self.low_pass_alpha
            && !(alpha > 0.0 && alpha <= 1.0)
        {
            return Err(GuardConfigError::LowPassAlpha(alpha));
        }
        if !(self.collision_margin_m.is_finite() && self.collision_margin_m >= 0.0) {
            return Err(GuardConfigError::Margin(self.collision_margin_m));
        }
        for actuator in Actuator::ALL {
            let limits = self.limits[actuator.index()];
            let hand = actuator.limits();
            if !hand.covers(&limits) {
                return Err(GuardConfigError::Limits { actuator, limits, hand });
            }
        }
        Ok(())
    }

    /// Largest change per step for each actuator (rad), hand order:
    /// `min(max_rate, URDF velocity limit) * step_period`.
    pub fn max_step(&self) -> [f64; ACTUATOR_COUNT] {
        Actuator::ALL.map(|a| self.max_rate_rad_s.min(a.velocity_limit()) * self.step_period_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_valid_and_matches_paper() {
        let c = GuardConfig::default();
        assert_eq!(c.validate(), Ok(()));
        // 1.0 rad/s over 68.75 ms.
        assert!(c.max_step().iter().all(|&s| (s - 0.06875).abs() < 1e-12));
        assert!(c.collision_margin_m < 0.0028);
    }

    #[test]
    fn refuses_bad_fields() {
        let bad = |f: fn(&mut GuardConfig)| {
            let mut c = GuardConfig::default();
            f(&mut c);
            c.validate()
        };
        assert_eq!(bad(|c| c.horizon = 0), Err(GuardConfigError::ZeroHorizon));
        assert_eq!(bad(|c| c.action_dim = 12), Err(GuardConfigError::ActionDim(12)));
        assert!(matches!(bad(|c| c.step_period_s = 0.0), Err(GuardConfigError::StepPeriod(_))));
        assert!(matches!(bad(|c| c.max_rate_rad_s = f64::NAN), Err(GuardConfigError::MaxRate(_))));
        assert!(matches!(bad(|c| c.low_pass_alpha = Some(0.0)), Err(GuardConfigError::LowPassAlpha(_))));
        assert!(matches!(bad(|c| c.low_pass_alpha = Some(1.5)), Err(GuardConfigError::LowPassAlpha(_))));
        assert!(matches!(bad(|c| c.collision_margin_m = -1e-3), Err(GuardConfigError::Margin(_))));
        let err = bad(|c| c.limits[Actuator::THJ4.index()] = Limits::new(0.0, 1.3));
        assert!(matches!(err, Err(GuardConfigError::Limits { actuator: Actuator::THJ4, .. })));
        // Narrowing is fine.
        assert_eq!(bad(|c| c.limits[Actuator::THJ4.index()] = Limits::new(0.1, 1.0)), Ok(()));
    }

    /// The hand doc: "neighbouring fingertips 2.8 mm" apart at q = 0, and
    /// the thumb joints' URDF velocity 4 rad/s is the fastest.
    #[test]
    fn rest_clearance_and_fastest_velocity_are_the_doc_figures() {
        let c = rest_clearance_m();
        assert!((c - 0.0028).abs() < 0.00005, "rest clearance {c} m");
        assert!(DEFAULT_COLLISION_MARGIN_M < c);
        assert_eq!(fastest_velocity(), 4.0);
        // The absolute step binds only below 40 Hz for a 2 rad/s finger, 80 Hz for the thumb.
        const { assert!(4.0 / 100.0 < MAX_COMMAND_STEP_RAD && 2.0 / 40.0 <= MAX_COMMAND_STEP_RAD + 1e-15) };
    }

    #[test]
    fn fast_rate_is_capped_by_urdf_velocity() {
        let c = GuardConfig { max_rate_rad_s: 3.0, step_period_s: 0.1, ..GuardConfig::default() };
        let s = c.max_step();
        assert!((s[Actuator::FFJ3.index()] - 0.2).abs() < 1e-12); // 2 rad/s
        assert!((s[Actuator::THJ5.index()] - 0.3).abs() < 1e-12); // 4 rad/s > 3
        assert!((s[Actuator::THJ2.index()] - 0.2).abs() < 1e-12);
    }
}
