//! The operator as the servo loop's target source (`tacsushi-executor
//! teleop`): landmark lines from a [`LandmarkSource`] pass the
//! [`FrameGate`], are retargeted ([`operator_pose`], [`Calibration`]) and run
//! through the paper's filter ([`TeleopFilter`]); the servo loop samples the
//! filter's monotone Hermite interpolation on every tick and sends the result
//! through the same per-command guard, driver and recording as a policy
//! rollout.
//!
//! # The teleop clock (why the guard does not clip a teleop command)
//!
//! Teleop runs the per-command guard at the hand's own velocity limits (2
//! rad/s for J0, J3, J4 and THJ2; 4 for THJ1, THJ4, THJ5), not the policy
//! default of 1 rad/s, which the interpolation of 0.10 rad steps every 0.1 s
//! (at most 1.5 rad/s) would exceed; [`TeleopFilter::new`] refuses constants
//! whose bound exceeds any of those limits. The guard moves a command at most
//! `speed * min(dt, period)`, where `dt` is the wall time since the previous
//! command was sent. So the interpolation is sampled on a **teleop clock**
//! that advances by exactly that `min(dt, period)` on each tick: each tick's
//! change is at most `1.5 rad/s * min(dt, period)`, below the guard's `2
//! rad/s * min(dt, period)` whatever the servo jitter, and a stalled tick
//! cannot make the interpolation jump ahead. The curve's segments follow
//! each other on this clock without a gap (the velocity is continuous), so
//! the clock catches up with the wall clock only while the curve is idle (at
//! rest, nothing pending); it never runs ahead of it.
//!
//! Two cases fall outside this: a tick whose command is not sent (the guard
//! held it as colliding, or the driver refused it) leaves the guard's `dt`
//! behind the teleop clock, and at a servo rate below 30 Hz a tick's 1.5
//! rad/s times its period exceeds the guard's absolute 0.05 rad per
//! command. The guard then shortens the next command (counted in
//! `guard_clipped_ticks`): safe, and the motion's velocity is not continuous
//! there.
//!
//! # Updates
//!
//! An update is due when the segment in progress ends on the teleop clock
//! (every 0.1 s of it: at most 10 Hz). On that tick the newest admitted frame
//! is filtered and becomes the curve's newest knot, which starts the next
//! segment (towards the previous knot: one update behind). Without one (no
//! frame since the last update, the operator lost, a refused or degenerate
//! target) the curve settles instead: the next segment ends at the newest
//! knot at rest. The guard's `dt` is measured from when the previous command
//! was *sent*, a little less than a servo period, so on the wall clock the
//! updates come a little under 10 Hz, and slower when ticks stall (the
//! teleop clock then advances by one period only).
//!
//! # Losing the operator
//!
//! No admitted frame for `operator_timeout` holds the hand: no new update is
//! taken; the segment in progress runs to its end and the next one settles at
//! the newest knot (at most two segments, 0.2 s and 0.20 rad), so even the
//! stop is smooth. The hand stays there until a fresh frame arrives; from
//! rest, the first update starts a still segment (the one-update delay) and
//! the hand moves from the second. Each loss is counted and recorded
//! (`operator_lost`, `operator_back` events).

use std::time::{Duration, Instant};

use serde::Serialize;

use super::RunError;
use crate::hand::{ACTUATOR_COUNT, ActuatorVector};
use crate::teleop::filter::{TeleopFilter, TeleopFilterConfig, UpdateOutcome};
use crate::teleop::landmarks::{DropCounts, FrameGate, GateConfig, LandmarkFrame};
use crate::teleop::retarget::{Calibration, operator_pose};
use crate::teleop::source::{LandmarkSource, SourceSpec};

/// Everything teleop needs besides the [`super::RunConfig`].
#[derive(Debug, Clone)]
pub struct TeleopConfig {
    /// Where landmark lines come from.
    pub landmarks: SourceSpec,
    /// Actuator gains and offsets.
    pub calibration: Calibration,
    /// Which frames may be applied.
    pub gate: GateConfig,
    /// The paper's filter constants.
    pub filter: TeleopFilterConfig,
    /// No admitted frame for this long holds the hand.
    pub operator_timeout: Duration,
    /// Cameras of the episode recording: `(name, width, height)`.
    pub cameras: Vec<(String, u32, u32)>,
}

impl TeleopConfig {
    /// A config with the paper's constants and the shipped calibration.
    pub fn new(landmarks: SourceSpec, calibration: Calibration) -> Self {
        Self {
            landmarks,
            calibration,
            gate: GateConfig::default(),
            filter: TeleopFilterConfig::default(),
            operator_timeout: Duration::from_millis(300),
            cameras: vec![("workspace".into(), 128, 96)],
        }
    }

    /// The source as given on the command line (for the summary and the recording).
    pub fn landmarks_label(&self) -> String {
        match &self.landmarks {
            SourceSpec::Udp(addr) => format!("udp://{addr}"),
            SourceSpec::Stdin => "-".into(),
            SourceSpec::File(path) => path.display().to_string(),
        }
    }

    /// The run configuration's `teleop` block (recorded in the episode).
    pub fn to_json(&self) -> serde_json::Value {
        let f = &self.filter;
        serde_json::json!({
            "landmarks": self.landmarks_label(),
            "alpha": f.alpha,
            "max_step_rad": f.max_step_rad,
            "update_period_s": f.update_period_s,
            "interpolation": "monotone cubic Hermite (Fritsch-Carlson tangents), one update behind",
            "filter_collision_margin_m": f.collision_margin_m,
            "min_score": self.gate.min_score,
            "operator_hand": format!("{:?}", self.gate.hand).to_lowercase(),
            "max_frame_age_s": self.gate.max_age_s,
            "max_time_jump_s": self.gate.max_time_jump_s,
            "operator_timeout_s": self.operator_timeout.as_secs_f64(),
            "guard_rate": "the hand's velocity limits",
            "calibration": self.calibration.to_toml(),
        })
    }
}

/// What the operator source did over a run (in [`super::RunSummary::teleop`]).
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct TeleopSummary {
    /// The landmark source.
    pub landmarks: String,
    /// Lines received from the source.
    pub lines_received: u64,
    /// Frames the gate admitted.
    pub frames_admitted: u64,
    /// Frames dropped by the gate, by reason (never applied).
    pub drops: DropCounts,
    /// Times the tracker's clock was reset or stepped and the stream re-based
    /// on the new clock (its first frame is counted in `drops.time_jump`).
    pub clock_resets: u64,
    /// Lines dropped because the loop's queue was full.
    pub queue_overflow: u64,
    /// Admitted frames whose landmarks gave no pose (degenerate).
    pub retarget_failures: u64,
    /// Filter updates that gave the curve a new knot (at most 10 Hz).
    pub updates: u64,
    /// Filter updates refused because the filtered target self-collides.
    pub collision_refusals: u64,
    /// Times the operator was lost (no admitted frame for the timeout).
    pub operator_losses: u64,
    /// Servo ticks held without an operator (including before the first frame).
    pub operator_hold_ticks: u64,
    /// Servo ticks whose command the per-command guard had to shorten or
    /// clamp (0 while every tick's command is sent at 30 Hz or more; see the
    /// module docs).
    pub guard_clipped_ticks: u64,
}

impl TeleopSummary {
    /// All frames not applied: gate drops, queue overflow, retarget failures.
    pub fn dropped(&self) -> u64 {
        self.drops.total() + self.queue_overflow + self.retarget_failures
    }
}

/// One tick's answer of the operator source.
pub(super) struct TeleopTick {
    /// The command for this tick (before the per-command guard).
    pub target: ActuatorVector,
    /// True while the operator is absent (the hand holds).
    pub holding: bool,
    /// Events for the recording: `(kind, detail)`.
    pub events: Vec<(&'static str, String)>,
}

/// The running operator source of one teleop run.
pub(super) struct TeleopTargets {
    source: LandmarkSource,
    gate: FrameGate,
    calibration: Calibration,
    filter: TeleopFilter,
    timeout: Duration,
    /// The teleop clock (s since the loop started), see the module docs.
    clock: f64,
    /// The newest admitted frame not yet applied.
    latest: Option<LandmarkFrame>,
    /// Arrival of the newest admitted frame.
    last_fresh: Option<Instant>,
    lost: bool,
    stats: TeleopSummary,
}

impl TeleopTargets {
    /// Starts the landmark source; the filter starts at `start` (the hand's
    /// first command).
    pub fn start(config: &TeleopConfig, start: ActuatorVector) -> Result<Self, RunError> {
        let filter = TeleopFilter::new(config.filter, start).map_err(|e| RunError::Config(e.to_string()))?;
        if config.operator_timeout.is_zero() {
            return Err(RunError::Config("--operator-timeout must be above zero".into()));
        }
        let source = LandmarkSource::start_with(&config.landmarks, &config.gate).map_err(|e| RunError::Config(e.to_string()))?;
        Ok(Self {
            source,
            gate: FrameGate::new(config.gate),
            calibration: config.calibration.clone(),
            filter,
            timeout: config.operator_timeout,
            clock: 0.0,
            latest: None,
            last_fresh: None,
            lost: false,
            stats: TeleopSummary { landmarks: config.landmarks_label(), ..TeleopSummary::default() },
        })
    }

    /// Takes every line that arrived, through the gate (`t0`: the run clock's origin).
    pub fn poll(&mut self, t0: Instant) {
        while let Ok(received) = self.source.lines.try_recv() {
            self.stats.lines_received += 1;
            let arrival = if received.at >= t0 {
                received.at.duration_since(t0).as_secs_f64()
            } else {
                -t0.duration_since(received.at).as_secs_f64()
            };
            if let Some(frame) = self.gate.admit_received(&received, arrival) {
                self.stats.frames_admitted += 1;
                self.latest = Some(frame);
                self.last_fresh = Some(received.at);
            }
        }
    }

    fn operator_present(&self, now: Instant) -> bool {
        self.last_fresh.is_some_and(|t| now.saturating_duration_since(t) <= self.timeout)
    }

    /// The command for this tick. `wall_s`: seconds since the loop started;
    /// `dt_s`: the per-command guard's `min(dt, period)` for this tick.
    pub fn tick(&mut self, now: Instant, wall_s: f64, dt_s: f64) -> TeleopTick {
        let mut events = Vec::new();
        self.clock += dt_s;
        if self.filter.idle(self.clock) {
            self.clock = self.clock.max(wall_s);
        }
        let present = self.operator_present(now);
        if present && self.lost {
            self.lost = false;
            events.push(("operator_back", "fresh landmark frames again; following the operator".to_owned()));
        } else if !present && !self.lost && self.last_fresh.is_some() {
            self.lost = true;
            self.stats.operator_losses += 1;
            events.push(("operator_lost", format!("no landmark frame for {:?}; holding the hand", self.timeout)));
        }
        if !present {
            self.stats.operator_hold_ticks += 1;
        }
        // The segment in progress has ended: the next one starts on this
        // tick, from the newest frame or settling (see the module docs).
        if self.filter.ready(self.clock) {
            let before = self.filter.segment().start;
            let frame = if present { self.latest.take() } else { None };
            let settled = match frame {
                Some(frame) => match operator_pose(&frame.points, frame.hand) {
                    Ok(pose) => match self.filter.update(&self.calibration.apply(&pose), self.clock) {
                        UpdateOutcome::Moving(out) => {
                            self.stats.updates += 1;
                            let detail = serde_json::json!({
                                "clock_s": self.clock,
                                "frame_t": frame.t,
                                "target": out.to_vec(),
                                "segment_start_s": self.filter.segment().start,
                            });
                            events.push(("teleop_update", detail.to_string()));
                            None
                        }
                        // `update` has settled the curve.
                        UpdateOutcome::RefusedCollision => {
                            self.stats.collision_refusals += 1;
                            events.push(("teleop_collision", format!("frame t {}: the filtered target self-collides; holding", frame.t)));
                            Some("collision")
                        }
                        UpdateOutcome::NotDue => None,
                    },
                    // Degenerate landmarks (coinciding points): not applied, counted.
                    Err(_) => {
                        self.stats.retarget_failures += 1;
                        self.filter.settle(self.clock);
                        Some("degenerate frame")
                    }
                },
                None => {
                    self.filter.settle(self.clock);
                    Some(if present { "no new frame" } else { "operator lost" })
                }
            };
            // A settling segment started (not when the curve was idle already).
            if let Some(reason) = settled
                && self.filter.segment().start != before
            {
                let detail = serde_json::json!({ "clock_s": self.clock, "reason": reason, "segment_start_s": self.filter.segment().start });
                events.push(("teleop_settle", detail.to_string()));
            }
        }
        TeleopTick { target: self.filter.sample(self.clock), holding: !present, events }
    }

    /// Counts a tick whose sent `command` differs from the `target` asked
    /// (the guard shortened or clamped it).
    pub fn note_sent(&mut self, target: &ActuatorVector, command: &ActuatorVector) {
        if (0..ACTUATOR_COUNT).any(|a| (target[a] - command[a]).abs() > 1e-9) {
            self.stats.guard_clipped_ticks += 1;
        }
    }

    /// The source has ended (a file or stdin), its last frame is older than
    /// the operator timeout, and the interpolation is idle (at rest at its
    /// newest knot): nothing more will move the hand.
    pub fn finished(&self, now: Instant) -> bool {
        self.source.is_finished() && !self.operator_present(now) && self.filter.idle(self.clock)
    }

    /// Frames applied so far (for progress lines).
    pub fn updates(&self) -> u64 {
        self.stats.updates
    }

    /// True while the operator is tracked (for progress lines).
    pub fn tracking(&self) -> bool {
        !self.lost && self.last_fresh.is_some()
    }

    /// The run's counts.
    pub fn summary(&self) -> TeleopSummary {
        TeleopSummary {
            drops: self.gate.drops(),
            clock_resets: self.gate.clock_resets(),
            queue_overflow: self.source.overflow.load(std::sync::atomic::Ordering::Relaxed),
            ..self.stats.clone()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hand::Actuator;
    use crate::teleop::landmarks::Handedness;
    use crate::teleop::retarget::{OperatorPose, synthetic_hand};

    /// Index and middle closing: far from the open start, so the filter
    /// keeps moving for as long as it gets frames.
    const CLOSED: OperatorPose =
        OperatorPose { fingers: [[0.0, 0.8, 0.7, 0.5], [0.0, 0.8, 0.7, 0.5], [0.0; 4]], thumb: [0.6, 0.1, 0.0, 0.0] };

    /// Ten frames (every 3 ticks), silence until the operator is lost and
    /// 30 ticks more, ten frames again: the silence holds the hand (after the
    /// curve settles), counts one loss, and the operator's return moves it
    /// again. Every condition is checked on the tick it decides, from the
    /// state the tick saw (frame arrivals, the teleop clock), not against
    /// wall-clock windows: a loaded machine delays ticks and frames, and the
    /// test must not depend on by how much. The frames come over UDP from
    /// this thread, so the loss is waited for, not assumed from a gap in a
    /// file replayed by another thread.
    #[test]
    fn losing_the_operator_holds_the_hand_until_frames_return() {
        let probe = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
        let addr = probe.local_addr().expect("addr");
        drop(probe);
        let mut config = TeleopConfig::new(SourceSpec::Udp(addr), Calibration::default_for_lite().expect("shipped"));
        // Staleness is the gate's (tested there); a UDP thread starved on a
        // loaded machine must not make this test's frames stale.
        config.gate.max_age_s = 60.0;
        let timeout = config.operator_timeout;
        let mut targets = TeleopTargets::start(&config, [0.0; ACTUATOR_COUNT]).expect("start");
        let tx = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
        let t0 = Instant::now();
        // The frames' own clock is this thread's: never stale at the gate,
        // however late a frame goes out.
        let send = |sent: &mut u32| {
            let frame =
                LandmarkFrame { t: t0.elapsed().as_secs_f64(), hand: Handedness::Right, score: 0.9, points: synthetic_hand(&CLOSED) };
            tx.send_to(frame.to_json().as_bytes(), addr).expect("send");
            *sent += 1;
        };
        let dt = 0.01;
        let (mut sent, mut log) = (0u32, Vec::new());
        let (mut lost_tick, mut back_tick): (Option<usize>, Option<usize>) = (None, None);
        let mut arrival_before_loss = None;
        let mut tick = 0usize;
        loop {
            // Bounded: at 10 ms a tick this ends after about 1.5 s.
            assert!(tick < 3000, "no end after {tick} ticks: lost {lost_tick:?}, back {back_tick:?}, {sent} sent");
            let due = t0 + Duration::from_millis(10 * tick as u64);
            std::thread::sleep(due.saturating_duration_since(Instant::now()));
            // The second batch once the hand has held for a while: 30 ticks
            // after the loss, past the end of the settling (two segments).
            let second_batch = lost_tick.is_some_and(|l| tick >= l + 30);
            if tick.is_multiple_of(3) && (sent < 10 || (second_batch && sent < 20)) {
                send(&mut sent);
            }
            targets.poll(t0);
            let now = Instant::now();
            // What this tick must do, from the state it starts from.
            let present = targets.operator_present(now);
            let due = targets.filter.ready(targets.clock + dt);
            let pending = targets.latest.is_some();
            let (was_lost, arrival) = (targets.lost, targets.last_fresh);
            let took_before = targets.stats.updates + targets.stats.collision_refusals + targets.stats.retarget_failures;
            let step = targets.tick(now, now.duration_since(t0).as_secs_f64(), dt);
            let took = targets.stats.updates + targets.stats.collision_refusals + targets.stats.retarget_failures > took_before;
            // A frame is applied exactly when the operator is present, one
            // waits, and the segment in progress has ended: never faster than
            // 10 Hz on the teleop clock, never idle while there is a frame to take.
            assert_eq!(took, present && due && pending, "tick {tick}: present {present}, update due {due}, frame waiting {pending}");
            let kinds: Vec<&str> = step.events.iter().map(|(k, _)| *k).collect();
            // Lost on the first tick more than the timeout after the last
            // frame's arrival; back on the first tick after a frame arrived.
            let absent_for = arrival.map(|a| now.saturating_duration_since(a));
            let lost_now = kinds.contains(&"operator_lost");
            assert_eq!(lost_now, !was_lost && absent_for.is_some_and(|d| d > timeout), "tick {tick}: absent for {absent_for:?}");
            if lost_now {
                assert!(lost_tick.is_none(), "tick {tick}: lost twice");
                lost_tick = Some(tick);
                arrival_before_loss = arrival;
            }
            if kinds.contains(&"operator_back") {
                assert!(was_lost && arrival > arrival_before_loss, "tick {tick}: back without a new frame");
                back_tick.get_or_insert(tick);
            }
            assert_eq!(step.holding, !present, "tick {tick}");
            log.push((step.target[Actuator::FFJ0.index()], step.holding));
            // Ends once the second batch is in and has had time to move the
            // hand: its first frame is applied on the tick it is back (idle)
            // and starts a still segment (one update behind), and a segment
            // lasts 10 or 11 ticks of 10 ms on the teleop clock.
            if back_tick.is_some_and(|b| tick > b + 40) && sent == 20 {
                break;
            }
            tick += 1;
        }
        let s = targets.summary();
        assert_eq!(s.operator_losses, 1, "{s:?}");
        assert_eq!((s.collision_refusals, s.retarget_failures), (0, 0), "{s:?}");
        let (lost, back) = (lost_tick.expect("lost"), back_tick.expect("back"));
        assert!(log[lost..back].iter().all(|(_, h)| *h), "held from the loss until the return");
        // Held: from the end of the settling (the segment in progress and
        // one more, at most 2 x 11 ticks of 10 ms on the teleop clock; it
        // began at the first due update without a frame, at or before the
        // loss) until the frames return, FFJ0 does not move.
        let still: Vec<f64> = log.get(lost + 22..back).unwrap_or_default().iter().map(|(v, _)| *v).collect();
        assert!(!still.is_empty() && still.iter().all(|v| *v == still[0]), "{still:?}");
        let after = log.last().map(|(v, _)| *v).expect("ticks");
        assert!(after > still[0] + 0.05, "moved again after the operator returned: {} -> {after}", still[0]);
        // At least one update in each batch; at most one per 10 ticks and one per frame.
        assert!(s.updates >= 2 && s.updates <= (log.len() as u64).div_ceil(10) && s.updates <= 20, "{s:?} in {} ticks", log.len());
        assert_eq!(s.frames_admitted, 20);
    }

    /// The operator closes index and middle at a constant speed (FFJ0 0.4
    /// rad/s) from `MOVE_FROM` for 3 s, frames at 30 Hz, then holds still.
    const MOVE_FROM: f64 = 0.2;
    const MOVE_FOR: f64 = 3.0;

    fn steady_pose(t: f64) -> OperatorPose {
        let b = ((t - MOVE_FROM) / MOVE_FOR).clamp(0.0, 1.0);
        let open = crate::teleop::retarget::REFERENCE_OPEN;
        OperatorPose {
            fingers: std::array::from_fn(|f| std::array::from_fn(|k| open.fingers[f][k] + b * (CLOSED.fingers[f][k] - open.fingers[f][k]))),
            thumb: open.thumb,
        }
    }

    /// Runs the operator source tick by tick on a simulated clock (no wall
    /// time: ticks every 10 ms, each sent 10 us less than a period after the
    /// previous one, as the servo loop measures), every command through the
    /// guard at the hand's velocity limits as in the servo loop. Returns the
    /// sent commands, one a tick, and the source's summary.
    fn follow_steady_operator(ticks: usize) -> (Vec<ActuatorVector>, TeleopSummary) {
        let probe = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
        let addr = probe.local_addr().expect("addr");
        drop(probe);
        let config = TeleopConfig::new(SourceSpec::Udp(addr), Calibration::default_for_lite().expect("shipped"));
        let start = config.calibration.apply(&steady_pose(0.0));
        let mut targets = TeleopTargets::start(&config, start).expect("start");
        let guard =
            crate::guard::CommandFilter::new(crate::guard::fastest_velocity(), 0.001, crate::hand::actuator_limits()).expect("guard");
        let (period, dt) = (Duration::from_millis(10), Duration::from_micros(9990));
        let t0 = Instant::now();
        let mut command = start;
        let mut sent = vec![command];
        let mut next_frame = 0usize;
        for k in 1..ticks {
            let wall = k as f64 * 0.01;
            let now = t0 + period * k as u32;
            // Frames at 30 Hz on the tracker's clock, taken as they arrive.
            while next_frame as f64 / 30.0 <= wall {
                let t = next_frame as f64 / 30.0;
                targets.latest =
                    Some(LandmarkFrame { t: 1000.0 + t, hand: Handedness::Right, score: 0.95, points: synthetic_hand(&steady_pose(t)) });
                targets.last_fresh = Some(now);
                next_frame += 1;
            }
            let step = targets.tick(now, wall, dt.as_secs_f64());
            match targets_guard_next(&guard, &command, &step.target, dt, period) {
                Some(c) => {
                    targets.note_sent(&step.target, &c);
                    command = c;
                }
                None => panic!("tick {k}: the guard held a teleop command"),
            }
            sent.push(command);
        }
        (sent, targets.summary())
    }

    fn targets_guard_next(
        guard: &crate::guard::CommandFilter,
        prev: &ActuatorVector,
        target: &ActuatorVector,
        dt: Duration,
        period: Duration,
    ) -> Option<ActuatorVector> {
        match guard.next(prev, target, dt, period) {
            crate::guard::CommandDecision::Send(c) => Some(c),
            crate::guard::CommandDecision::Hold { .. } => None,
        }
    }

    /// Issue 25: an operator moving at constant speed is followed at a
    /// steady speed, not stop-and-go. The executed speed (L2 over the 13
    /// actuators, per 10 ms tick) from 1 s after the operator starts (the
    /// low-pass's start-up: 0.7^9 = 4 % left after 9 updates) until the
    /// operator stops never falls below 70 % of its median.
    #[test]
    fn a_steady_operator_is_followed_at_a_steady_speed() {
        let (sent, summary) = follow_steady_operator(450);
        assert_eq!((summary.collision_refusals, summary.retarget_failures, summary.guard_clipped_ticks), (0, 0, 0), "{summary:?}");
        let speed: Vec<f64> =
            sent.windows(2).map(|w| (0..ACTUATOR_COUNT).map(|a| (w[1][a] - w[0][a]).powi(2)).sum::<f64>().sqrt() / 0.01).collect();
        // speed[i] is the move of tick i + 1 (wall time (i + 1) * 10 ms).
        let window: Vec<f64> =
            (((MOVE_FROM + 1.0) / 0.01) as usize..((MOVE_FROM + MOVE_FOR) / 0.01) as usize).map(|i| speed[i - 1]).collect();
        let mut sorted = window.clone();
        sorted.sort_by(f64::total_cmp);
        let median = sorted[sorted.len() / 2];
        let min = sorted[0];
        eprintln!(
            "steady operator: {} ticks, executed speed median {median:.4} rad/s, min {min:.4} rad/s ({:.1} % of the median), {} updates",
            window.len(),
            100.0 * min / median,
            summary.updates
        );
        // The operator's own speed (L2 of the retargeted targets' rate).
        let calibration = Calibration::default_for_lite().expect("shipped");
        let (a, b) = (calibration.apply(&steady_pose(MOVE_FROM)), calibration.apply(&steady_pose(MOVE_FROM + MOVE_FOR)));
        let operator = (0..ACTUATOR_COUNT).map(|i| (b[i] - a[i]).powi(2)).sum::<f64>().sqrt() / MOVE_FOR;
        assert!((median - operator).abs() < 0.15 * operator, "median {median} vs the operator's {operator} rad/s");
        assert!(min >= 0.7 * median, "the executed speed fell to {min} rad/s, {:.1} % of its median {median}", 100.0 * min / median);
    }

    #[test]
    fn the_guard_cap_is_the_hands_fastest_velocity_limit() {
        assert_eq!(crate::guard::fastest_velocity(), 4.0);
        let mut summary = TeleopSummary::default();
        summary.drops.stale = 2;
        summary.queue_overflow = 1;
        assert_eq!(summary.dropped(), 3);
    }
}
