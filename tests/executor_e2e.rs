//! The executor end to end on 127.0.0.1:0: policy server (tiny package), the
//! executor's control loop, the simulated hand, and the MCAP recording; then
//! the faults a robot meets: a server that dies, one that answers NaN, one
//! that is too slow.

use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use tacsushi_executor::control::{self, Mode, RunConfig, RunSummary};
use tacsushi_executor::driver::{Camera, HandDriver};
use tacsushi_executor::sim::{CameraView, SimConfig, SimHand};
use tacsushi_model::WorkerConfig;
use tacsushi_proto::v1::policy_server::{Policy, PolicyServer};
use tacsushi_proto::v1::session_request::Message as In;
use tacsushi_proto::v1::session_response::Message as Out;
use tacsushi_proto::v1::{Chunk, GetSpecRequest, ModelSpec, PredictRequest, SessionReady, SessionRequest, SessionResponse, StageDurations};
use tacsushi_tests::{package, server_options, start_server, url, wait_serving};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

fn workers() -> WorkerConfig {
    WorkerConfig { workers: 1, max_batch: 8, queue_capacity: 64, ..WorkerConfig::default() }
}

fn config(server: &str, mode: Mode, seconds: f64) -> RunConfig {
    RunConfig {
        server: server.to_owned(),
        mode,
        duration: Duration::from_secs_f64(seconds),
        backoff_min: Duration::from_millis(50),
        backoff_max: Duration::from_millis(200),
        ..RunConfig::default()
    }
}

/// Runs a rollout on a fresh simulated hand in its own thread (the control
/// loop blocks); returns the summary and the hand's final actuator command.
fn spawn_rollout(config: RunConfig) -> std::thread::JoinHandle<(RunSummary, [f64; 13])> {
    std::thread::spawn(move || {
        let hand = SimHand::new(SimConfig::default()).expect("simulated hand");
        let camera = hand.camera(CameraView::top());
        let world = hand.world();
        let driver: Box<dyn HandDriver> = Box::new(hand);
        let camera: Box<dyn Camera> = Box::new(camera);
        let summary =
            control::run(config, driver, camera, Arc::new(AtomicBool::new(false)), None).unwrap_or_else(|e| panic!("rollout failed: {e}"));
        let last = world.lock().expect("sim world").targets();
        (summary, last)
    })
}

async fn join(handle: std::thread::JoinHandle<(RunSummary, [f64; 13])>) -> (RunSummary, [f64; 13]) {
    tokio::task::spawn_blocking(move || handle.join().expect("rollout thread panicked")).await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rollouts_in_both_modes_execute_chunks_and_record_them() {
    let server = start_server(server_options("tiny", workers())).await;
    wait_serving(&server).await;
    let dir = tempfile::tempdir().unwrap();
    for mode in [Mode::Sync, Mode::Async] {
        let path = dir.path().join(format!("{}.mcap", mode.as_str()));
        let mut cfg = config(&url(&server), mode, 3.0);
        cfg.record = Some(path.clone());
        let (s, _) = join(spawn_rollout(cfg)).await;
        let m = mode.as_str();
        assert_eq!(s.mode, m);
        assert_eq!(s.model_hash, package("tiny").hash(), "{m}");
        assert!(s.chunks_executed >= 2, "{m}: only {} chunks executed: {s:#?}", s.chunks_executed);
        // Every chunk answered the step index it was asked for.
        assert_eq!(s.chunks_stale, 0, "{m}");
        assert_eq!(s.server_rejections, 0, "{m}");
        assert_eq!(s.interventions.rejected_chunk, 0, "{m}");
        assert!(s.chunks_received <= s.chunks_requested, "{m}");
        // The first step of a random-weights chunk is far from the resting hand.
        assert!(s.interventions.rate_limit > 0, "{m}: the guard never rate-limited: {s:#?}");
        if mode == Mode::Sync {
            assert_eq!(s.delay_steps.max, 0.0, "sync chunks start at their first step");
        }
        let counts = tacsushi_executor::record::read_counts(&path).unwrap();
        assert_eq!(counts.get("/policy/chunk").copied(), Some(s.chunks_received), "{m}: {counts:?}");
        assert_eq!(counts.get("/camera/workspace").copied(), Some(s.chunks_requested), "{m}: {counts:?}");
        let interventions = s.interventions.clamp + s.interventions.rate_limit + s.interventions.collision_cut;
        assert_eq!(counts.get("/executor/intervention").copied().unwrap_or(0), interventions, "{m}: {counts:?}");
        for topic in ["/hand/joints", "/hand/tactile", "/executor/target"] {
            let n = counts.get(topic).copied().unwrap_or(0);
            assert!(n > 0 && n <= s.ticks, "{m}: {topic} has {n} messages for {} ticks", s.ticks);
        }
        assert_eq!(s.record_messages, counts, "{m}: the summary reports what the file holds");
    }
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_server_makes_the_hand_hold_and_the_executor_reconnects() {
    let server = start_server(server_options("tiny", workers())).await;
    wait_serving(&server).await;
    let addr: SocketAddr = server.addr;
    let rollout = spawn_rollout(config(&url(&server), Mode::Async, 5.0));
    tokio::time::sleep(Duration::from_millis(1500)).await;
    server.stop().await.unwrap();
    tokio::time::sleep(Duration::from_millis(1200)).await;
    let listener = tokio::net::TcpListener::bind(addr).await.expect("rebind the same port");
    let server = tacsushi_server::start(server_options("tiny", workers()), listener).await.unwrap();
    let (s, _) = join(rollout).await;
    assert!(s.disconnects >= 1, "{s:#?}");
    assert!(s.sessions >= 2, "the executor did not reconnect: {s:#?}");
    assert!(s.stall_fraction > 0.1, "the hand should have held during the outage: {s:#?}");
    assert!(s.chunks_executed >= 3, "{s:#?}");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn non_finite_chunks_are_rejected_and_the_hand_holds() {
    // Our server withholds NaN chunks itself; the executor must not rely on
    // that, so a fake server sends them anyway.
    let spec = tacsushi_server::spec::model_spec(&package("tiny"), "cpu");
    let (url, serve) = serve_fake(SlowPolicy { spec, delay: Duration::ZERO, declared_horizon: None, poison: true }).await;
    let (s, last) = join(spawn_rollout(config(&url, Mode::Async, 1.5))).await;
    serve.abort();
    assert!(s.chunks_received >= 2, "{s:#?}");
    assert_eq!(s.interventions.rejected_chunk, s.chunks_received, "every NaN chunk is rejected: {s:#?}");
    assert_eq!(s.chunks_executed, 0, "{s:#?}");
    assert!(last.iter().all(|v| v.is_finite() && v.abs() < 1e-9), "the open hand holds where it started: {last:?}");
}

/// Serves `policy` on 127.0.0.1:0; returns its URL and the server task.
async fn serve_fake(policy: SlowPolicy) -> (String, tokio::task::JoinHandle<Result<(), tonic::transport::Error>>) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let serve = tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(PolicyServer::new(policy))
            .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)),
    );
    (format!("http://{addr}"), serve)
}

/// A policy server that answers every chunk request late, and with
/// `declared_horizon` set, with a chunk of that many steps instead of the
/// spec's (well-formed in itself, wrong for the contract); with `poison`,
/// every target is NaN.
#[derive(Clone)]
struct SlowPolicy {
    spec: ModelSpec,
    delay: Duration,
    declared_horizon: Option<u32>,
    poison: bool,
}

type SessionStream = Pin<Box<dyn tokio_stream::Stream<Item = Result<SessionResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Policy for SlowPolicy {
    async fn get_spec(&self, _: Request<GetSpecRequest>) -> Result<Response<ModelSpec>, Status> {
        Ok(Response::new(self.spec.clone()))
    }

    async fn predict(&self, _: Request<PredictRequest>) -> Result<Response<Chunk>, Status> {
        Err(Status::unimplemented("session only"))
    }

    type SessionStream = SessionStream;

    async fn session(&self, request: Request<Streaming<SessionRequest>>) -> Result<Response<SessionStream>, Status> {
        let mut inbound = request.into_inner();
        let (tx, rx) = mpsc::channel(64);
        let this = self.clone();
        tokio::spawn(async move {
            while let Ok(Some(m)) = inbound.message().await {
                let reply = match m.message {
                    Some(In::Open(_)) => Out::Ready(SessionReady { session_id: "slow".into(), spec: Some(this.spec.clone()) }),
                    Some(In::ChunkRequest(r)) => {
                        tokio::time::sleep(this.delay).await;
                        // A chunk at the middle of every range: valid, just late.
                        let row: Vec<f32> = this
                            .spec
                            .actuators
                            .iter()
                            .map(|a| if this.poison { f32::NAN } else { (0.5 * (a.lower + a.upper)) as f32 * 0.1 })
                            .collect();
                        let horizon = this.declared_horizon.unwrap_or(this.spec.horizon);
                        Out::Chunk(Chunk {
                            step_index: r.step_index,
                            horizon,
                            action_dim: this.spec.action_dim,
                            targets: row.iter().copied().cycle().take(row.len() * horizon as usize).collect(),
                            model_hash: this.spec.model_hash.clone(),
                            timings: Some(StageDurations::default()),
                        })
                    }
                    _ => continue,
                };
                if tx.send(Ok(SessionResponse { message: Some(reply) })).await.is_err() {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_server_produces_counted_deadline_misses_with_the_hand_holding() {
    let spec = tacsushi_server::spec::model_spec(&package("tiny"), "cpu");
    // 12 steps of 68.75 ms with a 4-step prefetch leave 275 ms; answer in 600 ms.
    let (url, serve) = serve_fake(SlowPolicy { spec, delay: Duration::from_millis(600), declared_horizon: None, poison: false }).await;
    let (s, _) = join(spawn_rollout(config(&url, Mode::Async, 4.0))).await;
    assert!(s.chunks_executed >= 2, "{s:#?}");
    assert!(s.deadline_misses >= 1, "{s:#?}");
    assert!(s.stall_fraction > 0.05, "the hand held while waiting: {s:#?}");
    assert!(s.latency_ms.p50 >= 600.0, "{s:#?}");
    serve.abort();

    let (s, _) = {
        let spec = tacsushi_server::spec::model_spec(&package("tiny"), "cpu");
        let (url, serve) = serve_fake(SlowPolicy { spec, delay: Duration::from_millis(400), declared_horizon: None, poison: false }).await;
        let out = join(spawn_rollout(config(&url, Mode::Sync, 3.0))).await;
        serve.abort();
        out
    };
    assert!(s.deadline_misses >= 1, "sync requests past the 275 ms deadline are misses: {s:#?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_chunk_whose_horizon_differs_from_the_spec_is_rejected_whole() {
    // 12 steps of 13 targets: consistent in itself and exactly the 12 steps a
    // sync executor runs, but the spec promised 16. Nothing may execute.
    let spec = tacsushi_server::spec::model_spec(&package("tiny"), "cpu");
    let (url, serve) = serve_fake(SlowPolicy { spec, delay: Duration::ZERO, declared_horizon: Some(12), poison: false }).await;
    let (s, last) = join(spawn_rollout(config(&url, Mode::Sync, 1.5))).await;
    serve.abort();
    assert!(s.chunks_received >= 2, "{s:#?}");
    assert_eq!(s.chunks_executed, 0, "a chunk of the wrong horizon was executed: {s:#?}");
    assert_eq!(s.interventions.rejected_chunk, s.chunks_received, "{s:#?}");
    assert!(last.iter().all(|v| v.abs() < 1e-9), "the open hand holds where it started: {last:?}");
}
