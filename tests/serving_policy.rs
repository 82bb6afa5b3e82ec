//! Serving many callers: dynamic batching, admission control (overload and
//! deadlines), shutdown, and the metrics endpoint. On 127.0.0.1:0 with the
//! `tiny` package, and `tiny-slow` (same outputs, tens of milliseconds per
//! run) where a queue has to build up.

use std::time::{Duration, Instant};

use tacsushi_client::{ClientError, PayloadGenerator, PolicyConnection};
use tacsushi_model::{BatchPolicy, LatencySet, PathCosts, Pipeline, SchedulePlan, WorkerConfig, schedule};
use tacsushi_proto::v1::Chunk;
use tacsushi_server::RunningServer;
use tacsushi_tests::{
    assert_close, fastest_predict, in_process, package, runtime, sample, scrape, server_options, start_server, url, wait_serving,
};
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;

fn workers(max_batch: usize, queue_capacity: usize, max_wait: Duration) -> WorkerConfig {
    WorkerConfig { workers: 1, max_batch, queue_capacity, max_wait, ..WorkerConfig::default() }
}

async fn serve(name: &str, workers: WorkerConfig, metrics: bool) -> (RunningServer, PolicyConnection) {
    let mut options = server_options(name, workers);
    if metrics {
        options.metrics_listen = Some("127.0.0.1:0".parse().expect("address"));
    }
    let server = start_server(options).await;
    wait_serving(&server).await;
    let client = PolicyConnection::connect(&url(&server), Default::default()).await.unwrap_or_else(|e| panic!("connect: {e}"));
    (server, client)
}

/// The fastest of `n` Predict calls made one at a time: the server's pipeline
/// time for one observation (preprocessing and the four graphs). Tests that
/// need a queue of a given length in time derive its length from this, never
/// from a constant: `tiny-slow` takes 18 ms a run on one host, 50 on another.
async fn fastest_run(client: &PolicyConnection, payload: &PayloadGenerator, n: u64) -> Duration {
    fastest_predict(client, (0..n).map(|i| payload.observation(200 + i, 1))).await.1
}

/// `n` Predict calls at once, each with its own observation; results in call order.
async fn predict_all(
    client: &PolicyConnection,
    payload: &PayloadGenerator,
    n: usize,
    timeout: Option<Duration>,
) -> Vec<(Result<Chunk, ClientError>, Duration)> {
    let calls = (0..n).map(|i| {
        let client = client.clone();
        let obs = payload.observation(100 + i as u64, 1 + i % 8);
        tokio::spawn(async move {
            let t = Instant::now();
            let r = client.predict(obs, timeout).await;
            (r, t.elapsed())
        })
    });
    let calls: Vec<_> = calls.collect();
    let mut out = Vec::with_capacity(n);
    for c in calls {
        out.push(c.await.expect("call task"));
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_requests_form_batches_equal_to_unbatched_inference() {
    // A long wait window makes batching certain: the worker waits while the
    // other calls are being prepared (half a second, however slowly a loaded
    // machine prepares them; a full batch of 8 does not wait for it).
    let (server, client) = serve("tiny", workers(8, 64, Duration::from_millis(500)), false).await;
    let spec = client.spec().await.unwrap();
    let payload = PayloadGenerator::new(spec.clone(), 21);
    let pkg = package("tiny");
    let mut pipeline = Pipeline::load(pkg.clone(), &runtime()).unwrap();

    let mut largest = 0;
    for round in 0..3 {
        let results = predict_all(&client, &payload, 8, None).await;
        for (i, (r, _)) in results.into_iter().enumerate() {
            let chunk = r.unwrap_or_else(|e| panic!("round {round} call {i}: {e}"));
            let obs = payload.observation(100 + i as u64, 1 + i % 8);
            let alone = in_process(&mut pipeline, &pkg, &obs);
            assert_close(&chunk.targets, &alone, &format!("call {i}: batched against unbatched"));
            largest = largest.max(chunk.timings.unwrap().batch_size);
        }
    }
    assert!(largest > 1, "8 concurrent calls never shared a batch (largest batch {largest})");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_measured_policy_does_not_batch_a_model_whose_cost_grows_with_the_batch() {
    // tiny-slow costs tens of ms per item, linearly in the batch (as small
    // does on a CPU): a batch only makes its first items wait for the last.
    // The same calls and wait window that batch greedily above run one by one.
    let config = WorkerConfig { policy: BatchPolicy::Measured, ..workers(2, 64, Duration::from_millis(50)) };
    let (server, client) = serve("tiny-slow", config, false).await;
    let spec = client.spec().await.unwrap();
    let payload = PayloadGenerator::new(spec, 22);
    let results = predict_all(&client, &payload, 4, None).await;
    let sizes: Vec<u32> = results.into_iter().map(|(r, _)| r.unwrap_or_else(|e| panic!("{e}")).timings.unwrap().batch_size).collect();
    assert_eq!(sizes, vec![1; 4], "batch sizes of 4 concurrent calls");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_measured_schedule_reports_its_choice_and_table_and_serves() {
    let cores = 2;
    let plan = SchedulePlan {
        candidates: schedule::candidates(cores),
        cores,
        max_batch: 4,
        budget: Duration::from_millis(120),
        latency_target: Duration::from_millis(50),
        latency_path: true,
        transport: None,
    };
    let mut options = server_options("tiny", WorkerConfig { policy: BatchPolicy::Measured, ..WorkerConfig::default() });
    options.metrics_listen = Some("127.0.0.1:0".parse().expect("address"));
    options.schedule = Some(plan);
    let started = Instant::now();
    let server = start_server(options).await;
    wait_serving(&server).await;
    let warm = started.elapsed();
    assert!(warm < Duration::from_secs(10), "measuring the schedule of tiny took {warm:?}");
    let client = PolicyConnection::connect(&url(&server), Default::default()).await.unwrap();
    let spec = client.spec().await.unwrap();
    let payload = PayloadGenerator::new(spec, 23);
    let pkg = package("tiny");
    let mut pipeline = Pipeline::load(pkg.clone(), &runtime()).unwrap();
    let obs = payload.observation(3, 4);
    let chunk = client.predict(obs.clone(), None).await.unwrap();
    assert_close(&chunk.targets, &in_process(&mut pipeline, &pkg, &obs), "served by the measured schedule");

    let m = scrape(&server).await;
    let info: Vec<&str> = m.lines().filter(|l| l.starts_with("tacsushi_schedule_info{")).collect();
    assert_eq!(info.len(), 1, "one running schedule in\n{m}");
    assert!(info[0].contains(r#"batching="measured""#) && info[0].contains(r#"max_batch="4""#), "{}", info[0]);
    // Every candidate (1x2, 2x1) measured at every bucket (1, 2, 4), with its capacity.
    for (w, t) in [(1, 2), (2, 1)] {
        for b in [1, 2, 4] {
            let name = format!(r#"tacsushi_schedule_batch_seconds{{workers="{w}",intra_threads="{t}",batch="{b}"}}"#);
            let v = sample(&m, &name).unwrap_or_else(|| panic!("{name} missing in\n{m}"));
            assert!(v > 0.0 && v < 1.0, "{name} = {v}");
        }
        let name = format!(r#"tacsushi_schedule_capacity_rps{{workers="{w}",intra_threads="{t}"}}"#);
        assert!(sample(&m, &name).is_some_and(|v| v > 0.0), "{name} in\n{m}");
    }
    // The serving CPU those capacities count: tiny's preprocessing as measured, the transport estimate.
    let part = |p: &str| sample(&m, &format!(r#"tacsushi_schedule_serving_cpu_seconds{{part="{p}"}}"#));
    // Measured, so compared with the same measurement made here and now (a
    // constant bound is missed on a slow or loaded machine): the same order.
    let here = schedule::measure_preprocess(&pkg).unwrap().as_secs_f64();
    assert!(part("preprocess").is_some_and(|v| v > 0.0 && v < 10.0 * here), "preprocess (measured here: {here} s) in\n{m}");
    // Transport measured at start-up (loopback calls): a figure of the same
    // order as the estimate's, not a copy of it.
    let transport = part("transport").unwrap_or_else(|| panic!("transport in\n{m}"));
    assert!(transport > 0.0 && transport < 100.0 * schedule::TRANSPORT_CPU_PER_REQUEST.as_secs_f64(), "transport {transport} s");
    assert_ne!(transport, schedule::TRANSPORT_CPU_PER_REQUEST.as_secs_f64(), "the estimate, not a measurement");
    // Those start-up calls are the server's own: not in the clients' request counts.
    assert_eq!(sample(&m, r#"tacsushi_requests_total{method="Predict",code="UNAVAILABLE"}"#), None, "{m}");
    assert_eq!(sample(&m, r#"tacsushi_requests_total{method="Predict",code="OK"}"#), Some(1.0), "{m}");
    server.stop().await.unwrap();
}

/// The share of requests on `path` (`latency`, `throughput`) in a scrape.
fn path_requests(m: &str, path: &str) -> f64 {
    sample(m, &format!(r#"tacsushi_path_requests_total{{path="{path}"}}"#)).unwrap_or_else(|| panic!("path {path} missing in\n{m}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn both_paths_serve_the_chunks_of_unbatched_inference() {
    // Two single-threaded workers and a two-thread latency set, chosen on
    // costs where the latency set is faster for one request (1 ms) and two
    // workers drain two or more sooner (1.5 ms each, side by side).
    let costs = PathCosts { latency: Duration::from_millis(1), throughput: Duration::from_micros(1500), workers: 2 };
    let workers = WorkerConfig { workers: 2, policy: BatchPolicy::Measured, ..WorkerConfig::default() };
    let mut options = server_options("tiny-slow", workers);
    options.metrics_listen = Some("127.0.0.1:0".parse().expect("address"));
    options.latency_set = Some(LatencySet { threads: 2, costs });
    let server = start_server(options).await;
    wait_serving(&server).await;
    let client = PolicyConnection::connect(&url(&server), Default::default()).await.unwrap();
    let payload = PayloadGenerator::new(client.spec().await.unwrap(), 29);
    // tiny-slow computes tiny's outputs: the reference is tiny in process.
    let pkg = package("tiny");
    let mut pipeline = Pipeline::load(pkg.clone(), &runtime()).unwrap();
    let m = scrape(&server).await;
    assert_eq!((path_requests(&m, "latency"), path_requests(&m, "throughput")), (0.0, 0.0), "nothing served yet");

    // One at a time: alone in the queue, each takes the latency path.
    for i in 0..3 {
        let obs = payload.observation(300 + i, 1 + i as usize);
        let chunk = client.predict(obs.clone(), None).await.unwrap();
        assert_close(&chunk.targets, &in_process(&mut pipeline, &pkg, &obs), "a lone request, on the latency set");
    }
    let m = scrape(&server).await;
    assert_eq!((path_requests(&m, "latency"), path_requests(&m, "throughput")), (3.0, 0.0), "three lone requests");

    // Bursts of 8 at once: while one computes (tens of ms) the others queue,
    // and a queue of two or more takes the workers. Bursts until one did.
    for burst in 0..5 {
        let results = predict_all(&client, &payload, 8, None).await;
        for (i, (r, _)) in results.into_iter().enumerate() {
            let chunk = r.unwrap_or_else(|e| panic!("burst {burst}, call {i}: {e}"));
            let obs = payload.observation(100 + i as u64, 1 + i % 8);
            assert_close(&chunk.targets, &in_process(&mut pipeline, &pkg, &obs), "a request of a burst");
        }
        if path_requests(&scrape(&server).await, "throughput") > 0.0 {
            break;
        }
    }
    let m = scrape(&server).await;
    assert!(path_requests(&m, "throughput") > 0.0, "no burst of 8 reached the workers:\n{m}");
    // Every request on one path or the other.
    let total = path_requests(&m, "latency") + path_requests(&m, "throughput");
    assert_eq!(total % 8.0, 3.0, "3 lone requests and whole bursts of 8: {total}");
    assert!(sample(&m, r#"tacsushi_path_single_seconds{path="latency"}"#) == Some(0.001), "costs exported:\n{m}");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_queue_answers_resource_exhausted_at_once_and_memory_stays_flat() {
    let (server, client) = serve("tiny-slow", workers(1, 2, Duration::ZERO), false).await;
    let spec = client.spec().await.unwrap();
    let payload = PayloadGenerator::new(spec, 4);
    let mut rss = Vec::new();
    for wave in 0..4 {
        let results = predict_all(&client, &payload, 12, None).await;
        let ok: Vec<Duration> = results.iter().filter(|(r, _)| r.is_ok()).map(|(_, t)| *t).collect();
        let shed: Vec<Duration> = results
            .iter()
            .filter(|(r, _)| r.as_ref().err().and_then(ClientError::code) == Some(Code::ResourceExhausted))
            .map(|(_, t)| *t)
            .collect();
        assert_eq!(ok.len() + shed.len(), results.len(), "wave {wave}: only OK or RESOURCE_EXHAUSTED expected");
        assert!(!shed.is_empty(), "wave {wave}: 12 calls on a queue of 2 were all accepted");
        assert!(ok.len() >= 2, "wave {wave}: at least the queued calls succeed, got {}", ok.len());
        // Refusals do not wait for the queue: each came back before the last
        // computed call, which waited for at least three model runs.
        let slowest_ok = ok.iter().max().copied().unwrap_or_default();
        let slowest_shed = shed.iter().max().copied().unwrap_or_default();
        assert!(slowest_shed < slowest_ok, "wave {wave}: a refusal took {slowest_shed:?}, the last computed call {slowest_ok:?}");
        rss.push(resident_kib());
    }
    let growth = rss[3].saturating_sub(rss[1]);
    assert!(growth < 32 * 1024, "resident memory grew by {growth} KiB between waves 2 and 4: {rss:?}");
    server.stop().await.unwrap();
}

fn resident_kib() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").expect("/proc/self/status");
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmRSS in /proc/self/status")
}

/// Polls the metrics endpoint until at least `depth` jobs wait for the
/// worker (bounded: 10 s).
async fn wait_for_queue_depth(server: &RunningServer, depth: f64) {
    let started = Instant::now();
    while sample(&scrape(server).await, "tacsushi_queue_depth").unwrap_or(0.0) < depth {
        assert!(started.elapsed() < Duration::from_secs(10), "{depth} calls never queued");
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
}

/// Probe calls before the deadline test's queue is built.
const PROBES: u64 = 3;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_deadline_shorter_than_the_queue_wait_is_refused_without_compute() {
    let (server, client) = serve("tiny-slow", workers(1, 256, Duration::ZERO), true).await;
    let spec = client.spec().await.unwrap();
    let payload = PayloadGenerator::new(spec, 9);
    // 100 ms: long enough that receiving the request on a loaded machine does
    // not use it up (tonic would then cancel the call itself, before the
    // handler runs). The queue ahead of it must take far longer, here: enough
    // calls that even at the fastest run measured they need three times the
    // deadline (six at least, as when a run took 45 ms; a constant count was
    // too few where runs are faster).
    let deadline = Duration::from_millis(100);
    let run = fastest_run(&client, &payload, PROBES).await;
    let ahead = ((3.0 * deadline.as_secs_f64() / run.as_secs_f64()).ceil() as u64).clamp(6, 200);
    // Twice as many calls as need to wait: some may finish while the last
    // ones are still being received.
    let busy_calls = 2 * ahead + 2;
    eprintln!("fastest run {run:?}: {busy_calls} busy calls, waiting for {ahead} queued");
    // Calls without a deadline fill the queue for many model runs.
    let busy: Vec<_> = (0..busy_calls)
        .map(|i| {
            let client = client.clone();
            let obs = payload.observation(i, 1);
            tokio::spawn(async move { client.predict(obs, None).await })
        })
        .collect();
    // Wait until `ahead` are queued behind the one running, so the queue is
    // known to hold that many model runs before the next call.
    wait_for_queue_depth(&server, ahead as f64).await;
    let t = Instant::now();
    let late = client.predict(payload.observation(50, 1), Some(deadline)).await;
    let took = t.elapsed();
    let err = late.expect_err("a 100 ms deadline behind three times as much queued work cannot be met");
    assert_eq!(err.code(), Some(Code::DeadlineExceeded), "{err}");
    assert!(err.to_string().contains("not computed"), "the message says it was not computed: {err}");
    for b in busy {
        b.await.unwrap().unwrap_or_else(|e| panic!("call without deadline: {e}"));
    }
    assert!(took < Duration::from_secs(1), "refused after {took:?}");
    // A deadline that leaves room is served.
    client.predict(payload.observation(60, 1), Some(Duration::from_secs(30))).await.unwrap();

    let m = scrape(&server).await;
    let admitted = (PROBES + busy_calls + 1) as f64;
    assert_eq!(sample(&m, r#"tacsushi_batch_size_count"#), Some(admitted), "only the admitted calls were computed:\n{m}");
    assert_eq!(sample(&m, r#"tacsushi_requests_total{method="Predict",code="DEADLINE_EXCEEDED"}"#), Some(1.0), "{m}");
    assert_eq!(sample(&m, r#"tacsushi_requests_total{method="Predict",code="OK"}"#), Some(admitted), "{m}");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn session_chunk_requests_past_their_deadline_are_refused_and_the_session_goes_on() {
    let (server, client) = serve("tiny-slow", workers(1, 16, Duration::ZERO), true).await;
    let spec = client.spec().await.unwrap();
    let payload = PayloadGenerator::new(spec.clone(), 3);
    // Keep the worker busy with calls from another client: one running and
    // two queued (waited for, not slept for).
    let busy: Vec<_> = (0..3)
        .map(|i| {
            let client = client.clone();
            let obs = payload.observation(i, 1);
            tokio::spawn(async move { client.predict(obs, None).await })
        })
        .collect();
    wait_for_queue_depth(&server, 2.0).await;
    let channel = tonic::transport::Endpoint::from_shared(url(&server)).unwrap().connect().await.unwrap();
    let mut raw = tacsushi_proto::v1::policy_client::PolicyClient::new(channel);
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    use tacsushi_proto::v1::SessionRequest;
    use tacsushi_proto::v1::session_request::Message as In;
    use tacsushi_proto::v1::session_response::Message as Out;
    let send = |m: In| {
        let tx = tx.clone();
        async move { tx.send(SessionRequest { message: Some(m) }).await.unwrap() }
    };
    send(In::Open(payload.session_open())).await;
    let mut replies = raw.session(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    assert!(matches!(replies.message().await.unwrap().unwrap().message, Some(Out::Ready(_))));
    send(In::Sample(payload.sensor_sample(1))).await;
    let mut late = payload.chunk_request(1);
    late.deadline_us = 2_000;
    send(In::ChunkRequest(late)).await;
    match replies.message().await.unwrap().unwrap().message {
        Some(Out::Error(e)) => {
            assert_eq!(e.code, Code::DeadlineExceeded as i32, "{e:?}");
            assert_eq!(e.step_index, 1);
        }
        other => panic!("expected a DEADLINE_EXCEEDED message error, got {other:?}"),
    }
    send(In::Sample(payload.sensor_sample(2))).await;
    send(In::ChunkRequest(payload.chunk_request(2))).await;
    match replies.message().await.unwrap().unwrap().message {
        Some(Out::Chunk(c)) => assert_eq!(c.step_index, 2),
        other => panic!("expected a chunk after the refused request, got {other:?}"),
    }
    for b in busy {
        b.await.unwrap().unwrap();
    }
    drop(tx);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_turns_health_not_serving_first_and_finishes_in_flight_calls() {
    let (server, client) = serve("tiny-slow", workers(1, 256, Duration::ZERO), true).await;
    let spec = client.spec().await.unwrap();
    let payload = PayloadGenerator::new(spec, 5);
    // Enough calls in flight that half of them take half a second at the
    // fastest run measured here (three calls at least): NOT_SERVING reaching
    // this task on a loaded machine, however late, still comes before the
    // last of them is done (two queued runs of 18 ms, on a fast host, were
    // too close).
    let run = fastest_run(&client, &payload, 3).await;
    let calls = ((1.0 / run.as_secs_f64()).ceil() as u64).clamp(3, 200);
    eprintln!("fastest run {run:?}: {calls} calls in flight");
    let channel = tonic::transport::Endpoint::from_shared(url(&server)).unwrap().connect().await.unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let request = tonic_health::pb::HealthCheckRequest { service: tacsushi_server::SERVICE_NAME.into() };
    let mut watch = health.watch(request).await.unwrap().into_inner();
    assert_eq!(watch.message().await.unwrap().unwrap().status, ServingStatus::Serving as i32);

    let done = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let in_flight: Vec<_> = (0..calls)
        .map(|i| {
            let (client, done) = (client.clone(), done.clone());
            let obs = payload.observation(i, 1);
            tokio::spawn(async move {
                let r = client.predict(obs, None).await;
                done.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                (r, Instant::now())
            })
        })
        .collect();
    // In flight: one running and every other call not yet answered queued,
    // all admitted before the stop, at least half of them still queued.
    let started = Instant::now();
    loop {
        let depth = sample(&scrape(&server).await, "tacsushi_queue_depth").unwrap_or(0.0) as u64;
        if depth >= calls / 2 && depth + done.load(std::sync::atomic::Ordering::SeqCst) + 1 >= calls {
            break;
        }
        assert!(started.elapsed() < Duration::from_secs(10), "{calls} calls never all queued (depth {depth})");
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    let stopping = tokio::spawn(server.stop());
    let status = tokio::time::timeout(Duration::from_secs(10), watch.message()).await.expect("health update").unwrap().unwrap();
    let not_serving_at = Instant::now();
    assert_eq!(status.status, ServingStatus::NotServing as i32, "health turns NOT_SERVING on shutdown");
    drop(watch);

    let refused = client.predict(payload.observation(99, 1), None).await;
    assert!(refused.is_err(), "a call after shutdown began is refused");

    let mut last_done = not_serving_at;
    for c in in_flight {
        let (r, done) = c.await.unwrap();
        r.unwrap_or_else(|e| panic!("an in-flight call failed during drain: {e}"));
        last_done = last_done.max(done);
    }
    assert!(last_done > not_serving_at, "health turned NOT_SERVING before the in-flight calls finished");
    stopping.await.unwrap().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_metrics_endpoint_counts_a_known_number_of_requests() {
    let (server, client) = serve("tiny", workers(8, 64, Duration::from_millis(2)), true).await;
    let spec = client.spec().await.unwrap();
    let payload = PayloadGenerator::new(spec, 8);
    for i in 0..5 {
        client.predict(payload.observation(i, 1), None).await.unwrap();
    }
    let mut bad = payload.observation(9, 1);
    bad.joint_positions.pop();
    let err = client.predict(bad, None).await.expect_err("15 joints are refused");
    assert_eq!(err.code(), Some(Code::InvalidArgument));

    let m = scrape(&server).await;
    let expect = [
        (r#"tacsushi_requests_total{method="Predict",code="OK"}"#, 5.0),
        (r#"tacsushi_requests_total{method="Predict",code="INVALID_ARGUMENT"}"#, 1.0),
        (r#"tacsushi_requests_total{method="GetSpec",code="OK"}"#, 1.0),
        ("tacsushi_batch_size_count", 5.0),
        (r#"tacsushi_stage_seconds_count{stage="total"}"#, 5.0),
        (r#"tacsushi_stage_seconds_count{stage="backbone"}"#, 5.0),
        (r#"tacsushi_stage_seconds_count{stage="outside"}"#, 5.0),
        (r#"tacsushi_stage_seconds_count{stage="decode"}"#, 5.0),
        (r#"tacsushi_stage_seconds_count{stage="reply"}"#, 5.0),
        (r#"tacsushi_stage_seconds_count{stage="batch_other"}"#, 5.0),
        ("tacsushi_queue_depth", 0.0),
        ("tacsushi_open_sessions", 0.0),
    ];
    for (name, want) in expect {
        assert_eq!(sample(&m, name), Some(want), "{name} in\n{m}");
    }
    assert!(m.lines().any(|l| l.starts_with("tacsushi_model_info{") && l.contains(r#"provider="cpu""#)), "model info in\n{m}");
    server.stop().await.unwrap();
}
