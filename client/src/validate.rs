//! Checks that what the server sent matches the contract.
//!
//! These are pure functions so that the bench, the executor and tests can
//! apply the same rules to chunks they obtained some other way.

use tacsushi_proto::v1::{Chunk, ModelSpec};

use crate::error::{ClientError, Result};

/// Checks that a `ModelSpec` is usable: contract version this client speaks,
/// non-empty chunk shape, one actuator per chunk column, a finite positive
/// step period, and a consistent tactile layout.
///
/// Returns [`ClientError::Protocol`] naming the offending field.
pub fn validate_spec(spec: &ModelSpec) -> Result<()> {
    if spec.contract_version != tacsushi_proto::CONTRACT_VERSION {
        return Err(ClientError::protocol(format!(
            "ModelSpec.contract_version is {}, this client speaks {}",
            spec.contract_version,
            tacsushi_proto::CONTRACT_VERSION
        )));
    }
    if spec.horizon == 0 || spec.action_dim == 0 {
        return Err(ClientError::protocol(format!(
            "ModelSpec chunk shape is {} x {}; both must be positive",
            spec.horizon, spec.action_dim
        )));
    }
    if spec.actuators.len() != spec.action_dim as usize {
        return Err(ClientError::protocol(format!(
            "ModelSpec.actuators has {} entries but action_dim is {}",
            spec.actuators.len(),
            spec.action_dim
        )));
    }
    if !spec.step_period_s.is_finite() || spec.step_period_s <= 0.0 {
        return Err(ClientError::protocol(format!(
            "ModelSpec.step_period_s is {}; it must be a finite number of seconds > 0",
            spec.step_period_s
        )));
    }
    let Some(tactile) = spec.tactile.as_ref() else {
        return Err(ClientError::protocol("ModelSpec.tactile is missing"));
    };
    let product = (tactile.tips.len() as u64).saturating_mul(u64::from(tactile.taxels_per_tip)).saturating_mul(u64::from(tactile.axes));
    if product != u64::from(tactile.channels) {
        return Err(ClientError::protocol(format!(
            "ModelSpec.tactile.channels is {} but tips x taxels_per_tip x axes = {} x {} x {} = {}",
            tactile.channels,
            tactile.tips.len(),
            tactile.taxels_per_tip,
            tactile.axes,
            product
        )));
    }
    if !(tactile.sample_rate_hz.is_finite() && tactile.sample_rate_hz >= 0.0) {
        return Err(ClientError::protocol(format!(
            "ModelSpec.tactile.sample_rate_hz is {}; it must be a rate in Hz > 0, or 0 for a package that declares none",
            tactile.sample_rate_hz
        )));
    }
    Ok(())
}

/// Checks a chunk's shape against the spec: `horizon` and `action_dim` equal
/// the spec's and `targets.len() == horizon * action_dim`.
///
/// Returns [`ClientError::Protocol`] otherwise. Values are not range-checked:
/// chunks are not clamped by the server, the executor owns safety.
pub fn validate_chunk(spec: &ModelSpec, chunk: &Chunk) -> Result<()> {
    if chunk.horizon != spec.horizon || chunk.action_dim != spec.action_dim {
        return Err(ClientError::protocol(format!(
            "chunk for step {} is {} x {}, the spec says {} x {}",
            chunk.step_index, chunk.horizon, chunk.action_dim, spec.horizon, spec.action_dim
        )));
    }
    let want = spec.horizon as usize * spec.action_dim as usize;
    if chunk.targets.len() != want {
        return Err(ClientError::protocol(format!(
            "chunk for step {} has {} targets, want horizon x action_dim = {} x {} = {}",
            chunk.step_index,
            chunk.targets.len(),
            spec.horizon,
            spec.action_dim,
            want
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::payload::example_spec;

    fn good_chunk(spec: &ModelSpec) -> Chunk {
        Chunk {
            step_index: 4,
            horizon: spec.horizon,
            action_dim: spec.action_dim,
            targets: vec![0.0; (spec.horizon * spec.action_dim) as usize],
            model_hash: spec.model_hash.clone(),
            timings: None,
        }
    }

    #[test]
    fn example_spec_is_valid() {
        validate_spec(&example_spec()).unwrap();
    }

    #[test]
    fn accepts_a_well_shaped_chunk() {
        let spec = example_spec();
        validate_chunk(&spec, &good_chunk(&spec)).unwrap();
    }

    #[test]
    fn rejects_wrong_target_count() {
        let spec = example_spec();
        let mut chunk = good_chunk(&spec);
        chunk.targets.pop();
        let err = validate_chunk(&spec, &chunk).unwrap_err();
        assert!(matches!(err, ClientError::Protocol(ref m) if m.contains("207 targets")), "{err}");
    }

    #[test]
    fn rejects_wrong_declared_shape() {
        let spec = example_spec();
        let mut chunk = good_chunk(&spec);
        // Same number of targets, transposed shape: still a contract break.
        chunk.horizon = spec.action_dim;
        chunk.action_dim = spec.horizon;
        assert!(matches!(validate_chunk(&spec, &chunk), Err(ClientError::Protocol(_))));
    }

    #[test]
    fn rejects_bad_specs() {
        let mut spec = example_spec();
        spec.contract_version = 2;
        assert!(matches!(validate_spec(&spec), Err(ClientError::Protocol(_))));

        let mut spec = example_spec();
        spec.actuators.pop();
        assert!(matches!(validate_spec(&spec), Err(ClientError::Protocol(_))));

        let mut spec = example_spec();
        spec.tactile = None;
        assert!(matches!(validate_spec(&spec), Err(ClientError::Protocol(_))));

        let mut spec = example_spec();
        if let Some(t) = spec.tactile.as_mut() {
            t.channels = 200;
        }
        assert!(matches!(validate_spec(&spec), Err(ClientError::Protocol(_))));
        for bad in [f64::INFINITY, f64::NAN, 0.0, -0.05] {
            let mut spec = example_spec();
            spec.step_period_s = bad;
            let err = validate_spec(&spec).unwrap_err();
            assert!(matches!(err, ClientError::Protocol(ref m) if m.contains("step_period_s")), "{bad}: {err}");
        }
        for bad in [f64::INFINITY, f64::NAN, -30.0] {
            let mut spec = example_spec();
            spec.tactile.as_mut().unwrap().sample_rate_hz = bad;
            let err = validate_spec(&spec).unwrap_err();
            assert!(matches!(err, ClientError::Protocol(ref m) if m.contains("sample_rate_hz")), "{bad}: {err}");
        }
        let mut spec = example_spec();
        spec.tactile.as_mut().unwrap().sample_rate_hz = 0.0;
        validate_spec(&spec).unwrap();
    }
}
