//! The human summary table and the CSV.

use super::*;

fn f(p: Option<f64>) -> String {
    p.map_or_else(|| "-".to_owned(), |v| format!("{v:.2}"))
}

/// The human summary table.
pub fn render_human(r: &Report) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "{} against {} ({})", r.mode, r.server, r.model);
    let _ = writeln!(out, "warm-up: {} requests in {:.2} s (excluded)", r.warmup.requests, r.warmup.seconds);
    let _ = writeln!(
        out,
        "{:>8} {:>7} {:>7} {:>5} {:>5} {:>5} {:>9} | {:^44} | {:^17} | server median us",
        "", "", "", "", "", "", "", "corrected latency ms", "uncorrected ms",
    );
    let _ = writeln!(
        out,
        "{:>8} {:>7} {:>7} {:>5} {:>5} {:>5} {:>9} | {:>8} {:>8} {:>8} {:>8} {:>8} | {:>8} {:>8} | {:>7} {:>7} {:>7} {:>7} {:>5}",
        "level",
        "reqs",
        "ok",
        "miss",
        "shed",
        "err",
        "ok/s",
        "p50",
        "p90",
        "p99",
        "p99.9",
        "max",
        "p50",
        "p99",
        "queue",
        "total",
        "receive",
        "outside",
        "batch"
    );
    for l in &r.levels {
        let c = l.latency_ms.corrected;
        let u = l.latency_ms.uncorrected;
        let (q, t, rx, o, b) = l.server_us.map_or_else(
            || ("-".to_owned(), "-".to_owned(), "-".to_owned(), "-".to_owned(), "-".to_owned()),
            |s| (s.queue.to_string(), s.total.to_string(), s.receive.to_string(), s.outside.to_string(), s.batch_size.to_string()),
        );
        let _ = writeln!(
            out,
            "{:>8} {:>7} {:>7} {:>5} {:>5} {:>5} {:>9.1} | {:>8} {:>8} {:>8} {:>8} {:>8} | {:>8} {:>8} | {:>7} {:>7} {:>7} {:>7} {:>5}",
            trim_level(l.level),
            l.outcomes.requests,
            l.outcomes.ok,
            l.outcomes.misses,
            l.outcomes.shed,
            l.outcomes.errors,
            l.throughput_rps,
            f(c.map(|p| p.p50)),
            f(c.map(|p| p.p90)),
            f(c.map(|p| p.p99)),
            f(c.map(|p| p.p999)),
            f(c.map(|p| p.max)),
            f(u.map(|p| p.p50)),
            f(u.map(|p| p.p99)),
            q,
            t,
            rx,
            o,
            b,
        );
        if let (Some(w), Some(s)) = (l.windows, l.stable) {
            let _ = writeln!(out, "{:>8}   {w} windows, {}", "", if s { "stable" } else { "NOT stable (cap reached)" });
        }
        if l.outcomes.backoffs > 0 {
            let o = &l.outcomes;
            let _ = writeln!(
                out,
                "{:>8}   backed off {} times after a shed ({} on the server's hint), {:.1} ms in all ({:.1} ms per client-second)",
                "",
                o.backoffs,
                o.backoffs_hinted,
                o.backoff_ms,
                o.backoff_ms / (l.seconds * l.level.max(1.0)),
            );
        }
        if let Some(rb) = &l.robot {
            let _ = writeln!(
                out,
                "{:>8}   robot {}: {} chunks, {} late (miss rate {:.4}), slack p50 {:.1} ms p1 {:.1} ms min {:.1} ms, stall {:.4}, longest miss streak {}, delay steps p50 {:.0} p99 {:.0} max {:.0}, samples {} sent {} dropped",
                "",
                rb.mode,
                rb.chunks,
                rb.deadline_misses,
                rb.miss_rate,
                rb.slack_ms.p50,
                rb.slack_ms.p1,
                rb.slack_ms.min,
                rb.stall_fraction,
                rb.longest_miss_streak,
                rb.delay_steps.p50,
                rb.delay_steps.p99,
                rb.delay_steps.max,
                rb.samples_sent,
                rb.samples_dropped
            );
            let t = &rb.transitions;
            let _ = writeln!(
                out,
                "{:>8}   transitions over {} boundaries: jump rad p50 {:.4} p99 {:.4}, velocity cosine p50 {:.2} p99 {:.2}, intra-chunk accel rad/step² p50 {:.4} p99 {:.4}",
                "",
                t.boundary_jump_rad.count,
                t.boundary_jump_rad.p50,
                t.boundary_jump_rad.p99,
                t.boundary_velocity_cosine.p50,
                t.boundary_velocity_cosine.p99,
                t.intra_chunk_accel_rad.p50,
                t.intra_chunk_accel_rad.p99
            );
        }
        for (msg, n) in &l.outcomes.error_messages {
            let _ = writeln!(out, "{:>8}   {n} x {msg}", "");
        }
    }
    if let Some(fl) = &r.floor {
        let _ = writeln!(
            out,
            "in-process floor: {} calls in {} run(s), p50 {} ms, p99 {} ms{}",
            fl.requests,
            fl.slices,
            f(fl.latency_ms.map(|p| p.p50)),
            f(fl.latency_ms.map(|p| p.p99)),
            fl.stages_us.map_or_else(String::new, |s| format!(" (median us: preprocess {}, backbone {})", s.preprocess, s.backbone))
        );
        for (i, l) in r.levels.iter().enumerate() {
            let _ = writeln!(
                out,
                "  level {:>6}: serving overhead p50 x{} ({} ms)  p99 x{}",
                trim_level(l.level),
                f(fl.overhead_p50.get(i).copied().flatten()),
                fl.overhead_p50_ms.get(i).copied().flatten().map_or_else(|| "-".to_owned(), |v| format!("{v:+.3}")),
                f(fl.overhead_p99.get(i).copied().flatten())
            );
        }
    }
    for t in &r.thresholds {
        let note = t.note.as_deref().map_or_else(String::new, |n| format!(", {n}"));
        let _ = writeln!(out, "threshold {:<24} {} (worst {}{note})", t.expr, if t.ok { "ok" } else { "VIOLATED" }, f(t.worst));
    }
    let _ = writeln!(out, "verdict: {}", r.verdict);
    out
}

/// CSV: a header and one row per level.
pub fn render_csv(r: &Report) -> String {
    let mut out = String::from(
        "mode,level,requests,ok,misses,shed,errors,seconds,throughput_rps,\
c_p50_ms,c_p90_ms,c_p99_ms,c_p999_ms,c_max_ms,u_p50_ms,u_p90_ms,u_p99_ms,u_p999_ms,u_max_ms,\
srv_queue_us,srv_total_us,srv_batch,robot_miss_rate,robot_stall_fraction,robot_longest_streak\n",
    );
    let e = |v: Option<f64>| v.map_or_else(String::new, |v| format!("{v:.3}"));
    for l in &r.levels {
        let c = l.latency_ms.corrected;
        let u = l.latency_ms.uncorrected;
        let pc = |g: fn(&Percentiles) -> f64| e(c.as_ref().map(g));
        let pu = |g: fn(&Percentiles) -> f64| e(u.as_ref().map(g));
        let _ = writeln!(
            out,
            "{},{},{},{},{},{},{},{:.3},{:.3},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            r.mode,
            l.level,
            l.outcomes.requests,
            l.outcomes.ok,
            l.outcomes.misses,
            l.outcomes.shed,
            l.outcomes.errors,
            l.seconds,
            l.throughput_rps,
            pc(|p| p.p50),
            pc(|p| p.p90),
            pc(|p| p.p99),
            pc(|p| p.p999),
            pc(|p| p.max),
            pu(|p| p.p50),
            pu(|p| p.p90),
            pu(|p| p.p99),
            pu(|p| p.p999),
            pu(|p| p.max),
            l.server_us.map_or_else(String::new, |s| s.queue.to_string()),
            l.server_us.map_or_else(String::new, |s| s.total.to_string()),
            l.server_us.map_or_else(String::new, |s| s.batch_size.to_string()),
            e(l.robot.as_ref().map(|r| r.miss_rate)),
            e(l.robot.as_ref().map(|r| r.stall_fraction)),
            l.robot.as_ref().map_or_else(String::new, |r| r.longest_miss_streak.to_string()),
        );
    }
    out
}
