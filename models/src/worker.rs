//! Owner threads for pipelines: each thread owns one [`Pipeline`] (its sessions
//! need `&mut`), takes jobs from one bounded queue shared by all workers, and
//! runs whatever is waiting, up to `max_batch`, as one batch. Callers hold a
//! cheap, cloneable [`InferenceHandle`]; nothing on this path takes a lock.

use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender, TrySendError};
use tokio::sync::oneshot;

use crate::error::{LoadError, RunError};
use crate::package::{ModelPackage, Prepared};
use crate::pipeline::{Pipeline, StageTimes};
use crate::runtime::Runtime;

/// Sizing of the worker pool.
#[derive(Debug, Clone, Copy)]
pub struct WorkerConfig {
    /// Owner threads, each with its own copy of the four sessions.
    pub workers: usize,
    /// Largest batch one run takes from the queue.
    pub max_batch: usize,
    /// Jobs waiting beyond this are refused at once (overload), never queued forever.
    pub queue_capacity: usize,
}

impl Default for WorkerConfig {
    fn default() -> Self {
        Self { workers: 1, max_batch: 8, queue_capacity: 64 }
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
}

enum Message {
    Job(Job),
    /// Sent once per worker by [`WorkerPool::shutdown`], behind every queued job.
    Stop,
}

struct Job {
    prepared: Prepared,
    submitted: Instant,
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
    package: Arc<ModelPackage>,
}

/// The running owner threads. Dropping the pool closes the queue; the threads
/// finish the jobs already queued and exit.
pub struct WorkerPool {
    handle: InferenceHandle,
    threads: Vec<JoinHandle<()>>,
}

impl WorkerPool {
    /// Loads one pipeline per worker, warms each up at batch sizes 1 and
    /// `max_batch`, then starts the threads. Returns only when every worker is warm.
    pub fn start(package: Arc<ModelPackage>, runtime: &Runtime, config: WorkerConfig) -> Result<Self, LoadError> {
        let workers = config.workers.max(1);
        let max_batch = config.max_batch.max(1);
        let (tx, rx) = crossbeam_channel::bounded::<Message>(config.queue_capacity.max(1));
        let mut threads = Vec::with_capacity(workers);
        for i in 0..workers {
            let mut pipeline = Pipeline::load(package.clone(), runtime)?;
            pipeline.warm_up(&[1, max_batch]).map_err(|e| {
                LoadError::Package(crate::error::PackageError::Graph {
                    path: package.dir().to_owned(),
                    message: format!("warm-up failed: {e}"),
                })
            })?;
            let rx = rx.clone();
            let thread = std::thread::Builder::new()
                .name(format!("tacsushi-infer-{i}"))
                .spawn(move || run_worker(pipeline, rx, max_batch))
                .map_err(|e| {
                    LoadError::Runtime(crate::error::RuntimeError::Environment(format!("cannot spawn worker: {e}")))
                })?;
            threads.push(thread);
        }
        Ok(Self { handle: InferenceHandle { tx, package }, threads })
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
    /// The package the workers run.
    pub fn package(&self) -> &Arc<ModelPackage> {
        &self.package
    }

    /// Jobs currently waiting.
    pub fn queue_depth(&self) -> usize {
        self.tx.len()
    }

    /// Queues `prepared` and waits for its chunk. Fails fast with
    /// [`RunError::Overloaded`] when the queue is full.
    pub async fn infer(&self, prepared: Prepared) -> Result<JobOutput, RunError> {
        self.submit(prepared)?.wait().await
    }

    /// Queues `prepared` now and returns the pending result, so a caller can
    /// keep working (a session keeps reading samples) while it computes.
    pub fn submit(&self, prepared: Prepared) -> Result<Pending, RunError> {
        let (reply, rx) = oneshot::channel();
        let job = Job { prepared, submitted: Instant::now(), reply };
        self.tx.try_send(Message::Job(job)).map_err(|e| match e {
            TrySendError::Full(_) => RunError::Overloaded,
            TrySendError::Disconnected(_) => RunError::WorkerGone,
        })?;
        Ok(Pending(rx))
    }

    /// Blocking form of [`infer`](Self::infer), for callers outside an async runtime.
    pub fn infer_blocking(&self, prepared: Prepared) -> Result<JobOutput, RunError> {
        let (reply, rx) = oneshot::channel();
        let job = Job { prepared, submitted: Instant::now(), reply };
        self.tx.send(Message::Job(job)).map_err(|_| RunError::WorkerGone)?;
        rx.blocking_recv().map_err(|_| RunError::WorkerGone)?
    }
}

fn run_worker(mut pipeline: Pipeline, rx: Receiver<Message>, max_batch: usize) {
    let chunk_len = {
        let c = &pipeline.package().manifest().chunk;
        c.horizon * c.action_dim
    };
    let mut jobs: Vec<Job> = Vec::with_capacity(max_batch);
    let mut stopping = false;
    while !stopping {
        match rx.recv() {
            Ok(Message::Job(job)) => jobs.push(job),
            Ok(Message::Stop) | Err(_) => break,
        }
        while jobs.len() < max_batch {
            match rx.try_recv() {
                Ok(Message::Job(job)) => jobs.push(job),
                Ok(Message::Stop) => {
                    stopping = true;
                    break;
                }
                Err(_) => break,
            }
        }
        // A caller that went away (cancelled RPC, closed session) is not computed.
        jobs.retain(|j| !j.reply.is_closed());
        if jobs.is_empty() {
            continue;
        }
        let started = Instant::now();
        let batch: Vec<&Prepared> = jobs.iter().map(|j| &j.prepared).collect();
        let result = pipeline.run(&batch);
        let n = jobs.len();
        match result {
            Ok(out) => {
                for (i, job) in jobs.drain(..).enumerate() {
                    let actions = out.actions[i * chunk_len..(i + 1) * chunk_len].to_vec();
                    let queue = started.saturating_duration_since(job.submitted);
                    let _ = job.reply.send(Ok(JobOutput { actions, queue, times: out.times, batch_size: n }));
                }
            }
            Err(e) => {
                tracing::error!(error = %e, batch = n, "inference failed");
                let message = e.to_string();
                for job in jobs.drain(..) {
                    let _ = job.reply.send(Err(RunError::Onnx { graph: "pipeline", message: message.clone() }));
                }
            }
        }
    }
}
