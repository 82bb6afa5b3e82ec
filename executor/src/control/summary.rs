//! What a rollout did, for the end-of-run report and `--json`.

use serde::Serialize;

pub use crate::percentiles::Percentiles;

/// Count, mean, smallest and largest of a per-chunk count.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct StepCounts {
    /// Number of chunks summarised.
    pub chunks: usize,
    /// Mean; 0 when `chunks` is 0.
    pub mean: f64,
    /// Smallest; 0 when `chunks` is 0.
    pub min: u64,
    /// Largest; 0 when `chunks` is 0.
    pub max: u64,
}

impl StepCounts {
    /// Summary of `values` (one per chunk).
    pub fn of(values: &[u64]) -> Self {
        let (Some(&min), Some(&max)) = (values.iter().min(), values.iter().max()) else {
            return Self::default();
        };
        let mean = values.iter().sum::<u64>() as f64 / values.len() as f64;
        Self { chunks: values.len(), mean, min, max }
    }
}

/// Interventions by kind, over the whole run.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq, Eq)]
pub struct InterventionSummary {
    /// Actuator targets clamped to their limits (rad), counted per actuator
    /// and chunk step.
    pub clamp: u64,
    /// Actuator targets shortened by the rate limit (rad/s), counted per
    /// actuator and chunk step.
    pub rate_limit: u64,
    /// Chunks cut at a self-colliding step.
    pub collision_cut: u64,
    /// Chunks the guard refused whole (bad shape or non-finite values).
    pub rejected_chunk: u64,
    /// Servo ticks whose final command (an interpolated or blended target,
    /// after the per-tick rate limit) self-collided or was not finite, so it
    /// was not sent and the previous command was held.
    pub command_held: u64,
}

impl InterventionSummary {
    /// All kinds together.
    pub fn total(&self) -> u64 {
        self.clamp + self.rate_limit + self.collision_cut + self.rejected_chunk + self.command_held
    }
}

/// The end-of-run summary (`--json` prints this object; fields are stable).
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct RunSummary {
    /// `sync` or `async`; `teleop` for `tacsushi-executor teleop`; `scripted` for `collect`.
    pub mode: String,
    /// Model identifier from the first session's spec; empty if none opened.
    pub model_id: String,
    /// Hex sha256 of the model package from the first session's spec; empty
    /// if none opened.
    pub model_hash: String,
    /// Wall time of the control loop, seconds.
    pub duration_s: f64,
    /// Servo ticks run.
    pub ticks: u64,
    /// Chunk requests handed to the network thread.
    pub chunks_requested: u64,
    /// Chunks that answered the outstanding request.
    pub chunks_received: u64,
    /// Chunks whose guarded steps were executed.
    pub chunks_executed: u64,
    /// Chunks that arrived after their executable steps had passed.
    pub chunks_dropped_late: u64,
    /// Replies whose step index matched no outstanding request.
    pub chunks_stale: u64,
    /// Requests the server refused (MessageError).
    pub server_rejections: u64,
    /// Every MessageError the server sent (sample and chunk request refusals),
    /// by gRPC code name (`"INTERNAL"`, `"INVALID_ARGUMENT"`, ...): the code
    /// says whether the fault is ours (3) or the model's (13).
    pub rejections_by_code: std::collections::BTreeMap<String, u64>,
    /// Sync: chunks that arrived after the maximum chunk age and were
    /// dropped (and requested again) instead of executed.
    pub chunks_too_old: u64,
    /// Servo ticks that started more than one servo period late (a stall,
    /// e.g. a slow camera capture); the rate limit runs on wall time, so
    /// these cannot speed the hand up.
    pub servo_overruns: u64,
    /// Driver calls that timed out and were retried (the hand held).
    pub driver_retries: u64,
    /// Requests that got no answer within the request timeout.
    pub request_timeouts: u64,
    /// Times the hand ran out of valid targets and held.
    pub deadline_misses: u64,
    /// Control steps (of the spec's step period) the hand held because the
    /// session was lost, from the loss until a new session opened, rounded
    /// up per outage; the wait for the first session at start is not an
    /// outage. Counted apart from `deadline_misses` (no request was
    /// outstanding), but `--fail-on-miss` counts both ([`Self::missed`]).
    pub outage_steps: u64,
    /// Chunk steps each chunk executed before the next one took over, the
    /// session was lost, or its plan ended (`K_exec`, 12, when every chunk
    /// runs its commitment; fewer for a chunk cut by the guard or one that
    /// arrived so late that its horizon ended first). A plan still running
    /// when the run ends is left out.
    pub executed_steps: StepCounts,
    /// Chunk transitions over the executed targets: the boundary jump, the
    /// velocity cosine across it, the intra-chunk acceleration (see
    /// [`super::transitions`]).
    pub transitions: super::TransitionSummary,
    /// The rule new chunks took over with (`--chunk-transition`, with its
    /// parameter; see [`super::chunk_transition`]).
    pub chunk_transition: super::ChunkTransition,
    /// Why the last session was lost or could not be opened (the first
    /// failure of each outage), if one was.
    pub link_error: Option<String>,
    /// Longest run of consecutive missed chunks.
    pub longest_miss_streak: u64,
    /// Fraction of ticks spent holding while waiting for a chunk.
    pub stall_fraction: f64,
    /// Request-to-arrival latency on the executor's clock, ms.
    pub latency_ms: Percentiles,
    /// Steps of a chunk already executed when it arrived (async), per chunk.
    pub delay_steps: Percentiles,
    /// How late each servo tick woke up, microseconds.
    pub servo_lateness_us: Percentiles,
    /// The servo thread's scheduling as the kernel took it (`--servo-sched`).
    pub servo_sched: Option<crate::sched::Applied>,
    /// `--servo-cpu` as the kernel took it (the servo thread's CPUs read
    /// back, the others'); `None` when not pinned.
    pub servo_cpu: Option<crate::sched::Pinned>,
    /// `--lock-memory`: the process's locked and resident memory at the end
    /// of the run; `None` when not locked.
    pub memory_lock: Option<crate::sched::MemoryLock>,
    /// Guard interventions by kind.
    pub interventions: InterventionSummary,
    /// Times the server went away.
    pub disconnects: u64,
    /// Sessions opened (1 + reconnects + moves).
    pub sessions: u64,
    /// Sessions the server moved (`Reconnect`: it drained, or the session
    /// reached its maximum age), continued on a new session without holding.
    pub moves: u64,
    /// Sensor samples dropped because the network queue was full.
    pub samples_dropped: u64,
    /// Recording file, when `--record` was given.
    pub record_path: Option<String>,
    /// Messages written per topic.
    pub record_messages: std::collections::BTreeMap<String, u64>,
    /// Frames written, dropped and skipped by the recording, when there was one.
    pub recording: Option<crate::record::live::LiveStats>,
    /// Why the run ended early, if it did.
    pub stopped_because: Option<String>,
    /// Teleop: what the operator source did (the policy fields above stay 0).
    pub teleop: Option<super::TeleopSummary>,
    /// `collect`: what the scripted demonstrator did.
    #[cfg(feature = "sim")]
    pub scripted: Option<super::ScriptSummary>,
    /// A run of the sim task (`collect`, `run --task-seed`): the ball and
    /// the judge's verdict (set after the run).
    #[cfg(feature = "sim")]
    pub task: Option<crate::task::outcome::TaskResult>,
    /// `--hand shadow-ros`: joint-state inter-arrival and jitter, and the
    /// state-to-command latency, measured in the driver; `null` for the sim.
    pub ros: Option<crate::ros::RosFigures>,
    /// The policy server's URL (empty for teleop).
    pub server: String,
    /// The share of received chunks the guard may cut or reject before the
    /// run counts as failed ([`RunConfig::max_cut_share`](super::RunConfig::max_cut_share)).
    pub max_cut_share: f64,
    /// Settings accepted but not in effect exactly as typed (a rate above an
    /// actuator's URDF velocity, ...), one line each.
    pub setting_notes: Vec<String>,
}

/// How a run that did not do its job ended, for the exit status.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RunFailure {
    /// Nothing moved the hand: no server answered, no operator frame came.
    /// The hand only held where it was.
    NeverStarted(String),
    /// The run stopped early for a reason, holding the hand safely, or it
    /// ran but executed no chunk at all.
    Stopped(String),
    /// The run went to the end, but the guard cut more chunks than
    /// `max_cut_share` allows: the policy and the settings do not fit.
    GuardCut(String),
}

impl RunFailure {
    /// The explanation printed to the user.
    pub fn why(&self) -> &str {
        match self {
            RunFailure::NeverStarted(w) | RunFailure::Stopped(w) | RunFailure::GuardCut(w) => w,
        }
    }
}

impl std::fmt::Display for RunFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.why())
    }
}

impl RunSummary {
    /// What `--fail-on-miss` counts: deadline misses plus the control steps
    /// held during outages.
    pub fn missed(&self) -> u64 {
        self.deadline_misses + self.outage_steps
    }

    /// Why the run failed, if it did: it stopped early for any reason but
    /// Ctrl-C, it never received a chunk (the server was never reachable,
    /// or never answered), it executed none of the chunks it received, or
    /// the guard cut more than `max_cut_share` of them. The text alone:
    /// [`Self::failure_kind`] classifies it.
    pub fn failure(&self) -> Option<String> {
        self.failure_kind().map(|f| f.why().to_owned())
    }

    /// [`Self::failure`], classified for the exit status.
    pub fn failure_kind(&self) -> Option<RunFailure> {
        if let Some(why) = self.stopped_because.as_deref().filter(|w| *w != "interrupted") {
            // A policy run that never opened a session never moved the hand.
            return Some(if self.chunks_received == 0 && self.sessions == 0 && self.teleop.is_none() {
                RunFailure::NeverStarted(why.to_owned())
            } else {
                RunFailure::Stopped(why.to_owned())
            });
        }
        if let Some(t) = &self.teleop {
            if t.updates > 0 {
                return None;
            }
            return Some(RunFailure::NeverStarted(format!(
                "no landmark frame from {} was applied in {:.1} s ({} lines received, {} admitted, {} dropped)",
                t.landmarks,
                self.duration_s,
                t.lines_received,
                t.frames_admitted,
                t.dropped()
            )));
        }
        if self.chunks_received == 0 {
            let cause = match &self.link_error {
                Some(e) => format!("last connection error: {e}"),
                None if self.sessions == 0 => "no session opened".to_owned(),
                None => "the server answered no chunk request".to_owned(),
            };
            return Some(RunFailure::NeverStarted(format!(
                "no chunk received from the policy server in {:.1} s ({cause})",
                self.duration_s
            )));
        }
        let cut = self.interventions.collision_cut + self.interventions.rejected_chunk;
        if self.chunks_executed == 0 {
            return Some(RunFailure::Stopped(format!(
                "no chunk was executed: {} received, {cut} cut or rejected by the guard, {} dropped late, {} too old \
                 (the hand held still for the whole run; a collision margin above a pose's clearance cuts every chunk)",
                self.chunks_received, self.chunks_dropped_late, self.chunks_too_old
            )));
        }
        let share = cut as f64 / self.chunks_received as f64;
        if share > self.max_cut_share {
            return Some(RunFailure::GuardCut(format!(
                "the guard cut or rejected {cut} of {} chunks ({:.0} %, above the allowed {:.0} %, --max-cut-share): \
                 the policy's targets and the guard's settings (--margin, limits) do not fit",
                self.chunks_received,
                share * 100.0,
                self.max_cut_share * 100.0
            )));
        }
        None
    }

    /// The human summary printed at the end of `run` (and `teleop`).
    pub fn human(&self) -> String {
        if let Some(t) = &self.teleop {
            return self.human_teleop(t);
        }
        let i = &self.interventions;
        let mut s = format!(
            "mode {} on {} ({}) at {}\n\
             ran {:.1} s, {} ticks; sessions {}, disconnects {}, moves {}\n\
             chunks: {} requested, {} received, {} executed, {} dropped late, {} stale, {} refused by server, {} timed out\n\
             latency ms: p50 {:.2}  p99 {:.2}  max {:.2}   delay steps p50 {:.0} max {:.0}\n\
             deadline misses {} (longest streak {}), outage steps {}, stall {:.1}% of ticks\n\
             executed steps per chunk: mean {:.1} min {} max {} ({} chunks)\n\
             transitions ({}): boundary jump rad p50 {:.4} p99 {:.4}, velocity cosine p50 {:.2} p99 {:.2}, \
             intra-chunk accel rad/step2 p50 {:.4} p99 {:.4}\n\
             interventions: clamp {}, rate limit {} (steps farther than --max-rate allows, shortened), collision cut {}, \
             rejected chunk {}, command held {}\n\
             servo lateness us: p50 {:.0}  p99 {:.0}  max {:.0} ({})",
            self.mode,
            if self.model_id.is_empty() { "no model" } else { self.model_id.as_str() },
            if self.model_hash.is_empty() { "no session opened" } else { self.model_hash.get(..12).unwrap_or(&self.model_hash) },
            self.server,
            self.duration_s,
            self.ticks,
            self.sessions,
            self.disconnects,
            self.moves,
            self.chunks_requested,
            self.chunks_received,
            self.chunks_executed,
            self.chunks_dropped_late,
            self.chunks_stale,
            self.server_rejections,
            self.request_timeouts,
            self.latency_ms.p50,
            self.latency_ms.p99,
            self.latency_ms.max,
            self.delay_steps.p50,
            self.delay_steps.max,
            self.deadline_misses,
            self.longest_miss_streak,
            self.outage_steps,
            self.stall_fraction * 100.0,
            self.executed_steps.mean,
            self.executed_steps.min,
            self.executed_steps.max,
            self.executed_steps.chunks,
            self.chunk_transition,
            self.transitions.boundary_jump_rad.p50,
            self.transitions.boundary_jump_rad.p99,
            self.transitions.boundary_velocity_cosine.p50,
            self.transitions.boundary_velocity_cosine.p99,
            self.transitions.intra_chunk_accel_rad.p50,
            self.transitions.intra_chunk_accel_rad.p99,
            i.clamp,
            i.rate_limit,
            i.collision_cut,
            i.rejected_chunk,
            i.command_held,
            self.servo_lateness_us.p50,
            self.servo_lateness_us.p99,
            self.servo_lateness_us.max,
            self.servo_sched_text(),
        );
        if !self.rejections_by_code.is_empty() {
            let codes: Vec<String> = self.rejections_by_code.iter().map(|(c, n)| format!("{c} {n}")).collect();
            s.push_str(&format!("\nserver refusals by code: {}", codes.join(", ")));
        }
        if self.chunks_too_old + self.servo_overruns + self.driver_retries > 0 {
            s.push_str(&format!(
                "\nchunks too old {}, servo overruns {}, driver retries {}",
                self.chunks_too_old, self.servo_overruns, self.driver_retries
            ));
        }
        self.push_common_tail(&mut s);
        s
    }

    fn human_teleop(&self, t: &super::TeleopSummary) -> String {
        let d = &t.drops;
        let mut s = format!(
            "teleop from {} on {:.1} s, {} ticks\n\
             landmark lines {}: {} admitted; dropped: {} malformed, {} low confidence, {} wrong hand, {} out of order, \
             {} time jump, {} stale, {} queue overflow, {} degenerate; clock resets {}\n\
             filter updates {} (collision refused {}); operator lost {} times, held {:.1}% of ticks\n\
             guard: clipped {} teleop commands, command held {}\n\
             servo lateness us: p50 {:.0}  p99 {:.0}  max {:.0} ({})",
            t.landmarks,
            self.duration_s,
            self.ticks,
            t.lines_received,
            t.frames_admitted,
            d.malformed,
            d.low_confidence,
            d.wrong_hand,
            d.out_of_order,
            d.time_jump,
            d.stale,
            t.queue_overflow,
            t.retarget_failures,
            t.clock_resets,
            t.updates,
            t.collision_refusals,
            t.operator_losses,
            if self.ticks == 0 { 0.0 } else { 100.0 * t.operator_hold_ticks as f64 / self.ticks as f64 },
            t.guard_clipped_ticks,
            self.interventions.command_held,
            self.servo_lateness_us.p50,
            self.servo_lateness_us.p99,
            self.servo_lateness_us.max,
            self.servo_sched_text(),
        );
        self.push_common_tail(&mut s);
        s
    }

    fn servo_sched_text(&self) -> String {
        let mut s = self.servo_sched.as_ref().map_or_else(|| "scheduling unknown".to_owned(), |a| format!("servo thread: {a}"));
        if let Some(p) = &self.servo_cpu {
            s.push_str(&format!("; {p}"));
        }
        if let Some(m) = &self.memory_lock {
            s.push_str(&format!("; {m}"));
        }
        s
    }

    /// The lines both kinds of run end with: the ROS driver's figures, the
    /// recording, and why the run stopped or failed.
    fn push_common_tail(&self, s: &mut String) {
        if let Some(r) = &self.ros {
            s.push_str(&format!(
                "\nros: {} joint states, inter-arrival ms p50 {:.2} p99 {:.2} max {:.2} (nominal {:.1}), jitter ms p50 {:.2} p99 {:.2}, \
                 {} bunched; state to command ms p50 {:.2} p99 {:.2} max {:.2} (read to command p50 {:.2} p99 {:.2})",
                r.joint_states,
                r.interarrival_ms.p50,
                r.interarrival_ms.p99,
                r.interarrival_ms.max,
                r.nominal_period_ms,
                r.jitter_ms.p50,
                r.jitter_ms.p99,
                r.bunched,
                r.state_to_command_ms.p50,
                r.state_to_command_ms.p99,
                r.state_to_command_ms.max,
                r.read_to_command_ms.p50,
                r.read_to_command_ms.p99,
            ));
        }
        if let Some(path) = &self.record_path {
            let total: u64 = self.record_messages.values().sum();
            s.push_str(&format!("\nrecording: {path} ({total} messages)"));
            if let Some(r) = &self.recording {
                s.push_str(&format!(
                    "; frames {} ({} dropped), servo commands {} ({} dropped)",
                    r.frames, r.frames_dropped, r.commands, r.commands_dropped
                ));
            }
        }
        for note in &self.setting_notes {
            s.push_str(&format!("\nsetting: {note}"));
        }
        if let Some(why) = &self.stopped_because {
            s.push_str(&format!("\nstopped early: {why}"));
        } else if let Some(why) = self.failure() {
            s.push_str(&format!("\nfailed: {why}"));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        let p = Percentiles::of(&v);
        assert_eq!((p.count, p.p50, p.p99, p.max), (100, 50.0, 99.0, 100.0));
        assert_eq!(Percentiles::of(&[]), Percentiles::default());
        assert_eq!(Percentiles::of(&[3.0]).p99, 3.0);
    }

    #[test]
    fn step_counts_and_failures() {
        assert_eq!(StepCounts::of(&[12, 12, 6]), StepCounts { chunks: 3, mean: 10.0, min: 6, max: 12 });
        assert_eq!(StepCounts::of(&[]), StepCounts::default());
        let ok = RunSummary { chunks_received: 3, chunks_executed: 3, max_cut_share: 0.5, ..RunSummary::default() };
        assert_eq!(ok.failure(), None);
        let interrupted = RunSummary { stopped_because: Some("interrupted".into()), ..ok.clone() };
        assert_eq!(interrupted.failure(), None);
        let never = RunSummary { link_error: Some("cannot connect to http://127.0.0.1:1: refused".into()), ..RunSummary::default() };
        let why = never.failure().unwrap_or_default();
        assert!(why.starts_with("no chunk received") && why.contains("refused"), "{why}");
        assert!(never.human().contains("failed: no chunk received"), "{}", never.human());
        assert!(matches!(never.failure_kind(), Some(RunFailure::NeverStarted(_))));
        let outage = RunSummary { deadline_misses: 1, outage_steps: 40, ..ok.clone() };
        assert_eq!(outage.missed(), 41);
        let stopped = RunSummary { stopped_because: Some("hand driver: tip FF in error".into()), sessions: 1, ..ok };
        assert_eq!(stopped.failure_kind(), Some(RunFailure::Stopped("hand driver: tip FF in error".into())));
    }

    /// The first-run trap of a margin above the open hand's clearance: 38
    /// chunks received, every one cut at step 0, none executed. It is a
    /// failure, never a clean run, and so is a run whose chunks are mostly cut.
    #[test]
    fn a_run_that_executed_nothing_or_was_mostly_cut_fails() {
        let i = InterventionSummary { collision_cut: 38, ..InterventionSummary::default() };
        let frozen = RunSummary {
            chunks_received: 38,
            chunks_executed: 0,
            interventions: i,
            stall_fraction: 1.0,
            max_cut_share: 0.5,
            ..RunSummary::default()
        };
        let why = frozen.failure().unwrap_or_default();
        assert!(why.starts_with("no chunk was executed: 38 received, 38 cut"), "{why}");
        assert!(matches!(frozen.failure_kind(), Some(RunFailure::Stopped(_))));
        assert!(frozen.human().contains("failed: no chunk was executed"), "{}", frozen.human());
        // 20 of 38 cut (53 %) is above half; 19 of 38 is not.
        let i = InterventionSummary { collision_cut: 15, rejected_chunk: 5, ..InterventionSummary::default() };
        let mostly_cut = RunSummary { chunks_executed: 38, interventions: i, ..frozen.clone() };
        let why = mostly_cut.failure().unwrap_or_default();
        assert!(why.contains("cut or rejected 20 of 38 chunks (53 %, above the allowed 50 %"), "{why}");
        assert!(matches!(mostly_cut.failure_kind(), Some(RunFailure::GuardCut(_))));
        let i = InterventionSummary { collision_cut: 19, ..InterventionSummary::default() };
        assert_eq!(RunSummary { chunks_executed: 38, interventions: i, ..frozen }.failure(), None);
    }

    #[test]
    fn the_header_names_the_server_when_no_session_opened() {
        let s = RunSummary { mode: "async".into(), server: "http://127.0.0.1:1".into(), ..RunSummary::default() };
        assert!(s.human().starts_with("mode async on no model (no session opened) at http://127.0.0.1:1\n"), "{}", s.human());
    }

    /// A teleop run has no chunks: it fails only when no landmark frame was
    /// applied, and says what the source delivered.
    #[test]
    fn teleop_runs_fail_on_no_applied_frame_not_on_no_chunk() {
        let t = super::super::TeleopSummary { landmarks: "udp://127.0.0.1:5005".into(), lines_received: 4, ..Default::default() };
        let idle = RunSummary { mode: "teleop".into(), teleop: Some(t.clone()), ..RunSummary::default() };
        let why = idle.failure().unwrap_or_default();
        assert!(why.contains("no landmark frame from udp://127.0.0.1:5005") && why.contains("4 lines received"), "{why}");
        let ran = RunSummary { teleop: Some(super::super::TeleopSummary { updates: 3, ..t }), ..idle };
        assert_eq!(ran.failure(), None);
        assert!(ran.human().starts_with("teleop from udp://127.0.0.1:5005"), "{}", ran.human());
    }
}
