//! `tacsushi-bench --plot`: every level on one run clock (concurrency: all
//! its windows), robot levels named "N robots" with their deadline, the
//! figure explaining "(corrected)"; and `--server` usage errors (exit 2).
//! Against a minimal in-test mock of the policy service.

use std::pin::Pin;
use std::time::Duration;

use tacsushi_bench::{self as bench, LevelReport, Report};
use tacsushi_client::proto::policy_server::{Policy, PolicyServer};
use tacsushi_client::proto::session_request::Message as Req;
use tacsushi_client::proto::session_response::Message as Resp;
use tacsushi_client::proto::{
    Camera, Chunk, GetSpecRequest, ModelSpec, PredictRequest, SessionReady, SessionRequest, SessionResponse, StageDurations,
};
use tacsushi_client::{ConnectOptions, PolicyConnection, example_spec};
use tokio::sync::mpsc;
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::server::TcpIncoming;
use tonic::{Request, Response, Status};

/// Answers every Predict and chunk request after `delay`.
struct Mock {
    spec: ModelSpec,
    delay: Duration,
}

fn spec() -> ModelSpec {
    let mut spec = example_spec();
    spec.cameras = vec![Camera { name: "workspace".into(), height: 24, width: 32 }];
    spec
}

fn chunk(spec: &ModelSpec, step_index: u64) -> Chunk {
    Chunk {
        step_index,
        horizon: spec.horizon,
        action_dim: spec.action_dim,
        targets: vec![0.0; (spec.horizon * spec.action_dim) as usize],
        model_hash: spec.model_hash.clone(),
        timings: Some(StageDurations { total_us: 500, batch_size: 1, ..Default::default() }),
    }
}

type SessionStream = Pin<Box<dyn Stream<Item = Result<SessionResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Policy for Mock {
    async fn get_spec(&self, _: Request<GetSpecRequest>) -> Result<Response<ModelSpec>, Status> {
        Ok(Response::new(self.spec.clone()))
    }

    async fn predict(&self, req: Request<PredictRequest>) -> Result<Response<Chunk>, Status> {
        let obs = req.into_inner().observation.ok_or_else(|| Status::invalid_argument("observation: missing"))?;
        tokio::time::sleep(self.delay).await;
        Ok(Response::new(chunk(&self.spec, obs.step_index)))
    }

    type SessionStream = SessionStream;

    async fn session(&self, req: Request<tonic::Streaming<SessionRequest>>) -> Result<Response<Self::SessionStream>, Status> {
        let mut inbound = req.into_inner();
        let (tx, rx) = mpsc::channel(16);
        let (spec, delay) = (self.spec.clone(), self.delay);
        tokio::spawn(async move {
            while let Ok(Some(msg)) = inbound.message().await {
                let out = match msg.message {
                    Some(Req::Open(_)) => {
                        Resp::Ready(SessionReady { session_id: "s-1".into(), spec: Some(spec.clone()), ..Default::default() })
                    }
                    Some(Req::ChunkRequest(r)) => {
                        tokio::time::sleep(delay).await;
                        Resp::Chunk(chunk(&spec, r.step_index))
                    }
                    _ => continue,
                };
                if tx.send(Ok(SessionResponse { message: Some(out) })).await.is_err() {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }
}

async fn serve_and_connect() -> PolicyConnection {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    let mock = Mock { spec: spec(), delay: Duration::from_millis(2) };
    tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(PolicyServer::new(mock))
            .serve_with_incoming(TcpIncoming::from(listener).with_nodelay(Some(true))),
    );
    PolicyConnection::connect(&url, ConnectOptions::default()).await.unwrap()
}

/// A fresh file name under the system's temporary directory.
fn temp_svg(name: &str) -> std::path::PathBuf {
    std::env::temp_dir().join(format!("tacsushi-bench-plots-{}-{name}.svg", std::process::id()))
}

async fn run(conn: &PolicyConnection, args: &[&str], plot: &std::path::Path) -> (Report, String) {
    let mut all: Vec<&str> = args.to_vec();
    all.extend(["--quiet", "--plot", plot.to_str().unwrap()]);
    let cmd = bench::parse_command(&all).unwrap();
    let outcome = bench::execute(conn, &cmd).await.unwrap();
    let svg = std::fs::read_to_string(plot).unwrap();
    let _ = std::fs::remove_file(plot);
    assert_eq!(
        outcome.exit_code,
        bench::EXIT_OK,
        "{:?}",
        outcome.report.levels.iter().map(|l| &l.outcomes.error_messages).collect::<Vec<_>>()
    );
    (outcome.report, svg)
}

/// The x range (pixels) of each polyline, in document order.
fn polyline_x_ranges(svg: &str) -> Vec<(f64, f64)> {
    svg.split("<polyline")
        .skip(1)
        .map(|p| {
            let pts = p.split("points=\"").nth(1).unwrap().split('"').next().unwrap();
            let xs: Vec<f64> = pts.split_whitespace().map(|xy| xy.split(',').next().unwrap().parse().unwrap()).collect();
            (xs.iter().copied().fold(f64::INFINITY, f64::min), xs.iter().copied().fold(f64::NEG_INFINITY, f64::max))
        })
        .collect()
}

/// Levels one after the other on the run's clock, none before 0, and the
/// time-panel lines (the second half of the polylines) in the same order
/// without overlapping.
fn check_one_clock(levels: &[LevelReport], svg: &str) {
    const EPS: f64 = 1e-3;
    let mut prev_end = 0.0;
    for l in levels {
        let s = l.span.as_ref().expect("every level has its span on the run clock");
        assert!(s.start + EPS >= prev_end, "level {} starts at {} before the previous one ended at {prev_end}", l.level, s.start);
        assert!(
            s.start <= s.measured_from && s.measured_from <= s.stats.0 + EPS && s.stats.0 <= s.stats.1 && s.stats.1 <= s.end + EPS,
            "{s:?}"
        );
        assert!(!l.timeline.is_empty(), "level {}: no timeline", l.level);
        // A point is at its request's send time: one sent just before the
        // warm-up ended (about a reply's latency) may be measured.
        for &(t, _) in &l.timeline {
            assert!(t + 0.02 >= s.measured_from && t <= s.end + EPS, "level {}: point at {t} outside {s:?}", l.level);
        }
        prev_end = s.end;
    }
    let ranges = polyline_x_ranges(svg);
    assert_eq!(ranges.len(), 2 * levels.len(), "a spectrum and a timeline per level");
    let time = &ranges[levels.len()..];
    for pair in time.windows(2) {
        assert!(pair[0].1 <= pair[1].0 + 0.5, "timelines overlap or are out of order: {time:?}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrency_levels_are_drawn_on_one_clock_with_every_window() {
    let conn = serve_and_connect().await;
    let plot = temp_svg("concurrency");
    // --stability 0: two windows never agree exactly, so every level runs all 4 windows.
    let args = ["concurrency", "--levels", "1,2,4", "--window", "80ms", "--max-windows", "4", "--stability", "0", "--warmup", "100ms"];
    let (report, svg) = run(&conn, &args, &plot).await;
    assert_eq!(report.levels.len(), 3);
    check_one_clock(&report.levels, &svg);
    let first = report.levels[0].span.as_ref().unwrap();
    assert!(first.start < 0.05, "time 0 is the first request: {first:?}");
    assert!(first.measured_from >= 0.1 - 1e-3, "the warm-up comes first: {first:?}");
    for l in &report.levels {
        let s = l.span.as_ref().unwrap();
        let n = l.windows.unwrap() as usize;
        assert_eq!(s.windows.len(), n, "{s:?}");
        assert_eq!(n, 4, "level {}: --stability 0 runs every window", l.level);
        // The statistics are the last two windows; the plot has the earlier ones too.
        assert_eq!(s.stats, (s.windows[n - 3], s.windows[n - 1]));
        let earliest = l.timeline.first().unwrap().0;
        assert!(earliest < s.stats.0, "level {}: only the last two windows plotted ({earliest} >= {})", l.level, s.stats.0);
    }
    for name in ["concurrency 1", "concurrency 2", "concurrency 4", "coordinated-omission corrected latency", "warm-up"] {
        assert!(svg.contains(name), "{name:?} missing from the plot");
    }
    assert!(!svg.contains("level 1"), "levels are named by what they are");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn robot_plot_names_robots_draws_the_deadline_and_starts_at_the_first_request() {
    let conn = serve_and_connect().await;
    let plot = temp_svg("robot");
    let args = ["robot", "--robots", "1,2", "--duration", "400ms", "--warmup", "100ms", "--step-period", "5ms"];
    let (report, svg) = run(&conn, &args, &plot).await;
    assert_eq!(report.levels.len(), 2);
    check_one_clock(&report.levels, &svg);
    assert_eq!(report.levels[0].span.as_ref().unwrap().start, 0.0, "time 0 is the run's first request");
    for l in &report.levels {
        let r = l.robot.as_ref().unwrap();
        let prefetch = 4.min(r.exec_steps);
        let want = f64::from(r.horizon - r.exec_steps + prefetch) * r.step_period_ms;
        let got = l.deadline_ms.expect("robot levels carry their deadline");
        assert!((got - want).abs() < 1e-6, "deadline {got} ms, want (horizon - K + prefetch) steps = {want} ms");
    }
    for name in ["1 robot", "2 robots", "deadline ", "stroke-dasharray", "coordinated-omission corrected latency", "control clock"] {
        assert!(svg.contains(name), "{name:?} missing from the plot");
    }
    assert!(!svg.contains("level 2"), "levels are named by what they are");
}

fn bench() -> std::process::Command {
    std::process::Command::new(env!("CARGO_BIN_EXE_tacsushi-bench"))
}

#[test]
fn a_malformed_server_url_is_a_usage_error() {
    for url in ["ftp://127.0.0.1:50051", "not a url", "127.0.0.1:50051", "http://", "https://127.0.0.1:50051"] {
        let out = bench().args(["--server", url, "probe"]).env_remove("TACSUSHI_TLS_CA").output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{url}: {err}");
        let form = if url.starts_with("https://") { "needs --tls-ca" } else { "expected http://host:port" };
        assert!(err.contains("for --server") && err.contains(form) && err.contains(url), "{url}: {err}");
    }
    // From the environment too.
    let out = bench().args(["concurrency", "--levels", "1"]).env("TACSUSHI_SERVER", "grpc://x:1").output().unwrap();
    assert_eq!(out.status.code(), Some(2), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn a_refused_connection_names_the_server_command() {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let out = bench().args(["--server", &format!("http://127.0.0.1:{port}"), "probe"]).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    let want = format!("`target/release/tacsushi-server --model-dir models/generated/tiny --listen 127.0.0.1:{port}`");
    assert!(err.contains(&want), "{err}");
    assert!(!err.contains("Start it with `make demo`"), "the demo's server does not outlive it: {err}");
}
