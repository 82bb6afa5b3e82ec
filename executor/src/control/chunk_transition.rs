//! How a new chunk takes over from the plan it replaces
//! (`--chunk-transition none|blend|ramp`).
//!
//! The rule only changes the targets the new chunk **proposes**; the guard
//! then checks the proposal like any chunk (limits, rate limit from the
//! measured state, self-collision over the split interval), and the
//! per-command filter checks every servo command after it. Nothing here can
//! make an unsafe target pass.
//!
//! - `none`: the new chunk's steps as the model gave them (bit for bit).
//! - `blend`: over the steps where the old chunk's uncommitted tail (its
//!   steps after the ones its plan executed) and the new chunk overlap, each
//!   target is `w * old + (1 - w) * new`, `w` = `--blend-weight` (the old
//!   chunk's weight; 0.3 is LeRobot's async-inference `weighted_average`
//!   aggregator). The chunks are aligned by step index: old step `j` and new
//!   step `k` are the same step when they are due at the same tick, to the
//!   nearest step (`j = k + round((new anchor - old anchor) / ticks per step)`).
//!   Where they do not overlap, the new chunk is kept.
//! - `ramp`: the executed prefix is frozen (it was commanded; nothing
//!   revisits it) and the new chunk is entered through an exponential ramp
//!   over `--ramp-steps` N steps: the gap `e` between where the prefix leads
//!   and the new chunk's first step is added to the new steps with weights
//!   that decay from near 1 to 0, `target[i] = new[i] + W_i e`, with
//!   real-time chunking's soft-mask weights `W_i = c (e^c - 1) / (e - 1)`,
//!   `c = (N - i) / (N + 1)` for `i < N`, 0 after (Black et al. 2025, the
//!   gradient-free form of Isaac-GR00T's RTC). "Where the prefix leads": the
//!   hand still moving (the new plan takes over within a servo tick of the
//!   prefix's last step, as async switches do) continues the prefix's last
//!   step velocity up to the new chunk's first step; a hand that held
//!   (sync's wait, a late chunk) is at rest at the prefix's last target.
//!
//! Both rules apply between two chunks only: the first chunk of a session,
//! one after an outage (no plan to take over from) and one replacing a plan
//! that executed nothing are proposed as they are.

use serde::Serialize;

use crate::hand::{ACTUATOR_COUNT, ActuatorMap, ActuatorVector};

use super::Plan;

/// Default `--blend-weight`: the old chunk's weight (LeRobot's 0.3 old / 0.7 new).
pub const DEFAULT_BLEND_WEIGHT: f64 = 0.3;
/// Default `--ramp-steps`: of 2, 4, 8 and 12 steps, 8 gave the smallest
/// boundary jump p99 on the trained package and within 5 % of the smallest
/// on the reference model (docs/executor.md, chunk transitions).
pub const DEFAULT_RAMP_STEPS: usize = 8;
/// Longest `--ramp-steps`: one chunk of the paper's 16 steps. A ramp longer
/// than the steps a chunk commits (12) never reaches the model's own targets
/// before the next chunk takes over; up to 16 is allowed for `--exec-steps 16`.
pub const MAX_RAMP_STEPS: usize = 16;

/// The rule a new chunk takes over with, and its parameter.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
#[serde(tag = "rule", rename_all = "lowercase")]
pub enum ChunkTransition {
    /// The new chunk as given.
    #[default]
    None,
    /// Weighted average over the overlap with the old chunk's tail.
    Blend {
        /// The old chunk's weight, in [0, 1].
        old_weight: f64,
    },
    /// Exponential ramp from the frozen prefix into the new chunk.
    Ramp {
        /// Steps the ramp lasts, at least 1.
        steps: usize,
    },
}

impl ChunkTransition {
    /// The rule's name (`none`, `blend`, `ramp`).
    pub fn name(&self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Blend { .. } => "blend",
            Self::Ramp { .. } => "ramp",
        }
    }
}

impl std::fmt::Display for ChunkTransition {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::None => write!(f, "none"),
            Self::Blend { old_weight } => write!(f, "blend (old chunk weight {old_weight})"),
            Self::Ramp { steps } => write!(f, "ramp over {steps} steps"),
        }
    }
}

/// The old chunk's step that is due with new chunk step 0, relative to old
/// step 0: the anchors' distance in steps, to the nearest step.
pub fn step_offset(new_anchor_tick: u64, old_anchor_tick: u64, ticks_per_step: f64) -> i64 {
    ((new_anchor_tick as f64 - old_anchor_tick as f64) / ticks_per_step).round() as i64
}

/// `blend`: `rows[i]` is new chunk step `first_step + i`; `tail[m]` is old
/// chunk step `tail_first_step + m`; new step `k` overlaps old step
/// `k + offset`. Each overlapping row becomes `w * old + (1 - w) * new`.
/// Returns how many rows were blended.
pub fn blend(
    rows: &mut [ActuatorVector],
    first_step: usize,
    tail: &[ActuatorVector],
    tail_first_step: usize,
    offset: i64,
    old_weight: f64,
) -> usize {
    let mut blended = 0;
    for (i, row) in rows.iter_mut().enumerate() {
        let old_step = (first_step + i) as i64 + offset;
        let Some(old) = usize::try_from(old_step - tail_first_step as i64).ok().and_then(|m| tail.get(m)) else { continue };
        for (v, o) in row.iter_mut().zip(old) {
            *v = old_weight * o + (1.0 - old_weight) * *v;
        }
        blended += 1;
    }
    blended
}

/// `ramp`'s weight of the gap at the `i`-th new step of a ramp of `steps`
/// (real-time chunking's soft mask): `c (e^c - 1) / (e - 1)` with
/// `c = (steps - i) / (steps + 1)`; 0 from step `steps` on.
pub fn ramp_weight(i: usize, steps: usize) -> f64 {
    if i >= steps {
        return 0.0;
    }
    let c = (steps - i) as f64 / (steps + 1) as f64;
    c * c.exp_m1() / 1f64.exp_m1()
}

/// `ramp`: adds the gap between `reference` (where the frozen prefix leads
/// at the new chunk's first step) and `rows[0]` to every row, weighted by
/// [`ramp_weight`].
pub fn ramp(rows: &mut [ActuatorVector], reference: &ActuatorVector, steps: usize) {
    let Some(first) = rows.first().copied() else { return };
    for (i, row) in rows.iter_mut().enumerate().take(steps) {
        let w = ramp_weight(i, steps);
        for ((v, r), f) in row.iter_mut().zip(reference).zip(&first) {
            *v += w * (r - f);
        }
    }
}

/// The frozen prefix of the plan being replaced: its last two executed
/// targets (the one before may be the plan's start) and when the last was due.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prefix {
    /// The target before the last (the plan's start when it executed one step).
    pub before_last: ActuatorVector,
    /// The last executed (committed) target.
    pub last: ActuatorVector,
    /// The tick the last target was due at.
    pub last_due_tick: f64,
}

impl Prefix {
    /// The prefix of `plan` replaced at `tick`; `None` when it executed nothing.
    pub fn of(plan: &Plan, tick: u64) -> Option<Self> {
        let reached = plan.steps_reached(tick);
        let executed = plan.executed_targets(reached);
        let last = *executed.last()?;
        let before_last = if executed.len() >= 2 { executed[executed.len() - 2] } else { *plan.start() };
        Some(Self { before_last, last, last_due_tick: plan.due_tick(plan.first_step() + executed.len() - 1) })
    }

    /// Where the prefix leads at `first_due_tick` (the new chunk's first
    /// step) when the new plan takes over at `switch_tick`: moving on at the
    /// last step's velocity if the switch comes within one tick of the last
    /// target's due tick, else at rest at the last target.
    pub fn reference(&self, switch_tick: u64, first_due_tick: f64, ticks_per_step: f64) -> ActuatorVector {
        let moving = switch_tick as f64 - self.last_due_tick <= 1.0;
        let steps_on = if moving && ticks_per_step > 0.0 { ((first_due_tick - self.last_due_tick) / ticks_per_step).max(0.0) } else { 0.0 };
        std::array::from_fn(|a| self.last[a] + (self.last[a] - self.before_last[a]) * steps_on)
    }
}

/// Where the new chunk's executed steps go on the tick timeline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Incoming {
    /// The tick it takes over at.
    pub switch_tick: u64,
    /// Its anchor tick (its step `j` is due at `anchor + (j + 1) * ticks_per_step`).
    pub anchor_tick: u64,
    /// The chunk step its first row is (the steps skipped before it).
    pub first_step: usize,
    /// Servo ticks per chunk step.
    pub ticks_per_step: f64,
    /// The plan it replaces was cut by the guard (its next step collides):
    /// `ramp` enters from rest at its last target, not along its motion.
    pub old_cut: bool,
}

/// The proposal `rule` makes of `rows` (the new chunk's steps to execute, in
/// the spec's order, row-major) when it replaces `old`; `None` when the rule
/// leaves them as they are (`none`, no old plan, nothing executed or
/// nothing overlapping), so the guard gets the model's rows untouched.
pub fn propose(rule: ChunkTransition, rows: &[f32], map: &ActuatorMap, old: Option<&Plan>, new: Incoming) -> Option<Vec<f32>> {
    let old = old?;
    let to_hand = |row: &[f32]| -> Option<ActuatorVector> {
        let row: &[f32; ACTUATOR_COUNT] = row.try_into().ok()?;
        Some(map.to_hand(&row.map(f64::from)))
    };
    let mut hand: Vec<ActuatorVector> = rows.chunks_exact(ACTUATOR_COUNT).map(to_hand).collect::<Option<_>>()?;
    if hand.len() * ACTUATOR_COUNT != rows.len() {
        return None;
    }
    match rule {
        ChunkTransition::None => return None,
        // Weight 0 keeps the new chunk as it is (and 0 x a bad old value is no number).
        ChunkTransition::Blend { old_weight } if old_weight <= 0.0 => return None,
        ChunkTransition::Blend { old_weight } => {
            let offset = step_offset(new.anchor_tick, old.anchor_tick(), new.ticks_per_step);
            if blend(&mut hand, new.first_step, old.tail(), old.end_step(), offset, old_weight) == 0 {
                return None;
            }
        }
        ChunkTransition::Ramp { steps } => {
            let prefix = Prefix::of(old, new.switch_tick)?;
            let first_due = new.anchor_tick as f64 + (new.first_step as f64 + 1.0) * new.ticks_per_step;
            let reference = if new.old_cut { prefix.last } else { prefix.reference(new.switch_tick, first_due, new.ticks_per_step) };
            ramp(&mut hand, &reference, steps);
        }
    }
    Some(hand.iter().flat_map(|row| map.to_spec(row).map(|v| v as f32)).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(x: f64) -> ActuatorVector {
        [x; ACTUATOR_COUNT]
    }

    /// LeRobot's 0.3/0.7 on hand-made numbers: old tail (steps 12..16) 1.0,
    /// 1.1, 1.2, 1.3; new chunk from step 4 at 2.0, 2.1, ... with the old
    /// step 8 steps ahead (async: requested 8 steps into the old chunk).
    /// New 4..8 meet old 12..16: 0.3 * 1.0 + 0.7 * 2.0 = 1.7, then 1.8, 1.9,
    /// 2.0; new steps 8 and 9 (old 16, 17: past the old horizon) stay.
    #[test]
    fn blend_averages_the_overlap_only() {
        let tail = [v(1.0), v(1.1), v(1.2), v(1.3)];
        let mut rows: Vec<ActuatorVector> = (0..6).map(|i| v(2.0 + 0.1 * i as f64)).collect();
        let n = blend(&mut rows, 4, &tail, 12, 8, 0.3);
        assert_eq!(n, 4);
        for (got, want) in rows.iter().zip([1.7, 1.8, 1.9, 2.0, 2.4, 2.5]) {
            assert!((got[0] - want).abs() < 1e-12 && (got[12] - want).abs() < 1e-12, "{got:?} want {want}");
        }
        // Weight 0 keeps the new chunk, 1 takes the old tail.
        let mut keep = vec![v(2.0)];
        blend(&mut keep, 4, &tail, 12, 8, 0.0);
        assert_eq!(keep, vec![v(2.0)]);
        let mut take = vec![v(2.0)];
        blend(&mut take, 4, &tail, 12, 8, 1.0);
        assert_eq!(take, vec![v(1.0)]);
        // No overlap (sync, the old chunk's horizon long past): nothing blended.
        let mut late = vec![v(2.0)];
        assert_eq!(blend(&mut late, 0, &tail, 12, 20, 0.3), 0);
        assert_eq!(late, vec![v(2.0)]);
    }

    /// The anchors' distance in steps, to the nearest step: 81 ticks at 10
    /// ticks per step is 8 steps; 6.875 ticks per step, 55 ticks: 8 steps.
    #[test]
    fn chunks_are_aligned_to_the_nearest_step() {
        assert_eq!(step_offset(181, 100, 10.0), 8);
        assert_eq!(step_offset(186, 100, 10.0), 9);
        assert_eq!(step_offset(155, 100, 6.875), 8);
        assert_eq!(step_offset(100, 181, 10.0), -8);
    }

    /// The weights by hand for 4 steps: c = 0.8, 0.6, 0.4, 0.2 gives
    /// c (e^c - 1) / (e - 1) = 0.57059, 0.28707, 0.11449, 0.02577; then 0.
    #[test]
    fn ramp_weights_decay_exponentially_to_zero() {
        let want = [0.57059, 0.28707, 0.11449, 0.02577, 0.0, 0.0];
        for (i, w) in want.iter().enumerate() {
            assert!((ramp_weight(i, 4) - w).abs() < 5e-6, "step {i}: {} want {w}", ramp_weight(i, 4));
        }
        // One step: c = 1/2: 0.5 (e^0.5 - 1) / (e - 1) = 0.18877.
        assert!((ramp_weight(0, 1) - 0.18877).abs() < 5e-6);
    }

    /// The prefix ended at 1.0, the new chunk starts at 0.0 and rises 0.1
    /// per step: the gap 1.0 is added with the weights, 0.0 + 0.57059, then
    /// 0.1 + 0.28707, ...; from step 4 on the chunk is as given.
    #[test]
    fn ramp_adds_the_decaying_gap() {
        let mut rows: Vec<ActuatorVector> = (0..6).map(|i| v(0.1 * i as f64)).collect();
        ramp(&mut rows, &v(1.0), 4);
        for (i, row) in rows.iter().enumerate() {
            let want = 0.1 * i as f64 + ramp_weight(i, 4);
            assert!((row[3] - want).abs() < 1e-12, "step {i}: {} want {want}", row[3]);
        }
        assert_eq!(rows[4], v(0.4));
    }

    /// A hand still moving (the switch one tick after the last target was
    /// due) goes on at its last step's velocity to the new first step; one
    /// that held (sync's wait) is at rest.
    #[test]
    fn the_prefix_leads_on_when_moving_and_rests_when_held() {
        let p = Prefix { before_last: v(0.9), last: v(1.0), last_due_tick: 120.0 };
        // Async: switch at 121, the new first step due at 131 (11 ticks, 1.1 steps on).
        let moving = p.reference(121, 131.0, 10.0);
        assert!((moving[0] - 1.11).abs() < 1e-12, "{moving:?}");
        // Sync: switch at 125 after the wait: at rest.
        assert_eq!(p.reference(125, 135.0, 10.0), v(1.0));
    }

    fn plan_with_tail() -> Plan {
        // Chunk anchored at tick 0, 10 ticks per step, steps 0..3 executed
        // (0.1, 0.2, 0.3), raw tail steps 3..5 at 0.5 and 0.6.
        Plan::new(0, 10.0, 0, vec![v(0.1), v(0.2), v(0.3)], v(0.0), 0).with_tail(vec![v(0.5), v(0.6)])
    }

    /// `propose` in the spec's order: a map that reverses nothing (hand
    /// order) keeps the numbers readable. `none` and a missing old plan give
    /// `None` (the guard gets the model's rows untouched).
    #[test]
    fn propose_applies_the_rule_between_two_chunks_only() {
        let map = ActuatorMap::hand_order();
        let rows: Vec<f32> = [1.0f32, 1.0].iter().flat_map(|&x| [x; ACTUATOR_COUNT]).collect();
        // New chunk anchored at tick 20 (2 steps after the old one), from step
        // 1: its steps 1 and 2 are old steps 3 and 4, the tail.
        let new = Incoming { switch_tick: 31, anchor_tick: 20, first_step: 1, ticks_per_step: 10.0, old_cut: false };
        let old = plan_with_tail();
        assert_eq!(propose(ChunkTransition::None, &rows, &map, Some(&old), new), None);
        assert_eq!(propose(ChunkTransition::Blend { old_weight: 0.3 }, &rows, &map, None, new), None);
        let blended = propose(ChunkTransition::Blend { old_weight: 0.3 }, &rows, &map, Some(&old), new).expect("overlap");
        assert!((blended[0] - 0.85).abs() < 1e-6 && (blended[ACTUATOR_COUNT] - 0.88).abs() < 1e-6, "{blended:?}");
        // Ramp: the old plan's last step (0.3) was due at tick 30, the switch
        // at 31 (moving: 0.1 per step), the new first step due at 40: one
        // step on, reference 0.4; gap 0.4 - 1.0 = -0.6.
        let ramped = propose(ChunkTransition::Ramp { steps: 4 }, &rows, &map, Some(&old), new).expect("prefix");
        let want = [1.0 - 0.6 * ramp_weight(0, 4), 1.0 - 0.6 * ramp_weight(1, 4)];
        assert!((f64::from(ramped[0]) - want[0]).abs() < 1e-6, "{ramped:?} want {want:?}");
        assert!((f64::from(ramped[ACTUATOR_COUNT]) - want[1]).abs() < 1e-6, "{ramped:?} want {want:?}");
        // The guard cut the old plan: the ramp starts from rest at 0.3 (gap
        // 0.3 - 1.0 = -0.7), never along the motion into the refused step.
        let cut = Incoming { old_cut: true, ..new };
        let ramped = propose(ChunkTransition::Ramp { steps: 4 }, &rows, &map, Some(&old), cut).expect("prefix");
        assert!((f64::from(ramped[0]) - (1.0 - 0.7 * ramp_weight(0, 4))).abs() < 1e-6, "{ramped:?}");
        // Blend at weight 0 proposes nothing: the model's rows go to the guard.
        assert_eq!(propose(ChunkTransition::Blend { old_weight: 0.0 }, &rows, &map, Some(&old), new), None);
    }
}
