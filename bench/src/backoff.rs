//! What a closed-loop client does after the server sheds its request
//! (RESOURCE_EXHAUSTED, "retry with backoff"): wait before the next one, as
//! a real client would, instead of resending at once.
//!
//! The wait is the server's hint when the refusal carries one (the
//! contract's `retry-after-ms` trailer on an expected-wait refusal, read by
//! [`tacsushi_client::ClientError::retry_after`]),
//! else a bounded exponential back-off: from [`BACKOFF_MIN`] doubling per
//! consecutive shed up to [`BACKOFF_MAX`], reset by a request that was not
//! shed. Both with jitter from a seeded RNG, so clients refused together do
//! not come back together.

use std::time::Duration;

use clap::ValueEnum;
use tacsushi_client::payload::SplitMix64;

/// First wait of the exponential back-off (no hint).
pub const BACKOFF_MIN: Duration = Duration::from_millis(1);
/// Longest wait of the exponential back-off (no hint).
pub const BACKOFF_MAX: Duration = Duration::from_millis(50);
/// Longest wait a server's hint is followed for.
pub const HINT_MAX: Duration = Duration::from_secs(1);

/// What a closed-loop client does after a shed request (`--on-shed`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum OnShed {
    /// Wait before the next request: the server's `retry-after-ms` hint,
    /// else exponential back-off from 1 ms doubling to 50 ms; with jitter.
    Backoff,
    /// Send the next request at once (what the bench did before `--on-shed`).
    Retry,
}

/// The wait after the `consecutive`-th shed in a row (1 for the first),
/// given the server's `hint` and a uniform `u` in `[0, 1)`. A pure function
/// (the schedule): with a hint, the hint (at most [`HINT_MAX`], at least
/// [`BACKOFF_MIN`]) plus up to a quarter more; without, half to all of
/// `min(BACKOFF_MIN x 2^(consecutive-1), BACKOFF_MAX)` ("equal jitter").
pub fn backoff_delay(consecutive: u32, hint: Option<Duration>, u: f64) -> Duration {
    let u = if u.is_finite() { u.clamp(0.0, 1.0) } else { 0.0 };
    match hint {
        Some(h) => {
            let h = h.clamp(BACKOFF_MIN, HINT_MAX);
            h + h.mul_f64(0.25 * u)
        }
        None => {
            let doublings = consecutive.saturating_sub(1).min(31);
            let base = BACKOFF_MIN.saturating_mul(1u32 << doublings).min(BACKOFF_MAX);
            base / 2 + (base / 2).mul_f64(u)
        }
    }
}

/// The back-off state of one closed-loop client.
#[derive(Debug)]
pub struct ShedBackoff {
    policy: OnShed,
    consecutive: u32,
    rng: SplitMix64,
}

impl ShedBackoff {
    /// A client's state; `seed` seeds its jitter (one per client).
    pub fn new(policy: OnShed, seed: u64) -> Self {
        Self { policy, consecutive: 0, rng: SplitMix64::seeded(seed) }
    }

    /// The wait before the next request after one ended shed (`true`) or
    /// not, with the server's hint if it sent one; `None`: send at once. A
    /// request that was not shed resets the back-off.
    pub fn after(&mut self, shed: bool, hint: Option<Duration>) -> Option<Duration> {
        if !shed {
            self.consecutive = 0;
            return None;
        }
        self.consecutive = self.consecutive.saturating_add(1);
        match self.policy {
            OnShed::Retry => None,
            OnShed::Backoff => Some(backoff_delay(self.consecutive, hint, self.rng.next_f64())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: Duration = Duration::from_millis(1);

    #[test]
    fn the_schedule_doubles_from_1_ms_to_50_ms_with_equal_jitter() {
        // Without jitter (u = 0) half the base, at the top (u -> 1) all of it.
        let bases = [1, 2, 4, 8, 16, 32, 50, 50];
        for (i, &b) in bases.iter().enumerate() {
            let n = i as u32 + 1;
            assert_eq!(backoff_delay(n, None, 0.0), MS * b / 2, "shed {n}");
            assert_eq!(backoff_delay(n, None, 1.0), MS * b, "shed {n}");
            let mid = backoff_delay(n, None, 0.5);
            assert!(mid > MS * b / 2 && mid < MS * b, "shed {n}: {mid:?}");
        }
        // Bounded however long the run of sheds, and never below half the first wait.
        assert_eq!(backoff_delay(u32::MAX, None, 1.0), BACKOFF_MAX);
        assert_eq!(backoff_delay(0, None, 0.0), BACKOFF_MIN / 2);
        assert_eq!(backoff_delay(3, None, f64::NAN), MS * 2);
    }

    #[test]
    fn a_hint_is_followed_plus_up_to_a_quarter() {
        let h = Some(MS * 12);
        assert_eq!(backoff_delay(1, h, 0.0), MS * 12);
        assert_eq!(backoff_delay(9, h, 1.0), MS * 15);
        // Clamped: a zero hint still waits, an absurd one waits at most HINT_MAX (+ a quarter).
        assert_eq!(backoff_delay(1, Some(Duration::ZERO), 0.0), BACKOFF_MIN);
        assert_eq!(backoff_delay(1, Some(Duration::from_secs(3600)), 0.0), HINT_MAX);
    }

    #[test]
    fn a_success_resets_and_retry_never_waits() {
        let mut b = ShedBackoff::new(OnShed::Backoff, 7);
        let first = b.after(true, None).unwrap();
        assert!(first <= MS && first >= MS / 2, "{first:?}");
        let _ = b.after(true, None);
        let third = b.after(true, None).unwrap();
        assert!(third >= MS * 2, "{third:?}");
        assert_eq!(b.after(false, None), None);
        assert!(b.after(true, None).unwrap() <= MS, "reset to the first wait");
        assert_eq!(b.after(true, Some(MS * 20)).map(|d| d >= MS * 20), Some(true));
        // The same seed gives the same waits.
        let run = |seed| {
            let mut b = ShedBackoff::new(OnShed::Backoff, seed);
            (0..5).map(|_| b.after(true, None)).collect::<Vec<_>>()
        };
        assert_eq!(run(3), run(3));
        let mut r = ShedBackoff::new(OnShed::Retry, 1);
        assert!((0..5).all(|_| r.after(true, Some(MS * 5)).is_none()));
    }
}
