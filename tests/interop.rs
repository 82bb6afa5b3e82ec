//! A generic gRPC client in another language: Python's `grpcio` with
//! `grpcio-reflection` (`tests/interop/reflect_call.py`, from the venv that
//! `make test` creates) discovers the contract through server reflection alone
//! and calls GetSpec and Predict on a server on 127.0.0.1:0.
//!
//! grpcio-reflection speaks only the v1alpha reflection protocol (grpcurl asks
//! v1 first), so this is what proves both are served.

use std::process::Output;

use prost::Message;
use serde_json::Value;
use tacsushi_model::{Pipeline, WorkerConfig};
use tacsushi_proto::v1::{Chunk, PredictRequest};
use tacsushi_server::SecurityOptions;
use tacsushi_server::security::BearerToken;
use tacsushi_tests::{assert_close, in_process, package, python, runtime, server_options, start_server, wait_serving, workspace};

fn workers() -> WorkerConfig {
    WorkerConfig { workers: 1, max_batch: 8, queue_capacity: 64, ..WorkerConfig::default() }
}

/// Runs the Python client against `addr`, with `token` in `TACSUSHI_TOKEN`.
async fn reflect_call(addr: std::net::SocketAddr, token: Option<&str>) -> Output {
    python_script("reflect_call.py", addr, token).await
}

/// Runs `tests/interop/SCRIPT HOST:PORT` with the venv's Python (bounded: 60 s).
async fn python_script(script: &str, addr: std::net::SocketAddr, token: Option<&str>) -> Output {
    let mut command = std::process::Command::new(python());
    command.arg(workspace().join("tests/interop").join(script)).arg(addr.to_string()).env_remove("TACSUSHI_TOKEN");
    if let Some(token) = token {
        command.env("TACSUSHI_TOKEN", token);
    }
    let output = tokio::time::timeout(std::time::Duration::from_secs(60), tokio::task::spawn_blocking(move || command.output()))
        .await
        .expect("the Python client did not finish within 60 s")
        .expect("join")
        .expect("cannot run the venv's Python");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        !stderr.contains("ModuleNotFoundError"),
        "the venv lacks grpcio / grpcio-reflection: run `make test` (or `scripts/setup.sh`) to install them\n{stderr}"
    );
    output
}

fn hex(s: &str) -> Vec<u8> {
    assert!(s.len().is_multiple_of(2), "odd hex length");
    (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).expect("hex")).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_grpcio_discovers_the_contract_by_reflection_and_gets_the_pipelines_chunk() {
    let server = start_server(server_options("tiny", workers())).await;
    wait_serving(&server).await;
    let output = reflect_call(server.addr, None).await;
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "reflect_call.py failed ({}):\n{stderr}", output.status);
    let out: Value = serde_json::from_slice(&output.stdout).unwrap_or_else(|e| panic!("not JSON ({e}): {stderr}"));

    let services: Vec<&str> = out["services"].as_array().expect("services").iter().filter_map(Value::as_str).collect();
    // Each reflection protocol lists itself; v1 is checked in `server_grpc`.
    for want in [tacsushi_server::SERVICE_NAME, "grpc.health.v1.Health", "grpc.reflection.v1alpha.ServerReflection"] {
        assert!(services.contains(&want), "{want} not listed: {services:?}");
    }

    let pkg = package("tiny");
    let spec = &out["spec"];
    assert_eq!(spec["horizon"], 16);
    assert_eq!(spec["action_dim"], 13);
    assert_eq!(spec["model_hash"], pkg.hash());
    assert_eq!(spec["joint_names"].as_array().map(Vec::len), Some(16));
    // The tactile rate is discoverable, and Python's 30 Hz timestamps were accepted.
    assert_eq!(spec["tactile"]["sample_rate_hz"], 30.0);

    // The chunk is the in-process pipeline's on the very bytes Python sent.
    let request = PredictRequest::decode(hex(out["request_hex"].as_str().expect("request_hex")).as_slice()).expect("PredictRequest");
    let obs = request.observation.expect("observation");
    assert_eq!(obs.images.len(), pkg.cameras().len());
    let chunk = Chunk::decode(hex(out["chunk_hex"].as_str().expect("chunk_hex")).as_slice()).expect("Chunk");
    assert_eq!(chunk.step_index, 7);
    assert_eq!((chunk.horizon, chunk.action_dim), (16, 13));
    let mut pipeline = Pipeline::load(pkg.clone(), &runtime()).unwrap();
    assert_close(&chunk.targets, &in_process(&mut pipeline, &pkg, &obs), "Python's Predict");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_token_guards_v1alpha_reflection_as_well() {
    const TOKEN: &str = "correct-horse-battery-staple";
    let mut options = server_options("tiny", workers());
    options.security = SecurityOptions { token: Some(BearerToken::new(TOKEN, "test").unwrap()), ..SecurityOptions::default() };
    let server = start_server(options).await;
    wait_serving(&server).await;

    let refused = reflect_call(server.addr, None).await;
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert_eq!(refused.status.code(), Some(1), "without the token: {stderr}");
    assert!(stderr.contains("UNAUTHENTICATED"), "{stderr}");

    let wrong = reflect_call(server.addr, Some("guess")).await;
    assert_eq!(wrong.status.code(), Some(1), "{}", String::from_utf8_lossy(&wrong.stderr));

    let allowed = reflect_call(server.addr, Some(TOKEN)).await;
    assert!(allowed.status.success(), "with the token: {}", String::from_utf8_lossy(&allowed.stderr));
    server.stop().await.unwrap();
}

/// A stock grpcio client (default limits) gets the server's INVALID_ARGUMENT
/// for names of a megabyte, not RESOURCE_EXHAUSTED: the status message echoes
/// a cut of them and stays under 4 KiB.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_grpcio_gets_invalid_argument_with_a_short_message_for_huge_names() {
    let server = start_server(server_options("tiny", workers())).await;
    wait_serving(&server).await;
    let output = python_script("long_echo.py", server.addr, None).await;
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "long_echo.py failed ({}):\n{stderr}", output.status);
    let out: Value = serde_json::from_slice(&output.stdout).unwrap_or_else(|e| panic!("not JSON ({e}): {stderr}"));
    for (case, field) in
        [("predict_unknown_camera", "observation.images[0].camera: unknown camera"), ("session_actuator_names", "open.actuator_names")]
    {
        let got = &out[case];
        assert_eq!(got["code"], "INVALID_ARGUMENT", "{case}: {got}");
        let bytes = got["details_bytes"].as_u64().expect("details_bytes");
        assert!(bytes < 4096, "{case}: {bytes} bytes of status message: {got}");
        let details = got["details"].as_str().expect("details");
        assert!(details.starts_with(field), "{case}: {details}");
        if case == "session_actuator_names" {
            assert!(details.contains("[FFJ0, FFJ3, FFJ4,") && details.contains("THJ5]; map your actuators"), "{details}");
        }
    }
    server.stop().await.unwrap();
}
