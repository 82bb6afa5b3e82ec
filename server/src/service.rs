//! The `tacsushi.policy.v1.Policy` service.

use std::pin::Pin;
use std::sync::{Arc, OnceLock};
use std::time::Instant;

use tacsushi_proto::v1::policy_server::Policy;
use tacsushi_proto::v1::{Chunk, GetSpecRequest, ModelSpec, PredictRequest, SessionRequest, SessionResponse};
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

use crate::core::Core;
use crate::prepare;
use crate::session;
use crate::status;

/// Replies queued towards one session's client.
const SESSION_OUTBOUND: usize = 16;

/// The gRPC service. Answers UNAVAILABLE until the workers are warm.
#[derive(Clone)]
pub struct PolicyService {
    core: Arc<OnceLock<Arc<Core>>>,
    shutdown: watch::Receiver<bool>,
}

impl PolicyService {
    /// A service that becomes ready when `core` is set.
    pub fn new(core: Arc<OnceLock<Arc<Core>>>, shutdown: watch::Receiver<bool>) -> Self {
        Self { core, shutdown }
    }

    fn core(&self) -> Result<&Arc<Core>, Status> {
        self.core.get().ok_or_else(|| Status::unavailable("model is warming up; wait for health SERVING"))
    }
}

type SessionStream = Pin<Box<dyn tokio_stream::Stream<Item = Result<SessionResponse, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl Policy for PolicyService {
    async fn get_spec(&self, _request: Request<GetSpecRequest>) -> Result<Response<ModelSpec>, Status> {
        Ok(Response::new(self.core()?.spec.clone()))
    }

    async fn predict(&self, request: Request<PredictRequest>) -> Result<Response<Chunk>, Status> {
        let received = Instant::now();
        let core = self.core()?;
        let obs = request
            .into_inner()
            .observation
            .ok_or_else(|| Status::invalid_argument("observation: required"))?;
        let t = Instant::now();
        let prepared = prepare::observation(&core.package, "observation", &obs).map_err(|e| status::invalid(&e))?;
        let preprocess = t.elapsed();
        let out = core.inference.infer(prepared).await.map_err(|e| status::run_error(&e))?;
        Ok(Response::new(core.chunk(obs.step_index, out, preprocess, received)))
    }

    type SessionStream = SessionStream;

    async fn session(&self, request: Request<Streaming<SessionRequest>>) -> Result<Response<Self::SessionStream>, Status> {
        let core = self.core()?.clone();
        let peer = request.remote_addr();
        let (tx, rx) = mpsc::channel(SESSION_OUTBOUND);
        let task = session::run(core, request.into_inner(), tx, self.shutdown.clone());
        tokio::spawn(task.instrument(tracing::info_span!("session", peer = ?peer)));
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }
}
