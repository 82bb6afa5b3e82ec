//! One worker's owner thread: it takes jobs from the shared queue, gathers
//! a batch (waiting for announced company only while it pays), drops the
//! jobs that went away or can no longer finish in time, picks the batch's
//! path and runs it on its own pipeline or the latency lane's.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, RecvTimeoutError};

use super::handle::{Job, Message, Shared};
use super::{BatchReport, DropReason, JobOutput, LatencyLane, WorkerConfig, WorkerObserver};
use crate::batching::{BatchPolicy, CostModel, batch_to_run, bucket_for};
use crate::error::RunError;
use crate::package::Prepared;
use crate::path::ComputePath;
use crate::pipeline::Pipeline;

/// How often a worker waiting for announced requests re-reads the count (a
/// request that fails validation withdraws without sending anything).
const WAIT_POLL: Duration = Duration::from_micros(200);

pub(super) struct Worker {
    pub(super) index: usize,
    pub(super) rx: Receiver<Message>,
    pub(super) shared: Arc<Shared>,
    pub(super) config: WorkerConfig,
    pub(super) buckets: Vec<usize>,
    pub(super) cost: Arc<CostModel>,
    pub(super) observer: Arc<dyn WorkerObserver>,
    pub(super) lane: Option<Arc<LatencyLane>>,
}

impl Worker {
    pub(super) fn run(self, mut pipeline: Pipeline) {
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
