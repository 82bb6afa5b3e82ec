//! The audit of a recording's command stream (`/hand/commands`, issue #27,
//! item 7): from the file alone, did every command the hand got keep the
//! guard's limits? Per command, with the hand crate's own bounds and checks
//! (nothing re-derived here):
//!
//! - every value finite and inside its actuator's limits ([`Actuator::limits`]);
//! - the step from the previous command at most what the guard lets that
//!   actuator move in one command: `min(speed / servo_hz, MAX_COMMAND_STEP_RAD)`,
//!   where `speed` is the filter's for the run's `max_rate_rad_s`
//!   ([`CommandFilter::speed`]: the rate capped by the actuator's URDF
//!   velocity). The filter moves at most `speed * min(dt, period)`, so this
//!   holds whatever the ticks' lateness. Without the run's rate, the hand's
//!   fastest velocity stands in (the loosest the guard ever runs); without its
//!   servo rate, only the absolute [`MAX_COMMAND_STEP_RAD`];
//! - the collision verdict of the command filter ([`CommandFilter::is_safe`]:
//!   clear of self-collision by the run's margin over the whole J1/J2 split
//!   interval of every coupled finger);
//! - ticks and times that never go back, command indices without gaps (a gap
//!   is a block the recorder's queue dropped: those commands are not audited);
//! - the achieved command rate at most [`MAX_RATE_SHARE`] of the run's servo
//!   rate (commands coming faster than the ticks would move the hand faster
//!   than the per-command bound allows). A lower rate is a figure, not a
//!   problem: a tick whose command the guard held sends nothing.
//!
//! A recording made before the stream existed has no `/hand/commands`
//! channel: its audit says the stream is absent, which is not a problem (there
//! is nothing to audit, and such a file claims nothing). Nor is a file with the
//! channel but no command and none dropped: the executor always records the
//! command in force at the start, so only a tool that commands no hand writes
//! one (the bench's replay, a test). No command because all were dropped is a
//! problem.

use serde::Serialize;

use super::{CommandStream, RUN_METADATA, STATS_METADATA, topics};
use crate::guard::{CommandFilter, DEFAULT_COLLISION_MARGIN_M, MAX_COMMAND_STEP_RAD, fastest_velocity};
use crate::hand::{Actuator, actuator_limits};

/// A step this much above [`MAX_COMMAND_STEP_RAD`] still passes: the filter's
/// `prev + clamp(target - prev, ±bound)` rounds, and the difference read back
/// can exceed the bound by an ulp or two.
pub const STEP_TOLERANCE_RAD: f64 = 1e-9;
/// The achieved command rate may exceed the servo rate by this share (late
/// ticks catch up back to back, but on average keep the rate) before it is a problem.
pub const MAX_RATE_SHARE: f64 = 1.1;
/// Problems listed per kind; more are counted in one line.
pub const MAX_LISTED: usize = 10;

/// Where and how far the largest step went.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LargestStep {
    /// The command that made it (its index in the stream).
    pub command: u64,
    /// Its servo tick.
    pub tick: u64,
    /// The actuator.
    pub actuator: &'static str,
    /// |value - previous value| (rad).
    pub step_rad: f64,
}

/// What [`audit`] found. Figures are `None` where nothing could be measured.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CommandAudit {
    /// Whether the recording has the `/hand/commands` channel.
    pub present: bool,
    /// Commands read.
    pub commands: u64,
    /// Blocks read.
    pub blocks: u64,
    /// Commands missing from the stream: index gaps, or `commands_dropped` in
    /// `recording_stats` if larger.
    pub dropped: u64,
    /// Time from the first to the last command (s), command 0 (sent before the
    /// episode start) left out.
    pub span_s: Option<f64>,
    /// Commands per second over `span_s`.
    pub achieved_hz: Option<f64>,
    /// The run's servo rate (its `run` metadata).
    pub servo_hz: Option<f64>,
    /// Longest time between two consecutive commands (ms).
    pub longest_gap_ms: Option<f64>,
    /// The largest per-command step, any actuator.
    pub largest_step: Option<LargestStep>,
    /// The guard's absolute per-command step bound (rad), whatever the rates.
    pub step_bound_rad: f64,
    /// The run's guard rate (`max_rate_rad_s` of its `run` metadata).
    pub max_rate_rad_s: Option<f64>,
    /// The per-command step bound applied to each actuator (rad), by name.
    pub step_bounds_rad: std::collections::BTreeMap<&'static str, f64>,
    /// Where the bounds come from: `run` (its servo and guard rates),
    /// `servo_hz only` (the hand's fastest velocity for the rate) or
    /// `absolute cap only` (no servo rate recorded).
    pub step_bound_basis: &'static str,
    /// Steps above the bound.
    pub steps_over_bound: u64,
    /// Values outside their actuator's limits (or not finite).
    pub values_outside_limits: u64,
    /// The collision margin the verdicts used (m): the run's.
    pub collision_margin_m: f64,
    /// Commands whose collision verdict was computed (a command equal to the
    /// previous one has its verdict).
    pub collision_checked: u64,
    /// Commands the verdict finds within the margin.
    pub colliding: u64,
    /// Every problem, in the style of `inspect`'s `problem:` lines.
    pub problems: Vec<String>,
}

/// A number of the run configuration (the `run` metadata's `config` JSON).
fn run_number(stream: &CommandStream, key: &str) -> Option<f64> {
    let text = stream.inspection.metadata.get(RUN_METADATA)?.get("config")?;
    serde_json::from_str::<serde_json::Value>(text).ok()?.get(key)?.as_f64()
}

/// Collects problems of one kind, listing the first [`MAX_LISTED`].
struct Kind<'a> {
    out: &'a mut Vec<String>,
    listed: usize,
    more: u64,
}

impl<'a> Kind<'a> {
    fn new(out: &'a mut Vec<String>) -> Self {
        Self { out, listed: 0, more: 0 }
    }

    fn push(&mut self, problem: impl FnOnce() -> String) {
        if self.listed < MAX_LISTED {
            self.out.push(problem());
            self.listed += 1;
        } else {
            self.more += 1;
        }
    }

    fn close(self, what: &str) {
        if self.more > 0 {
            self.out.push(format!("... and {} more {what}", self.more));
        }
    }
}

/// Audits `stream` (see the [module docs](self)).
pub fn audit(stream: &CommandStream) -> CommandAudit {
    let servo_hz = run_number(stream, "servo_hz").filter(|hz| hz.is_finite() && *hz > 0.0);
    let max_rate = run_number(stream, "max_rate_rad_s").filter(|r| r.is_finite() && *r > 0.0);
    let margin = run_number(stream, "collision_margin_m").unwrap_or(DEFAULT_COLLISION_MARGIN_M);
    let mut out = CommandAudit {
        present: stream.present,
        commands: stream.commands.len() as u64,
        blocks: stream.blocks,
        dropped: 0,
        span_s: None,
        achieved_hz: None,
        servo_hz,
        longest_gap_ms: None,
        largest_step: None,
        step_bound_rad: MAX_COMMAND_STEP_RAD,
        max_rate_rad_s: max_rate,
        step_bounds_rad: Default::default(),
        step_bound_basis: match (servo_hz, max_rate) {
            (Some(_), Some(_)) => "run",
            (Some(_), None) => "servo_hz only",
            (None, _) => "absolute cap only",
        },
        steps_over_bound: 0,
        values_outside_limits: 0,
        collision_margin_m: margin,
        collision_checked: 0,
        colliding: 0,
        problems: Vec::new(),
    };
    if !stream.present {
        return out;
    }
    let reported = stream.inspection.metadata.get(STATS_METADATA).and_then(|s| s.get("commands_dropped")).and_then(|v| v.parse().ok());
    if stream.commands.is_empty() {
        // The executor records at least the command in force at the start; a file with
        // the channel and no command, none dropped, was written by a tool that sends
        // the hand nothing (a replay, a converter): nothing to audit.
        out.dropped = reported.unwrap_or(0);
        if out.dropped > 0 {
            out.problems.push(format!(
                "{} has no command: all {} were dropped (the recorder's queue was full)",
                topics::COMMANDS,
                out.dropped
            ));
        }
        return out;
    }
    // The guard's own filter at the run's rate: its speeds give the step bounds, its
    // verdict the collisions.
    let filter = match CommandFilter::new(max_rate.unwrap_or_else(fastest_velocity), margin, actuator_limits()) {
        Ok(f) => Some(f),
        Err(e) => {
            out.problems.push(format!("the run's guard settings cannot be checked against: {e}"));
            None
        }
    };
    let bounds: [f64; 13] = std::array::from_fn(|a| {
        let speed = filter.as_ref().map_or(fastest_velocity(), |f| f.speed()[a]);
        servo_hz.map_or(MAX_COMMAND_STEP_RAD, |hz| (speed / hz).min(MAX_COMMAND_STEP_RAD))
    });
    out.step_bounds_rad = Actuator::ALL.iter().map(|a| (a.name(), bounds[a.index()])).collect();
    let mut problems = Vec::new();
    let (mut limits, mut steps, mut collisions, mut order) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut limit_kind, mut step_kind) = (Kind::new(&mut limits), Kind::new(&mut steps));
    let (mut collision_kind, mut order_kind) = (Kind::new(&mut collisions), Kind::new(&mut order));
    let mut gap_commands = 0u64;
    let mut longest_gap_ns = 0i64;
    let mut prev: Option<&super::RecordedCommand> = None;
    let mut prev_colliding = false;
    for c in &stream.commands {
        for a in Actuator::ALL {
            let v = c.targets[a.index()];
            let l = a.limits();
            if !l.contains(v) {
                out.values_outside_limits += 1;
                limit_kind.push(|| {
                    format!("command {} (tick {}): {} = {v} rad, outside its limits [{}, {}]", c.index, c.tick, a.name(), l.lower, l.upper)
                });
            }
        }
        // Steps are between consecutive commands; across a gap the commands between are unknown.
        let consecutive = prev.filter(|p| p.index.checked_add(1) == Some(c.index));
        if let Some(p) = prev {
            if c.index <= p.index {
                order_kind.push(|| format!("command {} follows command {}: command indices must increase", c.index, p.index));
            } else if consecutive.is_none() {
                gap_commands += c.index - p.index - 1;
            }
            if c.tick < p.tick || c.time_ns < p.time_ns {
                order_kind.push(|| {
                    format!(
                        "command {} (tick {}, {} ns) goes back from command {} (tick {}, {} ns)",
                        c.index, c.tick, c.time_ns, p.index, p.tick, p.time_ns
                    )
                });
            }
            if p.index > 0 {
                longest_gap_ns = longest_gap_ns.max(c.time_ns.saturating_sub(p.time_ns));
            }
        }
        if let Some(p) = consecutive {
            for a in Actuator::ALL {
                let step = (c.targets[a.index()] - p.targets[a.index()]).abs();
                // A non-finite value is a limits problem already; its step is not compared.
                let largest = out.largest_step.as_ref().map_or(-1.0, |s| s.step_rad);
                if step > largest {
                    out.largest_step = Some(LargestStep { command: c.index, tick: c.tick, actuator: a.name(), step_rad: step });
                }
                let bound = bounds[a.index()];
                if step > bound + STEP_TOLERANCE_RAD {
                    out.steps_over_bound += 1;
                    step_kind.push(|| {
                        format!(
                            "command {} (tick {}): {} moved {step:.6} rad from command {}, above the guard's per-command bound {bound:.6} rad ({})",
                            c.index,
                            c.tick,
                            a.name(),
                            p.index,
                            out.step_bound_basis
                        )
                    });
                }
            }
        }
        // The verdict of a command equal to the previous one is that one's.
        let same = prev.is_some_and(|p| p.targets == c.targets);
        if same {
            out.colliding += u64::from(prev_colliding);
        } else if let Some(f) = &filter {
            out.collision_checked += 1;
            let verdict = f.is_safe(&c.targets);
            prev_colliding = verdict.is_err();
            if let Err(reason) = verdict {
                out.colliding += 1;
                collision_kind.push(|| {
                    format!(
                        "command {} (tick {}): {} (closer than the {:.2} mm margin somewhere over its J1/J2 split interval)",
                        c.index,
                        c.tick,
                        reason.as_str(),
                        margin * 1e3
                    )
                });
            }
        }
        prev = Some(c);
    }
    limit_kind.close("values outside the limits");
    step_kind.close("steps above the bound");
    collision_kind.close("colliding commands");
    order_kind.close("commands out of order");
    problems.append(&mut limits);
    problems.append(&mut steps);
    problems.append(&mut collisions);
    problems.append(&mut order);

    out.dropped = gap_commands.max(reported.unwrap_or(0));
    if out.dropped > 0 {
        problems.push(format!(
            "{} command(s) missing from {} (the recorder's queue was full): the audit does not cover them",
            out.dropped,
            topics::COMMANDS
        ));
    }
    // The rate, over the episode's own commands (command 0 was sent before its start).
    let timed: Vec<i64> = stream.commands.iter().filter(|c| c.index > 0).map(|c| c.time_ns).collect();
    if let (Some(&first), Some(&last)) = (timed.first(), timed.last())
        && timed.len() >= 2
        && last > first
    {
        let span_s = (last - first) as f64 / 1e9;
        let hz = (timed.len() - 1) as f64 / span_s;
        out.span_s = Some(span_s);
        out.achieved_hz = Some(hz);
        out.longest_gap_ms = Some(longest_gap_ns as f64 / 1e6);
        if let Some(servo) = servo_hz
            && hz > MAX_RATE_SHARE * servo
        {
            problems.push(format!(
                "{hz:.1} commands/s over {span_s:.2} s, but the run's servo rate is {servo} Hz (at most {:.0}/s): \
                 commands faster than the ticks move the hand faster than the per-command bound allows",
                MAX_RATE_SHARE * servo
            ));
        }
    }
    out.problems.extend(problems);
    out
}

impl CommandAudit {
    /// One line for `inspect`'s text output.
    pub fn line(&self) -> String {
        if !self.present {
            return format!("absent: no {} channel (recorded before the command stream existed); nothing to audit", topics::COMMANDS);
        }
        if self.commands == 0 {
            return format!("none recorded ({} dropped); nothing to audit", self.dropped);
        }
        let mut s = format!("{} in {} blocks", self.commands, self.blocks);
        if let (Some(hz), Some(span)) = (self.achieved_hz, self.span_s) {
            s.push_str(&format!(", {hz:.1}/s over {span:.2} s"));
        }
        if let Some(servo) = self.servo_hz {
            s.push_str(&format!(" (servo {servo} Hz)"));
        }
        if let Some(gap) = self.longest_gap_ms {
            s.push_str(&format!(", longest gap {gap:.1} ms"));
        }
        match &self.largest_step {
            Some(st) => s.push_str(&format!(
                ", largest step {:.4} rad ({} at command {}; its bound {:.4}, {})",
                st.step_rad,
                st.actuator,
                st.command,
                self.step_bounds_rad.get(st.actuator).copied().unwrap_or(self.step_bound_rad),
                self.step_bound_basis
            )),
            None => s.push_str(", no step"),
        }
        s.push_str(&format!(
            ", {} value(s) outside the limits, {} of {} checked command(s) colliding (margin {:.2} mm), {} dropped",
            self.values_outside_limits,
            self.colliding,
            self.collision_checked,
            self.collision_margin_m * 1e3,
            self.dropped
        ));
        s
    }
}

#[cfg(test)]
#[allow(clippy::approx_constant)] // 1.570796 is the doc table's FFJ3 limit, typed from it
mod tests {
    use std::collections::BTreeMap;

    use super::*;
    use crate::record::{Inspection, RecordedCommand};

    // Independent figures, typed from the docs, not read from the code under test:
    // docs/hand-model.md's actuator table (index in Actuator::ALL order, lower, upper,
    // URDF velocity in rad/s) and docs/executor.md's absolute per-command step bound.
    const FFJ3: (usize, f64, f64) = (1, -0.261799, 1.570796);
    const FFJ3_VELOCITY: f64 = 2.0;
    const FFJ4: usize = 2;
    const THJ4: (usize, f64, f64) = (11, 0.0, 1.221730);
    const THJ4_VELOCITY: f64 = 4.0;
    const DOC_STEP_BOUND_RAD: f64 = 0.05;

    fn with_run(mut s: CommandStream, config: serde_json::Value) -> CommandStream {
        s.inspection.metadata.insert(RUN_METADATA.to_owned(), BTreeMap::from([("config".to_owned(), config.to_string())]));
        s
    }

    /// A stream of `n` commands at 100 Hz (command 0 sent 3 ms before the start),
    /// FFJ3 rising 0.01 rad per command, THJ4 held at 1.2; a run at 100 Hz, margin 1 mm.
    fn stream(n: u64) -> CommandStream {
        let commands = (0..n)
            .map(|i| {
                let mut targets = [0.0; 13];
                targets[FFJ3.0] = 0.01 * i as f64;
                targets[THJ4.0] = 1.2;
                RecordedCommand { index: i, tick: i, time_ns: i as i64 * 10_000_000 - 3_000_000, targets }
            })
            .collect();
        let config = serde_json::json!({ "servo_hz": 100.0, "collision_margin_m": 0.001 }).to_string();
        let mut inspection = Inspection { complete: true, ..Inspection::default() };
        inspection.metadata.insert(RUN_METADATA.to_owned(), BTreeMap::from([("config".to_owned(), config)]));
        inspection.messages.insert(topics::COMMANDS.to_owned(), n.div_ceil(4));
        inspection.messages.insert(topics::FRAME.to_owned(), n / 3);
        CommandStream { present: true, blocks: n.div_ceil(4), commands, inspection }
    }

    #[test]
    fn a_clean_stream_passes_with_its_figures() {
        let a = audit(&stream(100));
        assert!(a.problems.is_empty(), "{:?}", a.problems);
        assert_eq!((a.commands, a.dropped, a.steps_over_bound, a.values_outside_limits, a.colliding), (100, 0, 0, 0, 0));
        assert_eq!(a.step_bound_rad, DOC_STEP_BOUND_RAD);
        // No max_rate_rad_s recorded: the hand's own velocities at 100 Hz.
        assert_eq!(a.step_bound_basis, "servo_hz only");
        assert!((a.step_bounds_rad["FFJ3"] - FFJ3_VELOCITY / 100.0).abs() < 1e-12, "{:?}", a.step_bounds_rad);
        assert!((a.step_bounds_rad["THJ4"] - THJ4_VELOCITY / 100.0).abs() < 1e-12, "{:?}", a.step_bounds_rad);
        let hz = a.achieved_hz.expect("rate");
        assert!((hz - 100.0).abs() < 1e-6, "{hz}");
        let step = a.largest_step.clone().expect("a step");
        assert_eq!(step.actuator, "FFJ3");
        assert!((step.step_rad - 0.01).abs() < 1e-9, "{step:?}");
        assert_eq!(a.collision_checked, 100);
        assert!(a.line().contains("100.0/s"), "{}", a.line());
    }

    #[test]
    fn a_doctored_step_and_value_are_named_by_command_and_actuator() {
        let mut s = stream(100);
        // Command 40: FFJ3 jumps 0.2 rad (inside its limits); command 70: THJ4 a
        // small step past its upper limit.
        s.commands[40].targets[FFJ3.0] += 0.2;
        s.commands[70].targets[THJ4.0] = THJ4.2 + 0.01;
        let a = audit(&s);
        assert_eq!(a.values_outside_limits, 1, "{:?}", a.problems);
        // Up at 40 and back at 41.
        assert_eq!(a.steps_over_bound, 2, "{:?}", a.problems);
        let step = a.largest_step.clone().expect("a step");
        assert_eq!((step.command, step.actuator), (40, "FFJ3"));
        let named = |needles: &[&str]| a.problems.iter().any(|p| needles.iter().all(|n| p.contains(n)));
        assert!(named(&["command 40 ", "FFJ3", "bound 0.020000 rad"]), "{:?}", a.problems);
        assert!(named(&["command 70 ", "THJ4", "outside its limits [0, 1.22173]"]), "{:?}", a.problems);
        // Exactly at a limit is inside; at 10 Hz the absolute bound binds (2 rad/s x 0.1 s
        // is 0.2 rad, above it) and a step of exactly the bound passes.
        let mut s = with_run(stream(100), serde_json::json!({ "servo_hz": 10.0, "max_rate_rad_s": 2.0 }));
        s.commands[50].targets[THJ4.0] = THJ4.2;
        s.commands[20].targets[FFJ3.0] = FFJ3.1;
        for k in 21..100 {
            s.commands[k].targets[FFJ3.0] = FFJ3.1 + DOC_STEP_BOUND_RAD * (k - 20) as f64;
            s.commands[k].targets[FFJ3.0] = s.commands[k].targets[FFJ3.0].min(FFJ3.2);
        }
        let a = audit(&s);
        assert_eq!(a.step_bounds_rad["FFJ3"], DOC_STEP_BOUND_RAD);
        // Command 20 itself drops from 0.19 to the lower limit: the one step over the bound.
        assert_eq!(a.steps_over_bound, 1, "{:?}", a.problems);
        assert_eq!(a.values_outside_limits, 0, "{:?}", a.problems);
    }

    /// At 100 Hz with the guard at 1 rad/s a command may move FFJ3 0.01 rad: 0.012 is
    /// over (a guard running 1.2x its rate), the 0.01 of the stream is not; THJ4 may
    /// move 0.01 too (its 4 rad/s capped at the run's 1).
    #[test]
    fn steps_are_bounded_by_the_runs_rates_not_only_the_absolute_cap() {
        let run = serde_json::json!({ "servo_hz": 100.0, "max_rate_rad_s": 1.0, "collision_margin_m": 0.001 });
        let a = audit(&with_run(stream(100), run.clone()));
        assert!(a.problems.is_empty(), "{:?}", a.problems);
        assert_eq!(a.step_bound_basis, "run");
        assert!((a.step_bounds_rad["FFJ3"] - 0.01).abs() < 1e-12 && (a.step_bounds_rad["THJ4"] - 0.01).abs() < 1e-12);
        let mut s = with_run(stream(100), run);
        for k in 50..100 {
            s.commands[k].targets[FFJ3.0] = 0.49 + 0.012 * (k - 49) as f64;
        }
        let a = audit(&s);
        assert_eq!(a.steps_over_bound, 50, "{:?}", a.problems);
        assert!(
            a.problems.iter().any(|p| p.contains("command 50 ") && p.contains("FFJ3") && p.contains("0.010000 rad (run)")),
            "{:?}",
            a.problems
        );
        // Without a servo rate only the absolute cap is known.
        let a = audit(&with_run(stream(100), serde_json::json!({})));
        assert_eq!((a.step_bound_basis, a.step_bounds_rad["FFJ3"]), ("absolute cap only", DOC_STEP_BOUND_RAD));
    }

    /// FFJ4 = +20 deg with the rest open puts the first finger into the middle one
    /// (docs/hand-model.md): the verdict over the split interval says so.
    #[test]
    fn a_colliding_command_is_named() {
        let mut s = stream(30);
        for c in &mut s.commands {
            c.targets = [0.0; 13];
        }
        s.commands[10].targets[FFJ4] = 20f64.to_radians();
        s.commands[11].targets[FFJ4] = 20f64.to_radians();
        let a = audit(&s);
        assert_eq!(a.colliding, 2, "{:?}", a.problems);
        // Command 11 repeats 10: its verdict is 10's, not computed again.
        assert_eq!(a.collision_checked, 3, "{a:?}");
        assert!(a.problems.iter().any(|p| p.starts_with("command 10 (tick 10): colliding_command")), "{:?}", a.problems);
    }

    #[test]
    fn gaps_order_and_rate_are_problems() {
        let mut s = stream(100);
        s.commands.remove(30);
        let a = audit(&s);
        assert_eq!(a.dropped, 1);
        assert!(a.problems.iter().any(|p| p.contains("1 command(s) missing")), "{:?}", a.problems);
        // The step across the gap (two commands' worth, 0.02) is not taken as one.
        assert_eq!(a.steps_over_bound, 0);
        let mut s = stream(100);
        s.commands[60].time_ns = 0;
        assert!(audit(&s).problems.iter().any(|p| p.contains("command 60 ") && p.contains("goes back")));
        // Recorded at 100 Hz, claimed at 50: commands come faster than the ticks, a problem.
        let s = with_run(stream(100), serde_json::json!({ "servo_hz": 50.0 }));
        assert!(audit(&s).problems.iter().any(|p| p.contains("servo rate is 50 Hz")), "{:?}", audit(&s).problems);
        // Claimed at 250: fewer commands than ticks (held ticks send nothing) is a figure only.
        let s = with_run(stream(100), serde_json::json!({ "servo_hz": 250.0 }));
        assert!(!audit(&s).problems.iter().any(|p| p.contains("servo rate")), "{:?}", audit(&s).problems);
        // Drops only the stats know of (the last block) count too.
        let mut s = stream(100);
        s.inspection.metadata.insert(STATS_METADATA.to_owned(), BTreeMap::from([("commands_dropped".to_owned(), "4".to_owned())]));
        assert_eq!(audit(&s).dropped, 4);
    }

    #[test]
    fn a_recording_without_the_stream_is_absent_not_a_problem() {
        let mut s = stream(0);
        s.present = false;
        s.inspection.messages.clear();
        s.inspection.messages.insert(topics::FRAME.to_owned(), 300);
        let a = audit(&s);
        assert!(!a.present && a.problems.is_empty(), "{a:?}");
        assert!(a.line().starts_with("absent"), "{}", a.line());
        // With the channel but no command: a tool's file, nothing to audit; all dropped: a problem.
        s.present = true;
        assert!(audit(&s).problems.is_empty(), "{:?}", audit(&s).problems);
        assert!(audit(&s).line().starts_with("none recorded"), "{}", audit(&s).line());
        s.inspection.metadata.insert(STATS_METADATA.to_owned(), BTreeMap::from([("commands_dropped".to_owned(), "7".to_owned())]));
        assert_eq!(audit(&s).problems.len(), 1, "{:?}", audit(&s).problems);
    }
}
