//! The batching policy of the workers, kept free of threads and ONNX Runtime
//! so it can be tested on its own.
//!
//! - **Buckets.** A worker only ever runs batch sizes it warmed up: the powers
//!   of two below `max_batch`, and `max_batch` itself. When `n` jobs are
//!   ready it runs the largest bucket that fits and keeps the rest for the next
//!   run. Padding up instead would compute rows nobody asked for; splitting
//!   costs nothing on CPU and keeps TensorRT on its prebuilt profiles.
//! - **Cost model.** Each bucket's run time is tracked twice: a moving average
//!   (seeded by warm-up), the best guess of the next run, which bounds how long
//!   a worker waits for company; and the fastest run seen, a true lower bound,
//!   on which jobs are refused for their deadline. Refusing on the average
//!   would let one slow run (a stalled host, a GPU clocking down) refuse every
//!   later job, and since refused jobs are never run, the average would never
//!   come back down.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// Batch sizes a worker warms up and runs, ascending: powers of two below
/// `max_batch`, then `max_batch` (so 8 gives 1, 2, 4, 8 and 6 gives 1, 2, 4, 6).
pub fn buckets(max_batch: usize) -> Vec<usize> {
    let max_batch = max_batch.max(1);
    let mut sizes: Vec<usize> = std::iter::successors(Some(1usize), |n| n.checked_mul(2)).take_while(|&n| n < max_batch).collect();
    sizes.push(max_batch);
    sizes
}

/// The largest bucket not above `ready` (at least the smallest bucket).
pub fn bucket_for(buckets: &[usize], ready: usize) -> usize {
    buckets.iter().copied().filter(|&b| b <= ready).max().unwrap_or(1)
}

/// Weight of the newest run in the moving average of a bucket's run time.
const SMOOTHING: f64 = 0.2;

/// Run time per bucket, shared by the workers (which update it) and the
/// submitting side (which reads it for admission). Values are `f64` seconds
/// stored as bits; two workers updating at once may lose one sample, which an
/// average does not mind, and the fastest run is kept with a compare-and-swap.
#[derive(Debug)]
pub struct CostModel {
    buckets: Vec<usize>,
    /// Moving average per bucket; 0 until measured.
    mean: Vec<AtomicU64>,
    /// Fastest run per bucket; 0 until measured.
    fastest: Vec<AtomicU64>,
}

impl CostModel {
    /// A model for `buckets` with every estimate at zero (nothing measured yet).
    pub fn new(buckets: &[usize]) -> Self {
        let zeros = || buckets.iter().map(|_| AtomicU64::new(0f64.to_bits())).collect();
        Self { buckets: buckets.to_vec(), mean: zeros(), fastest: zeros() }
    }

    /// Records that a batch of `size` took `took`. The first measurement of a
    /// bucket replaces its average; later ones are averaged in.
    pub fn observe(&self, size: usize, took: Duration) {
        let Some(i) = self.buckets.iter().position(|&b| b == size) else { return };
        let s = took.as_secs_f64();
        let old = f64::from_bits(self.mean[i].load(Ordering::Relaxed));
        let new = if old == 0.0 { s } else { (1.0 - SMOOTHING) * old + SMOOTHING * s };
        self.mean[i].store(new.to_bits(), Ordering::Relaxed);
        let _ = self.fastest[i].fetch_update(Ordering::Relaxed, Ordering::Relaxed, |bits| {
            let best = f64::from_bits(bits);
            (best == 0.0 || s < best).then_some(s.to_bits())
        });
    }

    /// Expected time to run a batch of `size` jobs: the moving average of the
    /// smallest bucket that holds them.
    pub fn estimate(&self, size: usize) -> Duration {
        self.read(&self.mean, size)
    }

    /// The fastest a batch of `size` jobs has run: a lower bound on its next run.
    pub fn fastest(&self, size: usize) -> Duration {
        self.read(&self.fastest, size)
    }

    fn read(&self, values: &[AtomicU64], size: usize) -> Duration {
        let i = self.buckets.iter().position(|&b| b >= size).unwrap_or(self.buckets.len().saturating_sub(1));
        let s = values.get(i).map_or(0.0, |v| f64::from_bits(v.load(Ordering::Relaxed)));
        Duration::from_secs_f64(s)
    }

    /// A lower bound on how long a job submitted behind `ahead` queued jobs
    /// waits and runs, with `lanes` workers taking up to `max_batch` each:
    /// every batch at its fastest, and the batch already running not counted,
    /// so a job refused on it surely could not have made its deadline.
    pub fn least_latency(&self, ahead: usize, lanes: usize, max_batch: usize) -> Duration {
        let per_round = (lanes.max(1) * max_batch.max(1)).max(1);
        let full_rounds = ahead / per_round;
        let last = bucket_for(&self.buckets, ahead % per_round + 1);
        self.fastest(max_batch) * full_rounds as u32 + self.fastest(last)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_are_powers_of_two_then_the_maximum() {
        let cases: [(usize, &[usize]); 6] =
            [(0, &[1]), (1, &[1]), (2, &[1, 2]), (6, &[1, 2, 4, 6]), (8, &[1, 2, 4, 8]), (16, &[1, 2, 4, 8, 16])];
        for (max, want) in cases {
            assert_eq!(buckets(max), want, "max_batch {max}");
        }
    }

    #[test]
    fn ready_jobs_run_as_the_largest_bucket_that_fits() {
        let b = buckets(8);
        let cases = [(1, 1), (2, 2), (3, 2), (5, 4), (7, 4), (8, 8), (20, 8)];
        for (ready, want) in cases {
            assert_eq!(bucket_for(&b, ready), want, "{ready} ready");
        }
    }

    #[test]
    fn cost_model_starts_from_the_first_run_then_averages() {
        let m = CostModel::new(&buckets(8));
        assert_eq!(m.estimate(3), Duration::ZERO);
        m.observe(4, Duration::from_millis(10));
        assert_eq!(m.estimate(3), Duration::from_millis(10), "3 jobs run in the bucket of 4");
        m.observe(4, Duration::from_millis(20));
        let e = m.estimate(4).as_secs_f64();
        assert!((e - 0.012).abs() < 1e-9, "0.8 * 10 ms + 0.2 * 20 ms = 12 ms, got {e}");
        m.observe(3, Duration::from_secs(1));
        assert!((m.estimate(4).as_secs_f64() - 0.012).abs() < 1e-9, "a size that is not a bucket is ignored");
        assert_eq!(m.estimate(100), m.estimate(8), "beyond the largest bucket, the largest bucket's estimate");
    }

    #[test]
    fn one_slow_run_raises_the_average_but_not_the_bound_jobs_are_refused_on() {
        let m = CostModel::new(&buckets(8));
        m.observe(1, Duration::from_millis(10));
        // A 600 ms stall: 0.8 * 10 + 0.2 * 600 = 128 ms on average.
        m.observe(1, Duration::from_millis(600));
        assert!((m.estimate(1).as_secs_f64() - 0.128).abs() < 1e-9, "{:?}", m.estimate(1));
        assert_eq!(m.fastest(1), Duration::from_millis(10));
        // A lone job with a 100 ms deadline is still admitted (10 ms < 100 ms).
        assert_eq!(m.least_latency(0, 1, 8), Duration::from_millis(10));
        m.observe(1, Duration::from_millis(7));
        assert_eq!(m.fastest(1), Duration::from_millis(7), "a faster run lowers the bound");
    }

    #[test]
    fn least_latency_counts_full_rounds_ahead_then_the_own_batch() {
        let m = CostModel::new(&buckets(8));
        for (b, ms) in [(1, 10), (2, 18), (4, 30), (8, 50)] {
            m.observe(b, Duration::from_millis(ms));
        }
        // (ahead, lanes, expected): nothing ahead is one batch of 1; 3 ahead
        // share a batch of 4 (bucket 4 for 4 jobs); 8 ahead on one worker is
        // one full round of 50 ms, then own batch of 1; two workers take 16
        // per round.
        let cases = [(0, 1, 10), (3, 1, 30), (8, 1, 60), (17, 1, 50 + 50 + 18), (17, 2, 50 + 18)];
        for (ahead, lanes, want) in cases {
            assert_eq!(m.least_latency(ahead, lanes, 8), Duration::from_millis(want), "{ahead} ahead, {lanes} lanes");
        }
    }
}
