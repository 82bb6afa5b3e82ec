//! `tacsushi-bench` load modes (the `tacsushi_client::bench` library) against
//! a real server with the `tiny` package on 127.0.0.1:0. Each run is bounded
//! (about a second).

use tacsushi_client::bench::{self, EXIT_OK, EXIT_THRESHOLD, RunOutcome};
use tacsushi_client::PolicyConnection;
use tacsushi_model::WorkerConfig;
use tacsushi_tests::serve_and_connect;

fn workers() -> WorkerConfig {
    WorkerConfig { workers: 1, max_batch: 8, queue_capacity: 64 }
}

async fn run(conn: &PolicyConnection, args: &[&str]) -> RunOutcome {
    let mut all: Vec<&str> = args.to_vec();
    all.push("--quiet");
    let cmd = bench::parse_command(&all).unwrap_or_else(|e| panic!("parse {args:?}: {e}"));
    bench::execute(conn, &cmd).await.unwrap_or_else(|e| panic!("{args:?}: {e:#}"))
}

fn no_errors(o: &RunOutcome) {
    for l in &o.report.levels {
        assert_eq!(l.errors, 0, "level {}: {:?}", l.level, l.error_messages);
        assert_eq!(l.shed, 0, "level {}", l.level);
        assert_eq!(l.requests, l.ok + l.misses + l.shed + l.errors);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn rate_mode_sends_the_scheduled_count() {
    let (_server, conn) = serve_and_connect("tiny", workers()).await;
    // 40 req/s: intended sends every 25 ms exactly; 0.2 s warm-up = 8, 1 s measured = 40.
    let o = run(&conn, &["rate", "--rate", "40", "--duration", "1s", "--warmup", "200ms", "--timeout", "5s"]).await;
    no_errors(&o);
    assert_eq!(o.exit_code, EXIT_OK);
    assert_eq!(o.report.mode, "rate");
    assert_eq!(o.report.model, "tacsushi-reference-tiny");
    assert_eq!(o.report.warmup.requests, 8);
    let l = &o.report.levels[0];
    assert_eq!((l.level, l.requests, l.ok), (40.0, 40, 40));
    let c = l.latency_ms.corrected.expect("corrected percentiles");
    let u = l.latency_ms.uncorrected.expect("uncorrected percentiles");
    assert!(c.p50 <= c.p90 && c.p90 <= c.p99 && c.p99 <= c.p999 && c.p999 <= c.max, "{c:?}");
    assert!(c.p50 >= u.p50 - 0.01, "corrected {c:?} uncorrected {u:?}");
    let s = l.server_us.expect("server stage medians");
    assert!(s.total > 0 && s.batch_size >= 1, "{s:?}");

    // The JSON carries the documented fields.
    let json = serde_json::to_value(&o.report).unwrap();
    assert_eq!(json["schema_version"], 1);
    assert_eq!(json["levels"][0]["requests"], 40);
    for key in ["p50", "p90", "p99", "p999", "max"] {
        assert!(json["levels"][0]["latency_ms"]["corrected"][key].is_number(), "{key}");
        assert!(json["levels"][0]["latency_ms"]["uncorrected"][key].is_number(), "{key}");
    }
    assert!(json["levels"][0]["server_us"]["queue"].is_number());
    assert_eq!(json["verdict"], "ok");

    // Poisson arrivals run too.
    let o = run(&conn, &["rate", "--rate", "50", "--arrivals", "poisson", "--duration", "500ms", "--warmup", "0s"]).await;
    no_errors(&o);
    assert!(o.report.levels[0].requests > 5);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_saturated_server_shows_corrected_latency_above_uncorrected() {
    let (_server, conn) = serve_and_connect("tiny", workers()).await;
    // One request in flight at most, scheduled far faster than the server
    // answers: the sends queue up behind each other. A closed-loop tool would
    // report the (small) service time; the corrected latency shows the backlog.
    let o = run(
        &conn,
        &["rate", "--rate", "2000", "--max-in-flight", "1", "--duration", "300ms", "--warmup", "0s", "--timeout", "5s"],
    )
    .await;
    no_errors(&o);
    let l = &o.report.levels[0];
    assert_eq!(l.requests, 600);
    let (c, u) = (l.latency_ms.corrected.unwrap(), l.latency_ms.uncorrected.unwrap());
    assert!(c.p50 > 5.0 * u.p50, "corrected {c:?} vs uncorrected {u:?}");
    assert!(c.max > u.max, "corrected {c:?} vs uncorrected {u:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn concurrency_mode_sweeps_levels_in_windows() {
    let (_server, conn) = serve_and_connect("tiny", workers()).await;
    let o = run(
        &conn,
        &["concurrency", "--levels", "1,2", "--window", "250ms", "--max-windows", "3", "--warmup", "100ms"],
    )
    .await;
    no_errors(&o);
    assert_eq!(o.exit_code, EXIT_OK);
    let levels: Vec<f64> = o.report.levels.iter().map(|l| l.level).collect();
    assert_eq!(levels, [1.0, 2.0]);
    for l in &o.report.levels {
        let w = l.windows.unwrap();
        assert!((2..=3).contains(&w), "windows {w}");
        assert!(l.stable.is_some());
        assert!(l.ok > 0 && l.throughput_rps > 0.0);
        assert_eq!(l.misses, 0);
    }
    assert!(o.report.warmup.requests > 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn robot_mode_measures_chunks_on_sessions() {
    let (_server, conn) = serve_and_connect("tiny", workers()).await;
    // 20 ms steps, 12 executed: a chunk every 240 ms per robot.
    let o = run(
        &conn,
        &[
            "robot", "--robots", "2", "--duration", "1s", "--warmup", "250ms", "--step-period", "20ms",
            "--mode", "async", "--phases", "aligned", "--timeout", "5s",
        ],
    )
    .await;
    no_errors(&o);
    let l = &o.report.levels[0];
    let r = l.robot.as_ref().unwrap();
    assert_eq!((r.robots, r.exec_steps, r.horizon, r.mode.as_str()), (2, 12, 16, "async"));
    // 1 s / 240 ms per chunk: 4 or 5 chunks per robot.
    assert!((6..=12).contains(&r.chunks), "{r:?}");
    assert_eq!(l.requests, r.chunks);
    assert_eq!(l.misses, r.deadline_misses);
    assert!(r.samples_sent >= 2 * 100, "{r:?}");
    assert!(r.stall_fraction >= 0.0 && r.stall_fraction <= 1.0);
    assert!(r.delay_steps.max >= 1.0);
    let json = serde_json::to_value(&o.report).unwrap();
    for key in ["miss_rate", "slack_ms", "stall_fraction", "longest_miss_streak", "delay_steps"] {
        assert!(!json["levels"][0]["robot"][key].is_null(), "{key}");
    }

    // Sync mode with a generous deadline: counts add up, random phases.
    let o = run(
        &conn,
        &[
            "robot", "--robots", "1,2", "--duration", "600ms", "--warmup", "100ms", "--step-period", "10ms",
            "--mode", "sync", "--sync-deadline", "2s",
        ],
    )
    .await;
    no_errors(&o);
    assert_eq!(o.report.levels.len(), 2);
    for l in &o.report.levels {
        let r = l.robot.as_ref().unwrap();
        assert!(r.chunks > 0, "{r:?}");
        assert_eq!(r.mode, "sync");
        assert!(r.stall_fraction > 0.0, "a sync robot waits for every chunk: {r:?}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn thresholds_set_the_exit_code_and_files_are_written() {
    let (_server, conn) = serve_and_connect("tiny", workers()).await;
    let dir = tempfile::tempdir().unwrap();
    let plot = dir.path().join("latency.svg");
    let csv = dir.path().join("levels.csv");
    let (plot_s, csv_s) = (plot.to_str().unwrap(), csv.to_str().unwrap());
    let o = run(
        &conn,
        &[
            "rate", "--rate", "50,100", "--duration", "300ms", "--warmup", "0s", "--fail-if", "p50<1us",
            "--fail-if", "error-rate<=0", "--plot", plot_s, "--csv", csv_s,
        ],
    )
    .await;
    no_errors(&o);
    assert_eq!(o.exit_code, EXIT_THRESHOLD);
    assert_eq!(o.report.verdict, "failed");
    assert_eq!(o.report.thresholds.len(), 2);
    assert!(!o.report.thresholds[0].ok);
    assert!(o.report.thresholds[1].ok);

    let svg = std::fs::read_to_string(&plot).unwrap();
    assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"), "{svg:.200}");
    assert!(svg.matches("<polyline").count() >= 4, "two panels x two levels");
    let csv = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(csv.lines().count(), 3, "{csv}");

    let o = run(&conn, &["rate", "--rate", "50", "--duration", "200ms", "--warmup", "0s", "--fail-if", "p99<10s"]).await;
    assert_eq!(o.exit_code, EXIT_OK);
    assert_eq!(o.report.verdict, "ok");

    // Usage errors come from clap.
    assert!(bench::parse_command(["rate"]).is_err(), "--rate is required");
    assert!(bench::parse_command(["rate", "--rate", "5", "--fail-if", "p99<<3"]).is_err());
}

#[test]
fn inproc_mode_runs_the_pipeline_without_a_server() {
    let dir = tacsushi_tests::package_dir("tiny");
    let lib = tacsushi_tests::ort_library();
    let cmd = bench::parse_command([
        "inproc",
        "--model-dir",
        dir.to_str().unwrap(),
        "--ort-lib",
        lib.to_str().unwrap(),
        "--duration",
        "300ms",
        "--warmup",
        "100ms",
        "--quiet",
    ])
    .unwrap();
    let bench::LoadCommand::Inproc(args) = &cmd else { panic!("not inproc: {cmd:?}") };
    let o = bench::execute_inproc(args).unwrap();
    no_errors(&o);
    assert_eq!(o.report.mode, "inproc");
    assert_eq!(o.report.model, "tacsushi-reference-tiny");
    let l = &o.report.levels[0];
    assert!(l.ok > 10, "{l:?}");
    assert!(l.server_us.unwrap().total > 0);
    assert!(o.report.warmup.requests > 0);
}
