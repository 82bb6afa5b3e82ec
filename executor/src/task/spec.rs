//! The task's episode spec: the rice ball each episode grasps, drawn from a
//! seed.
//!
//! Every episode of the task draws four things from its seed: the ball's
//! radius, where it sits (an offset from the sim's default centre), its
//! contact stiffness and its yield depth (how far it gives elastically
//! before it dents for good). Two sets of ranges, one table
//! ([`RANGES`]):
//!
//! | quantity | in distribution | held out |
//! |---|---|---|
//! | radius | 20.5 - 23.5 mm | 18.5 - 19.5 mm (smaller) |
//! | centre offset x, y, z | +-2, +-1.5, +-2 mm | +-1.5, +-1, +-1.5 mm |
//! | stiffness | 400 - 650 N/m | 230 - 320 N/m (softer) |
//! | yield depth | 3.5 - 5.0 mm | 2.4 - 3.2 mm (gives way sooner) |
//!
//! The held-out ball plays the paper's held-out ingredients (black rice,
//! salmon): smaller, softer and quicker to dent, so the force that holds an
//! in-distribution ball well leaves a mark on it. The ranges are chosen so
//! that no fingertip touches either ball with the hand open (the executor
//! tares the tactile sensors there) and so that the first and middle
//! fingers and the thumb all reach it along the demonstrator's closing
//! paths (checked for the corners of both ranges in the tests).
//!
//! A spec is a pure function of `(seed, split)`: the same seed gives the
//! same ball on any machine (the sim's SplitMix64, one
//! stream per quantity, so adding a quantity later does not move the others).

use serde::{Deserialize, Serialize};

use crate::sim::SimConfig;
use crate::sim::rng::SplitMix64;

/// Which ranges a spec is drawn from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    /// The ranges demonstrations are collected in.
    InDistribution,
    /// Smaller, softer balls that no demonstration shows (the paper's
    /// held-out ingredients).
    HeldOut,
}

impl Split {
    /// `in_distribution` or `held_out` (the metadata value).
    pub fn as_str(self) -> &'static str {
        match self {
            Split::InDistribution => "in_distribution",
            Split::HeldOut => "held_out",
        }
    }

    /// `id` or `ood`, the category suffix `tacsushi-eval` groups by.
    pub fn short(self) -> &'static str {
        match self {
            Split::InDistribution => "id",
            Split::HeldOut => "ood",
        }
    }
}

/// A closed range `[lo, hi]` a quantity is drawn from, uniformly.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Range {
    /// Smallest value.
    pub lo: f64,
    /// Largest value.
    pub hi: f64,
}

impl Range {
    /// `lo + u (hi - lo)` for `u` in [0, 1).
    pub fn at(&self, u: f64) -> f64 {
        self.lo + u * (self.hi - self.lo)
    }
}

/// The ranges of one split (SI units: m, N/m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SplitRanges {
    /// Ball radius (m).
    pub radius: Range,
    /// Offset of the ball centre from [`SimConfig::default`]'s, per palm axis (m).
    pub offset: [Range; 3],
    /// Contact stiffness (N/m).
    pub stiffness: Range,
    /// Elastic depth beyond which the ball dents (m).
    pub yield_depth: Range,
}

const fn r(lo: f64, hi: f64) -> Range {
    Range { lo, hi }
}

/// The two splits' ranges, the table of the module docs.
pub const RANGES: [(Split, SplitRanges); 2] = [
    (
        Split::InDistribution,
        SplitRanges {
            radius: r(0.0205, 0.0235),
            offset: [r(-0.002, 0.002), r(-0.0015, 0.0015), r(-0.002, 0.002)],
            stiffness: r(400.0, 650.0),
            yield_depth: r(0.0035, 0.005),
        },
    ),
    (
        Split::HeldOut,
        SplitRanges {
            radius: r(0.0185, 0.0195),
            offset: [r(-0.0015, 0.0015), r(-0.001, 0.001), r(-0.0015, 0.0015)],
            stiffness: r(230.0, 320.0),
            yield_depth: r(0.0024, 0.0032),
        },
    ),
];

impl SplitRanges {
    /// The ranges of `split`.
    pub fn of(split: Split) -> &'static SplitRanges {
        match split {
            Split::InDistribution => &RANGES[0].1,
            Split::HeldOut => &RANGES[1].1,
        }
    }
}

/// Streams of the spec's random draws (one per quantity).
const STREAM_RADIUS: u64 = 0x7A5C_0001;
const STREAM_OFFSET: u64 = 0x7A5C_0002;
const STREAM_STIFFNESS: u64 = 0x7A5C_0003;
const STREAM_YIELD: u64 = 0x7A5C_0004;

/// One episode's ball.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TaskSpec {
    /// The seed it was drawn from.
    pub seed: u64,
    /// The ranges it was drawn from.
    pub split: Split,
    /// Ball radius (m).
    pub radius_m: f64,
    /// Ball centre in the palm frame (m).
    pub centre_m: [f64; 3],
    /// Contact stiffness (N/m).
    pub stiffness_n_per_m: f64,
    /// Elastic depth beyond which the ball dents (m).
    pub yield_depth_m: f64,
}

impl TaskSpec {
    /// The ball of `seed` in `split` (deterministic).
    pub fn draw(seed: u64, split: Split) -> Self {
        let ranges = SplitRanges::of(split);
        let draw = |stream: u64| SplitMix64::new(seed, stream);
        let mut offset = draw(STREAM_OFFSET);
        let base = SimConfig::default().ball_centre;
        let centre_m = std::array::from_fn(|i| base[i] + ranges.offset[i].at(offset.next_f64()));
        Self {
            seed,
            split,
            radius_m: ranges.radius.at(draw(STREAM_RADIUS).next_f64()),
            centre_m,
            stiffness_n_per_m: ranges.stiffness.at(draw(STREAM_STIFFNESS).next_f64()),
            yield_depth_m: ranges.yield_depth.at(draw(STREAM_YIELD).next_f64()),
        }
    }

    /// The force (N) at which a tip starts to dent the ball: stiffness x
    /// yield depth.
    pub fn yield_force_n(&self) -> f64 {
        self.stiffness_n_per_m * self.yield_depth_m
    }

    /// `base` with this ball in it (the sim seed and everything else kept).
    pub fn apply(&self, base: SimConfig) -> SimConfig {
        SimConfig {
            ball_enabled: true,
            ball_radius: self.radius_m,
            ball_centre: self.centre_m,
            ball_stiffness: self.stiffness_n_per_m,
            ball_yield_depth: self.yield_depth_m,
            ..base
        }
    }

    /// The spec as JSON (the `task` metadata of an episode).
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or(serde_json::Value::Null)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_seed_gives_the_same_spec_and_different_seeds_differ() {
        let a = TaskSpec::draw(7, Split::InDistribution);
        assert_eq!(a, TaskSpec::draw(7, Split::InDistribution));
        assert_ne!(a, TaskSpec::draw(8, Split::InDistribution));
        // Independent streams: the radius does not equal the stiffness draw.
        let u_r = (a.radius_m - 0.0205) / 0.003;
        let u_k = (a.stiffness_n_per_m - 400.0) / 250.0;
        assert!((u_r - u_k).abs() > 1e-9);
    }

    #[test]
    fn specs_stay_inside_their_split_ranges_and_held_out_is_smaller_and_softer() {
        for split in [Split::InDistribution, Split::HeldOut] {
            let ranges = SplitRanges::of(split);
            for seed in 0..500 {
                let s = TaskSpec::draw(seed, split);
                assert!((ranges.radius.lo..=ranges.radius.hi).contains(&s.radius_m), "{s:?}");
                assert!((ranges.stiffness.lo..=ranges.stiffness.hi).contains(&s.stiffness_n_per_m), "{s:?}");
                assert!((ranges.yield_depth.lo..=ranges.yield_depth.hi).contains(&s.yield_depth_m), "{s:?}");
                for i in 0..3 {
                    let d = s.centre_m[i] - SimConfig::default().ball_centre[i];
                    assert!((ranges.offset[i].lo..=ranges.offset[i].hi).contains(&d), "{s:?}");
                }
            }
        }
        let (id, ood) = (SplitRanges::of(Split::InDistribution), SplitRanges::of(Split::HeldOut));
        assert!(ood.radius.hi < id.radius.lo && ood.stiffness.hi < id.stiffness.lo && ood.yield_depth.hi < id.yield_depth.lo);
    }

    /// Hand-worked: seed 0's SplitMix64 first draws, mapped into the ranges.
    /// (A change of the generator or of the streams moves every episode of
    /// every collected set; this test says so.)
    #[test]
    fn the_spec_of_a_seed_does_not_drift() {
        let s = TaskSpec::draw(0, Split::InDistribution);
        let u = SplitMix64::new(0, STREAM_RADIUS).next_f64();
        assert!((s.radius_m - (0.0205 + u * 0.003)).abs() < 1e-15);
        let u = SplitMix64::new(0, STREAM_YIELD).next_f64();
        assert!((s.yield_depth_m - (0.0035 + u * 0.0015)).abs() < 1e-15);
        // Seed 0's ball, as first drawn (collected sets depend on it).
        assert!((s.radius_m - 0.023303065725803).abs() < 1e-12, "{s:?}");
        assert!((s.yield_force_n() - s.stiffness_n_per_m * s.yield_depth_m).abs() < 1e-12);
    }

    #[test]
    fn apply_puts_the_ball_into_the_sim_config() {
        let s = TaskSpec::draw(3, Split::HeldOut);
        let c = s.apply(SimConfig { seed: 42, ..SimConfig::default() });
        assert_eq!(
            (c.seed, c.ball_radius, c.ball_centre, c.ball_stiffness, c.ball_yield_depth),
            (42, s.radius_m, s.centre_m, s.stiffness_n_per_m, s.yield_depth_m)
        );
        c.validate().unwrap();
    }
}
