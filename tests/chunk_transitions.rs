//! `--chunk-transition` on the simulated hand against a synthetic policy
//! whose right answer is known: every chunk is the same smooth sinusoid on
//! the three finger flexions (FFJ0, MFJ0, RFJ0), its phase following the
//! chunk's step index, `x(k) = 0.4 + 0.05 sin(2 pi k / 48)`, so a chunk
//! starts again from its step 0 where the last one left off. The runs
//! execute 8 steps of each chunk (`--exec-steps 8`: the old chunk's unrun
//! tail is then 8 steps long, so `blend` overlaps even when a loaded host
//! answers late). In sync mode every chunk executes its steps 0..8, so each
//! boundary goes from `x(7)` to `x(0)`: with `none` the jump is
//! `sqrt(3) * |x(7) - x(0)|`, worked out here from that definition. `blend`
//! and `ramp` must jump less, and `ramp` by exactly `1 - W_0` of it (the
//! hand waited for the chunk, so it is at rest at `x(7)`; `W_0` the first
//! ramp weight). Every command still passes the guard.

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use tacsushi_executor::control::{self, Mode, RunConfig, RunSummary, TransitionRule, chunk_transition};
use tacsushi_executor::driver::Camera;
use tacsushi_executor::sim::{CameraView, SimConfig, SimHand};
use tacsushi_proto::v1::policy_server::{Policy, PolicyServer};
use tacsushi_proto::v1::session_request::Message as In;
use tacsushi_proto::v1::session_response::Message as Out;
use tacsushi_proto::v1::{Chunk, GetSpecRequest, ModelSpec, PredictRequest, SessionReady, SessionRequest, SessionResponse, StageDurations};
use tacsushi_tests::package;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

const CENTRE: f64 = 0.4;
const AMPLITUDE: f64 = 0.05;
const PERIOD_STEPS: f64 = 48.0;
const FLEXIONS: [&str; 3] = ["FFJ0", "MFJ0", "RFJ0"];
/// Steps of each chunk the runs execute.
const EXEC_STEPS: usize = 8;
/// `ramp`'s length: it ends inside the executed steps, so each chunk's last
/// executed target is the model's own.
const RAMP_STEPS: usize = 4;
/// Its first weight, `c (e^c - 1) / (e - 1)` with `c = 4 / 5`, worked out apart.
const RAMP_W0: f64 = 0.570_589_018_958;

/// The synthetic policy's target of a flexion at chunk step `k`, as the
/// wire carries it (f32).
fn x(k: usize) -> f32 {
    (CENTRE + AMPLITUDE * (2.0 * std::f64::consts::PI * k as f64 / PERIOD_STEPS).sin()) as f32
}

/// Serves the synthetic chunk for every request, on the tiny package's spec.
#[derive(Clone)]
struct Sinusoid {
    spec: ModelSpec,
}

impl Sinusoid {
    fn chunk(&self, step_index: u64) -> Chunk {
        let horizon = self.spec.horizon as usize;
        let targets = (0..horizon)
            .flat_map(|k| self.spec.actuators.iter().map(move |a| if FLEXIONS.contains(&a.name.as_str()) { x(k) } else { 0.0 }))
            .collect();
        Chunk {
            step_index,
            horizon: self.spec.horizon,
            action_dim: self.spec.action_dim,
            targets,
            model_hash: self.spec.model_hash.clone(),
            timings: Some(StageDurations::default()),
        }
    }
}

type SessionStream = Pin<Box<dyn tokio_stream::Stream<Item = Result<SessionResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Policy for Sinusoid {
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
                    Some(In::Open(_)) => {
                        Out::Ready(SessionReady { session_id: "sinusoid".into(), spec: Some(this.spec.clone()), ..Default::default() })
                    }
                    Some(In::ChunkRequest(r)) => Out::Chunk(this.chunk(r.step_index)),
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

async fn serve(policy: Sinusoid) -> String {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(PolicyServer::new(policy))
            .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)),
    );
    format!("http://{addr}")
}

/// A sync rollout of `seconds` on a fresh simulated hand with `rule`.
fn rollout(server: String, rule: TransitionRule, seconds: f64) -> std::thread::JoinHandle<RunSummary> {
    std::thread::spawn(move || {
        let config = RunConfig {
            server,
            mode: Mode::Sync,
            duration: Duration::from_secs_f64(seconds),
            chunk_transition: rule,
            exec_steps: Some(EXEC_STEPS),
            ramp_steps: RAMP_STEPS,
            // A loaded test host must not turn a slow answer into a miss.
            sync_deadline: Duration::from_secs(2),
            ..RunConfig::default()
        };
        let hand = SimHand::new(SimConfig::default()).expect("simulated hand");
        let camera: Box<dyn Camera> = Box::new(hand.camera(CameraView::top()));
        control::run(config, Box::new(hand), camera, Arc::new(AtomicBool::new(false)), None)
            .unwrap_or_else(|e| panic!("{rule:?} rollout failed: {e}"))
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn none_jumps_by_the_policys_own_gap_and_blend_and_ramp_jump_less() {
    let spec = tacsushi_server::spec::model_spec(&package("tiny"), "cpu");
    assert_eq!((spec.horizon, spec.default_exec_steps), (16, 12), "the test's arithmetic assumes 12 of 16 steps");
    let url = serve(Sinusoid { spec }).await;
    // Each chunk takes 8 steps of 68.75 ms plus the wait: 4.5 s is 5 or more boundaries.
    let rules = [TransitionRule::None, TransitionRule::Blend, TransitionRule::Ramp];
    let handles: Vec<_> = rules.iter().map(|&rule| rollout(url.clone(), rule, 4.5)).collect();
    let mut summaries = Vec::new();
    for h in handles {
        summaries.push(tokio::task::spawn_blocking(move || h.join().expect("rollout thread")).await.unwrap());
    }
    let want_none = 3f64.sqrt() * (f64::from(x(EXEC_STEPS - 1)) - f64::from(x(0))).abs();
    for (rule, s) in rules.iter().zip(&summaries) {
        let t = &s.transitions;
        eprintln!("{rule:?}: {t:?}, interventions {:?}", s.interventions);
        assert!(t.boundary_jump_rad.count >= 3, "{rule:?}: too few boundaries: {s:#?}");
        assert_eq!(s.failure(), None, "{rule:?}: {s:#?}");
        assert_eq!((s.interventions.collision_cut, s.interventions.rejected_chunk), (0, 0), "{rule:?}: {:?}", s.interventions);
    }
    let [none, blend, ramp] = [0, 1, 2].map(|i| summaries[i].transitions.boundary_jump_rad);
    // Every boundary of `none` is the policy's own gap (the guard's rate limit,
    // 0.069 rad per step at 1 rad/s, is above the 0.05 rad the gap asks of each flexion).
    for (stat, v) in [("p50", none.p50), ("p99", none.p99), ("max", none.max)] {
        assert!((v - want_none).abs() < 1e-6, "none: jump {stat} {v}, want {want_none}: {none:?}");
    }
    // Blend: 0.3 of the old chunk's step 8 or 9 (about x(7)) and 0.7 of x(0):
    // about 0.7 of the gap, never more.
    assert!(blend.max < 0.8 * want_none && blend.p50 > 0.5 * want_none, "blend {blend:?} vs none {want_none}");
    // Ramp from rest: exactly (1 - W_0) of the gap.
    let want_ramp = (1.0 - RAMP_W0) * want_none;
    assert!((ramp.p50 - want_ramp).abs() < 1e-5 && (ramp.max - want_ramp).abs() < 1e-5, "ramp {ramp:?}, want {want_ramp}");
    assert_eq!(summaries[1].chunk_transition, control::ChunkTransition::Blend { old_weight: chunk_transition::DEFAULT_BLEND_WEIGHT });
}
