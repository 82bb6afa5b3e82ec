//! The start-up and end of a run that `run` and `teleop` share: the hand
//! and camera of `--hand`, the signal handling, the progress line and the
//! summary with its exit status.

use std::io::Write;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use anyhow::Context as _;
use tacsushi_executor::control::{self, RunConfig};
#[cfg(feature = "sim")]
use tacsushi_executor::sim::{CameraView, SimConfig, SimHand};

/// Which hand to drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum HandKind {
    /// The built-in simulated hand (first-order actuators, a rice ball, tactile, top camera).
    Sim,
    /// The real Shadow Hand Lite through Shadow's ROS 1 stack (see the --ros-* flags).
    #[value(name = "shadow-ros")]
    ShadowRos,
}

/// A started hand, its camera, and (for the ROS hand) the driver's timing
/// figures for the summary's `ros` section.
pub type OpenedHand = (
    Box<dyn tacsushi_executor::driver::HandDriver>,
    Box<dyn tacsushi_executor::driver::Camera>,
    Option<tacsushi_executor::ros::FigureSink>,
);

/// The hand driver and camera of `--hand` (`run` and `teleop`); `None` when
/// the ROS hand refused to start (said on stderr: exit 1, nothing commanded).
pub fn open_hand(
    kind: HandKind,
    sim_seed: u64,
    ros: &super::ros_args::RosArgs,
    config: &mut RunConfig,
) -> anyhow::Result<Option<OpenedHand>> {
    Ok(match kind {
        #[cfg(not(feature = "sim"))]
        HandKind::Sim => {
            let _ = sim_seed;
            eprintln!("tacsushi-executor: --hand sim cannot start: {}", tacsushi_executor::task::WITHOUT_SIM);
            None
        }
        #[cfg(feature = "sim")]
        HandKind::Sim => {
            let hand = SimHand::new(SimConfig { seed: sim_seed, ..SimConfig::default() }).context("cannot set up the simulated hand")?;
            let camera = hand.camera(CameraView::top());
            Some((
                Box::new(hand) as Box<dyn tacsushi_executor::driver::HandDriver>,
                Box::new(camera) as Box<dyn tacsushi_executor::driver::Camera>,
                None,
            ))
        }
        HandKind::ShadowRos => match super::ros_args::hand(ros, config.servo_hz, config)? {
            Ok((driver, camera, figures)) => Some((driver, camera, Some(figures))),
            Err(refusal) => {
                eprintln!("tacsushi-executor: --hand shadow-ros cannot start: {refusal}");
                None
            }
        },
    })
}

/// Writes a progress line to stderr: over the previous one on a terminal
/// (`live`), else one line every 2 s.
pub fn progress_line(live: bool, elapsed_s: f64, line: &str) {
    let mut err = std::io::stderr();
    if live {
        let _ = write!(err, "\r{line}");
    } else if ((elapsed_s * 4.0).round() as u64).is_multiple_of(8) {
        let _ = writeln!(err, "{line}");
    }
    let _ = err.flush();
}

/// Prints a run's summary: one JSON object on stdout with `--json`, else the
/// human text; the failure, if any, also as one line on stderr (where a
/// script or the journal looks for it). Returns the exit status the summary
/// stands for ([`super::run_status`]).
pub fn print_summary(summary: &control::RunSummary, json: bool) -> anyhow::Result<u8> {
    if json {
        println!("{}", serde_json::to_string_pretty(summary)?);
    } else {
        println!("{}", summary.human());
    }
    let failure = summary.failure_kind();
    if let Some(why) = &failure {
        eprintln!("tacsushi-executor: {why}");
    }
    Ok(super::run_status(failure.as_ref()))
}

/// Stops the run on Ctrl-C and SIGTERM (the flag the servo loop watches).
pub fn stop_on_signals() -> anyhow::Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGINT, stop.clone()).context("cannot watch Ctrl-C")?;
    signal_hook::flag::register(signal_hook::consts::SIGTERM, stop.clone()).context("cannot watch SIGTERM")?;
    Ok(stop)
}
