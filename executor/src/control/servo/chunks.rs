//! What the servo loop does with an arriving chunk: guard it, count it, and
//! adopt it as the plan at the right step (switching in async mode only
//! after `K_exec` steps of the current plan).

use super::*;
use crate::control::chunk_transition::{self, ChunkTransition};

impl Loop {
    /// A chunk for the outstanding request. Checked in this order, so that a
    /// malformed chunk is never counted or scheduled by its own claims: the
    /// shape against the spec (horizon, action_dim, length); in sync mode its
    /// age. Then it is adopted ([`Self::adopt`]), in async mode only once the
    /// current plan has run its steps ([`Self::maybe_switch`]).
    pub(super) fn on_chunk(&mut self, tick: u64, chunk: Chunk, received: Instant) {
        let t = self.since_start();
        let Some(out) = self.outstanding.take_if(|o| o.tick == chunk.step_index) else {
            self.stats.chunks_stale += 1;
            return;
        };
        let Some(link) = self.link.as_mut() else { return };
        self.stats.chunks_received += 1;
        // The server answered with a chunk: the model is not (or no longer) failing.
        self.internal_streak = 0;
        let latency = received.saturating_duration_since(out.sent);
        let latency_ms = latency.as_secs_f64() * 1e3;
        self.stats.latency_ms.push(latency_ms);
        self.stats.last_latency_ms = latency_ms;
        // The spec's shape, never the chunk's own declaration.
        let horizon = link.spec.horizon as usize;
        let dim = link.spec.action_dim as usize;
        let valid = validate_chunk(&link.spec, &chunk).is_ok();
        // Steps that elapsed since the observation when it arrived (async;
        // in sync the hand waited, so the chunk starts from step 0).
        let arrival_skip = match self.config.mode {
            Mode::Sync => 0,
            Mode::Async => Plan::elapsed_steps(chunk.step_index, tick, link.ticks_per_step),
        };
        let record = ChunkRecord {
            step_index: chunk.step_index,
            received_step: tick,
            latency_us: latency.as_micros() as u64,
            server: server_timings(&chunk),
            horizon: chunk.horizon,
            action_dim: chunk.action_dim,
            targets: chunk.targets.clone(),
            accepted: false,
            skipped_steps: arrival_skip as u32,
        };
        if !valid {
            self.retry_tick = tick + link.ticks_per_step.ceil() as u64;
            self.stats.interventions.rejected_chunk += 1;
            let rejection =
                Rejection::WrongShape { len: chunk.targets.len(), horizon: chunk.horizon as usize, max_horizon: horizon, action_dim: dim };
            let i = rejection.intervention();
            self.record.send(Record::Chunk(t, record));
            self.record.send(Record::Intervention(t, intervention_record(chunk.step_index, 0, &i, &rejection.to_string())));
            self.record.send(Record::Flush);
            return;
        }
        // Sync: the hand waited; an answer to an observation this old is not
        // executed (it could be up to request_timeout old). Ask again now.
        let max_age = self.config.max_chunk_age.unwrap_or(self.config.sync_deadline);
        let age = out.sent.elapsed();
        if self.config.mode == Mode::Sync && age > max_age {
            self.stats.chunks_too_old += 1;
            self.retry_tick = 0;
            self.record.send(Record::Chunk(t, record));
            self.record.send(Record::Event(t, "too_old".into(), format!("step {}: {age:?} old, max {max_age:?}", chunk.step_index)));
            if !out.miss_counted {
                self.outstanding = Some(out);
                self.count_miss("chunk older than the maximum age; dropped, holding the last safe target");
                self.outstanding = None;
            }
            return;
        }
        self.stats.delay_steps.push(arrival_skip as f64);
        let pending = Pending { chunk, record };
        // Prefetching hides the latency; it must not shorten the current
        // chunk's commitment: the new one waits for the plan's end.
        if self.config.mode == Mode::Async && self.plan_running(tick) {
            self.pending = Some(pending);
            return;
        }
        self.adopt(tick, pending);
    }

    /// Makes `pending` the plan from `tick`: skips the chunk steps already
    /// due (async: counted in ticks from its observation), takes the next
    /// `K_exec` of them (fewer when the horizon ends first) through the
    /// transition rule ([`chunk_transition::propose`], against the plan it
    /// replaces), guards the result and blends into it from the current
    /// command. A chunk with no committed step left (`K_exec` steps elapsed)
    /// is dropped as late.
    pub(super) fn adopt(&mut self, tick: u64, pending: Pending) {
        let Pending { chunk, mut record } = pending;
        let t = self.since_start();
        let Some(link) = self.link.as_ref() else { return };
        let horizon = link.spec.horizon as usize;
        let dim = link.spec.action_dim as usize;
        let exec = link.exec_steps.min(horizon);
        let retry = tick + link.ticks_per_step.ceil() as u64;
        let (anchor, skip) = match self.config.mode {
            Mode::Sync => (tick, 0),
            Mode::Async => (chunk.step_index, Plan::elapsed_steps(chunk.step_index, tick, link.ticks_per_step)),
        };
        record.skipped_steps = skip as u32;
        if skip >= exec {
            self.retry_tick = 0;
            self.stats.chunks_dropped_late += 1;
            self.record.send(Record::Chunk(t, record));
            self.record.send(Record::Event(t, "dropped_late".into(), format!("step {}: {skip} steps elapsed", chunk.step_index)));
            return;
        }
        let end = (skip + exec).min(horizon);
        let measured = self.reading.as_ref().map(|r| joints_to_actuators(&r.joints)).unwrap_or(self.command);
        let ticks_per_step = link.ticks_per_step;
        let Some(link) = self.link.as_mut() else { return };
        let rule = self.config.transition();
        let incoming =
            chunk_transition::Incoming { switch_tick: tick, anchor_tick: anchor, first_step: skip, ticks_per_step, old_cut: self.plan_cut };
        let guarded = match chunk.targets.get(skip * dim..end * dim) {
            Some(rows) => {
                // The rule changes what is proposed, never what is checked:
                // the guard sees the proposal like any chunk.
                let proposal = chunk_transition::propose(rule, rows, link.guard.actuator_map(), self.plan.as_ref(), incoming);
                link.guard.filter_chunk(proposal.as_deref().unwrap_or(rows), end - skip, &measured, Some(&self.command))
            }
            None => Err(Rejection::WrongShape { len: chunk.targets.len(), horizon, max_horizon: horizon, action_dim: dim }),
        };
        // `blend` averages the next chunk with this one's steps after the
        // plan's: kept unless the guard cut the plan (its next step collides).
        let tail = match (rule, chunk.targets.get(end * dim..horizon * dim)) {
            (ChunkTransition::Blend { .. }, Some(rest)) => raw_rows(rest, link.guard.actuator_map()),
            _ => Vec::new(),
        };
        match guarded {
            Err(rejection) => {
                self.retry_tick = retry;
                self.stats.interventions.rejected_chunk += 1;
                let i = rejection.intervention();
                self.record.send(Record::Chunk(t, record));
                self.record.send(Record::Intervention(t, intervention_record(chunk.step_index, skip, &i, &rejection.to_string())));
            }
            Ok(guarded) => {
                for i in &guarded.interventions {
                    match i.kind {
                        InterventionKind::Clamp => self.stats.interventions.clamp += 1,
                        InterventionKind::RateLimit => self.stats.interventions.rate_limit += 1,
                        InterventionKind::CollisionCut { .. } => self.stats.interventions.collision_cut += 1,
                        InterventionKind::Rejected => self.stats.interventions.rejected_chunk += 1,
                    }
                    self.record.send(Record::Intervention(t, intervention_record(chunk.step_index, skip, i, "")));
                }
                record.accepted = !guarded.targets.is_empty();
                self.record.send(Record::Chunk(t, record));
                self.finish_plan(tick);
                if guarded.targets.is_empty() {
                    // Cut at its first step: hold, and ask again after a step.
                    self.retry_tick = retry;
                } else {
                    self.stats.chunks_executed += 1;
                    self.plan_cut = guarded.targets.len() < end - skip;
                    let tail = if self.plan_cut { Vec::new() } else { tail };
                    self.plan = Some(Plan::new(anchor, ticks_per_step, skip, guarded.targets, self.command, tick).with_tail(tail));
                    self.plan_request = chunk.step_index;
                }
                self.stats.miss_streak = 0;
            }
        }
        self.record.send(Record::Flush);
    }
}

/// Raw chunk rows (the spec's order, row-major) in hand order; empty when
/// a row is not one value per actuator (the shape was checked before) or a
/// value is not finite: these steps are never executed, so nothing else
/// checked them, and a bad one must not spoil the next chunk's blend.
fn raw_rows(rows: &[f32], map: &crate::hand::ActuatorMap) -> Vec<ActuatorVector> {
    if rows.iter().any(|v| !v.is_finite()) {
        return Vec::new();
    }
    let mut out = Vec::with_capacity(rows.len() / crate::hand::ACTUATOR_COUNT);
    for row in rows.chunks(crate::hand::ACTUATOR_COUNT) {
        let Ok(row) = <&[f32; crate::hand::ACTUATOR_COUNT]>::try_from(row) else { return Vec::new() };
        out.push(map.to_hand(&row.map(f64::from)));
    }
    out
}

fn server_timings(chunk: &Chunk) -> ServerTimings {
    let d = chunk.timings.unwrap_or_default();
    ServerTimings {
        queue_us: d.queue_us,
        preprocess_us: d.preprocess_us,
        backbone_us: d.backbone_us,
        tactile_encoder_us: d.tactile_encoder_us,
        fusion_us: d.fusion_us,
        head_us: d.head_us,
        total_us: d.total_us,
        batch_size: d.batch_size,
    }
}

/// `first_step`: the chunk step the guard's step 0 is (the steps skipped in async).
fn intervention_record(step_index: u64, first_step: usize, i: &Intervention, detail: &str) -> InterventionRecord {
    let kind = match i.kind {
        InterventionKind::Clamp => "clamp",
        InterventionKind::RateLimit => "rate_limit",
        InterventionKind::CollisionCut { .. } => "collision_cut",
        InterventionKind::Rejected => "rejected_chunk",
    };
    InterventionRecord {
        kind: kind.into(),
        step_index,
        actuator: i.actuator.map(|a| a.name().to_owned()),
        requested: i.requested.is_finite().then_some(i.requested),
        applied: i.applied.is_finite().then_some(i.applied),
        detail: if detail.is_empty() { format!("{:?} at chunk step {}", i.kind, first_step + i.step) } else { detail.to_owned() },
    }
}
