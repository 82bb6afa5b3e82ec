//! `tacsushi-executor`: what runs on the robot's controller. The
//! receding-horizon control loop ([`control`]), the driver trait
//! ([`driver`]) with the simulated hand ([`sim`]) and the real one through
//! Shadow's ROS 1 stack ([`ros`]), the live episode recorder, teleoperation
//! ([`teleop`]) and the servo thread's scheduling ([`sched`]).
//!
//! The hand model and the guard are [`tacsushi_hand`] (re-exported as
//! [`hand`] and [`guard`]); the episode format is `tacsushi-recording`. It
//! must never depend on ONNX Runtime or the server.

#![warn(missing_docs)]

pub mod control;
pub mod driver;
pub mod percentiles;
pub mod record;
pub mod ros;
pub mod sched;
#[cfg(feature = "sim")]
pub mod sim;
pub mod task;
pub mod teleop;

pub use tacsushi_hand as hand;
pub use tacsushi_hand::guard;
