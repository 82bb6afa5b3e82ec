//! The simulated task with outcomes: **grasp and hold the rice ball**.
//!
//! What `tacsushi-executor collect` records demonstrations of and `run
//! --hand sim --task-seed N` rolls a policy out on (`docs/sim-task.md`):
//!
//! - [`spec`]: each episode's ball (radius, position, stiffness, yield
//!   depth), drawn from a seed, in distribution or held out;
//! - [`monitor`]: a sim hand that also watches the ground truth the judge
//!   needs, without changing what the control loop sees;
//! - [`mod@judge`]: the automatic judge at the end of an episode, success or
//!   failure and a 1-5 quality from plain thresholds (it stands in for the
//!   paper's human and VLM raters and is not one of them);
//! - [`demonstrator`]: the scripted demonstrator, a target source of the
//!   servo loop, with failures made the way real ones happen;
//! - [`outcome`]: writing the verdict into the episode.
//!
//! Everything here but the task's instruction and name is the `sim` feature.

#[cfg(feature = "sim")]
pub mod demonstrator;
#[cfg(feature = "sim")]
pub mod judge;
#[cfg(feature = "sim")]
pub mod monitor;
#[cfg(feature = "sim")]
pub mod outcome;
#[cfg(feature = "sim")]
pub mod spec;

#[cfg(feature = "sim")]
pub use demonstrator::{DemoPlan, Demonstrator, Intent};
#[cfg(feature = "sim")]
pub use judge::{JudgeInputs, Judgement, judge};
#[cfg(feature = "sim")]
pub use monitor::{JudgedHand, TaskMonitor};
#[cfg(feature = "sim")]
pub use spec::{Split, TaskSpec};

/// Why a build without the `sim` feature refuses `--hand sim`, `--task-seed` and `collect`.
pub const WITHOUT_SIM: &str = "this tacsushi-executor was built without the `sim` feature, so it has no simulated hand: \
                               build it with the default features (cargo build --release -p tacsushi-executor)";

/// The instruction of every demonstration and rollout of the task (every
/// word is in the reference tokenizer's vocabulary).
pub const INSTRUCTION: &str = "grasp and hold the rice ball";
/// The episode's task name (`--task`).
pub const TASK_NAME: &str = "rice_ball_grasp";
