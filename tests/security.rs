//! Security end to end on 127.0.0.1:0 with the `tiny` package: bearer tokens
//! (policy and reflection guarded, health open), TLS and mutual TLS through
//! the client library with throw-away certificates from rcgen, and the
//! exposure rule; silent connections and the connection cap. The server binary's refusal of an exposed address is tested
//! in `server/tests/cli_security.rs`, where Cargo provides the binary's path.

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use rcgen::ExtendedKeyUsagePurpose;
use tacsushi_client::proto::ModelSpec;
use tacsushi_client::{BearerAuth, ClientError, ConnectOptions, PayloadGenerator, PolicyConnection, TlsFault};
use tacsushi_model::WorkerConfig;
use tacsushi_server::security::{BearerToken, SecurityError, TlsOptions, Transport, check_exposure};
use tacsushi_server::{ConnectionLimits, RunningServer, SecurityOptions};
use tacsushi_tests::{sample, scrape, server_options, start_server, url, wait_for_metric, wait_serving};
use tokio::io::AsyncReadExt;
use tokio::net::TcpStream;
use tonic::Code;

#[path = "support/pki.rs"]
mod pki;
use pki::{new_ca, new_leaf, tls};

const TOKEN: &str = "correct-horse-battery-staple";

fn workers() -> WorkerConfig {
    WorkerConfig { workers: 1, max_batch: 8, queue_capacity: 64, ..WorkerConfig::default() }
}

/// A test CA, a server certificate for 127.0.0.1 and localhost, a client
/// certificate from the same CA, and one from an unrelated CA.
struct Pki {
    ca: String,
    server_cert: String,
    server_key: String,
    client_cert: String,
    client_key: String,
    rogue_ca: String,
    rogue_cert: String,
    rogue_key: String,
}

fn pki() -> Pki {
    let (ca, issuer) = new_ca("TacSushi test CA");
    let (server_cert, server_key) = new_leaf(&issuer, &["localhost", "127.0.0.1"], ExtendedKeyUsagePurpose::ServerAuth);
    let (client_cert, client_key) = new_leaf(&issuer, &["robot-1"], ExtendedKeyUsagePurpose::ClientAuth);
    let (rogue_ca, rogue_issuer) = new_ca("Rogue CA");
    let (rogue_cert, rogue_key) = new_leaf(&rogue_issuer, &["intruder"], ExtendedKeyUsagePurpose::ClientAuth);
    Pki { ca, server_cert, server_key, client_cert, client_key, rogue_ca, rogue_cert, rogue_key }
}

async fn start_secured(security: SecurityOptions) -> RunningServer {
    let mut options = server_options("tiny", workers());
    options.security = security;
    start_server(options).await
}

fn https(server: &RunningServer) -> String {
    format!("https://{}", server.addr)
}

/// Connects and makes the first call (GetSpec).
async fn first_call(url: &str, opts: ConnectOptions) -> Result<(PolicyConnection, Arc<ModelSpec>), ClientError> {
    let conn = PolicyConnection::connect(url, opts).await?;
    let spec = conn.spec().await?;
    Ok((conn, spec))
}

/// Connects and waits (at most 30 s) until the model is warm; any error but
/// UNAVAILABLE during warm-up fails the test.
async fn ready(url: &str, opts: ConnectOptions) -> (PolicyConnection, Arc<ModelSpec>) {
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    loop {
        match first_call(url, opts.clone()).await {
            Ok(ok) => return ok,
            Err(e) if e.code() == Some(Code::Unavailable) && std::time::Instant::now() < deadline => {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            Err(e) => panic!("{url}: {e}"),
        }
    }
}

/// One Predict through the client library (which checks the chunk's shape and step).
async fn predict_once(conn: &PolicyConnection, spec: &Arc<ModelSpec>) {
    let obs = PayloadGenerator::new(spec.clone(), 7).observation(3, 2);
    let chunk = conn.predict(obs, Some(Duration::from_secs(10))).await.unwrap_or_else(|e| panic!("predict: {e}"));
    assert_eq!(chunk.step_index, 3);
}

fn assert_unauthenticated(result: Result<(PolicyConnection, Arc<ModelSpec>), ClientError>, wanted: &str) {
    match result {
        Err(ClientError::Status { code: Code::Unauthenticated, message, .. }) => {
            assert!(message.contains(wanted), "message {message:?} should contain {wanted:?}");
            assert!(!message.contains(TOKEN), "the token must never be echoed: {message:?}");
        }
        Err(other) => panic!("expected UNAUTHENTICATED, got {other}"),
        Ok(_) => panic!("expected UNAUTHENTICATED, the call succeeded"),
    }
}

fn with_token(token: &str) -> ConnectOptions {
    ConnectOptions { token: Some(token.to_owned()), ..ConnectOptions::default() }
}

fn token_security() -> SecurityOptions {
    SecurityOptions { token: Some(BearerToken::new(TOKEN, "test").unwrap()), ..SecurityOptions::default() }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_token_guards_policy_and_reflection_but_not_health() {
    let server = start_secured(token_security()).await;
    // Health answers without a token (the support helper sends none).
    wait_serving(&server).await;
    let url = url(&server);

    assert_unauthenticated(first_call(&url, ConnectOptions::default()).await, "missing `authorization`");
    assert_unauthenticated(first_call(&url, with_token("guess")).await, "does not match");
    assert_unauthenticated(first_call(&url, with_token(&format!("{TOKEN}x"))).await, "does not match");

    let (conn, spec) = first_call(&url, with_token(TOKEN)).await.unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(spec.model_id, "tacsushi-reference-tiny");
    predict_once(&conn, &spec).await;
    // The Session stream goes through the same check.
    let names = spec.actuators.iter().map(|a| a.name.clone()).collect();
    let session = conn.open_session("shape the rice ball", names).await.unwrap_or_else(|e| panic!("{e}"));
    session.close().await.unwrap();
    let anonymous = PolicyConnection::connect(&url, ConnectOptions::default()).await.unwrap();
    let err = anonymous.open_session("shape the rice ball", vec![]).await.unwrap_err();
    assert_eq!(err.code(), Some(Code::Unauthenticated), "{err}");

    // Reflection: refused without the token, answered with it.
    use tonic_reflection::pb::v1::ServerReflectionRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    let channel = tonic::transport::Endpoint::from_shared(url.clone()).unwrap().connect().await.unwrap();
    let list = || ServerReflectionRequest { host: String::new(), message_request: Some(MessageRequest::ListServices(String::new())) };
    let mut open = ServerReflectionClient::new(channel.clone());
    let status = open.server_reflection_info(tokio_stream::iter([list()])).await.unwrap_err();
    assert_eq!(status.code(), Code::Unauthenticated, "{status:?}");
    let mut authed = ServerReflectionClient::with_interceptor(channel.clone(), BearerAuth::new(Some(TOKEN)).unwrap());
    let mut replies = authed.server_reflection_info(tokio_stream::iter([list()])).await.unwrap().into_inner();
    assert!(replies.message().await.unwrap().is_some());

    // Health, explicitly: SERVING without credentials.
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let reply =
        health.check(tonic_health::pb::HealthCheckRequest { service: tacsushi_server::SERVICE_NAME.into() }).await.unwrap().into_inner();
    assert_eq!(reply.status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_serves_the_client_library_and_refuses_plain_text() {
    let pki = pki();
    let tls_options = TlsOptions::from_pem(pki.server_cert.as_str(), pki.server_key.as_str(), None).unwrap();
    let server = start_secured(SecurityOptions { tls: Some(tls_options), ..SecurityOptions::default() }).await;
    let https = https(&server);

    // By IP (SAN 127.0.0.1), and by name with the override (SAN localhost).
    let (conn, spec) = ready(&https, tls(&pki.ca, None, None)).await;
    predict_once(&conn, &spec).await;
    let (conn, spec) = first_call(&https, tls(&pki.ca, None, Some("localhost"))).await.unwrap_or_else(|e| panic!("{e}"));
    predict_once(&conn, &spec).await;

    // A name the certificate does not carry, and a CA that did not sign it:
    // TLS errors that say what to pass, not "is the server running?".
    let err = first_call(&https, tls(&pki.ca, None, Some("robot.example"))).await.unwrap_err();
    assert_tls(&err, TlsFault::ServerNameMismatch, &["not valid for the name", "--tls-server-name", "robot.example"]);
    let err = first_call(&https, tls(&pki.rogue_ca, None, None)).await.unwrap_err();
    assert_tls(&err, TlsFault::UntrustedServerCertificate, &["not signed by the CA given with --tls-ca", "UnknownIssuer"]);

    // A plain-text client gets nowhere, and is told to use https:// (the
    // transport's own error is a racy mix of CANCELLED, UNKNOWN "transport
    // error" and INTERNAL "h2 protocol error": the probe decides). Several
    // tries, since the race differs each time.
    for _ in 0..5 {
        let plain = ConnectOptions { connect_timeout: Duration::from_secs(5), ..ConnectOptions::default() };
        let err = tokio::time::timeout(Duration::from_secs(20), first_call(&url(&server), plain)).await.expect("bounded").unwrap_err();
        assert_tls(&err, TlsFault::ServerRequiresTls, &["speaks TLS", "use https://", "--tls-ca"]);
    }
    // And a TLS client to a plain-text server.
    let plain_server = start_secured(SecurityOptions::default()).await;
    let err = first_call(&format!("https://{}", plain_server.addr), tls(&pki.ca, None, None)).await.unwrap_err();
    assert_tls(&err, TlsFault::ServerNotTls, &["use http://"]);
    plain_server.stop().await.unwrap();

    // https:// without a CA, and TLS options with http://, are refused before connecting.
    let err = PolicyConnection::connect(&https, ConnectOptions::default()).await.unwrap_err();
    assert!(matches!(err, ClientError::InvalidUrl { .. }) && err.to_string().contains("--tls-ca"), "{err}");
    let err = PolicyConnection::connect(&url(&server), tls(&pki.ca, None, None)).await.unwrap_err();
    assert!(matches!(err, ClientError::InvalidOptions(_)) && err.to_string().contains("https://"), "{err}");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mutual_tls_requires_a_certificate_from_the_client_ca() {
    let pki = pki();
    let tls_options = TlsOptions::from_pem(pki.server_cert.as_str(), pki.server_key.as_str(), Some(pki.ca.as_bytes().to_vec())).unwrap();
    assert!(tls_options.is_mutual());
    let server = start_secured(SecurityOptions { tls: Some(tls_options), ..SecurityOptions::default() }).await;
    let https = https(&server);

    let (conn, spec) = ready(&https, tls(&pki.ca, Some((&pki.client_cert, &pki.client_key)), None)).await;
    predict_once(&conn, &spec).await;

    // Without a certificate, or with one from another CA: the handshake fails
    // (with TLS 1.3 the client learns it on its first call). The error says
    // so and names --tls-cert, whether the server's alert arrived (certain)
    // or the connection just closed after the handshake (the alert lost to
    // a reset: likely, not certain). Several tries, since the race differs.
    let cases = [
        ("no certificate", None, TlsFault::ClientCertificateRequired, false),
        ("rogue certificate", Some((pki.rogue_cert.as_str(), pki.rogue_key.as_str())), TlsFault::ClientCertificateRefused, true),
    ];
    for (what, identity, certain, sent) in cases {
        for _ in 0..5 {
            let result =
                tokio::time::timeout(Duration::from_secs(20), first_call(&https, tls(&pki.ca, identity, None))).await.expect("bounded");
            let err = match result {
                Ok(_) => panic!("{what}: the server accepted the client"),
                Err(err) => err,
            };
            match &err {
                ClientError::Tls { fault, .. } => {
                    assert!(*fault == certain || *fault == TlsFault::ClosedAfterHandshake { client_certificate: sent }, "{what}: {err}");
                    assert_eq!(err.is_permanent(), *fault == certain, "{what}: {err}");
                    assert!(err.to_string().contains("--tls-cert") && err.to_string().contains("--tls-client-ca"), "{what}: {err}");
                }
                other => panic!("{what}: expected a TLS error, got {other}"),
            }
        }
    }
    server.stop().await.unwrap();
}

/// `err` is [`ClientError::Tls`] with `fault`, permanent, and its message holds every one of `words`.
fn assert_tls(err: &ClientError, fault: TlsFault, words: &[&str]) {
    match err {
        ClientError::Tls { fault: f, .. } if *f == fault => {}
        other => panic!("expected {fault:?}, got {other}"),
    }
    assert!(err.is_permanent() && !err.is_unavailable(), "{err}");
    let msg = err.to_string();
    for w in words {
        assert!(msg.contains(w), "{msg:?} should contain {w:?}");
    }
}

/// Runs the executor on the simulated hand against `server` for `seconds`.
async fn rollout(server: &str, connect: ConnectOptions, seconds: f64) -> tacsushi_executor::control::RunSummary {
    use tacsushi_executor::control::{self, RunConfig};
    use tacsushi_executor::sim::{CameraView, SimConfig, SimHand};
    let config = RunConfig {
        server: server.to_owned(),
        connect,
        duration: Duration::from_secs_f64(seconds),
        backoff_min: Duration::from_millis(50),
        backoff_max: Duration::from_millis(200),
        ..RunConfig::default()
    };
    tokio::task::spawn_blocking(move || {
        let hand = SimHand::new(SimConfig::default()).unwrap();
        let camera = Box::new(hand.camera(CameraView::top()));
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        control::run(config, Box::new(hand), camera, stop, None).unwrap_or_else(|e| panic!("{e}"))
    })
    .await
    .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_executor_stops_at_once_on_credentials_and_tls_it_cannot_use() {
    // Each of these used to hold and reconnect for the whole run, then exit 0.
    let pki = pki();
    let tls_options = TlsOptions::from_pem(pki.server_cert.as_str(), pki.server_key.as_str(), Some(pki.ca.as_bytes().to_vec())).unwrap();
    let server = start_secured(SecurityOptions { tls: Some(tls_options), ..token_security() }).await;
    let https = https(&server);
    let identity = Some((pki.client_cert.as_str(), pki.client_key.as_str()));
    ready(&https, ConnectOptions { token: Some(TOKEN.into()), ..tls(&pki.ca, identity, None) }).await;
    let cases = [
        ("no token", tls(&pki.ca, identity, None), &["UNAUTHENTICATED", "--token-file"][..]),
        ("wrong token", ConnectOptions { token: Some("guess".into()), ..tls(&pki.ca, identity, None) }, &["UNAUTHENTICATED"][..]),
        ("untrusted server", ConnectOptions { token: Some(TOKEN.into()), ..tls(&pki.rogue_ca, identity, None) }, &["--tls-ca"][..]),
        ("no client certificate", ConnectOptions { token: Some(TOKEN.into()), ..tls(&pki.ca, None, None) }, &["--tls-cert"][..]),
    ];
    for (what, connect, words) in cases {
        let s = rollout(&https, connect, 20.0).await;
        let why = s.stopped_because.clone().unwrap_or_default();
        for w in words {
            assert!(why.contains(w), "{what}: {why:?} should contain {w:?}");
        }
        // At once (a missing client certificate whose alert got lost is
        // only likely, so it stops after 3 such connections in a row).
        assert!(s.duration_s < 5.0, "{what}: {s:#?}");
        assert_eq!((s.chunks_received, s.sessions), (0, 0), "{what}");
        assert!(s.failure().is_some(), "{what}");
    }
    let s = rollout(&https, ConnectOptions { token: Some(TOKEN.into()), ..tls(&pki.ca, identity, None) }, 1.5).await;
    assert!(s.chunks_executed >= 1 && s.failure().is_none(), "{s:#?}");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_and_token_together() {
    let pki = pki();
    let tls_options = TlsOptions::from_pem(pki.server_cert.as_str(), pki.server_key.as_str(), None).unwrap();
    let server = start_secured(SecurityOptions { tls: Some(tls_options), ..token_security() }).await;
    let https = https(&server);
    let with = ConnectOptions { token: Some(TOKEN.into()), ..tls(&pki.ca, None, None) };
    let (conn, spec) = ready(&https, with).await;
    predict_once(&conn, &spec).await;
    assert_unauthenticated(first_call(&https, tls(&pki.ca, None, None)).await, "missing `authorization`");
    server.stop().await.unwrap();
}

#[test]
fn exposure_rule() {
    use Transport::{MutualTls, Plain, Tls};
    let loopback = ["127.0.0.1:50051", "127.8.9.10:1", "[::1]:50051", "[::ffff:127.0.0.1]:50051"];
    let exposed = ["0.0.0.0:50051", "[::]:50051", "192.168.1.5:50051", "[2001:db8::1]:50051"];
    // (transport, token, insecure) -> allowed on a non-loopback address
    let table = [
        (Plain, false, false, false),
        (Plain, true, false, true),
        (Tls, false, false, false),
        (Tls, true, false, true),
        (MutualTls, false, false, true),
        (MutualTls, true, false, true),
        (Plain, false, true, true),
        (Tls, false, true, true),
    ];
    for (transport, token, insecure, allowed_exposed) in table {
        for addr in loopback {
            let addr = addr.parse().unwrap();
            assert!(check_exposure(addr, transport, token, insecure).is_ok(), "{addr} {transport:?} token={token} insecure={insecure}");
        }
        for addr in exposed {
            let addr = addr.parse().unwrap();
            let result = check_exposure(addr, transport, token, insecure);
            assert_eq!(result.is_ok(), allowed_exposed, "{addr} {transport:?} token={token} insecure={insecure}: {result:?}");
            if let Err(e) = result {
                let msg = e.to_string();
                assert!(matches!(e, SecurityError::Exposed { .. }));
                assert!(msg.contains(&addr.to_string()), "{msg}");
                for fix in ["--listen 127.0.0.1", "--token-file", "--tls-client-ca", "--insecure"] {
                    assert!(msg.contains(fix), "{msg} should name {fix}");
                }
                assert_eq!(msg.contains("TLS without --tls-client-ca"), transport == Tls, "{msg}");
            }
        }
    }
}

#[test]
fn bad_files_and_tokens_are_named_precisely() {
    let pki = pki();
    let dir = tempfile::tempdir().unwrap();
    let write = |name: &str, text: &str| {
        let path = dir.path().join(name);
        std::fs::write(&path, text).unwrap();
        path
    };
    let cert = write("server.pem", &pki.server_cert);
    let key = write("server.key", &pki.server_key);
    let garbage = write("garbage.pem", "this is not PEM\n");
    let truncated = write("truncated.pem", &pki.server_cert[..pki.server_cert.len() / 2]);
    let other_key = write("client.key", &pki.client_key);
    let missing = dir.path().join("missing.pem");

    assert!(TlsOptions::from_files(&cert, &key, None).is_ok());
    let msg = |r: Result<TlsOptions, SecurityError>| r.unwrap_err().to_string();
    let shows = |m: &str, flag: &str, path: &Path| {
        assert!(m.contains(&format!("{flag} file {}", path.display())), "{m} should name {flag} and {}", path.display());
        assert!(!m.contains('\n'), "one line: {m}");
    };
    let m = msg(TlsOptions::from_files(&garbage, &key, None));
    shows(&m, "--tls-cert", &garbage);
    assert!(m.contains("no PEM `CERTIFICATE` block"), "{m}");
    let m = msg(TlsOptions::from_files(&truncated, &key, None));
    shows(&m, "--tls-cert", &truncated);
    assert!(m.contains("invalid PEM"), "{m}");
    let m = msg(TlsOptions::from_files(&cert, &garbage, None));
    shows(&m, "--tls-key", &garbage);
    assert!(m.contains("PRIVATE KEY"), "{m}");
    let m = msg(TlsOptions::from_files(&cert, &key, Some(&garbage)));
    shows(&m, "--tls-client-ca", &garbage);
    let m = msg(TlsOptions::from_files(&missing, &key, None));
    assert!(m.starts_with(&format!("cannot read --tls-cert file {}", missing.display())), "{m}");
    // A key that does not belong to the certificate.
    let m = msg(TlsOptions::from_files(&cert, &other_key, None));
    assert!(m.contains("--tls-cert") && m.contains("--tls-key") && m.contains("does not belong"), "{m}");

    let empty = write("empty.token", " \n");
    let err = BearerToken::from_file(&empty).unwrap_err().to_string();
    assert!(err.contains("--token-file") && err.contains("empty"), "{err}");
    let err = BearerToken::from_file_or_env(None, Some("")).unwrap_err().to_string();
    assert!(err.contains("TACSUSHI_TOKEN") && err.contains("empty"), "{err}");
    let good = write("good.token", &format!("{TOKEN}\n"));
    assert!(BearerToken::from_file_or_env(Some(&good), None).unwrap().is_some());
    let err = BearerToken::from_file_or_env(Some(&good), Some(TOKEN)).unwrap_err().to_string();
    assert!(err.contains("--token-file") && err.contains("TACSUSHI_TOKEN") && !err.contains(TOKEN), "{err}");

    // The client's flags report their files the same way.
    let args = tacsushi_client::ConnectArgs { tls_ca: Some(garbage.clone()), ..Default::default() };
    let err = args.to_options().unwrap_err().to_string();
    assert!(err.contains(&format!("--tls-ca file {}", garbage.display())), "{err}");
    let args = tacsushi_client::ConnectArgs {
        tls_ca: Some(cert.clone()),
        tls_cert: Some(cert.clone()),
        tls_key: Some(garbage.clone()),
        ..Default::default()
    };
    let err = args.to_options().unwrap_err().to_string();
    assert!(err.contains(&format!("--tls-key file {}", garbage.display())), "{err}");
    let _ = std::fs::remove_file(truncated);
}

/// A server with `limits` and metrics on 127.0.0.1:0, SERVING, with no
/// connection of the health check left open.
async fn start_limited(limits: ConnectionLimits) -> RunningServer {
    let mut options = server_options("tiny", workers());
    options.connections = limits;
    options.metrics_listen = Some("127.0.0.1:0".parse().unwrap());
    let server = start_server(options).await;
    wait_serving(&server).await;
    wait_for_metric(&server, "tacsushi_open_connections", |v| v == 0.0, "0").await;
    server
}

/// Opens `n` connections that never send a byte.
async fn silent_connections(server: &RunningServer, n: usize) -> Vec<TcpStream> {
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        out.push(TcpStream::connect(server.addr).await.expect("connect"));
    }
    out
}

/// Reads (and discards the server's SETTINGS) until the server closes the
/// connection; false if it is still open after `limit`.
async fn closed_by_server(stream: &mut TcpStream, limit: Duration) -> bool {
    let mut buf = [0u8; 1024];
    tokio::time::timeout(limit, async {
        loop {
            match stream.read(&mut buf).await {
                Ok(0) | Err(_) => return,
                Ok(_) => {}
            }
        }
    })
    .await
    .is_ok()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn silent_plaintext_connections_are_closed_after_the_handshake_timeout() {
    let timeout = Duration::from_millis(500);
    let server = start_limited(ConnectionLimits { handshake_timeout: timeout, ..ConnectionLimits::default() }).await;
    let started = std::time::Instant::now();
    let mut silent = silent_connections(&server, 20).await;
    for (i, stream) in silent.iter_mut().enumerate() {
        assert!(closed_by_server(stream, Duration::from_secs(10)).await, "silent connection {i} still open after 10 s");
    }
    assert!(started.elapsed() >= timeout - Duration::from_millis(50), "closed before the deadline: {:?}", started.elapsed());
    wait_for_metric(&server, "tacsushi_handshake_timeouts_total", |v| v == 20.0, "20").await;
    wait_for_metric(&server, "tacsushi_open_connections", |v| v == 0.0, "0").await;

    // A client that sent its preface may then stay quiet past the timeout.
    let client = PolicyConnection::connect(&url(&server), ConnectOptions::default()).await.expect("connect");
    client.spec().await.expect("first call");
    tokio::time::sleep(timeout * 3).await;
    client.spec().await.expect("call after a quiet spell");
    let text = scrape(&server).await;
    assert_eq!(sample(&text, "tacsushi_handshake_timeouts_total"), Some(20.0), "the real client was never cut");
    assert_eq!(sample(&text, "tacsushi_open_connections"), Some(1.0));
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_beyond_max_connections_are_closed_at_once_and_counted() {
    let limits = ConnectionLimits { max_connections: 3, handshake_timeout: Duration::from_secs(60) };
    let server = start_limited(limits).await;
    let mut silent = silent_connections(&server, 3).await;
    wait_for_metric(&server, "tacsushi_open_connections", |v| v == 3.0, "3").await;
    let mut extra = silent_connections(&server, 2).await;
    for (i, stream) in extra.iter_mut().enumerate() {
        assert!(closed_by_server(stream, Duration::from_secs(5)).await, "connection {} beyond the cap was kept", i + 4);
    }
    wait_for_metric(&server, "tacsushi_connections_refused_total", |v| v == 2.0, "2").await;
    // The three admitted ones are still open (the handshake timeout is a minute).
    for (i, stream) in silent.iter_mut().enumerate() {
        assert!(!closed_by_server(stream, Duration::from_millis(200)).await, "admitted connection {i} was closed");
    }
    // Once they go, a real client gets in.
    drop(silent);
    wait_for_metric(&server, "tacsushi_open_connections", |v| v == 0.0, "0").await;
    let client = PolicyConnection::connect(&url(&server), ConnectOptions::default()).await.expect("connect after the cap freed up");
    client.spec().await.expect("GetSpec");
    server.stop().await.unwrap();
}
