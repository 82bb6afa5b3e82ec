//! Prometheus metrics, served in the text exposition format on their own
//! listen address (so a scraper never needs the robots' port or token).
//!
//! | metric | type | labels |
//! |---|---|---|
//! | `tacsushi_requests_total` | counter | `method` (`Predict`, `GetSpec`, `Session.chunk`, `Session.message` for refused samples and opens-in-session), `code` (gRPC code name; a Predict whose caller went away counts as CANCELLED) |
//! | `tacsushi_dropped_total` | counter | `reason` (`cancelled`, `deadline_exceeded`): jobs skipped before compute |
//! | `tacsushi_withheld_chunks_total` | counter | chunks computed with a non-finite target and answered INTERNAL instead |
//! | `tacsushi_queue_depth` | gauge | jobs waiting for a worker, read at scrape time |
//! | `tacsushi_open_sessions` | gauge | Session streams open |
//! | `tacsushi_sessions_moved_total` | counter | `reason` (`draining`, `session_age`): sessions the server ended so that the client reconnects (`Reconnect`, or UNAVAILABLE to old clients) |
//! | `tacsushi_draining` | gauge | 1 from SIGTERM until exit (`/ready` answers 503 meanwhile) |
//! | `tacsushi_open_connections` | gauge | gRPC connections open, those in their handshake (plain text or TLS) included |
//! | `tacsushi_connections_refused_total` | counter | connections closed without being served because no slot could be made for them: at accept, their peer had `--max-connections-per-peer` open or `--max-connections` were in their handshake; at the end of their handshake, `--max-connections` were established. Connections closed to make room (idle past `--evict-idle-after`) are not counted |
//! | `tacsushi_handshake_timeouts_total` | counter | plain-text connections closed for not sending the HTTP/2 preface and the frame after it (SETTINGS) within `--handshake-timeout`; TLS handshakes that time out are not counted |
//! | `tacsushi_batch_size` | histogram | jobs per batch run |
//! | `tacsushi_stage_seconds` | histogram | `stage`: per request `queue`, `preprocess`, `total`, `outside` (`StageDurations.outside_us`), `receive` (`receive_us`: headers to the body's last frame, the wire) and two parts of `outside`, `decode` (body's last frame to decoded request) and `reply` (batch finished to reply built); per batch `backbone`, `tactile_encoder`, `fusion`, `head`, `batch`, `batch_other` (the batch beyond its four graphs) |
//! | `tacsushi_model_info` | gauge (1) | `model_id`, `model_hash`, `provider`, `contract` |
//! | `tacsushi_schedule_info` | gauge (1) | the running schedule: `workers`, `intra_threads` (`shared` for the process's pool), `batching` (`greedy`, `measured`), `max_batch`, `batches_up_to` (the largest batch the measured policy runs; `max_batch` when greedy) |
//! | `tacsushi_schedule_batch_seconds` | gauge | `workers`, `intra_threads`, `batch`: each candidate's measured time of one batch at warm-up (`--workers`/`--intra-threads` unset) |
//! | `tacsushi_schedule_cpu_per_item_seconds` | gauge | same labels: CPU time per item while measuring |
//! | `tacsushi_schedule_capacity_rps` | gauge | `workers`, `intra_threads`: each candidate's estimated capacity at the latency target |
//! | `tacsushi_schedule_serving_cpu_seconds` | gauge | `part`: the CPU per request outside inference those capacities count, `preprocess` (this package's, measured at warm-up) and `transport` (gRPC, decoding, reply: measured at start-up over loopback, an estimate with TLS or a token) |
//! | `tacsushi_path_requests_total` | counter | `path` (`latency`, `throughput`): requests computed on each session set ([`tacsushi_model::path`]); without a latency set every one is `throughput` |
//! | `tacsushi_path_single_seconds` | gauge | `path`: one request's measured time on each set, the costs the path is chosen on (only when a latency set is kept) |
//!
//! Each server owns its registry (no global state), so several servers in one
//! process, tests included, count separately.

use std::net::SocketAddr;
use std::sync::atomic::AtomicI64;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;
use tacsushi_model::{BatchPolicy, BatchReport, ComputePath, DropReason, PathCosts, Schedule, WorkerObserver};
use tacsushi_proto::v1::{Chunk, ModelSpec};
use tokio::net::TcpListener;
use tokio::sync::watch;
use tonic::Code;

use tacsushi_proto::code_name;

use crate::core::{Core, OutsideSplit};

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RequestLabels {
    method: &'static str,
    code: &'static str,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct StageLabels {
    stage: &'static str,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct MoveLabels {
    reason: &'static str,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct DropLabels {
    reason: &'static str,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct InfoLabels {
    model_id: String,
    model_hash: String,
    provider: String,
    contract: String,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct ScheduleLabels {
    workers: String,
    intra_threads: String,
    batching: &'static str,
    max_batch: String,
    batches_up_to: String,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct CandidateLabels {
    workers: String,
    intra_threads: String,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct PartLabels {
    part: &'static str,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct BucketLabels {
    workers: String,
    intra_threads: String,
    batch: String,
}

type FloatGauge<L> = Family<L, Gauge<f64, std::sync::atomic::AtomicU64>>;

type HistogramFamily<L> = Family<L, Histogram, fn() -> Histogram>;

/// The server's metrics. Cheap to update from any thread.
pub struct Metrics {
    registry: Registry,
    requests: Family<RequestLabels, Counter>,
    dropped: Family<DropLabels, Counter>,
    withheld: Counter,
    queue_depth: Gauge,
    open_sessions: Gauge<i64, AtomicI64>,
    moved: Family<MoveLabels, Counter>,
    draining: Gauge<i64, AtomicI64>,
    open_connections: Gauge<i64, AtomicI64>,
    connections_refused: Counter,
    handshake_timeouts: Counter,
    batch_size: Histogram,
    /// One histogram per [`Stage`], resolved once so that recording a stage
    /// is no label lookup on the request path.
    stages: [Histogram; Stage::ALL.len()],
    info: Family<InfoLabels, Gauge>,
    schedule: Family<ScheduleLabels, Gauge>,
    schedule_batch: FloatGauge<BucketLabels>,
    schedule_cpu: FloatGauge<BucketLabels>,
    schedule_capacity: FloatGauge<CandidateLabels>,
    schedule_serving: FloatGauge<PartLabels>,
    /// Requests per path, resolved once: `[latency, throughput]`.
    path_requests: [Counter; 2],
    path_single: FloatGauge<PathLabels>,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct PathLabels {
    path: &'static str,
}

/// The `stage` label values of `tacsushi_stage_seconds`.
#[derive(Debug, Clone, Copy)]
enum Stage {
    Queue,
    Preprocess,
    Total,
    Backbone,
    TactileEncoder,
    Fusion,
    Head,
    Batch,
    Outside,
    Receive,
    Decode,
    Reply,
    BatchOther,
}

impl Stage {
    const ALL: [Stage; 13] = [
        Stage::Queue,
        Stage::Preprocess,
        Stage::Total,
        Stage::Backbone,
        Stage::TactileEncoder,
        Stage::Fusion,
        Stage::Head,
        Stage::Batch,
        Stage::Outside,
        Stage::Receive,
        Stage::Decode,
        Stage::Reply,
        Stage::BatchOther,
    ];

    fn label(self) -> &'static str {
        match self {
            Stage::Queue => "queue",
            Stage::Preprocess => "preprocess",
            Stage::Total => "total",
            Stage::Backbone => "backbone",
            Stage::TactileEncoder => "tactile_encoder",
            Stage::Fusion => "fusion",
            Stage::Head => "head",
            Stage::Batch => "batch",
            Stage::Outside => "outside",
            Stage::Receive => "receive",
            Stage::Decode => "decode",
            Stage::Reply => "reply",
            Stage::BatchOther => "batch_other",
        }
    }
}

/// Latency buckets: 50 µs doubling to about 0.8 s, enough for a tiny model on
/// CPU and a large one on a busy GPU.
fn latency_histogram() -> Histogram {
    Histogram::new(exponential_buckets(50e-6, 2.0, 15))
}

impl Metrics {
    /// A registry with every metric registered and at zero. `max_batch` sizes
    /// the batch-size buckets (1, 2, 3, ... up to it).
    pub fn new(max_batch: usize) -> Self {
        let mut registry = Registry::with_prefix("tacsushi");
        let requests = Family::<RequestLabels, Counter>::default();
        registry.register("requests", "Calls answered, by method and gRPC status code", requests.clone());
        let dropped = Family::<DropLabels, Counter>::default();
        registry.register("dropped", "Jobs skipped before compute, by reason", dropped.clone());
        let withheld = Counter::default();
        registry.register("withheld_chunks", "Chunks computed with a non-finite target, answered INTERNAL instead", withheld.clone());
        let queue_depth = Gauge::default();
        registry.register("queue_depth", "Jobs waiting for an inference worker", queue_depth.clone());
        let open_sessions = Gauge::<i64, AtomicI64>::default();
        registry.register("open_sessions", "Session streams currently open", open_sessions.clone());
        let moved = Family::<MoveLabels, Counter>::default();
        registry.register("sessions_moved", "Sessions the server ended so that the client reconnects, by reason", moved.clone());
        let draining = Gauge::<i64, AtomicI64>::default();
        registry.register("draining", "1 while the server drains (after SIGTERM): /ready answers 503", draining.clone());
        let open_connections = Gauge::<i64, AtomicI64>::default();
        registry.register("open_connections", "gRPC connections currently open", open_connections.clone());
        let connections_refused = Counter::default();
        registry.register(
            "connections_refused",
            "Connections closed without being served: no slot free for them (--max-connections-per-peer, or --max-connections in their handshake or established) and none idle past --evict-idle-after to take",
            connections_refused.clone(),
        );
        let handshake_timeouts = Counter::default();
        registry.register(
            "handshake_timeouts",
            "Plain-text connections closed for sending no HTTP/2 preface and SETTINGS within --handshake-timeout",
            handshake_timeouts.clone(),
        );
        let batch_size = Histogram::new((1..=max_batch.max(1)).map(|b| b as f64));
        registry.register("batch_size", "Jobs per batch run by a worker", batch_size.clone());
        let family: HistogramFamily<StageLabels> = Family::new_with_constructor(latency_histogram);
        registry.register_with_unit(
            "stage",
            "Time per stage: per request queue, preprocess and total; per batch the four graphs and the whole batch",
            prometheus_client::registry::Unit::Seconds,
            family.clone(),
        );
        let stages = Stage::ALL.map(|s| family.get_or_create(&StageLabels { stage: s.label() }).clone());
        let info = Family::<InfoLabels, Gauge>::default();
        registry.register("model_info", "The model being served (value 1)", info.clone());
        let schedule = Family::<ScheduleLabels, Gauge>::default();
        registry.register("schedule_info", "The running schedule: workers, intra-op threads, batching (value 1)", schedule.clone());
        let schedule_batch = FloatGauge::<BucketLabels>::default();
        registry.register_with_unit(
            "schedule_batch",
            "Measured time of one batch per candidate configuration and bucket, at warm-up",
            prometheus_client::registry::Unit::Seconds,
            schedule_batch.clone(),
        );
        let schedule_cpu = FloatGauge::<BucketLabels>::default();
        registry.register_with_unit(
            "schedule_cpu_per_item",
            "Measured CPU time per item per candidate configuration and bucket, at warm-up",
            prometheus_client::registry::Unit::Seconds,
            schedule_cpu.clone(),
        );
        let schedule_capacity = FloatGauge::<CandidateLabels>::default();
        registry.register(
            "schedule_capacity_rps",
            "Estimated requests per second per candidate configuration at the latency target",
            schedule_capacity.clone(),
        );
        let schedule_serving = FloatGauge::<PartLabels>::default();
        registry.register_with_unit(
            "schedule_serving_cpu",
            "CPU per request outside inference that the capacities count, by part (preprocess measured at warm-up, transport measured at start-up or estimated)",
            prometheus_client::registry::Unit::Seconds,
            schedule_serving.clone(),
        );
        let path_family = Family::<PathLabels, Counter>::default();
        registry.register(
            "path_requests",
            "Requests computed on each session set: latency (all cores) or throughput (the workers)",
            path_family.clone(),
        );
        // Both exported from the start, so a share can be read at zero load too.
        let path_requests =
            [ComputePath::Latency, ComputePath::Throughput].map(|p| path_family.get_or_create(&PathLabels { path: p.as_str() }).clone());
        let path_single = FloatGauge::<PathLabels>::default();
        registry.register_with_unit(
            "path_single",
            "One request's measured time on each session set, the costs the per-batch path is chosen on",
            prometheus_client::registry::Unit::Seconds,
            path_single.clone(),
        );
        Self {
            registry,
            requests,
            dropped,
            withheld,
            queue_depth,
            open_sessions,
            moved,
            draining,
            open_connections,
            connections_refused,
            handshake_timeouts,
            batch_size,
            stages,
            info,
            schedule,
            schedule_batch,
            schedule_cpu,
            schedule_capacity,
            schedule_serving,
            path_requests,
            path_single,
        }
    }

    /// Records the running configuration: `workers` owner threads with
    /// `intra_threads` each (`None`: the process's shared pool), batching.
    pub fn schedule_running(&self, workers: usize, intra_threads: Option<usize>, policy: BatchPolicy, max_batch: usize, up_to: usize) {
        let labels = ScheduleLabels {
            workers: workers.to_string(),
            intra_threads: intra_threads.map_or_else(|| "shared".to_owned(), |n| n.to_string()),
            batching: policy.as_str(),
            max_batch: max_batch.to_string(),
            batches_up_to: up_to.to_string(),
        };
        self.schedule.get_or_create(&labels).set(1);
    }

    /// Records the latency path's costs, when the pool keeps one.
    pub fn latency_path(&self, costs: Option<&PathCosts>) {
        if let Some(c) = costs {
            self.path_single.get_or_create(&PathLabels { path: ComputePath::Latency.as_str() }).set(c.latency.as_secs_f64());
            self.path_single.get_or_create(&PathLabels { path: ComputePath::Throughput.as_str() }).set(c.throughput.as_secs_f64());
        }
    }

    /// Records what the warm-up measured for every candidate.
    pub fn schedule_measured(&self, schedule: &Schedule) {
        for (part, cpu) in [("preprocess", schedule.serving.preprocess), ("transport", schedule.serving.transport)] {
            self.schedule_serving.get_or_create(&PartLabels { part }).set(cpu.as_secs_f64());
        }
        for (i, m) in schedule.measured.iter().enumerate() {
            let (workers, intra_threads) = (m.candidate.workers.to_string(), m.candidate.intra_threads.to_string());
            let capacity = schedule.capacity_rps(i);
            self.schedule_capacity
                .get_or_create(&CandidateLabels { workers: workers.clone(), intra_threads: intra_threads.clone() })
                .set(capacity);
            for b in &m.buckets {
                let labels = BucketLabels { workers: workers.clone(), intra_threads: intra_threads.clone(), batch: b.batch.to_string() };
                self.schedule_batch.get_or_create(&labels).set(b.run.as_secs_f64());
                if let Some(cpu) = b.cpu_per_item {
                    self.schedule_cpu.get_or_create(&labels).set(cpu.as_secs_f64());
                }
            }
        }
    }

    /// Records the model being served, once it is warm.
    pub fn model(&self, spec: &ModelSpec) {
        let labels = InfoLabels {
            model_id: spec.model_id.clone(),
            model_hash: spec.model_hash.clone(),
            provider: spec.execution_provider.clone(),
            contract: spec.contract_version.to_string(),
        };
        self.info.get_or_create(&labels).set(1);
    }

    /// Counts one answered call.
    pub fn request(&self, method: &'static str, code: Code) {
        self.requests.get_or_create(&RequestLabels { method, code: code_name(code) }).inc();
    }

    /// Records the per-request stages of a chunk that was sent, and the known
    /// parts of its time outside them.
    pub fn chunk(&self, chunk: &Chunk, split: &OutsideSplit) {
        if let Some(t) = &chunk.timings {
            let us = |v: u64| v as f64 * 1e-6;
            self.stage(Stage::Queue, us(t.queue_us));
            self.stage(Stage::Preprocess, us(t.preprocess_us));
            self.stage(Stage::Total, us(t.total_us));
            self.stage(Stage::Outside, us(t.outside_us));
            self.stage(Stage::Receive, us(t.receive_us));
            self.stage(Stage::Decode, split.decode.as_secs_f64());
            self.stage(Stage::Reply, split.reply.as_secs_f64());
        }
    }

    /// Counts a chunk withheld because a target was not finite. The first one
    /// is also logged as an error: the model, not a client, is at fault.
    pub fn withheld(&self) {
        if self.withheld.inc() == 0 {
            tracing::error!("the model produced a non-finite action; chunks are withheld (tacsushi_withheld_chunks_total counts them)");
        }
    }

    /// A guard that counts an open session until dropped.
    pub fn session_opened(self: &Arc<Self>) -> OpenSession {
        self.open_sessions.inc();
        OpenSession(self.clone())
    }

    /// Counts a session the server moved (`reason`: `draining`, `session_age`).
    pub fn session_moved(&self, reason: &'static str) {
        self.moved.get_or_create(&MoveLabels { reason }).inc();
    }

    /// Marks the server as draining (the gauge reads 1).
    pub fn set_draining(&self) {
        self.draining.set(1);
    }

    /// A guard that counts an open gRPC connection until dropped.
    pub fn connection_opened(self: &Arc<Self>) -> OpenConnection {
        self.open_connections.inc();
        OpenConnection(self.clone())
    }

    /// Counts a connection refused: no slot free and none to make (see the
    /// module's table), at accept or at the end of its handshake.
    pub fn connection_refused(&self) {
        self.connections_refused.inc();
    }

    /// Counts a plain-text connection closed for sending no preface and
    /// SETTINGS within `--handshake-timeout`.
    pub fn handshake_timed_out(&self) {
        self.handshake_timeouts.inc();
    }

    fn stage(&self, stage: Stage, seconds: f64) {
        self.stages[stage as usize].observe(seconds);
    }

    /// The text exposition of every metric, with the queue depth read now.
    pub fn render(&self, core: Option<&Core>) -> String {
        if let Some(core) = core {
            self.queue_depth.set(core.inference.queue_depth() as i64);
        }
        let mut out = String::new();
        // Encoding into a String cannot fail.
        let _ = prometheus_client::encoding::text::encode(&mut out, &self.registry);
        out
    }
}

impl WorkerObserver for Metrics {
    fn batch(&self, report: &BatchReport) {
        self.batch_size.observe(report.size as f64);
        let i = match report.path {
            ComputePath::Latency => 0,
            ComputePath::Throughput => 1,
        };
        self.path_requests[i].inc_by(report.size as u64);
        let s = |d: Duration| d.as_secs_f64();
        self.stage(Stage::Backbone, s(report.times.backbone));
        self.stage(Stage::TactileEncoder, s(report.times.tactile));
        self.stage(Stage::Fusion, s(report.times.fusion));
        self.stage(Stage::Head, s(report.times.head));
        self.stage(Stage::Batch, s(report.took));
        let graphs = report.times.graphs();
        self.stage(Stage::BatchOther, s(report.took.saturating_sub(graphs)));
    }

    fn dropped(&self, reason: DropReason) {
        let reason = match reason {
            DropReason::Cancelled => "cancelled",
            DropReason::DeadlineExceeded => "deadline_exceeded",
        };
        self.dropped.get_or_create(&DropLabels { reason }).inc();
    }
}

/// Counts an open session; decrements when dropped.
pub struct OpenSession(Arc<Metrics>);

impl Drop for OpenSession {
    fn drop(&mut self) {
        self.0.open_sessions.dec();
    }
}

/// Counts an open connection; decrements when dropped.
pub struct OpenConnection(Arc<Metrics>);

impl Drop for OpenConnection {
    fn drop(&mut self) {
        self.0.open_connections.dec();
    }
}

/// Serves `GET /metrics`, `GET /live` and `GET /ready` on `listener` until
/// `shutdown` resolves.
///
/// `/live` answers 200 while the process serves HTTP at all. `/ready` answers
/// 200 only when the model is warm and the server is not draining, else 503:
/// a balancer's health check (HAProxy `option httpchk GET /ready`) sends new
/// sessions elsewhere while the open ones finish. Plain HTTP/1.1, no token,
/// like the metrics.
pub async fn serve(
    listener: TcpListener,
    metrics: Arc<Metrics>,
    core: Arc<OnceLock<Arc<Core>>>,
    draining: watch::Receiver<bool>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let ready_core = core.clone();
    let readiness = move || {
        let ready = ready_core.get().is_some() && !*draining.borrow();
        async move {
            if ready {
                (axum::http::StatusCode::OK, "ready\n")
            } else {
                (axum::http::StatusCode::SERVICE_UNAVAILABLE, "not ready (warming up or draining)\n")
            }
        }
    };
    let app =
        axum::Router::new().route("/live", axum::routing::get(|| async { "live\n" })).route("/ready", axum::routing::get(readiness)).route(
            "/metrics",
            axum::routing::get(move || {
                let metrics = metrics.clone();
                let core = core.clone();
                async move {
                    let body = metrics.render(core.get().map(|c| c.as_ref()));
                    ([(axum::http::header::CONTENT_TYPE, "application/openmetrics-text; version=1.0.0; charset=utf-8")], body)
                }
            }),
        );
    axum::serve(listener, app).with_graceful_shutdown(shutdown).await
}

/// The address the metrics endpoint is bound to, for logs.
pub fn describe(addr: SocketAddr) -> String {
    format!("http://{addr}/metrics")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_stage_indexes_its_own_histogram() {
        for (i, stage) in Stage::ALL.iter().enumerate() {
            assert_eq!(*stage as usize, i, "{stage:?} is listed out of declaration order in Stage::ALL");
        }
        let m = Metrics::new(8);
        m.stage(Stage::Head, 0.001);
        let text = m.render(None);
        let count = |stage: &str| {
            text.lines().find(|l| l.starts_with(&format!("tacsushi_stage_seconds_count{{stage=\"{stage}\"}}"))).map(|l| l.to_owned())
        };
        assert_eq!(count("head").as_deref(), Some(r#"tacsushi_stage_seconds_count{stage="head"} 1"#));
        assert_eq!(count("fusion").as_deref(), Some(r#"tacsushi_stage_seconds_count{stage="fusion"} 0"#));
    }
}
