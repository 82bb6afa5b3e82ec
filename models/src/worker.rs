//! Owner threads for pipelines, with dynamic batching.
//!
//! Each thread owns one [`Pipeline`] (its sessions need `&mut`) and takes jobs
//! from one bounded queue shared by all workers; callers hold a cheap,
//! cloneable [`InferenceHandle`] and nothing on this path takes a lock.
//!
//! A worker that has work gathers more before it runs:
//! - everything already waiting, up to `max_batch`;
//! - then, while other requests are still being prepared (announced with a
//!   [`Ticket`] but not yet submitted), it waits for them, at most `max_wait`
//!   counted from the oldest job's submission, and never past what the earliest
//!   deadline allows. A lone robot therefore never waits for company that is
//!   not coming.
//!
//! Before computing, jobs whose caller went away (cancelled call, closed
//! session) are skipped, and jobs whose deadline can no longer be met are
//! answered [`RunError::DeadlineExceeded`] without being computed. The batch
//! then runs on the largest warmed-up bucket that fits
//! ([`crate::batching`]); the rest wait for the next run, first in line.
//!
//! With a latency lane ([`WorkerPool::start_scheduled`] when the schedule
//! keeps one), each batch also gets its path ([`crate::path`]): the worker
//! that formed it runs it on its own sessions or on the lane's all-core set,
//! never both paths at once. A lone job with nothing queued or announced
//! skips batch assembly altogether: no wait for company, no cost table.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender, TrySendError};
use tokio::sync::oneshot;

use crate::batching::{self, BatchPolicy, CostModel, buckets};
use crate::error::{LoadError, RunError, RuntimeError};
use crate::package::{ModelPackage, Prepared};
use crate::path::{ComputePath, Gate, PathCosts};
use crate::pipeline::{Pipeline, PipelineOptions, StageTimes};
use crate::runtime::Runtime;
use crate::schedule::{self, Schedule, SchedulePlan};

mod handle;
mod owner;

pub use handle::{InferenceHandle, Pending, Ticket};
use handle::{Message, Shared};
use owner::Worker;

/// Sizing of the worker pool and its batching.
#[derive(Debug, Clone, Copy)]
pub struct WorkerConfig {
    /// Owner threads, each with its own copy of the four sessions.
    pub workers: usize,
    /// Largest batch one run takes from the queue.
    pub max_batch: usize,
    /// Jobs waiting beyond this are refused at once (overload), never queued forever.
    pub queue_capacity: usize,
    /// Longest a job waits for others to join its batch, counted from its
    /// submission. Zero: run whatever is waiting at once.
    pub max_wait: Duration,
    /// An idle worker woken by an announced request ([`InferenceHandle::announce`])
    /// spins (yielding) for its job at most this long, instead of sleeping
    /// until the job is queued, so that its wake-up overlaps the request's
    /// preprocessing. Only when preprocessing usually takes less than this
    /// (spinning through a long one would only burn a core). Zero: never.
    pub spin: Duration,
    /// How batches are sized: greedy (whatever is waiting, up to `max_batch`)
    /// or measured (only the batches the cost model says pay).
    pub policy: BatchPolicy,
}

/// Default [`WorkerConfig::spin`]: off. Measured on the shared 2-core host
/// (tests/benches/serving.rs, section 2b, tiny, 150 rounds): 200 µs of spin
/// cut the median queue time from 31 to 16 µs but not the round trip (0.562
/// against 0.566 ms), and made its p90 worse (2.47 against 0.95 ms) and the
/// owner thread's CPU per call higher (223 against 169 µs): a spinning
/// thread takes the core the request's own preprocessing needs, and the
/// scheduler then makes it wait its turn. Again on the quiet host (load
/// below 1.5), eight runs of the same section: the spin lost 58, 15, 24, 34
/// and 50 µs of median round trip and gained 74, 33 and 32 µs, no steady
/// gain for a core it keeps busy; a variant that stopped spinning for 100 ms
/// whenever a yield gave the core away lost in both of its runs (58, 24 µs).
/// Worth trying on a host with a spare core per worker.
pub const DEFAULT_SPIN: Duration = Duration::ZERO;

impl Default for WorkerConfig {
    fn default() -> Self {
        Self {
            workers: 1,
            max_batch: 8,
            queue_capacity: 64,
            max_wait: Duration::from_millis(2),
            spin: DEFAULT_SPIN,
            policy: BatchPolicy::Greedy,
        }
    }
}

/// The chunk of one job, and where its time went.
#[derive(Debug, Clone)]
pub struct JobOutput {
    /// `horizon * action_dim` un-normalised targets.
    pub actions: Vec<f32>,
    /// Time between submission and the start of its batch.
    pub queue: Duration,
    /// Per-graph times of its batch.
    pub times: StageTimes,
    /// Size of the batch it ran in.
    pub batch_size: usize,
    /// When its batch finished computing, just before the replies were sent:
    /// the caller's clock from here on is the reply hand-off (a wake-up).
    pub finished: Instant,
}

/// Why a job was not computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DropReason {
    /// The caller stopped waiting (cancelled call, closed session).
    Cancelled,
    /// Its deadline could not be met any more.
    DeadlineExceeded,
}

/// One batch that ran.
#[derive(Debug, Clone, Copy)]
pub struct BatchReport {
    /// Jobs in the batch.
    pub size: usize,
    /// Per-graph times.
    pub times: StageTimes,
    /// Wall time of the whole run.
    pub took: Duration,
    /// The session set it ran on.
    pub path: ComputePath,
}

/// Receives what the workers do, for metrics. Called on the worker threads:
/// keep it cheap (atomic counters, histograms).
pub trait WorkerObserver: Send + Sync + 'static {
    /// A batch ran successfully.
    fn batch(&self, report: &BatchReport);
    /// A job was dropped before compute.
    fn dropped(&self, reason: DropReason);
}

/// An observer that ignores everything.
#[derive(Debug, Default)]
pub struct NoObserver;

impl WorkerObserver for NoObserver {
    fn batch(&self, _: &BatchReport) {}
    fn dropped(&self, _: DropReason) {}
}

/// The running owner threads. Dropping the pool closes the queue; the threads
/// finish the jobs already queued and exit.
pub struct WorkerPool {
    handle: InferenceHandle,
    threads: Vec<JoinHandle<()>>,
    config: WorkerConfig,
    lane: Option<Arc<LatencyLane>>,
}

/// A latency set given rather than measured ([`WorkerPool::start_with_latency_set`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LatencySet {
    /// Intra-op threads of its sessions (the host's cores, typically).
    pub threads: usize,
    /// The costs each batch's path is chosen on.
    pub costs: PathCosts,
}

/// The latency path's session set (every core as intra-op threads), shared
/// by the workers behind the [`Gate`] that picks each batch's path.
struct LatencyLane {
    gate: Gate,
    /// Only the batch holding the gate's latency entry locks it: never contended.
    pipeline: std::sync::Mutex<Pipeline>,
    /// Its own run times (the workers' model holds theirs).
    cost: CostModel,
}

impl WorkerPool {
    /// [`start_observed`](Self::start_observed) without an observer.
    pub fn start(package: Arc<ModelPackage>, runtime: &Runtime, config: WorkerConfig) -> Result<Self, LoadError> {
        Self::start_observed(package, runtime, config, Arc::new(NoObserver))
    }

    /// Loads one pipeline per worker, warms each up at every bucket size (which
    /// also seeds the cost model), then starts the threads. Returns only when
    /// every worker is warm.
    pub fn start_observed(
        package: Arc<ModelPackage>,
        runtime: &Runtime,
        config: WorkerConfig,
        observer: Arc<dyn WorkerObserver>,
    ) -> Result<Self, LoadError> {
        let config = WorkerConfig { max_batch: config.max_batch.max(1), ..config };
        let (pipelines, cost) = warm_workers(&package, runtime, &config)?;
        Self::spawn(pipelines, config, cost, observer, None)
    }

    /// [`start_observed`](Self::start_observed) plus a latency set of
    /// `set.threads` intra-op threads beside the workers, each batch's path
    /// chosen on `set.costs` ([`crate::path`]): for embedders and tests that
    /// know their costs; the server measures them ([`start_scheduled`](Self::start_scheduled)).
    pub fn start_with_latency_set(
        package: Arc<ModelPackage>,
        runtime: &Runtime,
        config: WorkerConfig,
        observer: Arc<dyn WorkerObserver>,
        set: LatencySet,
    ) -> Result<Self, LoadError> {
        let config = WorkerConfig { max_batch: config.max_batch.max(1), ..config };
        let (pipelines, cost) = warm_workers(&package, runtime, &config)?;
        let sizes = buckets(config.max_batch);
        let options = PipelineOptions { intra_threads: Some(set.threads.max(1)), ..PipelineOptions::from_env()? };
        let mut latency = Pipeline::load_with(package.clone(), runtime, options)?;
        let lane_cost = CostModel::new(&sizes);
        for (n, took) in latency.warm_up(&sizes).map_err(|e| schedule::warm_up_failed(&package, e))? {
            lane_cost.observe(n, took);
        }
        let lane = LatencyLane { gate: Gate::new(set.costs), pipeline: std::sync::Mutex::new(latency), cost: lane_cost };
        Self::spawn(pipelines, config, cost, observer, Some(Arc::new(lane)))
    }

    /// Measures the candidate configurations of `plan` ([`crate::schedule`]),
    /// then runs the chosen one: its workers and threads, buckets up to
    /// `plan.max_batch`, the cost model seeded with its table. `config` gives
    /// the queue, the waits, the spin and the batching policy (measured, or
    /// greedy for an explicit `--max-batch`); its `workers` and `max_batch`
    /// are replaced by the schedule's. When the schedule keeps a latency set
    /// ([`Schedule::latency`]), it serves the batches [`crate::path`] gives it.
    pub fn start_scheduled(
        package: Arc<ModelPackage>,
        runtime: &Runtime,
        config: WorkerConfig,
        observer: Arc<dyn WorkerObserver>,
        plan: &SchedulePlan,
    ) -> Result<(Self, Schedule), LoadError> {
        let (schedule, pipelines, latency) = schedule::measure(&package, runtime, plan)?;
        let chosen = schedule.chosen();
        let sizes = buckets(plan.max_batch);
        let seeded = |m: &schedule::Measured| {
            let cost = CostModel::new(&sizes);
            for b in m.buckets.iter().filter(|b| !b.run.is_zero()) {
                cost.observe(b.batch, b.run);
            }
            cost
        };
        let cost = Arc::new(seeded(chosen));
        let lane = match (latency, schedule.latency.and_then(|i| schedule.measured.get(i))) {
            (Some(pipeline), Some(m)) => {
                let costs = PathCosts { latency: m.single(), throughput: chosen.single(), workers: chosen.candidate.workers };
                Some(Arc::new(LatencyLane { gate: Gate::new(costs), pipeline: std::sync::Mutex::new(pipeline), cost: seeded(m) }))
            }
            _ => None,
        };
        // `spawn` takes the workers from the pipelines (the chosen candidate's).
        let config = WorkerConfig { max_batch: plan.max_batch, ..config };
        Ok((Self::spawn(pipelines, config, cost, observer, lane)?, schedule))
    }

    /// Starts one owner thread per warm pipeline.
    fn spawn(
        pipelines: Vec<Pipeline>,
        config: WorkerConfig,
        cost: Arc<CostModel>,
        observer: Arc<dyn WorkerObserver>,
        lane: Option<Arc<LatencyLane>>,
    ) -> Result<Self, LoadError> {
        let workers = pipelines.len().max(1);
        let config = WorkerConfig { workers, max_batch: config.max_batch.max(1), ..config };
        let sizes = buckets(config.max_batch);
        let (tx, rx) = crossbeam_channel::bounded::<Message>(config.queue_capacity.max(1));
        let shared = Arc::new(Shared::new(workers, config.spin));
        let mut threads = Vec::with_capacity(workers);
        for (i, pipeline) in pipelines.into_iter().enumerate() {
            let worker = Worker {
                index: i,
                rx: rx.clone(),
                shared: shared.clone(),
                config,
                buckets: sizes.clone(),
                cost: cost.clone(),
                observer: observer.clone(),
                lane: lane.clone(),
            };
            let thread = std::thread::Builder::new()
                .name(format!("tacsushi-infer-{i}"))
                .spawn(move || worker.run(pipeline))
                .map_err(|e| LoadError::Runtime(RuntimeError::Environment(format!("cannot spawn worker: {e}"))))?;
            threads.push(thread);
        }
        let mut handle = InferenceHandle::new(tx, shared, cost, workers, config.max_batch, config.policy);
        handle.latency_single = lane.as_ref().map(|l| l.gate.costs().latency);
        Ok(Self { handle, threads, config, lane })
    }

    /// The costs the latency path is chosen on, when the pool keeps one.
    pub fn latency_path(&self) -> Option<PathCosts> {
        self.lane.as_ref().map(|l| l.gate.costs())
    }

    /// The configuration the pool runs (after [`start_scheduled`](Self::start_scheduled), the schedule's).
    pub fn config(&self) -> WorkerConfig {
        self.config
    }

    /// A handle to submit jobs.
    pub fn handle(&self) -> InferenceHandle {
        self.handle.clone()
    }

    /// Lets the workers finish what is queued, then stops them and waits.
    /// Jobs submitted afterwards fail with [`RunError::WorkerGone`].
    pub fn shutdown(self) {
        let Self { handle, threads, .. } = self;
        for _ in &threads {
            let _ = handle.tx.send(Message::Stop);
        }
        for t in threads {
            let _ = t.join();
        }
    }
}

/// `config.workers` pipelines (at least one), each loaded and warmed up over
/// the batch buckets up to `config.max_batch`, and the cost model their
/// warm-up seeded.
fn warm_workers(
    package: &Arc<ModelPackage>,
    runtime: &Runtime,
    config: &WorkerConfig,
) -> Result<(Vec<Pipeline>, Arc<CostModel>), LoadError> {
    let sizes = buckets(config.max_batch);
    let cost = Arc::new(CostModel::new(&sizes));
    let mut pipelines = Vec::with_capacity(config.workers.max(1));
    for _ in 0..config.workers.max(1) {
        let mut pipeline = Pipeline::load(package.clone(), runtime)?;
        for (n, took) in pipeline.warm_up(&sizes).map_err(|e| schedule::warm_up_failed(package, e))? {
            cost.observe(n, took);
        }
        pipelines.push(pipeline);
    }
    Ok((pipelines, cost))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A handle on a queue of `capacity` that no worker reads (the receiver is
    /// returned, so sends do not fail), with the cost model seeded from
    /// `costs`: admission alone, without threads, graphs or clocks.
    fn detached(capacity: usize, costs: &[(usize, Duration)], lanes: usize, policy: BatchPolicy) -> (InferenceHandle, Receiver<Message>) {
        let sizes: Vec<usize> = costs.iter().map(|c| c.0).collect();
        let cost = Arc::new(CostModel::new(&sizes));
        for &(b, took) in costs {
            cost.observe(b, took);
        }
        let (tx, rx) = crossbeam_channel::bounded(capacity);
        let shared = Arc::new(Shared::new(1, Duration::ZERO));
        let max_batch = sizes.last().copied().unwrap_or(1);
        (InferenceHandle::new(tx, shared, cost, lanes, max_batch, policy), rx)
    }

    fn job() -> Prepared {
        Prepared { images: Vec::new(), tokens: Vec::new(), joints: Vec::new(), tactile: Vec::new() }
    }

    /// Submits until the first refusal (at most `limit`); returns how many
    /// were queued and the refusal.
    fn fill(handle: &InferenceHandle, limit: usize) -> (usize, Option<RunError>, Vec<Pending>) {
        let mut pending = Vec::new();
        for _ in 0..limit {
            match handle.submit(job(), None) {
                Ok(p) => pending.push(p),
                Err(e) => return (pending.len(), Some(e), pending),
            }
        }
        (pending.len(), None, pending)
    }

    fn ms(v: u64) -> Duration {
        Duration::from_millis(v)
    }

    #[test]
    fn a_job_is_shed_when_its_expected_wait_exceeds_the_bound_not_only_on_a_full_queue() {
        // 12 ms a job (a compute-bound CPU: batching does not pay), a queue of 64.
        let cpu = [(1, ms(12)), (2, ms(24)), (4, ms(48)), (8, ms(96))];
        let (handle, _rx) = detached(64, &cpu, 1, BatchPolicy::Measured);
        // Without a bound, only the full queue refuses: the 64th job would wait 63 x 12 ms.
        let (queued, refusal, _held) = fill(&handle, 100);
        assert_eq!(queued, 64);
        assert!(matches!(refusal, Some(RunError::Overloaded)), "{refusal:?}");

        // With a 50 ms bound: jobs behind 0..=4 others wait at most 48 ms; the
        // sixth would wait 60 ms and is refused, though the queue has room.
        let (handle, rx) = detached(64, &cpu, 1, BatchPolicy::Measured);
        let handle = handle.with_wait_bound(Some(ms(50)));
        let (queued, refusal, _held) = fill(&handle, 100);
        assert_eq!(queued, 5, "5 jobs expected to wait at most 48 ms");
        assert!(matches!(refusal, Some(RunError::QueueWait { .. })), "{refusal:?}");
        assert_eq!(handle.expected_wait(), ms(60));
        // A job that leaves the queue (a worker took it) makes room in time too.
        assert!(rx.try_recv().is_ok());
        assert_eq!(handle.expected_wait(), ms(48));
        assert!(handle.submit(job(), None).is_ok());
    }

    #[test]
    fn admit_refuses_as_submit_would_and_queues_nothing() {
        let cpu = [(1, ms(12)), (2, ms(24)), (4, ms(48)), (8, ms(96))];
        let (handle, rx) = detached(6, &cpu, 1, BatchPolicy::Measured);
        let handle = handle.with_wait_bound(Some(ms(50)));
        // Behind 0..=4 queued jobs the wait is at most 48 ms: admitted, and
        // asking does not queue anything.
        for _ in 0..5 {
            assert!(handle.admit(None).is_ok());
            assert!(handle.admit(None).is_ok(), "asking twice is the same answer");
            handle.submit(job(), None).unwrap();
        }
        assert_eq!(rx.len(), 5);
        // Behind 5 it would wait 60 ms: refused by both, in the same words.
        let asked = handle.admit(None).unwrap_err();
        assert!(matches!(asked, RunError::QueueWait { expected, .. } if expected == ms(60)), "{asked:?}");
        assert_eq!(handle.submit(job(), None).err().map(|e| e.to_string()), Some(asked.to_string()));
        // A deadline the queue cannot meet: DeadlineExceeded, before any wait bound.
        let soon = Some(Instant::now() + ms(1));
        assert!(matches!(handle.admit(soon), Err(RunError::DeadlineExceeded { .. })));
        // A full queue (no bound): Overloaded.
        let (open, _rx) = detached(2, &cpu, 1, BatchPolicy::Measured);
        open.submit(job(), None).unwrap();
        assert!(open.admit(None).is_ok());
        open.submit(job(), None).unwrap();
        assert!(matches!(open.admit(None), Err(RunError::Overloaded)));
    }

    #[test]
    fn the_wait_counts_the_workers_and_the_batches_they_run() {
        let cpu = [(1, ms(12)), (2, ms(24)), (4, ms(48)), (8, ms(96))];
        // Two workers drain the queue twice as fast: 8 ahead wait 48 ms.
        let (two, _rx) = detached(64, &cpu, 2, BatchPolicy::Measured);
        let (queued, _, _held) = fill(&two.with_wait_bound(Some(ms(50))), 100);
        assert_eq!(queued, 9);
        // A GPU-like table, where the measured policy batches 8: 1.2 ms per 8 jobs.
        let gpu = [(1, ms(10)), (2, ms(10)), (4, ms(11)), (8, ms(12))];
        let (gpu, _rx) = detached(64, &gpu, 1, BatchPolicy::Measured);
        let (queued, refusal, _held) = fill(&gpu.with_wait_bound(Some(ms(50))), 100);
        // ahead * 12 ms / 8 <= 50 ms up to 33 ahead: 34 jobs.
        assert_eq!(queued, 34, "{refusal:?}");
        // Greedy runs max_batch whatever the table says.
        let (greedy, _rx) = detached(64, &cpu, 1, BatchPolicy::Greedy);
        let (queued, _, _held) = fill(&greedy.with_wait_bound(Some(ms(50))), 100);
        // 96 ms per 8 jobs: 12 ms a job, as before.
        assert_eq!(queued, 5);
    }

    #[test]
    fn an_unmeasured_cost_model_sheds_only_on_a_full_queue() {
        let (handle, _rx) = detached(8, &[(1, Duration::ZERO), (2, Duration::ZERO)], 1, BatchPolicy::Greedy);
        let (queued, refusal, _held) = fill(&handle.with_wait_bound(Some(Duration::from_nanos(1))), 100);
        assert_eq!(queued, 8);
        assert!(matches!(refusal, Some(RunError::Overloaded)), "{refusal:?}");
    }
}
