//! The servo loop's side of the policy link: sessions opening, moving and
//! ending, the server's refusals, deadline misses, and when and what to
//! request next (the cameras captured for it on this thread).

use super::*;

impl Loop {
    /// Counts one deadline miss for the outstanding request, once.
    pub(super) fn count_miss(&mut self, detail: &str) {
        let t = self.since_start();
        let Some(out) = self.outstanding.as_mut() else { return };
        if out.miss_counted {
            return;
        }
        out.miss_counted = true;
        self.stats.deadline_misses += 1;
        self.stats.miss_streak += 1;
        self.stats.longest_miss_streak = self.stats.longest_miss_streak.max(self.stats.miss_streak);
        let record = DeadlineMissRecord { step_index: out.tick, waited_ms: out.sent.elapsed().as_secs_f64() * 1e3, detail: detail.into() };
        self.record.send(Record::DeadlineMiss(t, record));
    }

    pub(super) fn on_link_event(&mut self, tick: u64, event: FromLink) -> Result<(), RunError> {
        let t = self.since_start();
        match event {
            FromLink::Connected { spec, session_id, map } => {
                let exec_steps = self.config.exec_steps.unwrap_or(spec.default_exec_steps as usize).clamp(1, spec.horizon as usize);
                let guard_config = GuardConfig {
                    horizon: spec.horizon as usize,
                    action_dim: spec.action_dim as usize,
                    step_period_s: spec.step_period_s,
                    max_rate_rad_s: self.config.max_rate_rad_s,
                    low_pass_alpha: self.config.low_pass_alpha,
                    collision_margin_m: self.config.collision_margin_m,
                    limits: actuator_limits(),
                };
                let guard = Guard::new(guard_config, map.clone())?;
                let ticks_per_step = spec.step_period_s * self.config.servo_hz;
                if self.first_spec.is_none() {
                    self.first_spec = Some(spec.clone());
                    if let Some(path) = self.config.record.clone() {
                        self.start_recording(&path, &spec, tick)?;
                    }
                }
                self.stats.sessions += 1;
                self.close_outage();
                self.pending = None;
                self.record.send(Record::Event(t, "connected".into(), format!("session {session_id}, model {}", spec.model_hash)));
                self.link = Some(Link { spec, guard, ticks_per_step, exec_steps });
                self.outstanding = None;
            }
            FromLink::Moved { session_id, reason } => {
                // Same server spec, same guard: the plan, a pending chunk and
                // the outstanding request (the link resent it) carry over.
                self.stats.sessions += 1;
                self.stats.moves += 1;
                self.record.send(Record::Event(t, "moved".into(), format!("session {session_id}: {reason}")));
            }
            FromLink::Disconnected { reason } => {
                self.stats.disconnects += 1;
                self.record.send(Record::Event(t, "disconnected".into(), reason.clone()));
                self.stats.link_error = Some(reason);
                // Hold where we are: no plan survives the loss of its server.
                self.link = None;
                self.finish_plan(tick);
                self.pending = None;
                self.outstanding = None;
            }
            FromLink::Fatal { reason } => {
                self.record.send(Record::Event(t, "fatal".into(), reason.clone()));
                return Err(RunError::Config(reason));
            }
            FromLink::Rejected { step_index, code, field, message } => {
                let name = code_label(code);
                self.record.send(Record::Event(t, "server_rejected".into(), format!("step {step_index}: {name}: {field}: {message}")));
                *self.stats.rejections_by_code.entry(name.clone()).or_default() += 1;
                if self.outstanding.as_ref().is_some_and(|o| o.tick == step_index) && field.starts_with("chunk_request") {
                    self.stats.server_rejections += 1;
                    // The hand waits for this chunk in sync mode: a refusal
                    // is a miss, so --fail-on-miss sees it.
                    if self.config.mode == Mode::Sync {
                        self.count_miss(&format!("chunk request refused ({name}); holding the last safe target"));
                    }
                    self.outstanding = None;
                    self.retry_tick = tick + self.link.as_ref().map_or(1, |l| l.ticks_per_step.ceil() as u64);
                    if tonic::Code::from_i32(code) == tonic::Code::Internal {
                        self.internal_streak += 1;
                        let max = self.config.max_internal_rejections.max(1);
                        if self.internal_streak >= max {
                            return Err(RunError::Stopped(format!(
                                "the server refused {max} chunk requests in a row with INTERNAL (the model computes non-finite \
                                 actions): {field}: {message}"
                            )));
                        }
                    } else {
                        self.internal_streak = 0;
                    }
                }
            }
            FromLink::Chunk { chunk, received } => self.on_chunk(tick, chunk, received),
        }
        Ok(())
    }

    pub(super) fn maybe_request(&mut self, tick: u64) -> Result<(), RunError> {
        let Some(link) = self.link.as_ref() else { return Ok(()) };
        // The next chunk is here already, waiting for the current plan's end.
        if self.pending.is_some() {
            return Ok(());
        }
        if let Some(out) = &self.outstanding {
            if out.sent.elapsed() < self.config.request_timeout {
                return Ok(());
            }
            self.stats.request_timeouts += 1;
            self.outstanding = None;
        }
        let want = match &self.plan {
            None => true,
            Some(plan) => match plan.target_at(tick) {
                PlanTarget::Exhausted(_) => true,
                PlanTarget::Active { step, .. } => self.config.mode == Mode::Async && step + self.config.prefetch_steps >= plan.end_step(),
            },
        };
        // The server answers the latest sample: this tick's must have gone out.
        if !want || tick < self.retry_tick || self.last_sample_tick != Some(tick) {
            return Ok(());
        }
        let spec = link.spec.clone();
        let mut images = Vec::with_capacity(spec.cameras.len());
        for cam in &spec.cameras {
            let frame = match self.camera.capture_named(&cam.name, cam.width, cam.height) {
                Ok(frame) => frame,
                // A frame that went stale since this tick's read is never sent:
                // no request this tick (a ROS hand's next read holds the hand,
                // and stops the run if the camera stays stale).
                Err(e) if e.is_transient() => {
                    self.stats.driver_retries += 1;
                    self.record.send(Record::Event(self.since_start(), "driver_retry".into(), e.to_string()));
                    return Ok(());
                }
                Err(e) => return Err(e.into()),
            };
            images.push(Image {
                camera: cam.name.clone(),
                encoding: ImageEncoding::Rgb8 as i32,
                width: frame.width,
                height: frame.height,
                data: frame.rgb,
            });
        }
        match self.to_link.try_send(ToLink::Request(ChunkRequest { step_index: tick, images, ..Default::default() })) {
            Ok(()) => {
                self.stats.chunks_requested += 1;
                self.outstanding = Some(Outstanding { tick, sent: Instant::now(), miss_counted: false });
            }
            Err(_) => self.stats.samples_dropped += 1,
        }
        Ok(())
    }
}
