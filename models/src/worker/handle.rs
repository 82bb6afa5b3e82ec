//! The submitting side of the pool: [`InferenceHandle`] (admission: the
//! deadline check, shedding by expected wait and by queue length), the
//! [`Ticket`] that announces a request being prepared, and [`Pending`].

use super::*;

pub(super) enum Message {
    Job(Job),
    /// Sent once per worker by [`WorkerPool::shutdown`], behind every queued job.
    Stop,
}

pub(super) struct Job {
    pub(super) prepared: Prepared,
    pub(super) submitted: Instant,
    pub(super) deadline: Option<Instant>,
    pub(super) span: tracing::Span,
    pub(super) reply: oneshot::Sender<Result<JobOutput, RunError>>,
}

/// A submitted job. Dropping it abandons the job; the worker then skips it.
pub struct Pending(oneshot::Receiver<Result<JobOutput, RunError>>);

impl Pending {
    /// Waits for the job's result.
    pub async fn wait(self) -> Result<JobOutput, RunError> {
        self.0.await.map_err(|_| RunError::WorkerGone)?
    }
}

/// What the submitting side and the workers share besides the queue.
pub(super) struct Shared {
    /// Requests announced with a [`Ticket`] and not yet submitted.
    pub(super) preparing: AtomicUsize,
    /// Workers waiting for work.
    pub(super) idle: AtomicUsize,
    /// Moving average of announce-to-submit time (preprocessing), ns.
    pub(super) prepare_ns: AtomicU64,
    /// Wakes an idle worker when a request is announced (a token per idle
    /// worker at most; a stale token costs one look at the queue).
    pub(super) wake_tx: Sender<()>,
    pub(super) wake_rx: Receiver<()>,
    /// [`WorkerConfig::spin`].
    pub(super) spin: Duration,
}

impl Shared {
    /// Nothing announced, no worker idle yet; `workers` wake-up tokens at most.
    pub(super) fn new(workers: usize, spin: Duration) -> Self {
        let (wake_tx, wake_rx) = crossbeam_channel::bounded::<()>(workers.max(1));
        Self { preparing: AtomicUsize::new(0), idle: AtomicUsize::new(0), prepare_ns: AtomicU64::new(0), wake_tx, wake_rx, spin }
    }

    pub(super) fn preparing(&self) -> usize {
        self.preparing.load(Ordering::Acquire)
    }

    /// Whether an announced request is usually submitted within the spin
    /// budget, so that spinning for it pays.
    pub(super) fn spin_pays(&self) -> bool {
        !self.spin.is_zero() && Duration::from_nanos(self.prepare_ns.load(Ordering::Relaxed)) < self.spin
    }

    pub(super) fn prepared_in(&self, took: Duration) {
        let old = self.prepare_ns.load(Ordering::Relaxed);
        let new = took.as_nanos().min(u64::MAX as u128) as u64;
        // The first sample replaces the zero start; later ones weigh 1/8.
        let avg = if old == 0 { new } else { old - old / 8 + new / 8 };
        self.prepare_ns.store(avg, Ordering::Relaxed);
    }
}

/// Submits jobs to the pool. Cheap to clone.
#[derive(Clone)]
pub struct InferenceHandle {
    pub(super) tx: Sender<Message>,
    pub(super) shared: Arc<Shared>,
    /// Run time per bucket, for refusing jobs that cannot meet their deadline.
    pub(super) cost: Arc<CostModel>,
    pub(super) lanes: usize,
    pub(super) max_batch: usize,
    /// [`InferenceHandle::drain_batch`].
    pub(super) drain_batch: usize,
    /// Shed a job whose expected wait exceeds this ([`InferenceHandle::with_wait_bound`]).
    pub(super) wait_bound: Option<Duration>,
    /// One request on the latency path, when the pool keeps one: a job with
    /// nothing ahead of it can be done this soon.
    pub(super) latency_single: Option<Duration>,
}

/// A request that will be submitted soon (it is being decoded and
/// preprocessed). Workers wait for announced requests to join a batch.
/// Dropping the ticket without submitting withdraws the announcement.
pub struct Ticket<'a> {
    pub(super) handle: &'a InferenceHandle,
    pub(super) announced: Instant,
}

impl Ticket<'_> {
    /// Submits the announced request; see [`InferenceHandle::submit`].
    pub fn submit(self, prepared: Prepared, deadline: Option<Instant>) -> Result<Pending, RunError> {
        let handle = self.handle;
        // Only the spin decision reads the preprocessing time.
        if !handle.shared.spin.is_zero() {
            handle.shared.prepared_in(self.announced.elapsed());
        }
        // Withdraw first: a worker must never wait for a job already queued.
        drop(self);
        handle.submit(prepared, deadline)
    }
}

impl Drop for Ticket<'_> {
    fn drop(&mut self) {
        self.handle.shared.preparing.fetch_sub(1, Ordering::Release);
    }
}

impl InferenceHandle {
    /// A handle on `tx` for `lanes` workers running batches of at most
    /// `max_batch` under `policy`, with no wait bound. `cost` must be seeded
    /// (the warm-up): the drain batch is read from it once, here.
    pub(super) fn new(
        tx: Sender<Message>,
        shared: Arc<Shared>,
        cost: Arc<CostModel>,
        lanes: usize,
        max_batch: usize,
        policy: BatchPolicy,
    ) -> Self {
        let drain_batch = match policy {
            BatchPolicy::Greedy => max_batch,
            BatchPolicy::Measured => batching::batches_up_to(&cost.estimates()),
        };
        Self { tx, shared, cost, lanes, max_batch, drain_batch, wait_bound: None, latency_single: None }
    }

    /// Each bucket's expected run time now (the cost model's moving average).
    pub fn cost_estimates(&self) -> Vec<(usize, Duration)> {
        self.cost.estimates()
    }

    /// The batch the workers run on a long queue: `max_batch` when greedy,
    /// else the largest the measured policy runs without deadlines
    /// ([`batching::batches_up_to`]). Fixed when the pool starts: the load
    /// factor scales every bucket alike, so it cannot change the choice.
    pub fn drain_batch(&self) -> usize {
        self.drain_batch
    }

    /// Jobs currently waiting.
    pub fn queue_depth(&self) -> usize {
        self.tx.len()
    }

    /// This handle, refusing with [`RunError::QueueWait`] every job whose
    /// [expected wait](Self::expected_wait) exceeds `bound` (`None`: only a
    /// full queue refuses). The queue's length alone lets an accepted job wait
    /// `queue_capacity` runs, a second or more on a CPU; this bounds the wait
    /// by time, on the measured costs, whatever the queue's capacity.
    pub fn with_wait_bound(self, bound: Option<Duration>) -> Self {
        Self { wait_bound: bound, ..self }
    }

    /// The wait a job submitted now can expect before its batch starts: the
    /// jobs queued ahead of it times the measured cost per job of the batches
    /// the workers run, over the workers ([`batching::expected_wait`]).
    pub fn expected_wait(&self) -> Duration {
        self.expected_wait_behind(self.tx.len())
    }

    /// On the request path: two atomic loads, no table, no allocation.
    pub(super) fn expected_wait_behind(&self, ahead: usize) -> Duration {
        let b = self.drain_batch;
        batching::wait_behind(self.cost.scaled_estimate(b), b, ahead, self.lanes)
    }

    /// Announces a request that is about to be prepared, so that a worker
    /// gathering a batch waits for it. Submit it with [`Ticket::submit`].
    pub fn announce(&self) -> Ticket<'_> {
        let shared = &self.shared;
        shared.preparing.fetch_add(1, Ordering::AcqRel);
        if shared.idle.load(Ordering::Acquire) > 0 && shared.spin_pays() {
            // Full: enough tokens are already on their way.
            let _ = shared.wake_tx.try_send(());
        }
        Ticket { handle: self, announced: Instant::now() }
    }

    /// Whether a request with `deadline` would be admitted now, refused as
    /// [`submit`](Self::submit) refuses ([`RunError::DeadlineExceeded`],
    /// [`RunError::QueueWait`], and [`RunError::Overloaded`] for a full
    /// queue), without queueing anything: the server asks before it decodes
    /// images and preprocesses, so that a refusal costs almost nothing.
    /// `submit` asks again (the queue may have grown meanwhile). A few atomic
    /// loads, no allocation.
    pub fn admit(&self, deadline: Option<Instant>) -> Result<(), RunError> {
        if self.tx.is_full() {
            return Err(RunError::Overloaded);
        }
        self.admission(Instant::now(), self.tx.len(), deadline)
    }

    /// The deadline and wait-bound checks at `now` for a job behind `ahead`.
    fn admission(&self, now: Instant, ahead: usize, deadline: Option<Instant>) -> Result<(), RunError> {
        if let Some(deadline) = deadline {
            let mut needed = self.cost.least_latency(ahead, self.lanes, self.max_batch);
            if let Some(single) = self.latency_single.filter(|s| ahead == 0 && !s.is_zero()) {
                needed = needed.min(single);
            }
            if now + needed > deadline {
                return Err(RunError::DeadlineExceeded { needed, left: deadline.saturating_duration_since(now) });
            }
        }
        if let Some(bound) = self.wait_bound {
            let expected = self.expected_wait_behind(ahead);
            if expected > bound {
                return Err(RunError::QueueWait { expected, bound });
            }
        }
        Ok(())
    }

    /// Queues `prepared` and waits for its chunk. Fails fast as
    /// [`submit`](Self::submit) does.
    pub async fn infer(&self, prepared: Prepared, deadline: Option<Instant>) -> Result<JobOutput, RunError> {
        self.submit(prepared, deadline)?.wait().await
    }

    /// Queues `prepared` now and returns the pending result, so a caller can
    /// keep working (a session keeps reading samples) while it computes.
    ///
    /// Fails at once with [`RunError::DeadlineExceeded`] when even the most
    /// optimistic estimate of queue wait plus compute ends after `deadline`,
    /// with [`RunError::QueueWait`] when the job's expected wait exceeds the
    /// [wait bound](Self::with_wait_bound), and with [`RunError::Overloaded`]
    /// when the queue is full. A job
    /// still waiting when it can no longer finish in time is answered
    /// DeadlineExceeded by the worker, without being computed.
    pub fn submit(&self, prepared: Prepared, deadline: Option<Instant>) -> Result<Pending, RunError> {
        let now = Instant::now();
        self.admission(now, self.tx.len(), deadline)?;
        let (reply, rx) = oneshot::channel();
        let job = Job { prepared, submitted: now, deadline, span: tracing::Span::current(), reply };
        self.tx.try_send(Message::Job(job)).map_err(|e| match e {
            TrySendError::Full(_) => RunError::Overloaded,
            TrySendError::Disconnected(_) => RunError::WorkerGone,
        })?;
        Ok(Pending(rx))
    }
}
