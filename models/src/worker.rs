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

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, RecvTimeoutError, Sender, TrySendError};
use tokio::sync::oneshot;

use crate::batching::{CostModel, bucket_for, buckets};
use crate::error::{LoadError, PackageError, RunError, RuntimeError};
use crate::package::{ModelPackage, Prepared};
use crate::pipeline::{Pipeline, StageTimes};
use crate::runtime::Runtime;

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
}

impl Default for WorkerConfig {
    fn default() -> Self {
        Self { workers: 1, max_batch: 8, queue_capacity: 64, max_wait: Duration::from_millis(2) }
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

enum Message {
    Job(Job),
    /// Sent once per worker by [`WorkerPool::shutdown`], behind every queued job.
    Stop,
}

struct Job {
    prepared: Prepared,
    submitted: Instant,
    deadline: Option<Instant>,
    span: tracing::Span,
    reply: oneshot::Sender<Result<JobOutput, RunError>>,
}

/// A submitted job. Dropping it abandons the job; the worker then skips it.
pub struct Pending(oneshot::Receiver<Result<JobOutput, RunError>>);

impl Pending {
    /// Waits for the job's result.
    pub async fn wait(self) -> Result<JobOutput, RunError> {
        self.0.await.map_err(|_| RunError::WorkerGone)?
    }
}

/// Submits jobs to the pool. Cheap to clone.
#[derive(Clone)]
pub struct InferenceHandle {
    tx: Sender<Message>,
    /// Requests announced with a [`Ticket`] and not yet submitted.
    preparing: Arc<AtomicUsize>,
    /// Run time per bucket, for refusing jobs that cannot meet their deadline.
    cost: Arc<CostModel>,
    lanes: usize,
    max_batch: usize,
}

/// A request that will be submitted soon (it is being decoded and
/// preprocessed). Workers wait for announced requests to join a batch.
/// Dropping the ticket without submitting withdraws the announcement.
pub struct Ticket<'a> {
    handle: &'a InferenceHandle,
}

impl Ticket<'_> {
    /// Submits the announced request; see [`InferenceHandle::submit`].
    pub fn submit(self, prepared: Prepared, deadline: Option<Instant>) -> Result<Pending, RunError> {
        let handle = self.handle;
        // Withdraw first: a worker must never wait for a job already queued.
        drop(self);
        handle.submit(prepared, deadline)
    }
}

impl Drop for Ticket<'_> {
    fn drop(&mut self) {
        self.handle.preparing.fetch_sub(1, Ordering::Release);
    }
}

/// The running owner threads. Dropping the pool closes the queue; the threads
/// finish the jobs already queued and exit.
pub struct WorkerPool {
    handle: InferenceHandle,
    threads: Vec<JoinHandle<()>>,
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
        let workers = config.workers.max(1);
        let config = WorkerConfig { max_batch: config.max_batch.max(1), ..config };
        let sizes = buckets(config.max_batch);
        let (tx, rx) = crossbeam_channel::bounded::<Message>(config.queue_capacity.max(1));
        let preparing = Arc::new(AtomicUsize::new(0));
        let cost = Arc::new(CostModel::new(&sizes));
        let mut threads = Vec::with_capacity(workers);
        for i in 0..workers {
            let mut pipeline = Pipeline::load(package.clone(), runtime)?;
            let warm = pipeline.warm_up(&sizes).map_err(|e| {
                LoadError::Package(PackageError::Graph { path: package.dir().to_owned(), message: format!("warm-up failed: {e}") })
            })?;
            for (n, took) in warm {
                cost.observe(n, took);
            }
            let worker = Worker {
                index: i,
                rx: rx.clone(),
                preparing: preparing.clone(),
                config,
                buckets: sizes.clone(),
                cost: cost.clone(),
                observer: observer.clone(),
            };
            let thread = std::thread::Builder::new()
                .name(format!("tacsushi-infer-{i}"))
                .spawn(move || worker.run(pipeline))
                .map_err(|e| LoadError::Runtime(RuntimeError::Environment(format!("cannot spawn worker: {e}"))))?;
            threads.push(thread);
        }
        let handle = InferenceHandle { tx, preparing, cost, lanes: workers, max_batch: config.max_batch };
        Ok(Self { handle, threads })
    }

    /// A handle to submit jobs.
    pub fn handle(&self) -> InferenceHandle {
        self.handle.clone()
    }

    /// Lets the workers finish what is queued, then stops them and waits.
    /// Jobs submitted afterwards fail with [`RunError::WorkerGone`].
    pub fn shutdown(self) {
        let Self { handle, threads } = self;
        for _ in &threads {
            let _ = handle.tx.send(Message::Stop);
        }
        for t in threads {
            let _ = t.join();
        }
    }
}

impl InferenceHandle {
    /// Jobs currently waiting.
    pub fn queue_depth(&self) -> usize {
        self.tx.len()
    }

    /// Announces a request that is about to be prepared, so that a worker
    /// gathering a batch waits for it. Submit it with [`Ticket::submit`].
    pub fn announce(&self) -> Ticket<'_> {
        self.preparing.fetch_add(1, Ordering::AcqRel);
        Ticket { handle: self }
    }

    /// Queues `prepared` and waits for its chunk. Fails fast with
    /// [`RunError::Overloaded`] when the queue is full.
    pub async fn infer(&self, prepared: Prepared, deadline: Option<Instant>) -> Result<JobOutput, RunError> {
        self.submit(prepared, deadline)?.wait().await
    }

    /// Queues `prepared` now and returns the pending result, so a caller can
    /// keep working (a session keeps reading samples) while it computes.
    ///
    /// Fails at once with [`RunError::Overloaded`] when the queue is full, and
    /// with [`RunError::DeadlineExceeded`] when even the most optimistic
    /// estimate of queue wait plus compute ends after `deadline`. A job still
    /// waiting when it can no longer finish in time is answered the same way
    /// by the worker, without being computed.
    pub fn submit(&self, prepared: Prepared, deadline: Option<Instant>) -> Result<Pending, RunError> {
        let now = Instant::now();
        if let Some(deadline) = deadline {
            let needed = self.cost.least_latency(self.tx.len(), self.lanes, self.max_batch);
            if now + needed > deadline {
                return Err(RunError::DeadlineExceeded { needed, left: deadline.saturating_duration_since(now) });
            }
        }
        let (reply, rx) = oneshot::channel();
        let job = Job { prepared, submitted: now, deadline, span: tracing::Span::current(), reply };
        self.tx.try_send(Message::Job(job)).map_err(|e| match e {
            TrySendError::Full(_) => RunError::Overloaded,
            TrySendError::Disconnected(_) => RunError::WorkerGone,
        })?;
        Ok(Pending(rx))
    }
}

/// How often a worker waiting for announced requests re-reads the count (a
/// request that fails validation withdraws without sending anything).
const WAIT_POLL: Duration = Duration::from_micros(200);

struct Worker {
    index: usize,
    rx: Receiver<Message>,
    preparing: Arc<AtomicUsize>,
    config: WorkerConfig,
    buckets: Vec<usize>,
    cost: Arc<CostModel>,
    observer: Arc<dyn WorkerObserver>,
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
                match self.rx.recv() {
                    Ok(Message::Job(job)) => ready.push_back(job),
                    Ok(Message::Stop) | Err(_) => break,
                }
            }
            stopping = stopping || self.take_waiting(&mut ready) || self.wait_for_company(&mut ready);
            self.drop_hopeless(&mut ready);
            if ready.is_empty() {
                continue;
            }
            let n = bucket_for(&self.buckets, ready.len().min(max_batch));
            let jobs: Vec<Job> = ready.drain(..n).collect();
            self.run_batch(&mut pipeline, jobs, chunk_len);
        }
    }

    /// Moves jobs already in the queue into `ready`, up to the bucket they
    /// fill together (at most `max_batch`). Taking more would leave jobs this
    /// worker cannot run now stuck in its own queue while another worker idles.
    /// Returns true when a stop message was taken.
    fn take_waiting(&self, ready: &mut VecDeque<Job>) -> bool {
        let fill = bucket_for(&self.buckets, (ready.len() + self.rx.len()).min(self.config.max_batch)).max(ready.len());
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
            if ready.len() >= self.config.max_batch || self.preparing.load(Ordering::Acquire) == 0 {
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
        let run = self.cost.fastest(bucket_for(&self.buckets, ready.len().min(self.config.max_batch)));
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

    fn run_batch(&self, pipeline: &mut Pipeline, jobs: Vec<Job>, chunk_len: usize) {
        let n = jobs.len();
        let span = tracing::info_span!("batch", worker = self.index, size = n);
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
                self.cost.observe(n, took);
                self.observer.batch(&BatchReport { size: n, times: out.times, took });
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
