//! The `--hand shadow-ros` flags of `tacsushi-executor run` (kept apart from
//! `run.rs` so the ROS settings live in one place).

use std::net::Ipv4Addr;
use std::time::Duration;

use anyhow::bail;
use clap::Args;
use tacsushi_executor::driver::{Camera, HandDriver};
use tacsushi_executor::ros::{CommandMode, DEFAULT_MASTER_URI, FigureSink, PlaceholderCamera, RosCameraConfig, RosHand, RosHandConfig};

/// Settings of the real hand through Shadow's ROS 1 stack.
#[derive(Debug, Args)]
pub struct RosArgs {
    /// shadow-ros: the ROS master (this flag, else ROS_MASTER_URI). This node's own
    /// address follows ROS_HOSTNAME, else ROS_IP, else the host name, as roscpp.
    #[arg(long, env = "ROS_MASTER_URI", default_value = DEFAULT_MASTER_URI, value_name = "URI")]
    ros_master_uri: String,

    /// shadow-ros: trajectory (one JointTrajectory per tick, Shadow's default) or
    /// position (the 13 per-joint position controllers). Must match what the hand runs.
    #[arg(long, default_value = "trajectory", value_parser = super::named_parser(CommandMode::ALL, CommandMode::as_str))]
    command_mode: CommandMode,

    /// shadow-ros: joint-name prefix of the hand (rh_ right, lh_ left).
    #[arg(long, default_value = "rh_", value_name = "PREFIX")]
    joint_prefix: String,

    /// shadow-ros: joint-state topic.
    #[arg(long, default_value = "/joint_states", value_name = "TOPIC")]
    joint_states_topic: String,

    /// shadow-ros: tactile topic (sr_robot_msgs/MSTAll).
    #[arg(long, default_value = "/rh/tactile", value_name = "TOPIC")]
    tactile_topic: String,

    /// shadow-ros: trajectory controller command topic.
    #[arg(long, default_value = "/rh_trajectory_controller/command", value_name = "TOPIC")]
    trajectory_topic: String,

    /// shadow-ros: a joint state or tactile sample older than this holds the hand
    /// [default: 3 servo periods].
    #[arg(long, value_parser = humantime::parse_duration, value_name = "DURATION")]
    ros_stale_after: Option<Duration>,

    /// shadow-ros: stale streams (or a silent master) for this long stop the run.
    #[arg(long, default_value = "500ms", value_parser = humantime::parse_duration, value_name = "DURATION")]
    ros_loss_timeout: Duration,

    /// shadow-ros: how long each startup check waits for its topic.
    #[arg(long, default_value = "5s", value_parser = humantime::parse_duration, value_name = "DURATION")]
    ros_startup_timeout: Duration,

    /// shadow-ros: the ROS topic of a camera the model declares, NAME=TOPIC (or
    /// NAME=ros:TOPIC), once per camera; sensor_msgs/CompressedImage (JPEG, PNG) or
    /// sensor_msgs/Image (rgb8, bgr8), resized to the spec's size. A later --camera of
    /// the same NAME replaces an earlier one (or the config file's).
    #[arg(long = "camera", value_name = "NAME=TOPIC", value_parser = clap::value_parser!(RosCameraConfig))]
    pub cameras: Vec<RosCameraConfig>,

    /// shadow-ros: a camera frame older than this (since it arrived) is never sent to
    /// the policy: the hand holds meanwhile, and a camera stale for longer than
    /// --ros-loss-timeout (or this, if longer) stops the run.
    #[arg(long, default_value = "200ms", value_parser = humantime::parse_duration, value_name = "DURATION")]
    camera_max_age: Duration,

    /// shadow-ros: send uniform grey frames for the cameras the model declares instead
    /// of ROS cameras (bring-up only: the policy sees no scene).
    #[arg(long, conflicts_with = "cameras")]
    pub camera_placeholder: bool,
}

/// Why `--hand shadow-ros` will not start without cameras (said by
/// `config-check`, `run` and the driver's start alike).
pub const NO_CAMERA: &str = "no camera given: pass --camera NAME=TOPIC for each camera the model declares \
                             (or --camera-placeholder to send grey frames, bring-up only; the policy sees no scene)";

impl RosArgs {
    /// What this machine's environment must give the ROS node (checked only
    /// for `--hand shadow-ros`: a sim run does not read it). roscpp takes
    /// ROS_HOSTNAME first, then ROS_IP; roslibrust does the same but only
    /// with IPv4 in ROS_IP: say so here rather than deep in the node.
    pub fn check_environment(&self) -> anyhow::Result<()> {
        if std::env::var_os("ROS_HOSTNAME").is_none()
            && let Ok(ip) = std::env::var("ROS_IP")
            && ip.parse::<Ipv4Addr>().is_err()
        {
            bail!(
                "ROS_IP={ip:?} is not an IPv4 address (only IPv4 is supported); set ROS_IP to this machine's IPv4 address, or ROS_HOSTNAME"
            );
        }
        Ok(())
    }

    /// The driver configuration for a servo rate of `servo_hz`, refusing
    /// settings that cannot work with a message naming the flag.
    pub fn config(&self, servo_hz: f64) -> anyhow::Result<RosHandConfig> {
        if !(self.ros_master_uri.starts_with("http://") && self.ros_master_uri.len() > "http://".len()) {
            bail!("--ros-master-uri / ROS_MASTER_URI {:?} must look like http://HOST:PORT", self.ros_master_uri);
        }
        if !(servo_hz.is_finite() && servo_hz > 0.0) {
            bail!("--servo-hz {servo_hz} must be above zero");
        }
        let period = Duration::from_secs_f64(1.0 / servo_hz);
        let mut c = RosHandConfig::new(self.ros_master_uri.clone(), period);
        c.command_mode = self.command_mode;
        c.prefix = self.joint_prefix.clone();
        c.joint_states_topic = self.joint_states_topic.clone();
        c.tactile_topic = self.tactile_topic.clone();
        c.trajectory_topic = self.trajectory_topic.clone();
        if let Some(s) = self.ros_stale_after {
            c.stale_after = s;
        }
        c.loss_timeout = self.ros_loss_timeout;
        // The last --camera of a name wins (a flag replaces the config file's).
        for cam in &self.cameras {
            c.cameras.retain(|k| k.name != cam.name);
            c.cameras.push(cam.clone());
        }
        if self.camera_max_age.is_zero() {
            bail!("--camera-max-age must be above zero");
        }
        c.camera_max_age = self.camera_max_age;
        c.startup_timeout = self.ros_startup_timeout;
        if c.stale_after.is_zero() || c.loss_timeout < c.stale_after {
            bail!(
                "--ros-loss-timeout ({:?}) must be at least --ros-stale-after ({:?}), which must be above zero",
                c.loss_timeout,
                c.stale_after
            );
        }
        for (flag, topic) in [
            ("--joint-states-topic", &c.joint_states_topic),
            ("--tactile-topic", &c.tactile_topic),
            ("--trajectory-topic", &c.trajectory_topic),
        ] {
            if !topic.starts_with('/') {
                bail!("{flag} {topic:?} must be a global name starting with '/'");
            }
        }
        Ok(c)
    }
}

/// A started hand driver, the camera that goes with it, and the driver's
/// timing figures (for the summary's `ros` section).
pub type HandAndCamera = (Box<dyn HandDriver>, Box<dyn Camera>, FigureSink);

/// The ROS hand and its camera, after the startup checks; `Ok(Err(line))` is
/// a refusal to start (exit 1, nothing commanded), `Err` a usage error.
/// Sets the loop's tolerance of stale reads so the driver's loss timeout
/// decides when a lasting loss stops the run.
pub fn hand(
    args: &RosArgs,
    servo_hz: f64,
    run: &mut tacsushi_executor::control::RunConfig,
) -> anyhow::Result<Result<HandAndCamera, String>> {
    args.check_environment()?;
    let config = args.config(servo_hz)?;
    if config.cameras.is_empty() && !args.camera_placeholder {
        return Ok(Err(NO_CAMERA.into()));
    }
    run.max_driver_timeouts = config.max_stale_reads();
    let uri = config.master_uri.clone();
    match RosHand::connect(config) {
        Ok(hand) => {
            tracing::info!(master = %uri, "shadow-ros: startup checks passed");
            let camera: Box<dyn Camera> = if args.camera_placeholder { Box::new(PlaceholderCamera) } else { Box::new(hand.cameras()) };
            let figures = hand.figures();
            Ok(Ok((Box::new(hand), camera, figures)))
        }
        Err(e) => Ok(Err(e.to_string())),
    }
}
