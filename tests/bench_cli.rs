//! `tacsushi-bench` load modes (the `tacsushi_bench` library) against
//! a real server with the `tiny` package on 127.0.0.1:0 (the `tiny-slow` test
//! package for a stalled server), with synthetic payloads or replayed from a
//! rollout the executor recorded. Each run is bounded (a few seconds at most).

use std::time::Duration;

use tacsushi_bench::{self as bench, EXIT_OK, EXIT_THRESHOLD, RunOutcome};
use tacsushi_client::PolicyConnection;
use tacsushi_model::WorkerConfig;
use tacsushi_tests::{fastest_predict, serve_and_connect};

fn workers() -> WorkerConfig {
    WorkerConfig { workers: 1, max_batch: 8, queue_capacity: 64, ..WorkerConfig::default() }
}

async fn run(conn: &PolicyConnection, args: &[&str]) -> RunOutcome {
    let mut all: Vec<&str> = args.to_vec();
    all.push("--quiet");
    let cmd = bench::parse_command(&all).unwrap_or_else(|e| panic!("parse {args:?}: {e}"));
    bench::execute(conn, &cmd).await.unwrap_or_else(|e| panic!("{args:?}: {e:#}"))
}

/// The fastest of `n` Predict calls made one at a time on `conn`: the
/// client's round trip, and the server's pipeline time for the observation
/// (preprocessing and the four graphs). A test that must load the server
/// beyond what it can serve asks for a multiple of what these allow on this
/// machine, never for a constant rate: the same package serves several times
/// faster or slower elsewhere (`tiny-slow` took 18 ms a chunk on one host,
/// 30-50 ms on another). The fastest call bounds what the server can do, as
/// load on the host only adds time.
async fn probe(conn: &PolicyConnection, n: u64) -> (Duration, Duration) {
    let payload = tacsushi_client::PayloadGenerator::new(conn.spec().await.unwrap(), 11);
    fastest_predict(conn, (0..n).map(|step| payload.observation(step, 4))).await
}

/// `--rate` and `--duration` for exactly `n` constant-rate sends at `rate`
/// per second, rounded up to a whole rate: the `n`-th send is due half a gap
/// before the end, so float rounding of the gaps cannot add or drop one.
fn rate_for(rate: f64, n: u32) -> (f64, String, String) {
    let rate = rate.ceil().clamp(1.0, bench::RATE_MAX);
    let us = ((f64::from(n) - 0.5) / rate * 1e6).round();
    (rate, format!("{rate}"), format!("{us}us"))
}

fn no_errors(o: &RunOutcome) {
    for l in &o.report.levels {
        assert_eq!(l.outcomes.errors, 0, "level {}: {:?}", l.level, l.outcomes.error_messages);
        assert_eq!(l.outcomes.shed, 0, "level {}", l.level);
        assert_eq!(l.outcomes.requests, l.outcomes.ok + l.outcomes.misses + l.outcomes.shed + l.outcomes.errors);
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
    assert_eq!((l.level, l.outcomes.requests, l.outcomes.ok), (40.0, 40, 40));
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
    assert!(o.report.levels[0].outcomes.requests > 5);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_saturated_server_shows_corrected_latency_above_uncorrected() {
    let (_server, conn) = serve_and_connect("tiny", workers()).await;
    // One request in flight at most, scheduled far faster than the server
    // answers: the sends queue up behind each other. A closed-loop tool would
    // report the (small) service time; the corrected latency shows the backlog.
    // "Far faster": 10x what the fastest round trip measured here allows (at
    // most one in flight, and no call takes less), so the backlog grows on
    // any machine, even if the probe ran slow beside other tests.
    let (trip, _) = probe(&conn, 5).await;
    let (rate, rate_s, duration) = rate_for(10.0 / trip.as_secs_f64(), 600);
    eprintln!("fastest round trip {trip:?}: {rate_s}/s for {duration}");
    let o = run(&conn, &["rate", "--rate", &rate_s, "--max-in-flight", "1", "--duration", &duration, "--warmup", "0s", "--timeout", "30s"])
        .await;
    no_errors(&o);
    let l = &o.report.levels[0];
    assert_eq!((l.level, l.outcomes.requests), (rate, 600), "fastest round trip {trip:?}");
    let (c, u) = (l.latency_ms.corrected.unwrap(), l.latency_ms.uncorrected.unwrap());
    assert!(c.p50 > 5.0 * u.p50, "corrected {c:?} vs uncorrected {u:?} at {rate}/s, fastest round trip {trip:?}");
    assert!(c.max > u.max, "corrected {c:?} vs uncorrected {u:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn concurrency_mode_sweeps_levels_in_windows() {
    let (_server, conn) = serve_and_connect("tiny", workers()).await;
    let o = run(&conn, &["concurrency", "--levels", "1,2", "--window", "250ms", "--max-windows", "3", "--warmup", "100ms"]).await;
    no_errors(&o);
    assert_eq!(o.exit_code, EXIT_OK);
    let levels: Vec<f64> = o.report.levels.iter().map(|l| l.level).collect();
    assert_eq!(levels, [1.0, 2.0]);
    for l in &o.report.levels {
        // Stable: two successive windows agreed, at or before the cap; not
        // stable: the level ran into the cap of 3.
        let w = l.windows.unwrap();
        match l.stable {
            Some(true) => assert!((2..=3).contains(&w), "stable after {w} windows"),
            Some(false) => assert_eq!(w, 3, "unstable level stopped before --max-windows"),
            None => panic!("a concurrency level reports whether it was stable"),
        }
        assert!(l.outcomes.ok > 0 && l.throughput_rps > 0.0);
        assert_eq!(l.outcomes.misses, 0);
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
            "robot",
            "--robots",
            "2",
            "--duration",
            "1s",
            "--warmup",
            "250ms",
            "--step-period",
            "20ms",
            "--mode",
            "async",
            "--phases",
            "aligned",
            "--timeout",
            "5s",
        ],
    )
    .await;
    no_errors(&o);
    let l = &o.report.levels[0];
    let r = l.robot.as_ref().unwrap();
    assert_eq!((r.robots, r.exec_steps, r.horizon, r.mode.as_str()), (2, 12, 16, "async"));
    // 1 s / 240 ms per chunk: 4 or 5 chunks per robot.
    assert!((6..=12).contains(&r.chunks), "{r:?}");
    assert_eq!(l.outcomes.requests, r.chunks);
    assert_eq!(l.outcomes.misses, r.deadline_misses);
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
            "robot",
            "--robots",
            "1,2",
            "--duration",
            "600ms",
            "--warmup",
            "100ms",
            "--step-period",
            "10ms",
            "--mode",
            "sync",
            "--sync-deadline",
            "2s",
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
            "rate",
            "--rate",
            "50,100",
            "--duration",
            "300ms",
            "--warmup",
            "0s",
            "--fail-if",
            "p50<1us",
            "--fail-if",
            "error-rate<=0",
            "--plot",
            plot_s,
            "--csv",
            csv_s,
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

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn unwritable_output_files_are_refused_before_the_load_starts() {
    // A 60 s load would find out only at its end; the check comes first.
    let (_server, conn) = serve_and_connect("tiny", workers()).await;
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("absent");
    for (flag, file) in [("--plot", "x.svg"), ("--csv", "x.csv")] {
        let path = missing.join(file);
        let args = ["rate", "--rate", "5", "--duration", "60s", "--warmup", "0s", "--quiet", flag, path.to_str().unwrap()];
        let cmd = bench::parse_command(args).unwrap();
        let started = std::time::Instant::now();
        let err = format!("{:#}", bench::execute(&conn, &cmd).await.unwrap_err());
        assert!(started.elapsed() < std::time::Duration::from_secs(5), "{flag}: refused only after {:?}", started.elapsed());
        assert!(err.starts_with(&format!("{flag} {}: cannot be written", path.display())), "{err}");
        assert_eq!(err.matches("No such file").count(), 1, "one line, the cause once: {err}");
    }
    assert!(!missing.exists());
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
        // One ONNX Runtime environment per process: the test servers' thread setting.
        "--threads",
        "1",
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
    // One run after the other for the 300 ms: at least as many as fit at the
    // slowest run's pace (half that, for the loop's own work between runs),
    // and more than one; not a constant count, which a slow machine misses.
    let slowest_ms = l.latency_ms.corrected.expect("inproc latency").max;
    assert!(l.outcomes.ok >= 2 && l.outcomes.ok as f64 >= (300.0 / slowest_ms / 2.0).floor(), "slowest run {slowest_ms} ms: {l:?}");
    assert!(l.server_us.unwrap().total > 0);
    assert!(o.report.warmup.requests > 0);
}

/// Issue #11 item 12: `inproc` and `--floor` run with the server's intra-op
/// threads by default (one per core), so the floor is not a slower,
/// one-thread pipeline compared with a served call that uses every core.
#[test]
fn inproc_and_the_floor_default_to_the_servers_intra_op_threads() {
    let server = tacsushi_model::RuntimeConfig::default().intra_threads;
    assert_eq!(server, 0, "the server's default: one per core");
    let cmd = bench::parse_command(["inproc", "--model-dir", "models/generated/tiny"]).unwrap();
    let bench::LoadCommand::Inproc(inproc) = &cmd else { panic!("not inproc: {cmd:?}") };
    assert_eq!(inproc.threads, server, "inproc --threads");
    let cmd = bench::parse_command(["concurrency", "--floor", "models/generated/tiny"]).unwrap();
    let bench::LoadCommand::Concurrency(c) = &cmd else { panic!("not concurrency: {cmd:?}") };
    assert_eq!(c.common.floor_threads, server, "--floor-threads");
}

/// `--floor` runs the in-process pipeline off the runtime's thread, so it
/// works on the one-thread runtime the bench uses by default (a current-thread
/// test runtime here, where `block_in_place` would panic), and the report
/// gives the overhead as the served p50 less the floor's. With `concurrency`
/// the floor runs once before each served window and once after the last.
#[tokio::test]
async fn the_floor_runs_beside_a_one_thread_client() {
    let (server, conn) = serve_and_connect("tiny", workers()).await;
    let dir = tacsushi_tests::package_dir("tiny");
    let args = ["concurrency", "--levels", "1", "--window", "200ms", "--max-windows", "2", "--warmup", "0s"];
    // One ONNX Runtime environment per process: the test servers' thread setting.
    let floor = ["--floor", dir.to_str().unwrap(), "--floor-threads", "1", "--floor-duration", "200ms"];
    let o = run(&conn, &[&args[..], &floor[..]].concat()).await;
    no_errors(&o);
    let fl = o.report.floor.as_ref().expect("a floor in the report");
    let served = o.report.levels[0].latency_ms.corrected.expect("served latency").p50;
    let inproc = fl.latency_ms.expect("floor latency").p50;
    assert!(fl.requests > 0 && inproc > 0.0, "{fl:?}");
    let overhead = fl.overhead_p50_ms[0].expect("overhead of level 1");
    assert!((overhead - (served - inproc)).abs() < 1e-9, "{overhead} vs {served} - {inproc}");
    let windows = o.report.levels[0].windows.expect("windows of level 1");
    assert_eq!(fl.slices, windows + 1, "a floor slice before each of the {windows} window(s) and after the last");
    assert!(fl.stages_us.is_some_and(|s| s.backbone > 0 && s.queue == 0), "{fl:?}");
    server.stop().await.unwrap();
}

// ---- a deliberately slow server (the `tiny-slow` test package) ------------

/// One worker, batches of at most 2: `tiny-slow` then serves one chunk per
/// run time (about 20 chunks/s on one host, 55 on another).
fn slow_workers() -> WorkerConfig {
    WorkerConfig { workers: 1, max_batch: 2, queue_capacity: 64, ..WorkerConfig::default() }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_stalled_server_shows_corrected_latency_above_uncorrected() {
    // tiny-slow: tens of ms per chunk, batch cost linear in the batch size.
    let (_server, conn) = serve_and_connect("tiny-slow", slow_workers()).await;
    // What it can serve here: one worker, the cost linear in the batch, so
    // at most one chunk per fastest single run, however many are in flight.
    // Ask for 4x that (a constant 50/s was kept up with on a host where a
    // chunk took 18 ms; 4x, not just over 1x, as a probe beside other tests
    // can run slow), 50 requests, at most 2 in flight: the server falls
    // behind, so sends wait for it. The uncorrected latency (from the actual
    // send) stays near the service time; the corrected one (from the intended
    // send) grows with the backlog, as a robot's control loop would see it.
    let (_, compute) = probe(&conn, 5).await;
    let (rate, rate_s, duration) = rate_for(4.0 / compute.as_secs_f64(), 50);
    eprintln!("fastest chunk {compute:?}: {rate_s}/s for {duration}");
    let o = run(&conn, &["rate", "--rate", &rate_s, "--max-in-flight", "2", "--duration", &duration, "--warmup", "0s", "--timeout", "30s"])
        .await;
    no_errors(&o);
    assert_eq!(o.report.model, "tacsushi-reference-tiny-slow");
    let l = &o.report.levels[0];
    assert_eq!((l.level, l.outcomes.requests, l.outcomes.ok, l.outcomes.misses), (rate, 50, 50, 0));
    assert!(
        l.throughput_rps < 0.9 * rate,
        "the slow package should not keep up with {rate}/s (4x one chunk per {compute:?}, its fastest here): {l:?}"
    );
    let s = l.server_us.expect("server stage medians");
    assert!(s.backbone > 5_000, "the backbone is the slow stage: {s:?}");
    let (c, u) = (l.latency_ms.corrected.unwrap(), l.latency_ms.uncorrected.unwrap());
    assert!(c.p50 > 3.0 * u.p50, "corrected {c:?} vs uncorrected {u:?}");
    assert!(c.p90 > u.p90 && c.p99 > u.p99 && c.max > u.max, "corrected {c:?} vs uncorrected {u:?}");
    let json = serde_json::to_value(&o.report).unwrap();
    let lat = &json["levels"][0]["latency_ms"];
    for key in ["p50", "p90", "p99", "p999", "max"] {
        let (c, u) = (lat["corrected"][key].as_f64().unwrap(), lat["uncorrected"][key].as_f64().unwrap());
        assert!(c > u, "{key}: corrected {c} <= uncorrected {u}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_slow_test_package_answers_exactly_like_tiny() {
    let one = WorkerConfig { workers: 1, max_batch: 1, queue_capacity: 64, ..WorkerConfig::default() };
    let (_tiny, tiny) = serve_and_connect("tiny", one).await;
    let (_slow, slow) = serve_and_connect("tiny-slow", one).await;
    let (a, b) = (tiny.spec().await.unwrap(), slow.spec().await.unwrap());
    assert_eq!(
        (a.cameras.clone(), a.tactile.clone(), a.joint_names.clone()),
        (b.cameras.clone(), b.tactile.clone(), b.joint_names.clone())
    );
    assert_ne!(a.model_hash, b.model_hash);
    let payload = tacsushi_client::PayloadGenerator::new(a, 3);
    // The fastest backbone of each over three steps: one run preempted on a
    // busy host only adds time, and must not decide the ratio.
    let (mut fastest_tiny, mut fastest_slow) = (u64::MAX, u64::MAX);
    for step in [0, 40, 80] {
        let obs = payload.observation(step, 4);
        let fast = tiny.predict(obs.clone(), None).await.unwrap();
        let slow = slow.predict(obs, None).await.unwrap();
        assert_eq!(fast.targets, slow.targets, "step {step}: the stall must not change the chunk");
        fastest_tiny = fastest_tiny.min(fast.timings.unwrap().backbone_us);
        fastest_slow = fastest_slow.min(slow.timings.unwrap().backbone_us);
    }
    assert!(
        fastest_slow > 5_000 && fastest_slow > 20 * fastest_tiny,
        "fastest backbone: tiny {fastest_tiny} us, tiny-slow {fastest_slow} us"
    );
}

// ---- --replay: observations from a recorded rollout ----------------------

/// Records a rollout of `seconds` with the executor on the simulated hand.
async fn record_rollout(server: &str, path: &std::path::Path, seconds: f64) -> tacsushi_executor::control::RunSummary {
    use tacsushi_executor::control::{self, Mode, RunConfig};
    use tacsushi_executor::driver::{Camera, HandDriver};
    use tacsushi_executor::sim::{CameraView, SimConfig, SimHand};
    let config = RunConfig {
        server: server.to_owned(),
        mode: Mode::Async,
        duration: std::time::Duration::from_secs_f64(seconds),
        record: Some(path.to_owned()),
        ..RunConfig::default()
    };
    let rollout = std::thread::spawn(move || {
        let hand = SimHand::new(SimConfig::default()).expect("simulated hand");
        let camera: Box<dyn Camera> = Box::new(hand.camera(CameraView::top()));
        let driver: Box<dyn HandDriver> = Box::new(hand);
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        control::run(config, driver, camera, stop, None).unwrap_or_else(|e| panic!("rollout failed: {e}"))
    });
    tokio::task::spawn_blocking(move || rollout.join().expect("rollout thread panicked")).await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn every_mode_replays_a_recorded_rollout() {
    let (server, conn) = serve_and_connect("tiny", workers()).await;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("rollout.mcap");
    let summary = record_rollout(&tacsushi_tests::url(&server), &path, 1.5).await;
    assert!(summary.chunks_requested >= 2, "{summary:#?}");
    let file = path.to_str().unwrap();

    // What will be replayed: every recorded sample, every recorded request, JPEG as recorded.
    let spec = conn.spec().await.unwrap();
    let counts = tacsushi_executor::record::read_counts(&path).unwrap();
    let replay = tacsushi_bench::replay::Replay::load(&path, &spec).unwrap();
    assert_eq!(replay.samples() as u64, counts["/hand/tactile"]);
    assert_eq!(replay.requests() as u64, counts["/camera/workspace"]);
    assert_eq!(replay.instruction(), tacsushi_executor::control::RunConfig::default().instruction);
    let obs = replay.observation(0, 3);
    // The last request has history enough for 3 samples at the model's 30 Hz,
    // taken from the 100 Hz recording by time (the first request, at the start,
    // has fewer).
    let last = replay.observation(replay.requests() as u64 - 1, 3);
    assert_eq!((last.joint_positions.len(), last.tactile.len()), (16, 3 * 204));
    let t = &last.tactile_timestamps_ns;
    assert_eq!(t.len(), 3);
    for (k, gap) in [(1, t[2] - t[1]), (2, t[2] - t[0])] {
        let want = k as f64 * 1e9 / 30.0;
        assert!((gap as f64 - want).abs() < want / (2.0 * k as f64), "sample {k} back is {gap} ns before the last, not {want}");
    }
    let img = &obs.images[0];
    assert_eq!((img.camera.as_str(), img.width, img.height), ("workspace", spec.cameras[0].width, spec.cameras[0].height));
    assert_eq!(img.encoding, tacsushi_client::proto::ImageEncoding::Jpeg as i32);
    assert_eq!(&img.data[..2], &[0xFF, 0xD8], "JPEG bytes as recorded");
    // Looping, in order.
    assert_eq!(replay.observation(replay.requests() as u64, 3).joint_positions, obs.joint_positions);

    let o = run(&conn, &["rate", "--replay", file, "--rate", "40", "--duration", "500ms", "--warmup", "0s", "--timeout", "5s"]).await;
    no_errors(&o);
    assert_eq!((o.report.levels[0].outcomes.requests, o.report.levels[0].outcomes.ok), (20, 20));

    let o =
        run(&conn, &["concurrency", "--replay", file, "--levels", "2", "--window", "200ms", "--max-windows", "2", "--warmup", "0s"]).await;
    no_errors(&o);
    assert!(o.report.levels[0].outcomes.ok > 0);

    let o = run(
        &conn,
        &[
            "robot",
            "--replay",
            file,
            "--robots",
            "2",
            "--duration",
            "600ms",
            "--warmup",
            "100ms",
            "--step-period",
            "20ms",
            "--phases",
            "aligned",
            "--timeout",
            "5s",
        ],
    )
    .await;
    no_errors(&o);
    let r = o.report.levels[0].robot.as_ref().unwrap();
    assert!(r.chunks >= 2 && r.samples_sent >= 100, "{r:?}");
    assert_eq!(o.report.levels[0].outcomes.requests, r.chunks);

    // The in-process floor replays it too.
    let cmd = bench::parse_command([
        "inproc",
        "--model-dir",
        tacsushi_tests::package_dir("tiny").to_str().unwrap(),
        "--ort-lib",
        tacsushi_tests::ort_library().to_str().unwrap(),
        // One ONNX Runtime environment per process: the test servers' thread setting.
        "--threads",
        "1",
        "--replay",
        file,
        "--duration",
        "200ms",
        "--warmup",
        "0s",
        "--quiet",
    ])
    .unwrap();
    let bench::LoadCommand::Inproc(args) = &cmd else { panic!("not inproc: {cmd:?}") };
    let o = bench::execute_inproc(args).unwrap();
    no_errors(&o);
    assert!(o.report.levels[0].outcomes.ok > 0);
}

/// Writes a small recording with the executor's recorder: `ticks` samples of
/// `channels` tactile values, and a frame of each camera every 10 ticks.
fn write_recording(path: &std::path::Path, channels: usize, cameras: &[(&str, u32, u32)], frames: u64) {
    use tacsushi_executor::record::{Episode, FrameImage, FrameSample, Policy, Recorder};
    let episode = Episode {
        task: "press".to_owned(),
        instruction: "press the rice".to_owned(),
        policy: Policy::Teleop,
        record_hz: 30.0,
        cameras: cameras.iter().map(|&(n, w, h)| (n.to_owned(), w, h)).collect(),
    };
    let mut rec = Recorder::create(path, &episode, &serde_json::json!({"instruction": "press the rice"})).unwrap();
    for k in 0..frames {
        let t = std::time::Duration::from_millis(33 * k);
        let ns = t.as_nanos() as i64;
        let images = cameras
            .iter()
            .map(|&(name, w, h)| FrameImage {
                camera: name.to_owned(),
                time_ns: ns,
                width: w,
                height: h,
                rgb: vec![128u8; (w * h * 3) as usize],
            })
            .collect();
        rec.frame(&FrameSample {
            index: k,
            time: t,
            servo_tick: 3 * k,
            joints: [0.1; 16],
            joints_ns: ns,
            targets: [0.0; 13],
            targets_ns: ns,
            targets_tick: 3 * k,
            tactile: vec![5.0; channels],
            tactile_ns: ns,
            chunk: None,
            images,
        })
        .unwrap();
    }
    rec.finish(Default::default()).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_recording_that_does_not_fit_is_one_clear_error() {
    let (_server, conn) = serve_and_connect("tiny", workers()).await;
    let spec = conn.spec().await.unwrap();
    let cam = &spec.cameras[0];
    let (w, h) = (cam.width, cam.height);
    let dir = tempfile::tempdir().unwrap();
    let error = |name: &str| {
        let path = dir.path().join(name);
        let cmd =
            bench::parse_command(["rate", "--replay", path.to_str().unwrap(), "--rate", "10", "--duration", "100ms", "--quiet"]).unwrap();
        (path, cmd)
    };

    // A small recording that fits replays (the baseline of the cases below).
    let (path, cmd) = error("ok.mcap");
    write_recording(&path, 204, &[("workspace", w, h)], 30);
    let replay = tacsushi_bench::replay::Replay::load(&path, &spec).unwrap();
    // Every synchronized frame is a sample and, having the camera's image, a request.
    assert_eq!((replay.samples(), replay.requests(), replay.instruction()), (30, 30, "press the rice"));
    let o = bench::execute(&conn, &cmd).await.unwrap();
    no_errors(&o);

    // (file, tactile channels, cameras (name, width, height), frames, what the error must say)
    type Case<'a> = (&'a str, usize, Vec<(&'a str, u32, u32)>, u64, &'a [&'a str]);
    let cases: [Case; 4] = [
        ("no-frames.mcap", 204, vec![("workspace", w, h)], 0, &["no /hand/joints messages", "/hand/tactile (0)", "tacsushi-executor run"]),
        (
            "wrong-camera.mcap",
            204,
            vec![("top", w, h)],
            20,
            &["camera 'workspace'", "no /camera/workspace frames", "cameras recorded: top"],
        ),
        ("wrong-size.mcap", 204, vec![("workspace", w / 2, h / 2)], 20, &["frame 0 is", "expects camera 'workspace' at"]),
        ("wrong-channels.mcap", 100, vec![("workspace", w, h)], 20, &["has 100 channels", "expects 204"]),
    ];
    for (name, channels, cameras, frames, wants) in cases {
        let (path, cmd) = error(name);
        write_recording(&path, channels, &cameras, frames);
        let err = format!("{:#}", bench::execute(&conn, &cmd).await.expect_err(name));
        assert!(err.contains(path.to_str().unwrap()), "{name}: the error names the file: {err}");
        for want in wants {
            assert!(err.contains(want), "{name}: {want:?} not in: {err}");
        }
    }

    // Not an MCAP file at all, and a file that is not there.
    let (path, cmd) = error("text.mcap");
    std::fs::write(&path, "not a recording\n").unwrap();
    let err = format!("{:#}", bench::execute(&conn, &cmd).await.expect_err("text"));
    assert!(err.contains("not a readable MCAP file") && err.contains(path.to_str().unwrap()), "{err}");
    let (_, cmd) = error("missing.mcap");
    let err = format!("{:#}", bench::execute(&conn, &cmd).await.expect_err("missing"));
    assert!(err.contains("cannot read recording") && err.contains("missing.mcap"), "{err}");

    // Images are replayed as recorded: --jpeg and --payloads do not apply.
    assert!(bench::parse_command(["rate", "--rate", "5", "--replay", "x.mcap", "--jpeg"]).is_err());
    assert!(bench::parse_command(["rate", "--rate", "5", "--replay", "x.mcap", "--payloads", "3"]).is_err());
}

// ---- review fixes: usage errors, fast refusals, empty thresholds ---------

#[test]
fn out_of_range_values_are_usage_errors() {
    let bad: &[&[&str]] = &[
        &["rate", "--rate", "0"],
        &["rate", "--rate", "1e-30"],
        &["rate", "--rate", "inf"],
        &["rate", "--rate", "5", "--timeout", "1e20"],
        &["rate", "--rate", "5", "--duration", "inf"],
        // A duration needs a unit, as on the server and the executor.
        &["rate", "--rate", "5", "--duration", "10"],
        &["concurrency", "--levels", "0"],
        &["concurrency", "--levels", "1,0"],
        &["concurrency", "--window", "0"],
        &["robot", "--robots", "0"],
        &["robot", "--sensor-hz", "0"],
        &["robot", "--sensor-hz", "1e10"],
        &["robot", "--step-period", "0s"],
        // Robot-only metrics outside robot mode.
        &["rate", "--rate", "5", "--fail-if", "stall-fraction<0.1"],
        &["concurrency", "--fail-if", "deadline-miss-rate<0.01"],
        &["rate", "--rate", "5", "--fail-if", "slack-min>1ms"],
    ];
    for args in bad {
        match bench::parse_command(args.iter().copied()) {
            Ok(cmd) => panic!("{args:?} parsed: {cmd:?}"),
            Err(e) => assert_eq!(e.exit_code(), i32::from(bench::EXIT_USAGE), "{args:?}: {e}"),
        }
    }
    assert!(bench::parse_command(["robot", "--fail-if", "stall-fraction<0.1", "--fail-if", "slack-min>1ms"]).is_ok());
    assert!(bench::parse_command(["rate", "--rate", "0.5,1000"]).is_ok());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn fast_refusals_count_at_the_deadline_not_when_they_failed() {
    // A deadline of a fifth of tiny-slow's fastest chunk here (3 ms at most,
    // the constant this used on hosts where a chunk takes 18 ms or more), so
    // every request misses; the server may refuse them at once. Each miss is
    // recorded at its deadline at least, so the percentiles cannot drop
    // below the timeout however fast the refusal came.
    let (_server, conn) = serve_and_connect("tiny-slow", slow_workers()).await;
    let (_, compute) = probe(&conn, 3).await;
    let timeout_us = (compute.as_micros() / 5).clamp(1, 3_000);
    let (timeout, fail_if) = (format!("{timeout_us}us"), format!("p50<{timeout_us}us"));
    eprintln!("fastest chunk {compute:?}: deadline {timeout}");
    let o =
        run(&conn, &["rate", "--rate", "40", "--duration", "500ms", "--warmup", "0s", "--timeout", &timeout, "--fail-if", &fail_if]).await;
    let l = &o.report.levels[0];
    assert_eq!(l.outcomes.errors, 0, "{:?}", l.outcomes.error_messages);
    assert!(l.outcomes.misses > 0 && l.outcomes.ok == 0, "deadline {timeout}, fastest chunk {compute:?}: {l:?}");
    let (c, u) = (l.latency_ms.corrected.unwrap(), l.latency_ms.uncorrected.unwrap());
    let timeout_ms = timeout_us as f64 / 1e3;
    assert!(c.p50 >= timeout_ms && u.p50 >= timeout_ms, "deadline {timeout}: corrected {c:?} uncorrected {u:?}");
    assert!(!o.report.thresholds[0].ok, "{:?}", o.report.thresholds);
    assert_eq!(o.exit_code, EXIT_THRESHOLD);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_threshold_without_samples_fails_and_errors_are_keyed_without_the_step() {
    // tiny-nan: every chunk withheld (INTERNAL), so no latency samples.
    let (_server, conn) = serve_and_connect("tiny-nan", workers()).await;
    let o = run(&conn, &["rate", "--rate", "50", "--duration", "300ms", "--warmup", "0s", "--fail-if", "p99<10s"]).await;
    let l = &o.report.levels[0];
    assert!(l.outcomes.errors > 0 && l.outcomes.ok == 0, "{l:?}");
    assert!(l.latency_ms.corrected.is_none());
    let t = &o.report.thresholds[0];
    assert!(!t.ok && t.worst.is_none(), "{t:?}");
    assert_eq!(t.note.as_deref(), Some("no samples at level 50"));
    assert_eq!(o.report.verdict, "errors");
    assert_eq!(o.exit_code, bench::EXIT_ERRORS);
    let json = serde_json::to_value(&o.report).unwrap();
    assert_eq!(json["thresholds"][0]["note"], "no samples at level 50");

    // Robot mode: one Session error per step, one breakdown entry.
    let o = run(&conn, &["robot", "--robots", "1", "--duration", "600ms", "--warmup", "0s", "--step-period", "10ms", "--exec-steps", "2"])
        .await;
    let l = &o.report.levels[0];
    assert!(l.outcomes.errors > 2, "{l:?}");
    assert_eq!(l.outcomes.error_messages.len(), 1, "{:?}", l.outcomes.error_messages);
    let key = l.outcomes.error_messages.keys().next().unwrap();
    assert!(key.contains("NaN") && !key.contains("step 1"), "{key}");
}
