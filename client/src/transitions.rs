//! How smooth executed motion is at and between chunk boundaries: the
//! figures robot users ask of chunked policies (GR00T's deployment guide
//! gives the same three). The executor measures its guarded targets with
//! it, the bench's robot mode the raw chunk steps its virtual robots
//! execute; both link this crate, so the definition lives here once.
//!
//! Over the **executed** step targets of each plan (the steps of a chunk a
//! robot reached before the next chunk took over), one row per step, any
//! actuator order (the figures are norms and dot products), in radians:
//!
//! - **boundary jump**: the L2 norm between the last committed target of a
//!   plan and the first executed target of the next;
//! - **boundary velocity cosine**: the cosine between the last step of a plan
//!   (its last target minus the one before) and the step into the next plan
//!   (the next plan's first target minus the last one): 1 when the motion
//!   goes on in the same direction, -1 when it reverses. Left out when
//!   either step is shorter than [`MIN_STEP_RAD`] (a hand at rest has no
//!   direction);
//! - **intra-chunk acceleration**: per plan, the RMS over its steps of the
//!   L2 norm of the second difference `x[i+1] - 2 x[i] + x[i-1]` (rad per
//!   step squared), the plan's start target counting as `x[-1]`.

/// Steps shorter than this (rad, L2) have no direction for the cosine.
pub const MIN_STEP_RAD: f64 = 1e-6;

/// Collects the three figures plan by plan (raw values; the caller takes
/// the percentiles it reports).
#[derive(Debug, Clone, Default)]
pub struct TransitionTracker {
    /// The previous plan's last two executed targets (the one before may be
    /// its start target when it executed one step). Kept between plans, so
    /// after the first plan no call allocates.
    before_last: Vec<f64>,
    last: Vec<f64>,
    has_tail: bool,
    jumps: Vec<f64>,
    cosines: Vec<f64>,
    accels: Vec<f64>,
}

fn norm_of(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f64>().sqrt()
}

impl TransitionTracker {
    /// A plan that started from `start` finished after executing `executed`
    /// (its reached step targets, in order; each row as long as `start`). A
    /// plan that executed nothing leaves the boundary to the next one that
    /// does.
    pub fn plan_finished<R: AsRef<[f64]>>(&mut self, start: &[f64], executed: &[R]) {
        let Some(first) = executed.first().map(AsRef::as_ref) else { return };
        if self.has_tail {
            let (before_last, last) = (&self.before_last, &self.last);
            self.jumps.push(norm_of(first, last));
            let (nb, na) = (norm_of(last, before_last), norm_of(first, last));
            if nb >= MIN_STEP_RAD && na >= MIN_STEP_RAD {
                let dot: f64 = (0..first.len().min(last.len()).min(before_last.len()))
                    .map(|i| (last[i] - before_last[i]) * (first[i] - last[i]))
                    .sum();
                self.cosines.push((dot / (nb * na)).clamp(-1.0, 1.0));
            }
        }
        // The path start, executed[0], ...: second differences as it goes.
        let (mut before, mut last) = (start, first);
        let (mut sum, mut count) = (0.0, 0usize);
        for next in executed[1..].iter().map(AsRef::as_ref) {
            sum += next.iter().zip(last).zip(before).map(|((n, l), b)| (n - 2.0 * l + b).powi(2)).sum::<f64>();
            count += 1;
            (before, last) = (last, next);
        }
        if count > 0 {
            self.accels.push((sum / count as f64).sqrt());
        }
        self.before_last.clear();
        self.before_last.extend_from_slice(before);
        self.last.clear();
        self.last.extend_from_slice(last);
        self.has_tail = true;
    }

    /// Forgets the figures so far but keeps the last plan's targets, so the
    /// next boundary is still measured (a warm-up left out of a measurement).
    pub fn discard_figures(&mut self) {
        self.jumps.clear();
        self.cosines.clear();
        self.accels.clear();
    }

    /// Boundary jumps so far (rad, L2), one per boundary.
    pub fn jumps(&self) -> &[f64] {
        &self.jumps
    }

    /// Boundary velocity cosines so far, one per boundary not at rest.
    pub fn cosines(&self) -> &[f64] {
        &self.cosines
    }

    /// Intra-chunk accelerations so far (rad/step², RMS), one per plan of two
    /// or more steps.
    pub fn accels(&self) -> &[f64] {
        &self.accels
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(first: f64, second: f64) -> [f64; 13] {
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
        assert_eq!(t.jumps().len(), 1);
        assert!((t.jumps()[0] - 0.2).abs() < 1e-12, "{t:?}");
        assert!((t.cosines()[0] - 1.0).abs() < 1e-12, "{t:?}");
        assert_eq!(t.accels().len(), 2);
        assert!(t.accels()[0].abs() < 1e-12, "plan A is constant velocity: {t:?}");
        assert!((t.accels()[1] - 0.2).abs() < 1e-12, "{t:?}");
    }

    /// A reversal at the boundary has cosine -1; a hand at rest has none.
    #[test]
    fn reversal_and_rest() {
        let mut t = TransitionTracker::default();
        t.plan_finished(&v(0.0, 0.0), &[v(0.1, 0.0)]);
        t.plan_finished(&v(0.1, 0.0), &[v(0.0, 0.0)]);
        assert!((t.cosines()[0] + 1.0).abs() < 1e-12);
        let mut rest = TransitionTracker::default();
        rest.plan_finished(&v(0.0, 0.0), &[v(0.0, 0.0)]);
        rest.plan_finished(&v(0.0, 0.0), &[v(0.0, 0.0)]);
        assert_eq!((rest.jumps().len(), rest.cosines().len()), (1, 0));
        // An empty plan does not count as a boundary.
        rest.plan_finished::<[f64; 13]>(&v(0.0, 0.0), &[]);
        assert_eq!(rest.jumps().len(), 1);
    }

    /// Rows of any length (the bench's spec order, a 2-actuator toy) and a
    /// discarded warm-up: the boundary after it is still measured.
    #[test]
    fn any_row_length_and_a_discarded_warm_up() {
        let mut t = TransitionTracker::default();
        t.plan_finished(&[0.0, 0.0], &[vec![0.0, 0.3], vec![0.0, 0.4]]);
        t.discard_figures();
        assert!(t.jumps().is_empty() && t.accels().is_empty());
        // 3-4-5: the jump from (0, 0.4) to (0.3, 0.8) is 0.5.
        t.plan_finished(&[0.0, 0.4], &[vec![0.3, 0.8]]);
        assert_eq!(t.jumps().len(), 1);
        assert!((t.jumps()[0] - 0.5).abs() < 1e-12, "{t:?}");
        // Step before (0, 0.1), after (0.3, 0.4): cosine 0.4 / 0.5 = 0.8.
        assert!((t.cosines()[0] - 0.8).abs() < 1e-12, "{t:?}");
    }
}
