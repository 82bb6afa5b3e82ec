//! How smooth the executed motion is at and between chunk boundaries: the
//! run summary's and the recording's `transitions` figures.
//!
//! The definitions (boundary jump, boundary velocity cosine, intra-chunk
//! acceleration) and the tracker live in [`tacsushi_client::transitions`],
//! shared with the bench's robot mode; here they are taken over the
//! **guarded** step targets of each plan (the steps the plan reached before
//! the next chunk took over), in hand order, and summarised as p50/p99/max.

use serde::Serialize;

use crate::hand::ActuatorVector;
use crate::percentiles::Percentiles;

pub use tacsushi_client::transitions::MIN_STEP_RAD;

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
pub struct TransitionTracker(tacsushi_client::transitions::TransitionTracker);

impl TransitionTracker {
    /// A plan that started from `start` finished after executing `executed`
    /// (its reached step targets, in order). A plan that executed nothing
    /// leaves the boundary to the next one that does. Called on the servo
    /// thread; it pushes one figure per plan, so its vectors grow (amortised)
    /// with the run.
    pub fn plan_finished(&mut self, start: &ActuatorVector, executed: &[ActuatorVector]) {
        self.0.plan_finished(start, executed);
    }

    /// The figures so far.
    pub fn summary(&self) -> TransitionSummary {
        TransitionSummary {
            boundary_jump_rad: Percentiles::of(self.0.jumps()),
            boundary_velocity_cosine: Percentiles::of(self.0.cosines()),
            intra_chunk_accel_rad: Percentiles::of(self.0.accels()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The figures themselves are tested where they are computed
    /// (`tacsushi_client::transitions`); here, that each reaches its own field:
    /// one boundary with a 0.2 rad jump, a cosine of -1 (a reversal) and two
    /// plans' accelerations, 0 and 0.2.
    #[test]
    fn each_figure_reaches_its_field() {
        let v = |x: f64, y: f64| {
            let mut a = [0.0; 13];
            (a[0], a[1]) = (x, y);
            a
        };
        let mut t = TransitionTracker::default();
        t.plan_finished(&v(0.0, 0.0), &[v(0.1, 0.0), v(0.2, 0.0), v(0.3, 0.0)]);
        t.plan_finished(&v(0.3, 0.0), &[v(0.1, 0.0), v(-0.1, 0.2)]);
        let s = t.summary();
        assert_eq!((s.boundary_jump_rad.count, s.boundary_velocity_cosine.count, s.intra_chunk_accel_rad.count), (1, 1, 2));
        assert!((s.boundary_jump_rad.p50 - 0.2).abs() < 1e-12, "{s:?}");
        assert!((s.boundary_velocity_cosine.p50 + 1.0).abs() < 1e-12, "{s:?}");
        assert!(s.intra_chunk_accel_rad.p50.abs() < 1e-12 && (s.intra_chunk_accel_rad.max - 0.2).abs() < 1e-12, "{s:?}");
        assert_eq!(s.stats_entries()["boundary_jump_rad_count"], "1");
    }
}
