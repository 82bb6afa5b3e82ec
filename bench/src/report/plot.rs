//! The SVG plot: the percentile spectrum and the latency over the run clock, one band per level.

use super::*;

const COLOURS: &[&str] = &["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf"];

/// Plot width and the height of one panel, px.
const SVG_W: f64 = 900.0;
const PANEL_H: f64 = 380.0;
/// Margins of a panel's plotting area: left, right (the legend), top, bottom.
const ML: f64 = 70.0;
const MR: f64 = 150.0;
const MT: f64 = 30.0;
const MB: f64 = 45.0;
/// Characters of footnote text per line (11 px sans-serif in 900 px).
const NOTE_CHARS: usize = 150;

/// How the plot names a level: `8 robots`, `concurrency 4`, `50 req/s`.
pub(super) fn level_label(mode: &str, level: f64) -> String {
    let n = trim_level(level);
    match mode {
        "robot" if level == 1.0 => "1 robot".to_owned(),
        "robot" => format!("{n} robots"),
        "concurrency" => format!("concurrency {n}"),
        "rate" => format!("{n} req/s"),
        "inproc" => "in-process".to_owned(),
        _ => format!("level {n}"),
    }
}

/// What "corrected" means in this mode, for the figure's footnote.
fn corrected_note(mode: &str) -> &'static str {
    match mode {
        "rate" => {
            "(corrected): coordinated-omission corrected latency, measured from each request's intended send time on the \
             --rate schedule, not from when it was actually sent, so time spent waiting behind a stalled server counts."
        }
        "robot" => {
            "(corrected): coordinated-omission corrected latency, measured from when the robot's control clock asked for \
             the chunk (its intended request time), not from when the request left, so a late send counts too."
        }
        _ => {
            "(corrected): coordinated-omission corrected latency, measured from the intended send time. Closed loop: each \
             request is sent when the previous one ends, so it equals the uncorrected latency."
        }
    }
}

/// What the marks of the latency-over-time panel mean, for the footnote.
fn marks_note(r: &Report) -> String {
    let mut s = String::from("Time 0 is the run's first request; each level is a band of its colour, named at its top");
    if r.levels.iter().any(|l| l.span.as_ref().is_some_and(LevelSpan::has_warmup)) {
        s.push_str("; grey: warm-up, not measured");
    }
    if r.mode == "concurrency" {
        s.push_str(
            "; ticks at the top: ends of the measurement windows, all plotted; the bar under them: the windows in the level's \
             statistics (the last two)",
        );
    }
    s.push('.');
    if r.levels.iter().any(|l| l.deadline_ms.is_some()) {
        let rule = match r.levels.iter().find_map(|l| l.robot.as_ref()).map(|rb| rb.mode.as_str()) {
            Some("sync") => "a sync chunk must arrive within --sync-deadline of its request",
            _ => {
                "an async chunk must arrive before the one being executed runs out: (horizon - K_exec + --prefetch-steps) control steps after its request"
            }
        };
        let _ = write!(s, " Dashed: the deadline ({rule}); a chunk above it is a deadline miss.");
    }
    s
}

/// Splits `text` into lines of at most `max` characters, at spaces.
fn wrap(text: &str, max: usize) -> Vec<String> {
    let mut lines = Vec::new();
    let mut cur = String::new();
    for word in text.split_whitespace() {
        if !cur.is_empty() && cur.chars().count() + 1 + word.chars().count() > max {
            lines.push(std::mem::take(&mut cur));
        }
        if !cur.is_empty() {
            cur.push(' ');
        }
        cur.push_str(word);
    }
    if !cur.is_empty() {
        lines.push(cur);
    }
    lines
}

/// A two-panel SVG: the percentile spectrum (x: nines, log) and latency over
/// time on one clock for the whole run (levels one after the other, each
/// marked), one colour per level, and a footnote saying what is drawn.
pub fn render_svg(r: &Report) -> String {
    let (w, h) = (SVG_W, PANEL_H);
    let mut notes = wrap(corrected_note(&r.mode), NOTE_CHARS);
    notes.extend(wrap(&marks_note(r), NOTE_CHARS));
    let height = 2.0 * h + 40.0 + 15.0 * notes.len() as f64;
    let mut out = String::new();
    let _ = writeln!(
        out,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{height}" viewBox="0 0 {w} {height}" font-family="sans-serif" font-size="11">"#
    );
    let _ = writeln!(out, r#"<rect width="100%" height="100%" fill="white"/>"#);
    let _ = writeln!(
        out,
        r#"<text x="{}" y="18" text-anchor="middle" font-size="14">tacsushi-bench {} — {} ({})</text>"#,
        w / 2.0,
        esc(&r.mode),
        esc(&r.server),
        esc(&r.model)
    );
    let names: Vec<String> = r.levels.iter().map(|l| level_label(&r.mode, l.level)).collect();
    // Distinct deadlines (every level of a run has the same one, in practice).
    let mut deadlines: Vec<f64> = r.levels.iter().filter_map(|l| l.deadline_ms).collect();
    deadlines.sort_by(f64::total_cmp);
    deadlines.dedup();

    // Percentile spectrum.
    let top = 30.0;
    let spectra = r.levels.iter().map(|l| &l.spectrum);
    let (_, xmax, ymax) = extent(spectra.clone().flatten());
    let ymax = with_deadlines(ymax, &deadlines);
    let fr = Frame::new(top, w, h, 0.0, xmax.ceil().max(1.0), ymax);
    fr.axes(&mut out, "Latency percentile spectrum (corrected)", "percentile", false);
    for &d in &deadlines {
        fr.deadline(&mut out, d, fr.xmin, fr.xmax);
    }
    for (i, s) in spectra.enumerate() {
        fr.series(&mut out, s, COLOURS[i % COLOURS.len()], 1.5);
    }
    fr.legend(&mut out, &names);

    // Latency over time, on the run's clock.
    let top = 30.0 + h;
    let (dmin, dmax, ymax) = extent(r.levels.iter().flat_map(|l| l.timeline.iter()));
    let ymax = with_deadlines(ymax, &deadlines);
    let spans: Vec<&LevelSpan> = r.levels.iter().filter_map(|l| l.span.as_ref()).collect();
    let (xmin, xmax) = if spans.is_empty() {
        (dmin, dmax)
    } else {
        // The clock starts at the run's first request.
        (0.0, spans.iter().map(|s| s.end).fold(dmax, f64::max))
    };
    let fr = Frame::new(top, w, h, xmin, xmax, ymax);
    for (i, l) in r.levels.iter().enumerate() {
        if let Some(span) = &l.span {
            fr.band(&mut out, span, COLOURS[i % COLOURS.len()], &names[i], r.mode == "concurrency");
        }
    }
    fr.axes(&mut out, "Latency over time (corrected), levels in the order run", "time since the first request (s)", true);
    for (i, l) in r.levels.iter().enumerate() {
        if let Some(d) = l.deadline_ms {
            let (a, b) = l.span.as_ref().map_or((fr.xmin, fr.xmax), |s| (s.start, s.end));
            fr.deadline(&mut out, d, a, b);
        }
        fr.series(&mut out, &l.timeline, COLOURS[i % COLOURS.len()], 0.8);
    }
    fr.legend(&mut out, &names);

    for (i, line) in notes.iter().enumerate() {
        let _ = writeln!(out, r##"<text x="10" y="{}" fill="#333">{}</text>"##, 2.0 * h + 40.0 + 15.0 * i as f64, esc(line));
    }
    out.push_str("</svg>\n");
    out
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// Smallest x, largest x and largest y of the points (0, 1, 0 for none).
fn extent<'a>(pts: impl Iterator<Item = &'a (f64, f64)>) -> (f64, f64, f64) {
    let (mut xmin, mut xmax, mut ymax) = (f64::INFINITY, f64::NEG_INFINITY, 0.0f64);
    for &(x, y) in pts {
        xmin = xmin.min(x);
        xmax = xmax.max(x);
        ymax = ymax.max(y);
    }
    if xmin.is_finite() { (xmin, xmax, ymax) } else { (0.0, 1.0, 0.0) }
}

/// One panel's plotting area and scales.
struct Frame {
    top: f64,
    x0: f64,
    y0: f64,
    pw: f64,
    ph: f64,
    xmin: f64,
    xmax: f64,
    ymax: f64,
}

impl Frame {
    fn new(top: f64, w: f64, h: f64, xmin: f64, xmax: f64, ymax: f64) -> Frame {
        let xmax = if xmax > xmin { xmax } else { xmin + 1.0 };
        let ymax = axis_max(if ymax > 0.0 { ymax * 1.05 } else { 1.0 });
        Frame { top, x0: ML, y0: top + MT, pw: w - ML - MR, ph: h - MT - MB, xmin, xmax, ymax }
    }

    fn sx(&self, x: f64) -> f64 {
        self.x0 + (x - self.xmin) / (self.xmax - self.xmin) * self.pw
    }

    fn sy(&self, y: f64) -> f64 {
        self.y0 + self.ph - y.min(self.ymax) / self.ymax * self.ph
    }

    /// Title, frame, grid, tick labels and axis names. `time_axis`: ticks at
    /// round seconds; else a log "nines" axis (0 %, 90 %, 99 %, ...).
    fn axes(&self, out: &mut String, title: &str, xlabel: &str, time_axis: bool) {
        let (x0, y0, pw, ph) = (self.x0, self.y0, self.pw, self.ph);
        let _ = writeln!(
            out,
            r#"<text x="{}" y="{}" text-anchor="middle" font-size="13">{}</text>"#,
            x0 + pw / 2.0,
            self.top + 18.0,
            esc(title)
        );
        let _ = writeln!(out, r##"<rect x="{x0}" y="{y0}" width="{pw}" height="{ph}" fill="none" stroke="#444"/>"##);
        for i in 0..=5 {
            let y = self.ymax * f64::from(i) / 5.0;
            let _ = writeln!(
                out,
                r##"<line x1="{x0}" x2="{0}" y1="{1}" y2="{1}" stroke="#ddd"/><text x="{2}" y="{3}" text-anchor="end">{4}</text>"##,
                x0 + pw,
                self.sy(y),
                x0 - 5.0,
                self.sy(y) + 4.0,
                tick_label(y, self.ymax / 5.0)
            );
        }
        let ticks: Vec<(f64, String)> = if time_axis {
            let step = nice((self.xmax - self.xmin) / 8.0);
            let mut t = (self.xmin / step).ceil() * step;
            let mut v = Vec::new();
            while t <= self.xmax + step * 1e-6 {
                v.push((t, tick_label(t, step)));
                t += step;
            }
            v
        } else {
            (0..=self.xmax.round() as u32)
                .map(|k| {
                    let label = match k {
                        0 => "0%".to_owned(),
                        1 => "90%".to_owned(),
                        2 => "99%".to_owned(),
                        n => format!("99.{}%", "9".repeat(n as usize - 2)),
                    };
                    (f64::from(k), label)
                })
                .collect()
        };
        for (x, label) in ticks {
            let _ = writeln!(
                out,
                r##"<line x1="{0}" x2="{0}" y1="{y0}" y2="{1}" stroke="#ddd"/><text x="{0}" y="{2}" text-anchor="middle">{label}</text>"##,
                self.sx(x),
                y0 + ph,
                y0 + ph + 15.0
            );
        }
        let _ = writeln!(out, r#"<text x="{}" y="{}" text-anchor="middle">{}</text>"#, x0 + pw / 2.0, y0 + ph + 32.0, esc(xlabel));
        let (lx, ly) = (x0 - 50.0, y0 + ph / 2.0);
        let _ = writeln!(out, r#"<text x="{lx}" y="{ly}" text-anchor="middle" transform="rotate(-90 {lx} {ly})">latency (ms)</text>"#);
    }

    /// A level's band on the time axis: tinted background, a line where it
    /// starts, its name, its warm-up in grey, and (`windows`) the window ends
    /// and the windows in its statistics.
    fn band(&self, out: &mut String, s: &LevelSpan, colour: &str, name: &str, windows: bool) {
        let (y0, ph) = (self.y0, self.ph);
        let (a, b) = (self.sx(s.start), self.sx(s.end.max(s.start)));
        let _ = writeln!(out, r#"<rect x="{a:.1}" y="{y0}" width="{:.1}" height="{ph}" fill="{colour}" fill-opacity="0.07"/>"#, b - a);
        if s.has_warmup() {
            let m = self.sx(s.measured_from.min(s.end));
            let _ = writeln!(out, r##"<rect x="{a:.1}" y="{y0}" width="{:.1}" height="{ph}" fill="#888" fill-opacity="0.25"/>"##, m - a);
            if m - a > 50.0 {
                let _ = writeln!(
                    out,
                    r##"<text x="{:.1}" y="{}" text-anchor="middle" fill="#555" font-size="10">warm-up</text>"##,
                    (a + m) / 2.0,
                    y0 + ph - 6.0
                );
            }
        }
        let _ = writeln!(out, r##"<line x1="{a:.1}" x2="{a:.1}" y1="{y0}" y2="{}" stroke="{colour}" stroke-width="1"/>"##, y0 + ph);
        if windows {
            for &t in &s.windows {
                let x = self.sx(t);
                let _ = writeln!(out, r##"<line x1="{x:.1}" x2="{x:.1}" y1="{y0}" y2="{}" stroke="#555" stroke-width="1"/>"##, y0 + 7.0);
            }
            let (p, q) = (self.sx(s.stats.0), self.sx(s.stats.1));
            let _ = writeln!(out, r#"<rect x="{p:.1}" y="{}" width="{:.1}" height="4" fill="{colour}"/>"#, y0 + 8.0, (q - p).max(1.0));
        }
        // The name, when it fits in the band (the legend has it anyway).
        if b - a >= 6.0 * name.chars().count() as f64 + 6.0 {
            let _ = writeln!(out, r#"<text x="{:.1}" y="{}" fill="{colour}" font-size="11">{}</text>"#, a + 4.0, y0 + 24.0, esc(name));
        }
    }

    /// A dashed horizontal line at `ms` from x `a` to `b`, labelled; one
    /// above the scale is drawn along the top edge, its label saying so.
    fn deadline(&self, out: &mut String, ms: f64, a: f64, b: f64) {
        let above = ms > self.ymax;
        let (p, q) = (self.sx(a), self.sx(b));
        let (y, label) = if above {
            (self.y0 + 1.0, format!("deadline {} ms, above the scale \u{25b2}", fmt_ms(ms)))
        } else {
            (self.sy(ms), format!("deadline {} ms", fmt_ms(ms)))
        };
        let _ = writeln!(
            out,
            r##"<line x1="{p:.1}" x2="{q:.1}" y1="{y:.1}" y2="{y:.1}" stroke="#000" stroke-width="1.2" stroke-dasharray="6,4"/><text x="{:.1}" y="{:.1}" text-anchor="end" font-size="10">{}</text>"##,
            q - 3.0,
            if above { y + 36.0 } else { y - 4.0 },
            esc(&label)
        );
    }

    fn series(&self, out: &mut String, s: &[(f64, f64)], colour: &str, width: f64) {
        if s.is_empty() {
            return;
        }
        let mut d = String::new();
        for &(x, y) in s {
            let _ = write!(d, "{:.1},{:.1} ", self.sx(x), self.sy(y));
        }
        let _ = writeln!(
            out,
            r#"<polyline fill="none" stroke="{colour}" stroke-width="{width}" stroke-opacity="0.85" points="{}"/>"#,
            d.trim_end()
        );
    }

    fn legend(&self, out: &mut String, names: &[String]) {
        for (i, name) in names.iter().enumerate() {
            let c = COLOURS[i % COLOURS.len()];
            let ly = self.y0 + 10.0 + 16.0 * i as f64;
            let _ = writeln!(
                out,
                r#"<line x1="{0}" x2="{1}" y1="{ly}" y2="{ly}" stroke="{c}" stroke-width="2"/><text x="{2}" y="{3}">{4}</text>"#,
                self.x0 + self.pw + 10.0,
                self.x0 + self.pw + 30.0,
                self.x0 + self.pw + 35.0,
                ly + 4.0,
                esc(name)
            );
        }
    }
}

/// A deadline more than this many times the largest latency plotted is
/// marked at the top edge instead of squashing the latencies to the bottom.
const DEADLINE_SCALE: f64 = 4.0;

/// The largest y to scale to: the data's, and the deadlines within
/// [`DEADLINE_SCALE`] times it.
fn with_deadlines(ymax: f64, deadlines: &[f64]) -> f64 {
    deadlines.iter().copied().filter(|&d| ymax <= 0.0 || d <= DEADLINE_SCALE * ymax).fold(ymax, f64::max)
}

/// `v` with as many decimals as the tick `step` needs (at most 6).
fn tick_label(v: f64, step: f64) -> String {
    let decimals = (0..6).find(|&d| {
        let scaled = step.abs() * 10f64.powi(d);
        (scaled - scaled.round()).abs() < 1e-6 * scaled.max(1.0)
    });
    let decimals = decimals.unwrap_or(6) as usize;
    format!("{v:.decimals$}")
}

/// Milliseconds with at most two decimals, trailing zeros dropped.
fn fmt_ms(v: f64) -> String {
    let s = format!("{v:.2}");
    s.trim_end_matches('0').trim_end_matches('.').to_owned()
}

/// The top of a latency axis: `v` rounded up to 1, 1.5, 2, 2.5, 3, 4, 5, 6
/// or 8 times a power of ten, so that each fifth of it is a round number.
fn axis_max(v: f64) -> f64 {
    let p = 10f64.powf(v.log10().floor());
    for m in [1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0] {
        if v <= m * p * (1.0 + 1e-9) {
            return m * p;
        }
    }
    10.0 * p
}

/// Rounds up to 1, 2 or 5 times a power of ten.
fn nice(v: f64) -> f64 {
    let p = 10f64.powf(v.log10().floor());
    for m in [1.0, 2.0, 5.0, 10.0] {
        if v <= m * p {
            return m * p;
        }
    }
    10.0 * p
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axis_helpers() {
        assert_eq!(axis_max(23.1), 25.0);
        assert_eq!(axis_max(0.9), 1.0);
        assert_eq!(axis_max(5.5), 6.0);
        assert_eq!(tick_label(2.4, 1.2), "2.4");
        assert_eq!(tick_label(10.0, 5.0), "10");
        assert_eq!(tick_label(0.6, 0.3), "0.6");
        assert_eq!(fmt_ms(550.0), "550");
        assert_eq!(fmt_ms(45.5), "45.5");
        // A far deadline does not set the scale; a near one does.
        assert_eq!(with_deadlines(6.0, &[550.0]), 6.0);
        assert_eq!(with_deadlines(6.0, &[20.0]), 20.0);
        let lines = wrap("aaa bbb ccc", 7);
        assert_eq!(lines, ["aaa bbb", "ccc"]);
    }
}
