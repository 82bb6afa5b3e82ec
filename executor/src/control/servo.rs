//! The servo loop: one thread, one tick per servo period. This file starts
//! the run and holds the tick; its parts are in `requests` (the policy link:
//! sessions, refusals, misses, what to request), `chunks` (an arriving chunk:
//! guard and adopt), `command` (the tick's command through the filter) and
//! `episode` (the recording).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crossbeam_channel::Receiver;
use tacsushi_client::proto::{Chunk, ChunkRequest, Image, ImageEncoding, ModelSpec, SensorSample};
use tacsushi_client::validate_chunk;
use tokio::sync::mpsc;

use super::link::{self, FromLink, LinkConfig, ToLink};
use super::plan::{Plan, PlanTarget};
use super::recording::{Record, RecordingHandle};
#[cfg(feature = "sim")]
use super::scripted::ScriptedTargets;
use super::summary::{InterventionSummary, Percentiles, RunSummary, StepCounts};
use super::teleop::TeleopTargets;
use super::{Mode, Progress, RunConfig, Targets};
use crate::driver::{Camera, DriverError, HandDriver, SensorReading, Tare, TareConfig, TareError};
use crate::guard::{CommandDecision, CommandFilter, Guard, GuardConfig, Intervention, InterventionKind, Rejection};
use crate::hand::{ActuatorVector, actuator_limits, joints_to_actuators};
use crate::record::{ChunkRecord, DeadlineMissRecord, InterventionRecord, ServerTimings};

mod chunks;
mod command;
mod episode;
mod requests;

/// Why a rollout could not run or stopped.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The hand driver failed to read or command.
    #[error("hand driver: {0}")]
    Driver(#[from] DriverError),
    /// The tactile tare at start failed.
    #[error("tactile tare: {0}")]
    Tare(#[from] TareError),
    /// The MCAP recording could not be started or finished.
    #[error("recording: {0}")]
    Record(#[from] crate::record::RecordError),
    /// The guard could not be built from the config and the server's spec.
    #[error("guard configuration: {0}")]
    Guard(#[from] crate::guard::GuardConfigError),
    /// Invalid run configuration, or a fatal mismatch with the server (its
    /// spec cannot drive this hand, or it refused the session).
    #[error("configuration: {0}")]
    Config(String),
    /// The network (link) thread could not be spawned.
    #[error("cannot start the network thread: {0}")]
    Thread(std::io::Error),
    /// The run had to stop for a reason found while running (the model keeps
    /// failing, the network thread died): holding forever would hide it.
    #[error("{0}")]
    Stopped(String),
}

/// The chunk request in flight.
struct Outstanding {
    tick: u64,
    sent: Instant,
    miss_counted: bool,
}

/// A chunk that arrived while the current plan still runs (async): it takes
/// over at the plan's end, so each chunk commits its `K_exec` steps.
struct Pending {
    chunk: Chunk,
    record: ChunkRecord,
}

/// Per-connection facts from the spec.
struct Link {
    spec: Arc<ModelSpec>,
    guard: Guard,
    ticks_per_step: f64,
    exec_steps: usize,
}

/// The loop's target source, running: the policy server's chunks (the
/// link, plan and request state of [`Loop`]) or the operator.
enum TargetSource {
    /// Chunks from the policy server.
    Policy,
    /// The operator's landmarks through the paper's filter.
    Teleop(Box<TeleopTargets>),
    /// A scripted demonstrator.
    #[cfg(feature = "sim")]
    Scripted(Box<ScriptedTargets>),
}

struct Loop {
    config: RunConfig,
    targets: TargetSource,
    /// Where the targets come from, as configured (for the recording).
    source: Targets,
    driver: Box<dyn HandDriver>,
    camera: Box<dyn Camera>,
    to_link: mpsc::Sender<ToLink>,
    from_link: Receiver<FromLink>,
    record: RecordingHandle,
    tare: Tare,
    t0: Instant,
    period: Duration,
    link: Option<Link>,
    plan: Option<Plan>,
    /// The guard cut the current plan short (a colliding step): the next
    /// chunk takes over as soon as it arrives.
    plan_cut: bool,
    /// Async: the next chunk, waiting for the current plan to end.
    pending: Option<Pending>,
    outstanding: Option<Outstanding>,
    /// After an unusable answer, the next request waits until this tick (one
    /// step), so a server that keeps failing is not asked on every tick.
    retry_tick: u64,
    /// Tick of the last sample handed to the link.
    last_sample_tick: Option<u64>,
    command: ActuatorVector,
    reading: Option<SensorReading>,
    stats: Stats,
    first_spec: Option<Arc<ModelSpec>>,
    stopped_because: Option<String>,
    /// Limits, wall-time rate limit and collision check of every command.
    filter: CommandFilter,
    /// When the last command was handed to the driver (after it returned).
    last_sent: Instant,
    /// The tick it was sent on (0 for the start pose's, sent before tick 0).
    last_sent_tick: u64,
    /// Consecutive chunk requests refused with INTERNAL.
    internal_streak: u32,
    /// Consecutive ticks that ended in a transient driver failure.
    driver_streak: u32,
    /// `step_index` of the chunk the current plan executes (recorded per frame).
    plan_request: u64,
    /// The loop ends before this tick (a recording moves it: the episode
    /// lasts `duration` from its start).
    end_tick: u64,
}

#[derive(Default)]
struct Stats {
    transitions: super::transitions::TransitionTracker,
    ticks: u64,
    chunks_requested: u64,
    chunks_received: u64,
    chunks_executed: u64,
    chunks_dropped_late: u64,
    chunks_stale: u64,
    server_rejections: u64,
    request_timeouts: u64,
    deadline_misses: u64,
    miss_streak: u64,
    longest_miss_streak: u64,
    stall_ticks: u64,
    latency_ms: Vec<f64>,
    delay_steps: Vec<f64>,
    lateness_us: Vec<f64>,
    interventions: InterventionSummary,
    disconnects: u64,
    sessions: u64,
    moves: u64,
    samples_dropped: u64,
    last_latency_ms: f64,
    rejections_by_code: std::collections::BTreeMap<String, u64>,
    chunks_too_old: u64,
    servo_overruns: u64,
    driver_retries: u64,
    /// Servo ticks of the outage in progress (a session had been open).
    outage_ticks: u64,
    outage_steps: u64,
    /// Chunk steps each finished plan executed.
    executed_steps: Vec<u64>,
    /// Why the last session was lost or could not be opened.
    link_error: Option<String>,
}

impl Stats {
    /// A plan ended after executing its first `n` steps: its commitment and
    /// its transition figures.
    fn plan_done(&mut self, plan: &Plan, n: usize) {
        self.executed_steps.push(n as u64);
        self.transitions.plan_finished(plan.start(), plan.executed_targets(n));
    }
}

/// The name of a `MessageError.code` number (for the summary and the
/// recording); a number outside gRPC's codes is kept as `CODE_<n>`.
fn code_label(code: i32) -> String {
    match code {
        0..=16 => tacsushi_client::code_name(tonic::Code::from_i32(code)).to_owned(),
        _ => format!("CODE_{code}"),
    }
}

/// Refuses to start when the hand's pose at start is already closer than the
/// margin somewhere: every command from there would be held (the guard
/// cannot tell an escaping motion from an approaching one), so the run
/// could never move the hand. Says which pair, how close, and the margin.
fn refuse_a_colliding_start(filter: &CommandFilter, start: &crate::hand::ActuatorVector) -> Result<(), RunError> {
    if filter.is_safe(start).is_ok() {
        return Ok(());
    }
    let margin_m = filter.margin_m();
    let report = filter.explain_collision(start).map_err(|e| RunError::Config(format!("the hand's start pose: {e}")))?;
    let (a, b) = report.worst.closest_pair;
    Err(RunError::Config(format!(
        "--margin {margin_m}: the hand's start pose is already inside it ({} and {} {:.2} mm apart, margin {:.2} mm), so \
         every command would be held; open the hand, or use a margin below {:.2} mm",
        a.name(),
        b.name(),
        report.worst.min_distance * 1e3,
        margin_m * 1e3,
        report.worst.min_distance.max(0.0) * 1e3
    )))
}

pub(super) fn run(
    config: RunConfig,
    targets: Targets,
    mut driver: Box<dyn HandDriver>,
    camera: Box<dyn Camera>,
    stop: Arc<AtomicBool>,
    mut progress: Option<&mut dyn FnMut(&Progress)>,
) -> Result<RunSummary, RunError> {
    let mut config = config;
    // The one validation `config-check` also applies: nothing out of range
    // reaches the hand (a servo rate of 1e-300 Hz, a margin the open hand fails).
    config.validate().map_err(|e| RunError::Config(e.to_string()))?;
    let period = Duration::from_secs_f64(1.0 / config.servo_hz);
    let serverless = targets.serverless();
    // What will not work anyway is refused before the hand is touched: a
    // server URL or TLS options the client cannot use, a recording file that
    // cannot be written.
    if !serverless {
        tacsushi_client::check_target(&config.server, &config.connect).map_err(|e| RunError::Config(e.to_string()))?;
    }
    if let Some(dir) = &config.episode_dir {
        // The next episode_NNNNNN.mcap, reserved now (created empty).
        config.record = Some(crate::record::episode_path(dir).map_err(|e| RunError::Config(format!("--episode-dir: {e}")))?);
    }
    if let Some(path) = &config.record {
        tacsushi_client::paths::check_writable("--record", path).map_err(|e| RunError::Config(e.to_string()))?;
    }
    // The real-time options, refused here with the fix, before the hand is
    // touched: memory locked for the rest of the process, the servo CPU
    // checked against the allowed set (pinned below, once the threads that
    // may share it have started).
    let locked = if config.lock_memory { Some(crate::sched::lock_memory().map_err(|e| RunError::Config(e.to_string()))?) } else { None };
    let servo_cpu =
        config.servo_cpu.map(crate::sched::ServoCpu::for_current_thread).transpose().map_err(|e| RunError::Config(e.to_string()))?;
    // The servo thread (this one) wakes ahead of the recorder and network
    // threads; a refused real-time request stops here, before the hand moves.
    let servo_sched = crate::sched::apply_to_current_thread(config.servo_sched).map_err(|e| RunError::Config(e.to_string()))?;
    if servo_sched == crate::sched::Applied::SliceUnsupported {
        tracing::warn!("servo thread: {servo_sched}; ticks may wake late while the recorder or network runs");
    }
    // Teleop: the guard at the hand's own velocity limits (the paper's filter
    // peaks above the policy default; see control::teleop).
    // A script: the same (it stays below 1.6 rad/s; see control::scripted).
    let max_rate = if serverless { crate::guard::fastest_velocity() } else { config.max_rate_rad_s };
    let filter = CommandFilter::new(max_rate, config.collision_margin_m, actuator_limits())?;
    // Tare with the hand open and free, before anything moves.
    let tare_config = TareConfig { samples: config.tare_samples.max(1), interval: period, ..TareConfig::default() };
    let tare = Tare::capture(driver.as_mut(), &tare_config)?;
    let mut first = driver.read()?;
    // Tared like every later reading: a recording that starts on the first
    // tick (teleop) publishes this one as frame 0.
    tare.apply(&mut first.tactile);
    // Hold where the hand is, but never a target outside the limits (a noisy
    // reading can lie just outside them).
    let command = filter.clamp(&joints_to_actuators(&first.joints));
    refuse_a_colliding_start(&filter, &command)?;
    driver.command(&command)?;
    let last_sent = Instant::now();
    // The landmark source starts after the tare, so no frame waits for it.
    let source = targets;
    let targets = match &source {
        Targets::Teleop(t) => TargetSource::Teleop(Box::new(TeleopTargets::start(t, command)?)),
        #[cfg(feature = "sim")]
        Targets::Scripted(s) => TargetSource::Scripted(Box::new(ScriptedTargets::start(s, command))),
        Targets::Policy => TargetSource::Policy,
    };

    // Pinned from here on; threads this one spawns later (the network, the
    // recorder) enter the other CPUs (`sched::Background`). Undone on return.
    let pinned = servo_cpu.map(|c| c.pin_current_thread()).transpose().map_err(|e| RunError::Config(e.to_string()))?;

    let (to_link, link_rx) = mpsc::channel::<ToLink>(1024);
    let (link_tx, from_link) = crossbeam_channel::unbounded::<FromLink>();
    let link_config = LinkConfig {
        url: config.server.clone(),
        options: config.connect.clone(),
        instruction: config.instruction.clone(),
        backoff_min: config.backoff_min,
        backoff_max: config.backoff_max,
        io_timeout: config.link_timeout,
        max_stream_errors: config.max_stream_errors,
        first_connect_budget: config.connect_budget,
    };
    let link_stop = Arc::new(AtomicBool::new(false));
    // Teleop and scripts have no server: no network thread.
    let net = if serverless {
        None
    } else {
        let link_stop = link_stop.clone();
        let link_sched = crate::sched::Background::new(0);
        std::thread::Builder::new()
            .name("tacsushi-link".into())
            .spawn(move || {
                link_sched.enter();
                match tokio::runtime::Builder::new_current_thread().enable_all().build() {
                    Ok(rt) => rt.block_on(link::run(link_config, link_rx, link_tx, link_stop)),
                    Err(e) => {
                        let _ = link_tx.send(FromLink::Fatal { reason: format!("cannot start the network runtime: {e}") });
                    }
                }
            })
            .map_err(RunError::Thread)
            .map(Some)?
    };

    let mut lp = Loop {
        config,
        targets,
        source,
        driver,
        camera,
        to_link,
        from_link,
        record: RecordingHandle::none(),
        tare,
        t0: Instant::now(),
        period,
        link: None,
        plan: None,
        plan_cut: false,
        pending: None,
        outstanding: None,
        retry_tick: 0,
        last_sample_tick: None,
        command,
        reading: Some(first),
        stats: Stats::default(),
        first_spec: None,
        stopped_because: None,
        filter,
        last_sent,
        last_sent_tick: 0,
        internal_streak: 0,
        driver_streak: 0,
        plan_request: 0,
        end_tick: 0,
    };
    // Once the loop has started, every ending produces a summary: an error
    // becomes `stopped_because` (the CLI maps it to exit 1) instead of
    // discarding what the run did and the recording's counts.
    if let Err(e) = lp.control(&stop, &mut progress) {
        let reason = match e {
            RunError::Config(reason) | RunError::Stopped(reason) => reason,
            other => other.to_string(),
        };
        let t = lp.since_start();
        lp.record.send(Record::Event(t, "stopped".into(), reason.clone()));
        lp.stopped_because = Some(reason);
    }
    lp.close_outage();
    // A plan the end of the run cut short says nothing about commitment.
    if let Some(plan) = &lp.plan
        && matches!(plan.target_at(lp.stats.ticks), PlanTarget::Exhausted(_))
    {
        lp.stats.plan_done(plan, plan.end_step().saturating_sub(plan.first_step()));
    }
    // Whatever happened, the hand holds its last safe target.
    let hold = lp.command;
    if lp.driver.command(&hold).is_ok() {
        // Sent after the last tick: recorded with the next tick's number.
        lp.record.command(lp.stats.ticks, Instant::now(), &hold);
    }
    link_stop.store(true, Ordering::Relaxed);
    let elapsed = lp.t0.elapsed();
    let teleop_summary = match &lp.targets {
        TargetSource::Teleop(t) => Some(t.summary()),
        _ => None,
    };
    #[cfg(feature = "sim")]
    let script_summary = match &lp.targets {
        TargetSource::Scripted(s) => Some(s.summary.clone()),
        _ => None,
    };
    let Loop { record, stats, first_spec, config, mut stopped_because, to_link, .. } = lp;
    drop(to_link);
    // The recording first: it must be complete even if the link thread is
    // slow to notice the stop.
    let transitions = stats.transitions.summary();
    let (record_messages, recording) = match record.finish(transitions.stats_entries()) {
        Ok(Some((summary, stats))) => (summary.messages, Some(stats)),
        Ok(None) => Default::default(),
        Err(e) => {
            stopped_because.get_or_insert_with(|| format!("recording: {e}"));
            Default::default()
        }
    };
    if let Some(net) = net {
        let _ = net.join();
    }
    let spec = first_spec.as_deref();
    #[cfg(feature = "sim")]
    let scripted = script_summary.is_some();
    #[cfg(not(feature = "sim"))]
    let scripted = false;
    let serverless = teleop_summary.is_some() || scripted;
    let mode = match (&teleop_summary, scripted) {
        (Some(_), _) => "teleop".into(),
        (None, true) => "scripted".into(),
        (None, false) => config.mode.as_str().into(),
    };
    Ok(RunSummary {
        mode,
        model_id: spec.map(|s| s.model_id.clone()).unwrap_or_default(),
        model_hash: spec.map(|s| s.model_hash.clone()).unwrap_or_default(),
        duration_s: elapsed.as_secs_f64(),
        ticks: stats.ticks,
        chunks_requested: stats.chunks_requested,
        chunks_received: stats.chunks_received,
        chunks_executed: stats.chunks_executed,
        chunks_dropped_late: stats.chunks_dropped_late,
        chunks_stale: stats.chunks_stale,
        server_rejections: stats.server_rejections,
        rejections_by_code: stats.rejections_by_code,
        chunks_too_old: stats.chunks_too_old,
        servo_overruns: stats.servo_overruns,
        driver_retries: stats.driver_retries,
        request_timeouts: stats.request_timeouts,
        deadline_misses: stats.deadline_misses,
        outage_steps: stats.outage_steps,
        executed_steps: StepCounts::of(&stats.executed_steps),
        transitions,
        chunk_transition: config.transition(),
        link_error: stats.link_error,
        longest_miss_streak: stats.longest_miss_streak,
        stall_fraction: if stats.ticks == 0 { 0.0 } else { stats.stall_ticks as f64 / stats.ticks as f64 },
        latency_ms: Percentiles::of(&stats.latency_ms),
        delay_steps: Percentiles::of(&stats.delay_steps),
        servo_lateness_us: Percentiles::of(&stats.lateness_us),
        servo_sched: Some(servo_sched),
        servo_cpu: pinned.as_ref().map(|p| p.report().clone()),
        // Read again at the end: MCL_FUTURE also locked what the run mapped since.
        memory_lock: locked.map(|at_start| crate::sched::memory_lock_state().unwrap_or(at_start)),
        interventions: stats.interventions,
        disconnects: stats.disconnects,
        sessions: stats.sessions,
        moves: stats.moves,
        samples_dropped: stats.samples_dropped,
        record_path: config.record.as_ref().map(|p| p.display().to_string()),
        record_messages,
        recording,
        stopped_because,
        teleop: teleop_summary,
        #[cfg(feature = "sim")]
        scripted: script_summary,
        #[cfg(feature = "sim")]
        task: None,
        ros: None,
        server: if serverless { String::new() } else { config.server.clone() },
        max_cut_share: config.max_cut_share,
        setting_notes: config.setting_notes(),
    })
}

impl Loop {
    fn control(&mut self, stop: &AtomicBool, progress: &mut Option<&mut dyn FnMut(&Progress)>) -> Result<(), RunError> {
        let total_ticks = (self.config.duration.as_secs_f64() * self.config.servo_hz).round() as u64;
        self.end_tick = total_ticks;
        let mut last_progress = Instant::now();
        let mut tick = 0;
        // Teleop records from the first tick (no spec to wait for).
        if let (TargetSource::Teleop(_), Some(path)) = (&self.targets, self.config.record.clone()) {
            self.start_teleop_recording(&path, 0)?;
        }
        #[cfg(feature = "sim")]
        if let (TargetSource::Scripted(_), Some(path)) = (&self.targets, self.config.record.clone()) {
            self.start_scripted_recording(&path, 0)?;
        }
        while tick < self.end_tick {
            if stop.load(Ordering::Relaxed) {
                self.stopped_because = Some("interrupted".into());
                break;
            }
            if let TargetSource::Teleop(t) = &self.targets
                && t.finished(Instant::now())
            {
                break;
            }
            let due = self.t0 + self.period.mul_f64(tick as f64);
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
            let late = Instant::now().saturating_duration_since(due);
            self.stats.lateness_us.push(late.as_secs_f64() * 1e6);
            // Late ticks run back-to-back to catch up with the tick timeline
            // (plans are laid out in ticks); the command filter rate-limits
            // on wall time, so they cannot move the hand faster. Counted.
            if late > self.period {
                self.stats.servo_overruns += 1;
            }
            self.stats.ticks += 1;
            self.tick(tick)?;
            if let Some(p) = progress.as_mut()
                && last_progress.elapsed() >= Duration::from_millis(250)
            {
                last_progress = Instant::now();
                let (connected, chunks_executed) = match &self.targets {
                    TargetSource::Policy => (self.link.is_some(), self.stats.chunks_executed),
                    TargetSource::Teleop(t) => (t.tracking(), t.updates()),
                    #[cfg(feature = "sim")]
                    TargetSource::Scripted(_) => (true, 0),
                };
                p(&Progress {
                    elapsed_s: self.t0.elapsed().as_secs_f64(),
                    connected,
                    chunks_executed,
                    deadline_misses: self.stats.deadline_misses,
                    interventions: self.stats.interventions.total(),
                    last_latency_ms: self.stats.last_latency_ms,
                });
            }
            tick += 1;
        }
        Ok(())
    }

    fn since_start(&self) -> Duration {
        self.t0.elapsed()
    }

    /// A transient driver failure (a timeout) is retried on the next tick, up
    /// to `max_driver_timeouts` in a row: nothing new is commanded meanwhile,
    /// so the hand holds its last target. Anything else, or too many in a
    /// row, ends the run.
    fn driver_failed(&mut self, e: DriverError) -> Result<(), RunError> {
        if e.is_transient() && self.driver_streak < self.config.max_driver_timeouts {
            self.driver_streak += 1;
            self.stats.driver_retries += 1;
            self.record.send(Record::Event(self.since_start(), "driver_retry".into(), e.to_string()));
            return Ok(());
        }
        Err(e.into())
    }

    fn tick(&mut self, tick: u64) -> Result<(), RunError> {
        let mut reading = match self.driver.read() {
            Ok(r) => r,
            Err(e) => return self.driver_failed(e),
        };
        self.tare.apply(&mut reading.tactile);
        match &mut self.targets {
            TargetSource::Policy => self.policy_inputs(tick, reading)?,
            TargetSource::Teleop(t) => {
                t.poll(self.t0);
                self.reading = Some(reading);
            }
            #[cfg(feature = "sim")]
            TargetSource::Scripted(_) => self.reading = Some(reading),
        }
        let result = match self.step_command(tick) {
            Ok(()) => {
                self.driver_streak = 0;
                Ok(())
            }
            Err(RunError::Driver(e)) => self.driver_failed(e),
            Err(e) => Err(e),
        };
        self.publish_state(tick);
        result
    }

    /// The policy source's part of a tick: stream the sample, take the
    /// link's events (chunks, sessions), switch plans, request the next chunk.
    fn policy_inputs(&mut self, tick: u64, reading: SensorReading) -> Result<(), RunError> {
        let t = self.since_start();
        if self.link.is_some() {
            let sample = SensorSample {
                step_index: tick,
                timestamp_ns: t.as_nanos() as u64,
                joint_positions: reading.joints.iter().map(|v| *v as f32).collect(),
                tactile: reading.tactile.to_vec(),
            };
            match self.to_link.try_send(ToLink::Sample(sample)) {
                Ok(()) => self.last_sample_tick = Some(tick),
                Err(_) => self.stats.samples_dropped += 1,
            }
        }
        self.reading = Some(reading);

        loop {
            match self.from_link.try_recv() {
                Ok(event) => self.on_link_event(tick, event)?,
                Err(crossbeam_channel::TryRecvError::Empty) => break,
                // The link thread is gone without saying why (it panicked):
                // no chunk can come any more. Hold, and end the run.
                Err(crossbeam_channel::TryRecvError::Disconnected) => {
                    self.on_link_event(tick, FromLink::Disconnected { reason: "the network thread ended".into() })?;
                    return Err(RunError::Stopped("the network thread ended unexpectedly; holding".into()));
                }
            }
        }
        if self.link.is_none() && self.first_spec.is_some() {
            self.stats.outage_ticks += 1;
        }
        self.maybe_switch(tick);
        self.maybe_request(tick)
    }

    /// Leaves this tick's state for the recording's frame sampler (a copy;
    /// never waits).
    fn publish_state(&self, tick: u64) {
        let Some(reading) = self.reading.as_ref().filter(|_| self.record.enabled()) else { return };
        let chunk = self.plan.as_ref().and_then(|plan| match plan.target_at(tick) {
            PlanTarget::Active { step, .. } => {
                Some(crate::record::ChunkStep { request_step: self.plan_request, step: u32::try_from(step).unwrap_or(u32::MAX) })
            }
            PlanTarget::Exhausted(_) => None,
        });
        self.record.publish(&crate::record::live::Snapshot {
            servo_tick: tick,
            joints: reading.joints,
            sampled_at: reading.timestamp,
            tactile: reading.tactile,
            targets: self.command,
            targets_at: self.last_sent,
            targets_tick: tick,
            chunk,
        });
    }

    /// Ends the outage in progress, if any: its held ticks count as control
    /// steps (rounded up, so any outage counts) in `outage_steps`.
    fn close_outage(&mut self) {
        let ticks = std::mem::take(&mut self.stats.outage_ticks);
        if ticks == 0 {
            return;
        }
        // One spec per run (a changed one stops it), so one step period.
        let ticks_per_step = self.first_spec.as_ref().map_or(1.0, |s| s.step_period_s * self.config.servo_hz).max(1e-9);
        self.stats.outage_steps += (ticks as f64 / ticks_per_step).ceil() as u64;
    }

    /// Counts the steps the current plan executed by `tick`, before it is
    /// replaced or dropped.
    fn finish_plan(&mut self, tick: u64) {
        if let Some(plan) = self.plan.take() {
            self.stats.plan_done(&plan, plan.steps_reached(tick));
        }
        self.plan_cut = false;
    }

    /// Async: the pending chunk takes over when the current plan has run its
    /// steps (step `K_exec` of its chunk, counted on the tick timeline), at
    /// once when there is no plan, it was cut by the guard, or it already ran
    /// out (the hand holds, so waiting gains nothing).
    fn maybe_switch(&mut self, tick: u64) {
        if self.pending.is_none() || self.plan_running(tick) {
            return;
        }
        if let Some(pending) = self.pending.take() {
            self.adopt(tick, pending);
        }
    }

    /// The current plan still has steps to run and was not cut by the guard.
    fn plan_running(&self, tick: u64) -> bool {
        !self.plan_cut && self.plan.as_ref().is_some_and(|p| matches!(p.target_at(tick), PlanTarget::Active { .. }))
    }
}
