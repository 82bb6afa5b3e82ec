//! The one validation of a run's settings ([`RunConfig::validate`]).
//!
//! `run`, `teleop` and `config-check` all go through it, so a value that
//! `config-check` accepts is one `run` starts with, and the reverse. Each
//! refusal names the flag (the CLI adds the config key), the value, the
//! allowed range and why the range is what it is, in one line. Settings that
//! are accepted but do not take effect as typed (a rate above an actuator's
//! URDF velocity, a per-command step that binds at a low servo rate) are
//! listed by [`RunConfig::setting_notes`] and printed in the summary: never
//! silently changed.

use std::time::Duration;

use super::chunk_transition::{DEFAULT_BLEND_WEIGHT, DEFAULT_RAMP_STEPS, MAX_RAMP_STEPS};
use super::{RunConfig, TransitionRule};
use crate::guard::{MAX_COMMAND_STEP_RAD, SERVO_HZ_MAX, SERVO_HZ_MIN, fastest_velocity, rest_clearance_m};
use crate::hand::Actuator;

/// The recording rates (frames per second) the recorder accepts: those the episode
/// check accepts (`tacsushi_recording::check`), so that every recording it makes can
/// be inspected and converted.
pub use tacsushi_recording::check::{MAX_RECORD_HZ as RECORD_HZ_MAX, MIN_RECORD_HZ as RECORD_HZ_MIN};

/// A setting outside the range the hand can run with.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{flag} {value}: {problem}")]
pub struct SettingError {
    /// The command-line flag that sets it (`--servo-hz`).
    pub flag: &'static str,
    /// The value as given.
    pub value: String,
    /// The allowed range and the reason for it.
    pub problem: String,
}

fn refuse(flag: &'static str, value: impl ToString, problem: impl Into<String>) -> SettingError {
    SettingError { flag, value: value.to_string(), problem: problem.into() }
}

fn positive(flag: &'static str, d: Duration, why: &str) -> Result<(), SettingError> {
    if d.is_zero() { Err(refuse(flag, humantime::format_duration(d), format!("must be above zero ({why})"))) } else { Ok(()) }
}

impl RunConfig {
    /// Checks every setting against the range the hand can run with. The
    /// collision margin is checked against the open hand's clearance
    /// ([`rest_clearance_m`]): at or above it the guard would cut every chunk
    /// at step 0 and the hand would never move.
    pub fn validate(&self) -> Result<(), SettingError> {
        let hz = self.servo_hz;
        if !(hz.is_finite() && (SERVO_HZ_MIN..=SERVO_HZ_MAX).contains(&hz)) {
            return Err(refuse(
                "--servo-hz",
                hz,
                format!(
                    "must be in [{SERVO_HZ_MIN}, {SERVO_HZ_MAX}] Hz (slower, a position-controlled hand gets few large \
                     steps; faster gains nothing over the hand's 1 kHz motor loop)"
                ),
            ));
        }
        let fastest = fastest_velocity();
        let rate = self.max_rate_rad_s;
        if !(rate.is_finite() && rate > 0.0 && rate <= fastest) {
            return Err(refuse(
                "--max-rate",
                rate,
                format!("must be in (0, {fastest}] rad/s (the hand's fastest URDF velocity is {fastest} rad/s)"),
            ));
        }
        if let Some(alpha) = self.low_pass_alpha
            && !(alpha > 0.0 && alpha <= 1.0)
        {
            return Err(refuse("--low-pass", alpha, "must be in (0, 1] (1 passes targets through; the paper's filter used 0.30)"));
        }
        let margin = self.collision_margin_m;
        let clearance = rest_clearance_m();
        if !(margin.is_finite() && margin >= 0.0 && margin < clearance) {
            return Err(refuse(
                "--margin",
                margin,
                format!(
                    "must be in [0, {clearance:.4}) m: the open hand's neighbouring fingertips are {:.2} mm apart, so a \
                     margin at or above that makes the rest pose collide and the guard cuts every chunk (check-pose shows \
                     the clearance of any pose)",
                    clearance * 1e3
                ),
            ));
        }
        if self.exec_steps == Some(0) {
            return Err(refuse("--exec-steps", 0, "must be at least 1 (the steps of each chunk the hand executes)"));
        }
        positive("--duration", self.duration, "how long the control loop runs")?;
        positive("--sync-deadline", self.sync_deadline, "a chunk later than this is a deadline miss")?;
        positive("--request-timeout", self.request_timeout, "an unanswered request is asked again after it")?;
        positive("--link-timeout", self.link_timeout, "the longest wait for one network step")?;
        let rec = self.record_hz;
        if !(rec.is_finite() && (RECORD_HZ_MIN..=RECORD_HZ_MAX).contains(&rec)) {
            return Err(refuse("--record-hz", rec, format!("must be in [{RECORD_HZ_MIN}, {RECORD_HZ_MAX}] frames per second")));
        }
        let w = self.blend_weight;
        if !(w.is_finite() && (0.0..=1.0).contains(&w)) {
            return Err(refuse(
                "--blend-weight",
                w,
                "must be in [0, 1]: the old chunk's weight where it overlaps the new one (0.3 = LeRobot's 0.3 old / 0.7 new; \
                 0 keeps the new chunk, 1 the old tail)",
            ));
        }
        let n = self.ramp_steps;
        if !(1..=MAX_RAMP_STEPS).contains(&n) {
            return Err(refuse(
                "--ramp-steps",
                n,
                format!(
                    "must be in [1, {MAX_RAMP_STEPS}]: the chunk steps over which a new chunk is ramped into (a ramp \
                     longer than the steps a chunk commits, 12 by default, never reaches the model's own targets)"
                ),
            ));
        }
        let share = self.max_cut_share;
        if !(share.is_finite() && (0.0..=1.0).contains(&share)) {
            return Err(refuse("--max-cut-share", share, "must be in [0, 1] (the share of chunks the guard may cut before the run fails)"));
        }
        Ok(())
    }

    /// Settings accepted as given that do not take effect exactly as typed,
    /// one line each, for the start of the run and its summary.
    pub fn setting_notes(&self) -> Vec<String> {
        let mut notes = Vec::new();
        let capped: Vec<&str> = Actuator::ALL.iter().filter(|a| a.velocity_limit() < self.max_rate_rad_s).map(|a| a.name()).collect();
        if !capped.is_empty() {
            let slowest = Actuator::ALL.iter().map(|a| a.velocity_limit()).fold(f64::INFINITY, f64::min);
            notes.push(format!(
                "--max-rate {} rad/s is above the URDF velocity of {} (from {slowest} rad/s): those actuators run at their own limit",
                self.max_rate_rad_s,
                capped.join(" ")
            ));
        }
        let per_command = |speed: f64| speed / self.servo_hz;
        let bound: Vec<&str> = Actuator::ALL
            .iter()
            .filter(|a| per_command(a.velocity_limit().min(self.max_rate_rad_s)) > MAX_COMMAND_STEP_RAD)
            .map(|a| a.name())
            .collect();
        if !bound.is_empty() {
            notes.push(format!(
                "--servo-hz {}: one command moves an actuator at most {MAX_COMMAND_STEP_RAD} rad, so {} run at most {:.2} rad/s",
                self.servo_hz,
                bound.join(" "),
                MAX_COMMAND_STEP_RAD * self.servo_hz
            ));
        }
        if self.chunk_transition != TransitionRule::Blend && self.blend_weight != DEFAULT_BLEND_WEIGHT {
            notes.push(format!(
                "--blend-weight {} has no effect with --chunk-transition {}",
                self.blend_weight,
                self.chunk_transition.as_str()
            ));
        }
        if self.chunk_transition != TransitionRule::Ramp && self.ramp_steps != DEFAULT_RAMP_STEPS {
            notes.push(format!(
                "--ramp-steps {} has no effect with --chunk-transition {}",
                self.ramp_steps,
                self.chunk_transition.as_str()
            ));
        }
        if self.collision_margin_m == 0.0 {
            notes.push("--margin 0: links may touch; only interpenetration is refused".to_owned());
        }
        notes
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with(f: impl FnOnce(&mut RunConfig)) -> Result<(), SettingError> {
        let mut c = RunConfig::default();
        f(&mut c);
        c.validate()
    }

    fn refused_flag(f: impl FnOnce(&mut RunConfig)) -> &'static str {
        match with(f) {
            Err(e) => e.flag,
            Ok(()) => "accepted",
        }
    }

    /// Every value the bad-input review found accepted, each refused by the
    /// flag it came from.
    #[test]
    fn the_reviewed_bad_values_are_refused_by_their_flag() {
        assert_eq!(RunConfig::default().validate(), Ok(()));
        type Case = (&'static str, fn(&mut RunConfig));
        let cases: [Case; 27] = [
            ("--servo-hz", |c| c.servo_hz = 1e-300),
            ("--servo-hz", |c| c.servo_hz = 5e-324),
            ("--servo-hz", |c| c.servo_hz = 0.01),
            ("--servo-hz", |c| c.servo_hz = 2.0),
            ("--servo-hz", |c| c.servo_hz = 2000.0),
            ("--servo-hz", |c| c.servo_hz = f64::NAN),
            ("--max-rate", |c| c.max_rate_rad_s = 5.0),
            ("--max-rate", |c| c.max_rate_rad_s = 9223372036854775807.0),
            ("--max-rate", |c| c.max_rate_rad_s = 1e9),
            ("--max-rate", |c| c.max_rate_rad_s = 0.0),
            ("--margin", |c| c.collision_margin_m = 1e308),
            ("--margin", |c| c.collision_margin_m = 0.005),
            ("--margin", |c| c.collision_margin_m = -0.001),
            ("--exec-steps", |c| c.exec_steps = Some(0)),
            ("--sync-deadline", |c| c.sync_deadline = Duration::ZERO),
            ("--record-hz", |c| c.record_hz = f64::NAN),
            ("--record-hz", |c| c.record_hz = f64::INFINITY),
            ("--record-hz", |c| c.record_hz = f64::NEG_INFINITY),
            ("--record-hz", |c| c.record_hz = 0.0),
            // Below what the episode check accepts: the recording could not be used.
            ("--record-hz", |c| c.record_hz = 0.5),
            ("--low-pass", |c| c.low_pass_alpha = Some(0.0)),
            ("--blend-weight", |c| c.blend_weight = -0.1),
            ("--blend-weight", |c| c.blend_weight = 1.5),
            ("--blend-weight", |c| c.blend_weight = f64::NAN),
            ("--ramp-steps", |c| c.ramp_steps = 0),
            ("--ramp-steps", |c| c.ramp_steps = 17),
            ("--ramp-steps", |c| c.ramp_steps = usize::MAX),
        ];
        for (flag, f) in cases {
            let mut c = RunConfig::default();
            f(&mut c);
            let e = c.validate().expect_err(flag);
            assert_eq!(e.flag, flag, "{e}");
            let line = e.to_string();
            assert!(!line.contains('\n') && line.starts_with(flag) && line.contains("must be"), "{line}");
        }
        assert_eq!(refused_flag(|c| c.max_cut_share = 1.5), "--max-cut-share");
        assert_eq!(refused_flag(|c| c.duration = Duration::ZERO), "--duration");
    }

    /// The margin's bound is the open hand's clearance (the hand doc's 2.8 mm
    /// between neighbouring fingertips), with the figure in the message.
    #[test]
    fn the_margin_bound_is_the_open_hands_clearance() {
        assert_eq!(with(|c| c.collision_margin_m = 0.002), Ok(()));
        assert_eq!(with(|c| c.collision_margin_m = 0.0027), Ok(()));
        let e = with(|c| c.collision_margin_m = 0.0029).expect_err("above the clearance");
        assert!(e.to_string().contains("2.80 mm apart"), "{e}");
        // The ends of the servo range are accepted.
        assert_eq!(with(|c| c.servo_hz = 10.0), Ok(()));
        assert_eq!(with(|c| c.servo_hz = 1000.0), Ok(()));
        assert_eq!(with(|c| c.max_rate_rad_s = 4.0), Ok(()));
    }

    #[test]
    fn capped_settings_are_reported_not_silently_changed() {
        assert!(RunConfig::default().setting_notes().is_empty());
        let fast = RunConfig { max_rate_rad_s: 3.0, ..RunConfig::default() };
        let notes = fast.setting_notes();
        assert_eq!(notes.len(), 1, "{notes:?}");
        assert!(notes[0].contains("FFJ0") && !notes[0].contains("THJ5"), "{notes:?}");
        // At 20 Hz, 1 rad/s is 0.05 rad per command: exactly the bound, so nothing is capped.
        assert!(RunConfig { servo_hz: 20.0, ..RunConfig::default() }.setting_notes().is_empty());
        let slow = RunConfig { servo_hz: 10.0, ..RunConfig::default() }.setting_notes();
        assert!(slow.len() == 1 && slow[0].contains("0.50 rad/s"), "{slow:?}");
        assert_eq!(RunConfig { collision_margin_m: 0.0, ..RunConfig::default() }.setting_notes().len(), 1);
    }

    /// The ends of the transition parameters' ranges are accepted, and a
    /// parameter of a rule not in force is noted, not silently ignored.
    #[test]
    fn transition_parameters_have_closed_ranges_and_unused_ones_are_noted() {
        for (w, n) in [(0.0, 1), (1.0, MAX_RAMP_STEPS)] {
            assert_eq!(with(|c| (c.blend_weight, c.ramp_steps) = (w, n)), Ok(()));
        }
        let e = with(|c| c.blend_weight = 1.5).expect_err("above 1");
        assert!(e.to_string().starts_with("--blend-weight 1.5: must be in [0, 1]"), "{e}");
        let unused = RunConfig { chunk_transition: TransitionRule::None, blend_weight: 0.5, ..RunConfig::default() };
        assert_eq!(unused.setting_notes(), ["--blend-weight 0.5 has no effect with --chunk-transition none"]);
        let used = RunConfig { chunk_transition: TransitionRule::Blend, blend_weight: 0.5, ..RunConfig::default() };
        assert!(used.setting_notes().iter().all(|n| !n.contains("--blend-weight")), "{:?}", used.setting_notes());
        let ramp = RunConfig { chunk_transition: TransitionRule::Blend, ramp_steps: 6, ..RunConfig::default() };
        assert!(ramp.setting_notes().iter().any(|n| n == "--ramp-steps 6 has no effect with --chunk-transition blend"));
    }
}
