//! The executor's path: a long-lived bidirectional `Session` stream.
//!
//! # Ordering guarantee
//!
//! The server answers chunk requests **in the order they were sent**, each
//! with exactly one reply: a `Chunk` whose `step_index` equals the request's,
//! or a `MessageError`. [`SessionHandle`] keeps the outstanding requests in a
//! queue and checks every reply against the oldest one; a chunk for any other
//! step, or a chunk with no request outstanding, is a
//! [`ClientError::Protocol`] error (after which the session should be closed).
//!
//! Messages travel in one ordered queue, so a `ChunkRequest` always reaches
//! the server after the samples sent before it (its `step_index` must equal
//! the latest sample's).
//!
//! # Which `MessageError` answers what
//!
//! A `MessageError` whose `field` starts with `sample` or `open` refuses a
//! sensor sample (or the open message) and answers no chunk request; it is
//! delivered as a [`SessionEvent::Error`]. Any other `MessageError` (normally
//! `chunk_request...`) answers the oldest outstanding chunk request.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Duration;

use tacsushi_proto::v1::session_request::Message as Outbound;
use tacsushi_proto::v1::session_response::Message as Inbound;
use tacsushi_proto::v1::{Chunk, ChunkRequest, MessageError, ModelSpec, SensorSample, SessionOpen, SessionRequest, SessionResponse};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;
use tonic::codec::Streaming;

use crate::auth::RawClient;
use crate::error::{ClientError, Result};
use crate::validate::{validate_chunk, validate_spec};

/// Something the server sent on a session after `SessionReady`.
#[derive(Debug, Clone, PartialEq)]
pub enum SessionEvent {
    /// The answer to a chunk request (already checked for shape and order).
    Chunk(Chunk),
    /// A refused message; the session goes on.
    Error(MessageError),
}

/// A chunk request that has not been answered yet.
#[derive(Debug, Clone, Copy)]
struct Pending {
    ticket: u64,
    step_index: u64,
}

/// One open `Session` stream.
///
/// Outgoing messages go through a bounded tokio mpsc channel whose receiver is
/// the request stream; incoming ones are read with [`Self::next_event`] or
/// [`Self::chunk`]. Not `Clone`: one owner reads the replies. Samples may be
/// sent from another task through a [`SampleSender`].
///
/// Dropping the handle cancels the stream; [`Self::close`] ends it cleanly.
#[derive(Debug)]
pub struct SessionHandle {
    tx: Option<mpsc::Sender<SessionRequest>>,
    inbound: Streaming<SessionResponse>,
    session_id: String,
    spec: Arc<ModelSpec>,
    pending: VecDeque<Pending>,
    next_ticket: u64,
    buffered: VecDeque<SessionEvent>,
    ended: bool,
}

/// Longest wait for the final status of a stream the server has ended.
const CAUSE_WAIT: Duration = Duration::from_secs(1);

/// A cloneable sender of sensor samples for a session, for feeding samples
/// from a sensor task while another task owns the [`SessionHandle`].
///
/// While any `SampleSender` is alive the request stream stays open, so drop
/// them all before [`SessionHandle::close`].
#[derive(Debug, Clone)]
pub struct SampleSender {
    tx: mpsc::Sender<SessionRequest>,
}

impl SampleSender {
    /// Queues one sample, waiting while the queue is full.
    pub async fn send(&self, sample: SensorSample) -> Result<()> {
        self.tx.send(sample_msg(sample)).await.map_err(|_| ClientError::SessionClosed)
    }

    /// Queues one sample without waiting. Returns `Ok(false)` (and drops the
    /// sample) when the queue is full.
    pub fn try_send(&self, sample: SensorSample) -> Result<bool> {
        try_send(&self.tx, sample_msg(sample))
    }
}

fn sample_msg(sample: SensorSample) -> SessionRequest {
    SessionRequest { message: Some(Outbound::Sample(sample)) }
}

fn try_send(tx: &mpsc::Sender<SessionRequest>, msg: SessionRequest) -> Result<bool> {
    match tx.try_send(msg) {
        Ok(()) => Ok(true),
        Err(mpsc::error::TrySendError::Full(_)) => Ok(false),
        Err(mpsc::error::TrySendError::Closed(_)) => Err(ClientError::SessionClosed),
    }
}

/// Opens a session: queues `SessionOpen`, starts the call and waits for `SessionReady`.
pub(crate) async fn open(mut client: RawClient, open: SessionOpen, buffer: usize, timeout: Duration) -> Result<SessionHandle> {
    let (tx, rx) = mpsc::channel(buffer.max(1));
    // Queue the open message before starting the call, so a server that waits
    // for the first message before answering the headers cannot deadlock us.
    tx.send(SessionRequest { message: Some(Outbound::Open(open)) }).await.map_err(|_| ClientError::SessionClosed)?;

    let handshake = async {
        let mut inbound = client.session(ReceiverStream::new(rx)).await?.into_inner();
        let first = inbound.message().await?;
        Ok::<_, ClientError>((inbound, first))
    };
    let (inbound, first) = tokio::time::timeout(timeout, handshake)
        .await
        .map_err(|_| ClientError::Status { code: Code::DeadlineExceeded, message: format!("no SessionReady within {timeout:?}"), retry_after: None })??;

    let ready = match first.and_then(|r| r.message) {
        Some(Inbound::Ready(ready)) => ready,
        Some(Inbound::Error(e)) => return Err(rejected(e)),
        Some(Inbound::Chunk(c)) => {
            return Err(ClientError::protocol(format!("first session reply is a chunk (step {}), expected SessionReady", c.step_index)));
        }
        Some(Inbound::Heartbeat(_) | Inbound::Reconnect(_)) => {
            return Err(ClientError::protocol("first session reply is a heartbeat or reconnect, expected SessionReady"));
        }
        None => {
            return Err(ClientError::protocol("session ended or sent an empty reply before SessionReady"));
        }
    };
    let Some(spec) = ready.spec else {
        return Err(ClientError::protocol("SessionReady.spec is missing"));
    };
    validate_spec(&spec)?;
    Ok(SessionHandle {
        tx: Some(tx),
        inbound,
        session_id: ready.session_id,
        spec: Arc::new(spec),
        pending: VecDeque::new(),
        next_ticket: 0,
        buffered: VecDeque::new(),
        ended: false,
    })
}

fn rejected(e: MessageError) -> ClientError {
    ClientError::Rejected { field: e.field, message: e.message, code: e.code, step_index: e.step_index }
}

/// True when a `MessageError` answers a chunk request (see the module docs).
fn answers_chunk_request(e: &MessageError) -> bool {
    let field = e.field.strip_prefix("session_request.").unwrap_or(&e.field);
    !(field.starts_with("sample") || field.starts_with("open"))
}

impl SessionHandle {
    /// The server-assigned session id (for logs).
    pub fn session_id(&self) -> &str {
        &self.session_id
    }

    /// The spec the session runs against (from `SessionReady`).
    pub fn spec(&self) -> &Arc<ModelSpec> {
        &self.spec
    }

    /// Chunk requests sent and not answered yet.
    pub fn outstanding(&self) -> usize {
        self.pending.len()
    }

    /// A sender for samples that can be moved to another task.
    pub fn sample_sender(&self) -> Result<SampleSender> {
        self.sender().map(|tx| SampleSender { tx: tx.clone() })
    }

    fn sender(&self) -> Result<&mpsc::Sender<SessionRequest>> {
        self.tx.as_ref().ok_or(ClientError::SessionClosed)
    }

    /// Queues one sensor sample. Returns at once unless the bounded queue
    /// ([`crate::ConnectOptions::session_buffer`]) is full, in which case it
    /// waits for room (back-pressure from the connection).
    ///
    /// [`ClientError::SessionClosed`] means the server ended the stream; its
    /// status (why) comes from [`Self::next_event`], or from the next
    /// [`Self::request_chunk`] / [`Self::chunk`], which read it.
    pub async fn send_sample(&self, sample: SensorSample) -> Result<()> {
        self.sender()?.send(sample_msg(sample)).await.map_err(|_| ClientError::SessionClosed)
    }

    /// Queues one sensor sample without waiting; `Ok(false)` means the queue
    /// was full and the sample was dropped.
    pub fn try_send_sample(&self, sample: SensorSample) -> Result<bool> {
        try_send(self.sender()?, sample_msg(sample))
    }

    /// Queues a chunk request without waiting for its answer, which arrives
    /// later through [`Self::next_event`].
    pub async fn request_chunk(&mut self, request: ChunkRequest) -> Result<()> {
        self.enqueue_request(request).await.map(|_| ())
    }

    async fn enqueue_request(&mut self, request: ChunkRequest) -> Result<u64> {
        let step_index = request.step_index;
        if self.sender()?.send(SessionRequest { message: Some(Outbound::ChunkRequest(request)) }).await.is_err() {
            return Err(self.closed_cause().await);
        }
        let ticket = self.next_ticket;
        self.next_ticket += 1;
        self.pending.push_back(Pending { ticket, step_index });
        Ok(ticket)
    }

    /// Sends a chunk request and waits for its answer.
    ///
    /// Answers to earlier requests (made with [`Self::request_chunk`]) and
    /// sample errors that arrive meanwhile are kept and returned later by
    /// [`Self::next_event`]. A `MessageError` answering this request becomes
    /// [`ClientError::Rejected`]; the session stays usable. If the server ends
    /// the stream first: [`ClientError::SessionClosed`].
    ///
    /// Cancel-safe in the sense that matters: if this future is dropped (for
    /// example by a `tokio::time::timeout`), the request stays outstanding and
    /// its answer is delivered later by [`Self::next_event`].
    pub async fn chunk(&mut self, request: ChunkRequest) -> Result<Chunk> {
        let ticket = self.enqueue_request(request).await?;
        loop {
            match self.receive().await? {
                None => return Err(ClientError::SessionClosed),
                Some((Some(t), event)) if t == ticket => {
                    return match event {
                        SessionEvent::Chunk(chunk) => Ok(chunk),
                        SessionEvent::Error(e) => Err(rejected(e)),
                    };
                }
                Some((_, event)) => self.buffered.push_back(event),
            }
        }
    }

    /// The next event: a buffered one if any, else the next message from the
    /// server. `Ok(None)` once the server has ended the stream.
    pub async fn next_event(&mut self) -> Result<Option<SessionEvent>> {
        if let Some(event) = self.buffered.pop_front() {
            return Ok(Some(event));
        }
        Ok(self.receive().await?.map(|(_, event)| event))
    }

    /// Events already received but not yet returned (see [`Self::chunk`]),
    /// without waiting.
    pub fn take_buffered(&mut self) -> Vec<SessionEvent> {
        self.buffered.drain(..).collect()
    }

    /// Why the request stream is closed: the server ended the call, and its
    /// final status (for example OUT_OF_RANGE "session ended: a message could
    /// not be read") is still unread in the inbound stream. Reads up to it,
    /// keeping any replies before it for [`Self::next_event`]; plain
    /// [`ClientError::SessionClosed`] if the stream ended cleanly or the
    /// status does not come within [`CAUSE_WAIT`].
    async fn closed_cause(&mut self) -> ClientError {
        let drain = async {
            loop {
                match self.receive().await {
                    Ok(Some((_, event))) => self.buffered.push_back(event),
                    Ok(None) => return ClientError::SessionClosed,
                    Err(e) => return e,
                }
            }
        };
        tokio::time::timeout(CAUSE_WAIT, drain).await.unwrap_or(ClientError::SessionClosed)
    }

    /// Reads one message from the stream and does the bookkeeping. Returns the
    /// ticket of the chunk request it answers, if any.
    async fn receive(&mut self) -> Result<Option<(Option<u64>, SessionEvent)>> {
        let message = loop {
            if self.ended {
                return Ok(None);
            }
            match self.inbound.message().await {
                // Heartbeats only prove the server alive, and a reply kind
                // added to the contract after this client was built decodes
                // as an empty oneof: neither answers anything, so both are
                // skipped (the contract's rule for forward compatibility).
                Ok(Some(SessionResponse { message: None | Some(Inbound::Heartbeat(_)) })) => continue,
                // The server moved the session (it drains): the stream ends
                // here, as cleanly as the server ending it.
                Ok(Some(SessionResponse { message: Some(Inbound::Reconnect(_)) })) | Ok(None) => {
                    self.ended = true;
                    return Ok(None);
                }
                Ok(Some(m)) => break m,
                Err(status) => {
                    self.ended = true;
                    return Err(status.into());
                }
            }
        };
        // Everything below is synchronous: a dropped future never leaves the
        // bookkeeping half done.
        match message.message {
            None | Some(Inbound::Heartbeat(_)) | Some(Inbound::Reconnect(_)) => Ok(None),
            Some(Inbound::Ready(_)) => Err(ClientError::protocol("SessionReady received twice")),
            Some(Inbound::Chunk(chunk)) => {
                let Some(front) = self.pending.front().copied() else {
                    return Err(ClientError::protocol(format!(
                        "chunk for step {} received with no chunk request outstanding",
                        chunk.step_index
                    )));
                };
                if chunk.step_index != front.step_index {
                    return Err(ClientError::protocol(format!(
                        "chunk for step {} received while the oldest outstanding request is for step {} \
                         (chunks must answer requests in order)",
                        chunk.step_index, front.step_index
                    )));
                }
                self.pending.pop_front();
                validate_chunk(&self.spec, &chunk)?;
                Ok(Some((Some(front.ticket), SessionEvent::Chunk(chunk))))
            }
            Some(Inbound::Error(e)) => {
                let ticket = if answers_chunk_request(&e) { self.pending.pop_front().map(|p| p.ticket) } else { None };
                Ok(Some((ticket, SessionEvent::Error(e))))
            }
        }
    }

    /// Ends the session: closes the request stream (so the server sees
    /// end-of-stream), then reads until the server ends its side. Returns the
    /// events that were still buffered or arrived meanwhile (for example
    /// answers to outstanding chunk requests).
    ///
    /// Waits for the server; wrap it in a timeout if the server may hang. Any
    /// [`SampleSender`] still alive keeps the request stream open.
    pub async fn close(mut self) -> Result<Vec<SessionEvent>> {
        self.tx = None;
        let mut events: Vec<SessionEvent> = self.buffered.drain(..).collect();
        while let Some((_, event)) = self.receive().await? {
            events.push(event);
        }
        Ok(events)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(field: &str) -> MessageError {
        MessageError { step_index: 1, code: 3, field: field.into(), message: "x".into() }
    }

    #[test]
    fn message_error_attribution() {
        assert!(!answers_chunk_request(&err("sample.joint_positions")));
        assert!(!answers_chunk_request(&err("sample")));
        assert!(!answers_chunk_request(&err("open.actuator_names")));
        assert!(!answers_chunk_request(&err("session_request.sample.tactile")));
        assert!(answers_chunk_request(&err("chunk_request.images")));
        assert!(answers_chunk_request(&err("chunk_request.step_index")));
        assert!(answers_chunk_request(&err("")));
    }
}
