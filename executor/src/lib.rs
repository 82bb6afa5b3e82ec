//! Robot-side safety core for the Shadow Dexterous Hand Lite.
//!
//! [`hand`] holds the hand model (joint and actuator tables, forward
//! kinematics, self-collision); [`guard`] is the filter every action chunk
//! passes before any target reaches the driver.

#![warn(missing_docs)]

pub mod control;
pub mod driver;
pub mod guard;
pub mod hand;
pub mod record;
pub mod ros;
pub mod sched;
pub mod sim;
pub mod teleop;
