//! The landmark stream: hand landmarks from a tracker, one JSON object per
//! line (over UDP, stdin or a file), version 1.
//!
//! ```json
//! {"v":1,"t":12.345,"hand":"right","score":0.97,"points":[[x,y,z], ... 21 points]}
//! ```
//!
//! - `v`: protocol version, 1.
//! - `t`: capture time in seconds on the tracker's clock (any epoch, but
//!   monotonic within a stream).
//! - `hand`: `"left"` or `"right"`, as the tracker classifies it (MediaPipe's
//!   handedness assumes a mirrored selfie image; the tracker script corrects it).
//! - `score`: the tracker's confidence in `[0, 1]`.
//! - `points`: the 21 landmarks in MediaPipe's order (0 wrist; thumb 1-4;
//!   index 5-8; middle 9-12; ring 13-16; pinky 17-20), in any Cartesian frame
//!   of consistent scale: MediaPipe's world landmarks (metres) or its
//!   normalized image landmarks. Only angles are derived from them, so the
//!   frame, origin and scale do not matter.
//!
//! The [`FrameGate`] decides which frames may be applied: malformed,
//! low-confidence, wrong-hand, out-of-order and stale frames are dropped and
//! counted, never applied.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// The protocol version this executor speaks.
pub const LANDMARK_PROTOCOL_VERSION: u32 = 1;

/// Landmarks per hand (MediaPipe Hand Landmarker).
pub const LANDMARK_COUNT: usize = 21;

/// Which hand the tracker saw.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Handedness {
    /// The operator's left hand.
    Left,
    /// The operator's right hand (the Lite is a right hand).
    Right,
}

/// One validated frame of landmarks.
#[derive(Debug, Clone, PartialEq)]
pub struct LandmarkFrame {
    /// Capture time on the tracker's clock (s).
    pub t: f64,
    /// Which hand.
    pub hand: Handedness,
    /// Tracker confidence in `[0, 1]`.
    pub score: f64,
    /// The 21 landmarks, MediaPipe order.
    pub points: [Vector3<f64>; LANDMARK_COUNT],
}

/// The wire form of a frame (also what [`LandmarkFrame::to_json`] writes).
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Wire {
    v: u32,
    t: f64,
    hand: Handedness,
    score: f64,
    points: Vec<[f64; 3]>,
}

/// Why a line is not a frame.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum FrameError {
    /// Not JSON, or not the documented object.
    #[error("not a landmark frame: {0}")]
    Malformed(String),
    /// Another protocol version.
    #[error("landmark protocol version {0}, this executor speaks {LANDMARK_PROTOCOL_VERSION}")]
    Version(u32),
    /// Not 21 points.
    #[error("{0} points, a frame has {LANDMARK_COUNT}")]
    PointCount(usize),
    /// A coordinate, the time or the score is NaN or infinite, or the score is outside [0, 1].
    #[error("field {0} is not a finite number in range")]
    NotFinite(&'static str),
}

impl LandmarkFrame {
    /// Parses one line of the stream.
    pub fn parse(line: &str) -> Result<Self, FrameError> {
        let wire: Wire = serde_json::from_str(line).map_err(|e| FrameError::Malformed(e.to_string()))?;
        if wire.v != LANDMARK_PROTOCOL_VERSION {
            return Err(FrameError::Version(wire.v));
        }
        if wire.points.len() != LANDMARK_COUNT {
            return Err(FrameError::PointCount(wire.points.len()));
        }
        if !wire.t.is_finite() {
            return Err(FrameError::NotFinite("t"));
        }
        if !(0.0..=1.0).contains(&wire.score) {
            return Err(FrameError::NotFinite("score"));
        }
        let mut points = [Vector3::zeros(); LANDMARK_COUNT];
        for (slot, p) in points.iter_mut().zip(&wire.points) {
            if !p.iter().all(|v| v.is_finite()) {
                return Err(FrameError::NotFinite("points"));
            }
            *slot = Vector3::new(p[0], p[1], p[2]);
        }
        Ok(Self { t: wire.t, hand: wire.hand, score: wire.score, points })
    }

    /// The frame as one line of the stream (no newline).
    pub fn to_json(&self) -> String {
        let wire = Wire {
            v: LANDMARK_PROTOCOL_VERSION,
            t: self.t,
            hand: self.hand,
            score: self.score,
            points: self.points.iter().map(|p| [p.x, p.y, p.z]).collect(),
        };
        serde_json::to_string(&wire).unwrap_or_default()
    }
}

/// Frames dropped, by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct DropCounts {
    /// Not a valid frame (JSON, version, point count, non-finite values).
    pub malformed: u64,
    /// Below the confidence threshold.
    pub low_confidence: u64,
    /// The other hand than the one being retargeted.
    pub wrong_hand: u64,
    /// Not newer than the last applied frame.
    pub out_of_order: u64,
    /// Arrived later than the staleness bound after capture.
    pub stale: u64,
}

impl DropCounts {
    /// All drops.
    pub fn total(&self) -> u64 {
        self.malformed + self.low_confidence + self.wrong_hand + self.out_of_order + self.stale
    }
}

/// Settings of the [`FrameGate`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GateConfig {
    /// Frames below this score are dropped.
    pub min_score: f64,
    /// The hand being retargeted.
    pub hand: Handedness,
    /// A frame that arrives more than this after capture (s), relative to
    /// the fastest arrival seen, is stale.
    pub max_age_s: f64,
}

impl Default for GateConfig {
    fn default() -> Self {
        Self { min_score: 0.5, hand: Handedness::Right, max_age_s: 0.2 }
    }
}

/// Admits frames that may be applied, counts the others.
///
/// Staleness without a shared clock: the tracker's clock and ours differ by
/// an unknown offset, so the gate tracks the smallest `arrival - t` seen (the
/// least-delayed frame: offset plus the minimum transport delay) and calls a
/// frame stale when its own `arrival - t` exceeds that by more than
/// `max_age_s`.
#[derive(Debug, Clone)]
pub struct FrameGate {
    config: GateConfig,
    last_t: Option<f64>,
    least_delay: Option<f64>,
    drops: DropCounts,
}

impl FrameGate {
    /// A gate with `config`.
    pub fn new(config: GateConfig) -> Self {
        Self { config, last_t: None, least_delay: None, drops: DropCounts::default() }
    }

    /// What was dropped so far.
    pub fn drops(&self) -> DropCounts {
        self.drops
    }

    /// Decides on one received line, `arrival_s` on the executor's clock.
    pub fn admit_line(&mut self, line: &str, arrival_s: f64) -> Option<LandmarkFrame> {
        match LandmarkFrame::parse(line) {
            Ok(frame) => self.admit(frame, arrival_s),
            Err(_) => {
                self.drops.malformed += 1;
                None
            }
        }
    }

    /// Decides on one parsed frame, `arrival_s` on the executor's clock.
    pub fn admit(&mut self, frame: LandmarkFrame, arrival_s: f64) -> Option<LandmarkFrame> {
        if frame.hand != self.config.hand {
            self.drops.wrong_hand += 1;
            return None;
        }
        if frame.score < self.config.min_score {
            self.drops.low_confidence += 1;
            return None;
        }
        if self.last_t.is_some_and(|last| frame.t <= last) {
            self.drops.out_of_order += 1;
            return None;
        }
        let delay = arrival_s - frame.t;
        let least = self.least_delay.map_or(delay, |d| d.min(delay));
        self.least_delay = Some(least);
        if delay - least > self.config.max_age_s {
            self.drops.stale += 1;
            return None;
        }
        self.last_t = Some(frame.t);
        Some(frame)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(t: f64) -> LandmarkFrame {
        LandmarkFrame { t, hand: Handedness::Right, score: 0.9, points: std::array::from_fn(|i| Vector3::new(i as f64, 0.5, -0.25)) }
    }

    #[test]
    fn frames_round_trip_through_the_wire_form() {
        let f = frame(1.25);
        assert_eq!(LandmarkFrame::parse(&f.to_json()), Ok(f));
    }

    #[test]
    fn malformed_lines_name_what_is_wrong() {
        let good = frame(1.0).to_json();
        assert!(matches!(LandmarkFrame::parse("nope"), Err(FrameError::Malformed(_))));
        assert_eq!(LandmarkFrame::parse(&good.replace("\"v\":1", "\"v\":2")), Err(FrameError::Version(2)));
        assert_eq!(LandmarkFrame::parse(&good.replace("\"score\":0.9", "\"score\":1.5")), Err(FrameError::NotFinite("score")));
        let short = r#"{"v":1,"t":0,"hand":"right","score":1,"points":[[0,0,0]]}"#;
        assert_eq!(LandmarkFrame::parse(short), Err(FrameError::PointCount(1)));
        assert!(matches!(LandmarkFrame::parse(&good.replace("\"hand\":\"right\"", "\"hand\":\"both\"")), Err(FrameError::Malformed(_))));
        assert!(matches!(LandmarkFrame::parse(&good.replace("}", ",\"extra\":1}")), Err(FrameError::Malformed(_))));
    }

    #[test]
    fn the_gate_drops_and_counts_what_must_not_be_applied() {
        let mut gate = FrameGate::new(GateConfig::default());
        // Tracker clock starts at 100 s, ours at 5 s: offset -95 s, 10 ms transport.
        assert!(gate.admit(frame(100.0), 5.01).is_some());
        assert!(gate.admit(frame(100.1), 5.11).is_some());
        // Out of order and duplicate.
        assert!(gate.admit(frame(100.05), 5.12).is_none());
        assert!(gate.admit(frame(100.1), 5.12).is_none());
        // Stale: captured at 100.2, arrives 300 ms later than the fastest delay.
        assert!(gate.admit(frame(100.2), 5.51).is_none());
        // Low confidence and the wrong hand.
        assert!(gate.admit(LandmarkFrame { score: 0.2, ..frame(100.3) }, 5.31).is_none());
        assert!(gate.admit(LandmarkFrame { hand: Handedness::Left, ..frame(100.3) }, 5.31).is_none());
        assert!(gate.admit_line("{not json", 5.32).is_none());
        // A fresh frame still gets through.
        assert!(gate.admit(frame(100.3), 5.32).is_some());
        assert_eq!(gate.drops(), DropCounts { malformed: 1, low_confidence: 1, wrong_hand: 1, out_of_order: 2, stale: 1 });
        assert_eq!(gate.drops().total(), 6);
    }
}
