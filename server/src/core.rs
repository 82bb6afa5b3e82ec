//! What every RPC shares once the model is warm: the package, its spec, and the
//! handle to the inference workers. Turns results into chunks.

use std::sync::Arc;
use std::time::{Duration, Instant};

use tacsushi_model::{InferenceHandle, JobOutput, ModelPackage, Pending};
use tacsushi_proto::v1::{Chunk, ModelSpec, StageDurations};
use tonic::Status;

use crate::status;

/// Where one request's time went before and around its stages, for
/// `StageDurations` and the metrics that split `outside_us`.
#[derive(Debug, Clone, Copy)]
pub struct RequestClock {
    /// When the call's headers (Predict) or the message (Session) arrived.
    pub received: Instant,
    /// Headers to the request body's last data frame: the body on the wire
    /// (Predict; zero for a Session message, which arrives whole).
    pub body: Duration,
    /// When the handler had the decoded request (Predict: after the body was
    /// read and decoded; Session: the same as `received`).
    pub decoded: Instant,
    /// Checks and preprocessing.
    pub preprocess: Duration,
}

/// The known parts of a request's `outside_us` (beside it, not in it: the
/// body's time on the wire, `receive_us`). The rest of `outside_us` is
/// submitting, the batch's own work beyond its graphs (gathering,
/// un-normalising: the `batch_other` stage of the metrics) and building the
/// reply; the worker's wake-up for the job is inside `queue_us`.
#[derive(Debug, Clone, Copy, Default)]
pub struct OutsideSplit {
    /// Body's last data frame to decoded request: decoding it and tonic's
    /// dispatch to the handler (Predict).
    pub decode: Duration,
    /// Batch finished to reply built: the worker's reply waking this call's task.
    pub reply: Duration,
}

/// Shared, read-only serving state.
pub struct Core {
    pub package: Arc<ModelPackage>,
    pub spec: ModelSpec,
    pub inference: InferenceHandle,
}

impl Core {
    /// Joint count the model expects.
    pub fn joints(&self) -> usize {
        self.spec.joint_names.len()
    }

    /// Raw tactile channels per sample.
    pub fn channels(&self) -> usize {
        self.package.tactile().channels()
    }

    /// Waits for a submitted job. With a deadline, answers DEADLINE_EXCEEDED
    /// when it passes; dropping `pending` then tells the worker to skip the
    /// job if it has not started.
    pub async fn wait(pending: Pending, deadline: Option<Instant>) -> Result<JobOutput, Status> {
        let result = match deadline {
            Some(d) => tokio::time::timeout_at(d.into(), pending.wait()).await.map_err(|_| status::deadline_passed())?,
            None => pending.wait().await,
        };
        result.map_err(|e| status::run_error(&e))
    }

    /// The reply for `step_index`, or INTERNAL when a target is not finite:
    /// a NaN or infinite action is a model fault (an fp16 overflow, a bad
    /// export), never an answer to hand to a robot.
    pub fn chunk(&self, step_index: u64, out: JobOutput, clock: &RequestClock) -> Result<(Chunk, OutsideSplit), Status> {
        if let Some(i) = out.actions.iter().position(|v| !v.is_finite()) {
            let dim = (self.spec.action_dim as usize).max(1);
            let actuator = self.spec.actuators.get(i % dim).map_or("?", |a| a.name.as_str());
            return Err(status::non_finite(i / dim, actuator, out.actions[i]));
        }
        let us = |d: Duration| d.as_micros() as u64;
        let total = clock.received.elapsed();
        let split = OutsideSplit {
            decode: clock.decoded.saturating_duration_since(clock.received).saturating_sub(clock.body),
            reply: out.finished.elapsed(),
        };
        let stages = clock.body + out.queue + clock.preprocess + out.times.graphs();
        let chunk = Chunk {
            step_index,
            horizon: self.spec.horizon,
            action_dim: self.spec.action_dim,
            targets: out.actions,
            model_hash: self.spec.model_hash.clone(),
            timings: Some(StageDurations {
                queue_us: us(out.queue),
                preprocess_us: us(clock.preprocess),
                backbone_us: us(out.times.backbone),
                tactile_encoder_us: us(out.times.tactile),
                fusion_us: us(out.times.fusion),
                head_us: us(out.times.head),
                total_us: us(total),
                batch_size: out.batch_size as u32,
                outside_us: us(total.saturating_sub(stages)),
                receive_us: us(clock.body),
            }),
        };
        Ok((chunk, split))
    }
}
