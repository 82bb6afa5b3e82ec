//! Starting the episode recording: a policy rollout's at its first session
//! (the spec names the cameras and the model), a teleop run's on its first
//! tick (policy `teleop`, the configured cameras); and the run
//! configuration stored in it.

use super::*;

impl Loop {
    /// Starts the episode recording at `tick` (the first session: the spec
    /// names the cameras and the model). The episode lasts `duration` from
    /// here, so the loop's end moves by the ticks already run.
    pub(super) fn start_recording(&mut self, path: &std::path::Path, spec: &ModelSpec, tick: u64) -> Result<(), RunError> {
        let cameras: Vec<(String, u32, u32)> = spec.cameras.iter().map(|c| (c.name.clone(), c.width, c.height)).collect();
        let policy = crate::record::Policy::Model { id: spec.model_id.clone(), hash: spec.model_hash.clone() };
        let run_config = self.run_config_json(spec);
        self.start_episode(path, policy, cameras, &run_config, tick)
    }

    /// Teleop: the episode starts with the loop (policy `teleop`, the
    /// configured cameras).
    pub(super) fn start_teleop_recording(&mut self, path: &std::path::Path, tick: u64) -> Result<(), RunError> {
        let Targets::Teleop(teleop) = self.source.clone() else { return Ok(()) };
        let run_config = self.local_run_config("teleop", [("teleop", teleop.to_json())]);
        self.start_episode(path, crate::record::Policy::Teleop, teleop.cameras.clone(), &run_config, tick)
    }

    #[cfg(feature = "sim")]
    /// Scripted: the episode starts with the loop (policy `scripted`, the
    /// configured cameras; the run configuration holds the plan and the task).
    pub(super) fn start_scripted_recording(&mut self, path: &std::path::Path, tick: u64) -> Result<(), RunError> {
        let Targets::Scripted(script) = self.source.clone() else { return Ok(()) };
        let run_config = self.local_run_config("scripted", [("demonstrator", script.plan.to_json()), ("task", script.task)]);
        self.start_episode(path, crate::record::Policy::Scripted, script.cameras.clone(), &run_config, tick)
    }

    /// The run configuration of an episode whose targets come from this
    /// machine (teleop, scripted): the settings both record, then `extra`.
    fn local_run_config<const N: usize>(&self, mode: &str, extra: [(&str, serde_json::Value); N]) -> serde_json::Value {
        let c = &self.config;
        let mut run_config = serde_json::json!({
            "mode": mode,
            "instruction": c.instruction,
            "duration_s": c.duration.as_secs_f64(),
            "servo_hz": c.servo_hz,
            "max_rate_rad_s": crate::guard::fastest_velocity(),
            "collision_margin_m": c.collision_margin_m,
            "hand": self.driver.name(),
            "camera": self.camera.name(),
        });
        for (key, value) in extra {
            run_config[key] = value;
        }
        run_config
    }

    fn start_episode(
        &mut self,
        path: &std::path::Path,
        policy: crate::record::Policy,
        cameras: Vec<(String, u32, u32)>,
        run_config: &serde_json::Value,
        tick: u64,
    ) -> Result<(), RunError> {
        use crate::record::{Episode, Recorder, live};
        let episode = Episode {
            task: self.config.task.clone(),
            instruction: self.config.instruction.clone(),
            policy,
            record_hz: self.config.record_hz,
            cameras: cameras.clone(),
        };
        let recorder = Recorder::create(path, &episode, run_config)?;
        // The sampler captures from its own handle on the cameras, never
        // from the servo thread; a camera that cannot be shared gives frames
        // without images (said in the log).
        let camera = self.camera.try_clone();
        if camera.is_none() && !cameras.is_empty() {
            tracing::warn!(camera = self.camera.name(), "recording: this camera cannot be shared with the recorder; frames have no images");
        }
        let max_frames = (self.config.duration.as_secs_f64() * self.config.record_hz).round() as u64;
        let config =
            live::LiveConfig { record_hz: self.config.record_hz, max_frames: Some(max_frames), queue: live::DEFAULT_QUEUE, cameras };
        let live = live::LiveRecorder::start(recorder, Instant::now(), camera, config)?;
        // About one block of servo commands per frame.
        let per_block = (self.config.servo_hz / self.config.record_hz).ceil() as usize;
        self.record = RecordingHandle::new(live, self.t0, per_block);
        // Command 0: the one in force at the start (the hand holds it until
        // the first tick's), so the first step is audited too.
        self.record.command(self.last_sent_tick, self.last_sent, &self.command);
        // Frame 0 is due now: the sampler has this tick's state already.
        self.publish_state(tick);
        let total_ticks = (self.config.duration.as_secs_f64() * self.config.servo_hz).round() as u64;
        self.end_tick = tick + total_ticks;
        Ok(())
    }

    fn run_config_json(&self, spec: &ModelSpec) -> serde_json::Value {
        let c = &self.config;
        serde_json::json!({
            "server": c.server,
            "instruction": c.instruction,
            "mode": c.mode.as_str(),
            "duration_s": c.duration.as_secs_f64(),
            "servo_hz": c.servo_hz,
            "exec_steps": c.exec_steps.unwrap_or(spec.default_exec_steps as usize),
            "prefetch_steps": c.prefetch_steps,
            "sync_deadline_ms": c.sync_deadline.as_secs_f64() * 1e3,
            "max_rate_rad_s": c.max_rate_rad_s,
            "low_pass_alpha": c.low_pass_alpha,
            "chunk_transition": c.transition(),
            "collision_margin_m": c.collision_margin_m,
            "hand": self.driver.name(),
            "camera": self.camera.name(),
            "model_id": spec.model_id,
            "model_hash": spec.model_hash,
            "horizon": spec.horizon,
            "step_period_s": spec.step_period_s,
        })
    }
}
