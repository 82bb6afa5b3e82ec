//! Actuator dynamics: a first-order lag per actuator with a velocity cap.
//!
//! Each actuator follows its (clamped) target as `dx/dt = (target - x) / tau`,
//! integrated exactly over each substep (`x += (target - x)(1 - e^(-h/tau))`),
//! and the change per substep is capped at `v_max * h` with `v_max` the
//! actuator table's velocity limit (URDF limits; J0 uses 2.0 rad/s, see
//! [`crate::hand::actuators::ActuatorInfo::velocity`]). Positions stay inside
//! the actuator limits.

use crate::driver::DriverError;
use crate::hand::{ACTUATOR_COUNT, Actuator, ActuatorVector};

/// Positions and targets of the 13 actuators.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Actuators {
    pub(crate) position: ActuatorVector,
    pub(crate) target: ActuatorVector,
    tau: [f64; ACTUATOR_COUNT],
}

/// Clamps every entry to its actuator's limits, refusing non-finite values.
pub(crate) fn clamp_targets(targets: &ActuatorVector) -> Result<ActuatorVector, DriverError> {
    let mut out = [0.0; ACTUATOR_COUNT];
    for (i, a) in Actuator::ALL.into_iter().enumerate() {
        let v = targets[i];
        if !v.is_finite() {
            return Err(DriverError::NonFiniteTarget { actuator: a.name(), value: v });
        }
        out[i] = a.limits().clamp(v);
    }
    Ok(out)
}

impl Actuators {
    /// At rest at `initial` (already clamped by the caller), targets equal to it.
    pub(crate) fn new(initial: ActuatorVector, tau: [f64; ACTUATOR_COUNT]) -> Self {
        Self { position: initial, target: initial, tau }
    }

    /// Advances by `h` seconds (`h > 0`).
    pub(crate) fn step(&mut self, h: f64) {
        for (i, a) in Actuator::ALL.into_iter().enumerate() {
            let x = self.position[i];
            let alpha = -(-h / self.tau[i]).exp_m1(); // 1 - e^(-h/tau), precise for small h
            let cap = a.velocity_limit() * h;
            let dx = ((self.target[i] - x) * alpha).clamp(-cap, cap);
            self.position[i] = a.limits().clamp(x + dx);
        }
    }
}
