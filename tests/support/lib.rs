//! Shared set-up for the end-to-end tests and benchmarks: where the ONNX
//! Runtime library and the reference packages are, and a server on
//! `127.0.0.1:0`. Missing prerequisites fail loudly with the set-up command;
//! nothing here ever skips a test.

use std::path::PathBuf;
use std::sync::Arc;

use tacsushi_client::proto::Observation;
use tacsushi_client::{ConnectOptions, PolicyConnection};
use tacsushi_model::{ModelPackage, Pipeline, Runtime, RuntimeConfig, WorkerConfig};
use tacsushi_server::{RunningServer, ServerOptions};

/// The workspace root.
pub fn workspace() -> PathBuf {
    // The parent, not `tests/..`: paths built from it then name files the way
    // the binaries' own lookups do (ONNX Runtime's library from the
    // executable's directory up), and one process's one ORT environment sees
    // the same library from both.
    let tests = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    tests.parent().map_or_else(|| tests.join(".."), PathBuf::from)
}

/// The debug `tacsushi-executor` binary, built once per test binary (for the
/// tests that run the CLI as a user would).
pub fn executor_bin() -> PathBuf {
    workspace_bin("tacsushi-executor", "tacsushi-executor", false)
}

/// The debug binary `name` (`tacsushi-server`, `tacsushi-bench`,
/// `tacsushi-dataset`, `tacsushi-eval`, ...) of the package of that name,
/// built once per test binary (for tests of a binary's exit statuses).
pub fn debug_bin(name: &'static str) -> PathBuf {
    workspace_bin(name, name, false)
}

/// The debug binary `bin` of package `package`, for a package with more than one
/// binary (`tacsushi-dataset`'s `tacsushi-image-decode`), built once per test binary.
pub fn package_debug_bin(package: &'static str, bin: &'static str) -> PathBuf {
    workspace_bin(package, bin, false)
}

/// The release `tacsushi-server` binary, built once per bench binary (for the
/// benchmarks that measure the server as deployed: its own process).
pub fn server_release_bin() -> PathBuf {
    workspace_bin("tacsushi-server", "tacsushi-server", true)
}

/// The binary `name` of `package`, built by `cargo build` once per test binary
/// and profile.
fn workspace_bin(package: &'static str, name: &'static str, release: bool) -> PathBuf {
    static BUILT: std::sync::Mutex<Vec<(&'static str, bool, PathBuf)>> = std::sync::Mutex::new(Vec::new());
    let mut built = BUILT.lock().unwrap_or_else(|e| e.into_inner());
    if let Some((.., path)) = built.iter().find(|(n, r, _)| *n == name && *r == release) {
        return path.clone();
    }
    let mut args = vec!["build", "--quiet", "-p", package, "--bin", name];
    if release {
        args.push("--release");
    }
    let out = std::process::Command::new(env!("CARGO")).current_dir(workspace()).args(&args).status().expect("cannot run cargo build");
    assert!(out.success(), "cargo {} failed", args.join(" "));
    let target = std::env::var_os("CARGO_TARGET_DIR").map(PathBuf::from).unwrap_or_else(|| workspace().join("target"));
    let path = target.join(if release { "release" } else { "debug" }).join(name);
    built.push((name, release, path.clone()));
    path
}

/// The first `key=value` word of a server's text log whose key is `key`
/// (given with its `=`, for example `addr=`).
fn log_value(log: &str, key: &str) -> Option<String> {
    log.lines().find_map(|l| l.split_whitespace().find_map(|w| w.strip_prefix(key))).map(str::to_owned)
}

/// Waits until the log file `log` of the server process `child` holds a
/// value for every key of `keys` ([`log_value`]) and returns them in that
/// order; panics with the log when the process exits first or `timeout`
/// passes. How tests and benchmarks learn the ports of a server they started
/// on `127.0.0.1:0`.
pub fn wait_for_log_values(
    log: &std::path::Path,
    keys: &[&str],
    child: &mut std::process::Child,
    timeout: std::time::Duration,
) -> Vec<String> {
    let deadline = std::time::Instant::now() + timeout;
    loop {
        let text = std::fs::read_to_string(log).unwrap_or_default();
        let values: Option<Vec<String>> = keys.iter().map(|k| log_value(&text, k)).collect();
        if let Some(values) = values {
            return values;
        }
        if let Ok(Some(status)) = child.try_wait() {
            panic!("the server exited ({status}) before logging {keys:?}:\n{text}");
        }
        assert!(std::time::Instant::now() < deadline, "the server did not log {keys:?} within {timeout:?}:\n{text}");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

/// The ONNX Runtime library: `ORT_DYLIB_PATH` or the one `make setup` installs.
pub fn ort_library() -> PathBuf {
    let path = std::env::var_os("ORT_DYLIB_PATH").map(PathBuf::from).unwrap_or_else(|| workspace().join(".ort/lib/libonnxruntime.so"));
    assert!(path.is_file(), "ONNX Runtime library not found at {}: run `make test` (or `scripts/setup.sh`) to install it", path.display());
    path
}

/// A generated reference package (`tiny`, `tiny-concat`, `tiny-nan`,
/// `tiny-static-batch`, `tiny-slow`, `small`; see `models/FORMAT.md`).
pub fn package_dir(name: &str) -> PathBuf {
    let dir = workspace().join("models/generated").join(name);
    let hint = if name == "small" { "`make bench` (or `scripts/setup.sh --small`)" } else { "`make test` (or `scripts/setup.sh`)" };
    assert!(
        dir.join("manifest.toml").is_file(),
        "reference model package '{name}' not found in {}: run {hint} to generate it",
        dir.display()
    );
    dir
}

/// Runtime configuration for tests: CPU, the installed library, `threads` intra-op threads.
pub fn runtime_config(threads: usize) -> RuntimeConfig {
    RuntimeConfig { library: Some(ort_library()), intra_threads: threads, ..RuntimeConfig::default() }
}

/// The process-wide ONNX Runtime.
pub fn runtime() -> Runtime {
    Runtime::init(&runtime_config(1)).unwrap_or_else(|e| panic!("{e}"))
}

/// Loads a reference package.
pub fn package(name: &str) -> Arc<ModelPackage> {
    Arc::new(ModelPackage::load(package_dir(name)).unwrap_or_else(|e| panic!("{e}")))
}

/// Options for a server on a reference package.
pub fn server_options(name: &str, workers: WorkerConfig) -> ServerOptions {
    ServerOptions::new(package_dir(name), runtime_config(1), workers)
}

/// Starts a server on 127.0.0.1:0.
pub async fn start_server(options: ServerOptions) -> RunningServer {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.expect("bind 127.0.0.1:0");
    tacsushi_server::start(options, listener).await.unwrap_or_else(|e| panic!("server did not start: {e}"))
}

/// `http://ADDR` of a running server.
pub fn url(server: &RunningServer) -> String {
    format!("http://{}", server.addr)
}

/// Waits until the server reports SERVING (bounded: 30 s).
pub async fn wait_serving(server: &RunningServer) {
    wait_serving_at(&url(server)).await
}

/// Waits until the server at `url` (`http://host:port`) reports SERVING, at most 30 s.
pub async fn wait_serving_at(url: &str) {
    let channel = tonic::transport::Endpoint::from_shared(url.to_owned()).expect("url").connect_lazy();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    loop {
        let request = tonic_health::pb::HealthCheckRequest { service: tacsushi_server::SERVICE_NAME.into() };
        if let Ok(r) = health.check(request).await
            && r.into_inner().status == tonic_health::pb::health_check_response::ServingStatus::Serving as i32
        {
            return;
        }
        assert!(std::time::Instant::now() < deadline, "server did not become SERVING within 30 s");
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
    }
}

/// Starts a server on a reference package and connects a client once it is SERVING.
pub async fn serve_and_connect(name: &str, workers: WorkerConfig) -> (RunningServer, PolicyConnection) {
    let server = start_server(server_options(name, workers)).await;
    wait_serving(&server).await;
    let client = PolicyConnection::connect(&url(&server), ConnectOptions::default()).await.unwrap_or_else(|e| panic!("connect: {e}"));
    (server, client)
}

/// Tolerance between a served chunk and the in-process pipeline's.
pub const CHUNK_TOL: f32 = 1e-5;

/// The in-process pipeline's chunk for a wire observation, preprocessed by
/// the same function Predict uses.
pub fn in_process(pipeline: &mut Pipeline, pkg: &ModelPackage, obs: &Observation) -> Vec<f32> {
    let prepared = tacsushi_server::prepare::observation(pkg, "observation", obs).unwrap_or_else(|e| panic!("prepare: {e}"));
    pipeline.run(&[&prepared]).unwrap_or_else(|e| panic!("run: {e}")).actions
}

/// Asserts equal lengths and a largest absolute difference within [`CHUNK_TOL`].
pub fn assert_close(a: &[f32], b: &[f32], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    let max = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    assert!(max <= CHUNK_TOL, "{what}: max abs difference {max} > {CHUNK_TOL}");
}

/// The project's Python (the venv `make test` creates), for interop clients.
pub fn python() -> PathBuf {
    venv_python(".venv", "scripts/setup.sh")
}

/// The trainer's Python with PyTorch (`.venv-train`, which `make test` creates).
pub fn train_python() -> PathBuf {
    venv_python(".venv-train", "scripts/setup.sh --train")
}

fn venv_python(venv: &str, setup: &str) -> PathBuf {
    let path = workspace().join(venv).join("bin/python");
    assert!(path.is_file(), "Python venv not found at {}: run `make test` (or `{setup}`) to create it", path.display());
    path
}

/// `GET /metrics` over a plain HTTP/1.1 connection.
pub async fn scrape(server: &RunningServer) -> String {
    let (code, response) = http_get(server.metrics_addr.expect("metrics are served"), "/metrics").await;
    assert_eq!(code, 200, "metrics answered: {}", response.lines().next().unwrap_or(""));
    response
}

/// `GET path` over a plain HTTP/1.1 connection to `addr`: the status code and
/// the whole response (head and body).
pub async fn http_get(addr: std::net::SocketAddr, path: &str) -> (u16, String) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut stream = tokio::net::TcpStream::connect(addr).await.unwrap_or_else(|e| panic!("connect to {addr}: {e}"));
    stream.write_all(format!("GET {path} HTTP/1.1\r\nHost: test\r\nConnection: close\r\n\r\n").as_bytes()).await.expect("send");
    let mut response = String::new();
    stream.read_to_string(&mut response).await.expect("read");
    let code = response.split(' ').nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
    (code, response)
}

/// Waits (at most 20 s) until the metric `name` of `server` satisfies `ok`,
/// and returns its value; `want` says what it should be in the failure.
pub async fn wait_for_metric(server: &RunningServer, name: &str, ok: impl Fn(f64) -> bool, want: &str) -> f64 {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    loop {
        let got = sample(&scrape(server).await, name);
        if let Some(v) = got.filter(|&v| ok(v)) {
            return v;
        }
        assert!(std::time::Instant::now() < deadline, "{name} is {got:?}, not {want}, after 20 s");
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
}

/// The fastest of the Predict calls of `observations`, made one at a time on
/// `conn`: the client's round trip, and the server's pipeline time for the
/// observation (preprocessing and the four graphs, from the chunk's stage
/// timings; at least 1 µs). The fastest call bounds what the server can do on
/// this machine, as load on the host only adds time.
pub async fn fastest_predict(
    conn: &PolicyConnection,
    observations: impl IntoIterator<Item = Observation>,
) -> (std::time::Duration, std::time::Duration) {
    let (mut trip, mut compute) = (std::time::Duration::MAX, std::time::Duration::MAX);
    for (i, obs) in observations.into_iter().enumerate() {
        let sent = std::time::Instant::now();
        let chunk = conn.predict(obs, None).await.unwrap_or_else(|e| panic!("probe {i}: {e}"));
        trip = trip.min(sent.elapsed());
        let t = chunk.timings.expect("stage timings");
        let us = t.preprocess_us + t.backbone_us + t.tactile_encoder_us + t.fusion_us + t.head_us;
        compute = compute.min(std::time::Duration::from_micros(us.max(1)));
    }
    (trip, compute)
}

/// The value of the sample line `name` (with its labels, as exposed).
pub fn sample(text: &str, name: &str) -> Option<f64> {
    text.lines().find_map(|l| l.strip_prefix(name).and_then(|rest| rest.strip_prefix(' ')).and_then(|v| v.trim().parse().ok()))
}

/// Every command a hand got, with when it got it.
pub type CommandLog = Arc<std::sync::Mutex<Vec<(std::time::Instant, [f64; 13])>>>;

/// A hand that logs each command with the time it arrived, then passes it on.
pub struct LoggingHand<H> {
    /// The hand that moves.
    pub inner: H,
    /// Where the commands go.
    pub log: CommandLog,
}

impl<H: tacsushi_executor::driver::HandDriver> tacsushi_executor::driver::HandDriver for LoggingHand<H> {
    fn read(&mut self) -> Result<tacsushi_executor::driver::SensorReading, tacsushi_executor::driver::DriverError> {
        self.inner.read()
    }
    fn command(&mut self, targets: &[f64; 13]) -> Result<(), tacsushi_executor::driver::DriverError> {
        self.log.lock().expect("command log").push((std::time::Instant::now(), *targets));
        self.inner.command(targets)
    }
    fn name(&self) -> &str {
        self.inner.name()
    }
}
