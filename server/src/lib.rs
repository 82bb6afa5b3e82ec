//! The TacSushi policy server: the `tacsushi.policy.v1.Policy` gRPC service in
//! front of the ONNX Runtime pipeline, with standard health and reflection.
//!
//! Start-up order matters for robots: the ONNX Runtime library, the execution
//! provider and the package files are checked first (a bad path or package is
//! a one-line error), then the port serves with health NOT_SERVING while every
//! worker loads its sessions (where each graph's tensors are checked against
//! the manifest; a mismatch ends the server with that error) and warms up, and
//! only then health turns SERVING.

mod arrival;
pub mod connections;
mod core;
mod deadline;
pub mod metrics;
pub mod prepare;
pub mod security;
mod service;
mod session;
pub mod spec;
mod status;
mod tactile_window;
mod transport_cpu;
mod validate;

use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use tacsushi_model::{
    LatencySet, LoadError, ModelPackage, PackageError, Runtime, RuntimeConfig, RuntimeError, SchedulePlan, WorkerConfig, WorkerPool,
};
use tacsushi_proto::v1::policy_server::PolicyServer;
use tokio::net::TcpListener;
use tokio::sync::{oneshot, watch};
use tonic::service::interceptor::InterceptedService;
use tonic_health::ServingStatus;

pub use connections::{ConnectionAdmission, ConnectionLimits};
pub use security::{SecurityError, SecurityOptions};
pub use service::PolicyService;

/// Name under which the policy service reports health.
pub const SERVICE_NAME: &str = "tacsushi.policy.v1.Policy";

/// Default time in-flight calls get to finish after a shutdown signal.
pub const DEFAULT_DRAIN: Duration = Duration::from_secs(5);

/// Default interval of session heartbeats (`--heartbeat`).
pub const DEFAULT_HEARTBEAT: Duration = Duration::from_secs(1);

/// Everything the server needs to start.
#[derive(Debug)]
pub struct ServerOptions {
    /// Model package directory.
    pub model_dir: PathBuf,
    /// ONNX Runtime library, provider and threads.
    pub runtime: RuntimeConfig,
    /// Inference workers.
    pub workers: WorkerConfig,
    /// When set, warm-up waits for this signal (orchestration and tests use it to
    /// observe NOT_SERVING); dropping the sender also releases it.
    pub warmup_gate: Option<oneshot::Receiver<()>>,
    /// TLS, bearer token and the exposure rule ([`security`]); default: plain
    /// text, no token, loopback only.
    pub security: SecurityOptions,
    /// Where to serve Prometheus metrics (`GET /metrics`); `None`: not served.
    pub metrics_listen: Option<SocketAddr>,
    /// After a shutdown signal: how long in-flight calls get to finish before
    /// the remaining ones are closed.
    pub drain: Duration,
    /// Cap on open connections and the handshake deadline ([`connections`]).
    pub connections: ConnectionLimits,
    /// The per-peer cap, and when an idle connection gives up its slot to a
    /// new one ([`connections`]).
    pub admission: ConnectionAdmission,
    /// Refuse (RESOURCE_EXHAUSTED) a request whose expected wait in the queue
    /// (the jobs ahead of it times the measured cost per job) exceeds this;
    /// `None` (the default for embedders and tests): only a full queue
    /// refuses. The CLI's default is `--latency-target`.
    pub max_queue_wait: Option<Duration>,
    /// Interval of `Heartbeat` replies on sessions whose client asked for
    /// them (`SessionOpen.server_notices`); zero sends none.
    pub heartbeat: Duration,
    /// After a shutdown signal: how long the server stays unready (health
    /// NOT_SERVING, `/ready` 503) while still serving everything, before it
    /// moves its sessions and refuses new calls. Longer than a balancer takes
    /// to see the failed check, so that moved sessions land elsewhere. Zero
    /// by default for embedders and tests; the CLI's default is 2 s.
    pub unready_delay: Duration,
    /// Move every session once it has been open this long (`Reconnect`), so
    /// that a balancer can give new replicas load; `None`: never.
    pub max_session_age: Option<Duration>,
    /// `Some`: choose workers, intra-op threads and batching from costs
    /// measured at warm-up ([`tacsushi_model::schedule`]); `workers.workers`,
    /// `workers.max_batch` and `workers.policy` are then the schedule's.
    /// `None` (the default for embedders and tests): run `workers` as given,
    /// on the runtime's shared pool.
    pub schedule: Option<SchedulePlan>,
    /// Without a schedule: `Some` keeps a latency set of its threads beside
    /// `workers`, each batch's path chosen on its costs
    /// ([`WorkerPool::start_with_latency_set`]); `None` (the default): none.
    /// A measured schedule decides this itself ([`SchedulePlan::latency_path`]).
    pub latency_set: Option<LatencySet>,
}

impl ServerOptions {
    /// Options with every optional part at its default (no warm-up gate).
    /// Embedders and tests start here and set the fields they need, so that
    /// new options do not break them.
    pub fn new(model_dir: PathBuf, runtime: RuntimeConfig, workers: WorkerConfig) -> Self {
        Self {
            model_dir,
            runtime,
            workers,
            warmup_gate: None,
            security: SecurityOptions::default(),
            metrics_listen: None,
            drain: DEFAULT_DRAIN,
            connections: ConnectionLimits::default(),
            admission: ConnectionAdmission::default(),
            max_queue_wait: None,
            heartbeat: DEFAULT_HEARTBEAT,
            unready_delay: Duration::ZERO,
            max_session_age: None,
            schedule: None,
            latency_set: None,
        }
    }
}

/// Why the server could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    #[error(transparent)]
    Package(#[from] PackageError),
    #[error(transparent)]
    Load(#[from] LoadError),
    // The OS error is part of the message and deliberately not a `source`:
    // reports that print the chain would show it twice.
    #[error("cannot listen on {addr}: {error}")]
    Bind { addr: String, error: std::io::Error },
    #[error(
        "cannot serve metrics on {addr}: {error} (is another server running? pick another --metrics-listen, \
         or `--metrics-listen off` to serve no metrics)"
    )]
    MetricsBind { addr: SocketAddr, error: std::io::Error },
    #[error(transparent)]
    Security(#[from] SecurityError),
    #[error("gRPC transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    #[error("warm-up thread failed: {0}")]
    Join(String),
}

/// A started server (for tests and embedding): its address and a way to stop it.
pub struct RunningServer {
    /// The bound address (useful with port 0).
    pub addr: SocketAddr,
    /// The provider in use, as reported in GetSpec.
    pub provider: String,
    /// The bound metrics address, when metrics are served.
    pub metrics_addr: Option<SocketAddr>,
    stop: Option<oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<(), ServerError>>,
}

impl RunningServer {
    /// Stops the server gracefully and waits for it, at most the drain time
    /// for calls in flight; calls still running then are not waited for (their
    /// connections live on the runtime until they close).
    pub async fn stop(mut self) -> Result<(), ServerError> {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        self.task.await.map_err(|e| ServerError::Join(e.to_string()))?
    }

    /// Waits until the server ends on its own (a warm-up failure, for example).
    pub async fn wait(self) -> Result<(), ServerError> {
        self.task.await.map_err(|e| ServerError::Join(e.to_string()))?
    }
}

/// Checks the runtime and package, binds `listener`, and serves in the
/// background until [`RunningServer::stop`].
pub async fn start(options: ServerOptions, listener: TcpListener) -> Result<RunningServer, ServerError> {
    let (stop_tx, stop_rx) = oneshot::channel::<()>();
    let addr = listener.local_addr().map_err(|error| ServerError::Bind { addr: "listener".into(), error })?;
    options.security.check_exposure(addr)?;
    let prepared = prepare(&options).await?;
    let provider = prepared.runtime.device().to_string();
    let metrics_addr = prepared.metrics_listener.as_ref().and_then(|l| l.local_addr().ok());
    let task = tokio::spawn(serve_prepared(options, prepared, listener, async {
        let _ = stop_rx.await;
    }));
    Ok(RunningServer { addr, provider, metrics_addr, stop: Some(stop_tx), task })
}

/// Runs the server on `listener` until `shutdown` resolves.
pub async fn serve(
    options: ServerOptions,
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServerError> {
    let addr = listener.local_addr().map_err(|error| ServerError::Bind { addr: "listener".into(), error })?;
    options.security.check_exposure(addr)?;
    let prepared = prepare(&options).await?;
    serve_prepared(options, prepared, listener, shutdown).await
}

struct Prepared {
    runtime: Runtime,
    package: Arc<ModelPackage>,
    metrics_listener: Option<TcpListener>,
}

/// The checks that must fail before the port opens.
async fn prepare(options: &ServerOptions) -> Result<Prepared, ServerError> {
    // The cheapest check first: a taken metrics port fails before any loading.
    let metrics_listener = match options.metrics_listen {
        Some(addr) => Some(TcpListener::bind(addr).await.map_err(|error| ServerError::MetricsBind { addr, error })?),
        None => None,
    };
    let runtime = Runtime::init(&options.runtime)?;
    tracing::info!(library = %runtime.library().display(), version = runtime.version(), "ONNX Runtime loaded");
    // Registering the provider once here makes a missing GPU fail before the port opens.
    runtime.session_builder()?;
    let package = Arc::new(ModelPackage::load(&options.model_dir)?);
    log_tactile_rate(&package);
    Ok(Prepared { runtime, package, metrics_listener })
}

/// Says at which rate the tactile window is built; warns when the package does
/// not declare one, since its window's length in time then follows the client.
fn log_tactile_rate(package: &ModelPackage) {
    let tactile = package.tactile();
    match tactile.sample_rate_hz() {
        Some(rate) => tracing::info!(
            sample_rate_hz = rate,
            window = tactile.window(),
            "tactile window: {} samples at {rate} Hz ({:.1} ms apart), resampled from each session's stream by timestamp",
            tactile.window(),
            1e3 / rate
        ),
        None => tracing::warn!(
            package = %package.dir().display(),
            "the package declares no tactile.sample_rate_hz: the tactile window is the last {} samples as clients send them, so \
             its length in time depends on each client's rate; add `sample_rate_hz` (the rate of the training logs) to the \
             manifest's [tactile] section (models/FORMAT.md)",
            tactile.window()
        ),
    }
}

async fn serve_prepared(
    mut options: ServerOptions,
    prepared: Prepared,
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServerError> {
    let Prepared { runtime, package, metrics_listener } = prepared;
    let max_batch = options.schedule.as_ref().map_or(options.workers.max_batch, |p| p.max_batch);
    let metrics = Arc::new(metrics::Metrics::new(max_batch));
    let addr = listener.local_addr().map_err(|error| ServerError::Bind { addr: "listener".into(), error })?;
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_service_status("", ServingStatus::NotServing).await;
    health.set_service_status(SERVICE_NAME, ServingStatus::NotServing).await;

    // Both reflection versions: grpcurl asks v1 first, while Python's
    // grpcio-reflection client (and older tools) only speak v1alpha.
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(tacsushi_proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_v1 = reflection().build_v1().map_err(|e| ServerError::Join(format!("reflection v1: {e}")))?;
    let reflection_v1alpha = reflection().build_v1alpha().map_err(|e| ServerError::Join(format!("reflection v1alpha: {e}")))?;
    // The token guards the policy and reflection; health stays open for probes
    // (see `security`). A call the token check lets through marks its
    // connection as a client's, never closed to make room for another.
    let admission = Arc::new(connections::Admission::new(options.connections, options.admission));
    let auth = connections::Vouched::new(options.security.authenticator(), admission.clone());
    let reflection_v1 = InterceptedService::new(reflection_v1, auth.clone());
    let reflection_v1alpha = InterceptedService::new(reflection_v1alpha, auth.clone());

    let core_slot: Arc<OnceLock<Arc<core::Core>>> = Arc::new(OnceLock::new());
    let (shutdown_tx, shutdown_rx) = watch::channel(false);
    // Set at the shutdown signal, before `shutdown_tx`: unready, still serving.
    let (draining_tx, draining_rx) = watch::channel(false);
    // The metrics endpoint (and `/ready`) serves until the server has stopped,
    // so that a balancer sees the drain rather than a refused connection.
    let (metrics_stop_tx, mut metrics_stop_rx) = watch::channel(false);
    let policy = PolicyService::new(core_slot.clone(), shutdown_rx.clone(), metrics.clone())
        .with_sessions(options.heartbeat, options.max_session_age);
    if let Some(listener) = metrics_listener {
        let at = listener.local_addr().map(metrics::describe).unwrap_or_default();
        let serving = metrics::serve(listener, metrics.clone(), core_slot.clone(), draining_rx, async move {
            let _ = metrics_stop_rx.wait_for(|&s| s).await;
        });
        tokio::spawn(async move {
            if let Err(e) = serving.await {
                tracing::error!(error = %e, "metrics endpoint stopped");
            }
        });
        tracing::info!(%at, "metrics");
    }
    let max_message = max_message_bytes(&package);
    let policy = PolicyServer::new(policy).max_decoding_message_size(max_message);
    let policy = InterceptedService::new(arrival::Stamped::new(policy), auth);

    // Warm-up runs beside the listening server, so health can say NOT_SERVING meanwhile.
    let (failed_tx, failed_rx) = oneshot::channel::<ServerError>();
    let gate = options.warmup_gate.take();
    let warm = {
        let health = health.clone();
        let core_slot = core_slot.clone();
        let package = package.clone();
        let workers = options.workers;
        let mut plan = options.schedule.clone();
        let latency_set = options.latency_set;
        // The loopback calls that measure the transport CPU speak plain text
        // and carry no token: with TLS or a token the estimate stands.
        let self_measure = options.security.tls.is_none() && options.security.token.is_none();
        let max_queue_wait = options.max_queue_wait;
        let metrics = metrics.clone();
        let observer: Arc<dyn tacsushi_model::WorkerObserver> = metrics.clone();
        async move {
            if let Some(gate) = gate {
                let _ = gate.await;
            }
            let provider = runtime.device().to_string();
            let started = std::time::Instant::now();
            if let Some(plan) = plan.as_mut().filter(|p| self_measure && p.transport.is_none()) {
                let package = package.clone();
                let max_message = max_message_bytes(&package);
                plan.transport =
                    tokio::task::spawn_blocking(move || transport_cpu::measure(addr, &package, max_message)).await.ok().flatten();
                if plan.transport.is_none() {
                    tracing::warn!("could not measure the transport CPU per request at start-up; the schedule counts the estimate");
                }
            }
            let pool = tokio::task::spawn_blocking(move || match &plan {
                Some(plan) => {
                    WorkerPool::start_scheduled(package.clone(), &runtime, workers, observer, plan).map(|(p, s)| (p, Some(s), package))
                }
                None => match latency_set {
                    Some(set) => WorkerPool::start_with_latency_set(package.clone(), &runtime, workers, observer, set),
                    None => WorkerPool::start_observed(package.clone(), &runtime, workers, observer),
                }
                .map(|p| (p, None, package)),
            })
            .await;
            match pool {
                Ok(Ok((pool, schedule, package))) => {
                    let spec = spec::model_spec(&package, &provider);
                    metrics.model(&spec);
                    let running = log_schedule(&pool, schedule.as_ref(), &metrics);
                    tracing::info!(
                        model = %spec.model_id, hash = %&spec.model_hash[..12], provider = %provider,
                        workers = running.workers, max_batch = running.max_batch, batching = running.policy.as_str(),
                        latency_path = pool.latency_path().is_some(),
                        rss_mib = tacsushi_model::schedule::resident_bytes().unwrap_or(0) >> 20,
                        warmup_ms = started.elapsed().as_millis() as u64, "model warm; serving"
                    );
                    let inference = pool.handle().with_wait_bound(max_queue_wait);
                    let core = Arc::new(core::Core { package, spec, inference });
                    let _ = core_slot.set(core);
                    health.set_service_status("", ServingStatus::Serving).await;
                    health.set_service_status(SERVICE_NAME, ServingStatus::Serving).await;
                    Some(pool)
                }
                Ok(Err(e)) => {
                    let _ = failed_tx.send(e.into());
                    None
                }
                Err(e) => {
                    let _ = failed_tx.send(ServerError::Join(e.to_string()));
                    None
                }
            }
        }
    };
    let warm = tokio::spawn(warm);

    let (signal_tx, signal_rx) = oneshot::channel::<()>();
    let failure = Arc::new(std::sync::Mutex::new(None::<ServerError>));
    {
        let failure = failure.clone();
        let health = health.clone();
        let unready_delay = options.unready_delay;
        let metrics = metrics.clone();
        tokio::spawn(async move {
            let requested = tokio::select! {
                _ = shutdown => true,
                Ok(e) = failed_rx => {
                    tracing::error!(error = %e, "start-up failed");
                    if let Ok(mut f) = failure.lock() { *f = Some(e); }
                    false
                }
            };
            // Draining, in order: unready (health NOT_SERVING, /ready 503)
            // while still serving for --unready-delay, so that a balancer
            // stops sending new sessions here; then new calls are refused and
            // every session moves once the chunks it owes are answered.
            // Without the delay, calls are refused first, so that a client
            // that sees NOT_SERVING is never admitted afterwards.
            let unready_delay = if requested { unready_delay } else { Duration::ZERO };
            if unready_delay.is_zero() {
                let _ = shutdown_tx.send(true);
            }
            let _ = draining_tx.send(true);
            metrics.set_draining();
            health.set_service_status("", ServingStatus::NotServing).await;
            health.set_service_status(SERVICE_NAME, ServingStatus::NotServing).await;
            if requested {
                tracing::info!(unready_for = ?unready_delay, "shutdown requested; unready, sessions move after --unready-delay");
            }
            if !unready_delay.is_zero() {
                tokio::time::sleep(unready_delay).await;
                let _ = shutdown_tx.send(true);
            }
            tracing::info!("draining: new calls refused, sessions moving");
            let _ = signal_tx.send(());
        });
    }

    let transport = options.security.transport();
    tracing::info!(
        %addr, ?transport, token = options.security.token.is_some(),
        max_connections = options.connections.max_connections,
        max_connections_per_peer = options.admission.max_per_peer,
        evict_idle_after = ?options.admission.evict_idle_after,
        handshake_timeout = ?options.connections.handshake_timeout,
        max_queue_wait = ?options.max_queue_wait,
        io_threads = tokio::runtime::Handle::current().metrics().num_workers(), "listening"
    );
    let (drained_tx, drained_rx) = oneshot::channel::<()>();
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = &options.security.tls {
        builder = builder.tls_config(tls.server_config(options.connections.handshake_timeout))?;
    }
    let incoming = connections::incoming(listener, admission, options.security.tls.is_none(), metrics.clone());
    let server = builder
        .http2_keepalive_interval(Some(Duration::from_secs(10)))
        // A camera image spans several 16 KiB frames by default; larger frames
        // cut per-request syscalls (measured in tests/benches/serving.rs).
        .max_frame_size(Some(1 << 20))
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(policy)
        .serve_with_incoming_shutdown(incoming, async move {
            let _ = signal_rx.await;
            let _ = drained_tx.send(());
        });
    // Boxed, not `tokio::pin!`ed: the `drop` below must end the future (and
    // with it the connections still open past the drain deadline) before the
    // metrics endpoint and the workers stop, not at the end of this function.
    let mut server = Box::pin(server);
    let result = tokio::select! {
        r = &mut server => r,
        _ = async { let _ = drained_rx.await; tokio::time::sleep(options.drain).await } => {
            tracing::warn!("drain deadline passed; not waiting for the remaining calls (they end with their connections, or with the process)");
            Ok(())
        }
    };
    drop(server);
    let _ = metrics_stop_tx.send(true);
    drop(core_slot);
    if warm.is_finished() {
        if let Ok(Some(pool)) = warm.await {
            let _ = tokio::task::spawn_blocking(move || pool.shutdown()).await;
        }
    } else {
        // Stopped during warm-up (for TensorRT that can be minutes of engine
        // building): exit now rather than wait for it. A session load already
        // running on a blocking thread is left to finish or die with the process.
        tracing::warn!("stopping before warm-up finished");
        warm.abort();
    }
    result?;
    if let Some(e) = failure.lock().ok().and_then(|mut f| f.take()) {
        return Err(e);
    }
    tracing::info!("stopped");
    Ok(())
}

/// Logs the running schedule and, when one was measured, the measured table
/// (one line per candidate, `*` on the one running); records both in the
/// metrics. Returns the running configuration.
fn log_schedule(pool: &WorkerPool, schedule: Option<&tacsushi_model::Schedule>, metrics: &metrics::Metrics) -> WorkerConfig {
    let running = pool.config();
    // Greedy batches whatever waits (an explicit --max-batch, measured
    // schedule or not); measured, what the cost model says pays.
    let up_to = pool.handle().drain_batch();
    match schedule {
        Some(s) => {
            let chosen = s.chosen();
            metrics.schedule_measured(s);
            metrics.schedule_running(running.workers, Some(chosen.candidate.intra_threads), running.policy, running.max_batch, up_to);
            let lane = pool.latency_path();
            metrics.latency_path(lane.as_ref());
            let ms = |d: std::time::Duration| format!("{:.2}ms", d.as_secs_f64() * 1e3);
            let lane = lane.map_or_else(
                || "off (--latency-path off, or no faster single request than the workers')".to_owned(),
                |c| format!("1x{} (one request {} against {} on a worker), chosen per batch", s.cores, ms(c.latency), ms(c.throughput)),
            );
            tracing::info!(
                workers = running.workers,
                intra_threads = chosen.candidate.intra_threads,
                latency_path = %lane,
                batching = running.policy.as_str(),
                batches_up_to = up_to,
                cores = s.cores,
                latency_target_ms = s.latency_target.as_millis() as u64,
                measured_ms = s.took.as_millis() as u64,
                "schedule measured (--workers/--intra-threads/--max-batch override it):\n{}",
                s.table().trim_end()
            );
        }
        None => {
            let table: Vec<String> =
                pool.handle().cost_estimates().iter().map(|(b, d)| format!("B{b}={:.3}ms", d.as_secs_f64() * 1e3)).collect();
            metrics.schedule_running(running.workers, None, running.policy, running.max_batch, up_to);
            metrics.latency_path(pool.latency_path().as_ref());
            tracing::info!(
                workers = running.workers,
                batching = running.policy.as_str(),
                max_batch = running.max_batch,
                "schedule as configured; warm-up cost per batch: {}",
                table.join(", ")
            );
        }
    }
    running
}

/// Transport limit on one message: a backstop against memory abuse, not the
/// validation. It sits well above what a valid request needs (every camera as
/// raw RGB8 four times over, at least 32 MiB, so a whole 4K frame sent by
/// mistake still fits), so that likely mistakes reach the field checks and get
/// INVALID_ARGUMENT naming the field. Only a message over it is refused by
/// tonic itself, with OUT_OF_RANGE, before it is read.
fn max_message_bytes(package: &ModelPackage) -> usize {
    let images: usize = package.cameras().iter().map(|c| c.width as usize * c.height as usize * 3 * 4).sum();
    let tactile = package.tactile().channels() * package.tactile().window() * 5;
    (images + tactile + (64 << 10)).max(32 << 20)
}
