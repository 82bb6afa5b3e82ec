//! The network side of the executor: one task that keeps a `Session` open to
//! the policy server, forwards samples and chunk requests from the servo
//! thread, and hands chunks back. When the server goes away it reports it
//! (the servo thread holds the hand) and reconnects with backoff.
//!
//! What a reconnect cannot cure stops the run at once ([`FromLink::Fatal`]):
//! a malformed URL, TLS that fails for a known reason (an untrusted or
//! misnamed server certificate, a refused or missing client certificate, TLS
//! against plain text), and credentials the server refuses
//! (UNAUTHENTICATED, PERMISSION_DENIED), at connect, GetSpec or session
//! open. Everything else (refused connections, timeouts, UNAVAILABLE) is
//! held through and retried with a jittered, doubling backoff.
//!
//! Two server notices (the link asks for them with `server_notices`):
//! - heartbeats, at the interval `SessionReady` declares: a session on which
//!   nothing arrives for [`HEARTBEAT_MISSES`] intervals is lost, like a dead
//!   connection (behind a proxy a dead server is noticed no other way);
//! - `Reconnect` (the server drains, or the session reached its maximum age):
//!   every chunk request the server read has been answered; the link opens a
//!   new session at once (through the balancer), resends the last sample and
//!   the chunk request still unanswered, and tells the servo
//!   [`FromLink::Moved`]: the plan runs on, nothing is held.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crossbeam_channel::Sender;
use tacsushi_client::proto::session_request::Message as Outbound;
use tacsushi_client::proto::session_response::Message as Inbound;
use tacsushi_client::proto::{Chunk, ChunkRequest, ModelSpec, SensorSample, SessionOpen, SessionRequest};
use tacsushi_client::{ClientError, ConnectOptions, PolicyConnection, TlsFault};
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
        /// gRPC status code number the server gave (3 = INVALID_ARGUMENT,
        /// 13 = INTERNAL, ...). Kept because it says whose fault it is: 13 on
        /// a chunk request means the model computed non-finite targets, which
        /// no retry will fix.
        code: i32,
        /// Field at fault, e.g. `"sample.joint_positions"`; a `chunk_request*`
        /// field means the chunk request itself was refused.
        field: String,
        /// What the server expected.
        message: String,
    },
    /// The server moved the session and a new one is open against the same
    /// spec (checked): the plan, and any chunk request outstanding, go on.
    Moved {
        /// Server-assigned id of the new session.
        session_id: String,
        /// Why the server moved the old one.
        reason: String,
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
    /// reset only after a session was healthy (delivered a chunk): a server
    /// that opens sessions and breaks them at once must not be hammered.
    pub backoff_min: Duration,
    /// Upper bound on the reconnect wait.
    pub backoff_max: Duration,
    /// Longest wait for any one network step (connect, spec, session open,
    /// SessionReady, queueing a message to the server). Without it a server
    /// that accepts the connection and then says nothing would block the
    /// link thread forever, and with it the servo thread's shutdown.
    pub io_timeout: Duration,
    /// Stop fatally after this many sessions in a row ended with the same
    /// non-transient status code ([`NON_TRANSIENT_CODES`]): such a server
    /// will break every new session the same way, so reconnecting forever
    /// only hides the fault.
    pub max_stream_errors: u32,
    /// Stop fatally when no session has ever opened this long after the
    /// start: a server that was never there (a wrong URL, a server not
    /// started) is reported within this budget, not after the whole run.
    /// Once a session has opened, losses are outages and are retried for
    /// the rest of the run.
    pub first_connect_budget: Duration,
}

/// Stream-end codes that a reconnect will not cure: the server could not read
/// our messages (OUT_OF_RANGE, INTERNAL), refused them (INVALID_ARGUMENT,
/// FAILED_PRECONDITION) or us (UNAUTHENTICATED, PERMISSION_DENIED).
/// UNAVAILABLE and CANCELLED (server restart, network loss) stay retryable.
pub const NON_TRANSIENT_CODES: [tonic::Code; 6] = [
    tonic::Code::OutOfRange,
    tonic::Code::Internal,
    tonic::Code::InvalidArgument,
    tonic::Code::FailedPrecondition,
    tonic::Code::Unauthenticated,
    tonic::Code::PermissionDenied,
];

/// A session on which nothing (heartbeat, chunk, error) arrives for this many
/// of the intervals its `SessionReady` declared is lost.
pub const HEARTBEAT_MISSES: u32 = 3;

/// How often a blocked await looks at the stop flag.
const STOP_POLL: Duration = Duration::from_millis(20);

/// One spec field that matters for safety or meaning, as text to compare and
/// to print.
type SpecField = (&'static str, fn(&ModelSpec) -> String);

/// The spec fields that must not change between sessions of one run: the
/// model (hash), the chunk contract (horizon, action_dim, step period),
/// the actuator order and limits, the joint order, the tactile layout and the
/// cameras. A server restarted with another model or package mid-run would
/// otherwise be driven with the first one's guard, recording and timing.
fn safety_fields() -> [SpecField; 12] {
    fn tactile(s: &ModelSpec, f: fn(&tacsushi_client::proto::TactileLayout) -> String) -> String {
        s.tactile.as_ref().map_or_else(|| "none".to_owned(), f)
    }
    [
        ("model_hash", |s| s.model_hash.clone()),
        ("horizon", |s| s.horizon.to_string()),
        ("action_dim", |s| s.action_dim.to_string()),
        ("step_period_s", |s| format!("{:?}", s.step_period_s)),
        ("actuators", |s| {
            let rows: Vec<String> = s.actuators.iter().map(|a| format!("{} [{:?}, {:?}]", a.name, a.lower, a.upper)).collect();
            format!("[{}]", rows.join(", "))
        }),
        ("joint_names", |s| format!("[{}]", s.joint_names.join(", "))),
        ("tactile.tips", |s| tactile(s, |t| format!("[{}]", t.tips.join(", ")))),
        ("tactile.taxels_per_tip", |s| tactile(s, |t| t.taxels_per_tip.to_string())),
        ("tactile.axes", |s| tactile(s, |t| t.axes.to_string())),
        ("tactile.channels", |s| tactile(s, |t| t.channels.to_string())),
        ("tactile.window", |s| tactile(s, |t| t.window.to_string())),
        ("cameras", |s| {
            let rows: Vec<String> = s.cameras.iter().map(|c| format!("{} {}x{}", c.name, c.width, c.height)).collect();
            format!("[{}]", rows.join(", "))
        }),
    ]
}

/// The first safety-relevant field in which `now` differs from `first`, as
/// "field: was A, now B"; `None` when they agree on all of them.
pub fn spec_difference(first: &ModelSpec, now: &ModelSpec) -> Option<String> {
    safety_fields().into_iter().find_map(|(name, get)| {
        let (a, b) = (get(first), get(now));
        (a != b).then(|| format!("{name}: was {a}, now {b}"))
    })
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
    // The first session's spec: every later session must match it.
    let mut first_spec: Option<Arc<ModelSpec>> = None;
    let mut streak = CodeStreak::default();
    let mut jitter = Jitter::new();
    // Set by a `Reconnect`: what the next session must be sent first.
    let mut moved: Option<(String, Resend)> = None;
    let started = Instant::now();
    let mut tries: u32 = 0;
    while !stop.load(Ordering::Relaxed) {
        tries += 1;
        match session(&config, &mut from_servo, &to_servo, &stop, &mut first_spec, moved.take()).await {
            Outcome::Stopped => return,
            Outcome::Moved { reason, resend } => {
                // No backoff and no hold: the server asked, and the plan runs on.
                tracing::info!(%reason, "server moved the session; reconnecting");
                // The servo still counts the session as open: a failed reopen
                // must reach it as a loss.
                announced_down = false;
                moved = Some((reason, resend));
                continue;
            }
            Outcome::Fatal(reason) => {
                let _ = to_servo.send(FromLink::Fatal { reason });
                return;
            }
            Outcome::Lost { reason, opened, healthy, code } => {
                // The servo saw `Connected`: it must see the loss too.
                if opened {
                    announced_down = false;
                }
                // `first_spec` is set once a session has opened (SessionReady).
                if first_spec.is_none() && started.elapsed() >= config.first_connect_budget {
                    let reason = format!(
                        "no chunk received: no policy server answered at {} within {:.1} s ({tries} tries; last: {reason})",
                        config.url,
                        started.elapsed().as_secs_f64()
                    );
                    let _ = to_servo.send(FromLink::Fatal { reason });
                    return;
                }
                // Only a session that delivered a chunk earns a fast retry; one
                // the server opens and breaks again backs off like a failed connect.
                if healthy {
                    backoff = config.backoff_min;
                }
                if let Some((n, label)) = streak.push(code)
                    && n >= config.max_stream_errors.max(1)
                {
                    let reason = format!("the server ended {n} sessions in a row with {label}; not retrying: {reason}");
                    let _ = to_servo.send(FromLink::Fatal { reason });
                    return;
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
        // Jittered, so that a fleet does not reconnect in lock-step after a
        // server restart.
        let deadline = Instant::now() + jitter.apply(backoff);
        while Instant::now() < deadline && !stop.load(Ordering::Relaxed) {
            tokio::time::sleep(STOP_POLL).await;
        }
        backoff = (backoff * 2).min(config.backoff_max);
    }
}

/// Spreads reconnect waits over [backoff / 2, backoff) ("equal jitter"):
/// never shorter than half the backoff, and different for every executor.
struct Jitter(rand_xoshiro::SplitMix64);

impl Jitter {
    /// Seeded from the process's random hash keys.
    fn new() -> Self {
        use rand_core::SeedableRng;
        use std::hash::{BuildHasher, Hasher};
        let seed = std::collections::hash_map::RandomState::new().build_hasher().finish();
        Self(rand_xoshiro::SplitMix64::seed_from_u64(seed))
    }

    fn apply(&mut self, backoff: Duration) -> Duration {
        use rand_core::Rng;
        // The top 53 bits as a unit in [0, 1).
        jittered(backoff, (self.0.next_u64() >> 11) as f64 / (1u64 << 53) as f64)
    }
}

/// `backoff` scaled by `0.5 + 0.5 * unit`, for `unit` in [0, 1).
fn jittered(backoff: Duration, unit: f64) -> Duration {
    backoff.mul_f64(0.5 + 0.5 * unit.clamp(0.0, 1.0))
}

/// How a session (or a connection attempt) ended, for [`CodeStreak`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum EndCause {
    /// A gRPC status code.
    Code(tonic::Code),
    /// A TLS failure whose cause is not certain (counted, not fatal at once).
    Tls(TlsFault),
}

/// Consecutive session ends with the same non-transient cause.
#[derive(Debug, Default)]
struct CodeStreak {
    last: Option<EndCause>,
    count: u32,
}

impl CodeStreak {
    /// Adds one session end; returns the streak length and the cause's name
    /// when it is non-transient (a code of [`NON_TRANSIENT_CODES`], or a TLS
    /// failure), `None` (and a reset) otherwise.
    fn push(&mut self, cause: Option<EndCause>) -> Option<(u32, String)> {
        let non_transient = cause.filter(|c| match c {
            EndCause::Code(code) => NON_TRANSIENT_CODES.contains(code),
            EndCause::Tls(_) => true,
        });
        match non_transient {
            Some(c) => {
                self.count = if self.last == Some(c) { self.count + 1 } else { 1 };
                self.last = Some(c);
                let label = match c {
                    EndCause::Code(code) => format!("{code:?}"),
                    EndCause::Tls(fault) => format!("a TLS failure ({})", fault.problem()),
                };
                Some((self.count, label))
            }
            None => {
                *self = Self::default();
                None
            }
        }
    }
}

enum Outcome {
    Stopped,
    Fatal(String),
    /// The server sent `Reconnect`.
    Moved {
        reason: String,
        resend: Resend,
    },
    Lost {
        reason: String,
        /// `Connected` was sent for this session.
        opened: bool,
        /// The session delivered at least one chunk.
        healthy: bool,
        /// The gRPC status the stream (or its opening) ended with, or the
        /// uncertain TLS failure, if any.
        code: Option<EndCause>,
    },
}

/// Awaits `f`, unless `stop` is set first (`Err(Outcome::Stopped)`) or
/// `timeout` passes (`Err(Outcome::Lost)` naming `what`). Every await of the
/// link thread on the server goes through here, so Ctrl-C never waits on a
/// silent server.
async fn bounded<F: std::future::Future>(stop: &AtomicBool, timeout: Duration, what: &str, f: F) -> Result<F::Output, Outcome> {
    let watch = async {
        while !stop.load(Ordering::Relaxed) {
            tokio::time::sleep(STOP_POLL).await;
        }
    };
    tokio::select! {
        out = f => Ok(out),
        () = watch => Err(Outcome::Stopped),
        () = tokio::time::sleep(timeout) => {
            Err(Outcome::Lost { reason: format!("{what}: no answer within {timeout:?}"), opened: false, healthy: false, code: None })
        }
    }
}

fn lost(reason: String, code: Option<tonic::Code>) -> Outcome {
    Outcome::Lost { reason, opened: false, healthy: false, code: code.map(EndCause::Code) }
}

/// A failed connect or GetSpec: [`Outcome::Fatal`] when no retry can cure it
/// ([`ClientError::is_permanent`]), else lost, with its code for the streak.
fn connect_failed(e: ClientError) -> Outcome {
    if e.is_permanent() {
        return Outcome::Fatal(permanent_reason(&e));
    }
    let code = match &e {
        ClientError::Tls { fault, .. } => Some(EndCause::Tls(*fault)),
        other => other.code().map(EndCause::Code),
    };
    Outcome::Lost { reason: e.to_string(), opened: false, healthy: false, code }
}

/// A status on the session call or its first reply: the refusals no retry
/// cures are fatal; the rest is lost (and retried).
fn session_failed(what: &str, status: tonic::Status) -> Outcome {
    if status.code() == tonic::Code::InvalidArgument {
        return Outcome::Fatal(format!("server refused the session: {}", status.message()));
    }
    let code = status.code();
    let e = ClientError::from(status);
    if e.is_permanent() {
        return Outcome::Fatal(permanent_reason(&e));
    }
    lost(format!("{what}: {e}"), Some(code))
}

/// Why the run stops for a permanent error, with what to pass.
fn permanent_reason(e: &ClientError) -> String {
    match e {
        ClientError::Status { code: tonic::Code::Unauthenticated, message, .. } => format!(
            "the policy server refused the credentials (UNAUTHENTICATED: {message}); pass its token with --token-file \
             (or TACSUSHI_TOKEN_FILE / TACSUSHI_TOKEN); not retrying"
        ),
        ClientError::Status { code: tonic::Code::PermissionDenied, message, .. } => format!(
            "the policy server does not allow this client (PERMISSION_DENIED: {message}); check the token and client \
             certificate it was given; not retrying"
        ),
        other => format!("{other}; not retrying"),
    }
}

/// What a moved session had sent that the server may not have read: the
/// last sample, and the chunk request not yet answered with the sample it
/// answers. A new session gets them first, in step order.
#[derive(Debug, Default)]
struct Resend {
    last_sample: Option<SensorSample>,
    unanswered: Option<(Option<SensorSample>, ChunkRequest)>,
}

impl Resend {
    /// The messages for a new session, oldest step first, each sample once.
    fn messages(self) -> Vec<Outbound> {
        let mut out = Vec::new();
        let mut sent_step = None;
        if let Some((sample, request)) = self.unanswered {
            if let Some(sample) = sample {
                sent_step = Some(sample.step_index);
                out.push(Outbound::Sample(sample));
            }
            out.push(Outbound::ChunkRequest(request));
        }
        if let Some(sample) = self.last_sample
            && sent_step.is_none_or(|s| sample.step_index > s)
        {
            out.push(Outbound::Sample(sample));
        }
        out
    }
}

async fn session(
    config: &LinkConfig,
    from_servo: &mut mpsc::Receiver<ToLink>,
    to_servo: &Sender<FromLink>,
    stop: &AtomicBool,
    first_spec: &mut Option<Arc<ModelSpec>>,
    moved: Option<(String, Resend)>,
) -> Outcome {
    let (reason, resend) = match moved {
        Some((reason, resend)) => (Some(reason), resend.messages()),
        None => (None, Vec::new()),
    };
    match open(config, to_servo, stop, first_spec, reason).await {
        Ok((tx, inbound, heartbeat)) => {
            for message in resend {
                if tx.send(SessionRequest { message: Some(message) }).await.is_err() {
                    return lost("session queue closed".into(), None);
                }
            }
            serve(config, from_servo, to_servo, stop, tx, inbound, heartbeat).await
        }
        Err(outcome) => outcome,
    }
}

type InboundStream = tonic::Streaming<tacsushi_client::proto::SessionResponse>;

/// Connects, checks the spec (against this hand and against the run's first
/// session), opens the session and waits for `SessionReady`; on success the
/// servo has been sent `Connected`, or `Moved` when `moved` (the old session's
/// move reason) is given. Returns the heartbeat interval declared (zero: none).
async fn open(
    config: &LinkConfig,
    to_servo: &Sender<FromLink>,
    stop: &AtomicBool,
    first_spec: &mut Option<Arc<ModelSpec>>,
    moved: Option<String>,
) -> Result<(mpsc::Sender<SessionRequest>, InboundStream, Duration), Outcome> {
    let t = config.io_timeout;
    let conn =
        bounded(stop, t, "connect", PolicyConnection::connect(&config.url, config.options.clone())).await?.map_err(connect_failed)?;
    let spec = bounded(stop, t, "GetSpec", conn.spec()).await?.map_err(connect_failed)?;
    let map = check_spec(&spec).map_err(Outcome::Fatal)?;
    if let Some(first) = first_spec.as_deref()
        && let Some(diff) = spec_difference(first, &spec)
    {
        return Err(Outcome::Fatal(format!("the server's spec changed on reconnect: {diff}")));
    }
    let (tx, rx) = mpsc::channel::<SessionRequest>(256);
    let open = SessionOpen {
        instruction: config.instruction.clone(),
        actuator_names: spec.actuators.iter().map(|a| a.name.clone()).collect(),
        server_notices: true,
    };
    if tx.send(SessionRequest { message: Some(Outbound::Open(open)) }).await.is_err() {
        return Err(lost("session queue closed".into(), None));
    }
    let mut inbound = match bounded(stop, t, "session", conn.raw().session(ReceiverStream::new(rx))).await? {
        Ok(r) => r.into_inner(),
        Err(status) => return Err(session_failed("session", status)),
    };
    let ready = match bounded(stop, t, "SessionReady", inbound.message()).await? {
        Ok(Some(r)) => match r.message {
            Some(Inbound::Ready(ready)) => ready,
            other => return Err(lost(format!("expected SessionReady, got {other:?}"), None)),
        },
        Ok(None) => return Err(lost("server closed the session at open".into(), None)),
        Err(status) => return Err(session_failed("session open", status)),
    };
    // The session runs against the spec in SessionReady: it must be the one
    // GetSpec gave (and so the first session's).
    if let Some(ready_spec) = &ready.spec
        && let Some(diff) = spec_difference(&spec, ready_spec)
    {
        return Err(Outcome::Fatal(format!("SessionReady.spec differs from GetSpec: {diff}")));
    }
    first_spec.get_or_insert_with(|| spec.clone());
    let heartbeat = Duration::from_micros(ready.heartbeat_interval_us);
    tracing::info!(session_id = %ready.session_id, model = %spec.model_id, ?heartbeat, "session open");
    let event = match moved {
        // The spec is the first session's (checked above): the servo keeps its guard.
        Some(reason) => FromLink::Moved { session_id: ready.session_id, reason },
        None => FromLink::Connected { spec, session_id: ready.session_id, map },
    };
    if to_servo.send(event).is_err() {
        return Err(Outcome::Stopped);
    }
    Ok((tx, inbound, heartbeat))
}

/// Forwards servo messages and server replies until the session ends. With a
/// declared `heartbeat`, [`HEARTBEAT_MISSES`] intervals of silence end it.
async fn serve(
    config: &LinkConfig,
    from_servo: &mut mpsc::Receiver<ToLink>,
    to_servo: &Sender<FromLink>,
    stop: &AtomicBool,
    tx: mpsc::Sender<SessionRequest>,
    mut inbound: InboundStream,
    heartbeat: Duration,
) -> Outcome {
    let mut healthy = false;
    let silence_limit = (!heartbeat.is_zero()).then(|| heartbeat * HEARTBEAT_MISSES);
    let mut last_heard = Instant::now();
    let mut resend = Resend::default();
    let ended = |reason: String, healthy: bool, code: Option<tonic::Code>| Outcome::Lost {
        reason,
        opened: true,
        healthy,
        code: code.map(EndCause::Code),
    };
    let mut tick = tokio::time::interval(Duration::from_millis(50));
    // When a send fails, the server has ended the call; what it sent before
    // (the chunks it owed, a `Reconnect`) may still be unread, so the session
    // keeps reading (not sending) until the stream ends or `io_timeout`.
    let mut send_closed: Option<Instant> = None;
    loop {
        tokio::select! {
            msg = from_servo.recv(), if send_closed.is_none() => {
                let message = match msg {
                    Some(ToLink::Sample(s)) => {
                        resend.last_sample = Some(s.clone());
                        Outbound::Sample(s)
                    }
                    Some(ToLink::Request(r)) => {
                        // It answers the last sample (the servo sends them together).
                        let sample = resend.last_sample.clone().filter(|s| s.step_index == r.step_index);
                        resend.unanswered = Some((sample, r.clone()));
                        Outbound::ChunkRequest(r)
                    }
                    None => return Outcome::Stopped,
                };
                // A server that stops reading fills the queue; do not wait on it forever.
                match bounded(stop, config.io_timeout, "sending to the server", tx.send(SessionRequest { message: Some(message) })).await {
                    Ok(Ok(())) => {}
                    Ok(Err(_)) => send_closed = Some(Instant::now()),
                    Err(Outcome::Lost { reason, .. }) => return ended(reason, healthy, None),
                    Err(other) => return other,
                }
            }
            reply = inbound.message() => {
                last_heard = Instant::now();
                let event = match reply {
                    Ok(Some(r)) => match r.message {
                        Some(Inbound::Chunk(chunk)) => {
                            healthy = true;
                            resend.unanswered.take_if(|(_, r)| r.step_index == chunk.step_index);
                            FromLink::Chunk { chunk, received: Instant::now() }
                        }
                        Some(Inbound::Error(e)) => {
                            if e.field.starts_with("chunk_request") {
                                resend.unanswered.take_if(|(_, r)| r.step_index == e.step_index);
                            }
                            FromLink::Rejected { step_index: e.step_index, code: e.code, field: e.field, message: e.message }
                        }
                        Some(Inbound::Reconnect(r)) => {
                            let reason = if r.message.is_empty() { format!("reason {}", r.reason) } else { r.message };
                            return Outcome::Moved { reason, resend };
                        }
                        Some(Inbound::Ready(_) | Inbound::Heartbeat(_)) | None => continue,
                    },
                    Ok(None) => return ended("server ended the session".into(), healthy, None),
                    Err(status) => return ended(format!("session: {status}"), healthy, Some(status.code())),
                };
                if to_servo.send(event).is_err() {
                    return Outcome::Stopped;
                }
            }
            _ = tick.tick() => {
                if stop.load(Ordering::Relaxed) {
                    return Outcome::Stopped;
                }
                if send_closed.is_some_and(|at| at.elapsed() > config.io_timeout) {
                    return ended("session stream closed".into(), healthy, None);
                }
                if let Some(limit) = silence_limit
                    && last_heard.elapsed() > limit
                {
                    let reason = format!(
                        "no heartbeat or reply for {:?} (the server declared {heartbeat:?}; {HEARTBEAT_MISSES} missed): server presumed dead",
                        last_heard.elapsed()
                    );
                    return ended(reason, healthy, None);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tacsushi_client::example_spec;

    /// Each safety field, changed on its own, is named with both values.
    #[test]
    fn every_safety_field_change_is_named() {
        type Change = (&'static str, fn(&mut ModelSpec));
        let changes: [Change; 12] = [
            ("model_hash", |s| s.model_hash = "other".into()),
            ("horizon", |s| s.horizon += 1),
            ("action_dim", |s| s.action_dim += 1),
            ("step_period_s", |s| s.step_period_s *= 2.0),
            ("actuators", |s| s.actuators[0].upper -= 0.1),
            ("joint_names", |s| s.joint_names.swap(0, 1)),
            ("tactile.tips", |s| s.tactile.as_mut().map_or((), |t| t.tips.reverse())),
            ("tactile.taxels_per_tip", |s| s.tactile.as_mut().map_or((), |t| t.taxels_per_tip += 1)),
            ("tactile.axes", |s| s.tactile.as_mut().map_or((), |t| t.axes += 1)),
            ("tactile.channels", |s| s.tactile.as_mut().map_or((), |t| t.channels += 1)),
            ("tactile.window", |s| s.tactile.as_mut().map_or((), |t| t.window += 1)),
            ("cameras", |s| s.cameras[0].width += 1),
        ];
        let first = example_spec();
        assert!(first.tactile.is_some() && !first.cameras.is_empty() && first.actuators.len() > 1);
        assert_eq!(spec_difference(&first, &first.clone()), None);
        for (field, change) in changes {
            let mut now = first.clone();
            change(&mut now);
            let diff = spec_difference(&first, &now).unwrap_or_else(|| panic!("{field} change not detected"));
            assert!(diff.starts_with(&format!("{field}: was ")), "{field}: {diff}");
            assert!(diff.contains(", now "), "{diff}");
        }
        // Fields that do not change what the executor does are not compared.
        let mut now = first.clone();
        now.execution_provider = "cuda:0".into();
        now.default_exec_steps += 1;
        assert_eq!(spec_difference(&first, &now), None);
    }

    #[test]
    fn only_repeated_non_transient_codes_build_a_streak() {
        use tonic::Code;
        let mut s = CodeStreak::default();
        let mut push = |c: Option<Code>| s.push(c.map(EndCause::Code)).map(|(n, _)| n);
        assert_eq!(push(Some(Code::OutOfRange)), Some(1));
        assert_eq!(push(Some(Code::OutOfRange)), Some(2));
        assert_eq!(push(Some(Code::Internal)), Some(1), "a different code starts over");
        assert_eq!(push(Some(Code::Internal)), Some(2));
        assert_eq!(push(Some(Code::Unavailable)), None, "UNAVAILABLE is transient and resets");
        assert_eq!(push(Some(Code::Internal)), Some(1));
        assert_eq!(push(Some(Code::Cancelled)), None);
        assert_eq!(push(None), None);
        for code in [Code::InvalidArgument, Code::FailedPrecondition, Code::Unauthenticated, Code::PermissionDenied] {
            let mut s = CodeStreak::default();
            let c = Some(EndCause::Code(code));
            assert_eq!((s.push(c).map(|x| x.0), s.push(c).map(|x| x.0)), (Some(1), Some(2)), "{code:?}");
        }
        // An uncertain TLS failure (a connection closed after its handshake) counts too.
        let mut s = CodeStreak::default();
        let tls = Some(EndCause::Tls(TlsFault::ClosedAfterHandshake { client_certificate: false }));
        assert_eq!(s.push(tls).map(|x| x.0), Some(1));
        let (n, label) = s.push(tls).unwrap();
        assert!(n == 2 && label.contains("TLS"), "{label}");
    }

    #[test]
    fn permanent_connect_failures_are_fatal_with_the_fix_and_transient_ones_are_retried() {
        let fatal = |e: ClientError| match connect_failed(e) {
            Outcome::Fatal(reason) => reason,
            _ => panic!("not fatal"),
        };
        let why = fatal(tonic::Status::unauthenticated("missing `authorization`").into());
        assert!(why.contains("UNAUTHENTICATED") && why.contains("--token-file"), "{why}");
        let why = fatal(tonic::Status::permission_denied("no").into());
        assert!(why.contains("PERMISSION_DENIED"), "{why}");
        let why = fatal(ClientError::InvalidUrl { url: "127.0.0.1:1".into(), reason: "missing scheme; expected http://host:port".into() });
        assert!(why.contains("missing scheme"), "{why}");
        let why = fatal(ClientError::Tls { url: "https://x:1".into(), fault: TlsFault::UntrustedServerCertificate, detail: "d".into() });
        assert!(why.contains("--tls-ca"), "{why}");
        for e in [
            ClientError::from(tonic::Status::unavailable("warming up")),
            ClientError::Connect { url: "http://x:1".into(), source: "refused".into() },
            ClientError::Tls {
                url: "https://x:1".into(),
                fault: TlsFault::ClosedAfterHandshake { client_certificate: false },
                detail: "d".into(),
            },
        ] {
            assert!(matches!(connect_failed(e), Outcome::Lost { .. }));
        }
        let session = session_failed("session", tonic::Status::unauthenticated("wrong token"));
        assert!(matches!(session, Outcome::Fatal(why) if why.contains("UNAUTHENTICATED")));
        assert!(matches!(session_failed("session", tonic::Status::unavailable("x")), Outcome::Lost { .. }));
    }

    #[test]
    fn reconnect_waits_are_jittered_between_half_and_all_of_the_backoff() {
        let b = Duration::from_millis(800);
        assert_eq!(jittered(b, 0.0), Duration::from_millis(400));
        assert_eq!(jittered(b, 0.5), Duration::from_millis(600));
        let mut j = Jitter::new();
        let waits: Vec<Duration> = (0..64).map(|_| j.apply(b)).collect();
        assert!(waits.iter().all(|w| *w >= b / 2 && *w < b), "{waits:?}");
        let (lo, hi) = (waits.iter().min().unwrap(), waits.iter().max().unwrap());
        assert!(*hi - *lo > Duration::from_millis(200), "spread over the range: {lo:?}..{hi:?}");
        // Two executors do not share a sequence.
        let (mut a, mut c) = (Jitter::new(), Jitter::new());
        assert_ne!((0..4).map(|_| a.apply(b)).collect::<Vec<_>>(), (0..4).map(|_| c.apply(b)).collect::<Vec<_>>());
    }
}
