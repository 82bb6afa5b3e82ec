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

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, RecvTimeoutError, Sender, TrySendError};
use tokio::sync::oneshot;

use crate::batching::{self, BatchPolicy, CostModel, batch_to_run, bucket_for, buckets};
use crate::error::{LoadError, RunError, RuntimeError};
use crate::package::{ModelPackage, Prepared};
use crate::path::{ComputePath, Gate, PathCosts};
use crate::pipeline::{Pipeline, PipelineOptions, StageTimes};
use crate::runtime::Runtime;
use crate::schedule::{self, Schedule, SchedulePlan};

mod handle;

pub use handle::{InferenceHandle, Pending, Ticket};
use handle::{Job, Message, Shared};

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

/// How often a worker waiting for announced requests re-reads the count (a
/// request that fails validation withdraws without sending anything).
const WAIT_POLL: Duration = Duration::from_micros(200);

struct Worker {
    index: usize,
    rx: Receiver<Message>,
    shared: Arc<Shared>,
    config: WorkerConfig,
    buckets: Vec<usize>,
    cost: Arc<CostModel>,
    observer: Arc<dyn WorkerObserver>,
    lane: Option<Arc<LatencyLane>>,
}

impl Worker {
    fn run(self, mut pipeline: Pipeline) {
        let chunk_len = {
            let c = &pipeline.package().manifest().chunk;
            c.horizon * c.action_dim
        };
        let max_batch = self.config.max_batch;
        let mut ready: VecDeque<Job> = VecDeque::with_capacity(2 * max_batch);
        let mut stopping = false;
        loop {
            if ready.is_empty() {
                if stopping {
                    break;
                }
                match self.next_message() {
                    Some(Message::Job(job)) => ready.push_back(job),
                    Some(Message::Stop) | None => break,
                }
            }
            // Alone: one job, nothing queued or being prepared. Nothing to
            // wait for or to batch with: straight to compute.
            let alone = ready.len() == 1 && self.rx.is_empty() && self.shared.preparing() == 0;
            if !alone {
                stopping = stopping || self.take_waiting(&mut ready) || self.wait_for_company(&mut ready);
            }
            self.drop_hopeless(&mut ready);
            if ready.is_empty() {
                continue;
            }
            let n = if alone { 1 } else { self.batch_size(&ready) };
            let mut jobs: Vec<Job> = ready.drain(..n).collect();
            let Some(lane) = self.lane.as_deref() else {
                self.run_batch(&mut pipeline, jobs, chunk_len, ComputePath::Throughput, &self.cost);
                continue;
            };
            // The jobs waiting: this batch, then the rest of this worker's,
            // then those still queued or being prepared without their
            // deadlines (not known before they are taken).
            let batch: Vec<Option<Instant>> = jobs.iter().map(|j| j.deadline).collect();
            let entry = lane.gate.enter(&batch, || {
                let mut d: Vec<Option<Instant>> = ready.iter().map(|j| j.deadline).collect();
                d.resize(d.len() + self.rx.len() + self.shared.preparing(), None);
                d
            });
            let path = entry.path();
            // The gate may have made it wait: what can no longer finish in
            // time on this path is answered now, not computed.
            let path_cost = match path {
                ComputePath::Latency => &lane.cost,
                ComputePath::Throughput => &*self.cost,
            };
            self.drop_late(&mut jobs, &mut ready, path_cost);
            if jobs.is_empty() {
                continue;
            }
            let n = jobs.len();
            tracing::debug!(worker = self.index, path = path.as_str(), batch = n, "path chosen");
            match path {
                ComputePath::Latency => {
                    let mut latency = lane.pipeline.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
                    self.run_batch(&mut latency, jobs, chunk_len, path, &lane.cost);
                }
                ComputePath::Throughput => self.run_batch(&mut pipeline, jobs, chunk_len, path, &self.cost),
            }
            drop(entry);
        }
    }

    /// Waits for the next message while idle (`None`: the queue closed).
    /// Sleeps on the queue, but wakes when a request is announced and then
    /// spins for it (see [`WorkerConfig::spin`]): the wake-up then overlaps
    /// the request's preprocessing instead of following its submission.
    fn next_message(&self) -> Option<Message> {
        let shared = &self.shared;
        if let Ok(m) = self.rx.try_recv() {
            return Some(m);
        }
        // No spin (the default): nothing to be woken for but the job itself.
        if shared.spin.is_zero() {
            return self.rx.recv().ok();
        }
        // A request already announced (it arrived during the last batch): spin now.
        let announced = shared.preparing() > 0 && shared.spin_pays();
        if !announced {
            shared.idle.fetch_add(1, Ordering::AcqRel);
            // An announcement between the look above and the count went unseen: look again.
            let raced = shared.preparing() > 0 && shared.spin_pays();
            let got = if raced {
                None
            } else {
                crossbeam_channel::select! {
                    recv(self.rx) -> m => Some(m.ok()),
                    recv(shared.wake_rx) -> _ => None,
                }
            };
            shared.idle.fetch_sub(1, Ordering::AcqRel);
            if let Some(m) = got {
                return m;
            }
        }
        // Announced: spin for the job, once, then sleep until it is queued
        // (a preprocessing that outlasts the spin is not chased further).
        self.spin_for_job().or_else(|| self.rx.recv().ok())
    }

    /// Polls the queue, yielding the core between looks, while a request is
    /// announced and for at most the spin budget. The announced request
    /// withdraws just before it is queued, so polling goes on for a moment
    /// after the count drops to zero.
    fn spin_for_job(&self) -> Option<Message> {
        const GRACE: Duration = Duration::from_micros(20);
        let start = Instant::now();
        let end = start + self.shared.spin;
        let mut withdrawn: Option<Instant> = None;
        loop {
            if let Ok(m) = self.rx.try_recv() {
                return Some(m);
            }
            let now = Instant::now();
            if self.shared.preparing() == 0 {
                let since = *withdrawn.get_or_insert(now);
                if now - since > GRACE {
                    return None;
                }
            } else {
                withdrawn = None;
            }
            if now >= end {
                return None;
            }
            std::hint::spin_loop();
            std::thread::yield_now();
        }
    }

    /// Moves jobs already in the queue into `ready`, up to the bucket they
    /// fill together (at most `max_batch`). Taking more would leave jobs this
    /// worker cannot run now stuck in its own queue while another worker idles.
    /// Returns true when a stop message was taken.
    fn take_waiting(&self, ready: &mut VecDeque<Job>) -> bool {
        let visible = (ready.len() + self.rx.len()).min(self.config.max_batch);
        let fill = match self.config.policy {
            BatchPolicy::Greedy => bucket_for(&self.buckets, visible),
            // Only what the batch would take: the queued jobs' deadlines are
            // not known before they are taken, so they count as none.
            BatchPolicy::Measured => {
                let mut deadlines: Vec<Option<Instant>> = ready.iter().map(|j| j.deadline).collect();
                deadlines.resize(visible.max(ready.len()), None);
                batch_to_run(&self.cost.estimates(), &deadlines, Instant::now())
            }
        }
        .max(ready.len());
        while ready.len() < fill {
            match self.rx.try_recv() {
                Ok(Message::Job(job)) => ready.push_back(job),
                Ok(Message::Stop) => return true,
                Err(_) => break,
            }
        }
        false
    }

    /// Waits for announced requests while the batch has room, up to
    /// `max_wait` after the oldest job's submission and never past the time
    /// the earliest deadline still allows. Returns true on a stop message.
    fn wait_for_company(&self, ready: &mut VecDeque<Job>) -> bool {
        let Some(oldest) = ready.front().map(|j| j.submitted) else { return false };
        let mut end = oldest + self.config.max_wait;
        loop {
            if ready.len() >= self.config.max_batch || self.shared.preparing() == 0 || !self.company_pays(ready) {
                return false;
            }
            if let Some(deadline) = ready.iter().filter_map(|j| j.deadline).min() {
                let run = self.cost.estimate(ready.len() + 1);
                end = end.min(deadline.checked_sub(run).unwrap_or(deadline));
            }
            let now = Instant::now();
            if now >= end {
                return false;
            }
            match self.rx.recv_timeout((end - now).min(WAIT_POLL)) {
                Ok(Message::Job(job)) => {
                    ready.push_back(job);
                    if self.take_waiting(ready) {
                        return true;
                    }
                }
                Ok(Message::Stop) | Err(RecvTimeoutError::Disconnected) => return true,
                Err(RecvTimeoutError::Timeout) => {}
            }
        }
    }

    /// How many of `ready` (not empty) to run now: the largest bucket that
    /// fits (greedy), or the batch the cost model says pays (measured).
    fn batch_size(&self, ready: &VecDeque<Job>) -> usize {
        let fits = ready.len().min(self.config.max_batch);
        match self.config.policy {
            BatchPolicy::Greedy => bucket_for(&self.buckets, fits),
            BatchPolicy::Measured => {
                let deadlines: Vec<Option<Instant>> = ready.iter().take(fits).map(|j| j.deadline).collect();
                batch_to_run(&self.cost.estimates(), &deadlines, Instant::now()).clamp(1, fits)
            }
        }
    }

    /// Whether waiting for one more job could pay: always when greedy; when
    /// measured, only if with one more the cost model would run a larger batch
    /// than it would run now.
    fn company_pays(&self, ready: &VecDeque<Job>) -> bool {
        match self.config.policy {
            BatchPolicy::Greedy => true,
            BatchPolicy::Measured => {
                let mut deadlines: Vec<Option<Instant>> = ready.iter().map(|j| j.deadline).collect();
                let costs = self.cost.estimates();
                let now = Instant::now();
                let alone = batch_to_run(&costs, &deadlines, now);
                deadlines.push(None);
                batch_to_run(&costs, &deadlines, now) > alone
            }
        }
    }

    /// Skips abandoned jobs and answers those that would finish after their
    /// deadline even at the bucket's fastest run, before any compute is spent
    /// on them. (On the average instead, one slow run could doom every later
    /// job, and jobs never run never bring the average back down.)
    fn drop_hopeless(&self, ready: &mut VecDeque<Job>) {
        let now = Instant::now();
        ready.retain(|job| {
            let gone = job.reply.is_closed();
            if gone {
                // A caller whose deadline passed stops waiting too; say which it was.
                let late = job.deadline.is_some_and(|d| now >= d);
                self.observer.dropped(if late { DropReason::DeadlineExceeded } else { DropReason::Cancelled });
            }
            !gone
        });
        let Some(size) = (!ready.is_empty()).then(|| self.batch_size(ready)) else { return };
        // With a latency lane, the faster of the two paths bounds the run.
        let run = match self.lane.as_deref() {
            Some(lane) if !lane.cost.fastest(size).is_zero() => self.cost.fastest(size).min(lane.cost.fastest(size)),
            _ => self.cost.fastest(size),
        };
        // One pass in place (order kept, no allocation): each job leaves the
        // front and either goes to the back or is answered.
        for _ in 0..ready.len() {
            let Some(job) = ready.pop_front() else { break };
            if let Some(deadline) = job.deadline.filter(|&d| now + run > d) {
                self.observer.dropped(DropReason::DeadlineExceeded);
                let left = deadline.saturating_duration_since(now);
                let _ = job.reply.send(Err(RunError::DeadlineExceeded { needed: run, left }));
            } else {
                ready.push_back(job);
            }
        }
    }

    /// Answers the jobs of `jobs` (a batch about to run on the path whose
    /// costs are `cost`) that would finish after their deadline even at its
    /// fastest run of the batch, and keeps the batch on a warmed-up bucket:
    /// jobs beyond the largest bucket the rest fill go back to the front of
    /// `ready`, in order.
    fn drop_late(&self, jobs: &mut Vec<Job>, ready: &mut VecDeque<Job>, cost: &CostModel) {
        let run = cost.fastest(jobs.len());
        let now = Instant::now();
        let late = |job: &Job| job.deadline.is_some_and(|d| !run.is_zero() && now + run > d);
        if !jobs.iter().any(late) {
            return;
        }
        let mut kept = Vec::with_capacity(jobs.len());
        for job in jobs.drain(..) {
            if !late(&job) {
                kept.push(job);
                continue;
            }
            self.observer.dropped(DropReason::DeadlineExceeded);
            let left = job.deadline.map_or(Duration::ZERO, |d| d.saturating_duration_since(now));
            let _ = job.reply.send(Err(RunError::DeadlineExceeded { needed: run, left }));
        }
        *jobs = kept;
        if jobs.is_empty() {
            return;
        }
        let keep = bucket_for(&self.buckets, jobs.len()).clamp(1, jobs.len());
        for job in jobs.drain(keep..).rev() {
            ready.push_front(job);
        }
    }

    fn run_batch(&self, pipeline: &mut Pipeline, jobs: Vec<Job>, chunk_len: usize, path: ComputePath, cost: &CostModel) {
        let n = jobs.len();
        let span = tracing::info_span!("batch", worker = self.index, size = n, path = path.as_str());
        for job in &jobs {
            span.follows_from(job.span.id());
        }
        let _entered = span.enter();
        let started = Instant::now();
        let batch: Vec<&Prepared> = jobs.iter().map(|j| &j.prepared).collect();
        let result = pipeline.run(&batch);
        let finished = Instant::now();
        let took = finished - started;
        match result {
            Ok(out) => {
                cost.observe(n, took);
                self.observer.batch(&BatchReport { size: n, times: out.times, took, path });
                for (i, job) in jobs.into_iter().enumerate() {
                    let actions = out.actions[i * chunk_len..(i + 1) * chunk_len].to_vec();
                    let queue = started.saturating_duration_since(job.submitted);
                    let _ = job.reply.send(Ok(JobOutput { actions, queue, times: out.times, batch_size: n, finished }));
                }
            }
            Err(e) => {
                // Not reported as a batch: its stage times do not exist, and zeros
                // would drag the stage histograms down. The callers count the errors.
                tracing::error!(error = %e, batch = n, "inference failed");
                let message = e.to_string();
                for job in jobs {
                    let _ = job.reply.send(Err(RunError::Onnx { graph: "pipeline", message: message.clone() }));
                }
            }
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
