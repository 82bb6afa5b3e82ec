//! Subcommand implementations for the `tacsushi-executor` binary.

pub mod check_pose;
pub mod config;
pub mod inspect;
pub mod label;
pub mod ros_args;
pub mod run;
pub mod teleop;

/// Exit code for a failure that is not about the input lines (an I/O error
/// on stdin or stdout). Usage errors exit 2, as clap does.
pub const EXIT_FAILURE: u8 = 3;
