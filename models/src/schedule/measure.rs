//! Measuring the candidates at warm-up: loading each one's pipelines, timing
//! every batch bucket in interleaved rounds on all of a candidate's workers
//! at once, the package's preprocessing, and the process's memory and CPU
//! clocks the table reports. The choice itself is the parent module's
//! ([`super::choose_with`]).

use std::sync::Arc;
use std::time::{Duration, Instant};

use super::{BucketCost, Candidate, Measured, Schedule, ServingCpu, TRANSPORT_CPU_PER_REQUEST, choose_with, latency_candidate};
use crate::batching::buckets;
use crate::camera::ImageData;
use crate::error::{LoadError, PackageError};
use crate::package::{Instruction, ModelPackage, ObservationRef, Prepared};
use crate::pipeline::{Pipeline, PipelineOptions, zero_batch};
use crate::runtime::Runtime;

/// Runs of each bucket per round at least, whatever the budget.
const MIN_RUNS: usize = 2;

/// Runs of bucket 1 per round at least: the single request decides whether
/// the latency set is kept ([`latency_candidate`]) and each batch's path
/// ([`crate::path`]), so its median gets more samples. With [`MIN_RUNS`] on
/// `small` (2 runs of about 10 ms in a 27 ms slot), one start in ten kept no
/// latency set although 1 x 2 is 40 % faster alone.
const MIN_SINGLE_RUNS: usize = 6;

/// Interleaved measuring rounds per candidate and bucket (see [`measure()`]).
const ROUNDS: usize = 3;

/// What to measure.
#[derive(Debug, Clone)]
pub struct SchedulePlan {
    /// The configurations to compare (see [`candidates`]).
    pub candidates: Vec<Candidate>,
    /// Cores to share between them.
    pub cores: usize,
    /// Largest batch bucket.
    pub max_batch: usize,
    /// Time for the timed runs of all candidates together (each bucket runs
    /// at least [`MIN_RUNS`] times, so a slow model can take longer; buckets
    /// after the first one over `latency_target` are not measured).
    pub budget: Duration,
    /// A batch longer than this is not counted in a configuration's capacity.
    pub latency_target: Duration,
    /// Keep the `1 x cores` candidate warm beside the chosen one as the
    /// latency path when its single request is faster ([`latency_candidate`]);
    /// it costs a second set of sessions in memory.
    pub latency_path: bool,
    /// The transport part of the serving CPU per request, measured at
    /// start-up (the server's loopback calls); `None`: [`TRANSPORT_CPU_PER_REQUEST`].
    pub transport: Option<Duration>,
}

/// The process's resident memory (`VmRSS`), bytes (Linux; `None` elsewhere).
pub fn resident_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let kib: u64 = status.lines().find_map(|l| l.strip_prefix("VmRSS:"))?.split_whitespace().next()?.parse().ok()?;
    Some(kib * 1024)
}

/// CPU time so far of every thread of this process alive now (Linux; `None`
/// elsewhere). Threads that have exited are not in it: see [`thread_cpu_time`].
pub fn process_cpu_time() -> Option<Duration> {
    let mut total = 0u64;
    for entry in std::fs::read_dir("/proc/self/task").ok()?.flatten() {
        total += schedstat_ns(&entry.path().join("schedstat"))?;
    }
    Some(Duration::from_nanos(total))
}

/// CPU time so far of the calling thread (Linux; `None` elsewhere).
pub fn thread_cpu_time() -> Option<Duration> {
    schedstat_ns(std::path::Path::new("/proc/thread-self/schedstat")).map(Duration::from_nanos)
}

fn schedstat_ns(path: &std::path::Path) -> Option<u64> {
    std::fs::read_to_string(path).ok()?.split_whitespace().next()?.parse().ok()
}

pub(crate) fn warm_up_failed(package: &ModelPackage, e: impl std::fmt::Display) -> LoadError {
    LoadError::Package(PackageError::Graph { path: package.dir().to_owned(), message: format!("warm-up failed: {e}") })
}

/// Loads every candidate of `plan` and primes it ([`Pipeline::prime`]; the
/// timed runs follow here), measures each bucket, and chooses ([`choose_with`]).
/// Returns the schedule, the chosen candidate's warm pipelines and, when
/// [`SchedulePlan::latency_path`] asks and it pays, the latency candidate's
/// one pipeline ([`latency_candidate`]); the others are dropped.
///
/// The candidates are measured in [`ROUNDS`] interleaved rounds (each round
/// every candidate, the order rotating), and each bucket's cost is the median
/// over its rounds: a disturbance of a second or so (another process, a
/// noisy host) then skews one round of one candidate, not the choice.
pub fn measure(
    package: &Arc<ModelPackage>,
    runtime: &Runtime,
    plan: &SchedulePlan,
) -> Result<(Schedule, Vec<Pipeline>, Option<Pipeline>), LoadError> {
    let started = Instant::now();
    let sizes = buckets(plan.max_batch);
    let slots = (plan.candidates.len() * sizes.len() * ROUNDS).max(1) as u32;
    let per_slot = plan.budget / slots;
    let options = PipelineOptions::from_env()?;
    let zero = package.empty_prepared();
    let mut loaded = Vec::with_capacity(plan.candidates.len());
    let mut memory = Vec::with_capacity(plan.candidates.len());
    for &candidate in &plan.candidates {
        let before = resident_bytes();
        let options = PipelineOptions { intra_threads: own_pool(candidate, runtime.shared_threads()), ..options };
        let mut pipelines = Vec::with_capacity(candidate.workers);
        for _ in 0..candidate.workers.max(1) {
            let mut p = Pipeline::load_with(package.clone(), runtime, options)?;
            p.prime(&sizes).map_err(|e| warm_up_failed(package, e))?;
            pipelines.push(p);
        }
        loaded.push(pipelines);
        memory.push(resident_bytes().zip(before).map(|(after, before)| after.saturating_sub(before)));
    }
    // samples[candidate][bucket]: one per round; buckets after the first one
    // over the latency target stay empty (a larger batch only runs longer:
    // not worth the warm-up time, and never run, as the policy skips
    // unmeasured buckets).
    let mut samples: Vec<Vec<Vec<BucketCost>>> = vec![vec![Vec::with_capacity(ROUNDS); sizes.len()]; loaded.len()];
    let mut measured_up_to = vec![sizes.len(); loaded.len()];
    for round in 0..ROUNDS {
        for k in 0..loaded.len() {
            let c = (k + round) % loaded.len();
            for (i, &b) in sizes.iter().enumerate().take(measured_up_to[c]) {
                let cost = time_bucket(&mut loaded[c], &zero, b, per_slot).map_err(|e| warm_up_failed(package, e))?;
                let over_target = cost.run > plan.latency_target;
                samples[c][i].push(cost);
                if round == 0 && over_target {
                    measured_up_to[c] = i + 1;
                    break;
                }
            }
        }
    }
    let measured: Vec<Measured> = plan
        .candidates
        .iter()
        .zip(&samples)
        .zip(memory)
        .map(|((&candidate, per_bucket), memory)| Measured {
            candidate,
            buckets: sizes.iter().zip(per_bucket).map(|(&b, rounds)| median_cost(b, rounds)).collect(),
            memory,
            rounds: (0..ROUNDS).map(|r| per_bucket.iter().filter_map(|rounds| rounds.get(r).copied()).collect()).collect(),
        })
        .collect();
    let serving = ServingCpu {
        preprocess: measure_preprocess(package).map_err(|e| warm_up_failed(package, e))?,
        transport: plan.transport.unwrap_or(TRANSPORT_CPU_PER_REQUEST),
        transport_measured: plan.transport.is_some(),
    };
    let chosen = choose_with(&measured, plan.cores, plan.latency_target, serving.per_request(), plan.latency_path);
    let latency = if plan.latency_path { latency_candidate(&measured, chosen, plan.cores) } else { None };
    let pipelines = std::mem::take(&mut loaded[chosen]);
    let latency_pipeline = latency.and_then(|i| loaded[i].pop());
    drop(loaded);
    let schedule =
        Schedule { measured, chosen, latency, cores: plan.cores, latency_target: plan.latency_target, serving, took: started.elapsed() };
    Ok((schedule, pipelines, latency_pipeline))
}

/// The intra-op pool of a candidate's sessions: the process's shared pool
/// (`None`) for one worker on as many threads as that pool has, else a pool
/// of their own per session. One shared pool for the four graphs of a
/// multi-threaded set: with a pool per session, each graph wakes helper
/// threads of its own, and on the 2-core box `small`'s backbone took 19-20 ms
/// on 1 x 2 with a pool per session against 12-14 ms on the shared pool (1 client, two
/// interleaved runs each, load average 4). A single-threaded set runs on the
/// calling thread either way.
fn own_pool(candidate: Candidate, shared_threads: usize) -> Option<usize> {
    let shared = candidate.workers == 1 && candidate.intra_threads > 1 && candidate.intra_threads == shared_threads;
    (!shared).then_some(candidate.intra_threads)
}

/// Timed runs of [`measure_preprocess`] (after one untimed).
const PREPROCESS_RUNS: usize = 15;

/// CPU time of preprocessing one observation of this package: the package's
/// own [`ModelPackage::prepare_into`] on what a client sends at the least, raw
/// RGB8 frames at each camera's wire size (JPEG adds its decoding), a full
/// tactile window and an instruction; the median wall time of
/// [`PREPROCESS_RUNS`] on the calling thread, which is its CPU time (one
/// thread computing, nothing waited on; the median drops a preemption). Not
/// the thread's CPU clock from `schedstat`: it advances at scheduler ticks,
/// and a run of 0.1 ms often reads 0.
pub fn measure_preprocess(package: &ModelPackage) -> Result<Duration, crate::error::InputError> {
    let frames: Vec<Vec<u8>> = package.cameras().iter().map(|c| vec![128; c.height as usize * c.width as usize * 3]).collect();
    let images: Vec<ImageData<'_>> =
        package.cameras().iter().zip(&frames).map(|(c, data)| ImageData::Rgb8 { width: c.width, height: c.height, data }).collect();
    let joints = vec![0.0; package.manifest().robot.joint_names.len()];
    let sample = vec![0.0; package.tactile().channels()];
    let tactile: Vec<&[f32]> = vec![&sample; package.tactile().window().max(1)];
    let obs = ObservationRef {
        instruction: Instruction::Text("roll the nori over the rice"),
        joints: &joints,
        tactile: &tactile,
        images: &images,
    };
    let mut out = package.empty_prepared();
    package.prepare_into(obs, &mut out)?;
    let mut runs = Vec::with_capacity(PREPROCESS_RUNS);
    for _ in 0..PREPROCESS_RUNS {
        let t0 = Instant::now();
        package.prepare_into(obs, &mut out)?;
        runs.push(t0.elapsed());
    }
    Ok(median(runs).unwrap_or_default())
}

/// The middle value (the upper one of an even count); `None` for no values.
fn median<T: Ord + Copy>(mut v: Vec<T>) -> Option<T> {
    v.sort_unstable();
    v.get(v.len() / 2).copied()
}

/// A bucket's cost over its rounds: the median run and the median CPU per
/// item; an unmeasured bucket (no rounds) has a zero run.
fn median_cost(batch: usize, rounds: &[BucketCost]) -> BucketCost {
    let run = median(rounds.iter().map(|r| r.run).collect()).unwrap_or_default();
    // A platform without per-thread CPU clocks has no CPU figure in any round.
    let cpu_per_item = median(rounds.iter().filter_map(|r| r.cpu_per_item).collect());
    BucketCost { batch, run, cpu_per_item }
}

/// One timing thread's runs and its own CPU time (`None` where the platform
/// has no per-thread clock).
type ThreadTiming = (Vec<Duration>, Option<Duration>);

/// Runs batches of `b` on every pipeline at once, each for `budget` and at
/// least [`MIN_RUNS`] times ([`MIN_SINGLE_RUNS`] for `b = 1`): the median run
/// and the CPU per item.
fn time_bucket(pipelines: &mut [Pipeline], zero: &Prepared, b: usize, budget: Duration) -> Result<BucketCost, crate::error::RunError> {
    let batch = zero_batch(zero, b);
    let barrier = std::sync::Barrier::new(pipelines.len());
    let cpu0 = process_cpu_time();
    // The pools' threads live on and are counted by `process_cpu_time`; the
    // timing threads exit before the second reading, so each reads its own.
    let results: Vec<Result<ThreadTiming, crate::error::RunError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = pipelines
            .iter_mut()
            .map(|p| {
                let batch = &batch;
                let barrier = &barrier;
                scope.spawn(move || {
                    barrier.wait();
                    let cpu0 = thread_cpu_time();
                    let start = Instant::now();
                    let mut runs = Vec::new();
                    let min_runs = if b == 1 { MIN_SINGLE_RUNS } else { MIN_RUNS };
                    while runs.len() < min_runs || start.elapsed() < budget {
                        let t = Instant::now();
                        p.run(batch)?;
                        runs.push(t.elapsed());
                    }
                    let cpu = thread_cpu_time().zip(cpu0).map(|(z, a)| z.saturating_sub(a));
                    Ok((runs, cpu))
                })
            })
            .collect();
        // A panic is a failure of the warm-up, never an empty (free-looking) measurement.
        handles.into_iter().map(|h| h.join().unwrap_or_else(|panic| Err(panicked(b, panic.as_ref())))).collect()
    });
    let cpu1 = process_cpu_time();
    let mut runs = Vec::new();
    let mut own = Some(Duration::ZERO);
    for r in results {
        let (r, cpu) = r?;
        runs.extend(r);
        own = own.zip(cpu).map(|(a, b)| a + b);
    }
    let items = (runs.len() * b.max(1)) as u32;
    let run = median(runs).unwrap_or_default();
    let cpu_per_item = match (cpu0, cpu1, own) {
        (Some(a), Some(z), Some(own)) if items > 0 => Some((z.saturating_sub(a) + own) / items),
        _ => None,
    };
    Ok(BucketCost { batch: b, run, cpu_per_item })
}

/// The error for a timing thread of bucket `b` that panicked with `payload`.
fn panicked(b: usize, payload: &(dyn std::any::Any + Send)) -> crate::error::RunError {
    let message = payload
        .downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "(no message)".to_owned());
    crate::error::RunError::Panicked { during: format!("schedule warm-up, timing batch {b}"), message }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(v: f64) -> Duration {
        Duration::from_secs_f64(v / 1e3)
    }

    #[test]
    fn a_panicking_timing_thread_is_an_error_naming_the_bucket_and_the_message() {
        for payload in [std::thread::spawn(|| panic!("ort exploded")).join(), std::thread::spawn(|| panic!("{} of {}", 3, 4)).join()] {
            let payload = payload.unwrap_err();
            let e = panicked(4, payload.as_ref()).to_string();
            assert!(e.starts_with("schedule warm-up, timing batch 4: a thread panicked: "), "{e}");
            assert!(e.ends_with("ort exploded") || e.ends_with("3 of 4"), "{e}");
        }
    }

    #[test]
    fn a_disturbed_round_does_not_move_a_bucket_cost() {
        let round = |run: f64, cpu: Option<f64>| BucketCost { batch: 1, run: ms(run), cpu_per_item: cpu.map(ms) };
        // The second round ran while something else took the cores.
        let cost = median_cost(1, &[round(16.0, Some(16.1)), round(22.3, Some(22.9)), round(16.4, Some(16.3))]);
        assert_eq!((cost.run, cost.cpu_per_item), (ms(16.4), Some(ms(16.3))));
        // No CPU clock: no CPU figure; no rounds (not measured): a zero run.
        assert_eq!(median_cost(1, &[round(5.0, None), round(6.0, None)]).cpu_per_item, None);
        assert_eq!(median_cost(8, &[]).run, Duration::ZERO);
    }

    #[test]
    fn one_worker_on_every_shared_thread_uses_the_shared_pool() {
        let c = |w, t| Candidate { workers: w, intra_threads: t };
        assert_eq!(own_pool(c(1, 2), 2), None);
        assert_eq!(own_pool(c(1, 2), 1), Some(2), "a shared pool of 1 thread cannot run 1 x 2");
        assert_eq!(own_pool(c(2, 1), 2), Some(1));
        assert_eq!(own_pool(c(1, 1), 1), Some(1));
        assert_eq!(own_pool(c(2, 4), 8), Some(4));
    }
}
