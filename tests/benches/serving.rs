//! Serving benchmark: the in-process pipeline against one `Predict` round trip
//! on loopback, for the reference packages, side by side in one run.
//!
//! ```text
//! cargo bench -p tacsushi-tests --bench serving              # tiny and small
//! cargo bench -p tacsushi-tests --bench serving -- tiny      # only tiny
//! ```
//!
//! Environment (an empty value counts as unset):
//! - `TACSUSHI_BENCH_ITERS`: measured rounds per model (default 300 for `tiny`,
//!   60 for `small`, 100 otherwise); warm-up (excluded) is a tenth, at least 10;
//! - `TACSUSHI_BENCH_THREADS`: ONNX Runtime intra-op threads, for the in-process
//!   pipeline and the server alike (default 1: the model targets are for one core);
//! - `TACSUSHI_BENCH_JSON=path`: also write every number as JSON;
//! - `TACSUSHI_BENCH_KINDS=rpc,echo,...`: diagnostic, run only those kinds of
//!   measurement (names in `Kind::key`), e.g. to profile one path under `perf`.
//!
//! The report: (1) the pipeline per stage at batch 1 and 8, (2) the `Predict`
//! round trip and the server's own `Chunk.timings`, (3) the serving overhead
//! (round trip − in-process preprocess + pipeline) against the 0.3 ms target for
//! `tiny`, for the servers in this process and for the shipped release binary
//! in its own process (as deployed), and `outside_us` against 50 µs, (4) reference points that split that overhead, taken in the same
//! rounds (see [`Kind`]: worker pool hand-off without gRPC, `GetSpec`, refused
//! `Predict`s, an echo server of the same contract, client-side variants, bare
//! thread wake-ups), (5) the same kinds back to back with CPU time and context
//! switches per call by thread group.
//!
//! The machine is shared and noisy, so everything is reported as medians (and
//! p90), the kinds of measurement are interleaved round by round (in a rotating
//! order) and the models are interleaved with one another. Nothing here fails
//! on speed: the overhead target is printed, never asserted.

use std::hint::black_box;
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use tacsushi_client::proto::{Chunk, GetSpecRequest, ModelSpec, Observation, PredictRequest};
use tacsushi_client::{ConnectOptions, PayloadGenerator, PolicyConnection, RawClient};
use tacsushi_model::{InferenceHandle, ModelPackage, Pipeline, Prepared, Runtime, WorkerConfig, WorkerPool};
use tacsushi_server::{RunningServer, ServerOptions};
use tacsushi_tests as support;

/// Distinct observations cycled through (different images and tactile windows).
const DISTINCT: usize = 16;
/// The larger batch measured in-process.
const BATCH: usize = 8;
/// The overhead target for `tiny`, in milliseconds.
const TARGET_MS: f64 = 0.3;
/// The target for the server's own time outside every stage (`outside_us`), µs.
const OUTSIDE_TARGET_US: f64 = 50.0;
/// The spin the main server's worker is given (the second server has none),
/// for section 2b; `--spin` is off by default (see `DEFAULT_SPIN`), so the
/// second server is the one that ships: section 3 reports both.
const SPIN: Duration = Duration::from_micros(200);
/// Worker configuration of the server (and of the in-process pool reference).
const WORKERS: WorkerConfig = WorkerConfig {
    workers: 1,
    max_batch: 1,
    queue_capacity: 64,
    max_wait: std::time::Duration::ZERO,
    spin: SPIN,
    policy: tacsushi_model::BatchPolicy::Greedy,
};

/// One kind of measurement taken each round.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    /// Preprocess and pipeline at batch 1, on the bench thread.
    InProc1,
    /// Preprocess 8 observations and run them as one batch.
    InProc8,
    /// `PolicyConnection::predict` round trip.
    Rpc,
    /// The same round trip to a second server whose worker never spins for an
    /// announced request (`WorkerConfig::spin` zero): the before of the spin.
    RpcNoSpin,
    /// Preprocess here, then `InferenceHandle::infer` on an in-process worker
    /// pool configured like the server's (crossbeam queue, owner thread, oneshot).
    Pool,
    /// `GetSpec` round trip (raw client): gRPC + HTTP/2 with tiny messages.
    GetSpec,
    /// `Predict` with the full payload but an empty instruction (raw client):
    /// the server decodes the request and refuses it before any preprocessing.
    Refused,
    /// `Predict` with no observation (raw client): refused at once, a tiny
    /// request and the same trailers-only reply as [`Kind::Refused`].
    RefusedEmpty,
    /// The same round trip to the shipped `tacsushi-server` binary in its own
    /// process, as deployed (its own tokio runtime and threads, nothing else
    /// of the bench's on them), with the same worker and thread settings.
    RpcProcess,
    /// `Predict` timed inside a task on the tokio runtime (no hop to and from
    /// the bench thread, as when a client's control loop is itself a task).
    RpcInTask,
    /// `GetSpec` timed inside a task on the tokio runtime.
    GetSpecInTask,
    /// `Predict` from a second connection living on a current-thread runtime
    /// driven by the bench thread: the client side does no thread hand-off at all.
    RpcCurrentThread,
    /// `GetSpec` on that current-thread connection.
    GetSpecCurrentThread,
    /// Ping-pong with a parked std thread over two std channels: two thread wake-ups.
    WakeThread,
    /// `block_on(spawn(async {}))` from the bench thread: a hop to a tokio worker and back.
    WakeTokio,
    /// `Predict` (raw client, full payload) against an echo server: the same
    /// contract and messages, the handler only builds a chunk. The gRPC floor
    /// for these message sizes, with tonic's defaults (16 KiB HTTP/2 frames).
    Echo,
    /// The echo server allowing 1 MiB HTTP/2 frames (`Server::max_frame_size`),
    /// so the request travels as one DATA frame instead of 16 KiB ones.
    EchoBigFrames,
    /// The echo server handing each request to a std thread and awaiting a
    /// tokio oneshot back (the shape of the worker pool hand-off), no compute.
    EchoHandoff,
}

const KINDS: [Kind; 18] = [
    Kind::InProc1,
    Kind::Rpc,
    Kind::RpcNoSpin,
    Kind::RpcProcess,
    Kind::InProc8,
    Kind::Pool,
    Kind::GetSpec,
    Kind::Refused,
    Kind::RefusedEmpty,
    Kind::RpcInTask,
    Kind::GetSpecInTask,
    Kind::RpcCurrentThread,
    Kind::GetSpecCurrentThread,
    Kind::WakeThread,
    Kind::WakeTokio,
    Kind::Echo,
    Kind::EchoBigFrames,
    Kind::EchoHandoff,
];

/// Samples in microseconds.
#[derive(Debug, Default, Clone)]
struct Samples(Vec<f64>);

impl Samples {
    fn push(&mut self, d: Duration) {
        self.0.push(d.as_secs_f64() * 1e6);
    }
    fn push_us(&mut self, us: f64) {
        self.0.push(us);
    }
    fn sorted(&self) -> Vec<f64> {
        let mut v = self.0.clone();
        v.sort_by(|a, b| a.total_cmp(b));
        v
    }
    /// Nearest-rank quantile.
    fn quantile(&self, q: f64) -> f64 {
        let v = self.sorted();
        if v.is_empty() {
            return f64::NAN;
        }
        let rank = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len());
        v[rank - 1]
    }
    fn median(&self) -> f64 {
        let v = self.sorted();
        match v.len() {
            0 => f64::NAN,
            n if n % 2 == 1 => v[n / 2],
            n => (v[n / 2 - 1] + v[n / 2]) / 2.0,
        }
    }
    fn p90(&self) -> f64 {
        self.quantile(0.9)
    }
    fn json(&self) -> Value {
        json!({ "median_us": self.median(), "p90_us": self.p90(), "min_us": self.quantile(0.0), "n": self.0.len() })
    }
}

/// Per-stage samples of one in-process batch size.
#[derive(Debug, Default)]
struct StageSamples {
    preprocess: Samples,
    backbone: Samples,
    tactile: Samples,
    fusion: Samples,
    head: Samples,
    /// Wall time of `Pipeline::run`.
    pipeline: Samples,
    /// Preprocess + pipeline.
    total: Samples,
}

impl StageSamples {
    fn rows(&self) -> [(&'static str, &Samples); 7] {
        [
            ("preprocess", &self.preprocess),
            ("backbone", &self.backbone),
            ("tactile encoder", &self.tactile),
            ("fusion", &self.fusion),
            ("head", &self.head),
            ("pipeline (run wall)", &self.pipeline),
            ("total", &self.total),
        ]
    }
    fn json(&self) -> Value {
        Value::Object(self.rows().iter().map(|(k, s)| (k.replace([' ', '(', ')'], "_"), s.json())).collect())
    }
}

/// `Chunk.timings` as reported by the server.
#[derive(Debug, Default)]
struct ServerTimings {
    queue: Samples,
    preprocess: Samples,
    backbone: Samples,
    tactile: Samples,
    fusion: Samples,
    head: Samples,
    total: Samples,
    /// `receive_us`: the request body on the wire after the headers.
    receive: Samples,
    /// `outside_us`: total − (receive + queue + preprocess + the four graphs), as the server reports it.
    outside: Samples,
    /// total − (receive + queue + preprocess + the four graphs), computed here
    /// from the other fields (a check on `outside`).
    unaccounted: Samples,
}

impl ServerTimings {
    fn rows(&self) -> [(&'static str, &Samples); 10] {
        [
            ("receive (body on the wire, receive_us)", &self.receive),
            ("queue", &self.queue),
            ("preprocess", &self.preprocess),
            ("backbone", &self.backbone),
            ("tactile encoder", &self.tactile),
            ("fusion", &self.fusion),
            ("head", &self.head),
            ("total (receipt to reply)", &self.total),
            ("outside any stage (outside_us)", &self.outside),
            ("total - parts", &self.unaccounted),
        ]
    }
    fn json(&self) -> Value {
        Value::Object(self.rows().iter().map(|(k, s)| (k.replace([' ', '(', ')', '-'], "_"), s.json())).collect())
    }
}

/// Everything measured for one model.
#[derive(Debug, Default)]
struct Results {
    b1: StageSamples,
    b8: StageSamples,
    rpc: Samples,
    rpc_no_spin: Samples,
    /// `outside_us` of the no-spin server's replies.
    no_spin_outside: Samples,
    /// `queue_us` of the no-spin server's replies.
    no_spin_queue: Samples,
    /// Round trips to the server in its own process, and its replies'
    /// `outside_us` and `receive_us`.
    rpc_process: Samples,
    process_outside: Samples,
    process_receive: Samples,
    server: ServerTimings,
    /// Per round: round trip − in-process batch-1 total (same observation, same round).
    paired_overhead: Samples,
    /// rtt − server-reported total: client, codec, HTTP/2, loopback, tonic.
    outside_server: Samples,
    /// rtt − the server's own graph times of that call: the round trip without
    /// its compute (preprocess included), so compute that runs faster or slower
    /// on the server's worker thread than on the bench thread does not count.
    rtt_minus_server_compute: Samples,
    /// In-process batch-1 total − its graph times (preprocess, input binding, un-normalisation).
    b1_non_graph: Samples,
    pool: Samples,
    get_spec: Samples,
    refused: Samples,
    refused_empty: Samples,
    rpc_in_task: Samples,
    get_spec_in_task: Samples,
    rpc_current_thread: Samples,
    get_spec_current_thread: Samples,
    wake_thread: Samples,
    wake_tokio: Samples,
    echo: Samples,
    echo_big_frames: Samples,
    echo_handoff: Samples,
    /// CPU accounting phase: per kind, per call.
    cpu: Vec<CpuRow>,
    /// Means over every Predict of the run, from the server's
    /// `tacsushi_stage_seconds` (µs): (stage, mean).
    split: Vec<(&'static str, f64)>,
}

/// Per-call averages of one kind over the CPU accounting phase.
#[derive(Debug, Clone)]
struct CpuRow {
    kind: Kind,
    calls: usize,
    /// Mean wall time per call (the CPU figures are means too).
    wall_us: f64,
    /// Each call's headline duration.
    samples: Samples,
    /// (thread group, CPU µs per call, voluntary context switches per call).
    groups: Vec<(String, f64, f64)>,
}

/// One model under test: the in-process pipeline, a server, and the same observations.
struct Model {
    name: String,
    iters: usize,
    warmup: usize,
    package: Arc<ModelPackage>,
    pipeline: Pipeline,
    observations: Vec<Observation>,
    /// Same observations with an empty instruction (refused by validation).
    refused: Vec<Observation>,
    payload_bytes: usize,
    server: Option<RunningServer>,
    conn: PolicyConnection,
    /// The same server with `spin` zero, and a connection to it.
    no_spin: Option<RunningServer>,
    no_spin_conn: PolicyConnection,
    /// The shipped server binary in its own process, and a connection to it.
    process: Option<ServerProcess>,
    process_conn: PolicyConnection,
    raw: RawClient,
    pool: Option<WorkerPool>,
    handle: InferenceHandle,
    /// A current-thread runtime and a connection made on it.
    local_rt: tokio::runtime::Runtime,
    local_conn: PolicyConnection,
    /// Ping-pong partner thread: send `()` on `.0`, it answers on `.1`.
    ping: (std::sync::mpsc::Sender<()>, std::sync::mpsc::Receiver<()>),
    /// Raw clients of the echo servers: default frames, 1 MiB frames, hand-off.
    echo: [RawClient; 3],
    count: usize,
    res: Results,
}

fn main() {
    let models = selected_models();
    let threads = env_usize("TACSUSHI_BENCH_THREADS").unwrap_or(1);
    let iters_override = env_usize("TACSUSHI_BENCH_ITERS");
    let json_path = std::env::var_os("TACSUSHI_BENCH_JSON").filter(|p| !p.is_empty());

    if let Ok(v) = std::env::var("TACSUSHI_BENCH_KINDS") {
        let known: Vec<&str> = KINDS.iter().map(|k| k.key()).collect();
        for k in v.split(',').map(str::trim).filter(|k| !k.is_empty()) {
            assert!(known.contains(&k), "TACSUSHI_BENCH_KINDS: unknown kind '{k}'; known: {}", known.join(","));
        }
    }
    // Check every package before the (slower) set-up, so a missing one fails at once.
    for m in &models {
        support::package_dir(m);
    }
    let config = support::runtime_config(threads);
    let runtime = Runtime::init(&config).unwrap_or_else(|e| panic!("{e}"));
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("tokio runtime");

    let mut models: Vec<Model> = models
        .iter()
        .map(|name| {
            let iters = iters_override.unwrap_or(match name.as_str() {
                "tiny" => 300,
                "small" => 60,
                _ => 100,
            });
            setup(name, iters.max(1), &runtime, &config, &rt)
        })
        .collect();

    eprintln!("[bench] warming up ...");
    for m in &mut models {
        for r in 0..m.warmup {
            for k in rotated(r) {
                measure(m, k, &rt, false);
            }
        }
        m.count = 0;
    }

    // Models are interleaved: round r measures model m when its evenly spread
    // share of the rounds says so, so both models see the same machine weather.
    let rounds = models.iter().map(|m| m.iters).max().unwrap_or(0);
    let total: usize = models.iter().map(|m| m.iters).sum();
    eprintln!("[bench] measuring: {} rounds ({} model iterations) ...", rounds, total);
    let started = Instant::now();
    for r in 0..rounds {
        for m in &mut models {
            if ((r + 1) * m.iters) / rounds > (r * m.iters) / rounds {
                for k in rotated(r) {
                    measure(m, k, &rt, true);
                }
                m.count += 1;
            }
        }
    }
    let measure_s = started.elapsed().as_secs_f64();

    // Back to back, after the timed rounds: each kind many times in a row (warm
    // caches, threads often still awake), with CPU accounting.
    eprintln!("[bench] back-to-back and CPU accounting ...");
    for m in &mut models {
        let calls = (m.iters / 2).max(10);
        for kind in CPU_KINDS.into_iter().filter(|k| enabled(*k)) {
            let mut samples = Samples::default();
            let before = thread_stats();
            let t0 = Instant::now();
            for _ in 0..calls {
                samples.push(measure(m, kind, &rt, false));
                m.count += 1;
            }
            let wall_us = t0.elapsed().as_secs_f64() * 1e6 / calls as f64;
            let after = thread_stats();
            let groups = GROUPS
                .iter()
                .map(|g| {
                    let (c0, v0) = before.get(*g).copied().unwrap_or_default();
                    let (c1, v1) = after.get(*g).copied().unwrap_or_default();
                    (g.to_string(), (c1.saturating_sub(c0)) as f64 / 1e3 / calls as f64, v1.saturating_sub(v0) as f64 / calls as f64)
                })
                .collect();
            m.res.cpu.push(CpuRow { kind, calls, wall_us, samples, groups });
        }
    }

    for m in &mut models {
        if let Some(server) = &m.server {
            let text = rt.block_on(support::scrape(server));
            m.res.split = SPLIT_STAGES.iter().map(|&stage| (stage, stage_mean_us(&text, stage))).collect();
        }
    }

    print_report(&models, threads, measure_s);
    if let Some(path) = json_path {
        let doc = report_json(&models, threads, measure_s);
        std::fs::write(&path, serde_json::to_string_pretty(&doc).expect("json"))
            .unwrap_or_else(|e| panic!("cannot write {}: {e}", path.to_string_lossy()));
        eprintln!("[bench] JSON written to {}", path.to_string_lossy());
    }

    // Close the client connections first, so the servers' graceful stop does
    // not wait out its drain deadline on them.
    let servers: Vec<RunningServer> = models.iter_mut().flat_map(|m| [m.server.take(), m.no_spin.take()]).flatten().collect();
    let processes: Vec<ServerProcess> = models.iter_mut().filter_map(|m| m.process.take()).collect();
    for mut m in models {
        if let Some(pool) = m.pool.take() {
            pool.shutdown();
        }
    }
    for server in servers {
        rt.block_on(server.stop()).unwrap_or_else(|e| panic!("server stop: {e}"));
    }
    drop(processes);
}

/// Server stages (`tacsushi_stage_seconds`) that split the time outside the
/// four graphs, in the order of a request.
const SPLIT_STAGES: [&str; 9] = ["receive", "decode", "preprocess", "queue", "batch_other", "reply", "outside", "batch", "total"];

/// Mean of one `tacsushi_stage_seconds` histogram in µs (sum / count).
fn stage_mean_us(text: &str, stage: &str) -> f64 {
    let sum = support::sample(text, &format!("tacsushi_stage_seconds_sum{{stage=\"{stage}\"}}"));
    let count = support::sample(text, &format!("tacsushi_stage_seconds_count{{stage=\"{stage}\"}}"));
    match (sum, count) {
        (Some(s), Some(c)) if c > 0.0 => s / c * 1e6,
        _ => f64::NAN,
    }
}

/// Model names from the arguments after `--` (cargo's own `--bench` is ignored).
fn selected_models() -> Vec<String> {
    let picked: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with("--")).collect();
    if picked.is_empty() { vec!["tiny".into(), "small".into()] } else { picked }
}

fn env_usize(name: &str) -> Option<usize> {
    let v = std::env::var(name).ok().filter(|v| !v.trim().is_empty())?;
    Some(v.trim().parse().unwrap_or_else(|_| panic!("{name}={v:?} is not a non-negative integer")))
}

/// The kinds in round `r`'s order (rotated, so no kind always follows another).
fn rotated(r: usize) -> impl Iterator<Item = Kind> {
    (0..KINDS.len()).map(move |i| KINDS[(i + r) % KINDS.len()]).filter(|k| enabled(*k))
}

/// Diagnostic filter `TACSUSHI_BENCH_KINDS=rpc,getspec,...` (names from [`Kind::key`]):
/// only those kinds run, e.g. to profile one path under `perf` or `strace`.
/// Sections whose inputs did not run print `-`.
fn enabled(kind: Kind) -> bool {
    static FILTER: std::sync::OnceLock<Option<Vec<String>>> = std::sync::OnceLock::new();
    let filter = FILTER.get_or_init(|| {
        std::env::var("TACSUSHI_BENCH_KINDS")
            .ok()
            .filter(|v| !v.trim().is_empty())
            .map(|v| v.split(',').map(|k| k.trim().to_owned()).collect())
    });
    filter.as_ref().is_none_or(|keys| keys.iter().any(|k| k == kind.key()))
}

impl Kind {
    fn key(self) -> &'static str {
        match self {
            Kind::InProc1 => "inproc1",
            Kind::InProc8 => "inproc8",
            Kind::Rpc => "rpc",
            Kind::RpcNoSpin => "rpc-no-spin",
            Kind::RpcProcess => "rpc-process",
            Kind::Pool => "pool",
            Kind::GetSpec => "getspec",
            Kind::Refused => "refused",
            Kind::RefusedEmpty => "refused-empty",
            Kind::RpcInTask => "rpc-task",
            Kind::GetSpecInTask => "getspec-task",
            Kind::RpcCurrentThread => "rpc-local",
            Kind::GetSpecCurrentThread => "getspec-local",
            Kind::WakeThread => "wake-thread",
            Kind::WakeTokio => "wake-tokio",
            Kind::Echo => "echo",
            Kind::EchoBigFrames => "echo-big-frames",
            Kind::EchoHandoff => "echo-handoff",
        }
    }
}

fn setup(name: &str, iters: usize, runtime: &Runtime, config: &tacsushi_model::RuntimeConfig, rt: &tokio::runtime::Runtime) -> Model {
    eprintln!("[bench] setting up '{name}' ...");
    let package = support::package(name);
    let spec: ModelSpec = tacsushi_server::spec::model_spec(&package, &runtime.device().to_string());
    let window = package.tactile().window();
    let generator = PayloadGenerator::new(spec.clone(), 7);
    let observations: Vec<Observation> = (0..DISTINCT as u64).map(|s| generator.observation(100 + s, window)).collect();
    let refused = observations.iter().map(|o| Observation { instruction: String::new(), ..o.clone() }).collect();
    let o = &observations[0];
    let payload_bytes =
        o.images.iter().map(|i| i.data.len()).sum::<usize>() + 4 * (o.tactile.len() + o.joint_positions.len()) + o.instruction.len();

    let mut pipeline = Pipeline::load(package.clone(), runtime).unwrap_or_else(|e| panic!("{e}"));
    pipeline.warm_up(&[1, BATCH]).unwrap_or_else(|e| panic!("{e}"));
    let pool = WorkerPool::start(package.clone(), runtime, WORKERS).unwrap_or_else(|e| panic!("{e}"));
    let handle = pool.handle();

    // Same as `support::serve_and_connect`, with the bench's runtime configuration.
    // Metrics on a free port: the split of `outside_us` is read from them at the end.
    let options = ServerOptions {
        metrics_listen: Some(std::net::SocketAddr::from(([127, 0, 0, 1], 0))),
        ..ServerOptions::new(support::package_dir(name), config.clone(), WORKERS)
    };
    let (server, conn) = rt.block_on(async {
        let server = support::start_server(options).await;
        support::wait_serving(&server).await;
        let conn =
            PolicyConnection::connect(&support::url(&server), ConnectOptions::default()).await.unwrap_or_else(|e| panic!("connect: {e}"));
        let served = conn.spec().await.unwrap_or_else(|e| panic!("GetSpec: {e}"));
        assert_eq!(served.model_hash, package.hash(), "the server runs another package than the bench loaded");
        (server, conn)
    });
    let (no_spin, no_spin_conn) = rt.block_on(async {
        let workers = WorkerConfig { spin: Duration::ZERO, ..WORKERS };
        let server = support::start_server(ServerOptions::new(support::package_dir(name), config.clone(), workers)).await;
        support::wait_serving(&server).await;
        let conn =
            PolicyConnection::connect(&support::url(&server), ConnectOptions::default()).await.unwrap_or_else(|e| panic!("connect: {e}"));
        conn.spec().await.unwrap_or_else(|e| panic!("GetSpec: {e}"));
        (server, conn)
    });
    let (process, process_conn) = rt.block_on(ServerProcess::start(&support::package_dir(name), config));
    let raw = conn.raw();
    let local_rt = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("tokio runtime");
    let local_conn = local_rt.block_on(async {
        let url = format!("http://{}", server.addr);
        let conn = PolicyConnection::connect(&url, ConnectOptions::default()).await.unwrap_or_else(|e| panic!("connect: {e}"));
        conn.spec().await.unwrap_or_else(|e| panic!("GetSpec: {e}"));
        conn
    });
    let ping = {
        let (to_tx, to_rx) = std::sync::mpsc::channel::<()>();
        let (back_tx, back_rx) = std::sync::mpsc::channel::<()>();
        std::thread::Builder::new()
            .name("bench-ping".into())
            .spawn(move || {
                while to_rx.recv().is_ok() {
                    if back_tx.send(()).is_err() {
                        break;
                    }
                }
            })
            .expect("spawn");
        (to_tx, back_rx)
    };
    let echo = rt.block_on(async {
        let horizon = spec.horizon;
        let action_dim = spec.action_dim;
        let mut clients = Vec::new();
        for (frame, handoff) in [(None, false), (Some(1 << 20), false), (None, true)] {
            let url = echo::start(horizon, action_dim, frame, handoff).await;
            let conn = PolicyConnection::connect(&url, ConnectOptions::default()).await.unwrap_or_else(|e| panic!("connect: {e}"));
            clients.push(conn.raw());
        }
        <[RawClient; 3]>::try_from(clients).unwrap_or_else(|_| unreachable!())
    });
    Model {
        name: name.to_owned(),
        iters,
        warmup: (iters / 10).max(10),
        package,
        pipeline,
        observations,
        refused,
        payload_bytes,
        server: Some(server),
        conn,
        no_spin: Some(no_spin),
        no_spin_conn,
        process: Some(process),
        process_conn,
        raw,
        pool: Some(pool),
        handle,
        local_rt,
        local_conn,
        ping,
        echo,
        count: 0,
        res: Results::default(),
    }
}

/// Checks and preprocesses a wire observation exactly as Predict does.
fn prepare(package: &ModelPackage, obs: &Observation) -> Prepared {
    tacsushi_server::prepare::observation(package, "observation", obs).unwrap_or_else(|e| panic!("prepare: {e}"))
}

/// Takes one measurement of `kind` on `m`, records it when `record`, and
/// returns its headline duration (the one in the kind's main series).
fn measure(m: &mut Model, kind: Kind, rt: &tokio::runtime::Runtime, record: bool) -> Duration {
    let i = m.count % DISTINCT;
    match kind {
        Kind::InProc1 => {
            let obs = &m.observations[i];
            let t0 = Instant::now();
            let prepared = prepare(&m.package, obs);
            let t1 = Instant::now();
            let out = m.pipeline.run(&[&prepared]).unwrap_or_else(|e| panic!("run: {e}"));
            let t2 = Instant::now();
            black_box(&out.actions);
            if record {
                let s = &mut m.res.b1;
                s.preprocess.push(t1 - t0);
                s.backbone.push(out.times.backbone);
                s.tactile.push(out.times.tactile);
                s.fusion.push(out.times.fusion);
                s.head.push(out.times.head);
                s.pipeline.push(t2 - t1);
                s.total.push(t2 - t0);
                let graphs = out.times.graphs();
                m.res.b1_non_graph.push((t2 - t0).saturating_sub(graphs));
            }
            t2 - t0
        }
        Kind::InProc8 => {
            let t0 = Instant::now();
            let prepared: Vec<Prepared> = (0..BATCH).map(|j| prepare(&m.package, &m.observations[(i + j) % DISTINCT])).collect();
            let t1 = Instant::now();
            let batch: Vec<&Prepared> = prepared.iter().collect();
            let out = m.pipeline.run(&batch).unwrap_or_else(|e| panic!("run: {e}"));
            let t2 = Instant::now();
            black_box(&out.actions);
            if record {
                let s = &mut m.res.b8;
                s.preprocess.push(t1 - t0);
                s.backbone.push(out.times.backbone);
                s.tactile.push(out.times.tactile);
                s.fusion.push(out.times.fusion);
                s.head.push(out.times.head);
                s.pipeline.push(t2 - t1);
                s.total.push(t2 - t0);
            }
            t2 - t0
        }
        Kind::Rpc => {
            let (chunk, rtt) = timed_predict(&m.conn, &m.observations[i], rt);
            black_box(&chunk.targets);
            if record {
                let t = chunk.timings.expect("Chunk.timings");
                assert_eq!(t.batch_size, 1);
                let r = &mut m.res;
                r.rpc.push(rtt);
                let s = &mut r.server;
                s.queue.push_us(t.queue_us as f64);
                s.preprocess.push_us(t.preprocess_us as f64);
                s.backbone.push_us(t.backbone_us as f64);
                s.tactile.push_us(t.tactile_encoder_us as f64);
                s.fusion.push_us(t.fusion_us as f64);
                s.head.push_us(t.head_us as f64);
                s.total.push_us(t.total_us as f64);
                s.receive.push_us(t.receive_us as f64);
                s.outside.push_us(t.outside_us as f64);
                let parts = t.receive_us + t.queue_us + t.preprocess_us + t.backbone_us + t.tactile_encoder_us + t.fusion_us + t.head_us;
                s.unaccounted.push_us(t.total_us as f64 - parts as f64);
                r.outside_server.push_us(rtt.as_secs_f64() * 1e6 - t.total_us as f64);
                let graphs = t.backbone_us + t.tactile_encoder_us + t.fusion_us + t.head_us;
                r.rtt_minus_server_compute.push_us(rtt.as_secs_f64() * 1e6 - graphs as f64);
                // Paired with this round's batch-1 in-process run of the same observation,
                // when it was taken earlier in the round.
                if r.b1.total.0.len() == r.rpc.0.len() {
                    let inproc = *r.b1.total.0.last().expect("b1");
                    r.paired_overhead.push_us(rtt.as_secs_f64() * 1e6 - inproc);
                }
            }
            rtt
        }
        Kind::RpcNoSpin => {
            let (chunk, rtt) = timed_predict(&m.no_spin_conn, &m.observations[i], rt);
            if record {
                let t = chunk.timings.expect("Chunk.timings");
                m.res.rpc_no_spin.push(rtt);
                m.res.no_spin_outside.push_us(t.outside_us as f64);
                m.res.no_spin_queue.push_us(t.queue_us as f64);
            }
            rtt
        }
        Kind::RpcProcess => {
            let (chunk, rtt) = timed_predict(&m.process_conn, &m.observations[i], rt);
            if record {
                let t = chunk.timings.expect("Chunk.timings");
                assert_eq!(t.batch_size, 1);
                m.res.rpc_process.push(rtt);
                m.res.process_outside.push_us(t.outside_us as f64);
                m.res.process_receive.push_us(t.receive_us as f64);
            }
            rtt
        }
        Kind::Pool => {
            let obs = &m.observations[i];
            let handle = &m.handle;
            let t0 = Instant::now();
            let prepared = prepare(&m.package, obs);
            let out = rt.block_on(handle.infer(prepared, None)).unwrap_or_else(|e| panic!("infer: {e}"));
            let d = t0.elapsed();
            black_box(&out.actions);
            if record {
                m.res.pool.push(d);
            }
            d
        }
        Kind::GetSpec => {
            let mut raw = m.raw.clone();
            let t0 = Instant::now();
            let spec = rt.block_on(raw.get_spec(GetSpecRequest {})).unwrap_or_else(|e| panic!("GetSpec: {e}"));
            let d = t0.elapsed();
            black_box(&spec);
            if record {
                m.res.get_spec.push(d);
            }
            d
        }
        Kind::Refused => {
            let obs = m.refused[i].clone();
            let mut raw = m.raw.clone();
            let t0 = Instant::now();
            let err =
                rt.block_on(raw.predict(PredictRequest { observation: Some(obs) })).expect_err("an empty instruction must be refused");
            let d = t0.elapsed();
            assert_eq!(err.code(), tonic::Code::InvalidArgument, "{err}");
            if record {
                m.res.refused.push(d);
            }
            d
        }
        Kind::RefusedEmpty => {
            let mut raw = m.raw.clone();
            let t0 = Instant::now();
            let err = rt.block_on(raw.predict(PredictRequest { observation: None })).expect_err("a missing observation must be refused");
            let d = t0.elapsed();
            assert_eq!(err.code(), tonic::Code::InvalidArgument, "{err}");
            if record {
                m.res.refused_empty.push(d);
            }
            d
        }
        Kind::RpcInTask => {
            let obs = m.observations[i].clone();
            let conn = m.conn.clone();
            let d = rt
                .block_on(rt.spawn(async move {
                    let t0 = Instant::now();
                    let chunk = conn.predict(obs, None).await.unwrap_or_else(|e| panic!("Predict: {e}"));
                    let d = t0.elapsed();
                    black_box(&chunk.targets);
                    d
                }))
                .expect("task");
            if record {
                m.res.rpc_in_task.push(d);
            }
            d
        }
        Kind::GetSpecInTask => {
            let mut raw = m.raw.clone();
            let d = rt
                .block_on(rt.spawn(async move {
                    let t0 = Instant::now();
                    let spec = raw.get_spec(GetSpecRequest {}).await.unwrap_or_else(|e| panic!("GetSpec: {e}"));
                    let d = t0.elapsed();
                    black_box(&spec);
                    d
                }))
                .expect("task");
            if record {
                m.res.get_spec_in_task.push(d);
            }
            d
        }
        Kind::RpcCurrentThread => {
            let obs = m.observations[i].clone();
            let conn = &m.local_conn;
            let t0 = Instant::now();
            let chunk = m.local_rt.block_on(conn.predict(obs, None)).unwrap_or_else(|e| panic!("Predict: {e}"));
            let d = t0.elapsed();
            black_box(&chunk.targets);
            if record {
                m.res.rpc_current_thread.push(d);
            }
            d
        }
        Kind::GetSpecCurrentThread => {
            let mut raw = m.local_conn.raw();
            let t0 = Instant::now();
            let spec = m.local_rt.block_on(raw.get_spec(GetSpecRequest {})).unwrap_or_else(|e| panic!("GetSpec: {e}"));
            let d = t0.elapsed();
            black_box(&spec);
            if record {
                m.res.get_spec_current_thread.push(d);
            }
            d
        }
        Kind::WakeThread => {
            let t0 = Instant::now();
            m.ping.0.send(()).expect("ping");
            m.ping.1.recv().expect("pong");
            let d = t0.elapsed();
            if record {
                m.res.wake_thread.push(d);
            }
            d
        }
        Kind::WakeTokio => {
            let t0 = Instant::now();
            rt.block_on(rt.spawn(async {})).expect("task");
            let d = t0.elapsed();
            if record {
                m.res.wake_tokio.push(d);
            }
            d
        }
        Kind::Echo | Kind::EchoBigFrames | Kind::EchoHandoff => {
            let which = match kind {
                Kind::Echo => 0,
                Kind::EchoBigFrames => 1,
                _ => 2,
            };
            let obs = m.observations[i].clone();
            let mut raw = m.echo[which].clone();
            let t0 = Instant::now();
            let chunk = rt.block_on(raw.predict(PredictRequest { observation: Some(obs) })).unwrap_or_else(|e| panic!("echo Predict: {e}"));
            let d = t0.elapsed();
            black_box(&chunk);
            if record {
                [&mut m.res.echo, &mut m.res.echo_big_frames, &mut m.res.echo_handoff][which].push(d);
            }
            d
        }
    }
}

/// One `PolicyConnection::predict` from the bench thread: the chunk and its round trip.
fn timed_predict(conn: &PolicyConnection, obs: &Observation, rt: &tokio::runtime::Runtime) -> (Chunk, Duration) {
    let obs = obs.clone();
    let t0 = Instant::now();
    let chunk = rt.block_on(conn.predict(obs, None)).unwrap_or_else(|e| panic!("Predict to {}: {e}", conn.url()));
    (chunk, t0.elapsed())
}

/// Kinds run in the CPU accounting phase.
const CPU_KINDS: [Kind; 12] = [
    Kind::InProc1,
    Kind::Pool,
    Kind::GetSpec,
    Kind::RefusedEmpty,
    Kind::Refused,
    Kind::Echo,
    Kind::EchoBigFrames,
    Kind::EchoHandoff,
    Kind::Rpc,
    Kind::RpcNoSpin,
    Kind::RpcCurrentThread,
    Kind::WakeThread,
];

/// Thread groups of the CPU accounting, by thread name.
const GROUPS: [&str; 5] = ["bench thread", "tokio workers", "infer threads", "other", "all"];

fn group_of(tid: &str, comm: &str) -> &'static str {
    let pid = std::process::id().to_string();
    if tid == pid {
        "bench thread"
    } else if comm.starts_with("tokio-r") {
        "tokio workers"
    } else if comm.starts_with("tacsushi-infer") {
        "infer threads"
    } else {
        "other"
    }
}

/// CPU nanoseconds and voluntary context switches of this process's threads,
/// by group (`/proc/self/task/*/schedstat` and `status`; empty off Linux).
fn thread_stats() -> std::collections::HashMap<&'static str, (u64, u64)> {
    let mut out = std::collections::HashMap::new();
    let Ok(dir) = std::fs::read_dir("/proc/self/task") else { return out };
    for entry in dir.flatten() {
        let path = entry.path();
        let tid = entry.file_name().to_string_lossy().into_owned();
        let comm = std::fs::read_to_string(path.join("comm")).unwrap_or_default();
        let cpu: u64 = std::fs::read_to_string(path.join("schedstat"))
            .ok()
            .and_then(|s| s.split_whitespace().next().and_then(|v| v.parse().ok()))
            .unwrap_or(0);
        let vol: u64 = std::fs::read_to_string(path.join("status"))
            .ok()
            .and_then(|s| s.lines().find_map(|l| l.strip_prefix("voluntary_ctxt_switches:")).and_then(|v| v.trim().parse().ok()))
            .unwrap_or(0);
        for g in [group_of(&tid, comm.trim()), "all"] {
            let e = out.entry(g).or_insert((0, 0));
            e.0 += cpu;
            e.1 += vol;
        }
    }
    out
}

/// The shipped `tacsushi-server` (release) in its own process on 127.0.0.1:0,
/// with [`WORKERS`]' settings and the bench's intra-op threads; everything
/// else (runtime threads, spin, frames) as it ships. Killed on drop.
struct ServerProcess {
    child: std::process::Child,
    /// Its log, kept until the process has ended.
    _log: tempfile::NamedTempFile,
}

impl ServerProcess {
    async fn start(model_dir: &std::path::Path, config: &tacsushi_model::RuntimeConfig) -> (ServerProcess, PolicyConnection) {
        let log = tempfile::NamedTempFile::new().expect("server log file");
        let library = config.library.clone().unwrap_or_else(support::ort_library);
        let child = std::process::Command::new(support::server_release_bin())
            .arg("--model-dir")
            .arg(model_dir)
            .arg("--ort-lib")
            .arg(&library)
            .args(["--listen", "127.0.0.1:0", "--metrics-listen", "off", "--unready-delay", "0s", "--drain", "1s"])
            .args(["--workers", &WORKERS.workers.to_string(), "--max-batch", &WORKERS.max_batch.to_string()])
            .args(["--intra-threads", &config.intra_threads.to_string()])
            .env("TACSUSHI_LOG", "info,ort=warn")
            .stdout(std::process::Stdio::null())
            .stderr(log.reopen().expect("server log file"))
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", support::server_release_bin().display()));
        let mut process = ServerProcess { child, _log: log };
        // Port 0: the address comes from the start-up log's `listening addr=`.
        let addr = support::wait_for_log_values(process._log.path(), &["addr="], &mut process.child, Duration::from_secs(60)).remove(0);
        let url = format!("http://{addr}");
        support::wait_serving_at(&url).await;
        let conn = PolicyConnection::connect(&url, ConnectOptions::default()).await.unwrap_or_else(|e| panic!("connect {url}: {e}"));
        conn.spec().await.unwrap_or_else(|e| panic!("GetSpec {url}: {e}"));
        (process, conn)
    }
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A minimal server of the same contract whose `Predict` does no work: it
/// answers a zero chunk of the right shape (after an optional hand-off to a
/// std thread and a tokio oneshot back, the shape of the worker pool's).
mod echo {
    use std::pin::Pin;

    use tacsushi_client::proto::policy_server::{Policy, PolicyServer};
    use tacsushi_client::proto::{Chunk, GetSpecRequest, ModelSpec, PredictRequest, SessionRequest, SessionResponse};
    use tokio::sync::oneshot;
    use tonic::transport::server::TcpIncoming;
    use tonic::{Request, Response, Status, Streaming};

    type Reply = oneshot::Sender<()>;

    struct Echo {
        horizon: u32,
        action_dim: u32,
        handoff: Option<std::sync::Mutex<std::sync::mpsc::Sender<Reply>>>,
    }

    #[tonic::async_trait]
    impl Policy for Echo {
        async fn get_spec(&self, _: Request<GetSpecRequest>) -> Result<Response<ModelSpec>, Status> {
            Err(Status::unimplemented("echo"))
        }

        async fn predict(&self, request: Request<PredictRequest>) -> Result<Response<Chunk>, Status> {
            let obs = request.into_inner().observation.ok_or_else(|| Status::invalid_argument("observation"))?;
            if let Some(tx) = &self.handoff {
                let (reply, done) = oneshot::channel();
                tx.lock().expect("lock").send(reply).map_err(|_| Status::internal("hand-off thread gone"))?;
                done.await.map_err(|_| Status::internal("hand-off thread gone"))?;
            }
            Ok(Response::new(Chunk {
                step_index: obs.step_index,
                horizon: self.horizon,
                action_dim: self.action_dim,
                targets: vec![0.0; (self.horizon * self.action_dim) as usize],
                model_hash: String::new(),
                timings: Some(Default::default()),
            }))
        }

        type SessionStream = Pin<Box<dyn tokio_stream::Stream<Item = Result<SessionResponse, Status>> + Send + 'static>>;

        async fn session(&self, _: Request<Streaming<SessionRequest>>) -> Result<Response<Self::SessionStream>, Status> {
            Err(Status::unimplemented("echo"))
        }
    }

    /// Starts an echo server on 127.0.0.1:0 on the current runtime; returns its URL.
    pub async fn start(horizon: u32, action_dim: u32, max_frame: Option<u32>, handoff: bool) -> String {
        let handoff = handoff.then(|| {
            let (tx, rx) = std::sync::mpsc::channel::<Reply>();
            std::thread::Builder::new()
                .name("bench-handoff".into())
                .spawn(move || {
                    while let Ok(reply) = rx.recv() {
                        let _ = reply.send(());
                    }
                })
                .expect("spawn");
            std::sync::Mutex::new(tx)
        });
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.expect("bind");
        let url = format!("http://{}", listener.local_addr().expect("addr"));
        let service = PolicyServer::new(Echo { horizon, action_dim, handoff }).max_decoding_message_size(64 << 20);
        let server = tonic::transport::Server::builder()
            .max_frame_size(max_frame)
            .add_service(service)
            .serve_with_incoming(TcpIncoming::from(listener).with_nodelay(Some(true)));
        tokio::spawn(async move {
            if let Err(e) = server.await {
                eprintln!("[bench] echo server: {e}");
            }
        });
        url
    }
}

// ---------------------------------------------------------------------------
// Report.

const LABEL_W: usize = 42;
const COL_W: usize = 11;

fn header(models: &[Model], sub: [&str; 2]) {
    print!("{:LABEL_W$}", "");
    for m in models {
        print!("{:>w$}", m.name, w = 2 * COL_W);
    }
    println!();
    if sub.iter().all(|s| s.is_empty()) {
        return;
    }
    print!("{:LABEL_W$}", "");
    for _ in models {
        print!("{:>COL_W$}{:>COL_W$}", sub[0], sub[1]);
    }
    println!();
}

fn row2(label: &str, models: &[Model], f: impl Fn(&Model) -> (String, String)) {
    print!("{label:LABEL_W$}");
    for m in models {
        let (a, b) = f(m);
        print!("{a:>COL_W$}{b:>COL_W$}");
    }
    println!();
}

fn row1(label: &str, models: &[Model], f: impl Fn(&Model) -> String) {
    print!("{label:LABEL_W$}");
    for m in models {
        print!("{:>w$}", f(m), w = 2 * COL_W);
    }
    println!();
}

fn us(v: f64) -> String {
    if v.is_finite() { format!("{v:.1}") } else { "-".into() }
}

fn ratio(a: f64, b: f64) -> String {
    let r = a / b;
    if r.is_finite() { format!("{r:.2}x") } else { "-".into() }
}

fn ms(v_us: f64) -> String {
    if v_us.is_finite() { format!("{:.3}", v_us / 1e3) } else { "-".into() }
}

/// Overhead with the graphs' compute taken from the same call: median(rtt −
/// that call's server graph times) − median(in-process total − its graph times).
fn compute_matched_us(m: &Model) -> f64 {
    m.res.rtt_minus_server_compute.median() - m.res.b1_non_graph.median()
}

/// Median serving overhead in µs: median round trip − median in-process batch-1 total.
fn overhead_us(m: &Model) -> f64 {
    m.res.rpc.median() - m.res.b1.total.median()
}

/// Overhead of the server as it ships (`--spin 0s`), the 2b comparison server.
fn overhead_no_spin_us(m: &Model) -> f64 {
    m.res.rpc_no_spin.median() - m.res.b1.total.median()
}

/// Overhead of the server as deployed: the shipped binary in its own process.
fn overhead_process_us(m: &Model) -> f64 {
    m.res.rpc_process.median() - m.res.b1.total.median()
}

/// Overhead seen by a client configured like the executor's link.
fn overhead_executor_us(m: &Model) -> f64 {
    m.res.rpc_current_thread.median() - m.res.b1.total.median()
}

fn print_report(models: &[Model], threads: usize, measure_s: f64) {
    let cpus = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0);
    println!();
    println!("TacSushi serving benchmark");
    println!("  ONNX Runtime intra threads {threads} (TACSUSHI_BENCH_THREADS), tokio multi-thread runtime 2 workers, {cpus} CPUs seen");
    println!(
        "  server on 127.0.0.1:0, workers={} max_batch={} queue={}; {} distinct observations cycled, full tactile window, raw RGB8 images",
        WORKERS.workers, WORKERS.max_batch, WORKERS.queue_capacity, DISTINCT
    );
    let iters: Vec<String> = models.iter().map(|m| format!("{} {} (+{} warm-up)", m.name, m.iters, m.warmup)).collect();
    println!("  iterations: {} (TACSUSHI_BENCH_ITERS); measuring took {measure_s:.1} s", iters.join(", "));
    println!("  kinds of measurement and models interleaved round by round; medians and p90 (nearest rank)");
    let payload: Vec<String> = models.iter().map(|m| format!("{} {:.1} KiB", m.name, m.payload_bytes as f64 / 1024.0)).collect();
    println!("  request payload (images + tactile + joints + text): {}", payload.join(", "));

    for (title, pick) in [("1a. In-process pipeline, batch 1 (µs)", 1usize), ("1b. In-process pipeline, batch 8 (µs, whole batch)", BATCH)]
    {
        println!();
        println!("{title}");
        header(models, ["median", "p90"]);
        let n_rows = models[0].res.b1.rows().len();
        for row in 0..n_rows {
            let label = models[0].res.b1.rows()[row].0;
            row2(&format!("  {label}"), models, |m| {
                let s = if pick == 1 { m.res.b1.rows()[row].1 } else { m.res.b8.rows()[row].1 };
                (us(s.median()), us(s.p90()))
            });
        }
        if pick == BATCH {
            row2("  total per item", models, |m| {
                let s = &m.res.b8.total;
                (us(s.median() / BATCH as f64), us(s.p90() / BATCH as f64))
            });
            row2("  pipeline per item", models, |m| {
                let s = &m.res.b8.pipeline;
                (us(s.median() / BATCH as f64), us(s.p90() / BATCH as f64))
            });
            row1("  batching gain (b1 total / item)", models, |m| ratio(m.res.b1.total.median(), m.res.b8.total.median() / BATCH as f64));
            row1("  batching gain, pipeline only", models, |m| {
                ratio(m.res.b1.pipeline.median(), m.res.b8.pipeline.median() / BATCH as f64)
            });
        }
    }

    println!();
    println!("2. Predict round trip on loopback (PolicyConnection::predict)");
    header(models, ["median", "p90"]);
    row2("  round trip (ms)", models, |m| (ms(m.res.rpc.median()), ms(m.res.rpc.p90())));
    println!("  server-reported Chunk.timings (µs):");
    let n_rows = models[0].res.server.rows().len();
    for row in 0..n_rows {
        let label = models[0].res.server.rows()[row].0;
        row2(&format!("    {label}"), models, |m| {
            let s = m.res.server.rows()[row].1;
            (us(s.median()), us(s.p90()))
        });
    }
    row2("  round trip - server total (µs)", models, |m| (us(m.res.outside_server.median()), us(m.res.outside_server.p90())));
    println!("  where the server's time goes, means over every Predict of the run (tacsushi_stage_seconds, µs):");
    for (i, stage) in SPLIT_STAGES.iter().enumerate() {
        let label = match *stage {
            "receive" => "receive (headers to the body's last frame: the wire)",
            "decode" => "decode (body's last frame to decoded request)",
            "preprocess" => "preprocess (checks included)",
            "queue" => "queue (submit to batch start: worker wake-up)",
            "batch_other" => "batch beyond its graphs (gather, un-normalise)",
            "reply" => "reply (batch end to reply built: task wake-up)",
            "outside" => "outside any stage (outside_us)",
            "batch" => "batch wall",
            _ => "total",
        };
        row1(&format!("    {label}"), models, |m| us(m.res.split.get(i).map_or(f64::NAN, |s| s.1)));
    }

    println!();
    println!("2b. The worker's spin for an announced request (WorkerConfig::spin), same rounds, side by side");
    header(models, ["median", "p90"]);
    row2("  round trip, spin 200 us (ms)", models, |m| (ms(m.res.rpc.median()), ms(m.res.rpc.p90())));
    row2("  round trip, no spin (ms)", models, |m| (ms(m.res.rpc_no_spin.median()), ms(m.res.rpc_no_spin.p90())));
    row2("  queue_us, spin", models, |m| (us(m.res.server.queue.median()), us(m.res.server.queue.p90())));
    row2("  queue_us, no spin", models, |m| (us(m.res.no_spin_queue.median()), us(m.res.no_spin_queue.p90())));
    row2("  outside_us, spin", models, |m| (us(m.res.server.outside.median()), us(m.res.server.outside.p90())));
    row2("  outside_us, no spin", models, |m| (us(m.res.no_spin_outside.median()), us(m.res.no_spin_outside.p90())));
    row1("  saved by spinning, median round trip (µs)", models, |m| us(m.res.rpc_no_spin.median() - m.res.rpc.median()));

    println!();
    println!("3. Serving overhead (round trip vs in-process preprocess + pipeline at batch 1)");
    header(models, ["", ""]);
    row1("  in-process b1 total, median (ms)", models, |m| ms(m.res.b1.total.median()));
    row1("  round trip, median (ms)", models, |m| ms(m.res.rpc.median()));
    row1("  overhead = difference (ms)", models, |m| ms(overhead_us(m)));
    row1("  ratio round trip / in-process", models, |m| ratio(m.res.rpc.median(), m.res.b1.total.median()));
    row1("  paired per-round overhead, median (ms)", models, |m| ms(m.res.paired_overhead.median()));
    row1("  paired per-round overhead, p90 (ms)", models, |m| ms(m.res.paired_overhead.p90()));
    row1("  compute-matched overhead (ms) [1]", models, |m| ms(compute_matched_us(m)));
    row1("  round trip, executor-style client (ms) [2]", models, |m| ms(m.res.rpc_current_thread.median()));
    row1("  overhead, executor-style client (ms) [2]", models, |m| ms(overhead_executor_us(m)));
    row1("  round trip, no spin: the server's default (ms)", models, |m| ms(m.res.rpc_no_spin.median()));
    row1("  overhead, no spin: the server's default (ms)", models, |m| ms(overhead_no_spin_us(m)));
    row1("  round trip, server in its own process (ms) [3]", models, |m| ms(m.res.rpc_process.median()));
    row1("  overhead, server in its own process (ms) [3]", models, |m| ms(overhead_process_us(m)));
    row2("  its outside_us, receive_us (median µs)", models, |m| (us(m.res.process_outside.median()), us(m.res.process_receive.median())));
    for m in models.iter().filter(|m| m.name == "tiny") {
        let verdict = |o: f64| if o < TARGET_MS { "MET" } else { "NOT MET" };
        let o = overhead_us(m) / 1e3;
        println!("  TARGET tiny: median loopback overhead < {TARGET_MS} ms, multi-thread client -> {} ({o:.3} ms)", verdict(o));
        let o = overhead_no_spin_us(m) / 1e3;
        println!("  TARGET tiny: median loopback overhead < {TARGET_MS} ms, server default (no spin) -> {} ({o:.3} ms)", verdict(o));
        let o = overhead_executor_us(m) / 1e3;
        println!("  TARGET tiny: median loopback overhead < {TARGET_MS} ms, executor-style client -> {} ({o:.3} ms)", verdict(o));
        let o = overhead_process_us(m) / 1e3;
        println!("  TARGET tiny: median loopback overhead < {TARGET_MS} ms, server in its own process -> {} ({o:.3} ms)", verdict(o));
        for (label, outside) in
            [("in-process server, no spin", &m.res.no_spin_outside), ("server in its own process", &m.res.process_outside)]
        {
            let o = outside.median();
            let met = if o < OUTSIDE_TARGET_US { "MET" } else { "NOT MET" };
            println!("  TARGET tiny: median outside_us < {OUTSIDE_TARGET_US} µs, {label} -> {met} ({o:.1} µs)");
        }
    }
    println!("  [1] median(round trip - that call's server graph times) - median(in-process total - its graph times):");
    println!("      the four graphs' variance between runs and threads cancels (it dominates the difference for small).");
    println!("  [2] PolicyConnection::predict on its own connection from a current-thread runtime on the calling");
    println!("      thread, which is how the executor's link talks to the server (executor/src/control/servo.rs).");
    println!("  [3] the release tacsushi-server binary as it ships, in its own process (its own runtime threads,");
    println!("      no bench threads beside them), --workers/--max-batch/--intra-threads as above; the other servers");
    println!("      here share the bench's 2-worker runtime with the clients.");

    println!();
    println!("4. Where the overhead goes: reference points measured in the same rounds (µs)");
    header(models, ["median", "p90"]);
    type Pick = fn(&Results) -> &Samples;
    let rows: [(&str, Pick); 16] = [
        ("  A in-process b1 (prepare + run)", |r| &r.b1.total),
        ("  B prepare + worker pool infer", |r| &r.pool),
        ("  C GetSpec round trip", |r| &r.get_spec),
        ("  D0 Predict refused, no observation", |r| &r.refused_empty),
        ("  D Predict refused, full payload", |r| &r.refused),
        ("  X echo server Predict (no work)", |r| &r.echo),
        ("  X1M echo, 1 MiB HTTP/2 frames", |r| &r.echo_big_frames),
        ("  XH echo + hand-off to a thread", |r| &r.echo_handoff),
        ("  E Predict round trip", |r| &r.rpc),
        ("  C' GetSpec timed in a tokio task", |r| &r.get_spec_in_task),
        ("  E' Predict timed in a tokio task", |r| &r.rpc_in_task),
        ("  C\" GetSpec, current-thread client", |r| &r.get_spec_current_thread),
        ("  E\" Predict, current-thread client", |r| &r.rpc_current_thread),
        ("  W1 std thread ping-pong", |r| &r.wake_thread),
        ("  W2 block_on(spawn(noop))", |r| &r.wake_tokio),
        ("  E-S round trip - server total", |r| &r.outside_server),
    ];
    for (label, pick) in rows {
        row2(label, models, |m| (us(pick(&m.res).median()), us(pick(&m.res).p90())));
    }
    println!("  derived (differences of medians, µs):");
    let med = |s: &Samples| s.median();
    row1("    B-A queue hand-off + wake-ups", models, |m| us(med(&m.res.pool) - med(&m.res.b1.total)));
    row1("    D0  gRPC floor, trailers-only reply", models, |m| us(med(&m.res.refused_empty)));
    row1("    C-D0 reply with a body (vs trailers-only)", models, |m| us(med(&m.res.get_spec) - med(&m.res.refused_empty)));
    row1("    D-D0 request payload (send + decode)", models, |m| us(med(&m.res.refused) - med(&m.res.refused_empty)));
    row1("    X   gRPC floor for these messages", models, |m| us(med(&m.res.echo)));
    row1("    X-X1M saved by 1 MiB frames", models, |m| us(med(&m.res.echo) - med(&m.res.echo_big_frames)));
    row1("    XH-X thread hand-off + oneshot back", models, |m| us(med(&m.res.echo_handoff) - med(&m.res.echo)));
    row1("    E-X-A tacsushi handler beyond compute", models, |m| us(med(&m.res.rpc) - med(&m.res.echo) - med(&m.res.b1.total)));
    row1("    E-B gRPC on top of the pool", models, |m| us(med(&m.res.rpc) - med(&m.res.pool)));
    row1("    E-E' client thread <-> runtime hops", models, |m| us(med(&m.res.rpc) - med(&m.res.rpc_in_task)));
    row1("    E'' - A overhead, current-thread client", models, |m| us(med(&m.res.rpc_current_thread) - med(&m.res.b1.total)));

    println!();
    println!("5. Back to back: each kind N times in a row after the rounds (warm caches, threads often still spinning)");
    println!(
        "   wall median / p90 / mean (µs); CPU µs per call by thread group (/proc/self/task/*/schedstat); voluntary switches per call"
    );
    for m in models {
        let calls = m.res.cpu.first().map(|r| r.calls).unwrap_or(0);
        println!("  {} (N = {calls})", m.name);
        print!("    {:28}{:>9}{:>9}{:>9}", "", "median", "p90", "mean");
        for g in &GROUPS {
            print!("{:>9}", g.split(' ').next().unwrap_or(g));
        }
        println!("{:>10}", "switches");
        for r in &m.res.cpu {
            print!("    {:28}{:>9}{:>9}{:>9}", kind_label(r.kind), us(r.samples.median()), us(r.samples.p90()), us(r.wall_us));
            for (_, cpu, _) in &r.groups {
                print!("{:>9.1}", cpu);
            }
            let all = r.groups.iter().find(|g| g.0 == "all").map(|g| g.2).unwrap_or(0.0);
            println!("{:>10.1}", all);
        }
        let b2b = |k: Kind| m.res.cpu.iter().find(|r| r.kind == k).map(|r| r.samples.median()).unwrap_or(f64::NAN);
        println!(
            "    back-to-back overhead E - A: {} ms (current-thread client E\" - A: {} ms)",
            ms(b2b(Kind::Rpc) - b2b(Kind::InProc1)),
            ms(b2b(Kind::RpcCurrentThread) - b2b(Kind::InProc1))
        );
    }
    println!("  thread groups: bench = the bench thread (client, in-process pipeline); tokio = the 2 runtime workers");
    println!("  (client connection and server alike); infer = the workers' owner threads; all = whole process.");
    println!();
}

fn kind_label(kind: Kind) -> &'static str {
    match kind {
        Kind::InProc1 => "A in-process b1",
        Kind::InProc8 => "in-process b8",
        Kind::Pool => "B worker pool",
        Kind::GetSpec => "C GetSpec",
        Kind::Refused => "D Predict refused",
        Kind::RefusedEmpty => "D0 Predict refused, empty",
        Kind::Rpc => "E Predict",
        Kind::RpcNoSpin => "E0 Predict, no spin",
        Kind::RpcProcess => "EP Predict, own process",
        Kind::RpcInTask => "E' Predict in task",
        Kind::GetSpecInTask => "C' GetSpec in task",
        Kind::RpcCurrentThread => "E\" Predict current-thread",
        Kind::GetSpecCurrentThread => "C\" GetSpec current-thread",
        Kind::WakeThread => "W1 thread ping-pong",
        Kind::WakeTokio => "W2 block_on(spawn)",
        Kind::Echo => "X echo Predict",
        Kind::EchoBigFrames => "X1M echo, 1 MiB frames",
        Kind::EchoHandoff => "XH echo + thread hand-off",
    }
}

fn report_json(models: &[Model], threads: usize, measure_s: f64) -> Value {
    let per_model: serde_json::Map<String, Value> = models
        .iter()
        .map(|m| {
            let r = &m.res;
            let v = json!({
                "iterations": m.iters,
                "warmup": m.warmup,
                "payload_bytes": m.payload_bytes,
                "in_process": {
                    "batch_1": r.b1.json(),
                    "batch_8": r.b8.json(),
                    "batch_8_total_per_item_median_us": r.b8.total.median() / BATCH as f64,
                    "batch_8_pipeline_per_item_median_us": r.b8.pipeline.median() / BATCH as f64,
                    "batching_gain_total": r.b1.total.median() / (r.b8.total.median() / BATCH as f64),
                    "batching_gain_pipeline": r.b1.pipeline.median() / (r.b8.pipeline.median() / BATCH as f64),
                },
                "predict": {
                    "round_trip": r.rpc.json(),
                    "round_trip_no_spin": r.rpc_no_spin.json(),
                    "round_trip_own_process": r.rpc_process.json(),
                    "outside_us_own_process": r.process_outside.json(),
                    "receive_us_own_process": r.process_receive.json(),
                    "outside_us_no_spin": r.no_spin_outside.json(),
                    "queue_us_no_spin": r.no_spin_queue.json(),
                    "server_timings": r.server.json(),
                    "round_trip_minus_server_total": r.outside_server.json(),
                },
                "overhead": {
                    "in_process_b1_total_median_ms": r.b1.total.median() / 1e3,
                    "round_trip_median_ms": r.rpc.median() / 1e3,
                    "overhead_median_ms": overhead_us(m) / 1e3,
                    "overhead_own_process_median_ms": overhead_process_us(m) / 1e3,
                    "ratio": r.rpc.median() / r.b1.total.median(),
                    "paired": r.paired_overhead.json(),
                    "compute_matched_median_ms": compute_matched_us(m) / 1e3,
                },
                "breakdown": {
                    "pool_infer": r.pool.json(),
                    "get_spec": r.get_spec.json(),
                    "predict_refused": r.refused.json(),
                    "predict_refused_empty": r.refused_empty.json(),
                    "echo_predict": r.echo.json(),
                    "echo_predict_1mib_frames": r.echo_big_frames.json(),
                    "echo_predict_handoff": r.echo_handoff.json(),
                    "get_spec_in_task": r.get_spec_in_task.json(),
                    "predict_in_task": r.rpc_in_task.json(),
                    "get_spec_current_thread_client": r.get_spec_current_thread.json(),
                    "predict_current_thread_client": r.rpc_current_thread.json(),
                    "std_thread_ping_pong": r.wake_thread.json(),
                    "block_on_spawn_noop": r.wake_tokio.json(),
                    "server_stage_means_us": r.split.iter().map(|(k, v)| (k.to_string(), json!(v))).collect::<serde_json::Map<_, _>>(),
                    "cpu_per_call": r.cpu.iter().map(|c| json!({
                        "kind": kind_label(c.kind),
                        "calls": c.calls,
                        "wall_mean_us": c.wall_us,
                        "wall": c.samples.json(),
                        "groups": c.groups.iter().map(|(g, cpu, sw)| json!({ "group": g, "cpu_us": cpu, "voluntary_switches": sw })).collect::<Vec<_>>(),
                    })).collect::<Vec<_>>(),
                    "overhead_current_thread_client_median_ms": (r.rpc_current_thread.median() - r.b1.total.median()) / 1e3,
                },
            });
            (m.name.clone(), v)
        })
        .collect();
    let tiny = models.iter().find(|m| m.name == "tiny").map(|m| {
        let o = overhead_us(m) / 1e3;
        json!({ "target_ms": TARGET_MS, "overhead_ms": o, "met": o < TARGET_MS })
    });
    json!({
        "threads": threads,
        "tokio_workers": 2,
        "cpus": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
        "server_workers": { "workers": WORKERS.workers, "max_batch": WORKERS.max_batch, "queue_capacity": WORKERS.queue_capacity },
        "measure_seconds": measure_s,
        "models": per_model,
        "target_tiny": tiny,
    })
}
