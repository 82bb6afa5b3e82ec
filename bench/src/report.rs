//! The bench report: JSON schema, human table, CSV, `--fail-if` thresholds
//! and the SVG plot.

use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use super::stats::{Outcomes, Percentiles, Recorder, StageMedians};

/// Version of the JSON schema below; bumped on incompatible changes.
pub const SCHEMA_VERSION: u32 = 1;

/// The whole run (the `--json` object).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Report {
    /// Always [`SCHEMA_VERSION`].
    pub schema_version: u32,
    /// `rate`, `concurrency` or `robot`.
    pub mode: String,
    /// Server URL.
    pub server: String,
    /// `ModelSpec.model_id`.
    pub model: String,
    /// `ModelSpec.model_hash`.
    pub model_hash: String,
    /// One entry per load level.
    pub levels: Vec<LevelReport>,
    /// What the warm-up sent (excluded from `levels`).
    pub warmup: Warmup,
    /// Each `--fail-if` expression, evaluated.
    pub thresholds: Vec<ThresholdResult>,
    /// `ok`, `errors` (some request failed with an error) or `failed` (a threshold was violated).
    pub verdict: String,
    /// The in-process floor (`--floor`), when it ran.
    #[serde(default)]
    pub floor: Option<Floor>,
}

/// The in-process floor and the serving overhead against it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Floor {
    /// In-process calls measured.
    pub requests: u64,
    /// In-process latency, ms.
    pub latency_ms: Option<Percentiles>,
    /// Per level (same order as `levels`): corrected p50 / floor p50.
    pub overhead_p50: Vec<Option<f64>>,
    /// Per level: corrected p99 / floor p99.
    pub overhead_p99: Vec<Option<f64>>,
    /// Per level: corrected p50 − floor p50, ms: the serving overhead as a
    /// time (absent from reports written before it).
    #[serde(default)]
    pub overhead_p50_ms: Vec<Option<f64>>,
    /// How many runs of the floor these figures pool: with `concurrency`,
    /// one before each of the first level's windows and one after the last
    /// (0 in reports written before slices).
    #[serde(default)]
    pub slices: u32,
    /// Median in-process stage durations (queue 0), to set beside the
    /// served `server_us`: whether the overhead is in the graphs or around them.
    #[serde(default)]
    pub stages_us: Option<StageMedians>,
}

impl Report {
    /// Attaches the in-process floor (`level` from an `inproc` run, pooled
    /// over `slices` runs) and computes the ratios.
    pub fn set_floor(&mut self, level: LevelReport, slices: u32) {
        let f = level.latency_ms.corrected;
        let ratio = |l: &LevelReport, g: fn(&Percentiles) -> f64| match (l.latency_ms.corrected, f) {
            (Some(c), Some(f)) if g(&f) > 0.0 => Some(g(&c) / g(&f)),
            _ => None,
        };
        self.floor = Some(Floor {
            requests: level.outcomes.requests,
            latency_ms: f,
            overhead_p50: self.levels.iter().map(|l| ratio(l, |p| p.p50)).collect(),
            overhead_p99: self.levels.iter().map(|l| ratio(l, |p| p.p99)).collect(),
            overhead_p50_ms: self.levels.iter().map(|l| l.latency_ms.corrected.zip(f).map(|(c, f)| c.p50 - f.p50)).collect(),
            slices,
            stages_us: level.server_us,
        });
    }
}

/// Warm-up summary.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Warmup {
    /// Requests (or chunks) sent during the warm-up.
    pub requests: u64,
    /// Length of the warm-up, seconds.
    pub seconds: f64,
}

/// Corrected and uncorrected latency.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Latency {
    /// From the intended send time (no coordinated omission).
    pub corrected: Option<Percentiles>,
    /// From the actual send time.
    pub uncorrected: Option<Percentiles>,
}

/// One load level.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LevelReport {
    /// Rate (req/s), concurrency, or number of robots.
    pub level: f64,
    /// Requests measured by outcome (`requests`, `ok`, `misses`, `shed`,
    /// `errors`, `error_messages` in the JSON, beside `level`).
    #[serde(flatten)]
    pub outcomes: Outcomes,
    /// Measured seconds.
    pub seconds: f64,
    /// Chunks received per second.
    pub throughput_rps: f64,
    /// Latency in milliseconds.
    pub latency_ms: Latency,
    /// Median server stage durations, microseconds.
    pub server_us: Option<StageMedians>,
    /// Concurrency mode: windows measured for this level.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub windows: Option<u32>,
    /// Concurrency mode: whether the last two windows agreed.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub stable: Option<bool>,
    /// Robot mode: control-loop figures.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub robot: Option<RobotStats>,
    /// Latency timeline for the plot (not serialised).
    #[serde(skip)]
    pub timeline: Vec<(f64, f64)>,
    /// Percentile spectrum for the plot: (nines, ms) (not serialised).
    #[serde(skip)]
    pub spectrum: Vec<(f64, f64)>,
    /// Where the level ran on the run's clock, for the plot (not serialised).
    #[serde(skip)]
    pub span: Option<LevelSpan>,
    /// The latency a reply must beat, ms, drawn on the plot (robot mode: a
    /// chunk requested on schedule misses its control deadline beyond it)
    /// (not serialised).
    #[serde(skip)]
    pub deadline_ms: Option<f64>,
}

/// Where one level ran on the run's clock: seconds since the run's first
/// request (the clock of [`LevelReport::timeline`]). Only for the plot.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LevelSpan {
    /// The level's first request.
    pub start: f64,
    /// End of its warm-up (or ramp-up): what was sent before is not measured
    /// (`start` when there was none).
    pub measured_from: f64,
    /// The part whose requests are in the level's statistics (concurrency:
    /// its last two windows; the earlier ones are plotted, not counted).
    pub stats: (f64, f64),
    /// Ends of the measurement windows (concurrency; empty otherwise).
    pub windows: Vec<f64>,
    /// When the level ended (its last reply, or the last call given up).
    pub end: f64,
}

impl LevelSpan {
    /// Whether the level began with a warm-up worth drawing (1 ms or more;
    /// a concurrency level's ramp-up takes microseconds).
    pub fn has_warmup(&self) -> bool {
        self.measured_from - self.start >= 1e-3
    }
}

/// Robot-mode figures of one level.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct RobotStats {
    /// Virtual robots.
    pub robots: u32,
    /// `sync` or `async`.
    pub mode: String,
    /// Control step period, ms.
    pub step_period_ms: f64,
    /// Steps executed per chunk (K_exec).
    pub exec_steps: u32,
    /// Steps per chunk (horizon).
    pub horizon: u32,
    /// Chunks measured (startup chunks excluded).
    pub chunks: u64,
    /// Chunks that arrived after their deadline.
    pub deadline_misses: u64,
    /// deadline_misses / chunks.
    pub miss_rate: f64,
    /// Slack (deadline minus arrival, ms; negative = late): p50, p1 and min.
    pub slack_ms: SlackStats,
    /// Fraction of the measured robot-time with no target to execute.
    pub stall_fraction: f64,
    /// Longest run of consecutive missed chunks on one robot.
    pub longest_miss_streak: u64,
    /// Control steps elapsed between observation and arrival: p50, p99, max.
    pub delay_steps: DelayStats,
    /// Sensor samples sent.
    pub samples_sent: u64,
    /// Sensor samples dropped because the session queue was full.
    pub samples_dropped: u64,
    /// Chunk transitions over the raw chunk steps the robots executed (the
    /// executor's figures, before any guard or transition rule).
    #[serde(default)]
    pub transitions: TransitionStats,
}

/// The chunk-transition figures of a level ([`tacsushi_client::transitions`]),
/// over the raw chunk steps each virtual robot executes: it skips the steps
/// that elapsed since its request (async; sync waits and skips none), then
/// runs K_exec, as the executor does; boundaries of the warm-up excluded.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct TransitionStats {
    /// L2 jump between a chunk's last executed step and the next chunk's first (rad).
    pub boundary_jump_rad: FigureStats,
    /// Cosine between the step before and the step across each boundary.
    pub boundary_velocity_cosine: FigureStats,
    /// RMS second difference of each chunk's executed steps (rad/step²).
    pub intra_chunk_accel_rad: FigureStats,
}

/// Count and nearest-rank percentiles of one figure (0 when `count` is 0).
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct FigureStats {
    /// Values summarised.
    pub count: u64,
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Maximum.
    pub max: f64,
}

impl FigureStats {
    /// The figures of `values` (any order).
    pub fn of(values: &[f64]) -> Self {
        let mut v = values.to_vec();
        v.sort_by(f64::total_cmp);
        let pct = |q| super::stats::percentile(&v, q).unwrap_or(0.0);
        Self { count: v.len() as u64, p50: pct(0.5), p99: pct(0.99), max: v.last().copied().unwrap_or(0.0) }
    }
}

/// Slack summary, ms.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct SlackStats {
    /// Median.
    pub p50: f64,
    /// 1st percentile (the bad tail).
    pub p1: f64,
    /// Minimum.
    pub min: f64,
}

/// Delay summary, control steps.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct DelayStats {
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Maximum.
    pub max: f64,
}

/// One evaluated `--fail-if`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ThresholdResult {
    /// The expression as given.
    pub expr: String,
    /// True when every level satisfied it.
    pub ok: bool,
    /// The worst value seen (over levels), in the expression's unit.
    pub worst: Option<f64>,
    /// Why it failed without a value: `no samples` when a level (or the
    /// run) had nothing to measure it on (for example every request shed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

impl LevelReport {
    /// Builds a level's report from its recorder over `seconds` measured.
    pub fn from_recorder(level: f64, r: &Recorder, seconds: f64) -> Self {
        let seconds = if seconds > 0.0 { seconds } else { 1e-9 };
        LevelReport {
            level,
            outcomes: r.outcomes.clone(),
            seconds,
            throughput_rps: r.outcomes.ok as f64 / seconds,
            latency_ms: Latency { corrected: Percentiles::of(&r.corrected), uncorrected: Percentiles::of(&r.uncorrected) },
            server_us: StageMedians::of(&r.timings),
            windows: None,
            stable: None,
            robot: None,
            timeline: r.timeline.clone(),
            spectrum: spectrum(&r.corrected),
            span: None,
            deadline_ms: None,
        }
    }
}

/// (nines, ms) points of a histogram's percentile spectrum; nines = -log10(1-q).
fn spectrum(h: &hdrhistogram::Histogram<u64>) -> Vec<(f64, f64)> {
    if h.is_empty() {
        return Vec::new();
    }
    let max_nines = (h.len() as f64).log10().max(1.0);
    let n = 120;
    (0..=n)
        .map(|i| {
            let nines = max_nines * f64::from(i) / f64::from(n);
            let q = 1.0 - 10f64.powf(-nines);
            (nines, h.value_at_quantile(q.min(1.0)) as f64 / 1e3)
        })
        .collect()
}

/// A level as text: `8`, `2.5` (no trailing `.0`).
fn trim_level(v: f64) -> String {
    if v.fract() == 0.0 { format!("{v:.0}") } else { format!("{v}") }
}

mod plot;
mod text;
mod threshold;

pub use plot::render_svg;
pub use text::{render_csv, render_human};
pub use threshold::Threshold;

#[cfg(test)]
mod tests {
    use super::plot::level_label;
    use super::*;
    use std::time::{Duration, Instant};

    fn level() -> LevelReport {
        let mut r = Recorder::new();
        let t0 = Instant::now();
        for i in 1..=100u64 {
            let done = t0 + Duration::from_millis(i);
            r.record(t0, t0, t0, done, None, super::super::stats::Outcome::Ok, None, None);
        }
        LevelReport::from_recorder(1.0, &r, 1.0)
    }

    #[test]
    fn thresholds_parse_and_evaluate() {
        let l = vec![level()];
        assert!(!Threshold::parse("p99<50ms").unwrap().evaluate(&l).ok);
        assert!(Threshold::parse("p99 < 0.2s").unwrap().evaluate(&l).ok);
        assert!(Threshold::parse("error-rate<=0").unwrap().evaluate(&l).ok);
        assert!(Threshold::parse("miss-rate<1%").unwrap().evaluate(&l).ok);
        assert!(Threshold::parse("throughput>=100").unwrap().evaluate(&l).ok);
        assert!(Threshold::parse("bogus<1").is_err());
        assert!(Threshold::parse("p99").is_err());
    }

    #[test]
    fn a_missing_value_violates_the_threshold() {
        // Every request shed: no latency samples at all.
        let mut r = Recorder::new();
        let t0 = Instant::now();
        r.record(t0, t0, t0, t0, None, super::super::stats::Outcome::Shed, None, Some("busy".into()));
        let shed = vec![LevelReport::from_recorder(40.0, &r, 1.0)];
        let t = Threshold::parse("p99<50ms").unwrap().evaluate(&shed);
        assert!(!t.ok, "{t:?}");
        assert_eq!(t.worst, None);
        assert_eq!(t.note.as_deref(), Some("no samples at level 40"));
        // One level with samples and one without: still violated.
        let mixed = vec![level(), shed[0].clone()];
        let t = Threshold::parse("p99<1s").unwrap().evaluate(&mixed);
        assert!(!t.ok && t.worst.is_some(), "{t:?}");
        // Robot-only metrics have no value outside robot mode.
        let rm = Threshold::parse("stall-fraction<0.1").unwrap();
        assert!(rm.is_robot_only());
        assert!(!rm.evaluate(&[level()]).ok);
        assert!(Threshold::parse("slack-min>1ms").unwrap().is_robot_only());
        assert!(!Threshold::parse("miss-rate<0.1").unwrap().is_robot_only());
        assert!(!Threshold::parse("p99<1s").unwrap().evaluate(&[]).ok);
    }

    #[test]
    fn a_level_keeps_its_outcome_counts_at_the_top_of_its_json() {
        let mut l = level();
        l.outcomes.error_messages.insert("busy".into(), 2);
        let json = serde_json::to_value(&l).unwrap();
        assert_eq!((json["requests"].as_u64(), json["ok"].as_u64(), json["misses"].as_u64()), (Some(100), Some(100), Some(0)));
        assert_eq!((json["shed"].as_u64(), json["errors"].as_u64(), json["error_messages"]["busy"].as_u64()), (Some(0), Some(0), Some(2)));
        assert!(json.get("outcomes").is_none(), "{json}");
        let back: LevelReport = serde_json::from_value(json).unwrap();
        assert_eq!(back.outcomes, l.outcomes);
    }

    #[test]
    fn levels_are_named_by_what_they_are() {
        assert_eq!(level_label("robot", 8.0), "8 robots");
        assert_eq!(level_label("robot", 1.0), "1 robot");
        assert_eq!(level_label("concurrency", 4.0), "concurrency 4");
        assert_eq!(level_label("rate", 50.0), "50 req/s");
        assert_eq!(level_label("rate", 2.5), "2.5 req/s");
    }

    #[test]
    fn svg_and_csv_render() {
        let report = Report {
            schema_version: SCHEMA_VERSION,
            mode: "rate".into(),
            server: "http://127.0.0.1:1".into(),
            model: "m".into(),
            model_hash: "h".into(),
            levels: vec![level()],
            warmup: Warmup::default(),
            thresholds: vec![],
            verdict: "ok".into(),
            floor: None,
        };
        let svg = render_svg(&report);
        assert!(svg.starts_with("<svg") && svg.contains("polyline") && svg.trim_end().ends_with("</svg>"));
        let csv = render_csv(&report);
        assert_eq!(csv.lines().count(), 2);
        assert!(render_human(&report).contains("verdict: ok"));
    }
}
