//! Servo timing: how late 100 Hz ticks wake up while the loop does a tick's
//! work on the simulated hand (read, tare, command), without and with the
//! episode recorder running beside it (and the recording's size per hour),
//! and what a camera frame costs. Reports medians and p99; never fails on speed.
//!
//! Recording off and on run interleaved, in rounds (off-on, then on-off, ...), so a
//! change in the machine's load hits both alike; the verdict is the median over the
//! rounds of each condition's p99 lateness.
//!
//! The servo thread is scheduled as the executor schedules it
//! (`--servo-sched`, default `slice`; TACSUSHI_SERVO_SCHED picks another, e.g.
//! `inherit` for the kernel's defaults, to compare).
//!
//! `cargo bench -p tacsushi-executor --bench servo` (TACSUSHI_BENCH_SECONDS per run,
//! default 5; TACSUSHI_BENCH_ROUNDS, default 5).

use std::time::{Duration, Instant};

use tacsushi_executor::driver::{Camera, HandDriver, Tare};
use tacsushi_executor::hand::joints_to_actuators;
use tacsushi_executor::sched::{self, ServoSched};
use tacsushi_executor::sim::{CameraView, SimConfig, SimHand};

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((p * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1]
}

fn main() {
    let seconds: f64 = std::env::var("TACSUSHI_BENCH_SECONDS").ok().and_then(|s| s.parse().ok()).unwrap_or(5.0);
    let sched: ServoSched = match std::env::var("TACSUSHI_SERVO_SCHED") {
        Ok(v) => v.parse().expect("TACSUSHI_SERVO_SCHED"),
        Err(_) => ServoSched::default(),
    };
    // The recorder's threads are spawned from this one, as in the executor.
    let applied = sched::apply_to_current_thread(sched).expect("servo scheduling");
    println!("servo thread: --servo-sched {sched}: {applied}");
    let mut hand = SimHand::new(SimConfig::default()).expect("sim hand");
    let mut camera = hand.camera(CameraView::top());
    let tare = Tare::identity();

    for (w, h) in [(128u32, 96u32), (224, 224)] {
        let mut t: Vec<f64> = (0..200)
            .map(|_| {
                let s = Instant::now();
                std::hint::black_box(camera.capture(w, h).expect("frame"));
                s.elapsed().as_secs_f64() * 1e6
            })
            .collect();
        t.sort_by(f64::total_cmp);
        println!("camera {w}x{h}: median {:.0} us, p99 {:.0} us", percentile(&t, 0.5), percentile(&t, 0.99));
    }

    // The same loop without and with the episode recorder running beside
    // it (the paper's rates: two 224x224 cameras, JPEG, at 30 Hz; joints,
    // targets, tactile, /tf, scene), interleaved on the same machine.
    let rounds: usize = std::env::var("TACSUSHI_BENCH_ROUNDS").ok().and_then(|s| s.parse().ok()).unwrap_or(5).max(1);
    let mut p99 = [Vec::new(), Vec::new()];
    let mut p50 = [Vec::new(), Vec::new()];
    for round in 0..rounds {
        let order = if round % 2 == 0 { [false, true] } else { [true, false] };
        for recording in order {
            let run = servo_row(&mut hand, &tare, seconds, recording);
            println!("round {}/{rounds}: {}", round + 1, run.text);
            p99[recording as usize].push(run.p99);
            p50[recording as usize].push(run.p50);
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        let n = v.len();
        if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
    };
    let (off99, on99) = (median(&mut p99[0]), median(&mut p99[1]));
    let (off50, on50) = (median(&mut p50[0]), median(&mut p50[1]));
    println!(
        "servo lateness, median over {rounds} interleaved rounds: p99 recording off {off99:.0} us, on {on99:.0} us (on/off {:.2}); \
         median off {off50:.0} us, on {on50:.0} us",
        on99 / off99.max(1.0)
    );
    println!(
        "  p99 per round, off: [{}]  on: [{}]",
        p99[0].iter().map(|v| format!("{v:.0}")).collect::<Vec<_>>().join(", "),
        p99[1].iter().map(|v| format!("{v:.0}")).collect::<Vec<_>>().join(", ")
    );
}

/// One run of the servo loop.
struct ServoRun {
    /// The report line(s).
    text: String,
    /// Median lateness, us.
    p50: f64,
    /// p99 lateness, us.
    p99: f64,
}

fn servo_row(hand: &mut SimHand, tare: &Tare, seconds: f64, recording: bool) -> ServoRun {
    use tacsushi_executor::record::{Episode, Policy, Recorder, live};
    let hz = 100.0;
    let period = Duration::from_secs_f64(1.0 / hz);
    let ticks = (seconds * hz) as u64;
    let path = std::env::temp_dir().join(format!("tacsushi-bench-servo-{}.mcap", std::process::id()));
    let cameras = vec![("front".to_owned(), 224, 224), ("top".to_owned(), 224, 224)];
    let live = recording.then(|| {
        let episode =
            Episode { task: "bench".into(), instruction: String::new(), policy: Policy::Teleop, record_hz: 30.0, cameras: cameras.clone() };
        let recorder = Recorder::create(&path, &episode, &serde_json::json!({})).expect("recording");
        let camera: Box<dyn Camera> = Box::new(hand.camera(CameraView::top()));
        let config = live::LiveConfig { record_hz: 30.0, max_frames: None, queue: live::DEFAULT_QUEUE, cameras: cameras.clone() };
        live::LiveRecorder::start(recorder, Instant::now(), Some(camera), config).expect("live recorder")
    });
    let mut lateness = Vec::with_capacity(ticks as usize);
    let mut work = Vec::with_capacity(ticks as usize);
    let t0 = Instant::now();
    for tick in 0..ticks {
        let due = t0 + period.mul_f64(tick as f64);
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
        let woke = Instant::now();
        lateness.push(woke.saturating_duration_since(due).as_secs_f64() * 1e6);
        let mut r = hand.read().expect("read");
        tare.apply(&mut r.tactile);
        let mut target = joints_to_actuators(&r.joints);
        target[0] = 0.5 * (1.0 - (tick as f64 * 0.01).cos());
        hand.command(&target).expect("command");
        if let Some(live) = &live {
            live.tap().publish(&live::Snapshot {
                servo_tick: tick,
                joints: r.joints,
                sampled_at: r.timestamp,
                tactile: r.tactile,
                targets: target,
                targets_at: Instant::now(),
                targets_tick: tick,
                chunk: None,
            });
        }
        work.push(woke.elapsed().as_secs_f64() * 1e6);
    }
    let elapsed = t0.elapsed().as_secs_f64();
    lateness.sort_by(f64::total_cmp);
    work.sort_by(f64::total_cmp);
    let mut row = format!(
        "servo {hz:.0} Hz, {ticks} ticks, recording {}: lateness median {:.0} us, p99 {:.0} us, max {:.0} us; tick work median {:.1} us, p99 {:.1} us",
        if recording { "on " } else { "off" },
        percentile(&lateness, 0.5),
        percentile(&lateness, 0.99),
        lateness[lateness.len() - 1],
        percentile(&work, 0.5),
        percentile(&work, 0.99)
    );
    if let Some(live) = live {
        let (summary, stats) = live.finish(Default::default()).expect("finish recording");
        let mb = summary.bytes as f64 / 1e6;
        row.push_str(&format!(
            "\n  recording: {} frames ({} dropped, {} skipped, {} late) of 2x224x224 JPEG at 30 Hz in {elapsed:.1} s: {mb:.1} MB, {:.2} GB per hour",
            stats.frames,
            stats.frames_dropped,
            stats.frames_skipped,
            stats.frames_late,
            mb / elapsed * 3600.0 / 1e3
        ));
        let _ = std::fs::remove_file(&path);
    }
    ServoRun { text: row, p50: percentile(&lateness, 0.5), p99: percentile(&lateness, 0.99) }
}
