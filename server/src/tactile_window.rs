//! The tactile window at the package's sample rate (`tactile.sample_rate_hz`;
//! the rule is `models/FORMAT.md`, "Tactile sample rate", computed by
//! [`tacsushi_proto::tactile::window_indices`]).
//!
//! A model trained on 30 Hz logs reads W samples as W/30 s of touch. The
//! Session history keeps the streamed samples with their timestamps and picks
//! the window on the model's grid, whatever rate the client streams at; a
//! Predict brings its own 1..W samples, which must already be at that rate.
//! A package that declares no rate keeps the window of the last W samples as
//! sent.

use std::collections::VecDeque;

use tacsushi_model::InputError;
use tacsushi_proto::tactile::{GRID_TOLERANCE, window_indices};

/// Samples a Session keeps, per sample of the window: enough for streams up
/// to about this many times the model's rate (1.9 kHz for a 30 Hz model).
/// Beyond it the oldest samples go first and the window gets shorter.
const HISTORY_PER_WINDOW_SAMPLE: usize = 64;

/// The causal tactile history of one Session.
#[derive(Debug)]
pub struct History {
    window: usize,
    rate_hz: Option<f64>,
    capacity: usize,
    times: VecDeque<u64>,
    samples: VecDeque<Vec<f32>>,
    /// A buffer of a sample that left the history, reused for the next one.
    spare: Option<Vec<f32>>,
}

impl History {
    /// An empty history for a window of `window` samples at `rate_hz`
    /// (`None`: the last `window` samples, whatever their times).
    pub fn new(window: usize, rate_hz: Option<f64>) -> Self {
        let capacity = if rate_hz.is_some() { window.saturating_mul(HISTORY_PER_WINDOW_SAMPLE) } else { window };
        Self { window, rate_hz, capacity: capacity.max(1), times: VecDeque::new(), samples: VecDeque::with_capacity(window), spare: None }
    }

    /// Appends a checked sample taken at `timestamp_ns`. With a declared rate
    /// the timestamps must increase; the error names `field` (for example
    /// `sample.timestamp_ns`) and leaves the history as it was.
    pub fn push(&mut self, field: &str, timestamp_ns: u64, tactile: &[f32]) -> Result<(), InputError> {
        if let (Some(rate), Some(&last)) = (self.rate_hz, self.times.back())
            && timestamp_ns <= last
        {
            return Err(InputError::new(
                field,
                format!(
                    "{timestamp_ns} is not after the previous sample's {last}; timestamps must increase, as the server builds \
                     the tactile window at the model's {rate} Hz (ModelSpec.tactile.sample_rate_hz) from them"
                ),
            ));
        }
        let mut buf = self.spare.take().unwrap_or_default();
        buf.clear();
        buf.extend_from_slice(tactile);
        self.times.push_back(timestamp_ns);
        self.samples.push_back(buf);
        self.forget(timestamp_ns);
        Ok(())
    }

    /// Drops the samples no later window can use: beyond the capacity, and,
    /// with a rate, those older than the newest sample at or before the oldest
    /// grid time of the window ending now (grid times only move later, and a
    /// sample at or before them is nearer to them than any older one).
    fn forget(&mut self, now: u64) {
        let oldest_grid = self.rate_hz.map(|rate| now.saturating_sub((self.window.saturating_sub(1) as f64 * 1e9 / rate) as u64));
        while self.samples.len() > self.capacity || oldest_grid.is_some_and(|g| self.times.len() > 1 && self.times[1] <= g) {
            self.times.pop_front();
            self.spare = self.samples.pop_front();
        }
    }

    /// The window for the latest sample, oldest first (empty before the
    /// first sample). Without a rate: the last `window` samples.
    pub fn window(&self) -> Vec<&[f32]> {
        match self.rate_hz {
            Some(rate) => {
                // At most `capacity` values, copied once per chunk request.
                let times: Vec<u64> = self.times.iter().copied().collect();
                window_indices(&times, rate, self.window).into_iter().map(|i| self.samples[i].as_slice()).collect()
            }
            None => self.samples.iter().rev().take(self.window).rev().map(Vec::as_slice).collect(),
        }
    }
}

/// Checks that a Predict's `n` tactile samples are at the package's rate:
/// with more than one sample, `timestamps` (the field `field`) has one entry
/// per sample, and the sample `k` places before the last lies less than
/// [`GRID_TOLERANCE`] periods (half a period) from `k / rate_hz` before it:
/// the samples the Session rule would pick from them. Without a declared rate the
/// timestamps are not looked at.
pub fn check_predict(field: &str, timestamps: &[u64], n: usize, rate_hz: Option<f64>) -> Result<(), InputError> {
    let Some(rate) = rate_hz else { return Ok(()) };
    if n <= 1 && timestamps.len() <= 1 {
        return Ok(());
    }
    if timestamps.is_empty() {
        return Err(InputError::new(
            field,
            format!(
                "required with more than one tactile sample ({n} given): the model takes its window at {rate} Hz \
                 (ModelSpec.tactile.sample_rate_hz); give each sample's time, or send one sample"
            ),
        ));
    }
    if timestamps.len() != n {
        return Err(InputError::new(field, format!("expected {n} timestamps, one per tactile sample, got {}", timestamps.len())));
    }
    let period_ns = 1e9 / rate;
    let now = i128::from(timestamps[n - 1]);
    let ms = |ns: f64| ns / 1e6;
    for (k, &t) in timestamps.iter().rev().enumerate().skip(1) {
        let age = (now - i128::from(t)) as f64;
        let want = k as f64 * period_ns;
        if (age - want).abs() >= GRID_TOLERANCE * period_ns {
            let oldest_age = (now - i128::from(timestamps[0])) as f64;
            let sent = if oldest_age > 0.0 {
                format!("these samples are at {:.1} Hz", (n - 1) as f64 * 1e9 / oldest_age)
            } else {
                "these samples are not in time order".to_owned()
            };
            return Err(InputError::new(
                format!("{field}[{}]", n - 1 - k),
                format!(
                    "sample {} is {:.1} ms before the last, the model's {rate} Hz window (ModelSpec.tactile.sample_rate_hz) \
                     wants {:.1} ms (less than {:.1} ms off); {sent}: send samples 1/sample_rate_hz apart",
                    n - 1 - k,
                    ms(age),
                    ms(want),
                    ms(GRID_TOLERANCE * period_ns),
                ),
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    /// A raw sample whose first channel is `v`.
    fn sample(v: f32) -> Vec<f32> {
        vec![v, 0.0, 0.0]
    }

    fn firsts(h: &History) -> Vec<f32> {
        h.window().iter().map(|s| s[0]).collect()
    }

    /// Touch that changes every 1/30 s, half-way between the grid times of a
    /// window ending at 1 s: a stream of any rate sees segment `n` there.
    fn touch(t_ns: u64) -> f32 {
        let age = (1_000 * MS - t_ns) as f64 / (1e9 / 30.0);
        age.round() as f32
    }

    #[test]
    fn streams_at_100_hz_and_30_hz_give_the_same_window() {
        let mut fast = History::new(8, Some(30.0));
        for i in 0..=100u64 {
            fast.push("sample.timestamp_ns", i * 10 * MS, &sample(touch(i * 10 * MS))).unwrap();
        }
        let mut slow = History::new(8, Some(30.0));
        for i in 0..=30u64 {
            let t = 1_000 * MS - ((30 - i) as f64 * 1e9 / 30.0).round() as u64;
            slow.push("sample.timestamp_ns", t, &sample(touch(t))).unwrap();
        }
        assert_eq!(firsts(&fast), vec![7.0, 6.0, 5.0, 4.0, 3.0, 2.0, 1.0, 0.0]);
        assert_eq!(firsts(&slow), firsts(&fast));
        // It keeps about 260 ms of the 100 Hz stream, not all of it.
        assert!((25..=28).contains(&fast.samples.len()), "{}", fast.samples.len());
    }

    #[test]
    fn without_a_rate_the_window_is_the_last_w_samples() {
        let mut h = History::new(3, None);
        for (i, t) in [5u64, 5, 0, 9].into_iter().enumerate() {
            h.push("sample.timestamp_ns", t, &sample(i as f32)).unwrap();
        }
        assert_eq!(firsts(&h), vec![1.0, 2.0, 3.0]);
        assert_eq!(h.samples.len(), 3);
    }

    #[test]
    fn with_a_rate_timestamps_must_increase_and_a_refusal_changes_nothing() {
        let mut h = History::new(8, Some(30.0));
        h.push("sample.timestamp_ns", 40 * MS, &sample(1.0)).unwrap();
        let e = h.push("sample.timestamp_ns", 40 * MS, &sample(2.0)).unwrap_err();
        assert_eq!(e.field, "sample.timestamp_ns");
        assert!(e.message.contains("is not after the previous sample's 40000000") && e.message.contains("30 Hz"), "{}", e.message);
        assert_eq!(firsts(&h), vec![1.0]);
    }

    #[test]
    fn the_history_is_bounded_for_a_very_fast_stream() {
        let mut h = History::new(2, Some(30.0));
        for i in 0..1000u64 {
            h.push("s", i * 1000, &sample(i as f32)).unwrap();
        }
        assert_eq!(h.samples.len(), 2 * HISTORY_PER_WINDOW_SAMPLE);
        // 1 µs apart: the 128 kept cover 127 µs, far less than half a period.
        assert_eq!(firsts(&h), vec![999.0]);
    }

    #[test]
    fn a_predict_at_the_rate_passes_with_jitter() {
        let ts: Vec<u64> = (0..8u64).map(|i| (i as f64 * 1e9 / 30.0) as u64 + if i == 3 { 8 * MS } else { 0 }).collect();
        check_predict("o.t", &ts, 8, Some(30.0)).unwrap();
        check_predict("o.t", &[], 1, Some(30.0)).unwrap();
        check_predict("o.t", &[7], 1, Some(30.0)).unwrap();
        // No rate: not looked at.
        check_predict("o.t", &[], 8, None).unwrap();
        check_predict("o.t", &[3, 2], 8, None).unwrap();
    }

    #[test]
    fn a_predict_at_another_rate_is_refused_naming_the_sample() {
        let ts: Vec<u64> = (0..8u64).map(|i| i * 10 * MS).collect();
        let e = check_predict("observation.tactile_timestamps_ns", &ts, 8, Some(30.0)).unwrap_err();
        // Sample 6 is 10 ms before the last; 33.3 ms wanted.
        assert_eq!(e.field, "observation.tactile_timestamps_ns[6]");
        assert!(e.message.contains("10.0 ms before the last") && e.message.contains("wants 33.3 ms"), "{}", e.message);
        assert!(e.message.contains("at 100.0 Hz"), "{}", e.message);
        // 17 ms out is past the 16.7 ms tolerance.
        let mut ts: Vec<u64> = (0..8u64).map(|i| (i as f64 * 1e9 / 30.0) as u64).collect();
        ts[2] += 17 * MS;
        assert_eq!(check_predict("f", &ts, 8, Some(30.0)).unwrap_err().field, "f[2]");
    }

    #[test]
    fn a_predict_without_timestamps_or_with_the_wrong_count_is_refused() {
        let e = check_predict("observation.tactile_timestamps_ns", &[], 3, Some(30.0)).unwrap_err();
        assert_eq!(e.field, "observation.tactile_timestamps_ns");
        assert!(e.message.contains("required") && e.message.contains("30 Hz"), "{}", e.message);
        let e = check_predict("f", &[0, 1], 3, Some(30.0)).unwrap_err();
        assert!(e.message.contains("expected 3 timestamps"), "{}", e.message);
        assert!(check_predict("f", &[0, 1], 1, Some(30.0)).is_err());
        let e = check_predict("f", &[40 * MS, 0], 2, Some(30.0)).unwrap_err();
        assert!(e.message.contains("not in time order"), "{}", e.message);
    }
}
