//! The `tacsushi.policy.v1.Policy` service.

use std::pin::Pin;
use std::sync::{Arc, OnceLock};
use std::time::Instant;

use tacsushi_proto::v1::policy_server::Policy;
use tacsushi_proto::v1::{Chunk, GetSpecRequest, ModelSpec, PredictRequest, SessionRequest, SessionResponse};
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::metadata::MetadataValue;
use tonic::{Code, Request, Response, Status, Streaming};
use tracing::Instrument;

use crate::arrival::{self, Arrival};
use crate::core::{Core, RequestClock};
use crate::metrics::Metrics;
use crate::status;
use crate::{deadline, prepare, session, transport_cpu};

/// What a call is answered while the model warms up (UNAVAILABLE).
const WARMING_UP: &str = "model is warming up; wait for health SERVING";

/// Replies queued towards one session's client.
const SESSION_OUTBOUND: usize = 16;

/// The gRPC service. Answers UNAVAILABLE until the workers are warm and once
/// shutdown has begun.
#[derive(Clone)]
pub struct PolicyService {
    core: Arc<OnceLock<Arc<Core>>>,
    shutdown: watch::Receiver<bool>,
    metrics: Arc<Metrics>,
    sessions: session::SessionSettings,
}

impl PolicyService {
    /// A service that becomes ready when `core` is set.
    pub fn new(core: Arc<OnceLock<Arc<Core>>>, shutdown: watch::Receiver<bool>, metrics: Arc<Metrics>) -> Self {
        Self { core, shutdown, metrics, sessions: session::SessionSettings::default() }
    }

    /// The same service with these heartbeat and session-age settings.
    pub fn with_sessions(self, heartbeat: std::time::Duration, max_age: Option<std::time::Duration>) -> Self {
        Self { sessions: session::SessionSettings { heartbeat, max_age }, ..self }
    }

    fn core(&self) -> Result<&Arc<Core>, Status> {
        if *self.shutdown.borrow() {
            return Err(status::shutting_down());
        }
        self.core.get().ok_or_else(|| Status::unavailable(WARMING_UP))
    }

    /// The answer to one of the server's own start-up calls that measure the
    /// transport CPU ([`transport_cpu`]): only while warming up, UNAVAILABLE
    /// as any call then, marked for the caller and not counted in
    /// `tacsushi_requests_total`. `None` for every other call (a client that
    /// sets the header once the model is warm is served and counted as usual).
    fn transport_probe(&self, request: &Request<PredictRequest>) -> Option<Status> {
        if self.core.get().is_some() || *self.shutdown.borrow() || !request.metadata().contains_key(transport_cpu::PROBE_HEADER) {
            return None;
        }
        let mut answer = Status::unavailable(WARMING_UP);
        answer.metadata_mut().insert(transport_cpu::PROBE_HEADER, MetadataValue::from_static(transport_cpu::PROBE_ANSWERED));
        Some(answer)
    }

    async fn predict_chunk(&self, request: Request<PredictRequest>, arrival: Arrival) -> Result<Chunk, Status> {
        let core = self.core()?;
        let deadline = deadline::from_metadata(request.metadata(), arrival.headers);
        let obs = request.into_inner().observation.ok_or_else(|| Status::invalid_argument("observation: required"))?;
        // Refused before any image is decoded or preprocessed: under overload
        // a refusal (and the client's retry) must cost almost nothing.
        core.inference.admit(deadline).map_err(|e| status::run_error(&e))?;
        let ticket = core.inference.announce();
        let decoded = Instant::now();
        let prepared = prepare::observation(&core.package, "observation", &obs).map_err(|e| status::invalid(&e))?;
        let clock = RequestClock { received: arrival.headers, body: arrival.body_time(), decoded, preprocess: decoded.elapsed() };
        let pending = ticket.submit(prepared, deadline).map_err(|e| status::run_error(&e))?;
        let out = Core::wait(pending, deadline).await?;
        let (chunk, split) = core.chunk(obs.step_index, out, &clock).inspect_err(|_| self.metrics.withheld())?;
        self.metrics.chunk(&chunk, &split);
        Ok(chunk)
    }
}

type SessionStream = Pin<Box<dyn tokio_stream::Stream<Item = Result<SessionResponse, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl Policy for PolicyService {
    async fn get_spec(&self, _request: Request<GetSpecRequest>) -> Result<Response<ModelSpec>, Status> {
        let result = self.core().map(|core| core.spec.clone());
        self.metrics.request("GetSpec", result.as_ref().map_or_else(Status::code, |_| Code::Ok));
        result.map(Response::new)
    }

    async fn predict(&self, request: Request<PredictRequest>) -> Result<Response<Chunk>, Status> {
        if let Some(answer) = self.transport_probe(&request) {
            return Err(answer);
        }
        let arrival = arrival::of(&request);
        let span = tracing::info_span!("predict", peer = ?request.remote_addr());
        let call = Counted::new(&self.metrics, "Predict");
        let result = self.predict_chunk(request, arrival).instrument(span).await;
        call.answered(result.as_ref().map_or_else(Status::code, |_| Code::Ok));
        result.map(Response::new)
    }

    type SessionStream = SessionStream;

    async fn session(&self, request: Request<Streaming<SessionRequest>>) -> Result<Response<Self::SessionStream>, Status> {
        let core = self.core()?.clone();
        let peer = request.remote_addr();
        let (tx, rx) = mpsc::channel(SESSION_OUTBOUND);
        let task = session::run(core, request.into_inner(), tx, self.shutdown.clone(), self.metrics.clone(), self.sessions);
        tokio::spawn(task.instrument(tracing::info_span!("session", peer = ?peer)));
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }
}

/// Counts one call in `tacsushi_requests_total` exactly once: with its code
/// when answered, or as CANCELLED when its future is dropped first (the client
/// cancelled, or the transport's own deadline timer ended the call).
struct Counted<'a> {
    metrics: &'a Metrics,
    method: &'static str,
    answered: bool,
}

impl<'a> Counted<'a> {
    fn new(metrics: &'a Metrics, method: &'static str) -> Self {
        Self { metrics, method, answered: false }
    }

    fn answered(mut self, code: Code) {
        self.answered = true;
        self.metrics.request(self.method, code);
    }
}

impl Drop for Counted<'_> {
    fn drop(&mut self) {
        if !self.answered {
            self.metrics.request(self.method, Code::Cancelled);
        }
    }
}
