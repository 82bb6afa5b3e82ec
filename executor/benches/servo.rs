//! Servo timing: how late 100 Hz ticks wake up while the loop does a tick's
//! work on the simulated hand (read, tare, command), with the episode
//! recorder off and on (and the recording's size per hour), each without
//! and with the real-time options, beside a CPU hog; and what a camera
//! frame costs. Reports p50, p99 and max lateness; never fails on speed.
//!
//! Four conditions: recording off / on x real-time off / on. Real-time off
//! is the executor's default scheduling (`--servo-sched slice`;
//! TACSUSHI_SERVO_SCHED picks another, e.g. `inherit`); real-time on is
//! `--servo-sched fifo --lock-memory --servo-cpu K` (priority 40) (K the last allowed
//! CPU; TACSUSHI_BENCH_SERVO_CPU picks another). The hog is two threads that
//! spin for the whole bench at normal priority on any CPU (TACSUSHI_BENCH_HOG
//! sets how many, 0 for none). The conditions run interleaved, in rounds whose
//! order rotates, so a change in the machine's load hits all alike; each
//! figure is the median over the rounds.
//!
//! The real-time options need CAP_SYS_NICE (or `ulimit -r 40`) and
//! CAP_IPC_LOCK (or `ulimit -l unlimited`): without them the bench says
//! which was refused and runs the real-time off conditions only.
//!
//! `cargo bench -p tacsushi-executor --bench servo` (TACSUSHI_BENCH_SECONDS per run,
//! default 5; TACSUSHI_BENCH_ROUNDS, default 5).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use tacsushi_executor::driver::{Camera, HandDriver, Tare};
use tacsushi_executor::hand::joints_to_actuators;
use tacsushi_executor::sched::{self, ServoCpu, ServoSched};
use tacsushi_executor::sim::{CameraView, SimConfig, SimHand};

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((p * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1]
}

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

fn env<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name).ok().and_then(|s| s.parse().ok()).unwrap_or(default)
}

/// The real-time options' SCHED_FIFO priority: the executor's default, as the shipped unit runs it.
const RT_PRIORITY: u8 = tacsushi_executor::sched::DEFAULT_FIFO_PRIORITY;

/// One condition's scheduling: the executor's default, or the real-time options.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Sched {
    Default(ServoSched),
    Realtime(usize),
}

/// What a condition changed, undone when it drops.
struct Applied {
    _pin: Option<sched::PinnedServo>,
    locked: bool,
}

impl Drop for Applied {
    fn drop(&mut self) {
        if self.locked {
            sched::unlock_memory();
        }
    }
}

impl Sched {
    /// Applies it to the calling (servo) thread, from a thread at normal policy.
    fn apply(self) -> Result<Applied, String> {
        // Back to the normal policy first (a previous condition's FIFO).
        sched::Background::new(0).enter();
        match self {
            Sched::Default(s) => {
                sched::apply_to_current_thread(s).map_err(|e| e.to_string())?;
                Ok(Applied { _pin: None, locked: false })
            }
            Sched::Realtime(cpu) => {
                sched::lock_memory().map_err(|e| e.to_string())?;
                let mut applied = Applied { _pin: None, locked: true };
                let plan = ServoCpu::for_current_thread(cpu).map_err(|e| e.to_string())?;
                applied._pin = Some(plan.pin_current_thread().map_err(|e| e.to_string())?);
                sched::apply_to_current_thread(ServoSched::Fifo(RT_PRIORITY)).map_err(|e| e.to_string())?;
                Ok(applied)
            }
        }
    }

    fn label(self) -> String {
        match self {
            Sched::Default(s) => format!("{s}"),
            Sched::Realtime(cpu) => format!("fifo:{RT_PRIORITY} + lock + cpu {cpu}"),
        }
    }
}

fn main() {
    let seconds: f64 = env("TACSUSHI_BENCH_SECONDS", 5.0);
    let rounds: usize = env("TACSUSHI_BENCH_ROUNDS", 5usize).max(1);
    let hogs: usize = env("TACSUSHI_BENCH_HOG", 2usize);
    let base: ServoSched = match std::env::var("TACSUSHI_SERVO_SCHED") {
        Ok(v) => v.parse().expect("TACSUSHI_SERVO_SCHED"),
        Err(_) => ServoSched::default(),
    };
    let allowed = sched::affinity::current_thread_cpus().expect("the allowed CPUs");
    let cpu = env("TACSUSHI_BENCH_SERVO_CPU", allowed.cpus().last().copied().unwrap_or(0));
    println!("allowed CPUs {allowed}; load average {}", loadavg());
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

    // Whether the real-time options are permitted here, tried once.
    let realtime = Sched::Realtime(cpu);
    let mut scheds = vec![Sched::Default(base)];
    match realtime.apply() {
        Ok(applied) => {
            drop(applied);
            scheds.push(realtime);
        }
        Err(e) => println!("real-time options refused here, measured without them: {e}"),
    }
    sched::Background::new(0).enter();

    // The hog: spinning threads, started before any pin (any CPU, normal priority).
    let stop = Arc::new(AtomicBool::new(false));
    let hog: Vec<_> = (0..hogs)
        .map(|_| {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let mut x = 1u64;
                while !stop.load(Ordering::Relaxed) {
                    x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
                }
            })
        })
        .collect();
    println!("CPU hog: {hogs} busy threads");

    // Conditions: (scheduling, recording), the same loop (the paper's rates:
    // two 224x224 cameras, JPEG, at 30 Hz; joints, targets, tactile, /tf, scene).
    let conditions: Vec<(Sched, bool)> = scheds.iter().flat_map(|&s| [(s, false), (s, true)]).collect();
    let n = conditions.len();
    let mut runs: Vec<Vec<ServoRun>> = (0..n).map(|_| Vec::new()).collect();
    for round in 0..rounds {
        for i in 0..n {
            let c = (i + round) % n;
            let (sched, recording) = conditions[c];
            let applied = sched.apply().expect("the scheduling permitted above");
            let run = servo_row(&mut hand, &tare, seconds, recording);
            drop(applied);
            sched::Background::new(0).enter();
            println!("round {}/{rounds}, {}: {}", round + 1, sched.label(), run.text);
            runs[c].push(run);
        }
    }
    stop.store(true, Ordering::Relaxed);
    for h in hog {
        let _ = h.join();
    }

    println!(
        "\nservo lateness, us, median over {rounds} interleaved rounds of {seconds} s, beside {hogs} busy threads (load average {}):",
        loadavg()
    );
    println!("{:<34} {:>9} {:>7} {:>7} {:>7}", "scheduling", "recording", "p50", "p99", "max");
    let mut p99 = Vec::new();
    for (c, &(sched, recording)) in conditions.iter().enumerate() {
        let get = |f: fn(&ServoRun) -> f64| median(&runs[c].iter().map(f).collect::<Vec<_>>());
        let (p50, q99, max) = (get(|r| r.p50), get(|r| r.p99), get(|r| r.max));
        println!("{:<34} {:>9} {p50:>7.0} {q99:>7.0} {max:>7.0}", sched.label(), if recording { "on" } else { "off" });
        p99.push(q99);
    }
    for (k, sched) in scheds.iter().enumerate() {
        let (off, on) = (p99[2 * k], p99[2 * k + 1]);
        println!("{}: p99 recording on / off {:.2}", sched.label(), on / off.max(1.0));
        println!(
            "  p99 per round, off: [{}]  on: [{}]",
            runs[2 * k].iter().map(|r| format!("{:.0}", r.p99)).collect::<Vec<_>>().join(", "),
            runs[2 * k + 1].iter().map(|r| format!("{:.0}", r.p99)).collect::<Vec<_>>().join(", ")
        );
    }
}

/// Steal time of all CPUs so far, ms (`/proc/stat`; 0 where not reported).
fn steal_ms() -> u64 {
    let stat = std::fs::read_to_string("/proc/stat").unwrap_or_default();
    let ticks: u64 = stat.lines().next().and_then(|l| l.split_whitespace().nth(8)).and_then(|v| v.parse().ok()).unwrap_or(0);
    // USER_HZ is 100 on Linux.
    ticks * 10
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg").map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" ")).unwrap_or_default()
}

/// One run of the servo loop.
struct ServoRun {
    /// The report line(s).
    text: String,
    /// Median lateness, us.
    p50: f64,
    /// p99 lateness, us.
    p99: f64,
    /// Largest lateness, us.
    max: f64,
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
    let steal0 = steal_ms();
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
    let steal = steal_ms() - steal0;
    lateness.sort_by(f64::total_cmp);
    work.sort_by(f64::total_cmp);
    let mut row = format!(
        "servo {hz:.0} Hz, {ticks} ticks, recording {}: lateness median {:.0} us, p99 {:.0} us, max {:.0} us; tick work median {:.1} us, p99 {:.1} us; \
         {} ticks over 1 ms late; steal {steal} ms (vCPU time the host took, all CPUs)",
        if recording { "on " } else { "off" },
        percentile(&lateness, 0.5),
        percentile(&lateness, 0.99),
        lateness[lateness.len() - 1],
        percentile(&work, 0.5),
        percentile(&work, 0.99),
        lateness.iter().filter(|&&l| l > 1000.0).count()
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
    ServoRun { text: row, p50: percentile(&lateness, 0.5), p99: percentile(&lateness, 0.99), max: lateness[lateness.len() - 1] }
}
