//! `rate` (open loop) and `concurrency` (closed loop) over Predict.

use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::{RwLock, Semaphore};

use super::backoff::ShedBackoff;
use super::report::{LevelReport, LevelSpan, Warmup};
use super::stats::{Outcome, Recorder};
use super::{Arrivals, ConcurrencyArgs, Pool, Progress, RateArgs, run_secs};
use tacsushi_client::payload::SplitMix64;
use tacsushi_client::proto::{ModelSpec, Observation};
use tacsushi_client::{ClientError, PolicyConnection};

/// One Predict of `obs` (built before `intended`, so the payload copy is not
/// timed), recorded into `rec`. Returns how it ended and the server's
/// back-off hint, if the refusal carried one.
#[allow(clippy::too_many_arguments)]
async fn one_predict(
    conn: &PolicyConnection,
    obs: Observation,
    timeout: Duration,
    origin: Instant,
    intended: Instant,
    rec: &Mutex<Recorder>,
    progress: &Progress,
) -> (Outcome, Option<Duration>) {
    let sent = Instant::now();
    progress.sent.fetch_add(1, Ordering::Relaxed);
    let result = conn.predict(obs, Some(timeout)).await;
    let hint = result.as_ref().err().and_then(ClientError::retry_after);
    let done = Instant::now();
    progress.done.fetch_add(1, Ordering::Relaxed);
    let (outcome, timings, msg) = match result {
        Ok(chunk) => (Outcome::Ok, chunk.timings, None),
        Err(e) => {
            progress.failed.fetch_add(1, Ordering::Relaxed);
            (Outcome::of(&e), None, Some(e.breakdown_key()))
        }
    };
    if let Ok(mut r) = rec.lock() {
        r.record(origin, intended, sent, done, Some(sent + timeout), outcome, timings, msg);
    }
    (outcome, hint)
}

/// Open-loop Predict at each rate.
pub(crate) async fn run_rate(
    conn: &PolicyConnection,
    spec: &Arc<ModelSpec>,
    args: &RateArgs,
    progress: &Arc<Progress>,
) -> anyhow::Result<(Vec<LevelReport>, Warmup)> {
    // The command line bounds these (usage errors); this guards other callers.
    anyhow::ensure!(
        !args.rate.is_empty() && args.rate.iter().all(|r| (super::RATE_MIN..=super::RATE_MAX).contains(r)),
        "--rate must be between {} and {}",
        super::RATE_MIN,
        super::RATE_MAX
    );
    let pool = Arc::new(Pool::new(spec, &args.common)?);
    let timeout = args.common.timeout;
    let mut rng = SplitMix64::seeded(args.common.seed);
    let mut levels = Vec::new();
    let mut warmup = Warmup::default();
    let mut next_index = 0u64;
    // The plot's clock: every level's latency over time on it, from the
    // run's first request (the first level's first send, at its origin).
    let zero = Instant::now();
    for (li, &rate) in args.rate.iter().enumerate() {
        progress.set_label(format!("rate {rate}/s ({}/{})", li + 1, args.rate.len()));
        let warm = if li == 0 { args.common.warmup } else { Duration::ZERO };
        let origin = Instant::now();
        let measure_start = origin + warm;
        let end = measure_start + args.duration;
        let rec = Arc::new(Mutex::new(Recorder::new()));
        let warm_rec = Arc::new(Mutex::new(Recorder::new()));
        let sem = Arc::new(Semaphore::new(args.max_in_flight as usize));
        let mut intended = origin;
        while intended < end {
            let obs = pool.get(next_index);
            next_index += 1;
            super::sleep_until_precise(intended).await;
            let permit = Arc::clone(&sem).acquire_owned().await?;
            let (conn, progress) = (conn.clone(), Arc::clone(progress));
            let target = if intended < measure_start { Arc::clone(&warm_rec) } else { Arc::clone(&rec) };
            let at = intended;
            tokio::spawn(async move {
                // Open loop: arrivals do not depend on answers, so a shed is not backed off.
                let _ = one_predict(&conn, obs, timeout, zero, at, &target, &progress).await;
                drop(permit);
            });
            let gap = match args.arrivals {
                Arrivals::Constant => 1.0 / rate,
                Arrivals::Poisson => -(1.0 - rng.next_f64()).ln() / rate,
            };
            intended += Duration::from_secs_f64(gap);
        }
        // Wait for everything in flight (bounded by the deadline plus a margin).
        let all = args.max_in_flight;
        let _ = tokio::time::timeout(timeout + Duration::from_secs(2), sem.acquire_many(all)).await;
        let finished = Instant::now();
        let r = rec.lock().map(|r| r.clone()).unwrap_or_default();
        let w = warm_rec.lock().map(|r| r.clone()).unwrap_or_default();
        warmup.requests += w.outcomes.requests;
        warmup.seconds += warm.as_secs_f64();
        // Throughput over the measured span, or longer when the server fell behind.
        let span = match (r.first, r.last) {
            (Some(a), Some(b)) => b.saturating_duration_since(a).as_secs_f64(),
            _ => 0.0,
        };
        let mut report = LevelReport::from_recorder(rate, &r, args.duration.as_secs_f64().max(span));
        report.span = Some(LevelSpan {
            start: run_secs(origin, zero),
            measured_from: run_secs(measure_start, zero),
            stats: (run_secs(measure_start, zero), run_secs(end, zero)),
            windows: Vec::new(),
            end: run_secs(finished.max(end), zero),
        });
        levels.push(report);
    }
    Ok((levels, warmup))
}

/// Points kept per level when its windows' timelines are joined (each
/// window's recorder thins its own beyond 20 000).
const LEVEL_TIMELINE_CAP: usize = 40_000;

/// The timelines of every window of a level, in time order, thinned evenly
/// to at most [`LEVEL_TIMELINE_CAP`] points.
fn all_windows_timeline<'a>(windows: impl Iterator<Item = &'a Recorder>) -> Vec<(f64, f64)> {
    let mut all: Vec<(f64, f64)> = windows.flat_map(|w| w.timeline.iter().copied()).collect();
    all.sort_by(|a, b| a.0.total_cmp(&b.0));
    let stride = all.len().div_ceil(LEVEL_TIMELINE_CAP).max(1);
    if stride > 1 {
        all = all.into_iter().step_by(stride).collect();
    }
    all
}

fn agree(a: f64, b: f64, tol: f64) -> bool {
    let m = a.abs().max(b.abs());
    m == 0.0 || (a - b).abs() / m <= tol
}

/// Work that runs while the first level's clients are held (none of their
/// requests in flight): before each of its windows and after its last.
/// `--floor`'s slices, so that the floor is measured between the windows it
/// is compared with.
pub(crate) type Interlude<'a> = &'a (dyn Fn() -> Pin<Box<dyn Future<Output = anyhow::Result<()>> + Send>> + Sync);

/// Holds the clients (waiting for the requests in flight), runs `interlude`,
/// and drops what those last requests recorded: they were sent before it,
/// so they belong to no window.
async fn hold_for(hold: &RwLock<()>, current: &Mutex<Recorder>, interlude: Interlude<'_>) -> anyhow::Result<()> {
    let held = hold.write().await;
    let result = interlude().await;
    let _ = std::mem::take(&mut *current.lock().expect("recorder lock"));
    drop(held);
    result
}

/// Closed-loop sweep; `interlude` runs between the first level's windows.
pub(crate) async fn run_concurrency(
    conn: &PolicyConnection,
    spec: &Arc<ModelSpec>,
    args: &ConcurrencyArgs,
    progress: &Arc<Progress>,
    interlude: Option<Interlude<'_>>,
) -> anyhow::Result<(Vec<LevelReport>, Warmup)> {
    anyhow::ensure!(!args.levels.is_empty() && args.levels.iter().all(|&l| l > 0), "--levels must be positive");
    anyhow::ensure!(!args.window.is_zero(), "--window must be > 0");
    let pool = Arc::new(Pool::new(spec, &args.common)?);
    let timeout = args.common.timeout;
    let mut levels = Vec::new();
    let mut warmup = Warmup::default();
    let counter = Arc::new(std::sync::atomic::AtomicU64::new(0));
    // The plot's clock, from the run's first request: the levels one after
    // the other on it, each with every window it measured.
    let zero = Instant::now();
    for (li, &level) in args.levels.iter().enumerate() {
        progress.set_label(format!("concurrency {level} ({}/{})", li + 1, args.levels.len()));
        let origin = Instant::now();
        let current = Arc::new(Mutex::new(Recorder::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let hold = Arc::new(RwLock::new(()));
        let interlude = interlude.filter(|_| li == 0);
        let mut workers = Vec::new();
        for client in 0..level {
            let (conn, pool, progress) = (conn.clone(), Arc::clone(&pool), Arc::clone(progress));
            let (current, stop, counter, hold) = (Arc::clone(&current), Arc::clone(&stop), Arc::clone(&counter), Arc::clone(&hold));
            // Each client's jitter from its own seed: the level, the client and --seed.
            let seed = args.common.seed ^ (u64::from(level) << 32 | u64::from(client)).wrapping_mul(0x9E37_79B9_7F4A_7C15);
            let mut backoff = ShedBackoff::new(args.on_shed, seed);
            workers.push(tokio::spawn(async move {
                while !stop.load(Ordering::Relaxed) {
                    let turn = hold.read().await;
                    let obs = pool.get(counter.fetch_add(1, Ordering::Relaxed));
                    let t0 = Instant::now();
                    let (outcome, hint) = one_predict(&conn, obs, timeout, zero, t0, &current, &progress).await;
                    drop(turn);
                    // Shed: wait as a client told to back off would (the wait is
                    // in no request's latency; the level reports it as backoff_ms).
                    if let Some(wait) = backoff.after(outcome == Outcome::Shed, hint) {
                        if let Ok(mut r) = current.lock() {
                            r.record_backoff(wait, hint.is_some());
                        }
                        tokio::time::sleep(wait).await;
                    }
                }
            }));
        }
        if li == 0 && !args.common.warmup.is_zero() {
            tokio::time::sleep(args.common.warmup).await;
            let w = std::mem::take(&mut *current.lock().expect("recorder lock"));
            warmup.requests += w.outcomes.requests;
            warmup.seconds += args.common.warmup.as_secs_f64();
        } else {
            // Discard what the ramp-up of this level recorded so far.
            let _ = std::mem::take(&mut *current.lock().expect("recorder lock"));
        }
        if let Some(interlude) = interlude {
            hold_for(&hold, &current, interlude).await?;
        }
        let mut windows: Vec<(Recorder, f64)> = Vec::new();
        let mut stable = false;
        let mut t_prev = Instant::now();
        let measured_from = t_prev;
        let mut window_ends: Vec<Instant> = Vec::new();
        while windows.len() < args.max_windows as usize {
            tokio::time::sleep(args.window).await;
            let w = std::mem::take(&mut *current.lock().expect("recorder lock"));
            let now = Instant::now();
            let secs = now.duration_since(t_prev).as_secs_f64();
            t_prev = now;
            window_ends.push(now);
            windows.push((w, secs));
            if let Some(interlude) = interlude {
                hold_for(&hold, &current, interlude).await?;
                t_prev = Instant::now();
            }
            if let [.., (a, sa), (b, sb)] = windows.as_slice() {
                let thr = |r: &Recorder, s: f64| r.outcomes.ok as f64 / s;
                if let (Some(pa), Some(pb)) = (a.p50_ms(), b.p50_ms())
                    && agree(pa, pb, args.stability)
                    && agree(thr(a, *sa), thr(b, *sb), args.stability)
                {
                    stable = true;
                    break;
                }
            }
        }
        stop.store(true, Ordering::Relaxed);
        for w in workers {
            let _ = tokio::time::timeout(timeout + Duration::from_secs(2), w).await;
        }
        let finished = Instant::now();
        let n = windows.len();
        // The statistics are the last two windows'; the plot has them all.
        let mut merged = Recorder::new();
        let mut secs = 0.0;
        for (w, s) in &windows[n.saturating_sub(2)..] {
            merged.merge(w);
            secs += s;
        }
        let mut report = LevelReport::from_recorder(f64::from(level), &merged, secs);
        report.timeline = all_windows_timeline(windows.iter().map(|(w, _)| w));
        let stats_from = match n {
            0..=2 => measured_from,
            _ => window_ends[n - 3],
        };
        report.span = Some(LevelSpan {
            start: run_secs(origin, zero),
            measured_from: run_secs(measured_from, zero),
            stats: (run_secs(stats_from, zero), window_ends.last().map_or(0.0, |&t| run_secs(t, zero))),
            windows: window_ends.iter().map(|&t| run_secs(t, zero)).collect(),
            end: run_secs(finished, zero),
        });
        report.windows = Some(n as u32);
        report.stable = Some(stable);
        levels.push(report);
    }
    Ok((levels, warmup))
}
