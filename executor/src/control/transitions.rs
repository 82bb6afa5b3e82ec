//! How smooth the executed motion is at and between chunk boundaries: the
//! figures robot users ask of chunked policies (GR00T's deployment guide
//! gives the same three).
//!
//! Over the **executed** step targets of each plan (the guarded targets of
//! the steps the plan reached before the next chunk took over), in radians:
//!
//! - **boundary jump**: the L2 norm over the 13 actuators between the last
//!   committed target of a plan and the first executed target of the next;
//! - **boundary velocity cosine**: the cosine between the last step of a plan
//!   (its last target minus the one before) and the step into the next plan
//!   (the next plan's first target minus the last one): 1 when the motion
//!   goes on in the same direction, -1 when it reverses. Left out when
//!   either step is shorter than [`MIN_STEP_RAD`] (a hand at rest has no
//!   direction);
//! - **intra-chunk acceleration**: per plan, the RMS over its steps of the
//!   L2 norm of the second difference `x[i+1] - 2 x[i] + x[i-1]` (rad per
//!   step squared), the plan's start target counting as `x[-1]`.

use serde::Serialize;

use crate::hand::ActuatorVector;
use crate::percentiles::Percentiles;

/// Steps shorter than this (rad, L2) have no direction for the cosine.
pub const MIN_STEP_RAD: f64 = 1e-6;

/// The three figures over a run, as p50/p99/max.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct TransitionSummary {
    /// L2 jump between the last committed target and the next chunk's first executed one (rad).
    pub boundary_jump_rad: Percentiles,
    /// Cosine of the step before and the step after each boundary.
    pub boundary_velocity_cosine: Percentiles,
    /// RMS second difference of each plan's executed targets (rad/step²).
    pub intra_chunk_accel_rad: Percentiles,
}

impl TransitionSummary {
    /// The figures as the recording's `recording_stats` entries:
    /// `{figure}_{count,p50,p99,max}`, e.g. `boundary_jump_rad_p50`.
    pub fn stats_entries(&self) -> std::collections::BTreeMap<String, String> {
        let mut out = std::collections::BTreeMap::new();
        for (name, p) in [
            ("boundary_jump_rad", &self.boundary_jump_rad),
            ("boundary_velocity_cosine", &self.boundary_velocity_cosine),
            ("intra_chunk_accel_rad", &self.intra_chunk_accel_rad),
        ] {
            out.insert(format!("{name}_count"), p.count.to_string());
            for (stat, v) in [("p50", p.p50), ("p99", p.p99), ("max", p.max)] {
                out.insert(format!("{name}_{stat}"), v.to_string());
            }
        }
        out
    }
}

/// Collects the figures plan by plan.
#[derive(Debug, Clone, Default)]
pub struct TransitionTracker {
    /// The previous plan's last two executed targets (the one before may be
    /// its start target when it executed one step).
    tail: Option<(ActuatorVector, ActuatorVector)>,
    jumps: Vec<f64>,
    cosines: Vec<f64>,
    accels: Vec<f64>,
}

fn diff(a: &ActuatorVector, b: &ActuatorVector) -> ActuatorVector {
    std::array::from_fn(|i| a[i] - b[i])
}

fn norm(v: &ActuatorVector) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

impl TransitionTracker {
    /// A plan that started from `start` finished after executing `executed`
    /// (its reached step targets, in order). A plan that executed nothing
    /// leaves the boundary to the next one that does.
    pub fn plan_finished(&mut self, start: &ActuatorVector, executed: &[ActuatorVector]) {
        let Some(first) = executed.first() else { return };
        if let Some((before_last, last)) = &self.tail {
            self.jumps.push(norm(&diff(first, last)));
            let (v_before, v_after) = (diff(last, before_last), diff(first, last));
            let (nb, na) = (norm(&v_before), norm(&v_after));
            if nb >= MIN_STEP_RAD && na >= MIN_STEP_RAD {
                let dot: f64 = v_before.iter().zip(&v_after).map(|(a, b)| a * b).sum();
                self.cosines.push((dot / (nb * na)).clamp(-1.0, 1.0));
            }
        }
        // The path start, executed[0], ...: second differences as it goes
        // (on the servo thread: no allocation).
        let (mut before, mut last) = (*start, *first);
        let (mut sum, mut count) = (0.0, 0usize);
        for next in &executed[1..] {
            sum += norm(&std::array::from_fn(|i| next[i] - 2.0 * last[i] + before[i])).powi(2);
            count += 1;
            (before, last) = (last, *next);
        }
        if count > 0 {
            self.accels.push((sum / count as f64).sqrt());
        }
        self.tail = Some((before, last));
    }

    /// The figures so far.
    pub fn summary(&self) -> TransitionSummary {
        TransitionSummary {
            boundary_jump_rad: Percentiles::of(&self.jumps),
            boundary_velocity_cosine: Percentiles::of(&self.cosines),
            intra_chunk_accel_rad: Percentiles::of(&self.accels),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(first: f64, second: f64) -> ActuatorVector {
        let mut x = [0.0; 13];
        x[0] = first;
        x[1] = second;
        x
    }

    /// Worked by hand: plan A from 0 executes 0.1, 0.2, 0.3 on actuator 0
    /// (constant velocity: second differences 0); plan B executes 0.5 and
    /// then 0.7 on actuator 0 and 0.2 on actuator 1 for its second target.
    /// Jump 0.5 - 0.3 = 0.2; step before (0.1, 0), after (0.2, 0): cosine 1.
    /// B's path from its start 0.3: 0.3, 0.5, 0.7 | actuator 1: 0, 0, 0.2 ->
    /// second difference (0, 0.2): RMS 0.2.
    #[test]
    fn worked_example() {
        let mut t = TransitionTracker::default();
        t.plan_finished(&v(0.0, 0.0), &[v(0.1, 0.0), v(0.2, 0.0), v(0.3, 0.0)]);
        t.plan_finished(&v(0.3, 0.0), &[v(0.5, 0.0), v(0.7, 0.2)]);
        let s = t.summary();
        assert_eq!(s.boundary_jump_rad.count, 1);
        assert!((s.boundary_jump_rad.p50 - 0.2).abs() < 1e-12, "{s:?}");
        assert!((s.boundary_velocity_cosine.p50 - 1.0).abs() < 1e-12, "{s:?}");
        assert_eq!(s.intra_chunk_accel_rad.count, 2);
        assert!(s.intra_chunk_accel_rad.p50.abs() < 1e-12, "plan A is constant velocity: {s:?}");
        assert!((s.intra_chunk_accel_rad.max - 0.2).abs() < 1e-12, "{s:?}");
    }

    /// A reversal at the boundary has cosine -1; a hand at rest has none.
    #[test]
    fn reversal_and_rest() {
        let mut t = TransitionTracker::default();
        t.plan_finished(&v(0.0, 0.0), &[v(0.1, 0.0)]);
        t.plan_finished(&v(0.1, 0.0), &[v(0.0, 0.0)]);
        assert!((t.summary().boundary_velocity_cosine.p50 + 1.0).abs() < 1e-12);
        let mut rest = TransitionTracker::default();
        rest.plan_finished(&v(0.0, 0.0), &[v(0.0, 0.0)]);
        rest.plan_finished(&v(0.0, 0.0), &[v(0.0, 0.0)]);
        let s = rest.summary();
        assert_eq!((s.boundary_jump_rad.count, s.boundary_velocity_cosine.count), (1, 0));
        // An empty plan does not count as a boundary.
        rest.plan_finished(&v(0.0, 0.0), &[]);
        assert_eq!(rest.summary().boundary_jump_rad.count, 1);
    }
}
