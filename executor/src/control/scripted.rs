//! A scripted demonstrator as the servo loop's target source (`tacsushi-executor
//! collect`): each tick, the script ([`crate::task::Demonstrator`]) reads the
//! tick's tared tactile sample and returns the targets, which go through the
//! same per-command guard, driver and recording as a policy's chunks or an
//! operator's filter output. As teleop's, the script is sampled on a clock
//! that advances by the guard's `min(dt, period)` per tick, and the guard
//! runs at the hand's own velocity limits; the script never asks for more
//! than 1.6 rad/s, so the guard does not have to shorten its commands
//! (`guard_clipped_ticks` in the summary counts any tick it did).

use serde::Serialize;

use crate::task::{DemoPlan, Demonstrator};

/// Everything a scripted run needs besides the [`super::RunConfig`].
#[derive(Debug, Clone)]
pub struct ScriptConfig {
    /// The episode's script.
    pub plan: DemoPlan,
    /// Cameras of the episode recording: `(name, width, height)`.
    pub cameras: Vec<(String, u32, u32)>,
    /// Extra facts stored in the run configuration under `task` (the ball).
    pub task: serde_json::Value,
}

/// What the script did over a run (in [`super::RunSummary::scripted`]).
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct ScriptSummary {
    /// The plan's intent.
    pub intent: String,
    /// Phase changes, as `digit:phase` in order.
    pub phases: Vec<String>,
    /// Ticks whose sent command differs from the script's target (the guard
    /// shortened, clamped or held it).
    pub guard_clipped_ticks: u64,
}

/// The running script of one scripted run.
pub(super) struct ScriptedTargets {
    pub(super) script: Demonstrator,
    pub(super) summary: ScriptSummary,
}

impl ScriptedTargets {
    pub(super) fn start(config: &ScriptConfig, start: crate::hand::ActuatorVector) -> Self {
        let script = Demonstrator::new(config.plan, start);
        Self { script, summary: ScriptSummary { intent: config.plan.intent.as_str().to_owned(), ..ScriptSummary::default() } }
    }
}
