//! The client and the bench against a small in-test mock of the policy
//! service (the real server's tests live in the workspace `tests/` crate).
//! The mock can be told to break the contract in specific ways.

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use tacsushi_client::proto::policy_server::{Policy, PolicyServer};
use tacsushi_client::proto::session_request::Message as Req;
use tacsushi_client::proto::session_response::Message as Resp;
use tacsushi_client::proto::{
    Camera, Chunk, GetSpecRequest, MessageError, ModelSpec, PredictRequest, SessionReady, SessionRequest, SessionResponse, StageDurations,
};
use tacsushi_client::{ClientError, ConnectOptions, PayloadGenerator, PolicyConnection, SessionEvent, example_spec};
use tokio::sync::mpsc;
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::server::TcpIncoming;
use tonic::{Request, Response, Status};

#[derive(Clone, Copy, Debug, PartialEq)]
enum Fault {
    None,
    /// Predict returns one target too few.
    ShortChunk,
    /// Session chunks answer step + 1.
    WrongStep,
    /// The first session reply is a chunk.
    NoReady,
    /// Predict waits 300 ms.
    Slow,
    /// The first sample ends the session with OUT_OF_RANGE (what the server
    /// does with a message it cannot read).
    BreakOnSample,
    /// Predict sheds odd steps with RESOURCE_EXHAUSTED: steps 1, 5, 9, ..
    /// with a `retry-after-ms` hint of 2, steps 3, 7, .. without one.
    ShedOdd,
}

struct Mock {
    spec: ModelSpec,
    fault: Fault,
    token: Option<String>,
    get_spec_calls: Arc<AtomicUsize>,
}

fn small_spec() -> ModelSpec {
    let mut spec = example_spec();
    spec.cameras = vec![Camera { name: "workspace".into(), height: 24, width: 32 }];
    spec
}

fn chunk_for(spec: &ModelSpec, step_index: u64, n: usize) -> Chunk {
    Chunk {
        step_index,
        horizon: spec.horizon,
        action_dim: spec.action_dim,
        targets: (0..n).map(|i| (i % 7) as f32 * 0.1).collect(),
        model_hash: spec.model_hash.clone(),
        timings: Some(StageDurations { preprocess_us: 100, head_us: 50, total_us: 900, batch_size: 1, ..Default::default() }),
    }
}

impl Mock {
    fn check_token<T>(&self, req: &Request<T>) -> Result<(), Status> {
        let Some(token) = &self.token else {
            return Ok(());
        };
        let want = format!("Bearer {token}");
        match req.metadata().get("authorization").and_then(|v| v.to_str().ok()) {
            Some(got) if got == want => Ok(()),
            _ => Err(Status::unauthenticated("missing or wrong bearer token")),
        }
    }
}

type SessionStream = Pin<Box<dyn Stream<Item = Result<SessionResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Policy for Mock {
    async fn get_spec(&self, req: Request<GetSpecRequest>) -> Result<Response<ModelSpec>, Status> {
        self.check_token(&req)?;
        self.get_spec_calls.fetch_add(1, Ordering::SeqCst);
        Ok(Response::new(self.spec.clone()))
    }

    async fn predict(&self, req: Request<PredictRequest>) -> Result<Response<Chunk>, Status> {
        self.check_token(&req)?;
        let obs = req.into_inner().observation.ok_or_else(|| Status::invalid_argument("observation: missing"))?;
        if obs.joint_positions.len() != self.spec.joint_names.len() {
            return Err(Status::invalid_argument("observation.joint_positions: want 16 values"));
        }
        if self.fault == Fault::Slow {
            tokio::time::sleep(Duration::from_millis(300)).await;
        }
        if self.fault == Fault::ShedOdd && obs.step_index % 2 == 1 {
            let mut status = Status::resource_exhausted("expected queue wait 52.0 ms exceeds --max-queue-wait 50.0 ms; retry with backoff");
            if obs.step_index % 4 == 1 {
                status.metadata_mut().insert(tacsushi_proto::RETRY_AFTER_MS, "2".parse().unwrap());
            }
            return Err(status);
        }
        let mut n = (self.spec.horizon * self.spec.action_dim) as usize;
        if self.fault == Fault::ShortChunk {
            n -= 1;
        }
        Ok(Response::new(chunk_for(&self.spec, obs.step_index, n)))
    }

    type SessionStream = SessionStream;

    async fn session(&self, req: Request<tonic::Streaming<SessionRequest>>) -> Result<Response<Self::SessionStream>, Status> {
        self.check_token(&req)?;
        let mut inbound = req.into_inner();
        let (tx, rx) = mpsc::channel(16);
        let spec = self.spec.clone();
        let fault = self.fault;
        tokio::spawn(async move {
            let mut latest: Option<u64> = None;
            let reply = |m: Resp| Ok(SessionResponse { message: Some(m) });
            while let Ok(Some(msg)) = inbound.message().await {
                let out = match msg.message {
                    Some(Req::Open(_)) if fault == Fault::NoReady => {
                        Resp::Chunk(chunk_for(&spec, 0, (spec.horizon * spec.action_dim) as usize))
                    }
                    Some(Req::Open(_)) => {
                        Resp::Ready(SessionReady { session_id: "s-1".into(), spec: Some(spec.clone()), ..Default::default() })
                    }
                    Some(Req::Sample(_)) if fault == Fault::BreakOnSample => {
                        let _ = tx.send(Err(Status::out_of_range("session ended: a message could not be read"))).await;
                        break;
                    }
                    Some(Req::Sample(s)) => {
                        if s.joint_positions.len() != spec.joint_names.len() {
                            Resp::Error(MessageError {
                                step_index: s.step_index,
                                code: 3,
                                field: "sample.joint_positions".into(),
                                message: "want 16 values".into(),
                            })
                        } else {
                            latest = Some(s.step_index);
                            continue;
                        }
                    }
                    Some(Req::ChunkRequest(r)) if latest != Some(r.step_index) => Resp::Error(MessageError {
                        step_index: r.step_index,
                        code: 9,
                        field: "chunk_request.step_index".into(),
                        message: "must equal the latest sample's step index".into(),
                    }),
                    Some(Req::ChunkRequest(r)) => {
                        let step = if fault == Fault::WrongStep { r.step_index + 1 } else { r.step_index };
                        Resp::Chunk(chunk_for(&spec, step, (spec.horizon * spec.action_dim) as usize))
                    }
                    None => continue,
                };
                if tx.send(reply(out)).await.is_err() {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }
}

struct Served {
    url: String,
    get_spec_calls: Arc<AtomicUsize>,
}

async fn serve(fault: Fault, token: Option<&str>) -> Served {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    let get_spec_calls = Arc::new(AtomicUsize::new(0));
    let mock = Mock { spec: small_spec(), fault, token: token.map(str::to_owned), get_spec_calls: get_spec_calls.clone() };
    tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(PolicyServer::new(mock))
            .serve_with_incoming(TcpIncoming::from(listener).with_nodelay(Some(true))),
    );
    Served { url, get_spec_calls }
}

async fn connect(s: &Served) -> PolicyConnection {
    PolicyConnection::connect(&s.url, ConnectOptions::default()).await.unwrap()
}

#[tokio::test]
async fn spec_is_cached_and_predict_validates() {
    let s = serve(Fault::None, None).await;
    let conn = connect(&s).await;
    let spec = conn.spec().await.unwrap();
    let _ = conn.clone().spec().await.unwrap();
    assert_eq!(s.get_spec_calls.load(Ordering::SeqCst), 1, "spec must be cached across clones");

    let g = PayloadGenerator::new(spec.clone(), 1);
    let chunk = conn.predict(g.observation(5, 3), Some(Duration::from_secs(2))).await.unwrap();
    assert_eq!(chunk.step_index, 5);
    assert_eq!(chunk.targets.len(), 16 * 13);

    // A malformed request comes back as a typed status naming the field.
    let mut obs = g.observation(6, 1);
    obs.joint_positions.pop();
    match conn.predict(obs, None).await.unwrap_err() {
        ClientError::Status { code, message, .. } => {
            assert_eq!(code, tonic::Code::InvalidArgument);
            assert!(message.contains("observation.joint_positions"));
        }
        other => panic!("unexpected {other:?}"),
    }
}

#[tokio::test]
async fn short_chunk_is_a_protocol_error() {
    let s = serve(Fault::ShortChunk, None).await;
    let conn = connect(&s).await;
    let g = PayloadGenerator::new(conn.spec().await.unwrap(), 1);
    let err = conn.predict(g.observation(0, 1), None).await.unwrap_err();
    assert!(matches!(err, ClientError::Protocol(_)), "{err:?}");
}

#[tokio::test]
async fn predict_timeout_is_a_deadline_miss() {
    let s = serve(Fault::Slow, None).await;
    let conn = connect(&s).await;
    let g = PayloadGenerator::new(conn.spec().await.unwrap(), 1);
    let err = conn.predict(g.observation(0, 1), Some(Duration::from_millis(50))).await.unwrap_err();
    assert!(err.is_deadline_miss(), "{err:?}");
}

#[tokio::test]
async fn bearer_token_is_sent() {
    let s = serve(Fault::None, Some("t0k")).await;
    let without = connect(&s).await;
    let err = without.spec().await.unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::Unauthenticated));

    let opts = ConnectOptions { token: Some("t0k".into()), ..Default::default() };
    let with = PolicyConnection::connect(&s.url, opts).await.unwrap();
    with.spec().await.unwrap();
}

#[tokio::test]
async fn session_round_trip_rejections_and_order() {
    let s = serve(Fault::None, None).await;
    let conn = connect(&s).await;
    let spec = conn.spec().await.unwrap();
    let g = PayloadGenerator::new(spec.clone(), 2);
    let mut session = conn.open_session(g.instruction(), g.actuator_names()).await.unwrap();
    assert_eq!(session.session_id(), "s-1");
    assert_eq!(session.spec().horizon, spec.horizon);

    for step in 0..7 {
        session.send_sample(g.sensor_sample(step)).await.unwrap();
    }
    let chunk = session.chunk(g.chunk_request(6)).await.unwrap();
    assert_eq!(chunk.step_index, 6);

    // A request for a step that is not the latest sample's is refused; the session goes on.
    match session.chunk(g.chunk_request(3)).await.unwrap_err() {
        ClientError::Rejected { field, code, .. } => {
            assert_eq!(field, "chunk_request.step_index");
            assert_eq!(code, 9);
        }
        other => panic!("unexpected {other:?}"),
    }

    // A bad sample's error does not answer the next chunk request; it is kept as an event.
    let mut bad = g.sensor_sample(7);
    bad.joint_positions.truncate(3);
    session.send_sample(bad).await.unwrap();
    session.send_sample(g.sensor_sample(8)).await.unwrap();
    let chunk = session.chunk(g.chunk_request(8)).await.unwrap();
    assert_eq!(chunk.step_index, 8);
    match session.next_event().await.unwrap() {
        Some(SessionEvent::Error(e)) => assert_eq!(e.field, "sample.joint_positions"),
        other => panic!("unexpected {other:?}"),
    }

    // Pipelined requests come back in order through next_event.
    session.send_sample(g.sensor_sample(9)).await.unwrap();
    session.request_chunk(g.chunk_request(9)).await.unwrap();
    session.send_sample(g.sensor_sample(10)).await.unwrap();
    session.request_chunk(g.chunk_request(10)).await.unwrap();
    assert_eq!(session.outstanding(), 2);
    for want in [9, 10] {
        match session.next_event().await.unwrap() {
            Some(SessionEvent::Chunk(c)) => assert_eq!(c.step_index, want),
            other => panic!("unexpected {other:?}"),
        }
    }
    assert_eq!(session.outstanding(), 0);

    // Samples from another task through a SampleSender.
    let sender = session.sample_sender().unwrap();
    let g2 = g.clone();
    tokio::spawn(async move { sender.send(g2.sensor_sample(11)).await }).await.unwrap().unwrap();
    assert_eq!(session.chunk(g.chunk_request(11)).await.unwrap().step_index, 11);

    let leftover = tokio::time::timeout(Duration::from_secs(5), session.close()).await.unwrap().unwrap();
    assert!(leftover.is_empty(), "{leftover:?}");
}

#[tokio::test]
async fn wrong_step_in_session_is_a_protocol_error() {
    let s = serve(Fault::WrongStep, None).await;
    let conn = connect(&s).await;
    let g = PayloadGenerator::new(conn.spec().await.unwrap(), 3);
    let mut session = conn.open_session(g.instruction(), g.actuator_names()).await.unwrap();
    session.send_sample(g.sensor_sample(0)).await.unwrap();
    let err = session.chunk(g.chunk_request(0)).await.unwrap_err();
    assert!(matches!(err, ClientError::Protocol(ref m) if m.contains("in order")), "{err:?}");
}

#[tokio::test]
async fn a_session_the_server_ended_reports_its_status_not_just_closed() {
    let s = serve(Fault::BreakOnSample, None).await;
    let conn = connect(&s).await;
    let g = PayloadGenerator::new(conn.spec().await.unwrap(), 3);
    let mut session = conn.open_session(g.instruction(), g.actuator_names()).await.unwrap();
    session.send_sample(g.sensor_sample(0)).await.unwrap();
    // Requests may still be queued until the closed stream is noticed; the
    // first one refused must carry the server's status.
    let mut refused = None;
    for step in 0..200 {
        match session.request_chunk(g.chunk_request(step)).await {
            Ok(()) => tokio::time::sleep(std::time::Duration::from_millis(5)).await,
            Err(e) => {
                refused = Some(e);
                break;
            }
        }
    }
    let err = refused.expect("the ended session kept accepting chunk requests for 1 s");
    assert!(
        matches!(err, ClientError::Status { code: tonic::Code::OutOfRange, ref message, .. } if message.contains("could not be read")),
        "{err:?}"
    );
}

#[tokio::test]
async fn missing_ready_is_a_protocol_error() {
    let s = serve(Fault::NoReady, None).await;
    let conn = connect(&s).await;
    let g = PayloadGenerator::new(conn.spec().await.unwrap(), 3);
    let err = conn.open_session(g.instruction(), g.actuator_names()).await.unwrap_err();
    assert!(matches!(err, ClientError::Protocol(_)), "{err:?}");
}

// ---- the bench binary ----

fn bench() -> std::process::Command {
    std::process::Command::new(env!("CARGO_BIN_EXE_tacsushi-bench"))
}

#[tokio::test]
async fn bench_probe_json_ok() {
    let s = serve(Fault::None, None).await;
    let out = tokio::task::spawn_blocking(move || {
        bench().args(["--server", &s.url, "probe", "--predicts", "3", "--chunks", "4", "--json", "--jpeg"]).output().unwrap()
    })
    .await
    .unwrap();
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["ok"], true);
    assert_eq!(v["predict"]["ok"], 3);
    assert_eq!(v["session"]["ok"], 4);
    assert_eq!(v["session"]["samples_sent"], 28);
    assert_eq!(v["session"]["session_id"], "s-1");
    assert_eq!(v["spec"]["action_dim"], 13);
    assert_eq!(v["predict"]["server_us"]["total"], 900);
    assert!(v["predict"]["rtt_ms"]["p50"].as_f64().unwrap() > 0.0);
    assert_eq!(v["first_chunk"]["rows"][0].as_array().unwrap().len(), 13);
}

#[tokio::test]
async fn bench_probe_human_and_step_mismatch() {
    let good = serve(Fault::None, None).await;
    let bad = serve(Fault::WrongStep, None).await;
    let (ok, mismatch) = tokio::task::spawn_blocking(move || {
        let ok = bench().args(["--server", &good.url, "probe", "--predicts", "2", "--chunks", "2"]).output().unwrap();
        let mismatch = bench().args(["--server", &bad.url, "probe", "--predicts", "1", "--chunks", "2"]).output().unwrap();
        (ok, mismatch)
    })
    .await
    .unwrap();
    let text = String::from_utf8_lossy(&ok.stdout);
    eprintln!("{text}");
    assert!(ok.status.success(), "{text}\n{}", String::from_utf8_lossy(&ok.stderr));
    assert!(text.contains("FFJ0") && text.contains("p50 ms") && text.contains("result      ok"), "{text}");

    // Connected, then a reply broke the contract: a call failed during the run.
    assert_eq!(mismatch.status.code(), Some(3));
    let err = String::from_utf8_lossy(&mismatch.stderr);
    eprintln!("{err}");
    assert!(err.contains("step"), "{err}");
}

#[test]
fn bench_connection_failure_is_one_clear_line() {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let url = format!("http://127.0.0.1:{port}");
    let out = bench().args(["--server", &url, "probe"]).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains(&url) && err.contains("make demo") && err.contains("tacsushi-server"), "{err}");
}

#[test]
fn bench_usage_error_exits_2() {
    let out = bench().args(["probe", "--predicts", "many"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
}

/// The load modes run on a one-thread runtime by default (as the executor's
/// servo link does) and on a multi-thread one with `--client-threads N`; both
/// drive the same closed loop. Zero threads is a usage error naming the flag.
#[tokio::test]
async fn bench_runs_on_one_client_thread_or_several() {
    let s = serve(Fault::None, None).await;
    let outs = tokio::task::spawn_blocking(move || {
        ["1", "3"].map(|threads| {
            let args = ["--server", &s.url, "--client-threads", threads, "concurrency", "--levels", "2"];
            (threads, bench().args(args).args(["--window", "200ms", "--warmup", "0s", "--json", "--quiet"]).output().unwrap())
        })
    })
    .await
    .unwrap();
    for (threads, out) in outs {
        assert!(out.status.success(), "--client-threads {threads}: {}", String::from_utf8_lossy(&out.stderr));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let level = &v["levels"][0];
        assert!(level["ok"].as_u64().unwrap() > 0, "--client-threads {threads}: {level}");
        assert_eq!(level["errors"], 0, "--client-threads {threads}: {level}");
    }
    let out = bench().args(["--client-threads", "0", "concurrency"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--client-threads"), "{err}");
}

/// A closed-loop client whose request was shed waits before its next one
/// (the default, `--on-shed backoff`): every shed is followed by a wait, on
/// the server's `retry-after-ms` hint when the refusal carries one, else on
/// the exponential schedule. `--on-shed retry` (or its environment variable)
/// resends at once: the same sheds, no waits. Counts only, no timing.
#[tokio::test]
async fn a_shed_is_followed_by_a_wait_on_the_servers_hint() {
    let s = serve(Fault::ShedOdd, None).await;
    let url = s.url.clone();
    let outs = tokio::task::spawn_blocking(move || {
        let run = |extra: &[&str], env: Option<&str>| {
            let mut cmd = bench();
            cmd.args(["--server", &url, "concurrency", "--levels", "1", "--window", "200ms", "--warmup", "0s", "--json", "--quiet"]);
            cmd.args(extra).env_remove("TACSUSHI_BENCH_ON_SHED");
            if let Some(v) = env {
                cmd.env("TACSUSHI_BENCH_ON_SHED", v);
            }
            cmd.output().unwrap()
        };
        [run(&[], None), run(&["--on-shed", "retry"], None), run(&[], Some("retry"))]
    })
    .await
    .unwrap();
    let levels: Vec<serde_json::Value> = outs
        .iter()
        .map(|out| {
            assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
            let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
            v["levels"][0].clone()
        })
        .collect();
    let n = |l: &serde_json::Value, k: &str| l[k].as_u64().unwrap_or(0);
    let backoff = &levels[0];
    // One client alternates: each shed is followed by one wait (a shed at the
    // end of a window may wait in the next one, or end the level).
    assert!(n(backoff, "shed") >= 2 && n(backoff, "ok") >= 2, "{backoff}");
    assert!(n(backoff, "backoffs").abs_diff(n(backoff, "shed")) <= 2, "a wait per shed: {backoff}");
    let hinted = n(backoff, "backoffs_hinted");
    assert!(hinted > 0 && hinted < n(backoff, "backoffs"), "hinted and not: {backoff}");
    assert!(backoff["backoff_ms"].as_f64().unwrap() > 0.0, "{backoff}");
    for retry in &levels[1..] {
        assert!(n(retry, "shed") >= 2, "{retry}");
        assert!(retry.get("backoffs").is_none() && retry.get("backoff_ms").is_none(), "no waits: {retry}");
    }
}

/// Robot mode's chunk-transition figures against the mock's known chunk
/// (`chunk_for`: target `i` of the flat chunk is `(i % 7) * 0.1`, every
/// chunk the same). A sync robot waits for each chunk and executes its steps
/// 0..12 (K_exec 12), so every boundary goes from row 11 to row 0 of the
/// same table: the jump and the cosine are worked out here from that
/// definition, not from the bench's code.
#[tokio::test]
async fn robot_mode_reports_the_boundary_jump_of_a_known_chunk() {
    let s = serve(Fault::None, None).await;
    let out = tokio::task::spawn_blocking(move || {
        let args = ["--server", &s.url, "robot", "--robots", "1", "--mode", "sync", "--sync-deadline", "2s"];
        bench()
            .args(args)
            .args(["--step-period", "10ms", "--duration", "2s", "--warmup", "100ms", "--json", "--quiet"])
            .output()
            .unwrap()
    })
    .await
    .unwrap();
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let t = &v["levels"][0]["robot"]["transitions"];
    let row = |k: usize| -> Vec<f64> { (0..13).map(|a| f64::from(((13 * k + a) % 7) as f32 * 0.1)).collect() };
    let (r10, r11, r0) = (row(10), row(11), row(0));
    let jump = r0.iter().zip(&r11).map(|(a, b)| (a - b).powi(2)).sum::<f64>().sqrt();
    let before: Vec<f64> = r11.iter().zip(&r10).map(|(a, b)| a - b).collect();
    let after: Vec<f64> = r0.iter().zip(&r11).map(|(a, b)| a - b).collect();
    let norm = |x: &[f64]| x.iter().map(|v| v * v).sum::<f64>().sqrt();
    let cosine = before.iter().zip(&after).map(|(a, b)| a * b).sum::<f64>() / (norm(&before) * norm(&after));
    assert!(t["boundary_jump_rad"]["count"].as_u64().unwrap() >= 2, "{t}");
    for stat in ["p50", "p99", "max"] {
        let got = t["boundary_jump_rad"][stat].as_f64().unwrap();
        assert!((got - jump).abs() < 1e-9, "jump {stat}: {got} want {jump}: {t}");
    }
    let got = t["boundary_velocity_cosine"]["p50"].as_f64().unwrap();
    assert!((got - cosine).abs() < 1e-9, "cosine: {got} want {cosine}: {t}");
    assert!(t["intra_chunk_accel_rad"]["count"].as_u64().unwrap() >= 2, "{t}");
}
