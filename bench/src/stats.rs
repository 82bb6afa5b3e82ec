//! Timing core: HdrHistograms of corrected and uncorrected latency, outcome
//! counts, server stage durations and a latency timeline, per load level.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use serde::Serialize;
use tonic::Code;

use tacsushi_client::ClientError;
use tacsushi_client::proto::StageDurations;

/// Highest latency the histograms hold: one hour, in microseconds.
const MAX_US: u64 = 3_600_000_000;
/// Timeline points kept per level (for the plot); later points thin out.
const TIMELINE_CAP: usize = 20_000;
/// Distinct error messages kept per level.
const ERROR_KINDS_CAP: usize = 32;

/// How one request ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// A chunk came back.
    Ok,
    /// DEADLINE_EXCEEDED or CANCELLED (a missed deadline).
    Miss,
    /// RESOURCE_EXHAUSTED (the server shed the request).
    Shed,
    /// Anything else.
    Error,
}

impl Outcome {
    /// Classifies a client error.
    pub fn of(err: &ClientError) -> Outcome {
        if err.is_deadline_miss() {
            Outcome::Miss
        } else if err.code() == Some(Code::ResourceExhausted) {
            Outcome::Shed
        } else {
            Outcome::Error
        }
    }
}

/// How the requests of a level ended: counts by [`Outcome`] and the error
/// messages. The same fields in a [`Recorder`] and, flattened, in a level of
/// the JSON report.
#[derive(Debug, Clone, Default, PartialEq, Serialize, serde::Deserialize)]
pub struct Outcomes {
    /// Requests measured (all outcomes).
    pub requests: u64,
    /// Chunks received.
    pub ok: u64,
    /// DEADLINE_EXCEEDED or CANCELLED (robot mode: also chunks that arrived after their deadline).
    pub misses: u64,
    /// RESOURCE_EXHAUSTED.
    pub shed: u64,
    /// Any other failure.
    pub errors: u64,
    /// Error message -> count (at most 32 kinds per recorder).
    pub error_messages: BTreeMap<String, u64>,
    /// Concurrency mode with `--on-shed backoff`: waits a client made after a
    /// shed request before sending the next (absent when none).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub backoffs: u64,
    /// Of [`Outcomes::backoffs`], those that followed the server's
    /// `retry-after-ms` hint (the rest: exponential back-off).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub backoffs_hinted: u64,
    /// Total time of those waits, summed over the clients, milliseconds.
    #[serde(default, skip_serializing_if = "is_zero_f64")]
    pub backoff_ms: f64,
}

fn is_zero(v: &u64) -> bool {
    *v == 0
}

fn is_zero_f64(v: &f64) -> bool {
    *v == 0.0
}

impl Outcomes {
    /// Counts one request that ended with `outcome`, and its error message
    /// (kept for errors and shed requests, up to 32 kinds).
    fn count(&mut self, outcome: Outcome, error: Option<String>) {
        self.requests += 1;
        match outcome {
            Outcome::Ok => self.ok += 1,
            Outcome::Miss => self.misses += 1,
            Outcome::Shed => self.shed += 1,
            Outcome::Error => self.errors += 1,
        }
        if let Some(msg) = error
            && matches!(outcome, Outcome::Error | Outcome::Shed)
            && (self.error_messages.len() < ERROR_KINDS_CAP || self.error_messages.contains_key(&msg))
        {
            *self.error_messages.entry(msg).or_insert(0) += 1;
        }
    }

    /// Adds another's counts.
    fn merge(&mut self, other: &Outcomes) {
        self.requests += other.requests;
        self.ok += other.ok;
        self.misses += other.misses;
        self.shed += other.shed;
        self.errors += other.errors;
        for (k, v) in &other.error_messages {
            *self.error_messages.entry(k.clone()).or_insert(0) += v;
        }
        self.backoffs += other.backoffs;
        self.backoffs_hinted += other.backoffs_hinted;
        self.backoff_ms += other.backoff_ms;
    }
}

/// Measurements of one level (or one window of it).
#[derive(Debug, Clone)]
pub struct Recorder {
    /// Latency from the intended send time, microseconds.
    pub corrected: Histogram<u64>,
    /// Latency from the actual send time, microseconds.
    pub uncorrected: Histogram<u64>,
    /// How the requests ended.
    pub outcomes: Outcomes,
    /// Server stage durations of the chunks received.
    pub timings: Vec<StageDurations>,
    /// (seconds since the run's clock origin, corrected latency ms).
    pub timeline: Vec<(f64, f64)>,
    timeline_stride: u64,
    timeline_seen: u64,
    /// First intended send and last completion, for throughput.
    pub first: Option<Instant>,
    /// Last completion.
    pub last: Option<Instant>,
}

impl Default for Recorder {
    fn default() -> Self {
        Self::new()
    }
}

fn hist() -> Histogram<u64> {
    Histogram::new_with_bounds(1, MAX_US, 3).expect("valid histogram bounds")
}

fn us(d: Duration) -> u64 {
    u64::try_from(d.as_micros()).unwrap_or(MAX_US).clamp(1, MAX_US)
}

impl Recorder {
    /// An empty recorder.
    pub fn new() -> Self {
        Recorder {
            corrected: hist(),
            uncorrected: hist(),
            outcomes: Outcomes::default(),
            timings: Vec::new(),
            timeline: Vec::new(),
            timeline_stride: 1,
            timeline_seen: 0,
            first: None,
            last: None,
        }
    }

    /// Records one request: intended send time, actual send time, completion,
    /// outcome. `origin` is the run's clock origin (for the timeline).
    ///
    /// Latency is recorded for `Ok` and `Miss`. A miss is recorded no earlier
    /// than `deadline`, the instant the request's deadline expired (for
    /// Predict: the actual send time plus the timeout): a robot that got no
    /// chunk waited at least that long, even when the server refused the
    /// request at once (DEADLINE_EXCEEDED for a hopeless request). Without
    /// this, fast refusals under overload would pull the percentiles down.
    #[allow(clippy::too_many_arguments)]
    pub fn record(
        &mut self,
        origin: Instant,
        intended: Instant,
        sent: Instant,
        done: Instant,
        deadline: Option<Instant>,
        outcome: Outcome,
        timings: Option<StageDurations>,
        error: Option<String>,
    ) {
        self.outcomes.count(outcome, error);
        self.first = Some(self.first.map_or(intended, |f| f.min(intended)));
        self.last = Some(self.last.map_or(done, |l| l.max(done)));
        if matches!(outcome, Outcome::Ok | Outcome::Miss) {
            let at = match (outcome, deadline) {
                (Outcome::Miss, Some(d)) => done.max(d),
                _ => done,
            };
            let c = at.saturating_duration_since(intended);
            let u = at.saturating_duration_since(sent);
            let _ = self.corrected.record(us(c));
            let _ = self.uncorrected.record(us(u));
            self.timeline_seen += 1;
            if self.timeline_seen.is_multiple_of(self.timeline_stride) {
                self.timeline.push((intended.saturating_duration_since(origin).as_secs_f64(), c.as_secs_f64() * 1e3));
                if self.timeline.len() >= TIMELINE_CAP {
                    // Keep every other point and sample half as often from now on.
                    let kept: Vec<_> = self.timeline.iter().copied().step_by(2).collect();
                    self.timeline = kept;
                    self.timeline_stride *= 2;
                }
            }
        }
        if let Some(t) = timings {
            self.timings.push(t);
        }
    }

    /// Records a wait of `wait` a client made after a shed request before
    /// sending the next; `hinted` when it followed the server's hint.
    pub fn record_backoff(&mut self, wait: Duration, hinted: bool) {
        self.outcomes.backoffs += 1;
        self.outcomes.backoffs_hinted += u64::from(hinted);
        self.outcomes.backoff_ms += wait.as_secs_f64() * 1e3;
    }

    /// Adds another recorder's measurements.
    pub fn merge(&mut self, other: &Recorder) {
        let _ = self.corrected.add(&other.corrected);
        let _ = self.uncorrected.add(&other.uncorrected);
        self.outcomes.merge(&other.outcomes);
        self.timings.extend_from_slice(&other.timings);
        self.timeline.extend_from_slice(&other.timeline);
        self.timeline.sort_by(|a, b| a.0.total_cmp(&b.0));
        self.first = match (self.first, other.first) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
        self.last = match (self.last, other.last) {
            (Some(a), Some(b)) => Some(a.max(b)),
            (a, b) => a.or(b),
        };
    }

    /// Corrected-latency median in ms (None when nothing was recorded).
    pub fn p50_ms(&self) -> Option<f64> {
        (!self.corrected.is_empty()).then(|| self.corrected.value_at_quantile(0.5) as f64 / 1e3)
    }
}

/// Latency percentiles in milliseconds.
#[derive(Debug, Clone, Copy, Serialize, serde::Deserialize, PartialEq)]
pub struct Percentiles {
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// 99.9th percentile.
    pub p999: f64,
    /// Maximum.
    pub max: f64,
    /// Mean.
    pub mean: f64,
}

impl Percentiles {
    /// Percentiles of a microsecond histogram; `None` when empty.
    pub fn of(h: &Histogram<u64>) -> Option<Self> {
        if h.is_empty() {
            return None;
        }
        let ms = |q: f64| h.value_at_quantile(q) as f64 / 1e3;
        Some(Percentiles { p50: ms(0.5), p90: ms(0.9), p99: ms(0.99), p999: ms(0.999), max: h.max() as f64 / 1e3, mean: h.mean() / 1e3 })
    }
}

/// Median of each server stage duration, microseconds.
#[derive(Debug, Clone, Copy, Serialize, serde::Deserialize, PartialEq)]
pub struct StageMedians {
    /// `StageDurations.queue_us`.
    pub queue: u64,
    /// `StageDurations.preprocess_us`.
    pub preprocess: u64,
    /// `StageDurations.backbone_us`.
    pub backbone: u64,
    /// `StageDurations.tactile_encoder_us`.
    pub tactile_encoder: u64,
    /// `StageDurations.fusion_us`.
    pub fusion: u64,
    /// `StageDurations.head_us`.
    pub head: u64,
    /// `StageDurations.total_us`.
    pub total: u64,
    /// `StageDurations.batch_size`.
    pub batch_size: u64,
    /// `StageDurations.outside_us` (0 from servers that predate it, and in
    /// reports written before it existed).
    #[serde(default)]
    pub outside: u64,
    /// `StageDurations.receive_us`: the request body on the wire (0 from
    /// servers that predate it, whose `outside` holds it).
    #[serde(default)]
    pub receive: u64,
}

/// Nearest-rank percentile of a sorted slice (`q` in 0..=1), `None` when empty.
pub fn percentile<T: Copy>(sorted: &[T], q: f64) -> Option<T> {
    if sorted.is_empty() {
        return None;
    }
    let rank = (q.clamp(0.0, 1.0) * sorted.len() as f64).ceil() as usize;
    Some(sorted[rank.saturating_sub(1).min(sorted.len() - 1)])
}

/// Median of a slice of values (nearest rank), `None` when empty.
pub fn median_u64(mut v: Vec<u64>) -> Option<u64> {
    v.sort_unstable();
    percentile(&v, 0.5)
}

impl StageMedians {
    /// Medians over `timings`, `None` when empty.
    pub fn of(timings: &[StageDurations]) -> Option<Self> {
        let med = |f: fn(&StageDurations) -> u64| median_u64(timings.iter().map(f).collect());
        Some(StageMedians {
            queue: med(|t| t.queue_us)?,
            preprocess: med(|t| t.preprocess_us)?,
            backbone: med(|t| t.backbone_us)?,
            tactile_encoder: med(|t| t.tactile_encoder_us)?,
            fusion: med(|t| t.fusion_us)?,
            head: med(|t| t.head_us)?,
            total: med(|t| t.total_us)?,
            batch_size: med(|t| u64::from(t.batch_size))?,
            outside: med(|t| t.outside_us)?,
            receive: med(|t| t.receive_us)?,
        })
    }
}

/// Parses a finite number in `min..=max` (for rates and frequencies).
pub fn parse_bounded_f64(s: &str, min: f64, max: f64) -> Result<f64, String> {
    let v: f64 = s.trim().parse().map_err(|_| format!("invalid number {s:?}"))?;
    if !v.is_finite() || !(min..=max).contains(&v) {
        return Err(format!("{s:?} is out of range: must be between {min} and {max}"));
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank() {
        let v: Vec<u32> = (1..=10).collect();
        assert_eq!(percentile(&v, 0.5), Some(5));
        assert_eq!(percentile(&v, 0.9), Some(9));
        assert_eq!(percentile(&v, 1.0), Some(10));
        assert_eq!(percentile(&v, 0.0), Some(1));
        assert_eq!(percentile::<u32>(&[], 0.5), None);
        assert_eq!(percentile(&[7], 0.9), Some(7));
        // The median of an even count is the lower middle value.
        assert_eq!(median_u64(vec![4, 1, 3, 2]), Some(2));
        assert_eq!(median_u64(vec![]), None);
    }

    #[test]
    fn corrected_includes_the_wait_before_sending() {
        let mut r = Recorder::new();
        let t0 = Instant::now();
        let sent = t0 + Duration::from_millis(40);
        let done = sent + Duration::from_millis(10);
        r.record(t0, t0, sent, done, None, Outcome::Ok, None, None);
        let c = Percentiles::of(&r.corrected).unwrap();
        let u = Percentiles::of(&r.uncorrected).unwrap();
        assert!((c.p50 - 50.0).abs() < 0.1, "{c:?}");
        assert!((u.p50 - 10.0).abs() < 0.1, "{u:?}");
        r.record(t0, t0, t0, done, None, Outcome::Shed, None, Some("busy".into()));
        assert_eq!((r.outcomes.requests, r.outcomes.ok, r.outcomes.shed), (2, 1, 1));
        assert_eq!(r.outcomes.error_messages["busy"], 1);
    }

    #[test]
    fn bounded_numbers_parse() {
        assert!(parse_bounded_f64("0", 1e-3, 1e6).is_err());
        assert!(parse_bounded_f64("NaN", 1e-3, 1e6).is_err());
        assert!(parse_bounded_f64("1e10", 1e-3, 1e6).is_err());
        assert_eq!(parse_bounded_f64("40", 1e-3, 1e6).unwrap(), 40.0);
    }

    #[test]
    fn a_fast_refusal_does_not_lower_the_percentiles() {
        // Ten chunks at 20 ms, then ten misses refused 1 ms after sending with
        // a 100 ms timeout: the misses count at the deadline, not at 1 ms.
        let mut r = Recorder::new();
        let t0 = Instant::now();
        let timeout = Duration::from_millis(100);
        for i in 0..10u64 {
            let sent = t0 + Duration::from_millis(i);
            r.record(t0, sent, sent, sent + Duration::from_millis(20), Some(sent + timeout), Outcome::Ok, None, None);
        }
        let before = Percentiles::of(&r.corrected).unwrap();
        for i in 0..10u64 {
            let sent = t0 + Duration::from_millis(i);
            r.record(t0, sent, sent, sent + Duration::from_millis(1), Some(sent + timeout), Outcome::Miss, None, None);
        }
        let after = Percentiles::of(&r.corrected).unwrap();
        let u = Percentiles::of(&r.uncorrected).unwrap();
        assert!(after.p50 >= before.p50, "before {before:?} after {after:?}");
        assert!((after.p99 - 100.0).abs() < 0.2, "{after:?}");
        assert!(u.p99 >= 99.9, "{u:?}");
        assert_eq!((r.outcomes.requests, r.outcomes.ok, r.outcomes.misses), (20, 10, 10));
        // A miss measured past its deadline keeps its measured time.
        let mut r = Recorder::new();
        r.record(t0, t0, t0, t0 + Duration::from_millis(300), Some(t0 + timeout), Outcome::Miss, None, None);
        assert!((Percentiles::of(&r.corrected).unwrap().p50 - 300.0).abs() < 0.5);
    }
}
