//! `tacsushi-server`: serve a TacSushi model package over gRPC.

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context as _;
use clap::Parser;
use tacsushi_model::runtime::DEFAULT_ORT_LIB;
use tacsushi_model::{Device, RuntimeConfig, WorkerConfig};
use tacsushi_server::ServerOptions;
use tracing_subscriber::EnvFilter;

/// Serve a TacSushi policy (four ONNX graphs in a model package) over gRPC.
///
/// The server answers `tacsushi.policy.v1.Policy` (GetSpec, Predict, Session),
/// standard `grpc.health.v1` health (NOT_SERVING until every worker is warm)
/// and server reflection, so `grpcurl -plaintext 127.0.0.1:50051 list` works.
///
/// Example:
///   tacsushi-server --model-dir models/generated/tiny
///   tacsushi-server --model-dir /data/tacsushi-v3 --device cuda:0 --listen 127.0.0.1:50051
#[derive(Debug, Parser)]
#[command(version, verbatim_doc_comment)]
struct Args {
    /// Address to listen on. Loopback by default: a robot policy server must
    /// not be reachable from the network by accident.
    #[arg(long, env = "TACSUSHI_LISTEN", default_value = "127.0.0.1:50051")]
    listen: SocketAddr,

    /// Model package directory (manifest.toml, four ONNX graphs, tokenizer.json).
    #[arg(long, env = "TACSUSHI_MODEL_DIR")]
    model_dir: PathBuf,

    /// ONNX Runtime shared library (`make setup` installs it in .ort/lib).
    #[arg(long, env = "ORT_DYLIB_PATH", default_value = DEFAULT_ORT_LIB)]
    ort_lib: PathBuf,

    /// Execution provider: cpu, cuda[:N] or tensorrt[:N]. GPU providers need a
    /// build with `--features cuda` / `tensorrt`; a provider that cannot be
    /// registered stops the server (no silent CPU fallback).
    #[arg(long, env = "TACSUSHI_DEVICE", default_value = "cpu")]
    device: Device,

    /// Threads of the intra-op pool shared by all sessions (0 = one per core).
    #[arg(long, env = "TACSUSHI_INTRA_THREADS", default_value_t = 0)]
    intra_threads: usize,

    /// Inference owner threads, each with its own copy of the four sessions.
    #[arg(long, env = "TACSUSHI_WORKERS", default_value_t = 1)]
    workers: usize,

    /// Largest batch a worker takes from the queue at once.
    #[arg(long, env = "TACSUSHI_MAX_BATCH", default_value_t = 8)]
    max_batch: usize,

    /// Requests allowed to wait; beyond this the server answers RESOURCE_EXHAUSTED.
    #[arg(long, env = "TACSUSHI_QUEUE", default_value_t = 64)]
    queue: usize,

    /// Threads of the async gRPC runtime.
    #[arg(long, env = "TACSUSHI_IO_THREADS", default_value_t = 2)]
    io_threads: usize,

    /// Log format.
    #[arg(long, env = "TACSUSHI_LOG_FORMAT", value_enum, default_value = "text")]
    log_format: LogFormat,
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

fn run(args: Args) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(args.io_threads.max(1))
        .thread_name("tacsushi-io")
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    runtime.block_on(async {
        let options = ServerOptions::new(
            args.model_dir,
            RuntimeConfig { library: args.ort_lib, device: args.device, intra_threads: args.intra_threads },
            WorkerConfig { workers: args.workers, max_batch: args.max_batch, queue_capacity: args.queue },
        );
        let listener = tokio::net::TcpListener::bind(args.listen)
            .await
            .with_context(|| format!("cannot listen on {} (is another server running? pick another --listen)", args.listen))?;
        tacsushi_server::serve(options, listener, shutdown_signal()).await?;
        Ok(())
    })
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
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}
