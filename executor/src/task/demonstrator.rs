//! The scripted demonstrator: a target source that grasps and holds the
//! ball from the tactile readings, as a robot would (it never reads the
//! sim's ground truth).
//!
//! Each grasping digit (first finger, middle finger, thumb) moves along its
//! own closing path, one number `s` per digit ([`CLOSING_PATHS`]: the
//! actuators are `s` times the path's direction; `s = 1` is the pose where
//! the default ball is 2 mm in). Per digit, on its tared tactile reading
//! (the largest taxel magnitude of its tip, counts):
//!
//! 1. **wait** until the plan's start time;
//! 2. **close** at [`CLOSE_SPEED`] until the tip reads more than
//!    [`CONTACT_COUNTS`];
//! 3. **regulate** to the plan's target reading: `ds/dt = gain x (target -
//!    reading)`, at most [`REGULATE_SPEED`] either way;
//! 4. **hold** there to the end of the episode (the judge looks at the end).
//!
//! The script is sampled on a clock that advances by the guard's `min(dt,
//! period)` each tick (as teleop's, `control::teleop`), and no actuator's
//! target moves faster than 1.6 rad/s, below the guard's 2 rad/s: the guard
//! never has to shorten a scripted command.
//!
//! # Failures, the way real ones happen ([`Intent`])
//!
//! A plan ([`DemoPlan::draw`]) says what the demonstrator means to do; the
//! label always comes from the judge.
//!
//! | intent | what the script does | how it usually ends |
//! |---|---|---|
//! | `grasp` | start at 0.1-0.3 s, target 150-230 counts | a gentle, stable hold |
//! | `over_squeeze` | target 1400-2000 counts (far past what the ball bears) | dented past its yield, maybe pushed |
//! | `close_early` | stops each digit at the first count above 12 and backs off | short or missing contact |
//! | `close_late` | starts at 60-80 % of the episode | no stable hold before the end |

use serde::{Deserialize, Serialize};

use crate::driver::{TACTILE_CHANNELS, taxel_magnitude};
use crate::hand::{ACTUATOR_COUNT, Actuator, ActuatorVector};
use crate::sim::rng::SplitMix64;

/// One digit's closing path: `(actuator, value at s = 1)`.
pub type ClosingPath = &'static [(Actuator, f64)];

/// The grasping digits' paths (FF, MF, TH) and their tactile tips.
pub const CLOSING_PATHS: [(usize, ClosingPath); 3] = [
    (0, &[(Actuator::FFJ3, 0.8), (Actuator::FFJ0, 1.2)]),
    (1, &[(Actuator::MFJ3, 0.8), (Actuator::MFJ0, 1.2)]),
    (3, &[(Actuator::THJ5, 0.4), (Actuator::THJ4, 1.1)]),
];
/// Largest `s` of a path (the fingers fully wrapped; the limits clamp beyond).
pub const S_MAX: f64 = 1.35;
/// Closing speed (s per second): FFJ0 at 0.96 rad/s.
pub const CLOSE_SPEED: f64 = 0.8;
/// Largest regulation speed (s per second).
pub const REGULATE_SPEED: f64 = 0.4;
/// Regulation gain (s per second per count).
pub const REGULATE_GAIN: f64 = 0.004;
/// A tip reading above this (counts) is contact (noise is +-3, tare residue a few).
pub const CONTACT_COUNTS: f32 = 40.0;
/// `close_early`: the reading at which the script stops (too soon).
pub const EARLY_COUNTS: f32 = 12.0;
/// `close_early`: how far it backs off after stopping (s).
pub const EARLY_BACK_OFF: f64 = 0.04;

/// What the demonstrator means to do in an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Intent {
    /// A gentle, stable grasp and hold.
    Grasp,
    /// Squeeze far past what the ball bears (dents it).
    OverSqueeze,
    /// Stop closing at the first touch (short or missing contact).
    CloseEarly,
    /// Start closing too late for a stable hold before the end.
    CloseLate,
}

impl Intent {
    /// The intents that make failures, in the order [`DemoPlan::draw`] picks from.
    pub const FAILURES: [Intent; 3] = [Intent::OverSqueeze, Intent::CloseEarly, Intent::CloseLate];

    /// The snake_case name.
    pub fn as_str(self) -> &'static str {
        match self {
            Intent::Grasp => "grasp",
            Intent::OverSqueeze => "over_squeeze",
            Intent::CloseEarly => "close_early",
            Intent::CloseLate => "close_late",
        }
    }
}

/// One episode's script.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DemoPlan {
    /// What it means to do.
    pub intent: Intent,
    /// When each digit (FF, MF, TH) starts closing (s after the first tick).
    pub start_s: [f64; 3],
    /// Target tip reading while regulating (counts).
    pub target_counts: f32,
}

const STREAM_PLAN: u64 = 0xDE30_0001;

impl DemoPlan {
    /// The plan of an episode of `duration_s`: `intent`, with its timing and
    /// force drawn from `seed` (deterministic).
    pub fn draw(seed: u64, intent: Intent, duration_s: f64) -> Self {
        let mut rng = SplitMix64::new(seed, STREAM_PLAN);
        let mut u = |lo: f64, hi: f64| lo + rng.next_f64() * (hi - lo);
        let base = u(0.1, 0.3);
        let (start, target) = match intent {
            Intent::Grasp | Intent::CloseEarly => (base, u(150.0, 230.0)),
            Intent::OverSqueeze => (base, u(1400.0, 2000.0)),
            Intent::CloseLate => (u(0.6, 0.8) * duration_s, u(150.0, 230.0)),
        };
        // The digits start a little apart, as a hand does.
        let start_s = [start, start + u(0.0, 0.05), start + u(0.0, 0.1)];
        Self { intent, start_s, target_counts: target as f32 }
    }

    /// The plan as JSON (recorded in the episode).
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or(serde_json::Value::Null)
    }
}

/// Where a digit is in its script.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Before its start time.
    Wait,
    /// Closing until contact.
    Close,
    /// Regulating to the target reading.
    Regulate,
    /// Holding where it stopped (`close_early`).
    Hold,
}

impl Phase {
    /// The snake_case name.
    pub fn as_str(self) -> &'static str {
        match self {
            Phase::Wait => "wait",
            Phase::Close => "close",
            Phase::Regulate => "regulate",
            Phase::Hold => "hold",
        }
    }
}

/// The running script of one episode.
#[derive(Debug, Clone)]
pub struct Demonstrator {
    plan: DemoPlan,
    clock: f64,
    s: [f64; 3],
    phase: [Phase; 3],
    /// The open pose the paths start from (the hand's pose at start).
    start: ActuatorVector,
}

/// The largest tared taxel magnitude of `tip` (counts).
pub fn tip_reading(tactile: &[f32; TACTILE_CHANNELS], tip: usize) -> f32 {
    (0..crate::driver::TAXELS_PER_TIP).map(|k| taxel_magnitude(tactile, tip, k)).fold(0.0, f32::max)
}

impl Demonstrator {
    /// A script from the hand's pose `start` (the non-grasping actuators stay there).
    pub fn new(plan: DemoPlan, start: ActuatorVector) -> Self {
        Self { plan, clock: 0.0, s: [0.0; 3], phase: [Phase::Wait; 3], start }
    }

    /// The plan.
    pub fn plan(&self) -> &DemoPlan {
        &self.plan
    }

    /// Each digit's phase (FF, MF, TH).
    pub fn phases(&self) -> [Phase; 3] {
        self.phase
    }

    /// Advances the script by `dt_s` on the tared `tactile` reading and
    /// returns the targets, with the phase changes as `(digit, phase)`.
    pub fn tick(&mut self, tactile: &[f32; TACTILE_CHANNELS], dt_s: f64) -> (ActuatorVector, Vec<(usize, Phase)>) {
        self.clock += dt_s;
        let mut changes = Vec::new();
        for (d, (tip, _)) in CLOSING_PATHS.iter().enumerate() {
            let reading = tip_reading(tactile, *tip);
            let before = self.phase[d];
            match self.phase[d] {
                Phase::Wait if self.clock >= self.plan.start_s[d] => self.phase[d] = Phase::Close,
                Phase::Close => {
                    let early = self.plan.intent == Intent::CloseEarly;
                    if early && reading > EARLY_COUNTS {
                        self.s[d] = (self.s[d] - EARLY_BACK_OFF).max(0.0);
                        self.phase[d] = Phase::Hold;
                    } else if reading > CONTACT_COUNTS {
                        self.phase[d] = Phase::Regulate;
                    } else {
                        self.s[d] = (self.s[d] + CLOSE_SPEED * dt_s).min(S_MAX);
                    }
                }
                Phase::Regulate => {
                    let rate = (REGULATE_GAIN * f64::from(self.plan.target_counts - reading)).clamp(-REGULATE_SPEED, REGULATE_SPEED);
                    self.s[d] = (self.s[d] + rate * dt_s).clamp(0.0, S_MAX);
                }
                Phase::Wait | Phase::Hold => {}
            }
            if self.phase[d] != before {
                changes.push((d, self.phase[d]));
            }
        }
        (self.targets(), changes)
    }

    /// The targets for the current `s` of each digit.
    pub fn targets(&self) -> ActuatorVector {
        let mut out = self.start;
        for (d, (_, path)) in CLOSING_PATHS.iter().enumerate() {
            for &(a, at_one) in path.iter() {
                out[a.index()] = self.start[a.index()] + at_one * self.s[d];
            }
        }
        debug_assert_eq!(out.len(), ACTUATOR_COUNT);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plans_are_deterministic_and_their_draws_stay_in_range() {
        for seed in 0..200 {
            for intent in [Intent::Grasp, Intent::OverSqueeze, Intent::CloseEarly, Intent::CloseLate] {
                let p = DemoPlan::draw(seed, intent, 3.0);
                assert_eq!(p, DemoPlan::draw(seed, intent, 3.0));
                let late = intent == Intent::CloseLate;
                assert!(if late { (1.8..=2.4).contains(&p.start_s[0]) } else { (0.1..=0.3).contains(&p.start_s[0]) }, "{p:?}");
                assert!(p.start_s[1] >= p.start_s[0] && p.start_s[2] <= p.start_s[0] + 0.1);
                let squeeze = intent == Intent::OverSqueeze;
                let range = if squeeze { 1400.0..=2000.0 } else { 150.0..=230.0 };
                assert!(range.contains(&p.target_counts), "{p:?}");
            }
        }
    }

    fn reading(counts: [f32; 4]) -> [f32; TACTILE_CHANNELS] {
        let mut t = [0.0; TACTILE_CHANNELS];
        for (tip, c) in counts.iter().enumerate() {
            // The pad-centre taxel's normal axis.
            t[crate::driver::tactile_index(tip, 7, 2)] = *c;
        }
        t
    }

    /// Hand-worked: start 0.1 s; 10 ms ticks; closing at 0.8/s gives s =
    /// 0.008 per tick; contact at 100 counts switches to regulation, which
    /// at 50 counts below a 150 target moves 0.004 x 50 = 0.2/s = 0.002 per
    /// tick; at 250 counts it backs off by 0.4 (capped) x 0.01.
    #[test]
    fn the_script_closes_until_contact_then_regulates_to_the_target() {
        let plan = DemoPlan { intent: Intent::Grasp, start_s: [0.1, 0.1, 0.1], target_counts: 150.0 };
        let mut d = Demonstrator::new(plan, [0.0; ACTUATOR_COUNT]);
        let free = reading([0.0; 4]);
        for _ in 0..9 {
            d.tick(&free, 0.01);
        }
        assert_eq!(d.phases(), [Phase::Wait; 3]);
        let (_, changes) = d.tick(&free, 0.01 + 1e-9);
        assert_eq!(changes.len(), 3);
        for _ in 0..10 {
            d.tick(&free, 0.01);
        }
        assert!((d.s[0] - 0.08).abs() < 1e-9, "{:?}", d.s);
        let (t, _) = d.tick(&reading([100.0, 0.0, 0.0, 0.0]), 0.01);
        assert_eq!(d.phases(), [Phase::Regulate, Phase::Close, Phase::Close]);
        assert!((t[Actuator::FFJ0.index()] - 0.08 * 1.2).abs() < 1e-9);
        d.tick(&reading([100.0, 0.0, 0.0, 0.0]), 0.01);
        assert!((d.s[0] - 0.082).abs() < 1e-9, "{:?}", d.s);
        d.tick(&reading([250.0, 0.0, 0.0, 0.0]), 0.01);
        assert!((d.s[0] - 0.078).abs() < 1e-9, "{:?}", d.s);
        // The thumb's path moves THJ5 and THJ4 only.
        let (t, _) = d.tick(&free, 0.01);
        let s_th = d.s[2];
        assert!((t[Actuator::THJ4.index()] - 1.1 * s_th).abs() < 1e-12 && t[Actuator::THJ1.index()] == 0.0);
    }

    #[test]
    fn closing_early_stops_at_the_first_counts_and_backs_off() {
        let plan = DemoPlan { intent: Intent::CloseEarly, start_s: [0.0; 3], target_counts: 150.0 };
        let mut d = Demonstrator::new(plan, [0.0; ACTUATOR_COUNT]);
        for _ in 0..20 {
            d.tick(&reading([0.0; 4]), 0.01);
        }
        let s = d.s[0];
        d.tick(&reading([13.0, 0.0, 0.0, 0.0]), 0.01);
        assert_eq!(d.phases()[0], Phase::Hold);
        assert!((d.s[0] - (s - EARLY_BACK_OFF)).abs() < 1e-12);
        d.tick(&reading([0.0; 4]), 0.01);
        assert!((d.s[0] - (s - EARLY_BACK_OFF)).abs() < 1e-12, "held");
    }

    #[test]
    fn no_scripted_target_moves_faster_than_the_guard_allows() {
        for (_, path) in CLOSING_PATHS {
            for (a, at_one) in path.iter() {
                let speed = at_one * CLOSE_SPEED.max(REGULATE_SPEED);
                assert!(speed <= 1.6 && speed < a.velocity_limit(), "{}: {speed} rad/s", a.name());
            }
        }
    }
}
