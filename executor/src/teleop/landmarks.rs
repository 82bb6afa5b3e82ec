//! The landmark stream: hand landmarks from a tracker, one JSON object per
//! line (over UDP, stdin or a file), version 1.
//!
//! ```json
//! {"v":1,"t":12.345,"hand":"right","score":0.97,"points":[[x,y,z], ... 21 points]}
//! ```
//!
//! - `v`: protocol version, 1.
//! - `t`: capture time in seconds on the tracker's clock (any epoch, but
//!   monotonic within a stream; see [`Timeline`] for a clock that jumps or resets).
//! - `hand`: `"left"` or `"right"`, as the tracker classifies it (MediaPipe's
//!   handedness assumes a mirrored selfie image; the tracker script corrects it).
//! - `score`: the tracker's confidence in `[0, 1]`.
//! - `points`: the 21 landmarks in MediaPipe's order (0 wrist; thumb 1-4;
//!   index 5-8; middle 9-12; ring 13-16; pinky 17-20), in any Cartesian frame
//!   of consistent scale: MediaPipe's world landmarks (metres) or its
//!   normalized image landmarks. Only angles are derived from them, so the
//!   frame, origin and scale do not matter.
//!
//! The [`FrameGate`] decides which frames may be applied: malformed (not
//! UTF-8 included), low-confidence, wrong-hand, out-of-order, time-jumping and
//! stale frames are dropped and counted, never applied. It is the one check
//! of every source (UDP, stdin, a file); a file's replay paces its lines by
//! the same [`Timeline`].

use std::time::Instant;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// The protocol version this executor speaks.
pub const LANDMARK_PROTOCOL_VERSION: u32 = 1;

/// Landmarks per hand (MediaPipe Hand Landmarker).
pub const LANDMARK_COUNT: usize = 21;

/// The default `--max-time-jump` (s): how far a frame's time may run ahead of
/// the executor's clock (or back) before the frame counts as a time jump.
pub const DEFAULT_MAX_TIME_JUMP_S: f64 = 2.0;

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
    /// Not newer than the last applied frame (by at most the time-jump limit).
    pub out_of_order: u64,
    /// Its time jumps past the limit: ahead of the executor's clock since the
    /// last applied frame, or back, by more than `--max-time-jump` (see [`Timeline`]).
    pub time_jump: u64,
    /// Arrived later than the staleness bound after capture.
    pub stale: u64,
}

impl DropCounts {
    /// All drops.
    pub fn total(&self) -> u64 {
        self.malformed + self.low_confidence + self.wrong_hand + self.out_of_order + self.time_jump + self.stale
    }
}

/// Where a frame's time puts it in the stream, as [`Timeline::classify`] sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TimeStep {
    /// The stream's first frame: it sets the base.
    First,
    /// Continues the current base.
    Next,
    /// Not newer than the base's last frame, by at most the limit.
    OutOfOrder,
    /// Jumps past the limit (ahead, or back): not on the base. It may be the
    /// first frame of a new one (a clock reset).
    Jump,
    /// Continues the last frame that jumped: the tracker's clock was reset
    /// (or stepped), and the stream re-bases on the new clock.
    Rebased,
}

/// The tracker's clock as a stream of frame times, and when one jumps.
///
/// The tracker's clock and the executor's differ by an unknown offset but run
/// at the same rate, so between two frames `t` may advance by as much as the
/// executor's clock did (a paused tracker, frames of the other hand in
/// between: no jump) but not more. A frame continues the base when it is
/// newer than the base's last frame `(t0, a0)` and `(t - t0) - (a - a0)`, how
/// far it runs ahead of the executor's clock `a`, is at most the limit. A
/// frame further ahead (a line dated 1e6 s in the future), or more than the
/// limit back (a restarted tracker), is a jump; a smaller step back is out of
/// order. A jump is remembered as the possible first frame of a new base: the
/// next frame that continues it (by the same rule) re-bases the stream there,
/// so a clock reset costs one frame and a stray line only itself. A wrong
/// re-base (two stray lines in a row that continue each other) is undone the
/// same way by the next two real frames: the stream can never be stuck.
#[derive(Debug, Clone)]
pub struct Timeline {
    max_jump_s: f64,
    /// `(t, arrival)` of the first frame of the current base (the replay's anchor).
    anchor: Option<(f64, f64)>,
    /// `(t, arrival)` of the base's last frame.
    last: Option<(f64, f64)>,
    /// `(t, arrival)` of the last frame that jumped: a possible new base.
    candidate: Option<(f64, f64)>,
}

impl Timeline {
    /// A timeline with no frame yet; `max_jump_s`: the limit (s, above zero).
    pub fn new(max_jump_s: f64) -> Self {
        Self { max_jump_s, anchor: None, last: None, candidate: None }
    }

    fn continues(&self, base: Option<(f64, f64)>, t: f64, arrival_s: f64) -> bool {
        base.is_some_and(|(t0, a0)| t > t0 && (t - t0) - (arrival_s - a0) <= self.max_jump_s)
    }

    /// Where a frame of time `t`, arriving at `arrival_s` on the executor's
    /// clock, falls; changes nothing (see [`Timeline::commit`]).
    pub fn classify(&self, t: f64, arrival_s: f64) -> TimeStep {
        let Some((last_t, _)) = self.last else { return TimeStep::First };
        if self.continues(self.last, t, arrival_s) {
            TimeStep::Next
        } else if self.continues(self.candidate, t, arrival_s) {
            TimeStep::Rebased
        } else if t <= last_t && last_t - t <= self.max_jump_s {
            TimeStep::OutOfOrder
        } else {
            TimeStep::Jump
        }
    }

    /// Records a frame as `step` (what [`Timeline::classify`] said): the base
    /// moves to it (first, next, re-based), or it becomes the candidate base (a jump).
    pub fn commit(&mut self, step: TimeStep, t: f64, arrival_s: f64) {
        match step {
            TimeStep::First | TimeStep::Rebased => {
                let base = if step == TimeStep::Rebased { self.candidate } else { None };
                self.anchor = Some(base.unwrap_or((t, arrival_s)));
                self.last = Some((t, arrival_s));
                self.candidate = None;
            }
            TimeStep::Next => {
                self.last = Some((t, arrival_s));
                self.candidate = None;
            }
            TimeStep::Jump => self.candidate = Some((t, arrival_s)),
            TimeStep::OutOfOrder => {}
        }
    }

    /// For a replay, which has no arrival times of its own: when a frame of
    /// time `t` is due on the executor's clock, if waiting for it keeps it on
    /// the base (or the candidate base): newer than its last frame by at most
    /// the limit. `None`: send it at once (the first frame, a step back, a
    /// jump: no wait, whatever the line's time says).
    pub fn due(&self, t: f64) -> Option<f64> {
        let on = |base: Option<(f64, f64)>, anchor: Option<(f64, f64)>| {
            let (t0, _) = base?;
            let (ta, aa) = anchor?;
            (t > t0 && t - t0 <= self.max_jump_s).then_some(aa + (t - ta))
        };
        on(self.last, self.anchor).or_else(|| on(self.candidate, self.candidate))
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
    /// A frame whose time runs ahead of the executor's clock since the last
    /// applied frame, or back, by more than this (s) is a time jump ([`Timeline`]).
    pub max_time_jump_s: f64,
}

impl Default for GateConfig {
    fn default() -> Self {
        Self { min_score: 0.5, hand: Handedness::Right, max_age_s: 0.2, max_time_jump_s: DEFAULT_MAX_TIME_JUMP_S }
    }
}

/// Admits frames that may be applied, counts the others.
///
/// Staleness without a shared clock: the tracker's clock and ours differ by
/// an unknown offset, so the gate tracks the smallest `arrival - t` seen (the
/// least-delayed frame: offset plus the minimum transport delay) and calls a
/// frame stale when its own `arrival - t` exceeds that by more than
/// `max_age_s`. Order, time jumps and clock resets: [`Timeline`], over the
/// applied frames; a re-base starts the least delay afresh on the new clock.
#[derive(Debug, Clone)]
pub struct FrameGate {
    config: GateConfig,
    timeline: Timeline,
    least_delay: Option<f64>,
    drops: DropCounts,
    clock_resets: u64,
}

impl FrameGate {
    /// A gate with `config`.
    pub fn new(config: GateConfig) -> Self {
        Self { config, timeline: Timeline::new(config.max_time_jump_s), least_delay: None, drops: DropCounts::default(), clock_resets: 0 }
    }

    /// What was dropped so far.
    pub fn drops(&self) -> DropCounts {
        self.drops
    }

    /// Times the stream re-based on a new tracker clock (see [`Timeline`]).
    pub fn clock_resets(&self) -> u64 {
        self.clock_resets
    }

    /// Decides on one line as a source received it (`arrival_s` on the
    /// executor's clock): a line that is not UTF-8 is malformed.
    pub fn admit_received(&mut self, received: &Received, arrival_s: f64) -> Option<LandmarkFrame> {
        match &received.line {
            Ok(line) => self.admit_line(line, arrival_s),
            Err(_) => {
                self.drops.malformed += 1;
                None
            }
        }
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
        let step = self.timeline.classify(frame.t, arrival_s);
        match step {
            TimeStep::OutOfOrder => {
                self.drops.out_of_order += 1;
                return None;
            }
            TimeStep::Jump => {
                self.drops.time_jump += 1;
                self.timeline.commit(step, frame.t, arrival_s);
                return None;
            }
            TimeStep::Rebased => {
                // The new clock is the stream's from here, even if this frame is stale.
                self.clock_resets += 1;
                self.least_delay = None;
                self.timeline.commit(step, frame.t, arrival_s);
            }
            TimeStep::First | TimeStep::Next => {}
        }
        let delay = arrival_s - frame.t;
        let least = self.least_delay.map_or(delay, |d| d.min(delay));
        self.least_delay = Some(least);
        if delay - least > self.config.max_age_s {
            self.drops.stale += 1;
            return None;
        }
        if step != TimeStep::Rebased {
            self.timeline.commit(step, frame.t, arrival_s);
        }
        Some(frame)
    }
}

/// A received line and when it arrived (this machine's clock).
#[derive(Debug, Clone)]
pub struct Received {
    /// The line, without its line ending and trailing whitespace; or, when its
    /// bytes are not UTF-8, why (the gate drops it as malformed).
    pub line: Result<String, std::str::Utf8Error>,
    /// Arrival time.
    pub at: Instant,
}

impl Received {
    /// One line's bytes as received at `at`; `None` for a blank line (skipped).
    pub fn decode(bytes: &[u8], at: Instant) -> Option<Self> {
        let line = match std::str::from_utf8(bytes) {
            Ok(text) => {
                let text = text.trim_end();
                if text.is_empty() {
                    return None;
                }
                Ok(text.to_owned())
            }
            Err(e) => Err(e),
        };
        Some(Self { line, at })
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
        assert_eq!(gate.drops(), DropCounts { malformed: 1, low_confidence: 1, wrong_hand: 1, out_of_order: 2, time_jump: 0, stale: 1 });
        assert_eq!(gate.drops().total(), 6);
    }

    /// A frame dated far in the future (1e6 s ahead) is not the stream's new
    /// time: it is dropped, and the frames after it are admitted as before.
    #[test]
    fn a_far_future_frame_is_dropped_and_the_frames_after_it_are_admitted() {
        let mut gate = FrameGate::new(GateConfig::default());
        assert!(gate.admit(frame(100.0), 5.0).is_some());
        assert!(gate.admit(frame(1e6), 5.033).is_none(), "1e6 s ahead of the stream");
        for k in 2..30 {
            let f = 100.0 + k as f64 / 30.0;
            assert!(gate.admit(frame(f), 5.0 + k as f64 / 30.0).is_some(), "frame {k} after the jump");
        }
        assert_eq!(gate.drops(), DropCounts { time_jump: 1, ..DropCounts::default() });
        assert_eq!(gate.clock_resets(), 0);
        // Nor is staleness judged against it: a frame 150 ms late is still fresh.
        assert!(gate.admit(frame(101.0), 6.15).is_some());
    }

    /// The tracker's clock resets (restarted, 1000 s back): the first frame of
    /// the new clock is dropped, the ones that follow it consistently are
    /// admitted on the new base (staleness too is judged on it).
    #[test]
    fn a_clock_reset_rebases_the_stream() {
        let mut gate = FrameGate::new(GateConfig::default());
        for k in 0..10 {
            assert!(gate.admit(frame(1000.0 + k as f64 / 30.0), 5.0 + k as f64 / 30.0).is_some());
        }
        assert!(gate.admit(frame(0.5), 5.5).is_none(), "the first frame of the new clock");
        for k in 1..30 {
            let (t, at) = (0.5 + k as f64 / 30.0, 5.5 + k as f64 / 30.0);
            assert!(gate.admit(frame(t), at).is_some(), "frame {k} on the new clock");
        }
        // A small step back on the new base is out of order, as ever.
        assert!(gate.admit(frame(1.0), 6.6).is_none());
        assert_eq!(gate.drops(), DropCounts { time_jump: 1, out_of_order: 1, ..DropCounts::default() });
        assert_eq!(gate.clock_resets(), 1);
        // Staleness on the new base: 300 ms later than its fastest frame.
        assert!(gate.admit(frame(1.6), 6.6 + 0.3).is_none());
        assert_eq!(gate.drops().stale, 1);
    }

    /// Time may advance as much as the executor's clock did: a tracker that
    /// pauses (no hand in view for 5 s), or frames of the other hand in
    /// between, is no jump. A clock stepped forward past the limit (and
    /// frames that go on from there) re-bases, like a reset back.
    #[test]
    fn a_pause_is_no_jump_and_a_clock_stepped_forward_rebases() {
        let mut gate = FrameGate::new(GateConfig::default());
        assert!(gate.admit(frame(10.0), 1.0).is_some());
        assert!(gate.admit(frame(15.0), 6.0).is_some(), "5 s later on both clocks");
        assert!(gate.admit(LandmarkFrame { hand: Handedness::Left, ..frame(16.0) }, 7.0).is_none());
        assert!(gate.admit(frame(25.0), 16.0).is_some());
        // Up to the limit ahead of our clock: a burst from a buffer, not a jump.
        assert!(gate.admit(frame(26.9), 16.0).is_some());
        assert_eq!(gate.drops(), DropCounts { wrong_hand: 1, ..DropCounts::default() });
        // Stepped 1 h forward: the first frame is a jump, the next re-bases.
        assert!(gate.admit(frame(3626.5), 16.1).is_none());
        assert!(gate.admit(frame(3627.0), 16.6).is_some());
        assert!(gate.admit(frame(3627.5), 17.1).is_some());
        assert_eq!((gate.drops().time_jump, gate.clock_resets()), (1, 1));
        // A back step of exactly the limit is still out of order; more is a jump.
        assert!(gate.admit(frame(3625.5), 17.2).is_none());
        assert_eq!(gate.drops().out_of_order, 1);
        assert!(gate.admit(frame(3625.25), 17.2).is_none());
        assert_eq!(gate.drops().time_jump, 2);
    }

    /// Two stray lines that go on from each other re-base the stream onto
    /// them; the real frames after them re-base it back: a bad clock costs a
    /// few frames, never the rest of the stream.
    #[test]
    fn a_wrong_rebase_is_undone_by_the_real_frames() {
        let mut gate = FrameGate::new(GateConfig { max_time_jump_s: 0.5, ..GateConfig::default() });
        assert!(gate.admit(frame(100.0), 0.0).is_some());
        assert!(gate.admit(frame(9e5), 0.03).is_none());
        assert!(gate.admit(frame(9e5 + 0.03), 0.06).is_some(), "re-based on the strays");
        assert!(gate.admit(frame(100.1), 0.1).is_none());
        assert!(gate.admit(frame(100.13), 0.13).is_some(), "back on the real clock");
        assert!(gate.admit(frame(100.16), 0.16).is_some());
        assert_eq!((gate.drops().time_jump, gate.clock_resets()), (2, 2));
    }

    /// A line that is not UTF-8 is malformed (counted like any bad line).
    #[test]
    fn a_received_line_that_is_not_utf8_is_malformed() {
        let mut gate = FrameGate::new(GateConfig::default());
        let bytes = vec![b'{', 0xff, b'}'];
        let bad = std::str::from_utf8(&bytes).expect_err("not UTF-8");
        let at = std::time::Instant::now();
        assert!(gate.admit_received(&Received { line: Err(bad), at }, 0.0).is_none());
        assert!(gate.admit_received(&Received { line: Ok(frame(1.0).to_json()), at }, 0.0).is_some());
        assert_eq!(gate.drops(), DropCounts { malformed: 1, ..DropCounts::default() });
    }

    /// The replay's wait follows the same rule: due on the base's anchor when
    /// at most the limit newer than its last frame; at once otherwise; on the
    /// candidate's clock once there is one.
    #[test]
    fn the_replay_waits_by_the_timeline() {
        let mut line = Timeline::new(2.0);
        assert_eq!(line.due(10.0), None, "the first frame goes at once");
        line.commit(line.classify(10.0, 0.5), 10.0, 0.5);
        assert_eq!(line.due(11.5), Some(2.0));
        line.commit(line.classify(11.5, 2.0), 11.5, 2.0);
        assert_eq!(line.due(11.4), None, "a step back goes at once");
        assert_eq!(line.due(14.0), None, "past the limit: a jump, not waited for");
        assert_eq!(line.classify(14.0, 2.0), TimeStep::Jump);
        line.commit(TimeStep::Jump, 14.0, 2.0);
        assert_eq!(line.due(14.25), Some(2.25), "on the candidate's clock");
        assert_eq!(line.due(12.0), Some(2.5), "or still on the base's");
        assert_eq!(line.classify(14.25, 2.25), TimeStep::Rebased);
        line.commit(TimeStep::Rebased, 14.25, 2.25);
        assert_eq!(line.due(14.5), Some(2.5), "anchored at the new clock's first frame");
    }
}
