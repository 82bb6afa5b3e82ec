//! One `Session` stream: the executor's path. The server keeps the causal
//! tactile history and the latest joints; chunk requests use them with the
//! images attached to the request. Replies leave in message order, while the
//! reader keeps ingesting samples during inference.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use tacsushi_model::{InputError, Instruction, Pending};
use tacsushi_proto::v1::session_request::Message as In;
use tacsushi_proto::v1::session_response::Message as Out;
use tacsushi_proto::v1::{
    ChunkRequest, Heartbeat, MessageError, Reconnect, ReconnectReason, SensorSample, SessionOpen, SessionReady, SessionRequest,
    SessionResponse,
};
use tokio::sync::{mpsc, watch};
use tonic::{Code, Status, Streaming};

use crate::core::{Core, OutsideSplit, RequestClock};
use crate::metrics::Metrics;
use crate::prepare;
use crate::status;
use crate::tactile_window::History;
use crate::validate;

/// Replies buffered between the reader and the writer; bounds a client that
/// asks faster than it reads.
const ORDERED_REPLIES: usize = 16;

static SESSION_IDS: AtomicU64 = AtomicU64::new(1);

/// Per-server session settings (`--heartbeat`, `--max-session-age`).
#[derive(Debug, Clone, Copy, Default)]
pub struct SessionSettings {
    /// Interval between heartbeats to clients that set `server_notices`; zero: none.
    pub heartbeat: Duration,
    /// A session open this long is moved (`Reconnect`); `None`: never.
    pub max_age: Option<Duration>,
}

/// Why the server ends a session that could go on.
#[derive(Debug, Clone, Copy)]
enum Move {
    Draining,
    SessionAge,
}

/// A reply in message order: ready now, or waiting on inference.
enum Reply {
    Now(Out),
    Later { step_index: u64, pending: Pending, clock: RequestClock, deadline: Option<Instant> },
}

/// Per-session state kept between messages.
struct State {
    instruction: String,
    /// `instruction`, tokenized once at open.
    tokens: Vec<i64>,
    /// Tactile samples, kept for the window at the model's rate.
    history: History,
    joints: Vec<f32>,
    last_step: Option<u64>,
}

/// Serves one session until the client closes it, the server shuts down, or
/// the open message is refused. Responses go to `out`.
///
/// On shutdown (and at `max_age`) the session moves: it stops reading,
/// answers the chunk requests it has already accepted, then sends `Reconnect`
/// and ends with OK to a client that set `server_notices`, or ends with
/// UNAVAILABLE (the old behaviour) so that any client knows to reconnect
/// elsewhere.
pub async fn run(
    core: Arc<Core>,
    mut inbound: Streaming<SessionRequest>,
    out: mpsc::Sender<Result<SessionResponse, Status>>,
    mut shutdown: watch::Receiver<bool>,
    metrics: Arc<Metrics>,
    settings: SessionSettings,
) {
    let id = format!("s{}", SESSION_IDS.fetch_add(1, Ordering::Relaxed));
    let first = tokio::select! {
        m = inbound.message() => m,
        _ = shutdown.changed() => {
            let _ = out.send(Err(status::shutting_down())).await;
            return;
        }
    };
    let (mut state, notices) = match first {
        Ok(Some(SessionRequest { message: Some(In::Open(open)) })) => match open_session(&core, open) {
            Ok(opened) => opened,
            Err(status) => {
                let _ = out.send(Err(status)).await;
                return;
            }
        },
        Ok(Some(_)) => {
            let _ = out.send(Err(Status::failed_precondition("open: the first message of a session must be `open`"))).await;
            return;
        }
        // The client closed before opening: nothing to answer.
        Ok(None) => return,
        Err(status) => {
            if status::is_unreadable_message(&status) {
                let _ = out.send(Err(status::stream_broken(&status))).await;
            }
            return;
        }
    };
    let heartbeat = if notices { settings.heartbeat } else { Duration::ZERO };
    let ready = SessionReady { session_id: id.clone(), spec: Some(core.spec.clone()), heartbeat_interval_us: heartbeat.as_micros() as u64 };
    if out.send(Ok(SessionResponse { message: Some(Out::Ready(ready)) })).await.is_err() {
        return;
    }
    let _open = metrics.session_opened();
    tracing::info!(session = %id, instruction = %state.instruction, notices, "session opened");
    // Its own task, so that a reply waiting on inference never delays it; it
    // is aborted before the stream ends (it holds a sender of the stream).
    let beats = (!heartbeat.is_zero()).then(|| tokio::spawn(heartbeats(out.clone(), heartbeat)));
    let age_limit = async {
        match settings.max_age {
            Some(age) => tokio::time::sleep(age).await,
            None => std::future::pending().await,
        }
    };
    tokio::pin!(age_limit);
    let mut moving: Option<Move> = (*shutdown.borrow()).then_some(Move::Draining);

    let (ordered_tx, ordered_rx) = mpsc::channel::<Reply>(ORDERED_REPLIES);
    let writer = tokio::spawn(write_in_order(core.clone(), ordered_rx, out.clone(), metrics.clone()));
    // A message the transport could not read (over the size limit, not valid
    // protobuf) breaks the stream itself: it ends with that status, after the
    // replies already owed, so the client learns why instead of seeing OK.
    let mut broken: Option<Status> = None;
    while moving.is_none() {
        let message = tokio::select! {
            m = inbound.message() => m,
            _ = shutdown.changed() => {
                moving = Some(Move::Draining);
                break;
            }
            () = &mut age_limit => {
                moving = Some(Move::SessionAge);
                break;
            }
        };
        let reply = match message {
            Ok(Some(SessionRequest { message: Some(m) })) => handle(&core, &mut state, m),
            Ok(Some(SessionRequest { message: None })) => {
                Some(Reply::Now(error(0, Code::InvalidArgument, "message", "empty SessionRequest: set open, sample or chunk_request")))
            }
            Ok(None) => break,
            Err(status) if status::is_unreadable_message(&status) => {
                tracing::info!(session = %id, code = ?status.code(), message = status.message(), "session message unreadable; ending the session");
                broken = Some(status);
                break;
            }
            // The connection went away (the client exited or reset the
            // stream): nobody is left to tell.
            Err(status) => {
                tracing::debug!(session = %id, %status, "session connection ended");
                break;
            }
        };
        if let Some(reply) = reply {
            // A client that stops reading fills the ordered queue; shutdown
            // must still reach it rather than wait out the drain.
            tokio::select! {
                sent = ordered_tx.send(reply) => if sent.is_err() { break },
                _ = shutdown.changed() => {
                    moving = Some(Move::Draining);
                    break;
                }
            }
        }
    }
    drop(ordered_tx);
    // Every chunk request read so far is answered before the session moves.
    let _ = writer.await;
    if let Some(beats) = beats {
        beats.abort();
    }
    if let Some(status) = broken {
        let _ = out.send(Err(status::stream_broken(&status))).await;
    } else if let Some(why) = moving {
        metrics.session_moved(match why {
            Move::Draining => "draining",
            Move::SessionAge => "session_age",
        });
        if notices {
            let (reason, message) = match why {
                Move::Draining => (ReconnectReason::Draining, "the server is draining; open a new session"),
                Move::SessionAge => (ReconnectReason::SessionAge, "the session reached the server's --max-session-age; open a new session"),
            };
            let reconnect = Reconnect { reason: reason as i32, message: message.into() };
            let _ = out.send(Ok(SessionResponse { message: Some(Out::Reconnect(reconnect)) })).await;
            tracing::info!(session = %id, reason = ?why, "session moved (Reconnect sent)");
        } else {
            let status = match why {
                Move::Draining => status::shutting_down(),
                Move::SessionAge => Status::unavailable("session reached the server's --max-session-age; reconnect"),
            };
            let _ = out.send(Err(status)).await;
        }
    }
    tracing::info!(session = %id, "session closed");
}

/// Sends a heartbeat every `interval` until aborted. A full outbound queue
/// (the client is not reading) skips the beat rather than queue it.
async fn heartbeats(out: mpsc::Sender<Result<SessionResponse, Status>>, interval: Duration) {
    let mut tick = tokio::time::interval(interval);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    tick.tick().await;
    let mut sequence = 0;
    loop {
        tick.tick().await;
        sequence += 1;
        let beat = SessionResponse { message: Some(Out::Heartbeat(Heartbeat { sequence })) };
        if let Err(mpsc::error::TrySendError::Closed(_)) = out.try_send(Ok(beat)) {
            return;
        }
    }
}

/// The session's state, and whether the client asked for `server_notices`.
fn open_session(core: &Core, open: SessionOpen) -> Result<(State, bool), Status> {
    let spec_names: Vec<&str> = core.spec.actuators.iter().map(|a| a.name.as_str()).collect();
    if open.actuator_names != spec_names {
        // The client's names are echoed cut (`status::echo_list`): they are
        // its input, and a status message must stay small.
        // The model's order and the fix come first, so that cutting the
        // message never hides them.
        return Err(Status::invalid_argument(status::bounded(format!(
            "open.actuator_names: differs from the model's order [{}]; map your actuators to that order (got {} name(s): [{}])",
            spec_names.join(", "),
            open.actuator_names.len(),
            status::echo_list(&open.actuator_names)
        ))));
    }
    // The tokenizer checks emptiness and the byte limit before tokenizing.
    let tactile = core.package.tactile();
    let history = History::new(tactile.window(), tactile.sample_rate_hz());
    let tokens = core.package.tokenizer().encode(&open.instruction, "open.instruction").map_err(|e| status::invalid(&e))?;
    let state = State { instruction: open.instruction, tokens, history, joints: Vec::new(), last_step: None };
    Ok((state, open.server_notices))
}

fn handle(core: &Core, state: &mut State, message: In) -> Option<Reply> {
    match message {
        In::Open(_) => Some(Reply::Now(error(0, Code::FailedPrecondition, "open", "the session is already open"))),
        In::Sample(sample) => {
            let step = sample.step_index;
            add_sample(core, state, sample).err().map(|e| Reply::Now(error(step, Code::InvalidArgument, &e.field, &e.message)))
        }
        In::ChunkRequest(request) => Some(chunk_request(core, state, request)),
    }
}

fn add_sample(core: &Core, state: &mut State, sample: SensorSample) -> Result<(), InputError> {
    if let Some(last) = state.last_step
        && sample.step_index <= last
    {
        return Err(InputError::new(
            "sample.step_index",
            format!("{} is not after the previous sample's {last}; step indices must increase", sample.step_index),
        ));
    }
    validate::finite_vector("sample.joint_positions", &sample.joint_positions, core.joints(), "one per joint in ModelSpec.joint_names")?;
    validate::finite_vector("sample.tactile", &sample.tactile, core.channels(), "one raw sample, TactileLayout.channels")?;
    // Finite but absurd values would fail every later chunk request (the
    // joints until the next sample, tactile for the whole window): refuse them
    // here, blamed on this sample.
    core.package.check_joints(&sample.joint_positions).map_err(|e| validate::within("sample", e))?;
    core.package.tactile().check_sample(&sample.tactile).map_err(|e| validate::within("sample", e))?;
    state.history.push("sample.timestamp_ns", sample.timestamp_ns, &sample.tactile)?;
    state.joints = sample.joint_positions;
    state.last_step = Some(sample.step_index);
    Ok(())
}

fn chunk_request(core: &Core, state: &State, request: ChunkRequest) -> Reply {
    let received = Instant::now();
    let step = request.step_index;
    let deadline = (request.deadline_us > 0).then(|| received + Duration::from_micros(request.deadline_us));
    match state.last_step {
        None => {
            return Reply::Now(error(
                step,
                Code::FailedPrecondition,
                "chunk_request.step_index",
                "no sensor sample yet; send a sample before asking for a chunk",
            ));
        }
        Some(last) if last != step => {
            return Reply::Now(error(
                step,
                Code::InvalidArgument,
                "chunk_request.step_index",
                &format!("must equal the latest sample's step index {last}"),
            ));
        }
        Some(_) => {}
    }
    // Refused before the images are decoded and the window preprocessed.
    if let Err(e) = core.inference.admit(deadline) {
        let s = status::run_error(&e);
        return Reply::Now(error(step, s.code(), "chunk_request", s.message()));
    }
    let ticket = core.inference.announce();
    let t = Instant::now();
    let samples = state.history.window();
    let prepared = match prepare::parts(
        &core.package,
        "chunk_request",
        Instruction::Tokens(&state.tokens),
        &state.joints,
        &samples,
        &request.images,
    ) {
        Ok(p) => p,
        Err(e) => return Reply::Now(error(step, Code::InvalidArgument, &e.field, &e.message)),
    };
    let clock = RequestClock { received, body: Duration::ZERO, decoded: received, preprocess: t.elapsed() };
    match ticket.submit(prepared, deadline) {
        Ok(pending) => Reply::Later { step_index: step, pending, clock, deadline },
        Err(e) => {
            let s = status::run_error(&e);
            Reply::Now(error(step, s.code(), "chunk_request", s.message()))
        }
    }
}

async fn write_in_order(
    core: Arc<Core>,
    mut replies: mpsc::Receiver<Reply>,
    out: mpsc::Sender<Result<SessionResponse, Status>>,
    metrics: Arc<Metrics>,
) {
    while let Some(reply) = replies.recv().await {
        let mut split = None;
        let message = match reply {
            Reply::Now(m) => m,
            Reply::Later { step_index, pending, clock, deadline } => match Core::wait(pending, deadline).await {
                Ok(output) => match core.chunk(step_index, output, &clock) {
                    Ok((chunk, s)) => {
                        split = Some(s);
                        Out::Chunk(chunk)
                    }
                    Err(s) => {
                        metrics.withheld();
                        error(step_index, s.code(), "chunk_request", s.message())
                    }
                },
                Err(s) => error(step_index, s.code(), "chunk_request", s.message()),
            },
        };
        count(&metrics, &message, &split.unwrap_or_default());
        if out.send(Ok(SessionResponse { message: Some(message) })).await.is_err() {
            return;
        }
    }
}

/// Chunks and refused chunk requests count as `Session.chunk`; other refused
/// messages as `Session.message`.
fn count(metrics: &Metrics, message: &Out, split: &OutsideSplit) {
    match message {
        Out::Chunk(chunk) => {
            metrics.request("Session.chunk", Code::Ok);
            metrics.chunk(chunk, split);
        }
        Out::Error(e) => {
            let method = if e.field.starts_with("chunk_request") { "Session.chunk" } else { "Session.message" };
            metrics.request(method, Code::from_i32(e.code));
        }
        Out::Ready(_) | Out::Heartbeat(_) | Out::Reconnect(_) => {}
    }
}

fn error(step_index: u64, code: Code, field: &str, message: &str) -> Out {
    let message = status::bounded(message.to_owned());
    Out::Error(MessageError { step_index, code: status::code_number(code), field: field.to_owned(), message })
}
