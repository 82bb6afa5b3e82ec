//! What every RPC shares once the model is warm: the package, its spec, and the
//! handle to the inference workers. Turns wire observations into prepared
//! inputs and results into chunks.

use std::sync::Arc;
use std::time::{Duration, Instant};

use tacsushi_model::{InferenceHandle, InputError, JobOutput, ModelPackage, ObservationRef, Prepared};
use tacsushi_proto::v1::{Chunk, Image, ModelSpec, Observation, StageDurations};

use crate::validate;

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

    /// Checks and preprocesses a Predict observation. `prefix` is its field path.
    pub fn prepare_observation(&self, prefix: &str, obs: &Observation) -> Result<Prepared, InputError> {
        let channels = self.channels();
        let window = self.package.tactile().window();
        let field = |f: &str| format!("{prefix}.{f}");
        validate::instruction(&field("instruction"), &obs.instruction, self.package.tokenizer().max_bytes())?;
        validate::finite_vector(&field("joint_positions"), &obs.joint_positions, self.joints(), "one per joint in ModelSpec.joint_names")?;
        validate::tactile_samples(&field("tactile"), &obs.tactile, channels, window)?;
        let samples: Vec<&[f32]> = obs.tactile.chunks_exact(channels).collect();
        self.prepare(prefix, &obs.instruction, &obs.joint_positions, &samples, &obs.images)
    }

    /// Preprocesses checked joints and tactile samples with the wire images.
    pub fn prepare(
        &self,
        prefix: &str,
        instruction: &str,
        joints: &[f32],
        tactile: &[&[f32]],
        images: &[Image],
    ) -> Result<Prepared, InputError> {
        let images = validate::images(&format!("{prefix}.images"), images, &self.package)?;
        let obs = ObservationRef { instruction, joints, tactile, images: &images };
        self.package.prepare(obs).map_err(|e| validate::within(prefix, e))
    }

    /// The reply for `step_index`.
    pub fn chunk(&self, step_index: u64, out: JobOutput, preprocess: Duration, received: Instant) -> Chunk {
        let us = |d: Duration| d.as_micros() as u64;
        Chunk {
            step_index,
            horizon: self.spec.horizon,
            action_dim: self.spec.action_dim,
            targets: out.actions,
            model_hash: self.spec.model_hash.clone(),
            timings: Some(StageDurations {
                queue_us: us(out.queue),
                preprocess_us: us(preprocess),
                backbone_us: us(out.times.backbone),
                tactile_encoder_us: us(out.times.tactile),
                fusion_us: us(out.times.fusion),
                head_us: us(out.times.head),
                total_us: us(received.elapsed()),
                batch_size: out.batch_size as u32,
            }),
        }
    }
}
