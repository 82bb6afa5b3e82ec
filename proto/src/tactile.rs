//! The contract's tactile window at a declared sample rate
//! (`TactileLayout.sample_rate_hz`; the rule is `models/FORMAT.md`, "Tactile
//! sample rate"). One implementation for both sides: the server builds each
//! Session window with it, and clients use it to pick a Predict window at the
//! model's rate out of the samples they took at their own rate.

/// How far from its grid time, in periods, a sample may lie and still count
/// as on the grid (strictly less): the oldest grid time needs a sample that
/// near it, and a Predict's samples must each lie that near theirs. Half a
/// period is the most that keeps every sample the nearest to its own grid
/// time, so a Predict that passes is what the Session rule would pick from
/// its samples; and it lets a stream with jitter or a dropped sample through,
/// since the nearest pick from a stream with gaps under a period is always
/// within it.
pub const GRID_TOLERANCE: f64 = 0.5;

/// Picks, from samples taken at `timestamps_ns`, the window of at most
/// `window` samples at `rate_hz` that ends at the last one ("now", `t`):
/// indices into `timestamps_ns`, oldest first.
///
/// For grid time `g_k = t - k / rate_hz`, `k = 0, 1, ..., window - 1`, the
/// window takes the sample nearest to `g_k` (a tie goes to the older one),
/// so only samples at or before `t` are ever used. A grid time
/// [`GRID_TOLERANCE`] periods (half a period) or more before the oldest
/// sample has no sample: the window stops there and is shorter (as at session
/// start). A slower stream repeats samples; a
/// faster one skips them.
///
/// `timestamps_ns` must not decrease (the server refuses samples that do);
/// for any other order the result is still in bounds but meaningless.
/// Returns an empty window for no samples, or a rate that is not a positive
/// finite number.
pub fn window_indices(timestamps_ns: &[u64], rate_hz: f64, window: usize) -> Vec<usize> {
    let (Some(&now), Some(&oldest)) = (timestamps_ns.last(), timestamps_ns.first()) else {
        return Vec::new();
    };
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Vec::new();
    }
    let period = 1e9 / rate_hz;
    // Ages (time before now) instead of absolute times: exact in f64 for any
    // clock origin, since only differences within one window are taken.
    let age = |i: usize| now.saturating_sub(timestamps_ns[i]) as f64;
    let oldest_age = now.saturating_sub(oldest) as f64;
    let mut picked = Vec::with_capacity(window);
    let mut i = timestamps_ns.len() - 1;
    for k in 0..window {
        let target = k as f64 * period;
        if target >= oldest_age + GRID_TOLERANCE * period {
            break;
        }
        // Ages grow towards older samples and targets grow with k, so the
        // nearest sample only ever moves older: one pass over the samples.
        while i > 0 && (age(i - 1) - target).abs() <= (age(i) - target).abs() {
            i -= 1;
        }
        picked.push(i);
    }
    picked.reverse();
    picked
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn a_stream_at_the_rate_gives_its_last_samples_despite_jitter() {
        // 30 Hz, rounded down to whole ns, every other sample 3 ms late.
        let ts: Vec<u64> = (0..20u64).map(|i| (i as f64 * 1e9 / 30.0) as u64 + if i % 2 == 0 { 3 * MS } else { 0 }).collect();
        assert_eq!(window_indices(&ts, 30.0, 8), vec![12, 13, 14, 15, 16, 17, 18, 19]);
    }

    #[test]
    fn a_faster_stream_gives_the_samples_nearest_the_grid() {
        // 100 Hz, sample i at 10 i ms, now = 1000 ms. Grid 1000, 966.7, 933.3,
        // 900, 866.7, 833.3, 800, 766.7 ms -> samples at 1000, 970, 930, 900,
        // 870, 830, 800, 770 ms.
        let ts: Vec<u64> = (0..=100u64).map(|i| i * 10 * MS).collect();
        assert_eq!(window_indices(&ts, 30.0, 8), vec![77, 80, 83, 87, 90, 93, 97, 100]);
    }

    #[test]
    fn a_slower_stream_repeats_samples() {
        // 10 Hz, now = 400 ms; grid ages 0, 33.3, ..., 233.3 ms.
        let ts: Vec<u64> = (0..=4u64).map(|i| i * 100 * MS).collect();
        assert_eq!(window_indices(&ts, 30.0, 8), vec![2, 2, 2, 3, 3, 3, 4, 4]);
    }

    #[test]
    fn grid_times_before_the_first_sample_are_left_out() {
        // Session start at 100 Hz: 0..30 ms. Grid 30, -3.3 (nearest 0 ms, within
        // half a period of it), -36.7 ms (further before it).
        let ts = [0, 10 * MS, 20 * MS, 30 * MS];
        assert_eq!(window_indices(&ts, 30.0, 8), vec![0, 3]);
        assert_eq!(window_indices(&ts[..1], 30.0, 8), vec![0]);
        // 17.3 ms before the first sample is past half of 33.3 ms; 16.3 ms is not.
        assert_eq!(window_indices(&[0, 16 * MS], 30.0, 8), vec![1]);
        assert_eq!(window_indices(&[0, 17 * MS], 30.0, 8), vec![0, 1]);
    }

    #[test]
    fn a_tie_goes_to_the_older_sample() {
        // 100 Hz grid (10 ms) over samples at 0 and 20 ms: grid 10 ms is 10 ms from both.
        assert_eq!(window_indices(&[0, 20 * MS], 100.0, 3), vec![0, 0, 1]);
    }

    #[test]
    fn only_differences_count() {
        let ts: Vec<u64> = (0..=100u64).map(|i| i * 10 * MS).collect();
        let late: Vec<u64> = ts.iter().map(|t| t + (u64::MAX / 2)).collect();
        assert_eq!(window_indices(&late, 30.0, 8), window_indices(&ts, 30.0, 8));
    }

    #[test]
    fn nothing_to_pick_gives_an_empty_window() {
        assert!(window_indices(&[], 30.0, 8).is_empty());
        for rate in [0.0, -30.0, f64::NAN, f64::INFINITY] {
            assert!(window_indices(&[0, MS], rate, 8).is_empty(), "{rate}");
        }
        assert!(window_indices(&[0, MS], 30.0, 0).is_empty());
        // Out of order: meaningless but in bounds.
        let w = window_indices(&[5 * MS, 0, 90 * MS, 1], 30.0, 8);
        assert!(w.iter().all(|&i| i < 4));
    }
}
