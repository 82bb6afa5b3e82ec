//! `--hand shadow-ros`: the real Shadow Hand Lite through Shadow's ROS 1 stack.
//!
//! [`RosHand`] is a [`HandDriver`](crate::driver::HandDriver) that is a native
//! ROS 1 node (roslibrust: XML-RPC to the master, TCPROS to the publishers,
//! on its own small tokio runtime). It is generic over roslibrust's
//! [`Ros`](roslibrust::Ros) trait at construction ([`RosHand::start`]), so the
//! unit tests drive it through roslibrust's mock backend.
//!
//! - **State**: `/joint_states` (`sensor_msgs/JointState`), the 16 Lite joints
//!   matched by name (`rh_` prefix configurable), other joints ignored; the
//!   actuator view J0 = J1 + J2 is computed by the loop as for the sim.
//! - **Tactile**: `/rh/tactile` (`sr_robot_msgs/MSTAll`), slots FF, MF, RF, TH
//!   to the 204 channels (see [`mapping::tactile_from_mstall`]). A tip that is
//!   disabled or in error refuses the start, or stops the run, naming the tip;
//!   it is never read as zero touch.
//! - **Commands** (only what the loop hands to [`HandDriver::command`](crate::driver::HandDriver::command),
//!   i.e. guarded targets): one `trajectory_msgs/JointTrajectory` per servo
//!   tick on `/rh_trajectory_controller/command` (default), or the 13
//!   `std_msgs/Float64` position-controller topics ([`CommandMode`]).
//! - **Startup checks** ([`RosHand::connect`]), each one line naming the
//!   topic or joint: the master answers; the topics carry the expected types;
//!   `/joint_states` delivers all 16 names; tactile arrives with every tip OK;
//!   `/calibrated` is true when it is published; the hand is at rest.
//! - **While running**: a joint state or tactile sample older than
//!   [`RosHandConfig::stale_after`], or a master that stopped answering, makes
//!   [`HandDriver::read`](crate::driver::HandDriver::read) fail with the
//!   transient [`DriverError::Stale`](crate::driver::DriverError::Stale): the
//!   loop commands nothing that tick (the hand holds) and records it. Lasting
//!   longer than [`RosHandConfig::loss_timeout`] it becomes a non-transient
//!   error and the run stops with `stopped_because` naming the stream.
//! - **Cameras** ([`RosHandConfig::cameras`], `--camera NAME=TOPIC`): one
//!   subscription per camera on the same node, `sensor_msgs/CompressedImage`
//!   (JPEG/PNG) or `sensor_msgs/Image` (rgb8/bgr8) as the master lists it; a
//!   camera topic that is not published, or sends nothing decodable, refuses
//!   the start naming it. [`RosHand::cameras`] hands out the frames
//!   ([`RosCameras`]); one older than [`RosHandConfig::camera_max_age`] is refused.
//!   A camera whose latest frame is older than that is a stale stream like the
//!   others: `read` fails with `Stale` (the hand holds, no chunk is asked for),
//!   and past `loss_timeout` (or the maximum age, if longer) the run stops
//!   naming the camera.

// Without the `ros` feature nothing subscribes to a camera topic.
#[cfg_attr(not(feature = "ros"), allow(dead_code))]
mod camera;
#[cfg(feature = "ros")]
mod driver;
mod figures;
#[cfg(feature = "ros")]
pub mod mapping;
#[cfg(feature = "ros")]
pub mod msgs;
#[cfg(all(test, feature = "ros"))]
mod tests;
#[cfg(not(feature = "ros"))]
mod unavailable;

pub use camera::{PlaceholderCamera, RosCameraConfig, RosCameras};
#[cfg(feature = "ros")]
pub use driver::{RosHand, RosHandError};
pub use figures::{FigureSink, RosFigures};
#[cfg(not(feature = "ros"))]
pub use unavailable::{RosHand, RosHandError};

use std::time::Duration;

/// Why a build without the `ros` feature refuses `--hand shadow-ros`.
pub const WITHOUT_ROS: &str = "this tacsushi-executor was built without the `ros` feature, so it has no driver for the \
                               real hand: build it with the default features (cargo build --release -p tacsushi-executor)";

/// Which of Shadow's two command paths is live on the hand (never both).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum CommandMode {
    /// One `JointTrajectory` per tick on the trajectory controller (Shadow's default, `hand_trajectory:=true`).
    Trajectory,
    /// 13 `Float64` position-controller topics (`hand_trajectory:=false`).
    Position,
}

impl CommandMode {
    /// Both command paths, in the order the CLI lists them.
    pub const ALL: [CommandMode; 2] = [CommandMode::Trajectory, CommandMode::Position];

    /// Lowercase name (`trajectory`, `position`).
    pub fn as_str(self) -> &'static str {
        match self {
            CommandMode::Trajectory => "trajectory",
            CommandMode::Position => "position",
        }
    }
}

/// Everything [`RosHand`] needs; [`RosHandConfig::new`] fills Shadow's defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct RosHandConfig {
    /// The master's URI, e.g. `http://127.0.0.1:11311`.
    pub master_uri: String,
    /// This node's name on the graph.
    pub node_name: String,
    /// Joint-name prefix (`rh_` on a right hand).
    pub prefix: String,
    /// Joint-state topic.
    pub joint_states_topic: String,
    /// The period the hand publishes joint states at (Shadow: 125 Hz); the
    /// jitter figures are deviations from it.
    pub joint_states_period: Duration,
    /// Tactile topic (`sr_robot_msgs/MSTAll`).
    pub tactile_topic: String,
    /// Calibration flag topic (`std_msgs/Bool`), checked when published.
    pub calibrated_topic: String,
    /// Trajectory controller command topic.
    pub trajectory_topic: String,
    /// Command path.
    pub command_mode: CommandMode,
    /// The servo period (the loop's tick).
    pub servo_period: Duration,
    /// A sample older than this is stale: the tick commands nothing.
    pub stale_after: Duration,
    /// Stale (or no master answer) for this long stops the run.
    pub loss_timeout: Duration,
    /// How long each startup check waits for its topic.
    pub startup_timeout: Duration,
    /// `time_from_start` of the one trajectory point sent per tick.
    pub lookahead: Duration,
    /// How long the at-rest check watches the joints.
    pub rest_window: Duration,
    /// Largest motion (rad, max - min of any joint) over `rest_window` that still counts as at rest.
    pub rest_tolerance_rad: f64,
    /// How often the master is asked whether it is still there.
    pub master_poll: Duration,
    /// The cameras to subscribe (spec name and topic); empty: none.
    pub cameras: Vec<RosCameraConfig>,
    /// A camera frame older than this (since it arrived) is refused, never
    /// sent to the policy; meanwhile the hand holds.
    pub camera_max_age: Duration,
}

impl RosHandConfig {
    /// Shadow's topics and names with timing derived from the servo period:
    /// stale after 3 periods, a 2-period lookahead, stop after 0.5 s of loss.
    pub fn new(master_uri: impl Into<String>, servo_period: Duration) -> Self {
        Self {
            master_uri: master_uri.into(),
            node_name: "/tacsushi_executor".into(),
            prefix: "rh_".into(),
            joint_states_topic: "/joint_states".into(),
            joint_states_period: Duration::from_millis(8),
            tactile_topic: "/rh/tactile".into(),
            calibrated_topic: "/calibrated".into(),
            trajectory_topic: "/rh_trajectory_controller/command".into(),
            command_mode: CommandMode::Trajectory,
            servo_period,
            stale_after: servo_period * 3,
            loss_timeout: Duration::from_millis(500),
            startup_timeout: Duration::from_secs(5),
            lookahead: servo_period * 2,
            rest_window: Duration::from_millis(300),
            rest_tolerance_rad: 0.01,
            master_poll: Duration::from_millis(200),
            cameras: Vec::new(),
            camera_max_age: Duration::from_millis(200),
        }
    }

    /// How many consecutive transient read failures the servo loop should
    /// tolerate so that the driver's own `loss_timeout` (for a camera: or its
    /// maximum age, if longer) decides when to stop (one stale read per tick,
    /// plus slack for late ticks).
    pub fn max_stale_reads(&self) -> u32 {
        let lost = self.loss_timeout.max(if self.cameras.is_empty() { Duration::ZERO } else { self.camera_max_age });
        let ticks = lost.as_secs_f64() / self.servo_period.as_secs_f64().max(1e-6);
        (ticks.ceil() as u32).saturating_mul(2).saturating_add(3)
    }
}

/// The master URI the way roscpp picks it: the flag, else `ROS_MASTER_URI`,
/// else `http://127.0.0.1:11311` (clap resolves the first two).
pub const DEFAULT_MASTER_URI: &str = "http://127.0.0.1:11311";
