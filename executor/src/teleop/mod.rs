//! Teleoperated demonstrations: the operator as a source of targets.
//!
//! The paper collects demonstrations by bare-hand teleoperation: hand
//! landmarks from a tracker ([`landmarks`]) are retargeted to the 13
//! actuators with per-actuator gains and offsets ([`retarget`]), then each
//! target passes the paper's filter at up to 10 Hz and is interpolated to the
//! servo rate ([`filter`], through [`hermite`]). Everything after that (guard, driver, recording)
//! is the executor's: the servo loop takes the operator as its target
//! source in [`crate::control::teleop`] (`tacsushi-executor teleop`);
//! [`calibrate`] fits a calibration to one operator (`teleop calibrate`).

pub mod calibrate;
pub mod filter;
pub mod hermite;
pub mod landmarks;
pub mod retarget;
pub mod source;
pub mod synthetic;
