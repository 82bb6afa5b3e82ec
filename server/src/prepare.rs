//! Wire observations to model inputs: the field-level checks of
//! [`crate::validate`], then the package's preprocessing. The server, the
//! tests and the benchmarks' in-process floor all go through here, so the
//! floor measures exactly what a Predict does before inference.

use tacsushi_model::{InputError, Instruction, ModelPackage, ObservationRef, Prepared};
use tacsushi_proto::v1::{Image, Observation};

use crate::{tactile_window, validate};

/// Checks and preprocesses a Predict observation. `prefix` is its field path
/// in errors (for example `observation`).
pub fn observation(package: &ModelPackage, prefix: &str, obs: &Observation) -> Result<Prepared, InputError> {
    let channels = package.tactile().channels();
    let window = package.tactile().window();
    let joints = package.manifest().robot.joint_names.len();
    let field = |f: &str| format!("{prefix}.{f}");
    validate::instruction(&field("instruction"), &obs.instruction, package.tokenizer().max_bytes())?;
    validate::finite_vector(&field("joint_positions"), &obs.joint_positions, joints, "one per joint in ModelSpec.joint_names")?;
    let n = validate::tactile_samples(&field("tactile"), &obs.tactile, channels, window)?;
    tactile_window::check_predict(&field("tactile_timestamps_ns"), &obs.tactile_timestamps_ns, n, package.tactile().sample_rate_hz())?;
    let samples: Vec<&[f32]> = obs.tactile.chunks_exact(channels).collect();
    parts(package, prefix, Instruction::Text(&obs.instruction), &obs.joint_positions, &samples, &obs.images)
}

/// Preprocesses already-checked joints and tactile samples with the wire
/// images (mapped onto the package's cameras and checked here).
pub fn parts(
    package: &ModelPackage,
    prefix: &str,
    instruction: Instruction<'_>,
    joints: &[f32],
    tactile: &[&[f32]],
    images: &[Image],
) -> Result<Prepared, InputError> {
    let images = validate::images(&format!("{prefix}.images"), images, package)?;
    let obs = ObservationRef { instruction, joints, tactile, images: &images.images };
    package.prepare(obs).map_err(|e| validate::within(prefix, images.wire_field(e)))
}
