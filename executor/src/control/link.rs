//! The network side of the executor: one task that keeps a `Session` open to
//! the policy server, forwards samples and chunk requests from the servo
//! thread, and hands chunks back. When the server goes away it reports it
//! (the servo thread holds the hand) and reconnects with backoff.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crossbeam_channel::Sender;
use tacsushi_client::proto::session_request::Message as Outbound;
use tacsushi_client::proto::session_response::Message as Inbound;
use tacsushi_client::proto::{Chunk, ChunkRequest, ModelSpec, SensorSample, SessionOpen, SessionRequest};
use tacsushi_client::{ConnectOptions, PolicyConnection};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

use crate::hand::{ActuatorMap, Joint};

/// Messages from the servo thread.
#[derive(Debug)]
pub enum ToLink {
    /// One servo tick's sensor reading; its `step_index` is the tick.
    Sample(SensorSample),
    /// Ask for a chunk conditioned on the sample of the same `step_index`.
    Request(ChunkRequest),
}

/// Messages to the servo thread.
#[derive(Debug)]
pub enum FromLink {
    /// A session is open against this spec.
    Connected {
        /// The served model's spec, already checked against this hand.
        spec: Arc<ModelSpec>,
        /// Server-assigned id of the new session.
        session_id: String,
        /// Maps the spec's actuator order to this hand's.
        map: ActuatorMap,
    },
    /// A chunk, and when it arrived.
    Chunk {
        /// The chunk as the server sent it (not yet guarded).
        chunk: Chunk,
        /// When the link thread received it, on the executor's monotonic clock.
        received: Instant,
    },
    /// The server refused a message.
    Rejected {
        /// Step index (servo tick) of the refused sample or request.
        step_index: u64,
        /// Field at fault, e.g. `"sample.joint_positions"`; a `chunk_request*`
        /// field means the chunk request itself was refused.
        field: String,
        /// What the server expected.
        message: String,
    },
    /// The session is gone; the servo thread holds until `Connected` again.
    Disconnected {
        /// Why the session was lost (connection or stream error).
        reason: String,
    },
    /// The server's spec cannot drive this hand; the run must stop.
    Fatal {
        /// Why the run cannot go on.
        reason: String,
    },
}

/// Where and how to connect.
#[derive(Debug, Clone)]
pub struct LinkConfig {
    /// Policy server URL.
    pub url: String,
    /// Connection options (timeouts, token).
    pub options: ConnectOptions,
    /// Instruction sent in `SessionOpen`.
    pub instruction: String,
    /// First wait before reconnecting; doubled after each failed try and
    /// reset once a session has been open.
    pub backoff_min: Duration,
    /// Upper bound on the reconnect wait.
    pub backoff_max: Duration,
}

/// Checks the spec against the hand: joint order and actuator names.
pub fn check_spec(spec: &ModelSpec) -> Result<ActuatorMap, String> {
    let hand: Vec<&str> = Joint::ALL.iter().map(|j| j.name()).collect();
    if spec.joint_names.iter().map(String::as_str).ne(hand.iter().copied()) {
        return Err(format!("server joint order [{}] is not this hand's [{}]", spec.joint_names.join(", "), hand.join(", ")));
    }
    let names: Vec<&str> = spec.actuators.iter().map(|a| a.name.as_str()).collect();
    ActuatorMap::from_names(&names).map_err(|e| format!("server actuators cannot drive this hand: {e}"))
}

/// Runs until `stop` is set or the servo side hangs up.
pub async fn run(config: LinkConfig, mut from_servo: mpsc::Receiver<ToLink>, to_servo: Sender<FromLink>, stop: Arc<AtomicBool>) {
    let mut backoff = config.backoff_min;
    let mut announced_down = false;
    while !stop.load(Ordering::Relaxed) {
        match session(&config, &mut from_servo, &to_servo, &stop).await {
            Outcome::Stopped => return,
            Outcome::Fatal(reason) => {
                let _ = to_servo.send(FromLink::Fatal { reason });
                return;
            }
            Outcome::Lost { reason, was_open } => {
                if was_open {
                    backoff = config.backoff_min;
                    announced_down = false;
                }
                if !announced_down {
                    tracing::warn!(%reason, "policy server unreachable; holding and reconnecting");
                    let _ = to_servo.send(FromLink::Disconnected { reason });
                    announced_down = true;
                }
            }
        }
        // Drop what the servo queued while disconnected: stale samples and requests.
        while from_servo.try_recv().is_ok() {}
        let deadline = Instant::now() + backoff;
        while Instant::now() < deadline && !stop.load(Ordering::Relaxed) {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        backoff = (backoff * 2).min(config.backoff_max);
    }
}

enum Outcome {
    Stopped,
    Fatal(String),
    Lost { reason: String, was_open: bool },
}

async fn session(config: &LinkConfig, from_servo: &mut mpsc::Receiver<ToLink>, to_servo: &Sender<FromLink>, stop: &AtomicBool) -> Outcome {
    let lost = |reason: String| Outcome::Lost { reason, was_open: false };
    let conn = match PolicyConnection::connect(&config.url, config.options.clone()).await {
        Ok(c) => c,
        Err(e) => return lost(e.to_string()),
    };
    let spec = match conn.spec().await {
        Ok(s) => s,
        Err(e) => return lost(e.to_string()),
    };
    let map = match check_spec(&spec) {
        Ok(m) => m,
        Err(reason) => return Outcome::Fatal(reason),
    };
    let (tx, rx) = mpsc::channel::<SessionRequest>(256);
    let open =
        SessionOpen { instruction: config.instruction.clone(), actuator_names: spec.actuators.iter().map(|a| a.name.clone()).collect() };
    if tx.send(SessionRequest { message: Some(Outbound::Open(open)) }).await.is_err() {
        return lost("session queue closed".into());
    }
    let mut inbound = match conn.raw().session(ReceiverStream::new(rx)).await {
        Ok(r) => r.into_inner(),
        Err(status) if status.code() == tonic::Code::InvalidArgument => {
            return Outcome::Fatal(format!("server refused the session: {}", status.message()));
        }
        Err(status) => return lost(format!("session: {status}")),
    };
    let session_id = match inbound.message().await {
        Ok(Some(r)) => match r.message {
            Some(Inbound::Ready(ready)) => ready.session_id,
            other => return lost(format!("expected SessionReady, got {other:?}")),
        },
        Ok(None) => return lost("server closed the session at open".into()),
        Err(status) if status.code() == tonic::Code::InvalidArgument => {
            return Outcome::Fatal(format!("server refused the session: {}", status.message()));
        }
        Err(status) => return lost(format!("session open: {status}")),
    };
    tracing::info!(%session_id, model = %spec.model_id, "session open");
    if to_servo.send(FromLink::Connected { spec: spec.clone(), session_id, map }).is_err() {
        return Outcome::Stopped;
    }
    let mut tick = tokio::time::interval(Duration::from_millis(50));
    loop {
        tokio::select! {
            msg = from_servo.recv() => {
                let message = match msg {
                    Some(ToLink::Sample(s)) => Outbound::Sample(s),
                    Some(ToLink::Request(r)) => Outbound::ChunkRequest(r),
                    None => return Outcome::Stopped,
                };
                if tx.send(SessionRequest { message: Some(message) }).await.is_err() {
                    return Outcome::Lost { reason: "session stream closed".into(), was_open: true };
                }
            }
            reply = inbound.message() => {
                let event = match reply {
                    Ok(Some(r)) => match r.message {
                        Some(Inbound::Chunk(chunk)) => FromLink::Chunk { chunk, received: Instant::now() },
                        Some(Inbound::Error(e)) => FromLink::Rejected { step_index: e.step_index, field: e.field, message: e.message },
                        Some(Inbound::Ready(_)) | None => continue,
                    },
                    Ok(None) => return Outcome::Lost { reason: "server ended the session".into(), was_open: true },
                    Err(status) => return Outcome::Lost { reason: format!("session: {status}"), was_open: true },
                };
                if to_servo.send(event).is_err() {
                    return Outcome::Stopped;
                }
            }
            _ = tick.tick() => {
                if stop.load(Ordering::Relaxed) {
                    return Outcome::Stopped;
                }
            }
        }
    }
}
