//! The gRPC port stays reachable for real clients under a flood of
//! connections that never make a request (issue 27, item 5), end to end on
//! 127.0.0.1 with the `tiny` package and a bearer token:
//!
//! - 1,000 connections that send only the HTTP/2 preface stay in their
//!   handshake: they never take an established slot, and once idle past
//!   `--evict-idle-after` the oldest gives way to each newcomer;
//! - 1,000 that send the preface and SETTINGS (a finished handshake) and then
//!   nothing take the established slots, but, idle past `--evict-idle-after`,
//!   are closed for a newcomer, while a client that made a call never is;
//! - with the default per-peer cap, one address holds at most 64 of them and
//!   a client from another address gets in at once, without any eviction;
//! - under TLS, connections that finish the TLS handshake (and HTTP/2's) and
//!   then call nothing are established and give way the same.
//!
//! In the first two the per-peer cap is raised, since every connection of a
//! test comes from 127.0.0.1; the third floods from 127.0.0.2. Each test holds
//! up to 1,000 client sockets while the server holds its own ends: the soft
//! open-file limit is raised for it (at most to the hard limit; the flood is
//! made smaller, saying so, where even that is too low). The tests run one at
//! a time (their floods would compete for the cores and descriptors).

use std::net::{IpAddr, SocketAddr};
use std::time::{Duration, Instant};

use rcgen::ExtendedKeyUsagePurpose;
use tacsushi_client::{ConnectOptions, PolicyConnection};
use tacsushi_model::WorkerConfig;
use tacsushi_server::security::{BearerToken, TlsOptions};
use tacsushi_server::{ConnectionAdmission, ConnectionLimits, RunningServer, SecurityOptions};
use tacsushi_tests::{sample, scrape, server_options, start_server, url, wait_for_metric, wait_serving};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpSocket, TcpStream};

#[path = "support/pki.rs"]
mod pki;
use pki::{new_ca, new_leaf, tls};

const TOKEN: &str = "connection-limits-test-token";

/// Connections each flood opens.
const FLOOD: usize = 1000;

/// `--max-connections` of these tests: the default where `ulimit -n` allows it.
const MAX_CONNECTIONS: usize = 256;

/// What a real client may be kept out for: issue 27's bound.
const KEPT_OUT_AT_MOST: Duration = Duration::from_secs(1);

/// The HTTP/2 client preface, and an empty SETTINGS frame (what must follow it).
const PREFACE: &[u8] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n";
const EMPTY_SETTINGS: &[u8] = &[0, 0, 0, 0x4, 0, 0, 0, 0, 0];

/// One flood at a time.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// Raises the soft open-file limit for a flood of `FLOOD` sockets, whose
/// server ends (at most twice `--max-connections`), the runtime's and the
/// model's descriptors also count; returns the flood size the limit allows.
fn flood_size() -> usize {
    let needed = (2 * FLOOD + 2 * MAX_CONNECTIONS + 512) as libc::rlim_t;
    let mut limit = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit/setrlimit only read and write the struct passed.
    let got = unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut limit) };
    assert_eq!(got, 0, "getrlimit: {}", std::io::Error::last_os_error());
    if limit.rlim_cur < needed {
        let raised = libc::rlimit { rlim_cur: needed.min(limit.rlim_max), rlim_max: limit.rlim_max };
        // SAFETY: as above.
        if unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &raised) } == 0 {
            limit = raised;
        }
    }
    if limit.rlim_cur >= needed {
        return FLOOD;
    }
    let fits = (limit.rlim_cur as usize).saturating_sub(2 * MAX_CONNECTIONS + 512) / 2;
    eprintln!(
        "open-file limit {} (hard {}) is below the {needed} a flood of {FLOOD} needs: flooding with {fits} connections",
        limit.rlim_cur, limit.rlim_max
    );
    assert!(fits > MAX_CONNECTIONS, "the open-file limit leaves no room for a flood larger than --max-connections");
    fits
}

fn workers() -> WorkerConfig {
    WorkerConfig { workers: 1, max_batch: 1, queue_capacity: 16, ..WorkerConfig::default() }
}

/// A server with a token, metrics, `MAX_CONNECTIONS` and `admission`,
/// SERVING, with no connection of the health check left open.
async fn start(admission: ConnectionAdmission) -> RunningServer {
    start_with(admission, MAX_CONNECTIONS, None).await
}

/// [`start`] with `max_connections`, and TLS when `tls` is given.
async fn start_with(admission: ConnectionAdmission, max_connections: usize, tls: Option<TlsOptions>) -> RunningServer {
    let mut options = server_options("tiny", workers());
    let token = Some(BearerToken::new(TOKEN, "test").unwrap());
    options.security = SecurityOptions { token, tls, ..SecurityOptions::default() };
    options.connections = ConnectionLimits { max_connections, ..ConnectionLimits::default() };
    options.admission = admission;
    options.metrics_listen = Some("127.0.0.1:0".parse().unwrap());
    let plain = options.security.tls.is_none();
    let server = start_server(options).await;
    // Health over plain text only (the TLS test waits with a first call instead).
    if plain {
        wait_serving(&server).await;
    }
    wait_for_metric(&server, "tacsushi_open_connections", |v| v == 0.0, "0").await;
    server
}

/// Opens `n` connections from `source` that send `first` and then nothing,
/// and keeps them (those the server closes too: their sockets stay held).
async fn flood(to: SocketAddr, source: IpAddr, n: usize, first: &[u8]) -> Vec<TcpStream> {
    let started = Instant::now();
    let mut held = Vec::with_capacity(n);
    for i in 0..n {
        let socket = TcpSocket::new_v4().expect("socket");
        socket.bind(SocketAddr::new(source, 0)).unwrap_or_else(|e| panic!("bind {source}: {e}"));
        let mut stream = socket.connect(to).await.unwrap_or_else(|e| panic!("flood connection {i}: {e}"));
        // A connection the server refused may fail here; it is held all the same.
        let _ = stream.write_all(first).await;
        held.push(stream);
    }
    eprintln!("flood of {n} from {source} opened in {:?}", started.elapsed());
    held
}

/// How long an authenticated client takes from its first try to its first
/// answered call, retrying refused connections; fails past 20 s.
async fn time_to_first_call(server: &RunningServer) -> (Duration, PolicyConnection, usize) {
    let opts = ConnectOptions { token: Some(TOKEN.into()), connect_timeout: Duration::from_secs(2), ..ConnectOptions::default() };
    time_to_first_call_at(&url(server), opts).await
}

/// [`time_to_first_call`] at `url` with `opts`.
async fn time_to_first_call_at(url: &str, opts: ConnectOptions) -> (Duration, PolicyConnection, usize) {
    let started = Instant::now();
    let mut tries = 0;
    loop {
        tries += 1;
        let attempt = async {
            let conn = PolicyConnection::connect(url, opts.clone()).await?;
            conn.spec().await?;
            Ok::<_, tacsushi_client::ClientError>(conn)
        };
        match attempt.await {
            Ok(conn) => return (started.elapsed(), conn, tries),
            Err(e) => {
                assert!(started.elapsed() < Duration::from_secs(20), "kept out for 20 s ({tries} tries): {e}");
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
        }
    }
}

fn loopback() -> IpAddr {
    IpAddr::from([127, 0, 0, 1])
}

/// Admission for the eviction tests: the per-peer cap out of the way (every
/// connection comes from 127.0.0.1), the idle grace at its default.
fn no_peer_cap() -> ConnectionAdmission {
    ConnectionAdmission { max_per_peer: 100_000, ..ConnectionAdmission::default() }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_preface_only_connections_do_not_keep_an_authenticated_client_out() {
    let _serial = SERIAL.lock().await;
    let n = flood_size();
    let admission = no_peer_cap();
    let server = start(admission).await;
    // Every established slot taken first, by connections that finish their
    // handshake (preface and SETTINGS) and then call nothing.
    let handshake: Vec<u8> = [PREFACE, EMPTY_SETTINGS].concat();
    let established = flood(server.addr, loopback(), MAX_CONNECTIONS, &handshake).await;
    wait_for_metric(&server, "tacsushi_open_connections", |v| v == MAX_CONNECTIONS as f64, "--max-connections").await;
    let refused_total = |text: &str| sample(text, "tacsushi_connections_refused_total").unwrap_or(0.0);
    assert_eq!(refused_total(&scrape(&server).await), 0.0, "a connection of the first flood was refused its slot");
    let preface_only = flood(server.addr, loopback(), n, PREFACE).await;
    let idle_since = Instant::now();
    // The preface-only flood stays in the handshake phase and fills its slots
    // beside the established ones (the rest of the flood was refused, or
    // evicted flood connections older than the grace if it took longer). Had
    // the preface ended a handshake, the flood would have been refused at the
    // full established slots, or closed them, never both phases full.
    wait_for_metric(&server, "tacsushi_open_connections", |v| v == (2 * MAX_CONNECTIONS) as f64, "both phases full").await;
    let refused = refused_total(&scrape(&server).await);
    // Idle: sent nothing more for --evict-idle-after.
    tokio::time::sleep(admission.evict_idle_after.saturating_sub(idle_since.elapsed())).await;

    let (took, conn, tries) = time_to_first_call(&server).await;
    assert!(took < KEPT_OUT_AT_MOST, "{n} idle preface-only connections kept the client out for {took:?} ({tries} tries)");
    // Calls go on (its connection is past its handshake, and has made a request).
    conn.spec().await.expect("a second call");
    eprintln!("{n} preface-only connections ({refused} refused): first call after {took:?}, {tries} tries");
    drop((established, preface_only));
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_established_connections_give_way_to_a_client_which_is_then_never_evicted() {
    let _serial = SERIAL.lock().await;
    let n = flood_size();
    let admission = no_peer_cap();
    let server = start(admission).await;
    let handshake: Vec<u8> = [PREFACE, EMPTY_SETTINGS].concat();
    let first = flood(server.addr, loopback(), n, &handshake).await;
    let idle_since = Instant::now();
    // Every established slot is taken by the flood.
    wait_for_metric(&server, "tacsushi_open_connections", |v| v == MAX_CONNECTIONS as f64, "--max-connections").await;
    tokio::time::sleep(admission.evict_idle_after.saturating_sub(idle_since.elapsed())).await;

    let (took, conn, tries) = time_to_first_call(&server).await;
    assert!(took < KEPT_OUT_AT_MOST, "{n} idle established connections kept the client out for {took:?} ({tries} tries)");
    eprintln!("{n} established idle connections: first call after {took:?}, {tries} tries");

    // The client has made a call: a second flood, idle past the grace and
    // evicting the first flood's connections, never closes the client's.
    let spec = conn.spec().await.expect("spec");
    let names = spec.actuators.iter().map(|a| a.name.clone()).collect();
    let session = conn.open_session("shape the rice ball", names).await.expect("session");
    let second = flood(server.addr, loopback(), n, &handshake).await;
    wait_for_metric(&server, "tacsushi_open_connections", |v| v == MAX_CONNECTIONS as f64, "--max-connections").await;
    tokio::time::sleep(admission.evict_idle_after).await;
    let third = flood(server.addr, loopback(), n, &handshake).await;
    wait_for_metric(&server, "tacsushi_open_connections", |v| v == MAX_CONNECTIONS as f64, "--max-connections").await;
    // The session's stream is on the client's connection: it is still open.
    let events = tokio::time::timeout(Duration::from_secs(10), session.close()).await.expect("session close hung");
    events.expect("the client's connection was closed under the floods");
    conn.spec().await.expect("a call after the floods");
    drop((first, second, third));
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_address_gets_at_most_its_share_and_others_get_in_at_once() {
    let _serial = SERIAL.lock().await;
    let n = flood_size();
    // The default per-peer cap, and no eviction within the test's time: the
    // cap alone keeps the client's way open.
    let admission = ConnectionAdmission { evict_idle_after: Duration::from_secs(600), ..ConnectionAdmission::default() };
    let server = start(admission).await;
    let flooder = IpAddr::from([127, 0, 0, 2]);
    let handshake: Vec<u8> = [PREFACE, EMPTY_SETTINGS].concat();
    let _flood = flood(server.addr, flooder, n, &handshake).await;
    let cap = admission.max_per_peer;
    wait_for_metric(&server, "tacsushi_connections_refused_total", |v| v == (n - cap) as f64, "the flood beyond the cap").await;
    wait_for_metric(&server, "tacsushi_open_connections", |v| v == cap as f64, "the cap").await;

    let (took, conn, tries) = time_to_first_call(&server).await;
    assert_eq!(tries, 1, "the client from 127.0.0.1 was refused while 127.0.0.2 held its share");
    assert!(took < KEPT_OUT_AT_MOST, "first call after {took:?}");
    eprintln!("{n} connections from {flooder}, {cap} admitted: first call from 127.0.0.1 after {took:?}");
    conn.spec().await.expect("a second call");
    server.stop().await.unwrap();
}

/// A throw-away CA and a server certificate for 127.0.0.1 from it (PEM):
/// (CA, certificate, key).
fn test_pki() -> (String, String, String) {
    let (ca, issuer) = new_ca("connection limits test CA");
    let (cert, key) = new_leaf(&issuer, &["127.0.0.1", "localhost"], ExtendedKeyUsagePurpose::ServerAuth);
    (ca, cert, key)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn under_tls_idle_connections_past_both_handshakes_give_way_too() {
    let _serial = SERIAL.lock().await;
    // TLS handshakes cost more than plain connections: a smaller house,
    // flooded three times over.
    let max_connections = 16;
    let (ca, cert, key) = test_pki();
    let server_tls = TlsOptions::from_pem(cert.as_str(), key.as_str(), None).unwrap();
    let admission = no_peer_cap();
    let server = start_with(admission, max_connections, Some(server_tls)).await;
    let https = format!("https://{}", server.addr);
    let tls_only = tls(&ca, None, None);
    let client = ConnectOptions { token: Some(TOKEN.into()), ..tls_only.clone() };
    // Warm (a first call answered), then no connection left open.
    drop(time_to_first_call_at(&https, client.clone()).await);
    wait_for_metric(&server, "tacsushi_open_connections", |v| v == 0.0, "0").await;

    // Clients that connect (TLS, then HTTP/2's preface and SETTINGS) and call nothing.
    let mut idle = Vec::new();
    for _ in 0..3 * max_connections {
        if let Ok(conn) = PolicyConnection::connect(&https, tls_only.clone()).await {
            idle.push(conn);
        }
    }
    let idle_since = Instant::now();
    wait_for_metric(&server, "tacsushi_open_connections", |v| v == max_connections as f64, "--max-connections").await;
    tokio::time::sleep(admission.evict_idle_after.saturating_sub(idle_since.elapsed())).await;

    let (took, conn, tries) = time_to_first_call_at(&https, client).await;
    assert!(took < KEPT_OUT_AT_MOST, "{} idle TLS connections kept the client out for {took:?} ({tries} tries)", idle.len());
    eprintln!("{} idle TLS connections: first call after {took:?}, {tries} tries", idle.len());
    conn.spec().await.expect("a second call");
    drop(idle);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn under_tls_a_connection_leaves_the_handshake_phase_with_its_tls_handshake() {
    let _serial = SERIAL.lock().await;
    // No eviction within the test: the slots alone are counted.
    let max_connections = 4;
    let admission = ConnectionAdmission { max_per_peer: 100_000, evict_idle_after: Duration::from_secs(600) };
    let (ca, cert, key) = test_pki();
    let server_tls = TlsOptions::from_pem(cert.as_str(), key.as_str(), None).unwrap();
    let server = start_with(admission, max_connections, Some(server_tls)).await;
    let https = format!("https://{}", server.addr);
    let tls_only = tls(&ca, None, None);
    drop(time_to_first_call_at(&https, ConnectOptions { token: Some(TOKEN.into()), ..tls_only.clone() }).await);
    wait_for_metric(&server, "tacsushi_open_connections", |v| v == 0.0, "0").await;

    // Three times the slots of TLS clients that call nothing: the first four
    // take the established slots; the others are refused once their TLS
    // handshake is done (a refused client may try again within its connect,
    // so the refusals are not counted here).
    let mut idle = Vec::new();
    for _ in 0..3 * max_connections {
        if let Ok(conn) = PolicyConnection::connect(&https, tls_only.clone()).await {
            idle.push(conn);
        }
    }
    wait_for_metric(&server, "tacsushi_open_connections", |v| v == max_connections as f64, "--max-connections").await;
    // So the handshake phase is empty: as many silent sockets all fit in it
    // (were the TLS clients still in it, they would be refused at once).
    let mut silent = Vec::new();
    for _ in 0..max_connections {
        silent.push(TcpStream::connect(server.addr).await.expect("connect"));
    }
    wait_for_metric(&server, "tacsushi_open_connections", |v| v == (2 * max_connections) as f64, "both phases full").await;
    for (i, stream) in silent.iter_mut().enumerate() {
        let mut byte = [0u8; 1];
        let read = tokio::time::timeout(Duration::from_millis(200), stream.read(&mut byte)).await;
        assert!(read.is_err(), "silent socket {i} was closed: {read:?}");
    }
    drop((idle, silent));
    server.stop().await.unwrap();
}
