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
use tacsushi_tests::{CommandLog, LoggingHand, package, server_options, start_server, url, wait_serving};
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
    spawn_rollout_with(config, None, Duration::ZERO)
}

/// As [`spawn_rollout`]; `log` receives every command the driver got, with
/// when it got it, and every camera capture blocks the servo thread `stall`.
fn spawn_rollout_with(config: RunConfig, log: Option<CommandLog>, stall: Duration) -> std::thread::JoinHandle<(RunSummary, [f64; 13])> {
    std::thread::spawn(move || {
        let hand = SimHand::new(SimConfig::default()).expect("simulated hand");
        let camera = StallingCamera { inner: hand.camera(CameraView::top()), stall };
        let world = hand.world();
        let driver: Box<dyn HandDriver> = match log {
            Some(log) => Box::new(LoggingHand { inner: hand, log }),
            None => Box::new(hand),
        };
        let camera: Box<dyn Camera> = Box::new(camera);
        let summary =
            control::run(config, driver, camera, Arc::new(AtomicBool::new(false)), None).unwrap_or_else(|e| panic!("rollout failed: {e}"));
        let last = world.lock().expect("sim world").targets();
        (summary, last)
    })
}

/// As [`spawn_rollout`]; also returns the chunks executed so far, as the
/// run's progress reports them (every 250 ms), for a test to wait on.
fn spawn_rollout_counting(config: RunConfig) -> (std::thread::JoinHandle<(RunSummary, [f64; 13])>, Arc<std::sync::atomic::AtomicU64>) {
    let executed = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let seen = executed.clone();
    let handle = std::thread::spawn(move || {
        let hand = SimHand::new(SimConfig::default()).expect("simulated hand");
        let camera: Box<dyn Camera> = Box::new(hand.camera(CameraView::top()));
        let world = hand.world();
        let mut on_progress = |p: &control::Progress| seen.store(p.chunks_executed, std::sync::atomic::Ordering::SeqCst);
        let summary = control::run(config, Box::new(hand), camera, Arc::new(AtomicBool::new(false)), Some(&mut on_progress))
            .unwrap_or_else(|e| panic!("rollout failed: {e}"));
        let last = world.lock().expect("sim world").targets();
        (summary, last)
    });
    (handle, executed)
}

/// A camera whose capture blocks (a slow USB camera on the servo thread).
struct StallingCamera<C> {
    inner: C,
    stall: Duration,
}

impl<C: Camera> Camera for StallingCamera<C> {
    fn capture(
        &mut self,
        width: u32,
        height: u32,
    ) -> Result<tacsushi_executor::driver::CameraFrame, tacsushi_executor::driver::DriverError> {
        std::thread::sleep(self.stall);
        self.inner.capture(width, height)
    }
    fn name(&self) -> &str {
        self.inner.name()
    }
    /// The recorder's own handle: the stall is the servo thread's camera.
    fn try_clone(&self) -> Option<Box<dyn Camera>> {
        self.inner.try_clone()
    }
}

async fn join(handle: std::thread::JoinHandle<(RunSummary, [f64; 13])>) -> (RunSummary, [f64; 13]) {
    tokio::task::spawn_blocking(move || handle.join().expect("rollout thread panicked")).await.unwrap()
}

/// Issue #12's done-when: a 10 s episode at 30 Hz is 300 +- 1 frames on every
/// synchronized topic, none dropped or skipped (a late one is kept, its skew recorded), each frame's sources sampled
/// within a few servo periods of the frame time; and `label` sets its outcome.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_10s_episode_records_300_synchronized_frames() {
    use prost::Message as _;
    use tacsushi_executor::record::{self, pb};
    let server = start_server(server_options("tiny", workers())).await;
    wait_serving(&server).await;
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(&url(&server), Mode::Async, 10.0);
    cfg.episode_dir = Some(dir.path().join("episodes"));
    cfg.task = "rice_ball".into();
    let (s, _) = join(spawn_rollout(cfg)).await;
    server.stop().await.unwrap();
    let path = dir.path().join("episodes/episode_000001.mcap");
    assert_eq!(s.record_path.as_deref(), Some(path.to_str().unwrap()));
    // The servo thread asked for its short slice (read back), so that the
    // recorder's threads cannot delay a waking tick; a kernel before 6.12 says so.
    use tacsushi_executor::sched::Applied;
    assert!(matches!(s.servo_sched, Some(Applied::Slice { us: 100 } | Applied::SliceUnsupported)), "{:?}", s.servo_sched);
    let stats = s.recording.clone().expect("recording stats");
    assert!((299..=301).contains(&stats.frames), "{stats:?}");
    assert_eq!((stats.frames_dropped, stats.frames_skipped, stats.events_dropped), (0, 0, 0), "{stats:?}");
    eprintln!("recording: {stats:?}");
    let info = record::inspect(&path).unwrap();
    assert!(info.complete);
    // The run's motion figures are in the file too, the summary's values.
    let rs = &info.metadata[record::STATS_METADATA];
    let figure = |k: &str| rs.get(k).unwrap_or_else(|| panic!("recording_stats has no {k}: {rs:?}")).parse::<f64>().unwrap();
    let t = &s.transitions;
    assert!(t.boundary_jump_rad.count > 5, "a 10 s async run crosses many chunk boundaries: {t:?}");
    assert_eq!(figure("boundary_jump_rad_count"), t.boundary_jump_rad.count as f64);
    assert_eq!(figure("boundary_jump_rad_p50"), t.boundary_jump_rad.p50);
    assert_eq!(figure("boundary_velocity_cosine_p99"), t.boundary_velocity_cosine.p99);
    assert_eq!(figure("intra_chunk_accel_rad_max"), t.intra_chunk_accel_rad.max);
    for topic in ["/hand/joints", "/hand/tactile", "/hand/targets", "/hand/frame", "/tf", "/hand/scene", "/camera/workspace"] {
        assert_eq!(info.messages[topic], stats.frames, "{topic}: {:?}", info.messages);
    }
    let ep = &info.metadata[record::EPISODE_METADATA];
    assert_eq!((ep["task"].as_str(), ep["outcome"].as_str(), ep["policy"].as_str()), ("rice_ball", "unlabelled", s.model_hash.as_str()));
    // Frames are consecutive, on the 30 Hz grid, and their sources are fresh:
    // joints and tactile at most a few servo ticks old (generous under load).
    let bytes = std::fs::read(&path).unwrap();
    let mut skews = Vec::new();
    let mut k = 0;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if m.channel.topic != "/hand/frame" {
            continue;
        }
        let f = pb::tacsushi::SyncFrame::decode(m.data.as_ref()).unwrap();
        assert_eq!(f.frame, k);
        assert_eq!(f.time_ns, (k as f64 * 1e9 / 30.0).round() as i64, "frame {k}");
        assert_eq!(f.camera_names, ["workspace"]);
        skews.push(f.max_skew_ms);
        k += 1;
    }
    skews.sort_by(f64::total_cmp);
    let median = skews[skews.len() / 2];
    eprintln!("skew ms: median {median:.2}, max {:.2}", skews[skews.len() - 1]);
    assert!(median < 20.0, "median skew {median} ms");
    record::label(&path, record::Outcome::Success, "").unwrap();
    assert_eq!(record::inspect(&path).unwrap().metadata[record::EPISODE_METADATA]["outcome"], "success");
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
        // One synchronized frame per 1/30 s of the 3 s episode, on every frame topic.
        let frames = s.recording.as_ref().map_or(0, |r| r.frames);
        assert!((89..=91).contains(&frames), "{m}: {frames} frames: {:?}", s.recording);
        let interventions =
            s.interventions.clamp + s.interventions.rate_limit + s.interventions.collision_cut + s.interventions.command_held;
        assert_eq!(counts.get("/executor/intervention").copied().unwrap_or(0), interventions, "{m}: {counts:?}");
        for topic in ["/hand/joints", "/hand/tactile", "/hand/targets", "/hand/frame", "/tf", "/hand/scene", "/camera/workspace"] {
            assert_eq!(counts.get(topic).copied(), Some(frames), "{m}: {topic}: {counts:?}");
        }
        assert_eq!(s.record_messages, counts, "{m}: the summary reports what the file holds");
        assert_eq!(s.stopped_because, None, "{m}");
    }
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_server_makes_the_hand_hold_and_the_executor_reconnects() {
    let server = start_server(server_options("tiny", workers())).await;
    wait_serving(&server).await;
    let addr: SocketAddr = server.addr;
    let (rollout, executed) = spawn_rollout_counting(config(&url(&server), Mode::Async, 5.0));
    // Killed once two chunks have run (waited for, not a fixed 1.5 s that a
    // slow start-up could use up), so the run has chunks on both sides of the outage.
    let started = std::time::Instant::now();
    while executed.load(std::sync::atomic::Ordering::SeqCst) < 2 {
        assert!(started.elapsed() < Duration::from_secs(4), "no two chunks executed before the kill");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    server.stop().await.unwrap();
    tokio::time::sleep(Duration::from_millis(1200)).await;
    let listener = tokio::net::TcpListener::bind(addr).await.expect("rebind the same port");
    let server = tacsushi_server::start(server_options("tiny", workers()), listener).await.unwrap();
    let (s, _) = join(rollout).await;
    assert!(s.disconnects >= 1, "{s:#?}");
    assert!(s.sessions >= 2, "the executor did not reconnect: {s:#?}");
    assert!(s.stall_fraction > 0.1, "the hand should have held during the outage: {s:#?}");
    assert!(s.chunks_executed >= 3, "{s:#?}");
    // The outage (1.2 s down, plus the reconnect) counts as missed control
    // steps of 68.75 ms, for the summary and --fail-on-miss.
    assert!(s.outage_steps >= 15, "{s:#?}");
    assert!(s.missed() >= s.outage_steps, "{s:#?}");
    assert!(s.link_error.is_some(), "{s:#?}");
    assert_eq!(s.failure(), None, "a healed outage is not a failure: {s:#?}");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn async_chunks_commit_k_exec_steps_on_a_fast_server() {
    // The next chunk is asked for 4 steps early but takes over only after
    // the current one ran its 12 steps: as many chunks as sync, not more.
    let server = start_server(server_options("tiny", workers())).await;
    wait_serving(&server).await;
    let (s, _) = join(spawn_rollout(config(&url(&server), Mode::Async, 4.0))).await;
    server.stop().await.unwrap();
    assert_eq!(s.interventions.collision_cut, 0, "a cut chunk is shorter by design: {s:#?}");
    let e = s.executed_steps;
    assert!(e.chunks >= 3, "{s:#?}");
    assert_eq!((e.min, e.max), (12, 12), "every chunk executes K_exec steps: {s:#?}");
    // 4 s of 68.75 ms steps is 58 steps: at most 5 chunks of 12.
    assert!(s.chunks_executed <= 6, "{s:#?}");
    assert_eq!(s.deadline_misses, 0, "{s:#?}");
    assert!(s.delay_steps.max <= 1.0, "a fast server's chunks arrive within a step: {s:#?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_never_reachable_fails_the_run_and_bad_settings_stop_it_before_the_hand_moves() {
    // Nothing listens on port 1: the hand holds for the whole run, which fails.
    let (s, _) = join(spawn_rollout(config("http://127.0.0.1:1", Mode::Async, 1.0))).await;
    assert_eq!((s.chunks_received, s.sessions, s.stopped_because.as_deref()), (0, 0, None), "{s:#?}");
    let why = s.failure().unwrap_or_default();
    assert!(why.contains("no chunk received") && why.contains("cannot connect to http://127.0.0.1:1"), "{why}");

    // A URL without a scheme and an unwritable recording: refused before the
    // tare, so the driver is never commanded.
    let dir = tempfile::tempdir().unwrap();
    let cases = [
        (config("127.0.0.1:50051", Mode::Async, 1.0), "missing scheme; expected http://host:port"),
        (RunConfig { record: Some(dir.path().join("absent/rollout.mcap")), ..config("http://127.0.0.1:1", Mode::Async, 1.0) }, "--record"),
    ];
    for (cfg, wanted) in cases {
        let hand = SimHand::new(SimConfig::default()).expect("simulated hand");
        let camera: Box<dyn Camera> = Box::new(hand.camera(CameraView::top()));
        let log = CommandLog::default();
        let driver: Box<dyn HandDriver> = Box::new(LoggingHand { inner: hand, log: log.clone() });
        let err = match control::run(cfg, driver, camera, Arc::new(AtomicBool::new(false)), None) {
            Err(e) => e.to_string(),
            Ok(s) => panic!("{wanted}: the run started: {s:#?}"),
        };
        assert!(err.contains(wanted), "{err}");
        assert!(log.lock().unwrap().is_empty(), "{wanted}: the hand was commanded");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn non_finite_chunks_are_rejected_and_the_hand_holds() {
    // Our server withholds NaN chunks itself; the executor must not rely on
    // that, so a fake server sends them anyway.
    let spec = tacsushi_server::spec::model_spec(&package("tiny"), "cpu");
    let (url, serve) = serve_fake(SlowPolicy { poison: true, ..SlowPolicy::new(spec) }).await;
    let (s, last) = join(spawn_rollout(config(&url, Mode::Async, 1.5))).await;
    serve.abort();
    assert!(s.chunks_received >= 2, "{s:#?}");
    assert_eq!(s.interventions.rejected_chunk, s.chunks_received, "every NaN chunk is rejected: {s:#?}");
    assert_eq!(s.chunks_executed, 0, "{s:#?}");
    assert!(last.iter().all(|v| v.is_finite() && v.abs() < 1e-9), "the open hand holds where it started: {last:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_that_never_answers_cannot_keep_the_run_from_ending() {
    // The session is accepted and never answered nor ended: every await of
    // the network thread must give way to the stop at the end of the run.
    let spec = tacsushi_server::spec::model_spec(&package("tiny"), "cpu");
    let (url, serve) = serve_fake(SlowPolicy { mute: true, ..SlowPolicy::new(spec) }).await;
    let cfg = RunConfig { link_timeout: Duration::from_secs(30), ..config(&url, Mode::Async, 1.0) };
    let started = std::time::Instant::now();
    let (s, last) = tokio::time::timeout(Duration::from_secs(10), join(spawn_rollout(cfg)))
        .await
        .expect("the run did not end within 10 s of a 1 s rollout: the network thread blocked the stop");
    serve.abort();
    assert!(started.elapsed() < Duration::from_secs(5), "{:?}", started.elapsed());
    assert_eq!((s.chunks_received, s.chunks_executed), (0, 0), "{s:#?}");
    assert!(last.iter().all(|v| v.abs() < 1e-9), "the open hand holds where it started: {last:?}");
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
    /// End every session with this status at its first chunk request (what
    /// the server does with a message it cannot read).
    break_with: Option<tonic::Code>,
    /// Spec of every GetSpec and session after the first; with it set, each
    /// session ends (UNAVAILABLE, a restart) after three chunks.
    later_spec: Option<ModelSpec>,
    /// Accept sessions but never answer them, and never end them: a hung
    /// server whose connection stays up.
    mute: bool,
    spec_calls: Arc<std::sync::atomic::AtomicUsize>,
}

impl SlowPolicy {
    fn new(spec: ModelSpec) -> Self {
        Self {
            spec,
            delay: Duration::ZERO,
            declared_horizon: None,
            poison: false,
            break_with: None,
            later_spec: None,
            mute: false,
            spec_calls: Arc::default(),
        }
    }

    /// The spec of the `n`-th GetSpec call (0-based).
    fn spec_for(&self, n: usize) -> ModelSpec {
        match &self.later_spec {
            Some(later) if n > 0 => later.clone(),
            _ => self.spec.clone(),
        }
    }
}

type SessionStream = Pin<Box<dyn tokio_stream::Stream<Item = Result<SessionResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Policy for SlowPolicy {
    async fn get_spec(&self, _: Request<GetSpecRequest>) -> Result<Response<ModelSpec>, Status> {
        let n = self.spec_calls.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        Ok(Response::new(self.spec_for(n)))
    }

    async fn predict(&self, _: Request<PredictRequest>) -> Result<Response<Chunk>, Status> {
        Err(Status::unimplemented("session only"))
    }

    type SessionStream = SessionStream;

    async fn session(&self, request: Request<Streaming<SessionRequest>>) -> Result<Response<SessionStream>, Status> {
        let mut inbound = request.into_inner();
        let (tx, rx) = mpsc::channel(64);
        let this = self.clone();
        // The session runs against the spec its client last fetched.
        let session_spec = this.spec_for(this.spec_calls.load(std::sync::atomic::Ordering::SeqCst).saturating_sub(1));
        tokio::spawn(async move {
            if this.mute {
                // Read everything, answer nothing, keep the stream open.
                while let Ok(Some(_)) = inbound.message().await {}
                drop(tx);
                return;
            }
            let mut chunks = 0;
            while let Ok(Some(m)) = inbound.message().await {
                let reply = match m.message {
                    Some(In::Open(_)) => {
                        Out::Ready(SessionReady { session_id: "slow".into(), spec: Some(session_spec.clone()), ..Default::default() })
                    }
                    Some(In::ChunkRequest(_)) if this.later_spec.is_some() && chunks >= 3 => {
                        let _ = tx.send(Err(Status::unavailable("restarting"))).await;
                        break;
                    }
                    Some(In::ChunkRequest(_)) if this.break_with.is_some() => {
                        let code = this.break_with.unwrap_or(tonic::Code::Internal);
                        let _ = tx.send(Err(Status::new(code, "cannot read the message"))).await;
                        break;
                    }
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
                        chunks += 1;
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
    let (url, serve) = serve_fake(SlowPolicy { delay: Duration::from_millis(600), ..SlowPolicy::new(spec) }).await;
    let (s, _) = join(spawn_rollout(config(&url, Mode::Async, 4.0))).await;
    assert!(s.chunks_executed >= 2, "{s:#?}");
    assert!(s.deadline_misses >= 1, "{s:#?}");
    assert!(s.stall_fraction > 0.05, "the hand held while waiting: {s:#?}");
    assert!(s.latency_ms.p50 >= 600.0, "{s:#?}");
    serve.abort();

    let (s, _) = {
        let spec = tacsushi_server::spec::model_spec(&package("tiny"), "cpu");
        let (url, serve) = serve_fake(SlowPolicy { delay: Duration::from_millis(400), ..SlowPolicy::new(spec) }).await;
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
    let (url, serve) = serve_fake(SlowPolicy { declared_horizon: Some(12), ..SlowPolicy::new(spec) }).await;
    let (s, last) = join(spawn_rollout(config(&url, Mode::Sync, 1.5))).await;
    serve.abort();
    assert!(s.chunks_received >= 2, "{s:#?}");
    assert_eq!(s.chunks_executed, 0, "a chunk of the wrong horizon was executed: {s:#?}");
    assert_eq!(s.interventions.rejected_chunk, s.chunks_received, "{s:#?}");
    assert!(last.iter().all(|v| v.abs() < 1e-9), "the open hand holds where it started: {last:?}");
}

/// URDF velocity limits from the hand doc ("finger joints 2.0 rad/s, THJ5 and
/// THJ4 4 rad/s, THJ2 2, THJ1 4"; a J0 moves finger joints), in the
/// executor's actuator order FFJ0, FFJ3, FFJ4, MFJ0, MFJ3, MFJ4, RFJ0, RFJ3,
/// RFJ4, THJ1, THJ2, THJ4, THJ5.
const DOC_VELOCITY: [f64; 13] = [2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 4.0, 2.0, 4.0, 4.0];

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_servo_never_moves_the_hand_faster_than_its_velocity_limits() {
    // Every chunk request's camera capture blocks the servo thread 150 ms
    // (15 ticks); the late ticks then run back-to-back. With the rate limit
    // set to the fastest URDF velocity (4 rad/s, the most the settings allow),
    // the doc's velocities are what bind (2 rad/s on the finger actuators):
    // between any two commands the hand may move at most v * (wall time).
    let server = start_server(server_options("tiny", workers())).await;
    wait_serving(&server).await;
    let log = CommandLog::default();
    let mut cfg = config(&url(&server), Mode::Async, 3.0);
    cfg.max_rate_rad_s = tacsushi_executor::guard::fastest_velocity();
    let (s, _) = join(spawn_rollout_with(cfg, Some(log.clone()), Duration::from_millis(150))).await;
    server.stop().await.unwrap();
    assert!(s.chunks_executed >= 2, "{s:#?}");
    assert!(s.servo_overruns >= 5, "the stalls made late ticks: {s:#?}");
    let log = log.lock().unwrap();
    let mut fastest = 0.0f64;
    for pair in log.windows(2) {
        let ((t0, a), (t1, b)) = (pair[0], pair[1]);
        let dt = t1.duration_since(t0).as_secs_f64();
        for i in 0..13 {
            let moved = (b[i] - a[i]).abs();
            assert!(moved <= DOC_VELOCITY[i] * dt + 1e-9, "actuator {i} moved {moved} rad in {dt} s");
            if dt > 0.0 {
                fastest = fastest.max(moved / dt / DOC_VELOCITY[i]);
            }
        }
    }
    // The hand did move (random-weights chunks ask for far targets).
    assert!(fastest > 0.5, "the rate limit never bound: {fastest}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_model_that_computes_nan_is_held_counted_and_stops_the_run() {
    // The real server withholds NaN chunks with MessageError INTERNAL (13) on
    // "chunk_request". The executor holds, counts the refusals by code (and,
    // in sync, as deadline misses), and stops after 5 in a row.
    let server = start_server(server_options("tiny-nan", workers())).await;
    wait_serving(&server).await;
    for mode in [Mode::Sync, Mode::Async] {
        let m = mode.as_str();
        let cfg = RunConfig { max_internal_rejections: 5, ..config(&url(&server), mode, 20.0) };
        let (s, last) = join(spawn_rollout(cfg)).await;
        let why = s.stopped_because.clone().unwrap_or_default();
        assert!(why.contains("5 chunk requests in a row with INTERNAL"), "{m}: {s:#?}");
        assert!(s.duration_s < 10.0, "{m}: stopped early, not at the end: {s:#?}");
        assert_eq!(s.rejections_by_code.get("INTERNAL").copied(), Some(5), "{m}: {s:#?}");
        assert_eq!(s.server_rejections, 5, "{m}");
        assert_eq!((s.chunks_received, s.chunks_executed), (0, 0), "{m}");
        if mode == Mode::Sync {
            assert!(s.deadline_misses >= 5, "{m}: every refused sync request is a miss: {s:#?}");
        }
        assert!(last.iter().all(|v| v.is_finite() && v.abs() < 1e-9), "{m}: the open hand holds where it started: {last:?}");
    }
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_that_keeps_breaking_sessions_stops_the_run_instead_of_a_reconnect_storm() {
    let spec = tacsushi_server::spec::model_spec(&package("tiny"), "cpu");
    let (url, serve) = serve_fake(SlowPolicy { break_with: Some(tonic::Code::OutOfRange), ..SlowPolicy::new(spec) }).await;
    let mut cfg = config(&url, Mode::Async, 20.0);
    cfg.max_stream_errors = 3;
    let (s, _) = join(spawn_rollout(cfg)).await;
    serve.abort();
    let why = s.stopped_because.clone().unwrap_or_default();
    assert!(why.contains("3 sessions in a row") && why.contains("OutOfRange"), "{s:#?}");
    assert_eq!(s.sessions, 3, "{s:#?}");
    assert!(s.duration_s < 10.0, "{s:#?}");
    assert_eq!(s.chunks_executed, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_different_spec_after_reconnect_is_a_fatal_stop_naming_the_field() {
    // The first session runs three chunks, then the server "restarts" with
    // another step period (same hand, same names): the executor must not go on.
    let spec = tacsushi_server::spec::model_spec(&package("tiny"), "cpu");
    let changed = ModelSpec { step_period_s: spec.step_period_s * 2.0, ..spec.clone() };
    let (url, serve) = serve_fake(SlowPolicy { later_spec: Some(changed), ..SlowPolicy::new(spec) }).await;
    let (s, _) = join(spawn_rollout(config(&url, Mode::Async, 20.0))).await;
    serve.abort();
    let why = s.stopped_because.clone().unwrap_or_default();
    assert!(why.contains("spec changed on reconnect: step_period_s: was"), "{s:#?}");
    assert!(s.duration_s < 10.0, "{s:#?}");
    assert_eq!(s.sessions, 1, "{s:#?}");
    assert!(s.chunks_executed >= 1, "{s:#?}");
}

/// A hand whose reads time out on the calls `from..to` (0-based).
struct FlakyHand {
    inner: SimHand,
    reads: usize,
    from: usize,
    to: usize,
}

impl HandDriver for FlakyHand {
    fn read(&mut self) -> Result<tacsushi_executor::driver::SensorReading, tacsushi_executor::driver::DriverError> {
        self.reads += 1;
        if (self.from..self.to).contains(&(self.reads - 1)) {
            return Err(tacsushi_executor::driver::DriverError::Timeout {
                driver: "flaky".into(),
                what: "sensor sample",
                waited: Duration::from_millis(1),
            });
        }
        self.inner.read()
    }
    fn command(&mut self, targets: &[f64; 13]) -> Result<(), tacsushi_executor::driver::DriverError> {
        self.inner.command(targets)
    }
    fn name(&self) -> &str {
        "flaky"
    }
}

#[test]
fn transient_driver_timeouts_are_retried_a_bounded_number_of_times() {
    // No server (nothing listens on port 1): the hand just holds. 21 reads
    // go to the tare and the first reading; timeouts start well after.
    let run = |from: usize, to: usize| {
        let hand = SimHand::new(SimConfig::default()).expect("simulated hand");
        let camera: Box<dyn Camera> = Box::new(hand.camera(CameraView::top()));
        let driver: Box<dyn HandDriver> = Box::new(FlakyHand { inner: hand, reads: 0, from, to });
        let cfg = RunConfig { max_driver_timeouts: 3, ..config("http://127.0.0.1:1", Mode::Async, 1.0) };
        control::run(cfg, driver, camera, Arc::new(AtomicBool::new(false)), None).expect("the run starts")
    };
    // Three in a row: retried, holding, and the run goes on to the end.
    let s = run(40, 43);
    assert_eq!((s.driver_retries, s.stopped_because.as_deref()), (3, None), "{s:#?}");
    assert!(s.ticks >= 99, "{s:#?}");
    // A hand that stops answering: three retries, then a stop with the reason.
    let s = run(40, usize::MAX);
    assert_eq!(s.driver_retries, 3, "{s:#?}");
    let why = s.stopped_because.clone().unwrap_or_default();
    assert!(why.contains("no sensor sample"), "{s:#?}");
    assert!(s.ticks < 40, "{s:#?}");
}

/// `tacsushi-executor inspect FILE --json`: its exit status and its JSON.
fn inspect_json(path: &std::path::Path) -> (Option<i32>, serde_json::Value, String) {
    let out = std::process::Command::new(tacsushi_tests::executor_bin()).arg("inspect").arg(path).arg("--json").output().expect("inspect");
    let json =
        serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("inspect --json: {e}: {}", String::from_utf8_lossy(&out.stdout)));
    let text = std::process::Command::new(tacsushi_tests::executor_bin()).arg("inspect").arg(path).output().expect("inspect");
    (out.status.code(), json, String::from_utf8_lossy(&text.stdout).into_owned())
}

/// Copies the recording `from` to `to` message by message (and its metadata
/// records), passing each `/hand/commands` payload through `edit`; `None` drops
/// it (with every message of a topic dropped, so is its channel).
fn rewrite(from: &std::path::Path, to: &std::path::Path, mut edit: impl FnMut(&[u8]) -> Option<Vec<u8>>) {
    let bytes = std::fs::read(from).unwrap();
    let mut w = mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(to).unwrap())).unwrap();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let data = if m.channel.topic == "/hand/commands" {
            match edit(&m.data) {
                Some(d) => std::borrow::Cow::Owned(d),
                None => continue,
            }
        } else {
            m.data.clone()
        };
        w.write(&mcap::Message { data, ..m }).unwrap();
    }
    for r in mcap::read::ChunkFlattener::new(&bytes).unwrap() {
        if let mcap::records::Record::Metadata(md) = r.unwrap() {
            w.write_metadata(&md).unwrap();
        }
    }
    w.finish().unwrap();
}

/// Issue #27, item 7: a sim run's recording holds every command the hand got
/// (about servo_hz x duration) and `inspect` audits it clean; the same file with
/// one doctored step and one doctored value fails the audit naming the command
/// and the actuator; without the stream (an older recording) it still inspects.
/// The limits and the step bound are the docs' (hand-model.md, executor.md).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(clippy::approx_constant)] // 1.570796 is the doc table's FFJ3 limit, typed from it
async fn every_servo_command_is_recorded_and_inspect_audits_it() {
    use prost::Message as _;
    use tacsushi_executor::record::pb::tacsushi::CommandBlock;
    const FFJ3: (usize, f64, f64) = (1, -0.261799, 1.570796);
    const THJ4: (usize, f64) = (11, 1.221730);
    let server = start_server(server_options("tiny", workers())).await;
    wait_serving(&server).await;
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("rollout.mcap");
    let (server_url, path) = (url(&server), file.clone());
    let out = tokio::task::spawn_blocking(move || {
        std::process::Command::new(tacsushi_tests::executor_bin())
            .args(["run", "--server", &server_url, "--hand", "sim", "--duration", "3s", "--json", "--record"])
            .arg(&path)
            .output()
            .expect("run")
    })
    .await
    .expect("join");
    server.stop().await.unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    // 0, or 4 when the random model's chunks were mostly cut by the guard.
    assert!(matches!(out.status.code(), Some(0 | 4)), "run failed: {stderr}");
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).expect("run --json");
    let rec = &summary["recording"];
    assert_eq!(rec["commands_dropped"].as_u64(), Some(0), "{rec}");
    eprintln!("servo lateness with --record: {}", summary["servo_lateness_us"]);

    let (code, json, text) = inspect_json(&file);
    let audit = &json["command_audit"];
    assert_eq!(code, Some(0), "{json:#}");
    assert_eq!(audit["problems"].as_array().map(Vec::len), Some(0), "{audit:#}");
    // 3 s at the default 100 Hz, the command in force at the start and the final hold.
    let n = audit["commands"].as_u64().expect("commands");
    assert!((270..=332).contains(&n), "{n} commands for 3 s at 100 Hz: {audit:#}");
    assert_eq!(rec["commands"].as_u64(), Some(n), "{rec}");
    assert_eq!(json["metadata"]["recording_stats"]["commands"].as_str(), Some(n.to_string().as_str()));
    let hz = audit["achieved_hz"].as_f64().expect("rate");
    assert!((90.0..=110.0).contains(&hz), "{hz}");
    // The run's rates were read: at the default 1 rad/s and 100 Hz no actuator may move
    // more than 0.01 rad per command (docs/executor.md), well inside the absolute 0.05.
    assert_eq!(audit["servo_hz"].as_f64(), Some(100.0), "{audit:#}");
    assert_eq!(audit["max_rate_rad_s"].as_f64(), Some(1.0), "{audit:#}");
    assert_eq!(audit["step_bound_basis"].as_str(), Some("run"), "{audit:#}");
    assert_eq!(audit["step_bounds_rad"]["FFJ3"].as_f64(), Some(0.01), "{audit:#}");
    assert!(audit["largest_step"]["step_rad"].as_f64().expect("step") <= 0.01 + 1e-9, "{audit:#}");
    assert_eq!(audit["step_bound_rad"].as_f64(), Some(0.05));
    assert!(text.contains(&format!("  commands: {n} in ")), "{text}");
    // The frame stream is what it was: one message per frame on every frame topic.
    let frames = json["messages"]["/hand/frame"].as_u64().expect("frames");
    assert!(frames >= 85, "{json:#}");
    assert_eq!(json["messages"]["/hand/targets"].as_u64(), Some(frames));

    // Doctored: command 50's FFJ3 jumps 0.3 rad (inside its limits), command 120's
    // THJ4 is past its upper limit.
    let doctored = dir.path().join("doctored.mcap");
    rewrite(&file, &doctored, |data| {
        let mut b = CommandBlock::decode(data).expect("block");
        let first = b.first_index as usize;
        for k in first..first + b.servo_tick.len() {
            let v = &mut b.targets[(k - first) * 13..(k - first + 1) * 13];
            if k == 50 {
                v[FFJ3.0] = if v[FFJ3.0] + 0.3 <= FFJ3.2 { v[FFJ3.0] + 0.3 } else { v[FFJ3.0] - 0.3 };
                assert!(v[FFJ3.0] >= FFJ3.1);
            }
            if k == 120 {
                v[THJ4.0] = THJ4.1 + 0.08;
            }
        }
        Some(b.encode_to_vec())
    });
    let (code, json, text) = inspect_json(&doctored);
    assert_eq!(code, Some(1), "{text}");
    let problems: Vec<&str> = json["command_problems"].as_array().expect("problems").iter().filter_map(|p| p.as_str()).collect();
    let named = |needles: &[&str]| problems.iter().any(|p| needles.iter().all(|n| p.contains(n)));
    assert!(named(&["command 50 ", "FFJ3", "above the guard's per-command bound 0.010000 rad (run)"]), "{problems:#?}");
    assert!(named(&["command 120 ", "THJ4", "outside its limits [0, 1.22173]"]), "{problems:#?}");
    assert_eq!(json["command_audit"]["values_outside_limits"].as_u64(), Some(1), "{problems:#?}");
    assert!(text.contains("  problem: command 50 "), "{text}");
    assert!(text.contains("the command stream does not show the guard's limits held"), "{text}");

    // An older recording, without the stream: it inspects, and the audit says so.
    let older = dir.path().join("older.mcap");
    rewrite(&file, &older, |_| None);
    let (code, json, text) = inspect_json(&older);
    assert_eq!(code, Some(0), "{text}");
    assert_eq!(json["command_audit"]["present"].as_bool(), Some(false));
    assert!(text.contains("commands: absent"), "{text}");
}
