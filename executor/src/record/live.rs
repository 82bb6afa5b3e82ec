//! The recorder off the servo thread: a frame sampler at the record rate and
//! a writer, behind a bounded queue. The servo loop only copies its state
//! into a [`StateTap`] (never blocking: a `try_lock`) and `try_send`s events;
//! a full queue drops the message and counts it, so a slow disk or a slow
//! JPEG encoder never delays a servo tick. Every command sent to the hand
//! goes the same way, batched: the servo side fills a [`CommandBlock`] and
//! `try_send`s it when full (about one per frame); a block that meets a full
//! queue is dropped and its commands counted (`commands_dropped`).
//!
//! Frame `k` is sampled at `epoch + k / record_hz` on the monotonic clock:
//! the latest servo state (joints, tactile, targets, chunk step, with the
//! times they were sampled) and one image per camera, captured on the
//! sampler thread. A frame sampled late (a busy machine) keeps its number
//! and nominal time, its sample times show the delay, and it is counted in
//! `frames_late` (more than one period late); one more than [`MAX_LATENESS`]
//! late is skipped (`frames_skipped`) so the sampler catches up.
//! The writer (JPEG, protobuf, zstd: the heavy part) runs at nice +10; the
//! sampler (a copy and a capture) at normal priority, so that it keeps its
//! clock on a busy machine. Both leave whatever the servo thread asked the
//! scheduler for ([`crate::sched`]): the servo thread's short slice is what
//! lets a tick preempt them when it wakes. With `--servo-cpu K` both run on
//! the other CPUs (they are spawned by the servo thread, so they would
//! inherit K).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender, TrySendError};

use super::{
    ChunkRecord, ChunkStep, CommandBlock, DeadlineMissRecord, FrameImage, FrameSample, InterventionRecord, RecordError, Recorder,
    RecordingSummary,
};
use crate::driver::{Camera, TACTILE_CHANNELS};

/// Frames the queue to the writer holds before it drops (about 2 s at 30 Hz).
pub const DEFAULT_QUEUE: usize = 64;
/// Events (chunks, interventions, misses: small, bursty) the events queue
/// holds before it drops.
pub const EVENT_QUEUE: usize = 16_384;

/// The servo loop's latest state, as the sampler reads it.
#[derive(Debug, Clone, Copy)]
pub struct Snapshot {
    /// Servo tick of the sample.
    pub servo_tick: u64,
    /// Joints (rad), and when the driver sampled them.
    pub joints: [f64; 16],
    /// When the joints and tactile channels were sampled.
    pub sampled_at: Instant,
    /// Tared tactile channels.
    pub tactile: [f32; TACTILE_CHANNELS],
    /// Targets last sent.
    pub targets: [f64; 13],
    /// When they were sent.
    pub targets_at: Instant,
    /// Tick they were sent on.
    pub targets_tick: u64,
    /// The chunk being executed, `None` while holding.
    pub chunk: Option<ChunkStep>,
}

/// Where the servo loop leaves its state for the sampler.
#[derive(Debug, Default)]
pub struct StateTap {
    latest: Mutex<Option<Snapshot>>,
    busy: AtomicU64,
}

impl StateTap {
    /// Stores `snapshot`, unless the sampler is reading the previous one
    /// right now (then this tick's is skipped: never waits).
    pub fn publish(&self, snapshot: &Snapshot) {
        match self.latest.try_lock() {
            Ok(mut slot) => *slot = Some(*snapshot),
            Err(_) => {
                self.busy.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    fn read(&self) -> Option<Snapshot> {
        // A panic elsewhere cannot leave a half-written Copy value.
        *self.latest.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }
}

/// A frame that would be sampled more than this long after its time is
/// skipped (the sampler catches up); a later one is still taken.
pub const MAX_LATENESS: Duration = Duration::from_secs(1);

/// A per-event record for the writer.
#[derive(Debug)]
pub enum Event {
    /// `/policy/chunk`.
    Chunk(Duration, ChunkRecord),
    /// `/executor/intervention`.
    Intervention(Duration, InterventionRecord),
    /// `/executor/deadline_miss`.
    DeadlineMiss(Duration, DeadlineMissRecord),
    /// `/executor/event`: kind, detail.
    Event(Duration, String, String),
    /// End the MCAP chunk (readable after a crash up to here).
    Flush,
}

enum Msg {
    Frame(Box<FrameSample>),
    Event(Event),
    /// `/hand/commands`.
    Commands(CommandBlock),
    /// The last message: the counts for the `recording_stats` metadata.
    Finish(BTreeMap<String, String>),
}

/// How the sampler runs.
#[derive(Debug, Clone)]
pub struct LiveConfig {
    /// Frames per second.
    pub record_hz: f64,
    /// Stop after this many frames (`None`: until finished).
    pub max_frames: Option<u64>,
    /// Capacity of the queue to the writer.
    pub queue: usize,
    /// Cameras: name, width, height (captured in this order).
    pub cameras: Vec<(String, u32, u32)>,
}

/// Counts of a finished live recording.
#[derive(Debug, Clone, PartialEq, Eq, Default, serde::Serialize)]
pub struct LiveStats {
    /// Frames written.
    pub frames: u64,
    /// Frames dropped because the writer's queue was full.
    pub frames_dropped: u64,
    /// Frames written but sampled more than one period after their time.
    pub frames_late: u64,
    /// Frames skipped: the sampler was more than [`MAX_LATENESS`] behind.
    pub frames_skipped: u64,
    /// Frames not taken: no servo state yet, or a camera failed.
    pub frames_missing: u64,
    /// Events dropped because the queue was full.
    pub events_dropped: u64,
    /// Servo commands handed to the writer (`/hand/commands`).
    pub commands: u64,
    /// Servo commands dropped because the queue was full (their block was lost).
    pub commands_dropped: u64,
    /// Servo ticks whose state was not stored (the sampler held the tap).
    pub tap_busy: u64,
}

#[derive(Default)]
struct Counters {
    frames_dropped: AtomicU64,
    frames_late: AtomicU64,
    frames_skipped: AtomicU64,
    frames_missing: AtomicU64,
    events_dropped: AtomicU64,
    commands: AtomicU64,
    commands_dropped: AtomicU64,
}

/// A [`Recorder`] running on its own thread with a frame sampler. See the
/// [module docs](self).
pub struct LiveRecorder {
    tx: Option<Sender<Msg>>,
    events: Option<Sender<Msg>>,
    tap: Arc<StateTap>,
    counters: Arc<Counters>,
    stop: Option<Sender<()>>,
    sampler: Option<JoinHandle<()>>,
    writer: Option<JoinHandle<Result<RecordingSummary, RecordError>>>,
    epoch: Instant,
}

impl LiveRecorder {
    /// Starts the writer (owning `recorder`) and the sampler (owning
    /// `camera`, which captures every camera of `config`; `None` records
    /// frames without images). `epoch` is the episode start: frame 0's time,
    /// and `t = 0` of events.
    pub fn start(recorder: Recorder, epoch: Instant, camera: Option<Box<dyn Camera>>, config: LiveConfig) -> Result<Self, RecordError> {
        let (min, max) = (crate::control::RECORD_HZ_MIN, crate::control::RECORD_HZ_MAX);
        if !(config.record_hz.is_finite() && (min..=max).contains(&config.record_hz)) {
            return Err(RecordError::Invalid(format!("record rate {} Hz must be in [{min}, {max}]", config.record_hz)));
        }
        let (tx, rx) = crossbeam_channel::bounded::<Msg>(config.queue.max(1));
        let (events, events_rx) = crossbeam_channel::bounded::<Msg>(EVENT_QUEUE);
        let counters = Arc::new(Counters::default());
        let tap = Arc::new(StateTap::default());
        let period = Duration::from_secs_f64(1.0 / config.record_hz);
        // Taken here, on the servo thread: where a pinned servo thread
        // (`--servo-cpu`) wants the threads it spawns.
        let writer_sched = crate::sched::Background::new(10);
        let writer = std::thread::Builder::new()
            .name("tacsushi-record".into())
            .spawn(move || write_all(recorder, rx, events_rx, writer_sched))
            .map_err(RecordError::Io)?;
        let (stop_tx, stop_rx) = crossbeam_channel::bounded::<()>(1);
        let sampler = {
            let (tx, tap, counters) = (tx.clone(), tap.clone(), counters.clone());
            let sched = crate::sched::Background::new(0);
            std::thread::Builder::new()
                .name("tacsushi-frames".into())
                .spawn(move || sample(Sampler { epoch, period, config, camera, tap, counters, tx, stop: stop_rx, sched }))
                .map_err(RecordError::Io)?
        };
        Ok(Self {
            tx: Some(tx),
            events: Some(events),
            tap,
            counters,
            stop: Some(stop_tx),
            sampler: Some(sampler),
            writer: Some(writer),
            epoch,
        })
    }

    /// Where the servo loop publishes its state.
    pub fn tap(&self) -> &StateTap {
        &self.tap
    }

    /// The episode start.
    pub fn epoch(&self) -> Instant {
        self.epoch
    }

    /// Queues an event; drops (and counts) it when the queue is full.
    pub fn send(&self, event: Event) {
        if let Some(tx) = &self.events
            && tx.try_send(Msg::Event(event)).is_err()
        {
            self.counters.events_dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Queues a block of servo commands for `/hand/commands`; never blocks:
    /// when the queue is full the block is dropped and its commands counted.
    pub fn send_commands(&self, block: CommandBlock) {
        let n = block.len() as u64;
        let counter = match &self.events {
            Some(tx) if tx.try_send(Msg::Commands(block)).is_ok() => &self.counters.commands,
            _ => &self.counters.commands_dropped,
        };
        counter.fetch_add(n, Ordering::Relaxed);
    }

    /// Stops the sampler, writes what is queued, finishes the file (with the
    /// counts and `extra`, the run's motion figures, in its `recording_stats`
    /// metadata).
    pub fn finish(mut self, extra: std::collections::BTreeMap<String, String>) -> Result<(RecordingSummary, LiveStats), RecordError> {
        drop(self.stop.take());
        if let Some(s) = self.sampler.take() {
            let _ = s.join();
        }
        let c = &self.counters;
        let stats = LiveStats {
            frames: 0,
            frames_dropped: c.frames_dropped.load(Ordering::Relaxed),
            frames_late: c.frames_late.load(Ordering::Relaxed),
            frames_skipped: c.frames_skipped.load(Ordering::Relaxed),
            frames_missing: c.frames_missing.load(Ordering::Relaxed),
            events_dropped: c.events_dropped.load(Ordering::Relaxed),
            commands: c.commands.load(Ordering::Relaxed),
            commands_dropped: c.commands_dropped.load(Ordering::Relaxed),
            tap_busy: self.tap.busy.load(Ordering::Relaxed),
        };
        // The writer finishes with these counts: the last message (a
        // blocking send: the servo loop is over, nothing waits on this).
        drop(self.tx.take());
        if let Some(tx) = self.events.take() {
            let counts = serde_json::to_value(&stats)?;
            let mut counts: std::collections::BTreeMap<String, String> =
                counts.as_object().into_iter().flatten().map(|(k, v)| (k.clone(), v.to_string())).collect();
            counts.extend(extra);
            let _ = tx.send(Msg::Finish(counts));
        }
        let summary = match self.writer.take() {
            Some(w) => w.join().unwrap_or_else(|_| Err(RecordError::Io(std::io::Error::other("recorder thread panicked"))))?,
            None => return Err(RecordError::Invalid("recorder already finished".to_owned())),
        };
        let frames = summary.messages.get(super::topics::FRAME).copied().unwrap_or(0);
        Ok((summary, LiveStats { frames, ..stats }))
    }
}

impl Drop for LiveRecorder {
    fn drop(&mut self) {
        drop(self.stop.take());
        drop(self.tx.take());
        drop(self.events.take());
        if let Some(s) = self.sampler.take() {
            let _ = s.join();
        }
        if let Some(w) = self.writer.take() {
            let _ = w.join();
        }
    }
}

struct Sampler {
    epoch: Instant,
    period: Duration,
    config: LiveConfig,
    camera: Option<Box<dyn Camera>>,
    tap: Arc<StateTap>,
    counters: Arc<Counters>,
    tx: Sender<Msg>,
    stop: Receiver<()>,
    /// Normal priority, off the servo CPU.
    sched: crate::sched::Background,
}

fn signed_ns(at: Instant, epoch: Instant) -> i64 {
    match at.checked_duration_since(epoch) {
        Some(d) => i64::try_from(d.as_nanos()).unwrap_or(i64::MAX),
        None => -i64::try_from(epoch.duration_since(at).as_nanos()).unwrap_or(i64::MAX),
    }
}

fn sample(mut s: Sampler) {
    // Normal priority (it keeps the frame clock), never what the servo
    // thread asked for; the camera renders here, off the servo CPU.
    s.sched.enter();
    let mut k = 0u64;
    let mut stop_at: Option<Instant> = None;
    loop {
        if s.config.max_frames.is_some_and(|max| k >= max) {
            return;
        }
        // k / hz, rounded to the ns (no drift from a rounded period).
        let due = s.epoch + Duration::from_nanos((k as f64 * 1e9 / s.config.record_hz).round() as u64);
        match stop_at {
            // Finishing: the frames already due are still taken, then it ends.
            Some(end) if due > end => return,
            Some(_) => {}
            None => {
                // Sleeps until the frame is due; wakes at once when finished
                // (the stop sender is dropped, never used).
                let wait = due.saturating_duration_since(Instant::now());
                if !matches!(s.stop.recv_timeout(wait), Err(crossbeam_channel::RecvTimeoutError::Timeout)) {
                    let end = Instant::now();
                    stop_at = Some(end);
                    if due > end {
                        return;
                    }
                }
            }
        }
        let index = k;
        k += 1;
        let late = Instant::now().saturating_duration_since(due);
        if late > MAX_LATENESS {
            s.counters.frames_skipped.fetch_add(1, Ordering::Relaxed);
            continue;
        }
        if late > s.period {
            s.counters.frames_late.fetch_add(1, Ordering::Relaxed);
        }
        let Some(snap) = s.tap.read() else {
            s.counters.frames_missing.fetch_add(1, Ordering::Relaxed);
            continue;
        };
        let mut images = Vec::with_capacity(s.config.cameras.len());
        let mut failed = false;
        if let Some(camera) = s.camera.as_mut() {
            for (name, w, h) in &s.config.cameras {
                match camera.capture_named(name, *w, *h) {
                    Ok(f) => images.push(FrameImage {
                        camera: name.clone(),
                        time_ns: signed_ns(f.timestamp, s.epoch),
                        width: f.width,
                        height: f.height,
                        rgb: f.rgb,
                    }),
                    Err(e) => {
                        tracing::warn!(camera = %name, error = %e, "recording: camera capture failed; frame skipped");
                        failed = true;
                        break;
                    }
                }
            }
        }
        if failed {
            s.counters.frames_missing.fetch_add(1, Ordering::Relaxed);
            continue;
        }
        let frame = FrameSample {
            index,
            time: due - s.epoch,
            servo_tick: snap.servo_tick,
            joints: snap.joints,
            joints_ns: signed_ns(snap.sampled_at, s.epoch),
            targets: snap.targets,
            targets_ns: signed_ns(snap.targets_at, s.epoch),
            targets_tick: snap.targets_tick,
            tactile: snap.tactile.to_vec(),
            tactile_ns: signed_ns(snap.sampled_at, s.epoch),
            chunk: snap.chunk,
            images,
        };
        match s.tx.try_send(Msg::Frame(Box::new(frame))) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                s.counters.frames_dropped.fetch_add(1, Ordering::Relaxed);
            }
            Err(TrySendError::Disconnected(_)) => return,
        }
    }
}

fn write_all(
    mut recorder: Recorder,
    frames: Receiver<Msg>,
    events: Receiver<Msg>,
    sched: crate::sched::Background,
) -> Result<RecordingSummary, RecordError> {
    // The heavy part (JPEG, protobuf, zstd): behind everything else, off the servo CPU.
    sched.enter();
    let mut first_error = None;
    let mut stats: BTreeMap<String, String> = BTreeMap::new();
    let mut last_flush = Instant::now();
    let mut frames_open = true;
    loop {
        // Both queues, in arrival order; events first when both are ready
        // (readers order by log time, not file order). Ends with the
        // `Finish` on the events queue, after the frames still queued.
        let msg = if frames_open {
            crossbeam_channel::select_biased! {
                recv(events) -> m => m,
                recv(frames) -> m => match m {
                    Ok(m) => Ok(m),
                    Err(_) => { frames_open = false; continue; }
                },
            }
        } else {
            events.recv()
        };
        let Ok(msg) = msg else { break };
        if matches!(msg, Msg::Finish(_)) {
            // Frames still queued go first.
            for m in frames.try_iter() {
                if let Msg::Frame(f) = m
                    && let Err(e) = recorder.frame(&f)
                {
                    first_error.get_or_insert(e);
                    break;
                }
            }
        }
        let result = match msg {
            Msg::Frame(f) => recorder.frame(&f).and_then(|()| {
                // Frames alone (no chunks, e.g. no server) still reach the
                // file about once a second.
                if last_flush.elapsed() >= Duration::from_secs(1) {
                    last_flush = Instant::now();
                    recorder.flush()
                } else {
                    Ok(())
                }
            }),
            Msg::Finish(counts) => {
                stats = counts;
                break;
            }
            Msg::Commands(block) => recorder.commands(&block),
            Msg::Event(Event::Chunk(t, c)) => recorder.chunk(t, &c),
            Msg::Event(Event::Intervention(t, i)) => recorder.intervention(t, &i),
            Msg::Event(Event::DeadlineMiss(t, m)) => recorder.deadline_miss(t, &m),
            Msg::Event(Event::Event(t, kind, detail)) => recorder.event(t, &kind, &detail),
            Msg::Event(Event::Flush) => {
                last_flush = Instant::now();
                recorder.flush()
            }
        };
        if let Err(e) = result {
            tracing::error!(error = %e, "recording failed; the rollout goes on without it");
            first_error.get_or_insert(e);
            break;
        }
    }
    // The recorder writes what it wrote.
    stats.remove("frames");
    stats.remove("commands");
    let summary = recorder.finish(stats)?;
    match first_error {
        Some(e) => Err(e),
        None => Ok(summary),
    }
}
