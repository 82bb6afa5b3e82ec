//! `--fail-if` thresholds: `METRIC OP VALUE[UNIT]`, parsed and evaluated on the levels.

use super::*;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Op {
    Lt,
    Le,
    Gt,
    Ge,
}

/// A parsed `--fail-if` expression: `METRIC OP VALUE[UNIT]`; the run fails when it does NOT hold.
#[derive(Debug, Clone)]
pub struct Threshold {
    expr: String,
    metric: String,
    op: Op,
    value: f64,
}

/// Metrics a threshold may name.
const METRICS: &str = "p50 p90 p99 p999 max mean (corrected latency, ms), \
u-p50 u-p90 u-p99 u-p999 u-max (uncorrected), miss-rate, error-rate, shed-rate, \
throughput (req/s), stall-fraction, deadline-miss-rate (robot), slack-min (robot, ms)";

impl Threshold {
    /// Parses `p99<50ms`, `miss-rate<0.01`, `error-rate<=0`, `throughput>=100`.
    pub fn parse(s: &str) -> Result<Threshold, String> {
        let expr = s.trim().to_owned();
        let compact: String = expr.chars().filter(|c| !c.is_whitespace()).collect();
        let pos = compact.find(['<', '>']).ok_or_else(|| format!("--fail-if {s:?}: expected METRIC<VALUE, <=, > or >="))?;
        let metric = compact[..pos].to_ascii_lowercase();
        let rest = &compact[pos..];
        let (op, rest) = if let Some(r) = rest.strip_prefix("<=") {
            (Op::Le, r)
        } else if let Some(r) = rest.strip_prefix(">=") {
            (Op::Ge, r)
        } else if let Some(r) = rest.strip_prefix('<') {
            (Op::Lt, r)
        } else {
            (Op::Gt, &rest[1..])
        };
        let is_latency = metric_is_latency(&metric);
        let known = is_latency
            || matches!(metric.as_str(), "miss-rate" | "error-rate" | "shed-rate" | "throughput" | "stall-fraction" | "deadline-miss-rate");
        if !known {
            return Err(format!("--fail-if {s:?}: unknown metric {metric:?}; known: {METRICS}"));
        }
        let value = if is_latency {
            let (num, scale) = if let Some(n) = rest.strip_suffix("ms") {
                (n, 1.0)
            } else if let Some(n) = rest.strip_suffix("us") {
                (n, 1e-3)
            } else if let Some(n) = rest.strip_suffix('s') {
                (n, 1e3)
            } else {
                (rest, 1.0)
            };
            num.parse::<f64>().map(|v| v * scale)
        } else {
            rest.trim_end_matches('%').parse::<f64>().map(|v| if rest.ends_with('%') { v / 100.0 } else { v })
        }
        .map_err(|_| format!("--fail-if {s:?}: cannot read the value {rest:?}"))?;
        Ok(Threshold { expr, metric, op, value })
    }

    fn holds(&self, v: f64) -> bool {
        match self.op {
            Op::Lt => v < self.value,
            Op::Le => v <= self.value,
            Op::Gt => v > self.value,
            Op::Ge => v >= self.value,
        }
    }

    /// True for a metric only robot mode measures (`stall-fraction`,
    /// `deadline-miss-rate`, `slack-min`).
    pub fn is_robot_only(&self) -> bool {
        matches!(self.metric.as_str(), "stall-fraction" | "deadline-miss-rate" | "slack-min")
    }

    /// The expression as given.
    pub fn expr(&self) -> &str {
        &self.expr
    }

    /// Evaluates against every level. A level without a value for the
    /// metric (no latency samples: everything shed or failed) violates it,
    /// as does a run without levels.
    pub fn evaluate(&self, levels: &[LevelReport]) -> ThresholdResult {
        let mut ok = true;
        let mut worst: Option<f64> = None;
        let mut empty: Vec<String> = Vec::new();
        let higher_is_worse = matches!(self.op, Op::Lt | Op::Le);
        if levels.is_empty() {
            return ThresholdResult { expr: self.expr.clone(), ok: false, worst: None, note: Some("no samples (no levels ran)".into()) };
        }
        for l in levels {
            let Some(v) = metric_value(&self.metric, l) else {
                ok = false;
                empty.push(trim_level(l.level));
                continue;
            };
            ok &= self.holds(v);
            worst = Some(match worst {
                None => v,
                Some(w) if higher_is_worse => w.max(v),
                Some(w) => w.min(v),
            });
        }
        let note = (!empty.is_empty()).then(|| format!("no samples at level {}", empty.join(", ")));
        ThresholdResult { expr: self.expr.clone(), ok, worst, note }
    }
}

fn metric_is_latency(m: &str) -> bool {
    let m = m.strip_prefix("u-").unwrap_or(m);
    matches!(m, "p50" | "p90" | "p99" | "p999" | "p99.9" | "max" | "mean" | "slack-min")
}

fn metric_value(metric: &str, l: &LevelReport) -> Option<f64> {
    let n = l.outcomes.requests.max(1) as f64;
    let pick = |p: &Option<Percentiles>, m: &str| {
        p.as_ref().and_then(|p| match m {
            "p50" => Some(p.p50),
            "p90" => Some(p.p90),
            "p99" => Some(p.p99),
            "p999" | "p99.9" => Some(p.p999),
            "max" => Some(p.max),
            "mean" => Some(p.mean),
            _ => None,
        })
    };
    match metric {
        "miss-rate" => Some(l.outcomes.misses as f64 / n),
        "error-rate" => Some(l.outcomes.errors as f64 / n),
        "shed-rate" => Some(l.outcomes.shed as f64 / n),
        "throughput" => Some(l.throughput_rps),
        "stall-fraction" => l.robot.as_ref().map(|r| r.stall_fraction),
        "deadline-miss-rate" => l.robot.as_ref().map(|r| r.miss_rate),
        "slack-min" => l.robot.as_ref().map(|r| r.slack_ms.min),
        m => match m.strip_prefix("u-") {
            Some(u) => pick(&l.latency_ms.uncorrected, u),
            None => pick(&l.latency_ms.corrected, m),
        },
    }
}
