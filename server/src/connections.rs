//! The gRPC port's accept loop: who gets a connection slot, and for how long
//! a connection that does not behave like a client keeps one.
//!
//! tonic's own accept loop (`TcpIncoming`) keeps every connection for as long
//! as the peer keeps it open, and hyper waits for the HTTP/2 preface without a
//! timer (its keep-alive pings start only after it). A peer that connects and
//! sends nothing therefore held a socket forever, and enough of them used up
//! the process's file descriptors. A first cap on open connections fixed that,
//! but let anyone fill it: 256 sockets that sent the 24-byte preface and
//! nothing else locked every real client out until hyper's keep-alive gave up
//! on them, about half a minute, round after round (issue 27). Now a
//! connection goes through two phases, each with its own slots:
//!
//! - **Handshake**: from `accept` until the client's HTTP/2 preface *and* its
//!   first frame (the SETTINGS frame the preface must end with) have arrived
//!   on plain text, or until the TLS handshake is done under TLS. At most
//!   [`ConnectionLimits::max_connections`] are in it at once, and each gets
//!   [`ConnectionLimits::handshake_timeout`] (plain text here; the TLS
//!   handshake through tonic's `ServerTlsConfig::timeout`), then it is closed
//!   and counted in `tacsushi_handshake_timeouts_total`.
//! - **Established**: counted against `max_connections`. A connection that
//!   has made no authenticated request (a Policy or reflection call that
//!   passed the token check; any such call without a token) is *idle*: once
//!   it is older than [`ConnectionAdmission::evict_idle_after`] it is closed
//!   to make room when a new connection needs its slot, the oldest first.
//!   Under TLS the HTTP/2 preface is not seen here (the bytes are records),
//!   so a TLS connection is established at the end of its TLS handshake and
//!   idle until its first request; the rule is the same.
//!
//! When every slot of a phase is taken by connections that are younger than
//! `evict_idle_after` or (established) have made a request, the new
//! connection is closed instead and counted in
//! `tacsushi_connections_refused_total`. A flood of connections that never
//! make a request therefore keeps a client out for at most `evict_idle_after`,
//! and only while it keeps opening new ones; a client that made a request is
//! never closed to make room.
//!
//! Besides, one peer address (an IPv4 address, or an IPv6 /64: one host's
//! share) has at most [`ConnectionAdmission::max_per_peer`] connections in
//! both phases together, so one host cannot fill the server by itself. A peer
//! at its cap gets room only from its own connections, by the same rule (its
//! oldest without a request, once past `evict_idle_after`); failing that the
//! new connection is closed at once and counted as refused.
//!
//! tonic hands a connection to hyper by calling [`Connected::connect_info`]
//! on it, after the TLS handshake when there is one: that call ends the
//! handshake phase under TLS. The request side reaches this module through
//! [`Vouched`], the interceptor in front of the token check, which finds the
//! connection by its two addresses.

use std::collections::{BTreeMap, HashMap};
use std::io;
use std::net::{IpAddr, Ipv6Addr, SocketAddr};
use std::pin::Pin;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::{Arc, Mutex, PoisonError, RwLock};
use std::task::{Context, Poll, Waker};
use std::time::{Duration, Instant};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::mpsc;
use tokio::time::Sleep;
use tokio_stream::wrappers::ReceiverStream;
use tonic::service::Interceptor;
use tonic::transport::server::{Connected, TcpConnectInfo};

use crate::metrics::{Metrics, OpenConnection};

/// Default of [`ConnectionLimits::max_connections`]: far more than the robots
/// and tools one policy server has, well under the usual 1024 descriptors
/// (see [`default_max_connections`] for a lower limit).
pub const DEFAULT_MAX_CONNECTIONS: usize = 256;

/// [`DEFAULT_MAX_CONNECTIONS`], or a quarter of the process's open-file limit
/// when that is lower: as many connections again may be in their handshake,
/// and the other half of the descriptors is left for the runtime, the model's
/// files and the metrics endpoint, so that full slots cannot make `accept`
/// (or anything else) fail for want of descriptors.
pub fn default_max_connections() -> usize {
    open_file_limit().map_or(DEFAULT_MAX_CONNECTIONS, |limit| DEFAULT_MAX_CONNECTIONS.min((limit / 4).max(1)))
}

/// The soft `RLIMIT_NOFILE`, read from `/proc/self/limits` (Linux); `None`
/// where that file does not exist or says "unlimited".
fn open_file_limit() -> Option<usize> {
    let limits = std::fs::read_to_string("/proc/self/limits").ok()?;
    parse_open_file_limit(&limits)
}

fn parse_open_file_limit(limits: &str) -> Option<usize> {
    let line = limits.lines().find(|l| l.starts_with("Max open files"))?;
    line["Max open files".len()..].split_whitespace().next()?.parse().ok()
}

/// Default of [`ConnectionLimits::handshake_timeout`]: generous for a real
/// client on a slow link, short for a socket that will never speak.
pub const DEFAULT_HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// Default of [`ConnectionAdmission::max_per_peer`]: a robot holds one or two
/// connections and a tool host a few dozen; a quarter of the default
/// `--max-connections`, so that no single host fills the server.
pub const DEFAULT_MAX_PER_PEER: usize = 64;

/// Default of [`ConnectionAdmission::evict_idle_after`]. A gRPC client sends
/// its preface, SETTINGS and first call back to back (tonic, grpc-go and
/// grpcio connect because a call is waiting), so one second is several round
/// trips of a TLS 1.3 handshake plus the call even at a 200 ms round trip;
/// and it is the longest a flood of silent connections keeps a new client
/// out. A client that connects ahead of its first call and is closed for it
/// reconnects on that call (tonic's channel does so by itself).
pub const DEFAULT_EVICT_IDLE_AFTER: Duration = Duration::from_secs(1);

/// After an accept error that is not about one connection (out of file
/// descriptors, for example), wait this long before accepting again rather
/// than spin on the same error.
const ACCEPT_BACKOFF: Duration = Duration::from_millis(100);

/// Least time between two warnings about refused or evicted connections or
/// accept errors.
const WARN_EVERY: Duration = Duration::from_secs(10);

/// Limits on the gRPC port's connections.
#[derive(Debug, Clone, Copy)]
pub struct ConnectionLimits {
    /// Established connections open at once, at least 1; as many again may
    /// be in their handshake (see the [module](self) documentation).
    pub max_connections: usize,
    /// Time a new connection gets to send the HTTP/2 preface and its first
    /// SETTINGS frame (plain text) or to complete the TLS handshake.
    pub handshake_timeout: Duration,
}

impl Default for ConnectionLimits {
    fn default() -> Self {
        Self { max_connections: default_max_connections(), handshake_timeout: DEFAULT_HANDSHAKE_TIMEOUT }
    }
}

/// Who keeps a slot when the slots of [`ConnectionLimits`] run out.
#[derive(Debug, Clone, Copy)]
pub struct ConnectionAdmission {
    /// Connections (in their handshake or established) one peer address may
    /// have open at once, at least 1: an IPv4 address, or an IPv6 /64. At the
    /// cap, a new one takes the place of the peer's own oldest idle one (past
    /// `evict_idle_after`) or is closed. Behind a balancer every connection
    /// comes from its address: raise this to `max_connections` there.
    pub max_per_peer: usize,
    /// A connection that has made no authenticated request this long after
    /// it was accepted is closed, oldest first, when a new connection needs
    /// its slot.
    pub evict_idle_after: Duration,
}

impl Default for ConnectionAdmission {
    fn default() -> Self {
        Self { max_per_peer: DEFAULT_MAX_PER_PEER, evict_idle_after: DEFAULT_EVICT_IDLE_AFTER }
    }
}

/// Accepts on `listener` in a task of its own and yields the connections
/// admitted by `admission`, for `serve_with_incoming_shutdown`. `plain_text`:
/// the bytes read are HTTP/2 (not TLS records), so the preface is read here
/// and timed. The task, and with it the listening socket, ends when the
/// stream is dropped.
pub(crate) fn incoming(
    listener: TcpListener,
    admission: Arc<Admission>,
    plain_text: bool,
    metrics: Arc<Metrics>,
) -> ReceiverStream<io::Result<Connection>> {
    // Hand-off only: the slots are the admission's, not this buffer.
    let (tx, rx) = mpsc::channel(4);
    tokio::spawn(async move {
        loop {
            let accepted = tokio::select! {
                accepted = listener.accept() => accepted,
                _ = tx.closed() => return,
            };
            let (stream, peer) = match accepted {
                Ok(accepted) => accepted,
                Err(e) if is_about_one_connection(&e) => continue,
                Err(e) => {
                    if admission.warn_due(|w| &mut w.accept) {
                        tracing::warn!(error = %e, "cannot accept connections; retrying (out of file descriptors? see --max-connections)");
                    }
                    tokio::select! {
                        _ = tokio::time::sleep(ACCEPT_BACKOFF) => continue,
                        _ = tx.closed() => return,
                    }
                }
            };
            let local = stream.local_addr().ok();
            let (tracked, evicted) = match admission.accept(local, peer, Instant::now()) {
                Ok(admitted) => admitted,
                Err(refusal) => {
                    metrics.connection_refused();
                    if admission.warn_due(|w| &mut w.refused) {
                        tracing::warn!(%peer, "connection refused: {refusal} (tacsushi_connections_refused_total counts refusals)");
                    }
                    drop(stream);
                    continue;
                }
            };
            if evicted.handshake && admission.warn_due(|w| &mut w.evicted) {
                tracing::warn!(
                    %peer, "closed the oldest connection still in its handshake to admit this one: --max-connections are \
                     in their handshake (a flood of silent connections?)"
                );
            }
            if evicted.own {
                tracing::debug!(%peer, "closed this peer's oldest idle connection: it had --max-connections-per-peer open");
            }
            // Nagle plus delayed ACKs would add tens of milliseconds to small replies.
            if let Err(e) = stream.set_nodelay(true) {
                tracing::debug!(%peer, error = %e, "cannot set TCP_NODELAY");
            }
            let handshake = plain_text.then(|| Handshake {
                preface: PrefaceReader::default(),
                deadline: Box::pin(tokio::time::sleep(admission.limits.handshake_timeout)),
            });
            let connection = Connection {
                stream,
                tracked,
                admission: admission.clone(),
                handshake,
                plain_text,
                _open: metrics.connection_opened(),
                metrics: metrics.clone(),
            };
            if tx.send(Ok(connection)).await.is_err() {
                return;
            }
        }
    });
    ReceiverStream::new(rx)
}

/// When each kind of warning was last logged, for the accept loop and the
/// ends of handshakes alike ([`Admission::warn_due`]): one refusal or
/// eviction warning per [`WARN_EVERY`], wherever it happened.
#[derive(Debug, Default)]
struct Warned {
    accept: Option<Instant>,
    refused: Option<Instant>,
    evicted: Option<Instant>,
}

/// True (and remembered) when the warning last logged at `last` is due again.
fn due(last: &mut Option<Instant>) -> bool {
    let now = Instant::now();
    let due = last.is_none_or(|t| now.duration_since(t) >= WARN_EVERY);
    if due {
        *last = Some(now);
    }
    due
}

/// Errors of `accept` that concern the connection being accepted, not the
/// listener: skip it and accept the next one.
fn is_about_one_connection(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::ConnectionAborted | io::ErrorKind::ConnectionReset | io::ErrorKind::Interrupted | io::ErrorKind::WouldBlock
    )
}

mod admission;
mod stream;

use admission::{ACTIVE, Tracked};
pub(crate) use admission::{Admission, Vouched};
pub(crate) use stream::Connection;
use stream::{Handshake, PrefaceReader};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_open_file_limit_is_read_from_proc_self_limits() {
        let text = "Limit                     Soft Limit           Hard Limit           Units     \n\
                    Max processes             63432                63432                processes \n\
                    Max open files            128                  524288               files     \n";
        assert_eq!(parse_open_file_limit(text), Some(128));
        assert_eq!(parse_open_file_limit("Max open files            unlimited            unlimited            files"), None);
        assert_eq!(parse_open_file_limit(""), None);
    }
}
