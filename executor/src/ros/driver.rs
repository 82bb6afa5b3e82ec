//! The node behind [`RosHand`]: subscriber tasks that keep the latest usable
//! sample of each stream, a master watchdog and a publisher task, all on a
//! small tokio runtime the driver owns; and the blocking
//! [`HandDriver`] side the servo thread calls.

use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use roslibrust::{GraphProvider, Publish, Ros, RosMessageType, Subscribe};
use tokio::sync::mpsc;

use super::camera::{CameraFeeds, Encoded, RosCameras, decode};
use super::figures::FigureSink;
use super::mapping::{
    JointStateError, JointStateMap, TactileError, TactileSample, position_commands, position_topics, tactile_from_mstall,
    trajectory_command,
};
use super::msgs::{sensor_msgs, sr_robot_msgs, std_msgs, trajectory_msgs};
use super::{CommandMode, RosHandConfig};
use crate::driver::{DriverError, HandDriver, SensorReading};
use crate::hand::{ACTUATOR_COUNT, Actuator, ActuatorVector, JOINT_COUNT, JointVector, actuator_limits};

/// The driver's name in logs and errors.
const NAME: &str = "shadow-ros";
/// Consecutive subscriber errors after which a stream counts as ended.
const MAX_SUBSCRIBER_ERRORS: u32 = 100;

/// Why the ROS hand could not start. Each message is one line naming the
/// topic, joint or setting at fault.
#[derive(Debug, thiserror::Error)]
pub enum RosHandError {
    /// The master did not answer.
    #[error("ROS master {uri} is not reachable: {detail} (start roscore there, or set --ros-master-uri / ROS_MASTER_URI)")]
    Master {
        /// The URI tried.
        uri: String,
        /// What failed.
        detail: String,
    },
    /// The tokio runtime could not be built.
    #[error("cannot start the ROS runtime: {0}")]
    Runtime(String),
    /// A topic is registered with another message type.
    #[error("{topic} is published as {found}, expected {expected}")]
    WrongType {
        /// The topic.
        topic: String,
        /// The type the master lists.
        found: String,
        /// The type the driver needs.
        expected: &'static str,
    },
    /// Subscribing or advertising failed.
    #[error("cannot {what} {topic}: {detail}")]
    Ros {
        /// `subscribe to` or `advertise`.
        what: &'static str,
        /// The topic.
        topic: String,
        /// roslibrust's error.
        detail: String,
    },
    /// Nothing arrived in time.
    #[error("no {expected} message on {topic} within {waited:?}{hint}")]
    NoMessages {
        /// The topic.
        topic: String,
        /// Its type.
        expected: &'static str,
        /// How long the check waited.
        waited: Duration,
        /// What to look at.
        hint: &'static str,
    },
    /// Joint states arrived but cannot be used (a joint is missing, ...).
    #[error("{topic} {problem}")]
    JointState {
        /// The topic.
        topic: String,
        /// What is wrong with its messages.
        problem: JointStateError,
    },
    /// Tactile arrived but a tip is disabled, failed or not an STF.
    #[error("{topic}: {problem}")]
    Tactile {
        /// The topic.
        topic: String,
        /// The tip and what is wrong with it.
        problem: TactileError,
    },
    /// `/calibrated` says false.
    #[error("{topic} is false: the hand is not calibrated (calibrate it before running)")]
    NotCalibrated {
        /// The topic.
        topic: String,
    },
    /// A camera topic is not published, has a type no camera can be read
    /// from, or sent nothing usable in time.
    #[error("camera {camera}: {topic} {problem} (check --camera {camera}=TOPIC against `rostopic list`)")]
    Camera {
        /// The spec's camera name.
        camera: String,
        /// The topic.
        topic: String,
        /// What is wrong.
        problem: String,
    },
    /// A joint moved during the at-rest check.
    #[error("the hand is not at rest: {joint} moved {moved:.4} rad in {window:?} (limit {limit} rad); start with the hand still")]
    Moving {
        /// The joint, prefix included.
        joint: String,
        /// Its max - min over the window (rad).
        moved: f64,
        /// The window.
        window: Duration,
        /// The tolerance (rad).
        limit: f64,
    },
}

/// One command for the publisher task.
struct Outgoing {
    msg: OutMsg,
    /// When the state it was computed from arrived and was read, if this is
    /// that state's first command (for [`super::RosFigures::state_to_command_ms`]).
    measure: Option<(Instant, Instant)>,
}

enum OutMsg {
    Trajectory(trajectory_msgs::JointTrajectory),
    Position(Box<[std_msgs::Float64; ACTUATOR_COUNT]>),
}

/// The state the loop read last: when it arrived, when it was read, its `header.seq`.
#[derive(Debug, Clone, Copy)]
struct ReadMark {
    arrived: Instant,
    read: Instant,
    seq: u32,
}

/// What the subscriber tasks know, under one lock.
struct State {
    /// The latest usable joint state: when it arrived and the 16 positions.
    joints: Option<(Instant, JointVector)>,
    /// `header.seq` of that message.
    joint_seq: u32,
    /// Joint-state messages seen (usable or not).
    joint_messages: u64,
    /// Why the latest joint-state message was refused (cleared by a usable one).
    joint_problem: Option<JointStateError>,
    /// The latest usable tactile sample.
    tactile: Option<(Instant, TactileSample)>,
    /// Why the latest tactile message was refused (cleared by a usable one).
    tactile_problem: Option<TactileError>,
    /// The latest `/calibrated` value.
    calibrated: Option<bool>,
    /// When the master last answered.
    master_ok: Instant,
    /// A failure that ends the run (a subscriber or the publisher ended).
    fatal: Option<String>,
}

struct Shared {
    state: Mutex<State>,
    /// Notified on every new sample, so a waiting `read` wakes at once.
    fresh: Condvar,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic in a subscriber task while it held the lock leaves plain
        // data behind; the staleness checks still hold, so keep going.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn update(&self, f: impl FnOnce(&mut State)) {
        f(&mut self.lock());
        self.fresh.notify_all();
    }
}

/// The Shadow Hand Lite through Shadow's ROS 1 stack (see the module docs).
pub struct RosHand {
    config: RosHandConfig,
    shared: Arc<Shared>,
    commands: mpsc::Sender<Outgoing>,
    limits: [crate::hand::Limits; ACTUATOR_COUNT],
    /// The latest frame of each configured camera.
    cameras: Arc<CameraFeeds>,
    /// Timing of the ROS path ([`RosHand::figures`]).
    figures: FigureSink,
    /// The state the last successful `read` returned.
    last_read: Option<ReadMark>,
    /// Arrival of the last state whose command was measured (each state once).
    measured: Option<Instant>,
    /// The node's tasks; dropped (shutting the node down) with the driver.
    runtime: Option<tokio::runtime::Runtime>,
}

impl std::fmt::Debug for RosHand {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RosHand").field("config", &self.config).finish_non_exhaustive()
    }
}

fn runtime() -> Result<tokio::runtime::Runtime, RosHandError> {
    // Two workers: the subscriber tasks must keep up at 125 Hz even while
    // one worker is busy with an XML-RPC call.
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("tacsushi-ros")
        .enable_all()
        .build()
        .map_err(|e| RosHandError::Runtime(e.to_string()))
}

impl RosHand {
    /// Joins the ROS graph at `config.master_uri` as a native ROS 1 node
    /// (its address from `ROS_HOSTNAME`, else `ROS_IP`, else the host name,
    /// as roscpp) and runs the startup checks. Nothing is commanded.
    pub fn connect(config: RosHandConfig) -> Result<Self, RosHandError> {
        let rt = runtime()?;
        let uri = config.master_uri.clone();
        let node = rt.block_on(async {
            tokio::time::timeout(config.startup_timeout, roslibrust::ros1::NodeHandle::new(&uri, &config.node_name)).await
        });
        let ros = match node {
            Ok(Ok(ros)) => ros,
            Ok(Err(e)) => return Err(RosHandError::Master { uri, detail: e.to_string() }),
            Err(_) => return Err(RosHandError::Master { uri, detail: format!("no answer within {:?}", config.startup_timeout) }),
        };
        Self::start(ros, config, rt)
    }

    /// Runs the startup checks on `ros` (any roslibrust backend, e.g. the
    /// mock in tests) and starts the node's tasks on `runtime`.
    pub fn start<R: Ros + GraphProvider>(ros: R, config: RosHandConfig, runtime: tokio::runtime::Runtime) -> Result<Self, RosHandError> {
        let shared = Arc::new(Shared {
            state: Mutex::new(State {
                joints: None,
                joint_seq: 0,
                joint_messages: 0,
                joint_problem: None,
                tactile: None,
                tactile_problem: None,
                calibrated: None,
                master_ok: Instant::now(),
                fatal: None,
            }),
            fresh: Condvar::new(),
        });
        let (tx, rx) = mpsc::channel(64);
        let cameras = Arc::new(CameraFeeds::new(&config.cameras));
        let figures = FigureSink::new(config.joint_states_period);
        // On failure the runtime is dropped here, outside of it: its tasks end
        // and the node leaves the graph.
        runtime.block_on(startup(ros, &config, shared.clone(), cameras.clone(), figures.clone(), rx))?;
        Ok(Self {
            config,
            shared,
            commands: tx,
            limits: actuator_limits(),
            cameras,
            figures,
            last_read: None,
            measured: None,
            runtime: Some(runtime),
        })
    }

    /// A handle on this driver's timing figures (joint-state inter-arrival
    /// and jitter, state-to-command latency); it stays readable after the
    /// driver is dropped, so the run's summary can include them.
    pub fn figures(&self) -> FigureSink {
        self.figures.clone()
    }

    /// The configured cameras' frames (`config.cameras`), fed by this node
    /// for as long as the driver lives; once it is dropped every capture is stale.
    pub fn cameras(&self) -> RosCameras {
        RosCameras::new(self.cameras.clone(), self.config.camera_max_age)
    }

    /// The configuration this driver runs with.
    pub fn config(&self) -> &RosHandConfig {
        &self.config
    }

    /// The latest reading if every stream is fresh; otherwise why not, and
    /// whether the loss has lasted past `loss_timeout`.
    fn fresh_reading(&self, st: &State, now: Instant) -> Result<SensorReading, (String, bool)> {
        let c = &self.config;
        let master_age = now.saturating_duration_since(st.master_ok);
        if master_age > c.master_poll * 2 {
            let lost = master_age > c.loss_timeout.max(c.master_poll * 3);
            return Err((format!("ROS master {} has not answered for {master_age:.0?}", c.master_uri), lost));
        }
        let Some((jt, joints)) = st.joints else {
            return Err((format!("no usable message on {} yet", c.joint_states_topic), false));
        };
        let age = now.saturating_duration_since(jt);
        if age > c.stale_after {
            let why = st.joint_problem.as_ref().map_or_else(String::new, |p| format!("; the latest {p}"));
            return Err((
                format!("{}: the latest usable message is {age:.0?} old (limit {:?}){why}", c.joint_states_topic, c.stale_after),
                age > c.loss_timeout,
            ));
        }
        let Some((tt, tactile)) = &st.tactile else {
            return Err((format!("no usable message on {} yet", c.tactile_topic), false));
        };
        let age = now.saturating_duration_since(*tt);
        if age > c.stale_after {
            return Err((
                format!("{}: the latest usable sample is {age:.0?} old (limit {:?})", c.tactile_topic, c.stale_after),
                age > c.loss_timeout,
            ));
        }
        self.fresh_cameras(now)?;
        Ok(SensorReading { timestamp: jt, joints, tactile: tactile.channels, tip_status: tactile.status })
    }
}

impl RosHand {
    /// Every configured camera has a frame younger than `camera_max_age`:
    /// else the hand holds (no chunk is asked for with a stale scene), and a
    /// camera without a fresh frame for longer than the loss timeout (or the
    /// maximum age, if that is longer) stops the run, as the other streams do.
    fn fresh_cameras(&self, now: Instant) -> Result<(), (String, bool)> {
        let c = &self.config;
        for slot in self.cameras.lock().iter() {
            // Built only for an error: this runs on every servo read.
            let label = || format!("camera {} ({})", slot.config.name, slot.config.topic);
            if let Some(why) = &slot.ended {
                return Err((format!("{}: {why}", label()), true));
            }
            let Some((arrived, _)) = &slot.latest else {
                return Err((format!("{}: no frame yet", label()), false));
            };
            let age = now.saturating_duration_since(*arrived);
            if age > c.camera_max_age {
                return Err((
                    format!("{}: the latest frame is {age:.0?} old (limit {:?}); holding", label(), c.camera_max_age),
                    age > c.loss_timeout.max(c.camera_max_age),
                ));
            }
        }
        Ok(())
    }
}

impl Drop for RosHand {
    fn drop(&mut self) {
        if let Some(rt) = self.runtime.take() {
            // Lets the node unregister from the master without waiting on a
            // master that may be gone.
            rt.shutdown_timeout(Duration::from_millis(200));
        }
    }
}

impl HandDriver for RosHand {
    /// The latest joint state and tactile sample, waiting at most one servo
    /// period for fresh ones. A sample older than `stale_after` is never
    /// returned: [`DriverError::Stale`] (the loop holds), or past
    /// `loss_timeout` [`DriverError::Disconnected`] (the run stops). A tip
    /// that is not OK is a [`DriverError::Hardware`] naming it.
    fn read(&mut self) -> Result<SensorReading, DriverError> {
        let deadline = Instant::now() + self.config.servo_period;
        let shared = self.shared.clone();
        let mut st = shared.lock();
        loop {
            if let Some(f) = &st.fatal {
                return Err(DriverError::Disconnected { driver: NAME.into(), detail: f.clone() });
            }
            if let Some(p) = &st.tactile_problem {
                return Err(DriverError::Hardware { driver: NAME.into(), detail: format!("{}: {p}", self.config.tactile_topic) });
            }
            let now = Instant::now();
            match self.fresh_reading(&st, now) {
                Ok(reading) => {
                    self.last_read = Some(ReadMark { arrived: reading.timestamp, read: now, seq: st.joint_seq });
                    return Ok(reading);
                }
                Err((detail, true)) => {
                    return Err(DriverError::Disconnected {
                        driver: NAME.into(),
                        detail: format!("{detail}; lost for longer than {:?}", self.config.loss_timeout),
                    });
                }
                Err((detail, false)) if now >= deadline => return Err(DriverError::Stale { driver: NAME.into(), detail }),
                Err(_) => st = shared.fresh.wait_timeout(st, deadline - now).unwrap_or_else(|p| p.into_inner()).0,
            }
        }
    }

    /// Publishes one command: a trajectory point `lookahead` ahead with J0
    /// split `J2 = min(J0, pi/2)`, or the 13 position topics. Targets are
    /// clamped to the actuator limits; a non-finite one refuses the command.
    fn command(&mut self, targets: &ActuatorVector) -> Result<(), DriverError> {
        if let Some((i, &value)) = targets.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(DriverError::NonFiniteTarget { actuator: Actuator::ALL[i].name(), value });
        }
        if let Some(f) = &self.shared.lock().fatal {
            return Err(DriverError::Disconnected { driver: NAME.into(), detail: f.clone() });
        }
        let mut t = *targets;
        for (v, l) in t.iter_mut().zip(self.limits.iter()) {
            *v = l.clamp(*v);
        }
        // The state this command was computed from: its seq goes out with the
        // trajectory, and its first command is measured.
        let seq = self.last_read.map_or(0, |m| m.seq);
        let measure = self.last_read.filter(|m| self.measured != Some(m.arrived)).map(|m| (m.arrived, m.read));
        let msg = match self.config.command_mode {
            CommandMode::Trajectory => OutMsg::Trajectory(trajectory_command(&self.config.prefix, &t, self.config.lookahead, seq)),
            CommandMode::Position => OutMsg::Position(Box::new(position_commands(&t))),
        };
        self.commands.try_send(Outgoing { msg, measure }).map_err(|e| match e {
            mpsc::error::TrySendError::Full(_) => {
                DriverError::Timeout { driver: NAME.into(), what: "room in the ROS publish queue", waited: Duration::ZERO }
            }
            mpsc::error::TrySendError::Closed(_) => {
                DriverError::Disconnected { driver: NAME.into(), detail: "the ROS publisher task ended".into() }
            }
        })?;
        if let Some((arrived, _)) = measure {
            self.measured = Some(arrived);
        }
        Ok(())
    }

    fn name(&self) -> &str {
        NAME
    }
}

/// Waits (polling the shared state) until `ready` returns `Some`, or `timeout`.
async fn wait_for<T>(shared: &Shared, timeout: Duration, mut ready: impl FnMut(&State) -> Option<T>) -> Option<T> {
    let end = Instant::now() + timeout;
    loop {
        if let Some(v) = ready(&shared.lock()) {
            return Some(v);
        }
        if Instant::now() >= end {
            return None;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

fn ros_err(what: &'static str, topic: &str, e: roslibrust::Error) -> RosHandError {
    RosHandError::Ros { what, topic: topic.to_owned(), detail: e.to_string() }
}

/// Spawns a task that feeds every message of `sub` to `on_msg` and marks the
/// stream ended (the run stops) after [`MAX_SUBSCRIBER_ERRORS`] errors in a row.
fn spawn_subscriber<T, S>(sub: S, topic: String, shared: Arc<Shared>, mut on_msg: impl FnMut(T, &mut State) + Send + 'static)
where
    T: RosMessageType,
    S: Subscribe<T> + Send + 'static,
{
    let ended = shared.clone();
    spawn_feed(
        sub,
        topic,
        move |msg| shared.update(|st| on_msg(msg, st)),
        move |why| {
            ended.update(|st| {
                st.fatal.get_or_insert(why);
            })
        },
    );
}

/// The loop behind every subscription: `on_msg` per message; after
/// [`MAX_SUBSCRIBER_ERRORS`] errors in a row, `on_end` with why, and the task ends.
fn spawn_feed<T, S>(mut sub: S, topic: String, mut on_msg: impl FnMut(T) + Send + 'static, on_end: impl FnOnce(String) + Send + 'static)
where
    T: RosMessageType,
    S: Subscribe<T> + Send + 'static,
{
    tokio::spawn(async move {
        let mut errors = 0u32;
        loop {
            match sub.next().await {
                Ok(msg) => {
                    errors = 0;
                    on_msg(msg);
                }
                Err(e) => {
                    errors += 1;
                    if errors >= MAX_SUBSCRIBER_ERRORS {
                        on_end(format!("the subscription to {topic} ended: {e}"));
                        return;
                    }
                    tracing::warn!(%topic, error = %e, "ROS subscriber error");
                    tokio::time::sleep(Duration::from_millis(1)).await;
                }
            }
        }
    });
}

/// The startup checks, in order, and the node's tasks.
async fn startup<R: Ros + GraphProvider>(
    ros: R,
    c: &RosHandConfig,
    shared: Arc<Shared>,
    cameras: Arc<CameraFeeds>,
    figures: FigureSink,
    mut rx: mpsc::Receiver<Outgoing>,
) -> Result<(), RosHandError> {
    // 1. The master answers, and lists no topic of ours with another type.
    let topics = match tokio::time::timeout(c.startup_timeout, ros.list_topics()).await {
        Ok(Ok(t)) => t,
        Ok(Err(e)) => return Err(RosHandError::Master { uri: c.master_uri.clone(), detail: e.to_string() }),
        Err(_) => {
            return Err(RosHandError::Master { uri: c.master_uri.clone(), detail: format!("no answer within {:?}", c.startup_timeout) });
        }
    };
    let listed = |topic: &str| topics.iter().find(|t| t.name == topic).map(|t| t.type_name.clone());
    let check_type = |topic: &str, expected: &'static str| match listed(topic) {
        Some(found) if found != expected => Err(RosHandError::WrongType { topic: topic.to_owned(), found, expected }),
        _ => Ok(()),
    };
    let joint_type = sensor_msgs::JointState::DESCRIPTION.ros_type_name;
    let tactile_type = sr_robot_msgs::MSTAll::DESCRIPTION.ros_type_name;
    let bool_type = std_msgs::Bool::DESCRIPTION.ros_type_name;
    check_type(&c.joint_states_topic, joint_type)?;
    check_type(&c.tactile_topic, tactile_type)?;
    check_type(&c.calibrated_topic, bool_type)?;
    let calibrated_published = listed(&c.calibrated_topic).is_some();

    // 2. Subscriptions; their tasks keep the latest usable sample.
    let sub = ros
        .subscribe::<sensor_msgs::JointState>(c.joint_states_topic.as_str())
        .await
        .map_err(|e| ros_err("subscribe to", &c.joint_states_topic, e))?;
    let mut map = JointStateMap::new(&c.prefix);
    let joint_figures = figures.clone();
    spawn_subscriber(sub, c.joint_states_topic.clone(), shared.clone(), move |msg: sensor_msgs::JointState, st: &mut State| {
        let now = Instant::now();
        joint_figures.joint_state(now);
        st.joint_messages += 1;
        match map.positions(&msg) {
            Ok(q) => {
                st.joints = Some((now, q));
                st.joint_seq = msg.header.seq;
                st.joint_problem = None;
            }
            Err(e) => st.joint_problem = Some(e),
        }
    });
    let sub =
        ros.subscribe::<sr_robot_msgs::MSTAll>(c.tactile_topic.as_str()).await.map_err(|e| ros_err("subscribe to", &c.tactile_topic, e))?;
    spawn_subscriber(sub, c.tactile_topic.clone(), shared.clone(), |msg: sr_robot_msgs::MSTAll, st: &mut State| match tactile_from_mstall(
        &msg,
    ) {
        Ok(s) => {
            st.tactile = Some((Instant::now(), s));
            st.tactile_problem = None;
        }
        Err(e) => st.tactile_problem = Some(e),
    });
    if calibrated_published {
        let sub = ros
            .subscribe::<std_msgs::Bool>(c.calibrated_topic.as_str())
            .await
            .map_err(|e| ros_err("subscribe to", &c.calibrated_topic, e))?;
        spawn_subscriber(sub, c.calibrated_topic.clone(), shared.clone(), |msg: std_msgs::Bool, st: &mut State| {
            st.calibrated = Some(msg.data)
        });
    }

    // 2b. One subscription per camera, of the type the master lists for its topic.
    let image_type = sensor_msgs::Image::DESCRIPTION.ros_type_name;
    let compressed_type = sensor_msgs::CompressedImage::DESCRIPTION.ros_type_name;
    for (i, cam) in c.cameras.iter().enumerate() {
        let refuse = |problem: String| RosHandError::Camera { camera: cam.name.clone(), topic: cam.topic.clone(), problem };
        let topic = cam.topic.clone();
        let (feeds, ended) = (cameras.clone(), cameras.clone());
        let on_end = move |why| ended.end(i, why);
        match listed(&cam.topic) {
            Some(t) if t == compressed_type => {
                let sub =
                    ros.subscribe::<sensor_msgs::CompressedImage>(topic.as_str()).await.map_err(|e| ros_err("subscribe to", &topic, e))?;
                spawn_feed(sub, topic, move |m: sensor_msgs::CompressedImage| feeds.put(i, Encoded::from(m)), on_end);
            }
            Some(t) if t == image_type => {
                let sub = ros.subscribe::<sensor_msgs::Image>(topic.as_str()).await.map_err(|e| ros_err("subscribe to", &topic, e))?;
                spawn_feed(sub, topic, move |m: sensor_msgs::Image| feeds.put(i, Encoded::from(m)), on_end);
            }
            Some(t) => return Err(refuse(format!("is published as {t}, expected {compressed_type} or {image_type}"))),
            None => return Err(refuse("is not published (no publisher registered on the master)".into())),
        }
    }

    // 3. The command path (advertised only; nothing is published until the loop commands).
    match c.command_mode {
        CommandMode::Trajectory => {
            let publisher = ros
                .advertise::<trajectory_msgs::JointTrajectory>(c.trajectory_topic.as_str())
                .await
                .map_err(|e| ros_err("advertise", &c.trajectory_topic, e))?;
            let (shared, topic) = (shared.clone(), c.trajectory_topic.clone());
            tokio::spawn(async move {
                while let Some(out) = rx.recv().await {
                    if let OutMsg::Trajectory(msg) = out.msg {
                        if let Err(e) = publisher.publish(&msg).await {
                            shared.update(|st| {
                                st.fatal.get_or_insert_with(|| format!("cannot publish on {topic}: {e}"));
                            });
                            return;
                        }
                        if let Some((arrived, read)) = out.measure {
                            figures.command(arrived, read, Instant::now());
                        }
                    }
                }
            });
        }
        CommandMode::Position => {
            let mut publishers = Vec::with_capacity(ACTUATOR_COUNT);
            for topic in position_topics(&c.prefix) {
                let p = ros.advertise::<std_msgs::Float64>(topic.as_str()).await.map_err(|e| ros_err("advertise", &topic, e))?;
                publishers.push((topic, p));
            }
            let shared = shared.clone();
            tokio::spawn(async move {
                while let Some(out) = rx.recv().await {
                    if let OutMsg::Position(cmds) = out.msg {
                        for ((topic, p), msg) in publishers.iter().zip(cmds.iter()) {
                            if let Err(e) = p.publish(msg).await {
                                shared.update(|st| {
                                    st.fatal.get_or_insert_with(|| format!("cannot publish on {topic}: {e}"));
                                });
                                return;
                            }
                        }
                        if let Some((arrived, read)) = out.measure {
                            figures.command(arrived, read, Instant::now());
                        }
                    }
                }
            });
        }
    }

    // 4. The master watchdog: TCPROS links survive a dead master, but
    // nothing could reconnect, so a master that stops answering ends the run.
    {
        let (ros, shared, poll) = (ros.clone(), shared.clone(), c.master_poll);
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(poll).await;
                if let Ok(Ok(_)) = tokio::time::timeout(poll * 2, ros.list_topics()).await {
                    shared.update(|st| st.master_ok = Instant::now());
                }
            }
        });
    }

    // 5. /joint_states delivers all 16 names.
    let waited = c.startup_timeout;
    let got = wait_for(&shared, waited, |st| st.joints.map(|_| ())).await;
    if got.is_none() {
        let st = shared.lock();
        return Err(match &st.joint_problem {
            Some(p) => RosHandError::JointState { topic: c.joint_states_topic.clone(), problem: p.clone() },
            None => RosHandError::NoMessages {
                topic: c.joint_states_topic.clone(),
                expected: joint_type,
                waited,
                hint: " (is the hand's driver running on this master?)",
            },
        });
    }

    // 6. Tactile arrives, every tip OK.
    let got = wait_for(&shared, waited, |st| match (&st.tactile, &st.tactile_problem) {
        (_, Some(p)) => Some(Err(p.clone())),
        (Some(_), None) => Some(Ok(())),
        (None, None) => None,
    })
    .await;
    match got {
        Some(Ok(())) => {}
        Some(Err(problem)) => return Err(RosHandError::Tactile { topic: c.tactile_topic.clone(), problem }),
        None => {
            return Err(RosHandError::NoMessages {
                topic: c.tactile_topic.clone(),
                expected: tactile_type,
                waited,
                hint: " (are the STF fingertips fitted and their publisher running? other tip types publish other types)",
            });
        }
    }

    // 7. /calibrated, when published, is true.
    if calibrated_published {
        match wait_for(&shared, waited, |st| st.calibrated).await {
            Some(true) => {}
            Some(false) => return Err(RosHandError::NotCalibrated { topic: c.calibrated_topic.clone() }),
            None => {
                return Err(RosHandError::NoMessages {
                    topic: c.calibrated_topic.clone(),
                    expected: bool_type,
                    waited,
                    hint: " (it is registered on the master but nothing arrived)",
                });
            }
        }
    }

    // 7b. Every camera delivers a frame that decodes.
    for (i, cam) in c.cameras.iter().enumerate() {
        let refuse = |problem: String| RosHandError::Camera { camera: cam.name.clone(), topic: cam.topic.clone(), problem };
        let Some(first) = wait_for(&shared, waited, |_| cameras.lock()[i].latest.clone()).await else {
            return Err(refuse(format!("sent no frame within {waited:?}")));
        };
        decode(&first.1).map_err(|e| refuse(format!("sent a frame that cannot be used: {e}")))?;
    }

    // 8. At rest: no joint moves more than the tolerance over the window.
    let names = JointStateMap::new(&c.prefix).names().clone();
    let (mut lo, mut hi) = ([f64::INFINITY; JOINT_COUNT], [f64::NEG_INFINITY; JOINT_COUNT]);
    let start_messages = shared.lock().joint_messages;
    let end = Instant::now() + c.rest_window;
    while Instant::now() < end {
        if let Some((_, q)) = shared.lock().joints {
            for k in 0..JOINT_COUNT {
                lo[k] = lo[k].min(q[k]);
                hi[k] = hi[k].max(q[k]);
            }
        }
        tokio::time::sleep(Duration::from_millis(4)).await;
    }
    if shared.lock().joint_messages == start_messages {
        return Err(RosHandError::NoMessages {
            topic: c.joint_states_topic.clone(),
            expected: joint_type,
            waited: c.rest_window,
            hint: " during the at-rest check (the stream stopped)",
        });
    }
    if let Some(k) = (0..JOINT_COUNT).max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])))
        && hi[k] - lo[k] > c.rest_tolerance_rad
    {
        return Err(RosHandError::Moving {
            joint: names[k].clone(),
            moved: hi[k] - lo[k],
            window: c.rest_window,
            limit: c.rest_tolerance_rad,
        });
    }
    Ok(())
}
