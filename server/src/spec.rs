//! The `ModelSpec` a package implies: what clients discover instead of assuming.

use tacsushi_model::{Fusion, ModelPackage};
use tacsushi_proto::v1::{Actuator, Camera, FusionKind, ModelSpec, TactileLayout};

/// Builds the spec of `package` served on `provider` (for example "cpu").
pub fn model_spec(package: &ModelPackage, provider: &str) -> ModelSpec {
    let m = package.manifest();
    let t = &m.tactile;
    ModelSpec {
        contract_version: tacsushi_proto::CONTRACT_VERSION,
        model_id: m.model.id.clone(),
        model_hash: package.hash().to_owned(),
        horizon: m.chunk.horizon as u32,
        action_dim: m.chunk.action_dim as u32,
        actuators: m.robot.actuators.iter().map(|a| Actuator { name: a.name.clone(), lower: a.lower, upper: a.upper }).collect(),
        joint_names: m.robot.joint_names.clone(),
        cameras: m.cameras.iter().map(|c| Camera { name: c.name.clone(), height: c.height, width: c.width }).collect(),
        tactile: Some(TactileLayout {
            tips: t.tips.clone(),
            taxels_per_tip: t.taxels_per_tip as u32,
            axes: t.axes as u32,
            channels: t.channels() as u32,
            window: t.window as u32,
            sample_rate_hz: t.sample_rate_hz.unwrap_or(0.0),
        }),
        step_period_s: m.chunk.step_period_s,
        default_exec_steps: m.chunk.default_exec_steps as u32,
        fusion: match m.model.fusion {
            Fusion::Gate => FusionKind::Gate,
            Fusion::Concat => FusionKind::Concat,
        } as i32,
        execution_provider: provider.to_owned(),
        max_instruction_bytes: m.tokenizer.max_instruction_bytes as u32,
        max_instruction_tokens: m.tokenizer.max_tokens as u32,
        truncates_long_instructions: m.tokenizer.truncate,
    }
}
