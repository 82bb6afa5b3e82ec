//! A build without the `ros` feature (no roslibrust): `--hand shadow-ros`
//! is refused at start with a message saying how to get it. The types keep
//! their names so the CLI is the same in both builds; [`RosHand`] has no
//! values, so nothing here can ever command a hand.

use super::{FigureSink, RosCameras, RosHandConfig};
use crate::driver::{DriverError, HandDriver, SensorReading};
use crate::hand::ActuatorVector;

/// The ROS hand of a build without the `ros` feature: it cannot be made.
#[derive(Debug)]
pub enum RosHand {}

/// Why the ROS hand cannot start in this build.
#[derive(Debug, thiserror::Error)]
pub enum RosHandError {
    /// Built with `--no-default-features` (or without `ros`).
    #[error("{}", super::WITHOUT_ROS)]
    NotBuilt,
}

impl RosHand {
    /// Always refuses: there is no ROS driver in this build.
    pub fn connect(_config: RosHandConfig) -> Result<Self, RosHandError> {
        Err(RosHandError::NotBuilt)
    }

    /// Unreachable (no value of this type exists).
    pub fn figures(&self) -> FigureSink {
        match *self {}
    }

    /// Unreachable (no value of this type exists).
    pub fn cameras(&self) -> RosCameras {
        match *self {}
    }
}

impl HandDriver for RosHand {
    fn read(&mut self) -> Result<SensorReading, DriverError> {
        match *self {}
    }

    fn command(&mut self, _targets: &ActuatorVector) -> Result<(), DriverError> {
        match *self {}
    }

    fn name(&self) -> &str {
        match *self {}
    }
}
