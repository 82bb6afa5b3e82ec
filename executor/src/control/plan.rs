//! A guarded chunk laid on the servo clock: which target the hand should be
//! at on each tick, interpolating linearly between step targets.
//!
//! Time is counted in servo ticks (the sample step indices the executor sends),
//! never in wall-clock differences between machines. Chunk step `j` of a chunk
//! anchored at tick `a` is due at tick `a + (j + 1) * ticks_per_step`.

use crate::hand::ActuatorVector;

/// The targets of one chunk on the tick timeline.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    anchor_tick: u64,
    ticks_per_step: f64,
    first_step: usize,
    targets: Vec<ActuatorVector>,
    start: ActuatorVector,
    start_tick: u64,
    /// The chunk's raw (unguarded) steps after the plan's last one, hand
    /// order: what a `blend` transition averages the next chunk with.
    tail: Vec<ActuatorVector>,
}

/// What the plan says for a tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PlanTarget {
    /// Interpolated target; `step` is the chunk step being approached.
    Active {
        /// Actuator targets for this tick (rad, hand order).
        target: ActuatorVector,
        /// Chunk step (index in the whole chunk) being approached.
        step: usize,
    },
    /// Past the last executable step: hold this target.
    Exhausted(ActuatorVector),
}

impl Plan {
    /// `targets[i]` is the guarded target of chunk step `first_step + i`; the
    /// hand starts from `start` (the target commanded at `start_tick`).
    pub fn new(
        anchor_tick: u64,
        ticks_per_step: f64,
        first_step: usize,
        targets: Vec<ActuatorVector>,
        start: ActuatorVector,
        start_tick: u64,
    ) -> Self {
        Self { anchor_tick, ticks_per_step, first_step, targets, start, start_tick, tail: Vec::new() }
    }

    /// The plan with its chunk's uncommitted tail: `tail[i]` is the raw
    /// target of chunk step [`Self::end_step`]` + i` (hand order), never
    /// executed by this plan (see [`super::chunk_transition`]).
    pub fn with_tail(mut self, tail: Vec<ActuatorVector>) -> Self {
        self.tail = tail;
        self
    }

    /// The chunk's uncommitted tail (empty unless set by [`Self::with_tail`]).
    pub fn tail(&self) -> &[ActuatorVector] {
        &self.tail
    }

    /// The tick the chunk is anchored at (its observation's in async, the
    /// adoption's in sync).
    pub fn anchor_tick(&self) -> u64 {
        self.anchor_tick
    }

    /// Chunk steps whose due tick is at or before `tick` (steps that elapsed
    /// since the anchor): the number to skip when a chunk arrives late.
    pub fn elapsed_steps(anchor_tick: u64, tick: u64, ticks_per_step: f64) -> usize {
        (tick.saturating_sub(anchor_tick) as f64 / ticks_per_step).floor() as usize
    }

    /// Tick at which chunk step `step` is due.
    pub fn due_tick(&self, step: usize) -> f64 {
        self.anchor_tick as f64 + (step as f64 + 1.0) * self.ticks_per_step
    }

    /// The first chunk step this plan executes (the steps skipped before it).
    pub fn first_step(&self) -> usize {
        self.first_step
    }

    /// How many of the plan's steps are due at or before `tick` (reached):
    /// what the plan executed if it is replaced at `tick`.
    pub fn steps_reached(&self, tick: u64) -> usize {
        (self.first_step..self.end_step()).take_while(|&step| self.due_tick(step) <= tick as f64).count()
    }

    /// One past the last chunk step this plan executes.
    pub fn end_step(&self) -> usize {
        self.first_step + self.targets.len()
    }

    /// The target the plan started from (the command at its start tick).
    pub fn start(&self) -> &ActuatorVector {
        &self.start
    }

    /// The first `n` step targets the plan executes (all of them if it has
    /// fewer): what it committed when it is replaced after `n` steps.
    pub fn executed_targets(&self, n: usize) -> &[ActuatorVector] {
        &self.targets[..n.min(self.targets.len())]
    }

    /// The last target of the plan (what the hand holds after it).
    pub fn last_target(&self) -> ActuatorVector {
        self.targets.last().copied().unwrap_or(self.start)
    }

    /// The target for `tick`.
    pub fn target_at(&self, tick: u64) -> PlanTarget {
        let t = tick as f64;
        let mut from_tick = self.start_tick as f64;
        let mut from = self.start;
        for (i, to) in self.targets.iter().enumerate() {
            let step = self.first_step + i;
            let due = self.due_tick(step);
            if t <= due {
                let span = due - from_tick;
                let alpha = if span <= 0.0 { 1.0 } else { ((t - from_tick) / span).clamp(0.0, 1.0) };
                let mut target = from;
                for (v, (a, b)) in target.iter_mut().zip(from.iter().zip(to)) {
                    *v = a + (b - a) * alpha;
                }
                return PlanTarget::Active { target, step };
            }
            from_tick = due;
            from = *to;
        }
        PlanTarget::Exhausted(self.last_target())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(x: f64) -> ActuatorVector {
        [x; 13]
    }

    #[test]
    fn interpolates_linearly_between_step_targets() {
        // Anchor 0, 10 ticks per step: step 0 due at 10, step 1 at 20.
        let plan = Plan::new(0, 10.0, 0, vec![v(1.0), v(3.0)], v(0.0), 0);
        assert_eq!(plan.target_at(0), PlanTarget::Active { target: v(0.0), step: 0 });
        assert_eq!(plan.target_at(5), PlanTarget::Active { target: v(0.5), step: 0 });
        assert_eq!(plan.target_at(10), PlanTarget::Active { target: v(1.0), step: 0 });
        assert_eq!(plan.target_at(15), PlanTarget::Active { target: v(2.0), step: 1 });
        assert_eq!(plan.target_at(20), PlanTarget::Active { target: v(3.0), step: 1 });
        assert_eq!(plan.target_at(21), PlanTarget::Exhausted(v(3.0)));
    }

    #[test]
    fn a_late_chunk_skips_elapsed_steps_and_blends_from_the_current_target() {
        // Observation at tick 100, 6.875 ticks per step; it arrives at tick 115:
        // steps 0 and 1 (due 106.9 and 113.75) have passed, so it starts at step 2.
        let d = Plan::elapsed_steps(100, 115, 6.875);
        assert_eq!(d, 2);
        let plan = Plan::new(100, 6.875, d, vec![v(2.0), v(3.0)], v(0.0), 115);
        let due = plan.due_tick(2); // 120.625
        assert!((due - 120.625).abs() < 1e-9);
        match plan.target_at(118) {
            PlanTarget::Active { target, step } => {
                assert_eq!(step, 2);
                let want = 2.0 * (118.0 - 115.0) / (120.625 - 115.0);
                assert!((target[0] - want).abs() < 1e-9);
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(plan.end_step(), 4);
    }

    #[test]
    fn steps_reached_counts_due_steps() {
        // Steps 2, 3, 4 of a chunk anchored at 0, 10 ticks per step: due at 30, 40, 50.
        let plan = Plan::new(0, 10.0, 2, vec![v(1.0), v(2.0), v(3.0)], v(0.0), 25);
        assert_eq!((plan.steps_reached(29), plan.steps_reached(30), plan.steps_reached(49)), (0, 1, 2));
        assert_eq!((plan.steps_reached(50), plan.steps_reached(500)), (3, 3));
        assert_eq!(plan.first_step(), 2);
    }

    #[test]
    fn an_empty_plan_holds_its_start() {
        let plan = Plan::new(0, 10.0, 0, vec![], v(0.7), 0);
        assert_eq!(plan.target_at(3), PlanTarget::Exhausted(v(0.7)));
    }
}
