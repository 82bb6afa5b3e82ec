//! `run --task-seed N`: the sim task's ball in the simulated hand, and the
//! judge's verdict written into the summary and the episode after the run.
//! A build without the `sim` feature has no such hand: `--task-seed` is
//! refused with [`tacsushi_executor::task::WITHOUT_SIM`].

use tacsushi_executor::control::RunSummary;
use tacsushi_executor::driver::{Camera, HandDriver};

/// The task of one run: what the judge needs after it.
#[cfg(feature = "sim")]
pub struct TaskRun {
    spec: tacsushi_executor::task::TaskSpec,
    monitor: tacsushi_executor::task::TaskMonitor,
}

/// No task can run without the sim (uninhabited).
#[cfg(not(feature = "sim"))]
pub enum TaskRun {}

/// The sim hand of `--task-seed`, with the task's ball in it and the judge's
/// monitor on its world.
#[cfg(feature = "sim")]
pub fn task_hand(seed: u64, held_out: bool, sim_seed: u64) -> anyhow::Result<(Box<dyn HandDriver>, Box<dyn Camera>, TaskRun)> {
    use tacsushi_executor::sim::{CameraView, SimConfig, SimHand};
    use tacsushi_executor::task::{JudgedHand, Split, TaskSpec};
    let spec = TaskSpec::draw(seed, if held_out { Split::HeldOut } else { Split::InDistribution });
    let hand = SimHand::new(spec.apply(SimConfig { seed: sim_seed, ..SimConfig::default() }))
        .map_err(|e| anyhow::anyhow!("--task-seed {seed}: cannot set up the simulated hand: {e}"))?;
    let camera = hand.camera(CameraView::top());
    let judged = JudgedHand::new(hand);
    let monitor = judged.monitor();
    Ok((Box::new(judged), Box::new(camera), TaskRun { spec, monitor }))
}

/// Refused: this build has no simulated hand.
#[cfg(not(feature = "sim"))]
pub fn task_hand(_seed: u64, _held_out: bool, _sim_seed: u64) -> anyhow::Result<(Box<dyn HandDriver>, Box<dyn Camera>, TaskRun)> {
    anyhow::bail!("--task-seed: {}", tacsushi_executor::task::WITHOUT_SIM)
}

impl TaskRun {
    /// Judges the finished run: the verdict goes into `summary.task` and, when
    /// the run was recorded, into the episode's label; its note to stderr.
    #[cfg(feature = "sim")]
    pub fn finish(self, summary: &mut RunSummary) -> anyhow::Result<()> {
        use tacsushi_executor::task::{judge, outcome::TaskResult};
        let inputs = self.monitor.inputs().map_err(|e| anyhow::anyhow!("--task-seed: cannot read the sim for the judge: {e}"))?;
        let result = TaskResult { spec: self.spec, demonstrator: None, judgement: judge(&inputs) };
        if let Some(path) = &summary.record_path {
            result
                .label_episode(std::path::Path::new(path))
                .map_err(|e| anyhow::anyhow!("--task-seed: cannot label {path} with the judge's verdict: {e}"))?;
        }
        eprintln!("tacsushi-executor: {}", result.judgement.note());
        summary.task = Some(result);
        Ok(())
    }

    /// Nothing to judge (there is no task without the sim).
    #[cfg(not(feature = "sim"))]
    pub fn finish(self, _summary: &mut RunSummary) -> anyhow::Result<()> {
        match self {}
    }
}
