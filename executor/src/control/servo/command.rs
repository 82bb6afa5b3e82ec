//! One tick's command: the target (the plan's or the operator's), the
//! deadline-miss check, and the command filter every command passes before
//! it reaches the driver.

use super::*;

impl Loop {
    /// This tick's target and whether the hand holds (no valid target):
    /// the plan's, or the operator's (sampled on the teleop clock, which
    /// advances by the guard's `min(dt, period)`: see control::teleop).
    pub(super) fn tick_target(&mut self, tick: u64, dt: Duration) -> (ActuatorVector, bool) {
        if let TargetSource::Teleop(t) = &mut self.targets {
            let step = t.tick(Instant::now(), self.t0.elapsed().as_secs_f64(), dt.min(self.period).as_secs_f64());
            let at = self.since_start();
            for (kind, detail) in step.events {
                self.record.send(Record::Event(at, kind.into(), detail));
            }
            return (step.target, step.holding);
        }
        #[cfg(feature = "sim")]
        let at = self.since_start();
        #[cfg(feature = "sim")]
        if let TargetSource::Scripted(s) = &mut self.targets {
            let tactile = self.reading.as_ref().map_or([0.0; crate::driver::TACTILE_CHANNELS], |r| r.tactile);
            let (target, changes) = s.script.tick(&tactile, dt.min(self.period).as_secs_f64());
            for (digit, phase) in changes {
                let text = format!("{}:{}", ["ff", "mf", "th"][digit], phase.as_str());
                self.record.send(Record::Event(at, "script_phase".into(), text.clone()));
                s.summary.phases.push(text);
            }
            return (target, false);
        }
        let target = match &self.plan {
            Some(plan) => plan.target_at(tick),
            None => PlanTarget::Exhausted(self.command),
        };
        match target {
            PlanTarget::Active { target, .. } => (target, false),
            PlanTarget::Exhausted(hold) => (hold, true),
        }
    }

    pub(super) fn step_command(&mut self, tick: u64) -> Result<(), RunError> {
        // The wall time since the last command: the guard's rate limit, and
        // the teleop clock's advance.
        let dt = Instant::now().saturating_duration_since(self.last_sent);
        let (target, holding) = self.tick_target(tick, dt);
        let waiting = holding && self.link.is_some();
        if holding {
            self.stats.stall_ticks += 1;
        }
        // A miss: the hand ran out of valid targets (async), or a sync request
        // is older than its deadline. Counted once per request.
        let t = self.since_start();
        if let Some(out) = self.outstanding.as_ref() {
            let late = match self.config.mode {
                Mode::Async => waiting && self.plan.is_some(),
                Mode::Sync => out.sent.elapsed() > self.config.sync_deadline,
            };
            if late {
                self.count_miss("no valid chunk in time; holding the last safe target");
            }
        }
        // Every command is filtered here, whatever produced it: limits, the
        // rate limit over the wall time since the last command, and the
        // collision check. An unsafe one is not sent; the hand holds.
        let command = match self.filter.next(&self.command, &target, dt, self.period) {
            CommandDecision::Send(command) => {
                if let TargetSource::Teleop(t) = &mut self.targets {
                    t.note_sent(&target, &command);
                }
                #[cfg(feature = "sim")]
                if let TargetSource::Scripted(s) = &mut self.targets
                    && (0..target.len()).any(|a| (target[a] - command[a]).abs() > 1e-9)
                {
                    s.summary.guard_clipped_ticks += 1;
                }
                command
            }
            CommandDecision::Hold { hold, reason } => {
                self.stats.interventions.command_held += 1;
                let record = InterventionRecord {
                    kind: "command_held".into(),
                    step_index: tick,
                    actuator: None,
                    requested: None,
                    applied: None,
                    detail: format!("{}: the tick's command was not sent; holding the previous one", reason.as_str()),
                };
                self.record.send(Record::Intervention(t, record));
                // Nothing to send: the driver already holds `hold`.
                self.command = hold;
                return Ok(());
            }
        };
        self.driver.command(&command)?;
        self.last_sent = Instant::now();
        self.last_sent_tick = tick;
        self.command = command;
        // `/hand/commands`: batched on this thread, handed over without a wait.
        self.record.command(tick, self.last_sent, &command);
        Ok(())
    }
}
