//! A simulated Shadow Hand Lite with tactile fingertips, a rice ball and a
//! top camera, behind the [`crate::driver`] traits.
//!
//! [`SimWorld`] holds the whole state and can be driven directly with
//! [`SimWorld::step`] (deterministic for a seed: use it in tests).
//! [`SimHand`] and [`SimCamera`] share one world through an
//! `Arc<Mutex<SimWorld>>` ([`SharedWorld`]) and run it in real time: every
//! `read`, `command` and `capture` first integrates the world from its last
//! update to `Instant::now()`. Do not mix the two on one world (a world
//! stepped ahead of the wall clock waits for the clock to catch up).
//!
//! What is simulated:
//!
//! - **Actuators** ([`dynamics`]): a first-order lag per actuator (time
//!   constant 50 ms by default) capped at the actuator velocity limits;
//!   targets clamped to the actuator limits; each J0 split equally into J1
//!   and J2 (so `J1 <= J2`), every joint within its limits. The simulated
//!   hand has no self-collision response: the guard keeps commands safe.
//! - **The rice ball** ([`object`]): a soft, plastic sphere in front of the
//!   palm that the fingertips press, dent and push. With the default
//!   placement the first and middle fingertips touch it at `J3 = 0.8`,
//!   `J0 = 1.2` and nothing touches it at `q = 0`; see [`SimConfig::default`].
//! - **Tactile tips** ([`tactile`]): 17 taxels x 3 axes per tip with seeded
//!   resting offsets and noise, contact signal along the contact normal in
//!   the fingertip frame, signed 12-bit counts, `tip_status` 0.
//! - **Camera** ([`render`]): an orthographic RGB render of the hand's
//!   collision primitives and the ball at any requested size.

pub mod dynamics;
pub mod object;
pub mod render;
pub(crate) mod rng;
pub mod tactile;

#[cfg(test)]
mod tests;

use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::driver::{Camera, CameraFrame, DriverError, HandDriver, SensorReading, TACTILE_CHANNELS, TACTILE_TIPS, TIP_OK};
use crate::hand::{
    ACTUATOR_COUNT, ActuatorVector, HandPose, JOINT_COUNT, Joint, JointVector, Kinematics, SplitPolicy, actuators_to_joints,
};

use dynamics::{Actuators, clamp_targets};
use object::BallParams;
pub use object::{Ball, TipContact, TipGeometry};
pub use render::CameraView;
use render::{Renderer, Scene};
pub use tactile::TaxelLayout;
use tactile::{TactileModel, TactileParams};

/// Default actuator time constant (s).
pub const DEFAULT_TIME_CONSTANT_S: f64 = 0.05;
/// Largest camera image side (pixels).
pub const MAX_FRAME_SIDE: u32 = 4096;
/// Most substeps one [`SimWorld::step`] takes (longer steps use longer substeps).
const MAX_SUBSTEPS: usize = 2000;

/// Simulator parameters. Every field has a default ([`SimConfig::default`]),
/// so a config file (JSON/TOML via serde) only names what it changes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// Seed of the tactile offsets and noise.
    pub seed: u64,
    /// First-order time constant per actuator (s), hand order.
    pub time_constants: [f64; ACTUATOR_COUNT],
    /// Initial actuator positions (rad), hand order; clamped to the limits.
    pub initial_actuators: ActuatorVector,
    /// Whether the ball is in the scene.
    pub ball_enabled: bool,
    /// Ball centre in the palm frame (m).
    pub ball_centre: [f64; 3],
    /// Ball radius (m).
    pub ball_radius: f64,
    /// Contact stiffness (N/m).
    pub ball_stiffness: f64,
    /// Elastic depth beyond which the ball dents permanently (m).
    pub ball_yield_depth: f64,
    /// Net fingertip force above which the ball slides on its support (N);
    /// `f64::INFINITY` (or any huge value) holds it fixed.
    pub ball_slip_force: f64,
    /// Tactile counts per newton at a taxel right at the contact point.
    pub tactile_gain: f64,
    /// Spatial fall-off of the tactile signal around the contact (m, 1 sigma).
    pub tactile_spread: f64,
    /// Resting offsets are uniform in +- this (counts).
    pub tactile_offset_range: f64,
    /// Noise is bounded by +- this (counts, triangular distribution).
    pub tactile_noise: f64,
    /// Longest integration substep (s).
    pub max_substep: f64,
}

impl Default for SimConfig {
    /// Seed 0, 50 ms actuators, open hand; a rice ball of radius 22 mm at
    /// (0.018, -0.068, 0.0975) in the palm frame: between the first and
    /// middle fingers, 34 mm in front of the palm surface, where the curled
    /// fingertips meet it. Checked with forward kinematics (see the tests):
    /// nothing touches at `q = 0` or with fingers at `J3 = 0.7, J0 = 1.0`;
    /// at `J3 = 0.8, J0 = 1.2` the first fingertip is 2.0 mm in and the
    /// middle one 1.6 mm (ring and thumb free); with `J3 = 0.8` the first
    /// finger meets it from `J0 ~ 1.14`; the thumb at `THJ5 = 0.4,
    /// THJ4 = 1.1, THJ2 = THJ1 = 0` presses it 2.0 mm with its pad.
    /// Stiffness 500 N/m (2 mm -> 1 N -> about 300 counts at the nearest
    /// taxel), denting beyond 4 mm, sliding above 2.5 N; tactile offsets
    /// +-60 counts, noise +-3 counts.
    fn default() -> Self {
        Self {
            seed: 0,
            time_constants: [DEFAULT_TIME_CONSTANT_S; ACTUATOR_COUNT],
            initial_actuators: [0.0; ACTUATOR_COUNT],
            ball_enabled: true,
            ball_centre: [0.018, -0.068, 0.0975],
            ball_radius: 0.022,
            ball_stiffness: 500.0,
            ball_yield_depth: 0.004,
            ball_slip_force: 2.5,
            tactile_gain: 400.0,
            tactile_spread: 0.004,
            tactile_offset_range: 60.0,
            tactile_noise: 3.0,
            max_substep: 0.001,
        }
    }
}

impl SimConfig {
    /// The same time constant for every actuator.
    pub fn with_time_constant(mut self, tau: f64) -> Self {
        self.time_constants = [tau; ACTUATOR_COUNT];
        self
    }

    /// Refuses values the simulation cannot run with.
    pub fn validate(&self) -> Result<(), DriverError> {
        let bad = |what: &str| Err(DriverError::InvalidConfig(what.to_owned()));
        if let Some(i) = self.time_constants.iter().position(|t| !(t.is_finite() && *t > 0.0)) {
            return bad(&format!("time_constants[{i}] = {} (must be finite and > 0)", self.time_constants[i]));
        }
        if let Some(i) = self.initial_actuators.iter().position(|a| !a.is_finite()) {
            return bad(&format!("initial_actuators[{i}] is not finite"));
        }
        if self.ball_centre.iter().any(|c| !c.is_finite()) {
            return bad("ball_centre is not finite");
        }
        let positive = [
            ("ball_radius", self.ball_radius),
            ("ball_yield_depth", self.ball_yield_depth),
            ("tactile_spread", self.tactile_spread),
            ("max_substep", self.max_substep),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return bad(&format!("{name} = {v} (must be finite and > 0)"));
            }
        }
        let non_negative = [
            ("ball_stiffness", self.ball_stiffness),
            ("tactile_gain", self.tactile_gain),
            ("tactile_offset_range", self.tactile_offset_range),
            ("tactile_noise", self.tactile_noise),
        ];
        for (name, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return bad(&format!("{name} = {v} (must be finite and >= 0)"));
            }
        }
        if self.ball_slip_force.is_nan() || self.ball_slip_force < 0.0 {
            return bad("ball_slip_force must be >= 0");
        }
        Ok(())
    }
}

/// The simulated world: hand, ball, sensors, simulated clock.
#[derive(Debug, Clone)]
pub struct SimWorld {
    config: SimConfig,
    kinematics: Kinematics,
    tips: [TipGeometry; TACTILE_TIPS],
    actuators: Actuators,
    ball: Ball,
    ball_params: BallParams,
    contacts: [TipContact; TACTILE_TIPS],
    tactile: TactileModel,
    epoch: Instant,
    time: f64,
    tip_status: [i8; TACTILE_TIPS],
    connected: bool,
}

impl SimWorld {
    /// A world at rest in the configured initial pose; its clock starts now.
    pub fn new(config: SimConfig) -> Result<Self, DriverError> {
        config.validate()?;
        let kinematics = Kinematics::new();
        let tips = TipGeometry::all(&kinematics);
        let initial = clamp_targets(&config.initial_actuators)?;
        let tactile = TactileModel::new(
            &tips,
            TactileParams {
                gain: config.tactile_gain,
                spread: config.tactile_spread,
                noise: config.tactile_noise,
                ball_radius: config.ball_radius,
            },
            config.tactile_offset_range,
            config.seed,
        );
        let mut world = Self {
            kinematics,
            tips,
            actuators: Actuators::new(initial, config.time_constants),
            ball: Ball::new(Point3::from(config.ball_centre), config.ball_radius),
            ball_params: BallParams {
                radius: config.ball_radius,
                stiffness: config.ball_stiffness,
                yield_depth: config.ball_yield_depth,
                slip_force: config.ball_slip_force,
            },
            contacts: [TipContact::NONE; TACTILE_TIPS],
            tactile,
            epoch: Instant::now(),
            time: 0.0,
            tip_status: [TIP_OK; TACTILE_TIPS],
            connected: true,
            config,
        };
        world.update_contacts();
        Ok(world)
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    /// Simulated seconds since construction.
    pub fn time(&self) -> f64 {
        self.time
    }

    /// The monotonic-clock instant of the current simulated time.
    pub fn timestamp(&self) -> Instant {
        self.epoch + Duration::from_secs_f64(self.time)
    }

    /// Advances the simulation by `dt` seconds (ignored unless finite and
    /// > 0), in substeps of at most `max_substep`.
    pub fn step(&mut self, dt: f64) {
        if !(dt.is_finite() && dt > 0.0) {
            return;
        }
        let n = ((dt / self.config.max_substep).ceil() as usize).clamp(1, MAX_SUBSTEPS);
        let h = dt / n as f64;
        for _ in 0..n {
            self.actuators.step(h);
            self.update_contacts();
        }
        self.time += dt;
    }

    /// Advances the simulation to the wall-clock instant `now` (no-op if the
    /// simulated clock is already there).
    pub fn advance_to(&mut self, now: Instant) {
        let target = now.saturating_duration_since(self.epoch).as_secs_f64();
        if target > self.time {
            self.step(target - self.time);
            self.time = target;
        }
    }

    /// Sets new actuator targets (hand order), clamped to the actuator
    /// limits; a non-finite entry rejects the whole command.
    pub fn set_targets(&mut self, targets: &ActuatorVector) -> Result<(), DriverError> {
        self.actuators.target = clamp_targets(targets)?;
        Ok(())
    }

    /// Puts the hand at `actuators` at once (clamped), at rest there
    /// (targets equal), and updates the contacts.
    pub fn set_actuators(&mut self, actuators: &ActuatorVector) -> Result<(), DriverError> {
        let a = clamp_targets(actuators)?;
        self.actuators.position = a;
        self.actuators.target = a;
        self.update_contacts();
        Ok(())
    }

    /// The current (clamped) targets.
    pub fn targets(&self) -> ActuatorVector {
        self.actuators.target
    }

    /// The current actuator positions.
    pub fn actuators(&self) -> ActuatorVector {
        self.actuators.position
    }

    /// The 16 joint positions (wire order): J0 split equally, within limits.
    pub fn joints(&self) -> JointVector {
        let mut q = actuators_to_joints(&self.actuators.position, SplitPolicy::Equal);
        for (v, j) in q.iter_mut().zip(Joint::ALL) {
            *v = j.limits().clamp(*v);
        }
        debug_assert_eq!(q.len(), JOINT_COUNT);
        q
    }

    /// Every frame of the hand at its current joints.
    pub fn pose(&self) -> HandPose {
        self.kinematics.forward(&self.joints())
    }

    /// The ground-truth contact of each tip (FF, MF, RF, TH).
    pub fn contacts(&self) -> &[TipContact; TACTILE_TIPS] {
        &self.contacts
    }

    /// The ball (centre, dents). Meaningless when `ball_enabled` is false.
    pub fn ball(&self) -> &Ball {
        &self.ball
    }

    /// A fresh ball at the configured place (dents gone).
    pub fn reset_ball(&mut self) {
        self.ball = Ball::new(Point3::from(self.config.ball_centre), self.config.ball_radius);
        self.update_contacts();
    }

    /// Moves the (undeformed) ball to `centre` in the palm frame.
    pub fn place_ball(&mut self, centre: Point3<f64>) {
        self.ball = Ball::new(centre, self.config.ball_radius);
        self.update_contacts();
    }

    /// The resting offsets of the 204 tactile channels (counts).
    pub fn tactile_offsets(&self) -> &[f32; TACTILE_CHANNELS] {
        &self.tactile.offsets
    }

    /// The noise-free contact signal (counts above rest) for the current state.
    pub fn tactile_signal(&self) -> [f32; TACTILE_CHANNELS] {
        let mut out = [0.0; TACTILE_CHANNELS];
        self.tactile.signal(&self.contacts, &mut out);
        out
    }

    /// The taxel layout of tip `tip` (0..4, FF, MF, RF, TH), fingertip frame.
    ///
    /// # Panics
    /// If `tip >= 4`.
    pub fn taxel_layout(&self, tip: usize) -> &TaxelLayout {
        &self.tactile.layouts[tip]
    }

    /// The contact capsule of tip `tip` (0..4), fingertip frame.
    ///
    /// # Panics
    /// If `tip >= 4`.
    pub fn tip_geometry(&self, tip: usize) -> &TipGeometry {
        &self.tips[tip]
    }

    /// One sensor sample at the current simulated time (draws noise).
    pub fn sense(&mut self) -> SensorReading {
        let mut tactile = [0.0; TACTILE_CHANNELS];
        self.tactile.read(&self.contacts, &mut tactile);
        SensorReading { timestamp: self.timestamp(), joints: self.joints(), tactile, tip_status: self.tip_status }
    }

    /// Fault injection: the status a tip reports (-1 absent, 0 ok, > 0 error).
    /// Its channels keep their simulated values.
    ///
    /// # Panics
    /// If `tip >= 4`.
    pub fn set_tip_status(&mut self, tip: usize, status: i8) {
        self.tip_status[tip] = status;
    }

    /// Fault injection: while disconnected, [`SimHand`] reads and commands
    /// fail with [`DriverError::Disconnected`] (the hand keeps moving to its
    /// last target).
    pub fn set_connected(&mut self, connected: bool) {
        self.connected = connected;
    }

    /// Whether the simulated link is up.
    pub fn connected(&self) -> bool {
        self.connected
    }

    /// Renders the current state (allocates a renderer; [`SimCamera`] keeps one).
    pub fn render(&self, view: &CameraView, width: u32, height: u32) -> Result<CameraFrame, DriverError> {
        check_frame_size("sim-render", width, height)?;
        let mut rgb = Vec::new();
        Renderer::default().render(view, &self.scene(), width, height, &mut rgb);
        Ok(CameraFrame { timestamp: self.timestamp(), width, height, rgb })
    }

    fn scene(&self) -> Scene {
        Scene {
            pose: self.pose(),
            ball: self.config.ball_enabled.then_some((self.ball.centre, self.ball.radius)),
            tip_force: self.contacts.map(|c| c.force),
        }
    }

    fn update_contacts(&mut self) {
        if !self.config.ball_enabled {
            return;
        }
        let pose = self.pose();
        self.contacts = self.ball.interact(&self.ball_params, &self.tips, &pose);
    }
}

/// A 64-bit seed derived from `seed` and `stream` (SplitMix64's first
/// output): how a set of episodes gives each of its episodes its own seed.
pub fn rng_seed(seed: u64, stream: u64) -> u64 {
    rng::SplitMix64::new(seed, stream).next_u64()
}

fn check_frame_size(camera: &str, width: u32, height: u32) -> Result<(), DriverError> {
    let reason = if width == 0 || height == 0 {
        "width and height must be at least 1"
    } else if width > MAX_FRAME_SIDE || height > MAX_FRAME_SIDE {
        "width and height must be at most 4096"
    } else {
        return Ok(());
    };
    Err(DriverError::InvalidFrameSize { camera: camera.to_owned(), width, height, reason })
}

/// A world shared by a [`SimHand`] and any number of [`SimCamera`]s.
pub type SharedWorld = Arc<Mutex<SimWorld>>;

/// Locks the world, turning a poisoned lock into [`DriverError::Internal`].
fn lock<'a>(world: &'a SharedWorld, who: &str) -> Result<MutexGuard<'a, SimWorld>, DriverError> {
    world.lock().map_err(|_| DriverError::Internal {
        driver: who.to_owned(),
        detail: "simulator state lock poisoned (a thread panicked while holding it)".to_owned(),
    })
}

/// The simulated hand, in real time. A clone drives the same world.
#[derive(Debug, Clone)]
pub struct SimHand {
    world: SharedWorld,
    name: String,
}

impl SimHand {
    /// A hand in a new world.
    pub fn new(config: SimConfig) -> Result<Self, DriverError> {
        Ok(Self::from_world(Arc::new(Mutex::new(SimWorld::new(config)?))))
    }

    /// A hand driving an existing world.
    pub fn from_world(world: SharedWorld) -> Self {
        Self { world, name: "sim-hand".to_owned() }
    }

    /// The shared world (for cameras, fault injection, ground truth).
    pub fn world(&self) -> SharedWorld {
        Arc::clone(&self.world)
    }

    /// A camera on this hand's world.
    pub fn camera(&self, view: CameraView) -> SimCamera {
        SimCamera::new(self.world(), view)
    }

    fn link_up(&self, world: &SimWorld) -> Result<(), DriverError> {
        if world.connected() {
            Ok(())
        } else {
            Err(DriverError::Disconnected { driver: self.name.clone(), detail: "simulated link down (fault injection)".to_owned() })
        }
    }
}

impl HandDriver for SimHand {
    fn read(&mut self) -> Result<SensorReading, DriverError> {
        let mut world = lock(&self.world, &self.name)?;
        world.advance_to(Instant::now());
        self.link_up(&world)?;
        Ok(world.sense())
    }

    fn command(&mut self, targets: &ActuatorVector) -> Result<(), DriverError> {
        let mut world = lock(&self.world, &self.name)?;
        // The previous target held until now.
        world.advance_to(Instant::now());
        self.link_up(&world)?;
        world.set_targets(targets)
    }

    fn name(&self) -> &str {
        &self.name
    }
}

/// A simulated camera rendering the shared world in real time.
#[derive(Debug)]
pub struct SimCamera {
    world: SharedWorld,
    view: CameraView,
    name: String,
    renderer: Renderer,
}

impl SimCamera {
    /// A camera on `world` looking from `view`.
    pub fn new(world: SharedWorld, view: CameraView) -> Self {
        Self { world, view, name: "sim-top".to_owned(), renderer: Renderer::default() }
    }

    /// The view.
    pub fn view(&self) -> &CameraView {
        &self.view
    }

    /// Changes the view.
    pub fn set_view(&mut self, view: CameraView) {
        self.view = view;
    }
}

impl Camera for SimCamera {
    fn capture(&mut self, width: u32, height: u32) -> Result<CameraFrame, DriverError> {
        check_frame_size(&self.name, width, height)?;
        let (scene, timestamp) = {
            let mut world = lock(&self.world, &self.name)?;
            world.advance_to(Instant::now());
            (world.scene(), world.timestamp())
        };
        let mut rgb = Vec::new();
        self.renderer.render(&self.view, &scene, width, height, &mut rgb);
        Ok(CameraFrame { timestamp, width, height, rgb })
    }

    fn name(&self) -> &str {
        &self.name
    }

    fn try_clone(&self) -> Option<Box<dyn Camera>> {
        Some(Box::new(SimCamera { world: self.world.clone(), view: self.view, name: self.name.clone(), renderer: Renderer::default() }))
    }
}
