//! Teleoperation end to end (issue #13): the shipped synthetic demonstration
//! (`executor/teleop/rice_ball_grasp.jsonl`) drives the simulated hand
//! through the same servo loop, guard and recording as a policy rollout.
//! Every executed command is checked here against the paper's filter with
//! its constants written out (alpha 0.30, 0.10 rad per update, at most
//! 10 Hz, the monotone cubic Hermite interpolation one update behind,
//! within limits, collision-free), the rice
//! ball must be touched on at least three tips, and the recording must be a
//! valid `teleop` episode. A second test runs the documented command line.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use prost::Message as _;
use tacsushi_executor::control::{self, RunConfig, RunSummary, TeleopConfig};
use tacsushi_executor::driver::{Camera, HandDriver};
use tacsushi_executor::hand::{Actuator, CollisionModel};
use tacsushi_executor::record::{self, pb};
use tacsushi_executor::sim::{CameraView, SimConfig, SimHand};
use tacsushi_executor::teleop::landmarks::LandmarkFrame;
use tacsushi_executor::teleop::retarget::{Calibration, operator_pose};
use tacsushi_executor::teleop::source::SourceSpec;
use tacsushi_tests::{CommandLog, LoggingHand, executor_bin, workspace};

/// The paper's constants, written out (not read from the filter's config).
const ALPHA: f64 = 0.30;
const MAX_STEP: f64 = 0.10;
const UPDATE_PERIOD: f64 = 0.1;
const SERVO_PERIOD: f64 = 0.01;

fn shipped() -> PathBuf {
    workspace().join("executor/teleop/rice_ball_grasp.jsonl")
}

/// Fritsch-Carlson tangent at a knot between the slopes `before` and
/// `after`, written out: zero at an extremum or a flat side, else their
/// mean, at most three times the smaller.
fn tangent(before: f64, after: f64) -> f64 {
    if before * after <= 0.0 {
        return 0.0;
    }
    let mean = 0.5 * (before + after);
    let cap = 3.0 * before.abs().min(after.abs());
    mean.signum() * mean.abs().min(cap)
}

/// One segment of the teleop curve, rebuilt by the test.
#[derive(Debug, Clone, Copy)]
struct Segment {
    start: f64,
    from: [f64; 13],
    to: [f64; 13],
    m_from: [f64; 13],
    m_to: [f64; 13],
    /// Starts when the previous one ends (not after a rest).
    chained: bool,
}

impl Segment {
    fn is_still(&self) -> bool {
        self.from == self.to
    }

    /// The cubic Hermite in its textbook basis at `tau` in [0, 1].
    fn at(&self, tau: f64) -> [f64; 13] {
        let (t2, t3) = (tau * tau, tau * tau * tau);
        let h00 = 2.0 * t3 - 3.0 * t2 + 1.0;
        let h10 = t3 - 2.0 * t2 + tau;
        let h01 = -2.0 * t3 + 3.0 * t2;
        let h11 = t3 - t2;
        std::array::from_fn(|a| {
            h00 * self.from[a] + h10 * UPDATE_PERIOD * self.m_from[a] + h01 * self.to[a] + h11 * UPDATE_PERIOD * self.m_to[a]
        })
    }
}

/// Where `q` lies on `seg`: `Some(Some(tau))` on a moving segment,
/// `Some(None)` at a still segment's knot, `None` off it. Each actuator's
/// curve is monotone, so their sum signed by direction is too: bisection.
fn on_segment(seg: &Segment, q: &[f64; 13]) -> Option<Option<f64>> {
    let close = |x: &[f64; 13]| (0..13).all(|a| (x[a] - q[a]).abs() < 1e-9);
    if seg.is_still() {
        return close(&seg.from).then_some(None);
    }
    let direction = |a: usize| match seg.to[a].partial_cmp(&seg.from[a]) {
        Some(std::cmp::Ordering::Greater) => 1.0,
        Some(std::cmp::Ordering::Less) => -1.0,
        _ => 0.0,
    };
    let signed = |x: &[f64; 13]| (0..13).map(|a| direction(a) * (x[a] - seg.from[a])).sum::<f64>();
    let want = signed(q);
    let (mut lo, mut hi) = (0.0f64, 1.0f64);
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if signed(&seg.at(mid)) < want { lo = mid } else { hi = mid }
    }
    let tau = 0.5 * (lo + hi);
    close(&seg.at(tau)).then_some(Some(tau))
}

/// `(event time s, kind, detail)` of an `/executor/event`.
type EventRow = (f64, String, String);

/// `(frame time s, [ff, mf, rf, th])`: the largest taxel per tip of a frame.
type TactileRow = (f64, [f32; 4]);

/// Every `/executor/event` and every frame's per-tip tactile maxima.
fn read_episode(path: &Path) -> (Vec<EventRow>, Vec<TactileRow>) {
    let bytes = std::fs::read(path).expect("episode");
    let mut events = Vec::new();
    let mut tactile = Vec::new();
    let mut start = None;
    for m in mcap::MessageStream::new(&bytes).expect("mcap") {
        let m = m.expect("message");
        let t0 = *start.get_or_insert(m.log_time);
        let t = m.log_time.saturating_sub(t0) as f64 * 1e-9;
        match m.channel.topic.as_str() {
            "/executor/event" => {
                let v: serde_json::Value = serde_json::from_slice(&m.data).expect("event json");
                events.push((t, v["kind"].as_str().unwrap_or_default().to_owned(), v["detail"].as_str().unwrap_or_default().to_owned()));
            }
            "/hand/tactile" => {
                let f = pb::tacsushi::Tactile::decode(m.data.as_ref()).expect("tactile");
                tactile.push((f.frame as f64 / 30.0, [f.ff, f.mf, f.rf, f.th]));
            }
            _ => {}
        }
    }
    (events, tactile)
}

/// Checks the rice ball was touched: each tip's largest taxel over the
/// demonstration against the same tip while the hand is open and free (the
/// first 0.8 s, frame 0 included): the noise floor. Returns the number of tips
/// touched, the floors and the maxima.
fn tips_touched(tactile: &[TactileRow]) -> (usize, [f32; 4], [f32; 4]) {
    let mut floor = [0.0f32; 4];
    let mut held = [0.0f32; 4];
    for (t, tips) in tactile {
        for k in 0..4 {
            if *t < 0.8 {
                floor[k] = floor[k].max(tips[k]);
            }
            held[k] = held[k].max(tips[k]);
        }
    }
    // Above the noise: three times the open hand's largest reading, and above
    // the sim's noise bound (3 counts per axis, sqrt(3) * 3 per taxel) with margin.
    let touched = (0..4).filter(|&k| held[k] > (3.0 * floor[k]).max(3.0 * 3.0 * 3f32.sqrt())).count();
    (touched, floor, held)
}

#[test]
fn the_shipped_demonstration_follows_the_papers_filter_touches_the_ball_and_records_a_teleop_episode() {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("ep.mcap");
    let log: CommandLog = Arc::default();
    let hand = SimHand::new(SimConfig::default()).expect("sim hand");
    let camera: Box<dyn Camera> = Box::new(hand.camera(CameraView::top()));
    let driver: Box<dyn HandDriver> = Box::new(LoggingHand { inner: hand, log: log.clone() });
    let calibration = Calibration::default_for_lite().expect("the shipped calibration");
    let teleop = TeleopConfig::new(SourceSpec::File(shipped()), calibration.clone());
    let config =
        RunConfig { record: Some(path.clone()), task: "rice_ball".into(), duration: Duration::from_secs(30), ..RunConfig::default() };
    let s: RunSummary = control::run_teleop(config, teleop, driver, camera, Arc::new(AtomicBool::new(false)), None).expect("teleop runs");
    eprintln!("{}", s.human());
    let t = s.teleop.clone().expect("a teleop summary");

    // The run: every bad line of the shipped file counted, not applied; it
    // ended with the file (8 s), not at the 30 s duration.
    assert_eq!(s.mode, "teleop");
    assert_eq!(s.stopped_because, None);
    assert_eq!(s.failure(), None);
    assert_eq!((t.drops.malformed, t.drops.low_confidence, t.drops.out_of_order, t.drops.wrong_hand), (1, 1, 1, 0), "{t:?}");
    assert_eq!(t.lines_received, 244);
    assert!(s.duration_s < 13.0, "{}", s.duration_s);
    assert_eq!((t.collision_refusals, t.retarget_failures), (0, 0), "{t:?}");
    // The guard never had to clip a teleop command (the rate conflict, resolved).
    assert_eq!(t.guard_clipped_ticks, 0, "{t:?}");
    assert_eq!(s.interventions.total(), 0, "{:?}", s.interventions);

    // The filter's updates, from the recording.
    let (events, tactile) = read_episode(&path);
    let frames: BTreeMap<u64, LandmarkFrame> = std::fs::read_to_string(shipped())
        .expect("shipped file")
        .lines()
        .filter_map(|l| LandmarkFrame::parse(l).ok())
        .map(|f| ((f.t * 1e6).round() as u64, f))
        .collect();
    // Each update (its decision on the teleop clock, the start of the
    // segment it began, its target, the frame's raw target), and the start
    // of every segment of the curve: one per update, one per settle (no new
    // knot when one was due), in order.
    let mut updates: Vec<(f64, f64, [f64; 13], [f64; 13])> = Vec::new();
    let mut starts: Vec<(f64, Option<usize>)> = Vec::new();
    for (_, kind, detail) in &events {
        let v = || serde_json::from_str::<serde_json::Value>(detail).expect("event detail");
        match kind.as_str() {
            "teleop_update" => {
                let v = v();
                let target: Vec<f64> = v["target"].as_array().expect("target").iter().map(|x| x.as_f64().expect("number")).collect();
                let frame_t = v["frame_t"].as_f64().expect("frame_t");
                let frame = &frames[&((frame_t * 1e6).round() as u64)];
                let raw = calibration.apply(&operator_pose(&frame.points, frame.hand).expect("pose"));
                let segment_start = v["segment_start_s"].as_f64().expect("segment_start_s");
                starts.push((segment_start, Some(updates.len())));
                updates.push((v["clock_s"].as_f64().expect("clock"), segment_start, target.try_into().expect("13 targets"), raw));
            }
            "teleop_settle" => {
                let v = v();
                let (clock, segment_start) = (v["clock_s"].as_f64().expect("clock"), v["segment_start_s"].as_f64().expect("start"));
                assert!(segment_start <= clock + 1e-9 && clock < segment_start + SERVO_PERIOD + 1e-9, "settle at {clock}: {v}");
                starts.push((segment_start, None));
            }
            _ => {}
        }
    }
    assert_eq!(updates.len() as u64, t.updates);
    // About 80 at 100 Hz on an idle machine; fewer when servo ticks stall
    // (the teleop clock then advances by at most one period per tick).
    assert!(updates.len() >= 30, "{} updates in 8 s", updates.len());

    let commands = log.lock().expect("log").clone();
    let start = commands[0].1;
    let limits: Vec<_> = Actuator::ALL.iter().map(|a| a.limits()).collect();
    let model = CollisionModel::new();
    // Each update, recomputed by hand: clip, low-pass 0.30, step limit 0.10;
    // at most 10 Hz; within limits; collision-free over the J1/J2 interval.
    let (mut smoothed, mut out) = (start, start);
    for (k, (clock, segment_start, target, raw)) in updates.iter().enumerate() {
        // Decided on the tick its segment began (teleop clock, exact): never
        // before the segment in progress ended, at most one tick after.
        assert!(
            *segment_start <= clock + 1e-9 && *clock < segment_start + SERVO_PERIOD + 1e-9,
            "update {k} at {clock}: its segment starts at {segment_start}"
        );
        for a in 0..13 {
            let clipped = raw[a].clamp(limits[a].lower, limits[a].upper);
            smoothed[a] += ALPHA * (clipped - smoothed[a]);
            out[a] += (smoothed[a] - out[a]).clamp(-MAX_STEP, MAX_STEP);
            assert!(
                (target[a] - out[a]).abs() < 1e-9,
                "update {k}, {}: {} vs hand-computed {}",
                Actuator::ALL[a].name(),
                target[a],
                out[a]
            );
            assert!(limits[a].contains(target[a]), "update {k}: {} outside its limits", Actuator::ALL[a].name());
        }
        assert_eq!(model.collides_actuators(target, 0.001).ok(), Some(false), "update {k} collides");
    }
    // At most 10 Hz on the teleop clock (exact): each segment, and so each
    // update, starts at least one update period after the previous one. In
    // real time, from the commands, below.
    for (k, w) in starts.windows(2).enumerate() {
        assert!(w[1].0 - w[0].0 >= UPDATE_PERIOD - 1e-9, "segment {}: {} after {}: faster than 10 Hz", k + 1, w[1].0, w[0].0);
    }

    // The curve, rebuilt by hand from the knots (the start, each update's
    // target; a settle repeats the newest knot): segment k runs from knot k
    // to knot k + 1 (one update behind the newest), tangents from the
    // neighbouring slopes (Fritsch-Carlson, written out above), chained to
    // the previous segment unless that one was idle (at rest, nothing
    // pending: the next then starts when its update comes).
    let segments: Vec<Segment> = {
        let (mut b, mut c, mut m_b) = (start, start, [0.0; 13]);
        let mut segments: Vec<Segment> = Vec::new();
        for (k, (segment_start, update)) in starts.iter().enumerate() {
            let d = update.map_or(c, |u| updates[u].2);
            let idle = segments.last().is_none_or(Segment::is_still) && b == c;
            let m_c: [f64; 13] = std::array::from_fn(|a| tangent((c[a] - b[a]) / UPDATE_PERIOD, (d[a] - c[a]) / UPDATE_PERIOD));
            if let Some(prev) = segments.last()
                && !idle
            {
                assert!(
                    (segment_start - (prev.start + UPDATE_PERIOD)).abs() < 1e-9,
                    "segment {k} at {segment_start} is not chained to {}",
                    prev.start
                );
            }
            segments.push(Segment { start: *segment_start, from: b, to: c, m_from: m_b, m_to: m_c, chained: !idle });
            (b, c, m_b) = (c, d, m_c);
        }
        segments
    };
    let moving = |k: usize| !segments[k].is_still();
    // Every executed command: on the curve (so velocity is continuous and,
    // per actuator, between the segment's two knots: at most 0.10 rad per
    // update), never ahead of real time along it (the curve's time advances
    // at most one servo period a tick), within the hand's velocity limits
    // for the wall time since the previous command, within limits, clear of
    // self-collision. The min-jerk curve of earlier versions fails the curve
    // check (it reaches each update's target one update earlier, at rest);
    // a linear interpolation fails it too.
    let mut seg = 0usize;
    let (mut prev_seg, mut prev_tau): (usize, Option<f64>) = (0, None);
    let mut checked = 0;
    // For the real-time spacing of the segments: per moving segment k, the
    // first command seen on it (sent at or after the tick it began on) and
    // the last command strictly inside it.
    let mut first_seen: Vec<Option<usize>> = vec![None; segments.len()];
    let mut last_inside: Vec<Option<usize>> = vec![None; segments.len()];
    let mut ticks_checked = 0;
    for (i, w) in commands.windows(2).enumerate() {
        let ((t_prev, q_prev), (t_now, q)) = (w[0], w[1]);
        let dt = (t_now - t_prev).as_secs_f64().min(SERVO_PERIOD);
        for a in 0..13 {
            let v = Actuator::ALL[a].velocity_limit();
            assert!(
                (q[a] - q_prev[a]).abs() <= v * dt + 1e-9,
                "command {i}: {} moved {} in {dt} s",
                Actuator::ALL[a].name(),
                q[a] - q_prev[a]
            );
            assert!(limits[a].contains(q[a]));
        }
        assert_eq!(model.collides_actuators(&q, 0.001).ok(), Some(false), "command {i} collides");
        // Which segment: the current one (never backwards along it), or a
        // later one: the next, past still segments that earlier commands
        // executed at their knot.
        let here = on_segment(&segments[seg], &q).filter(|tau| match (tau, prev_tau) {
            (Some(tau), Some(prev)) => *tau >= prev - 1e-6,
            _ => true,
        });
        let (tau, continuous) = match here {
            Some(tau) => (tau, true),
            None => {
                let mut j = seg + 1;
                let found = loop {
                    assert!(j < segments.len(), "command {i} is on no segment after segment {seg}: {q:?}");
                    if let Some(tau) = on_segment(&segments[j], &q) {
                        break tau;
                    }
                    assert!(!moving(j), "command {i} is not on segment {j} of the curve: {q:?}");
                    j += 1;
                };
                // The curve's time is comparable across one chained step
                // between two moving segments (not past a still one, whose
                // time a command at its knot does not tell).
                let continuous = j == seg + 1 && segments[j].chained && moving(seg);
                seg = j;
                (found, continuous)
            }
        };
        if let (Some(tau), Some(prev), true) = (tau, prev_tau, continuous) {
            // The previous command was on this segment or the one before.
            let advance = segments[seg].start + tau * UPDATE_PERIOD - (segments[prev_seg].start + prev * UPDATE_PERIOD);
            assert!(
                (-1e-9..=SERVO_PERIOD + 1e-4 * UPDATE_PERIOD).contains(&advance),
                "command {i}: the curve advanced {advance} s in one tick (segment {seg})"
            );
            ticks_checked += 1;
        }
        if let Some(tau) = tau {
            if tau > 1e-6 {
                first_seen[seg].get_or_insert(i + 1);
            }
            if (1e-6..=1.0 - 1e-6).contains(&tau) {
                last_inside[seg] = Some(i + 1);
            }
            assert!(
                (0..13).all(|a| q[a] >= segments[seg].from[a].min(segments[seg].to[a]) - 1e-12
                    && q[a] <= segments[seg].from[a].max(segments[seg].to[a]) + 1e-12),
                "command {i} leaves the interval between the knots of segment {seg}"
            );
        }
        (prev_seg, prev_tau) = (seg, tau);
        checked += 1;
    }
    let last_moving = (0..segments.len()).rev().find(|&k| moving(k)).expect("the hand moved");
    assert!(seg >= last_moving, "only {seg} of {} segments executed", segments.len());
    // Every command the hand got was checked (one a tick, and those before
    // and after the loop).
    assert_eq!(checked + 1, commands.len(), "{checked} commands checked");
    assert!(commands.len() as u64 >= s.ticks, "{} commands in {} ticks", commands.len(), s.ticks);
    // Not a vacuous check: each segment lasts at least 10 ticks (the teleop
    // clock advances at most one servo period a tick), so at least 10
    // commands were checked per segment, however fast or loaded the machine
    // (a count in the 8 s, such as 600, is a claim on its speed instead);
    // and the per-tick advance was checked on most ticks.
    assert!(checked >= 10 * segments.len(), "{checked} commands checked for {} segments", segments.len());
    assert!(2 * ticks_checked >= checked, "the advance was checked on {ticks_checked} of {checked} ticks");
    // At most 10 Hz in real time as well. Segment k + 1 begins at least 0.1
    // s of the guard's wall-clock time steps after segment k. Bounded from the
    // command log without a margin for how late a thread ran: command
    // `first_seen[k + 1]` was sent at or after the tick segment k + 1 began
    // on, command `last_inside[k - 1]` before the tick segment k began on
    // (the teleop clock had not reached segment k's start), and between them
    // the teleop clock advanced by more than one period (all of segment k)
    // with no catch-up (none while the curve moves), by at most the wall time.
    let (mut spaced, mut eligible, mut closest) = (0, 0, f64::INFINITY);
    for k in 1..segments.len().saturating_sub(1) {
        if !(moving(k - 1) && moving(k) && moving(k + 1) && segments[k].chained && segments[k + 1].chained) {
            continue;
        }
        eligible += 1;
        let (Some(later), Some(earlier)) = (first_seen[k + 1], last_inside[k - 1]) else { continue };
        let gap = commands[later].0.duration_since(commands[earlier].0).as_secs_f64();
        assert!(gap >= UPDATE_PERIOD - 1e-9, "segments {k} and {}: at most {gap} s apart in real time: faster than 10 Hz", k + 1);
        spaced += 1;
        closest = closest.min(gap);
    }
    eprintln!(
        "{} segments ({} moving), real-time spacing checked for {spaced} of {eligible} between moving segments, closest {closest:.4} s; per-tick advance on {ticks_checked} of {checked} ticks",
        segments.len(),
        (0..segments.len()).filter(|&k| moving(k)).count()
    );
    assert_eq!(spaced, eligible, "real-time spacing checked for {spaced} of {eligible} segments");
    assert!(2 * eligible >= segments.len(), "{eligible} of {} segments between moving ones", segments.len());

    // The rice ball was touched: tactile above the noise on at least three tips.
    if std::env::var_os("TELEOP_DUMP").is_some() {
        for (t, tips) in tactile.iter().step_by(5) {
            eprintln!("{t:.2} {tips:?}");
        }
    }
    let (touched, floor, held) = tips_touched(&tactile);
    eprintln!("tactile: open-hand floor {floor:?}, held {held:?}");
    assert!(touched >= 3, "touched {touched} tips: open {floor:?}, held {held:?}");

    // A valid teleop episode: task, policy, outcome; 30 Hz frames on every topic.
    let info = record::inspect(&path).expect("inspect");
    assert!(info.complete);
    let ep = &info.metadata[record::EPISODE_METADATA];
    assert_eq!(ep["format"], record::EPISODE_FORMAT);
    assert_eq!((ep["task"].as_str(), ep["policy"].as_str(), ep["model_id"].as_str()), ("rice_ball", "teleop", "teleop"));
    assert_eq!(ep["outcome"], "unlabelled");
    let stats = s.recording.clone().expect("recording stats");
    let frames = stats.frames;
    // Every 30 Hz frame of the run is written or counted as lost: a loaded
    // machine may starve the recorder's writer (it runs behind everything,
    // and drops rather than delay a tick), so the written count alone is not
    // the test of the recording.
    let lost = stats.frames_dropped + stats.frames_skipped + stats.frames_missing;
    let due = 30.0 * s.duration_s;
    assert!(frames > 0 && (frames + lost) as f64 >= due - 3.0 && (frames + lost) as f64 <= due + 2.0, "{stats:?} in {} s", s.duration_s);
    assert!(frames + lost >= 200, "{stats:?}");
    for topic in ["/hand/joints", "/hand/tactile", "/hand/targets", "/hand/frame", "/camera/workspace"] {
        assert_eq!(info.messages[topic], frames, "{topic}");
    }
    assert_eq!(info.messages.get("/policy/chunk").copied().unwrap_or(0), 0);
    record::label(&path, record::Outcome::Success, "").expect("label");
    assert_eq!(record::inspect(&path).expect("inspect").metadata[record::EPISODE_METADATA]["outcome"], "success");
}

/// Issue #13's done-when command, from the repository root, with `--json`
/// and `--outcome`; and a file that is not there is refused naming the flag.
#[test]
fn the_documented_teleop_command_records_a_labelled_episode() {
    let bin = executor_bin();
    let dir = tempfile::tempdir().expect("temp dir");
    let ep = dir.path().join("ep.mcap");
    let out = Command::new(&bin)
        .current_dir(workspace())
        .args(["teleop", "--hand", "sim", "--landmarks", "executor/teleop/rice_ball_grasp.jsonl", "--task", "rice_ball", "--record"])
        .arg(&ep)
        .args(["--outcome", "success", "--json"])
        .output()
        .expect("run teleop");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "exit {:?}\n{stdout}\n{}", out.status, String::from_utf8_lossy(&out.stderr));
    let summary: serde_json::Value = serde_json::from_str(&stdout).expect("--json summary");
    assert_eq!(summary["mode"], "teleop");
    assert_eq!(summary["teleop"]["guard_clipped_ticks"], 0);
    assert!(summary["teleop"]["updates"].as_u64().unwrap_or(0) >= 30, "{summary}");
    let meta = &record::inspect(&ep).expect("inspect").metadata[record::EPISODE_METADATA];
    assert_eq!((meta["task"].as_str(), meta["policy"].as_str(), meta["outcome"].as_str()), ("rice_ball", "teleop", "success"));

    let missing = Command::new(&bin).args(["teleop", "--landmarks", "no/such.jsonl"]).output().expect("run teleop");
    let stderr = String::from_utf8_lossy(&missing.stderr);
    assert!(!missing.status.success() && stderr.contains("--landmarks no/such.jsonl"), "{stderr}");
}

/// The tracker script's wire format is the one the executor parses, and it
/// corrects MediaPipe's mirrored-image handedness (its "Left" on an
/// unmirrored camera is the operator's right hand). Runs without MediaPipe
/// (`--self-check` builds a frame of a fixed hand).
#[test]
fn the_tracker_scripts_frames_parse_in_the_executor() {
    let venv = workspace().join(".venv/bin/python");
    let python = if venv.exists() { venv } else { PathBuf::from("python3") };
    let out = Command::new(&python)
        .arg(workspace().join("scripts/teleop_tracker.py"))
        .arg("--self-check")
        .output()
        .unwrap_or_else(|e| panic!("{}: {e}", python.display()));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let line = String::from_utf8_lossy(&out.stdout);
    let frame = LandmarkFrame::parse(line.trim()).unwrap_or_else(|e| panic!("{e}: {line}"));
    assert_eq!(frame.hand, tacsushi_executor::teleop::landmarks::Handedness::Right);
    assert_eq!((frame.t, frame.score), (1.5, 0.93));
    assert!((frame.points[20].x - 0.02).abs() < 1e-12 && (frame.points[20].z + 0.01).abs() < 1e-12, "{:?}", frame.points[20]);
}

/// The live transport: frames as UDP datagrams on loopback (what the tracker
/// sends), with a line that is not JSON and a frame of the other hand in
/// between, then the tracker goes silent: the hand follows, the bad lines are
/// counted and not applied, and the silence holds the hand (one loss).
#[test]
fn udp_frames_drive_the_hand_and_a_silent_tracker_holds_it() {
    let probe = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
    let addr = probe.local_addr().expect("addr");
    drop(probe);
    let lines: Vec<String> = std::fs::read_to_string(shipped()).expect("shipped").lines().take(100).map(str::to_owned).collect();
    let sender = std::thread::spawn(move || {
        let tx = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
        // Let the executor tare and bind first; then each frame at its own
        // time (absolute deadlines, so a loaded machine does not make the
        // later frames stale by accumulated drift).
        std::thread::sleep(Duration::from_millis(600));
        let start = Instant::now();
        for (k, line) in lines.iter().enumerate() {
            std::thread::sleep((start + Duration::from_secs_f64(k as f64 / 30.0)).saturating_duration_since(Instant::now()));
            tx.send_to(line.as_bytes(), addr).expect("send");
            if k == 20 {
                let other = line.replace("\"hand\":\"right\"", "\"hand\":\"left\"").replace("\"t\":1000.", "\"t\":1000.0001");
                tx.send_to(other.as_bytes(), addr).expect("send");
            }
        }
    });
    let hand = SimHand::new(SimConfig::default()).expect("sim hand");
    let camera: Box<dyn Camera> = Box::new(hand.camera(CameraView::top()));
    let world = hand.world();
    let teleop = TeleopConfig::new(SourceSpec::Udp(addr), Calibration::default_for_lite().expect("shipped"));
    let config = RunConfig { duration: Duration::from_secs(6), ..RunConfig::default() };
    let s = control::run_teleop(config, teleop, Box::new(hand), camera, Arc::new(AtomicBool::new(false)), None).expect("teleop runs");
    sender.join().expect("sender");
    eprintln!("{}", s.human());
    let t = s.teleop.clone().expect("teleop summary");
    assert_eq!((t.drops.malformed, t.drops.wrong_hand), (1, 1), "{t:?}");
    assert!(t.updates >= 10, "{t:?}");
    assert_eq!(t.operator_losses, 1, "{t:?}");
    assert_eq!(t.guard_clipped_ticks, 0, "{t:?}");
    // Held after the silence: 6 s run, frames for about 3.9 s from 0.6 s.
    assert!(t.operator_hold_ticks > 100, "{t:?}");
    let last = world.lock().expect("sim").targets();
    assert!(last[Actuator::FFJ0.index()] > 0.1, "the hand followed the closing frames: {last:?}");
}
