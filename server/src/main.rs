//! `tacsushi-server`: serve a TacSushi model package over gRPC.

use std::io::IsTerminal as _;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context as _;
use clap::Parser;
use tacsushi_model::{BatchPolicy, Device, RuntimeConfig, SchedulePlan, WorkerConfig};
use tacsushi_server::ServerOptions;
use tacsushi_server::connections::{self, ConnectionAdmission, ConnectionLimits};
use tacsushi_server::security::{self, BearerToken, SecurityError, SecurityOptions, TlsOptions};
use tracing_subscriber::EnvFilter;

/// Serve a TacSushi policy (four ONNX graphs in a model package) over gRPC.
///
/// The server answers `tacsushi.policy.v1.Policy` (GetSpec, Predict, Session),
/// standard `grpc.health.v1` health (NOT_SERVING until every worker is warm)
/// and server reflection (v1 and v1alpha), so `grpcurl -plaintext 127.0.0.1:50051 list` works.
///
/// Security: --tls-cert/--tls-key serve TLS, --tls-client-ca adds mutual TLS,
/// --token-file or TACSUSHI_TOKEN requires `authorization: Bearer <token>` on
/// the policy service and reflection (health stays open for probes). A
/// non-loopback --listen needs a token or mutual TLS, or --insecure.
///
/// Example:
///   tacsushi-server --model-dir models/generated/tiny
///   tacsushi-server --model-dir /data/tacsushi-v3 --device cuda:0 --listen 127.0.0.1:50051
#[derive(Debug, Parser)]
#[command(version, verbatim_doc_comment)]
struct Args {
    /// Address to listen on. Loopback by default: a robot policy server must
    /// not be reachable from the network by accident.
    /// HOST:PORT, where HOST is an IP address or a name such as `localhost`
    /// (resolved once at start, IPv4 first).
    #[arg(long, env = "TACSUSHI_LISTEN", default_value = "127.0.0.1:50051", value_parser = parse_listen)]
    listen: SocketAddr,

    /// PEM certificate chain to serve TLS with (with --tls-key).
    #[arg(long, env = "TACSUSHI_TLS_CERT", value_name = "PEM", requires = "tls_key")]
    tls_cert: Option<PathBuf>,

    /// PEM private key of --tls-cert.
    #[arg(long, env = "TACSUSHI_TLS_KEY", value_name = "PEM", requires = "tls_cert")]
    tls_key: Option<PathBuf>,

    /// PEM CA certificate(s): clients must present a certificate signed by
    /// one of them (mutual TLS). Needs --tls-cert.
    #[arg(long, env = "TACSUSHI_TLS_CLIENT_CA", value_name = "PEM", requires = "tls_cert")]
    tls_client_ca: Option<PathBuf>,

    /// File holding the bearer token clients must send as `authorization:
    /// Bearer <token>` (surrounding whitespace is ignored). The token can be
    /// given in TACSUSHI_TOKEN instead, never on the command line.
    #[arg(long, env = "TACSUSHI_TOKEN_FILE", value_name = "FILE")]
    token_file: Option<PathBuf>,

    /// Serve on a non-loopback --listen address without a token or mutual TLS.
    #[arg(long)]
    insecure: bool,

    /// Model package directory (manifest.toml, four ONNX graphs, tokenizer.json).
    #[arg(long, env = "TACSUSHI_MODEL_DIR")]
    model_dir: PathBuf,

    /// ONNX Runtime shared library. Default: libonnxruntime.so beside this
    /// binary, else .ort/lib/libonnxruntime.so of the checkout the binary is in
    /// (found from the binary's own path at run time; `make demo` or
    /// scripts/setup.sh installs it there). The path loaded is logged at start-up.
    #[arg(long, env = "ORT_DYLIB_PATH", value_name = "PATH")]
    ort_lib: Option<PathBuf>,

    /// Execution provider: cpu, cuda[:N] or tensorrt[:N]. GPU providers need a
    /// build with `--features cuda` / `tensorrt`; a provider that cannot be
    /// registered stops the server (no silent CPU fallback).
    #[arg(long, env = "TACSUSHI_DEVICE", default_value = "cpu")]
    device: Device,

    /// Threads of the intra-op pool shared by all sessions (0 = one per
    /// core). Default: measured at warm-up with --workers (see --schedule-budget);
    /// giving either fixes both (the other at its old default: 1 worker, 0 threads).
    #[arg(long, env = "TACSUSHI_INTRA_THREADS")]
    intra_threads: Option<usize>,

    /// Inference owner threads, each with its own copy of the four sessions.
    /// Default: measured at warm-up (1 x cores, cores x 1, 2 x cores/2 are
    /// compared, and the most throughput at --latency-target wins).
    #[arg(long, env = "TACSUSHI_WORKERS", value_parser = at_least_one)]
    workers: Option<usize>,

    /// Largest batch a worker takes from the queue at once; given, workers
    /// batch whatever waits up to it (greedy). Default: batches up to 8, and
    /// only those the measured cost per batch says finish the waiting
    /// requests sooner than one after another.
    #[arg(long, env = "TACSUSHI_MAX_BATCH", value_parser = at_least_one)]
    max_batch: Option<usize>,

    /// Time the warm-up spends timing the candidate schedules, in 3 rounds
    /// that interleave them (each batch size runs at least twice a round, a
    /// single request six times, so a slow model takes longer). Only without
    /// --workers and --intra-threads.
    #[arg(long, env = "TACSUSHI_SCHEDULE_BUDGET", default_value = "1s", value_parser = humantime::parse_duration)]
    schedule_budget: Duration,

    /// A batch that runs longer than this does not count towards a
    /// schedule's throughput when choosing one at warm-up, and a schedule
    /// whose single request takes longer is not chosen: lower it to trade
    /// throughput for latency (see docs/batching-and-scheduling.md).
    #[arg(long, env = "TACSUSHI_LATENCY_TARGET", default_value = "50ms", value_parser = positive_duration)]
    latency_target: Duration,

    /// Keep a second, all-core session set warm beside the measured workers
    /// and run each batch on whichever its queue and deadlines favour: an
    /// idle server answers a lone robot on every core, a loaded one on the
    /// workers side by side (never both at once). `auto` keeps it when
    /// warm-up measures its single request faster than a worker's; `off`
    /// saves its memory (one more copy of the four sessions; the start-up
    /// log gives the process's RSS). Only with a measured schedule.
    #[arg(long, env = "TACSUSHI_LATENCY_PATH", value_enum, default_value = "auto")]
    latency_path: LatencyPath,

    /// Requests allowed to wait; beyond this the server answers RESOURCE_EXHAUSTED.
    #[arg(long, env = "TACSUSHI_QUEUE", default_value_t = 64, value_parser = at_least_one)]
    queue: usize,

    /// A request whose expected wait in the queue (the requests ahead of it
    /// times the measured cost per request of the batches the workers run)
    /// exceeds this is answered RESOURCE_EXHAUSTED at once, however much room
    /// --queue has left. Default: --latency-target. `off`: only a full queue
    /// refuses.
    #[arg(long, env = "TACSUSHI_MAX_QUEUE_WAIT", value_parser = or_off(positive_duration))]
    max_queue_wait: Option<OrOff<Duration>>,

    /// Longest a request waits for others to join its batch (for example 2ms;
    /// 0 turns waiting off). A worker only waits while other requests are
    /// being prepared, and never past a request's deadline.
    #[arg(long, env = "TACSUSHI_MAX_WAIT", default_value = "2ms", value_parser = humantime::parse_duration)]
    max_wait: Duration,

    /// An idle inference worker woken by an arriving request spins (yielding)
    /// at most this long for it while it is preprocessed, instead of sleeping
    /// until it is queued; only when preprocessing usually takes less (for
    /// example 200us). Off by default: on a host without a spare core it
    /// costs more than the wake-up it saves. `0s` never spins.
    #[arg(long, env = "TACSUSHI_SPIN", default_value = "0s", value_parser = humantime::parse_duration)]
    spin: Duration,

    /// Prometheus metrics endpoint (`GET /metrics`), or `off`.
    #[arg(long, env = "TACSUSHI_METRICS_LISTEN", default_value = "127.0.0.1:9464", value_parser = or_off(parse_listen))]
    metrics_listen: OrOff<SocketAddr>,

    /// After SIGTERM or Ctrl-C, and after --unready-delay: how long in-flight
    /// calls get to finish (new calls are refused, sessions are moved).
    #[arg(long, env = "TACSUSHI_DRAIN", default_value = "5s", value_parser = humantime::parse_duration)]
    drain: Duration,

    /// After SIGTERM or Ctrl-C: how long the server stays unready (health
    /// NOT_SERVING, /ready 503) but still serving before it moves its sessions.
    /// Give it more than the balancer takes to mark it down (the shipped
    /// HAProxy config: about 1.5 s), so that moved sessions land on another
    /// replica. `0s` moves them at once.
    #[arg(long, env = "TACSUSHI_UNREADY_DELAY", default_value = "2s", value_parser = humantime::parse_duration)]
    unready_delay: Duration,

    /// Interval of the heartbeat sent on sessions whose client asks for it (the
    /// executor does), declared in SessionReady; the client treats a few missed
    /// beats as a dead server, even behind a proxy. `0s` sends none.
    #[arg(long, env = "TACSUSHI_HEARTBEAT", default_value = "1s", value_parser = humantime::parse_duration)]
    heartbeat: Duration,

    /// Move each session once it has been open this long (the client
    /// reconnects through its balancer, so new replicas get load), for
    /// example 30m; `off` never.
    #[arg(long, env = "TACSUSHI_MAX_SESSION_AGE", default_value = "off", value_parser = or_off(positive_duration))]
    max_session_age: OrOff<Duration>,

    /// Established connections open at once on --listen (past the HTTP/2
    /// preface and SETTINGS, and TLS), and as many again in their handshake.
    /// When all are taken, the oldest that has made no request within
    /// --evict-idle-after is closed to admit a new one; failing that the new
    /// one is closed (counted in tacsushi_connections_refused_total).
    /// Default: 256, or a quarter of the open-file limit (`ulimit -n`) when
    /// that is lower.
    #[arg(long, env = "TACSUSHI_MAX_CONNECTIONS", default_value_t = connections::default_max_connections(), value_parser = at_least_one)]
    max_connections: usize,

    /// Connections one peer address (IPv4 address, IPv6 /64) may have open,
    /// handshakes included. One more takes the place of the peer's own oldest
    /// connection idle past --evict-idle-after, or is closed at once. Behind a
    /// balancer every connection comes from it: give it --max-connections there.
    #[arg(long, env = "TACSUSHI_MAX_CONNECTIONS_PER_PEER", default_value_t = connections::DEFAULT_MAX_PER_PEER, value_parser = at_least_one)]
    max_connections_per_peer: usize,

    /// A connection that has made no authenticated request this long after
    /// connecting is closed, oldest first, when a new connection needs its
    /// slot (see --max-connections); one that has made a request never is.
    #[arg(long, env = "TACSUSHI_EVICT_IDLE_AFTER", default_value = "1s", value_parser = positive_duration)]
    evict_idle_after: Duration,

    /// Time a new connection gets to send the HTTP/2 preface and SETTINGS
    /// (plain text) or to finish the TLS handshake before it is closed (for
    /// example 10s).
    #[arg(long, env = "TACSUSHI_HANDSHAKE_TIMEOUT", default_value = "10s", value_parser = positive_duration)]
    handshake_timeout: Duration,

    /// Threads of the async gRPC runtime (decoding, preprocessing, replies).
    /// 0 (the default): one per four cores, at least one, since the inference
    /// workers own the cores. Raise it when those threads saturate, for
    /// example with many large JPEG cameras per request.
    #[arg(long, env = "TACSUSHI_IO_THREADS", default_value_t = 0)]
    io_threads: usize,

    /// Log format.
    #[arg(long, env = "TACSUSHI_LOG_FORMAT", value_enum, default_value = "text")]
    log_format: LogFormat,
}

/// Largest batch bucket when `--max-batch` is not given.
const AUTO_MAX_BATCH: usize = 8;

/// A count that must be at least 1 (`--max-batch 0` would run no batch at all).
fn at_least_one(value: &str) -> Result<usize, String> {
    match value.parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(e) => Err(format!("{e}; give a whole number of at least 1")),
    }
}

/// A duration longer than zero, as humantime reads it (`500ms`, `10s`).
fn positive_duration(value: &str) -> Result<Duration, String> {
    match humantime::parse_duration(value) {
        Ok(d) if d.is_zero() => Err("must be longer than 0".into()),
        Ok(d) => Ok(d),
        Err(e) => Err(format!("{e}; give a duration such as 10s or 500ms")),
    }
}

/// A flag's value or `off` (any case), which is `None`: `--max-session-age`,
/// `--max-queue-wait` (positive durations) and `--metrics-listen` (an address).
#[derive(Debug, Clone, Copy, PartialEq)]
struct OrOff<T>(Option<T>);

/// The parser of an [`OrOff`] flag whose values `parse` reads; its errors end
/// with ", or `off`".
fn or_off<T>(parse: fn(&str) -> Result<T, String>) -> impl Fn(&str) -> Result<OrOff<T>, String> + Clone + Send + Sync + 'static
where
    T: 'static,
{
    move |value: &str| {
        if value.eq_ignore_ascii_case("off") {
            return Ok(OrOff(None));
        }
        parse(value).map(|v| OrOff(Some(v))).map_err(|e| format!("{e}, or `off`"))
    }
}

/// The queue-wait bound: `--max-queue-wait`, by default `--latency-target`.
fn max_queue_wait(args: &Args) -> Option<Duration> {
    args.max_queue_wait.map_or(Some(args.latency_target), |w| w.0)
}

/// A listen address: `IP:PORT`, `[IPv6]:PORT` or `NAME:PORT` (resolved,
/// IPv4 first). A URL or a bare `:PORT` is refused naming the form to use.
fn parse_listen(value: &str) -> Result<SocketAddr, String> {
    const FORM: &str =
        "give HOST:PORT, for example 127.0.0.1:50051 (this machine only), localhost:50051 or 0.0.0.0:50051 (every interface)";
    if let Ok(addr) = value.parse::<SocketAddr>() {
        return Ok(addr);
    }
    if value.contains("://") {
        return Err(format!("{value:?} is a URL; a listen address has no scheme: {FORM}"));
    }
    if value.starts_with(':') {
        return Err(format!("{value:?} has no host: {FORM}"));
    }
    let Some((_, port)) = value.rsplit_once(':') else {
        return Err(format!("{value:?} has no port: {FORM}"));
    };
    if port.parse::<u16>().is_err() {
        return Err(format!("{value:?}: port {port:?} is not a number in 0..=65535: {FORM}"));
    }
    let resolved: Vec<SocketAddr> =
        std::net::ToSocketAddrs::to_socket_addrs(value).map_err(|e| format!("{value:?}: cannot resolve the host ({e}): {FORM}"))?.collect();
    resolved
        .iter()
        .find(|a| a.is_ipv4())
        .or_else(|| resolved.first())
        .copied()
        .ok_or_else(|| format!("{value:?}: the host resolves to no address: {FORM}"))
}

/// `--latency-path`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum LatencyPath {
    /// Kept when warm-up measures it faster for a single request.
    Auto,
    /// Never: the measured workers serve every load.
    Off,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum LogFormat {
    Text,
    Json,
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    init_tracing(args.log_format);
    match run(args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("tacsushi-server: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// `--io-threads`, 0 resolved: one per four cores, at least one. On a 2-core
/// host one thread measured no slower at any load than two and faster alone:
/// with two, every request also woke the idle sibling (small, one client,
/// median p50 1.11x the in-process floor against 1.17x, 12 and 14 runs;
/// tiny about 9,000 requests/s at 8 clients either way).
fn io_threads(flag: usize, cores: usize) -> usize {
    match flag {
        0 => (cores / 4).max(1),
        n => n,
    }
}

fn run(args: Args) -> anyhow::Result<()> {
    // TLS files, the token and the exposure rule are checked before anything binds.
    let security = security_options(&args)?;
    security::check_exposure(args.listen, security.transport(), security.token.is_some(), security.insecure)?;
    let io = io_threads(args.io_threads, std::thread::available_parallelism().map_or(1, |n| n.get()));
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(io)
        .thread_name("tacsushi-io")
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    let result = runtime.block_on(async {
        let measure = args.workers.is_none() && args.intra_threads.is_none();
        let queue_wait = max_queue_wait(&args);
        let max_batch = args.max_batch.unwrap_or(AUTO_MAX_BATCH);
        let policy = if args.max_batch.is_some() { BatchPolicy::Greedy } else { BatchPolicy::Measured };
        let schedule = measure.then(|| {
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            SchedulePlan {
                candidates: tacsushi_model::schedule::candidates(cores),
                cores,
                max_batch,
                budget: args.schedule_budget,
                latency_target: args.latency_target,
                latency_path: args.latency_path == LatencyPath::Auto,
                // Measured by the server at start-up (loopback calls).
                transport: None,
            }
        });
        // A measured schedule gives each worker's sessions their own pools,
        // except one worker on every core (the latency set), which runs on the
        // shared pool: so that pool has a thread per core (idle otherwise).
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let intra_threads = if measure { cores } else { args.intra_threads.unwrap_or(0) };
        let options = ServerOptions::new(
            args.model_dir,
            RuntimeConfig { library: args.ort_lib, device: args.device, intra_threads },
            WorkerConfig {
                workers: args.workers.unwrap_or(1),
                max_batch,
                queue_capacity: args.queue,
                max_wait: args.max_wait,
                spin: args.spin,
                policy,
            },
        );
        let options = ServerOptions {
            metrics_listen: args.metrics_listen.0,
            drain: args.drain,
            unready_delay: args.unready_delay,
            heartbeat: args.heartbeat,
            max_session_age: args.max_session_age.0,
            schedule,
            max_queue_wait: queue_wait,
            ..options
        };
        let connections = ConnectionLimits { max_connections: args.max_connections, handshake_timeout: args.handshake_timeout };
        let admission = ConnectionAdmission { max_per_peer: args.max_connections_per_peer, evict_idle_after: args.evict_idle_after };
        let options = ServerOptions { security, connections, admission, ..options };
        let listener = tokio::net::TcpListener::bind(args.listen)
            .await
            .with_context(|| format!("cannot listen on {} (is another server running? pick another --listen)", args.listen))?;
        tacsushi_server::serve(options, listener, shutdown_signal()).await?;
        Ok(())
    });
    // Dropping the runtime would wait for every blocking task, including a
    // worker still loading its sessions when a signal came during warm-up.
    runtime.shutdown_timeout(std::time::Duration::from_secs(1));
    result
}

/// `--tls-*`, `--token-file` / TACSUSHI_TOKEN and `--insecure`, read and checked.
fn security_options(args: &Args) -> Result<SecurityOptions, SecurityError> {
    let tls = match (&args.tls_cert, &args.tls_key) {
        (Some(cert), Some(key)) => Some(TlsOptions::from_files(cert, key, args.tls_client_ca.as_deref())?),
        _ => None,
    };
    let env_token = match std::env::var(security::TOKEN_ENV) {
        Ok(token) => Some(token),
        Err(std::env::VarError::NotPresent) => None,
        Err(std::env::VarError::NotUnicode(_)) => {
            return Err(SecurityError::InvalidToken { origin: security::TOKEN_ENV.to_owned() });
        }
    };
    let token = BearerToken::from_file_or_env(args.token_file.as_deref(), env_token.as_deref())?;
    Ok(SecurityOptions { tls, token, insecure: args.insecure })
}

async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term = match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(s) => s,
            Err(e) => {
                tracing::warn!(error = %e, "cannot watch SIGTERM; only Ctrl-C stops the server");
                let _ = ctrl_c.await;
                return;
            }
        };
        tokio::select! {
            _ = ctrl_c => {}
            _ = term.recv() => {}
        }
    }
    #[cfg(not(unix))]
    {
        let _ = ctrl_c.await;
    }
}

fn init_tracing(format: LogFormat) {
    let filter = EnvFilter::try_from_env("TACSUSHI_LOG").unwrap_or_else(|_| EnvFilter::new("info,ort=warn"));
    // Colour codes only for a terminal: redirected logs stay plain text.
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_ansi(std::io::stderr().is_terminal());
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn io_threads_default_to_one_per_four_cores_and_at_least_one() {
        let args = Args::parse_from(["tacsushi-server", "--model-dir", "m"]);
        assert_eq!(args.io_threads, 0);
        let cases = [(0, 1, 1), (0, 2, 1), (0, 4, 1), (0, 7, 1), (0, 8, 2), (0, 16, 4), (3, 2, 3), (1, 64, 1)];
        for (flag, cores, want) in cases {
            assert_eq!(io_threads(flag, cores), want, "--io-threads {flag} on {cores} cores");
        }
    }

    #[test]
    fn max_queue_wait_is_a_positive_duration_or_off_and_defaults_to_the_latency_target() {
        let parse = or_off(positive_duration);
        assert_eq!(parse("20ms"), Ok(OrOff(Some(Duration::from_millis(20)))));
        assert_eq!(parse("OFF"), Ok(OrOff(None)));
        assert!(parse("0s").unwrap_err().contains("or `off`"));
        let args = Args::parse_from(["tacsushi-server", "--model-dir", "m", "--latency-target", "30ms"]);
        assert_eq!(max_queue_wait(&args), Some(Duration::from_millis(30)));
        let args = Args::parse_from(["tacsushi-server", "--model-dir", "m", "--max-queue-wait", "off"]);
        assert_eq!(max_queue_wait(&args), None);
        let args =
            Args::parse_from(["tacsushi-server", "--model-dir", "m", "--max-connections-per-peer", "8", "--evict-idle-after", "250ms"]);
        assert_eq!((args.max_connections_per_peer, args.evict_idle_after), (8, Duration::from_millis(250)));
        assert!(Args::try_parse_from(["tacsushi-server", "--model-dir", "m", "--evict-idle-after", "0s"]).is_err());
        let args = Args::parse_from(["tacsushi-server", "--model-dir", "m", "--max-session-age", "30m", "--metrics-listen", "off"]);
        assert_eq!((args.max_session_age, args.metrics_listen), (OrOff(Some(Duration::from_secs(1800))), OrOff(None)));
        let args = Args::parse_from(["tacsushi-server", "--model-dir", "m"]);
        assert_eq!((args.max_session_age, args.metrics_listen), (OrOff(None), OrOff(Some("127.0.0.1:9464".parse().unwrap()))));
        assert_eq!(args.latency_path, LatencyPath::Auto);
        let args = Args::parse_from(["tacsushi-server", "--model-dir", "m", "--latency-path", "off"]);
        assert_eq!(args.latency_path, LatencyPath::Off);
        assert!(or_off(parse_listen)("http://x:1").unwrap_err().ends_with(", or `off`"));
    }

    #[test]
    fn listen_addresses_resolve_names_and_refuse_urls_naming_the_form() {
        assert_eq!(parse_listen("127.0.0.1:50051"), Ok("127.0.0.1:50051".parse().unwrap()));
        assert_eq!(parse_listen("[::1]:7"), Ok("[::1]:7".parse().unwrap()));
        let local = parse_listen("localhost:50051").expect("localhost resolves");
        assert!(local.ip().is_loopback() && local.port() == 50051, "{local}");
        for (bad, why) in [
            (":50051", "has no host"),
            ("http://127.0.0.1:50051", "is a URL"),
            ("localhost", "has no port"),
            ("localhost:http", "is not a number"),
        ] {
            let e = parse_listen(bad).expect_err(bad);
            assert!(e.contains(why) && e.contains("HOST:PORT"), "{bad}: {e}");
        }
    }
}
