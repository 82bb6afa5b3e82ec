//! `robot`: virtual robots on Session streams, each on its own control clock.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::Context as _;

use super::report::{DelayStats, FigureStats, LevelReport, LevelSpan, RobotStats, SlackStats, TransitionStats, Warmup};
use super::stats::percentile;
use super::stats::{Outcome, Recorder};
use super::{Feed, Phases, Progress, RobotArgs, RobotMode, before, run_secs, until};
use tacsushi_client::payload::SplitMix64;
use tacsushi_client::proto::{Chunk, ChunkRequest, Image, ModelSpec};
use tacsushi_client::transitions::TransitionTracker;
use tacsushi_client::{ClientError, ImageFormat, PayloadGenerator, PolicyConnection, SessionEvent, SessionHandle};

/// Longest control step period taken from a spec.
const MAX_SPEC_PERIOD: Duration = Duration::from_secs(60);

/// Per-robot timing constants.
#[derive(Debug, Clone, Copy)]
struct Clock {
    period: Duration,
    exec: u32,
    horizon: u32,
    prefetch: u32,
    mode: RobotMode,
    sync_deadline: Duration,
    sample_period: Duration,
    timeout: Duration,
}

/// What one robot measured.
#[derive(Debug, Default)]
struct RobotResult {
    rec: Recorder,
    warm_chunks: u64,
    chunks: u64,
    late: u64,
    slack_ms: Vec<f64>,
    delay_steps: Vec<f64>,
    stall: Duration,
    longest_streak: u64,
    samples_sent: u64,
    samples_dropped: u64,
    transitions: TransitionTracker,
}

/// The raw chunk steps a virtual robot executes from the chunk it switches
/// to, as the executor picks them: `skip` steps elapsed since the request,
/// then `K_exec` (fewer when the horizon ends first); none when `K_exec` or
/// more steps elapsed (the executor drops such a chunk as late) or the
/// chunk is shorter than its claimed shape.
fn executed_rows(chunk: &Chunk, skip: usize, exec: usize) -> Vec<Vec<f64>> {
    let (horizon, dim) = (chunk.horizon as usize, chunk.action_dim as usize);
    if skip >= exec || dim == 0 {
        return Vec::new();
    }
    let end = (skip + exec).min(horizon);
    match chunk.targets.get(skip * dim..end * dim) {
        Some(rows) => rows.chunks_exact(dim).map(|row| row.iter().map(|&v| f64::from(v)).collect()).collect(),
        None => Vec::new(),
    }
}

struct Pending {
    intended: Instant,
    sent: Instant,
    deadline: Instant,
    startup: bool,
}

impl Clock {
    /// How long after its request a chunk asked for on schedule may arrive
    /// without a deadline miss. async: the request goes out `prefetch` steps
    /// before the switch (K_exec - prefetch steps into the chunk being
    /// executed), the deadline is when that chunk runs out (horizon steps in);
    /// sync: `--sync-deadline`.
    fn deadline_after_request(&self) -> Duration {
        match self.mode {
            RobotMode::Async => self.period * (self.horizon - self.exec + self.prefetch),
            RobotMode::Sync => self.sync_deadline,
        }
    }
}

/// `origin` is the level's start (the robots' clocks); `zero`, the run's
/// first request, is the clock of the latency timeline.
#[allow(clippy::too_many_arguments)]
async fn robot_loop(
    mut session: SessionHandle,
    feed: Feed,
    clock: Clock,
    origin: Instant,
    zero: Instant,
    phase: Duration,
    measure_start: Instant,
    end: Instant,
    progress: Arc<Progress>,
) -> RobotResult {
    let mut res = RobotResult::default();
    let p = clock.period;
    let steps = |n: u32| p * n;
    let mut sensor = tokio::time::interval_at((origin + phase).into(), clock.sample_period);
    sensor.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut sample_idx = 0u64;
    let mut last_sample: Option<u64> = None;
    let mut next_request_at: Option<Instant> = Some(origin + phase);
    let mut pending: Option<Pending> = None;
    // Start of the chunk being executed and when it runs out (async: horizon
    // steps; sync: the robot stops after K steps).
    let mut cur_start = origin + phase;
    let mut runout = origin + phase;
    let mut streak = 0u64;
    let mut req_no = 0usize;
    let far = end + Duration::from_secs(3600);
    // The last executed raw step (where the virtual hand is), and whether
    // the transition figures are measured yet (the warm-up's are not).
    let mut last_row: Option<Vec<f64>> = None;
    let mut measuring = false;

    loop {
        if pending.is_none() && next_request_at.is_none() {
            break;
        }
        let wake = next_request_at.unwrap_or(far);
        let give_up = pending.as_ref().map_or(far, |q| q.sent + clock.timeout.max(p * clock.horizon));
        tokio::select! {
            biased;
            ev = session.next_event(), if pending.is_some() => {
                let a = Instant::now();
                let Some(q) = pending.take() else { continue };
                match ev {
                    Ok(Some(SessionEvent::Chunk(chunk))) => {
                        progress.done.fetch_add(1, Ordering::Relaxed);
                        let counted = !q.startup && q.intended >= measure_start;
                        let late = a > q.deadline;
                        if counted {
                            res.chunks += 1;
                            let slack = if late {
                                -(a - q.deadline).as_secs_f64()
                            } else {
                                (q.deadline - a).as_secs_f64()
                            };
                            res.slack_ms.push(slack * 1e3);
                            res.delay_steps.push(((a - q.intended).as_secs_f64() / p.as_secs_f64()).ceil());
                            if a > runout {
                                res.stall += a - runout;
                            }
                            if late {
                                res.late += 1;
                                streak += 1;
                                res.longest_streak = res.longest_streak.max(streak);
                            } else {
                                streak = 0;
                            }
                            let outcome = if late { Outcome::Miss } else { Outcome::Ok };
                            res.rec.record(zero, q.intended, q.sent, a, Some(q.deadline), outcome, chunk.timings, None);
                        } else {
                            res.warm_chunks += 1;
                        }
                        // The executor switches to the new chunk.
                        let start = match clock.mode {
                            RobotMode::Async if !q.startup => (cur_start + steps(clock.exec)).max(a),
                            _ => a,
                        };
                        cur_start = start;
                        if counted && !measuring {
                            res.transitions.discard_figures();
                            measuring = true;
                        }
                        let skip = match clock.mode {
                            RobotMode::Async => (start.saturating_duration_since(q.intended).as_secs_f64() / p.as_secs_f64()).floor() as usize,
                            RobotMode::Sync => 0,
                        };
                        let rows = executed_rows(&chunk, skip, clock.exec as usize);
                        if let Some(first) = rows.first() {
                            let from = last_row.take().unwrap_or_else(|| first.clone());
                            res.transitions.plan_finished(&from, &rows);
                            last_row = rows.last().cloned();
                        }
                        let (next, out) = match clock.mode {
                            RobotMode::Async => (
                                start + steps(clock.exec.saturating_sub(clock.prefetch)),
                                start + steps(clock.horizon),
                            ),
                            RobotMode::Sync => (start + steps(clock.exec), start + steps(clock.exec)),
                        };
                        runout = out;
                        next_request_at = (next < end).then_some(next);
                    }
                    Ok(Some(SessionEvent::Error(e))) => {
                        if session.outstanding() > 0 {
                            // A refused sample, not the answer: keep waiting.
                            res.rec.record(zero, a, a, a, None, Outcome::Error, None,
                                Some(format!("sample refused: {}: {}", e.field, e.message)));
                            pending = Some(q);
                            continue;
                        }
                        progress.failed.fetch_add(1, Ordering::Relaxed);
                        let err = ClientError::Rejected { field: e.field, message: e.message, code: e.code, step_index: e.step_index };
                        if !q.startup && q.intended >= measure_start {
                            res.rec.record(zero, q.intended, q.sent, a, Some(q.deadline), Outcome::of(&err), None, Some(err.breakdown_key()));
                        }
                        // Retry at the next control step.
                        let next = a + p;
                        next_request_at = (next < end).then_some(next);
                    }
                    Ok(None) => {
                        res.rec.record(zero, q.intended, q.sent, a, None, Outcome::Error, None,
                            Some("session ended by the server".into()));
                        break;
                    }
                    Err(e) => {
                        res.rec.record(zero, q.intended, q.sent, a, Some(q.deadline), Outcome::of(&e), None, Some(e.breakdown_key()));
                        break;
                    }
                }
            }
            _ = sensor.tick() => {
                let mut sample = feed.sensor_sample(sample_idx);
                sample.timestamp_ns = u64::try_from(origin.elapsed().as_nanos()).unwrap_or(u64::MAX);
                match session.try_send_sample(sample) {
                    Ok(true) => {
                        last_sample = Some(sample_idx);
                        res.samples_sent += 1;
                    }
                    Ok(false) => res.samples_dropped += 1,
                    Err(e) => {
                        res.rec.record(zero, Instant::now(), Instant::now(), Instant::now(), None,
                            Outcome::Error, None, Some(format!("sample: {e}")));
                        break;
                    }
                }
                sample_idx += 1;
            }
            _ = tokio::time::sleep_until(before(wake).into()), if pending.is_none() && next_request_at.is_some() => {
                until(wake).await;
                let intended = wake;
                let step = match last_sample {
                    Some(s) => s,
                    None => {
                        let mut sample = feed.sensor_sample(sample_idx);
                        sample.timestamp_ns = u64::try_from(origin.elapsed().as_nanos()).unwrap_or(u64::MAX);
                        if session.send_sample(sample).await.is_err() {
                            break;
                        }
                        res.samples_sent += 1;
                        last_sample = Some(sample_idx);
                        sample_idx += 1;
                        sample_idx - 1
                    }
                };
                let request = ChunkRequest { step_index: step, images: feed.images(req_no, step), ..Default::default() };
                req_no += 1;
                let sent = Instant::now();
                if let Err(e) = session.request_chunk(request).await {
                    res.rec.record(zero, intended, sent, sent, None, Outcome::Error, None, Some(e.to_string()));
                    break;
                }
                progress.sent.fetch_add(1, Ordering::Relaxed);
                let startup = req_no == 1;
                let deadline = match clock.mode {
                    RobotMode::Async => runout,
                    RobotMode::Sync => intended + clock.sync_deadline,
                };
                next_request_at = None;
                pending = Some(Pending { intended, sent, deadline, startup });
            }
            _ = tokio::time::sleep_until(give_up.into()), if pending.is_some() => {
                if let Some(q) = pending.take() {
                    res.rec.record(zero, q.intended, q.sent, Instant::now(), None, Outcome::Error, None,
                        Some(format!("no chunk within {:?}", give_up - q.sent)));
                }
                break;
            }
        }
    }
    let _ = tokio::time::timeout(Duration::from_secs(2), session.close()).await;
    res
}

fn pct(sorted: &[f64], q: f64) -> f64 {
    percentile(sorted, q).unwrap_or(0.0)
}

/// Runs each robot count for `--duration`.
pub(crate) async fn run_robots(
    conn: &PolicyConnection,
    spec: &Arc<ModelSpec>,
    args: &RobotArgs,
    progress: &Arc<Progress>,
) -> anyhow::Result<(Vec<LevelReport>, Warmup)> {
    // The command line bounds these (usage errors); this guards other callers.
    anyhow::ensure!(args.robots.iter().all(|&n| n > 0), "--robots must be positive");
    anyhow::ensure!(
        (super::SENSOR_HZ_MIN..=super::SENSOR_HZ_MAX).contains(&args.sensor_hz),
        "--sensor-hz must be between {} and {}",
        super::SENSOR_HZ_MIN,
        super::SENSOR_HZ_MAX
    );
    anyhow::ensure!(args.step_period.is_none_or(|p| !p.is_zero()), "--step-period must be > 0");
    let period = match args.step_period {
        Some(p) => p,
        // validate_spec refused a non-finite or non-positive period; a huge one is refused here.
        None => {
            Duration::try_from_secs_f64(spec.step_period_s).ok().filter(|p| !p.is_zero() && *p <= MAX_SPEC_PERIOD).with_context(|| {
                format!(
                    "ModelSpec.step_period_s is {} s; robot mode needs 0 < period <= {} s (or --step-period)",
                    spec.step_period_s,
                    MAX_SPEC_PERIOD.as_secs()
                )
            })?
        }
    };
    let horizon = spec.horizon.max(1);
    let exec = args.exec_steps.unwrap_or(spec.default_exec_steps).clamp(1, horizon);
    let clock = Clock {
        period,
        exec,
        horizon,
        prefetch: args.prefetch_steps.min(exec),
        mode: args.mode,
        sync_deadline: args.sync_deadline.unwrap_or(period),
        sample_period: Duration::from_secs_f64(1.0 / args.sensor_hz),
        timeout: args.common.timeout,
    };
    let format = if args.common.jpeg { ImageFormat::Jpeg } else { ImageFormat::Raw };
    let replay = super::load_replay(spec, &args.common)?;
    let mut rng = SplitMix64::seeded(args.common.seed ^ 0xA5A5);
    let mut levels = Vec::new();
    let mut warmup = Warmup::default();
    // The plot's clock: the run's first request (set at the first level).
    let mut zero: Option<Instant> = None;
    for (li, &n) in args.robots.iter().enumerate() {
        progress.set_label(format!("robots {n} ({}/{})", li + 1, args.robots.len()));
        let mut sessions = Vec::new();
        for r in 0..n {
            let gen_ = PayloadGenerator::new(Arc::clone(spec), args.common.seed + u64::from(r)).with_image_format(format);
            let instruction = replay.as_ref().map_or(gen_.instruction(), |p| p.instruction()).to_owned();
            let session = conn
                .open_session(&instruction, gen_.actuator_names())
                .await
                .with_context(|| format!("robot {r}: cannot open a session"))?;
            let feed = match &replay {
                // Robot r starts r/N of the way into the recording.
                Some(p) => Feed::Replay { replay: Arc::clone(p), offset: p.samples() as u64 * u64::from(r) / u64::from(n) },
                None => {
                    let images: Vec<Vec<Image>> = (0..u64::from(args.common.payloads)).map(|i| gen_.images(i * 7)).collect();
                    Feed::Synthetic { gen_, images }
                }
            };
            sessions.push((session, feed));
        }
        let origin = Instant::now();
        let measure_start = origin + args.common.warmup;
        let end = measure_start + args.duration;
        let phases: Vec<Duration> = sessions
            .iter()
            .map(|_| match args.phases {
                Phases::Aligned => Duration::ZERO,
                Phases::Random => (period * exec).mul_f64(rng.next_f64()),
            })
            .collect();
        // Each robot's first request is at its phase.
        let first_request = origin + phases.iter().copied().min().unwrap_or_default();
        let zero = *zero.get_or_insert(first_request);
        let mut tasks = Vec::new();
        for ((session, feed), phase) in sessions.into_iter().zip(phases) {
            tasks.push(tokio::spawn(robot_loop(session, feed, clock, origin, zero, phase, measure_start, end, Arc::clone(progress))));
        }
        let mut rec = Recorder::new();
        let mut stats = RobotStats {
            robots: n,
            mode: match args.mode {
                RobotMode::Sync => "sync".into(),
                RobotMode::Async => "async".into(),
            },
            step_period_ms: period.as_secs_f64() * 1e3,
            exec_steps: exec,
            horizon,
            ..RobotStats::default()
        };
        let (mut slack, mut delay, mut stall) = (Vec::new(), Vec::new(), Duration::ZERO);
        let (mut jumps, mut cosines, mut accels) = (Vec::new(), Vec::new(), Vec::new());
        for t in tasks {
            let r = t.await.context("robot task panicked")?;
            rec.merge(&r.rec);
            warmup.requests += r.warm_chunks;
            stats.chunks += r.chunks;
            stats.deadline_misses += r.late;
            stats.longest_miss_streak = stats.longest_miss_streak.max(r.longest_streak);
            stats.samples_sent += r.samples_sent;
            stats.samples_dropped += r.samples_dropped;
            slack.extend(r.slack_ms);
            delay.extend(r.delay_steps);
            stall += r.stall;
            jumps.extend_from_slice(r.transitions.jumps());
            cosines.extend_from_slice(r.transitions.cosines());
            accels.extend_from_slice(r.transitions.accels());
        }
        let finished = Instant::now();
        warmup.seconds += args.common.warmup.as_secs_f64();
        slack.sort_by(f64::total_cmp);
        delay.sort_by(f64::total_cmp);
        stats.transitions = TransitionStats {
            boundary_jump_rad: FigureStats::of(&jumps),
            boundary_velocity_cosine: FigureStats::of(&cosines),
            intra_chunk_accel_rad: FigureStats::of(&accels),
        };
        stats.miss_rate = if stats.chunks > 0 { stats.deadline_misses as f64 / stats.chunks as f64 } else { 0.0 };
        stats.slack_ms = SlackStats { p50: pct(&slack, 0.5), p1: pct(&slack, 0.01), min: slack.first().copied().unwrap_or(0.0) };
        stats.delay_steps = DelayStats { p50: pct(&delay, 0.5), p99: pct(&delay, 0.99), max: delay.last().copied().unwrap_or(0.0) };
        let robot_time = args.duration.as_secs_f64() * f64::from(n);
        stats.stall_fraction = if robot_time > 0.0 { (stall.as_secs_f64() / robot_time).min(1.0) } else { 0.0 };
        let secs = args.duration.as_secs_f64();
        let mut level = LevelReport::from_recorder(f64::from(n), &rec, secs);
        level.throughput_rps = stats.chunks as f64 / secs.max(1e-9);
        level.robot = Some(stats);
        level.deadline_ms = Some(clock.deadline_after_request().as_secs_f64() * 1e3);
        let measured_from = run_secs(measure_start.max(first_request), zero);
        level.span = Some(LevelSpan {
            start: run_secs(first_request, zero),
            measured_from,
            // A robot stops once its next request would fall past `end`, so the
            // level can finish a little before it: the span ends when it did (the
            // next level starts after that, never before).
            stats: (measured_from, run_secs(end.min(finished), zero)),
            windows: Vec::new(),
            end: run_secs(finished, zero),
        });
        levels.push(level);
    }
    Ok((levels, warmup))
}
