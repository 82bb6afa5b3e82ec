//! Receding-horizon control over the `Session` stream.
//!
//! The servo loop runs on its own thread at the servo rate (100 Hz by
//! default): read the hand, stream the sample, interpolate the current plan,
//! command the hand. The network lives in [`link`], on a separate thread, so a
//! slow or absent server never delays a servo tick. Every chunk passes the
//! [`Guard`](crate::guard::Guard) before any of its targets is used; when no
//! valid target is available the hand holds the last safe one.
//!
//! Two modes, as in the paper and its real-time successors:
//! - `sync`: stop, observe, request, wait (holding), execute `K_exec` steps;
//! - `async`: request the next chunk `prefetch_steps` before the current one
//!   runs out; it takes over when the current plan has executed its `K_exec`
//!   steps (at once if the guard cut the plan short, or the plan already ran
//!   out), skipping the steps that elapsed since its observation (counted in
//!   servo ticks, never by comparing clocks), runs its next `K_exec` steps
//!   and blends into them; a chunk that arrives after `K_exec` of its steps
//!   have passed is dropped and counted.
//!
//! The loop has two target sources (`Targets`): the policy server's
//! chunks (above, [`run`]) or an operator's hand landmarks through the
//! paper's teleoperation filter ([`teleop`], [`run_teleop`]). Everything else
//! (the per-command guard, the driver, the cameras, the episode recording)
//! is the same loop.

pub mod chunk_transition;
pub mod link;
pub mod plan;
mod recording;
#[cfg(feature = "sim")]
pub mod scripted;
mod servo;
mod settings;
pub mod summary;
pub mod teleop;
pub mod transitions;

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

pub use chunk_transition::ChunkTransition;
pub use plan::{Plan, PlanTarget};
#[cfg(feature = "sim")]
pub use scripted::{ScriptConfig, ScriptSummary};
pub use servo::RunError;
pub use settings::{RECORD_HZ_MAX, RECORD_HZ_MIN, SettingError};
pub use summary::{Percentiles, RunFailure, RunSummary, StepCounts};
pub use teleop::{TeleopConfig, TeleopSummary};
pub use transitions::TransitionSummary;

use crate::driver::{Camera, HandDriver};
use tacsushi_client::ConnectOptions;

/// How chunks are scheduled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Stop, observe, request, wait, execute (the paper's).
    Sync,
    /// Request the next chunk while the current one runs.
    Async,
}

impl Mode {
    /// Both modes, in the order the CLI lists them.
    pub const ALL: [Mode; 2] = [Mode::Sync, Mode::Async];

    /// Lowercase name.
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Sync => "sync",
            Mode::Async => "async",
        }
    }
}

/// Everything a rollout needs besides the hand.
#[derive(Debug, Clone)]
pub struct RunConfig {
    /// Policy server URL.
    pub server: String,
    /// Connection options (timeouts, token).
    pub connect: ConnectOptions,
    /// Instruction for the session.
    pub instruction: String,
    /// How chunks are scheduled (sync or async).
    pub mode: Mode,
    /// How long to run the control loop.
    pub duration: Duration,
    /// Servo rate (Hz).
    pub servo_hz: f64,
    /// What the servo thread asks the scheduler for (see [`crate::sched`]).
    pub servo_sched: crate::sched::ServoSched,
    /// Lock the process's memory at start-up (`--lock-memory`, see [`crate::sched::memory`]).
    pub lock_memory: bool,
    /// Pin the servo thread to this CPU, the recorder and network threads to
    /// the others (`--servo-cpu`, see [`crate::sched::affinity`]).
    pub servo_cpu: Option<usize>,
    /// Steps of each chunk to execute; `None` = the spec's default (12).
    pub exec_steps: Option<usize>,
    /// Async: request the next chunk this many steps before the current one runs out.
    pub prefetch_steps: usize,
    /// Sync: a chunk later than this after its request counts as a deadline miss.
    pub sync_deadline: Duration,
    /// How a new chunk takes over from the plan it replaces (`--chunk-transition`;
    /// see [`chunk_transition`]); its parameters are the next two fields.
    pub chunk_transition: TransitionRule,
    /// `blend`: the old chunk's weight over the overlap, in [0, 1] (`--blend-weight`).
    pub blend_weight: f64,
    /// `ramp`: steps the ramp into a new chunk lasts (`--ramp-steps`).
    pub ramp_steps: usize,
    /// A request unanswered after this is abandoned and asked again.
    pub request_timeout: Duration,
    /// Guard: largest actuator speed (rad/s).
    pub max_rate_rad_s: f64,
    /// Guard: optional low-pass alpha.
    pub low_pass_alpha: Option<f64>,
    /// Guard: collision margin (m).
    pub collision_margin_m: f64,
    /// Readings averaged for the tactile tare at start.
    pub tare_samples: usize,
    /// MCAP file to record the episode to.
    pub record: Option<PathBuf>,
    /// Record into the next `episode_NNNNNN.mcap` of this directory (sets `record`).
    pub episode_dir: Option<PathBuf>,
    /// Synchronized frames per second of the recording.
    pub record_hz: f64,
    /// Task name of the episode (`--task`).
    pub task: String,
    /// Reconnect backoff: first wait after a lost session (doubled on each
    /// failed try, reset only after a session delivered a chunk).
    pub backoff_min: Duration,
    /// Reconnect backoff: the longest wait between tries.
    pub backoff_max: Duration,
    /// Sync: a chunk whose request is older than this when it arrives is
    /// dropped and requested again (the hand waited; the observation it
    /// answers is stale). `None` = `sync_deadline`.
    pub max_chunk_age: Option<Duration>,
    /// Stop after this many consecutive chunk requests refused with INTERNAL
    /// (the model computes non-finite targets: holding forever would hide it).
    pub max_internal_rejections: u32,
    /// Stop after this many sessions in a row end with the same
    /// non-transient status (see [`link::NON_TRANSIENT_CODES`]).
    pub max_stream_errors: u32,
    /// Longest wait for one network step of the link thread (connect,
    /// GetSpec, session open, SessionReady, queueing a message).
    pub link_timeout: Duration,
    /// Consecutive transient driver failures (timeouts) retried, holding,
    /// before the run stops.
    pub max_driver_timeouts: u32,
    /// The run fails when the guard cuts or rejects more than this share of
    /// the chunks received (a margin or limits the policy cannot work with):
    /// a run whose chunks are mostly cut is not reported clean.
    pub max_cut_share: f64,
    /// With no session ever opened this long after the start, the run stops
    /// (the server is not there) instead of holding for its whole duration.
    pub connect_budget: Duration,
}

/// Default [`RunConfig::max_cut_share`]: half the chunks.
pub const DEFAULT_MAX_CUT_SHARE: f64 = 0.5;
/// Default [`RunConfig::connect_budget`].
pub const DEFAULT_CONNECT_BUDGET: Duration = Duration::from_secs(10);

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            server: "http://127.0.0.1:50051".into(),
            connect: ConnectOptions::default(),
            instruction: "shape the rice ball".into(),
            mode: Mode::Async,
            duration: Duration::from_secs(10),
            servo_hz: 100.0,
            servo_sched: crate::sched::ServoSched::default(),
            lock_memory: false,
            servo_cpu: None,
            exec_steps: None,
            prefetch_steps: 4,
            sync_deadline: Duration::from_millis(275),
            chunk_transition: TransitionRule::Ramp,
            blend_weight: chunk_transition::DEFAULT_BLEND_WEIGHT,
            ramp_steps: chunk_transition::DEFAULT_RAMP_STEPS,
            request_timeout: Duration::from_secs(2),
            max_rate_rad_s: crate::guard::DEFAULT_MAX_RATE_RAD_S,
            low_pass_alpha: None,
            collision_margin_m: crate::guard::DEFAULT_COLLISION_MARGIN_M,
            tare_samples: 20,
            record: None,
            episode_dir: None,
            record_hz: crate::record::DEFAULT_RECORD_HZ,
            task: "unnamed".into(),
            backoff_min: Duration::from_millis(100),
            backoff_max: Duration::from_secs(2),
            max_chunk_age: None,
            max_internal_rejections: 5,
            max_stream_errors: 3,
            link_timeout: Duration::from_secs(5),
            max_driver_timeouts: 3,
            max_cut_share: DEFAULT_MAX_CUT_SHARE,
            connect_budget: DEFAULT_CONNECT_BUDGET,
        }
    }
}

/// The names `--chunk-transition` takes (the rule without its parameter;
/// [`RunConfig::transition`] adds it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TransitionRule {
    /// The new chunk as the model gave it.
    None,
    /// Weighted average with the old chunk's tail over their overlap.
    Blend,
    /// Frozen prefix, exponential ramp into the new chunk.
    Ramp,
}

impl TransitionRule {
    /// The three, in the order the CLI lists them.
    pub const ALL: [TransitionRule; 3] = [TransitionRule::None, TransitionRule::Blend, TransitionRule::Ramp];

    /// Lowercase name.
    pub fn as_str(self) -> &'static str {
        match self {
            TransitionRule::None => "none",
            TransitionRule::Blend => "blend",
            TransitionRule::Ramp => "ramp",
        }
    }
}

impl RunConfig {
    /// The transition rule with its parameter.
    pub fn transition(&self) -> ChunkTransition {
        match self.chunk_transition {
            TransitionRule::None => ChunkTransition::None,
            TransitionRule::Blend => ChunkTransition::Blend { old_weight: self.blend_weight },
            TransitionRule::Ramp => ChunkTransition::Ramp { steps: self.ramp_steps },
        }
    }
}

/// A live view of the run, for progress lines.
#[derive(Debug, Clone, Copy, Default)]
pub struct Progress {
    /// Wall time since the control loop started, seconds.
    pub elapsed_s: f64,
    /// Whether a session is open (chunks can be requested); teleop: whether
    /// the operator is tracked.
    pub connected: bool,
    /// Chunks whose guarded steps were executed so far; teleop: filter updates.
    pub chunks_executed: u64,
    /// Times so far the hand ran out of valid targets and held (see
    /// [`RunSummary::deadline_misses`]).
    pub deadline_misses: u64,
    /// Guard interventions so far, all kinds together (clamps, rate limits,
    /// collision cuts, rejected chunks).
    pub interventions: u64,
    /// Request-to-arrival latency of the most recent chunk, ms (0 before
    /// the first).
    pub last_latency_ms: f64,
}

/// Where the servo loop's targets come from.
#[derive(Debug, Clone)]
pub(crate) enum Targets {
    /// Chunks of the policy server at `RunConfig::server`.
    Policy,
    /// An operator's hand landmarks through the paper's filter.
    Teleop(Box<TeleopConfig>),
    /// A scripted demonstrator.
    #[cfg(feature = "sim")]
    Scripted(Box<ScriptConfig>),
}

impl Targets {
    /// Teleop and scripted runs compute their targets here: no server, no
    /// network thread, and the guard at the hand's own velocity limits.
    pub(crate) fn serverless(&self) -> bool {
        !matches!(self, Targets::Policy)
    }
}

/// Runs one rollout on `driver` until `config.duration` passes or `stop` is set.
/// The hand holds its last safe target when this returns.
pub fn run(
    config: RunConfig,
    driver: Box<dyn HandDriver>,
    camera: Box<dyn Camera>,
    stop: Arc<AtomicBool>,
    progress: Option<&mut dyn FnMut(&Progress)>,
) -> Result<RunSummary, RunError> {
    servo::run(config, Targets::Policy, driver, camera, stop, progress)
}

/// Runs the hand under an operator (`tacsushi-executor teleop`): the same
/// loop as [`run`], targets from `teleop`'s landmark source. Ends when
/// `config.duration` passes, `stop` is set, or a file or stdin source has
/// ended and the hand has come to rest. `config.server`, `mode` and the
/// chunk settings are not used; the per-command guard runs at the hand's
/// velocity limits (see [`teleop`]), not `config.max_rate_rad_s`.
pub fn run_teleop(
    config: RunConfig,
    teleop: TeleopConfig,
    driver: Box<dyn HandDriver>,
    camera: Box<dyn Camera>,
    stop: Arc<AtomicBool>,
    progress: Option<&mut dyn FnMut(&Progress)>,
) -> Result<RunSummary, RunError> {
    servo::run(config, Targets::Teleop(Box::new(teleop)), driver, camera, stop, progress)
}

#[cfg(feature = "sim")]
/// Runs the hand under a scripted demonstrator (`tacsushi-executor
/// collect`): the same loop as [`run`], targets from the script of
/// `script` ([`scripted`]), recorded from the first tick with policy
/// `scripted`. Ends when `config.duration` passes or `stop` is set.
/// `config.server`, `mode` and the chunk settings are not used; the
/// per-command guard runs at the hand's velocity limits.
pub fn run_scripted(
    config: RunConfig,
    script: ScriptConfig,
    driver: Box<dyn HandDriver>,
    camera: Box<dyn Camera>,
    stop: Arc<AtomicBool>,
    progress: Option<&mut dyn FnMut(&Progress)>,
) -> Result<RunSummary, RunError> {
    servo::run(config, Targets::Scripted(Box::new(script)), driver, camera, stop, progress)
}
