//! The gRPC port's accept loop: a cap on concurrent connections and, on plain
//! text, a deadline for the HTTP/2 client preface.
//!
//! tonic's own accept loop (`TcpIncoming`) keeps every connection for as long
//! as the peer keeps it open, and hyper waits for the HTTP/2 preface without a
//! timer (its keep-alive pings start only after it). A peer that connects and
//! sends nothing therefore held a socket forever, and enough of them used up
//! the process's file descriptors, locking out real clients. Here:
//!
//! - at most [`ConnectionLimits::max_connections`] connections are open at
//!   once (TLS handshakes in progress included); one more is accepted and
//!   closed at once, and counted in `tacsushi_connections_refused_total`;
//! - on plain text, a connection that has not sent the 24-byte preface within
//!   [`ConnectionLimits::handshake_timeout`] is closed, and counted in
//!   `tacsushi_handshake_timeouts_total`. With TLS the same timeout bounds the
//!   TLS handshake (tonic's `ServerTlsConfig::timeout`); the preface inside TLS
//!   is not timed (see the README), the cap still bounds such connections.

use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore, mpsc};
use tokio::time::Sleep;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::server::{Connected, TcpConnectInfo};

use crate::metrics::{Metrics, OpenConnection};

/// Default of [`ConnectionLimits::max_connections`]: far more than the robots
/// and tools one policy server has, well under the usual 1024 descriptors
/// (see [`default_max_connections`] for a lower limit).
pub const DEFAULT_MAX_CONNECTIONS: usize = 256;

/// [`DEFAULT_MAX_CONNECTIONS`], or half the process's open-file limit when
/// that is lower: the other half is left for the runtime, the model's files
/// and the metrics endpoint, so a full house of connections cannot make
/// `accept` (or anything else) fail for want of descriptors.
pub fn default_max_connections() -> usize {
    open_file_limit().map_or(DEFAULT_MAX_CONNECTIONS, |limit| DEFAULT_MAX_CONNECTIONS.min((limit / 2).max(1)))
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

/// Length of the HTTP/2 client connection preface (`PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n`).
const PREFACE_LEN: usize = 24;

/// After an accept error that is not about one connection (out of file
/// descriptors, for example), wait this long before accepting again rather
/// than spin on the same error.
const ACCEPT_BACKOFF: Duration = Duration::from_millis(100);

/// Least time between two warnings about refused connections or accept errors.
const WARN_EVERY: Duration = Duration::from_secs(10);

/// Limits on the gRPC port's connections.
#[derive(Debug, Clone, Copy)]
pub struct ConnectionLimits {
    /// Connections open at once, at least 1; one more is closed at once.
    pub max_connections: usize,
    /// Time a new connection gets to send the HTTP/2 preface (plain text) or
    /// to complete the TLS handshake.
    pub handshake_timeout: Duration,
}

impl Default for ConnectionLimits {
    fn default() -> Self {
        Self { max_connections: default_max_connections(), handshake_timeout: DEFAULT_HANDSHAKE_TIMEOUT }
    }
}

/// Accepts on `listener` in a task of its own and yields the connections
/// admitted under `limits`, for `serve_with_incoming_shutdown`. `time_preface`:
/// apply the preface deadline (plain text only: under TLS the bytes read are
/// TLS records). The task, and with it the listening socket, ends when the
/// stream is dropped.
pub(crate) fn incoming(
    listener: TcpListener,
    limits: ConnectionLimits,
    time_preface: bool,
    metrics: Arc<Metrics>,
) -> ReceiverStream<io::Result<Connection>> {
    // Hand-off only: the cap is the semaphore, not this buffer.
    let (tx, rx) = mpsc::channel(4);
    let slots = Arc::new(Semaphore::new(limits.max_connections.clamp(1, Semaphore::MAX_PERMITS)));
    tokio::spawn(async move {
        let mut last_warning: Option<Instant> = None;
        let mut warn_now = move || {
            let now = Instant::now();
            let due = last_warning.is_none_or(|t| now.duration_since(t) >= WARN_EVERY);
            if due {
                last_warning = Some(now);
            }
            due
        };
        loop {
            let accepted = tokio::select! {
                accepted = listener.accept() => accepted,
                _ = tx.closed() => return,
            };
            let (stream, peer) = match accepted {
                Ok(accepted) => accepted,
                Err(e) if is_about_one_connection(&e) => continue,
                Err(e) => {
                    if warn_now() {
                        tracing::warn!(error = %e, "cannot accept connections; retrying (out of file descriptors? see --max-connections)");
                    }
                    tokio::select! {
                        _ = tokio::time::sleep(ACCEPT_BACKOFF) => continue,
                        _ = tx.closed() => return,
                    }
                }
            };
            let Ok(slot) = slots.clone().try_acquire_owned() else {
                metrics.connection_refused();
                if warn_now() {
                    tracing::warn!(
                        %peer, max_connections = limits.max_connections,
                        "connection refused: --max-connections connections are open (tacsushi_connections_refused_total counts refusals)"
                    );
                }
                drop(stream);
                continue;
            };
            // Nagle plus delayed ACKs would add tens of milliseconds to small replies.
            if let Err(e) = stream.set_nodelay(true) {
                tracing::debug!(%peer, error = %e, "cannot set TCP_NODELAY");
            }
            let preface =
                time_preface.then(|| Preface { remaining: PREFACE_LEN, deadline: Box::pin(tokio::time::sleep(limits.handshake_timeout)) });
            let connection = Connection { stream, preface, _open: metrics.connection_opened(), metrics: metrics.clone(), _slot: slot };
            if tx.send(Ok(connection)).await.is_err() {
                return;
            }
        }
    });
    ReceiverStream::new(rx)
}

/// Errors of `accept` that concern the connection being accepted, not the
/// listener: skip it and accept the next one.
fn is_about_one_connection(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::ConnectionAborted | io::ErrorKind::ConnectionReset | io::ErrorKind::Interrupted | io::ErrorKind::WouldBlock
    )
}

/// An admitted connection: holds its slot until hyper drops it.
pub(crate) struct Connection {
    stream: TcpStream,
    /// Until the client has sent the preface (plain text only).
    preface: Option<Preface>,
    metrics: Arc<Metrics>,
    _open: OpenConnection,
    _slot: OwnedSemaphorePermit,
}

struct Preface {
    remaining: usize,
    deadline: Pin<Box<Sleep>>,
}

impl Connection {
    /// True (once) when the preface deadline has passed; registers the
    /// deadline's wake-up otherwise, so a silent peer is noticed without any
    /// byte arriving.
    fn preface_expired(&mut self, cx: &mut Context<'_>) -> bool {
        let Some(preface) = &mut self.preface else { return false };
        if preface.deadline.as_mut().poll(cx).is_pending() {
            return false;
        }
        self.preface = None;
        self.metrics.handshake_timed_out();
        true
    }
}

fn preface_timeout() -> io::Error {
    io::Error::new(io::ErrorKind::TimedOut, "no HTTP/2 preface within the handshake timeout; closing the connection")
}

impl AsyncRead for Connection {
    fn poll_read(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        let before = buf.filled().len();
        match Pin::new(&mut this.stream).poll_read(cx, buf) {
            Poll::Ready(Ok(())) => {
                if let Some(preface) = &mut this.preface {
                    let n = buf.filled().len() - before;
                    preface.remaining = preface.remaining.saturating_sub(n);
                    // Done, or the peer closed (hyper sees the end itself).
                    if preface.remaining == 0 || n == 0 {
                        this.preface = None;
                    }
                }
                Poll::Ready(Ok(()))
            }
            Poll::Pending if this.preface_expired(cx) => Poll::Ready(Err(preface_timeout())),
            other => other,
        }
    }
}

impl AsyncWrite for Connection {
    fn poll_write(self: Pin<&mut Self>, cx: &mut Context<'_>, data: &[u8]) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        match Pin::new(&mut this.stream).poll_write(cx, data) {
            // A peer that reads nothing either could stall hyper in a write.
            Poll::Pending if this.preface_expired(cx) => Poll::Ready(Err(preface_timeout())),
            other => other,
        }
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().stream).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().stream).poll_shutdown(cx)
    }

    fn poll_write_vectored(self: Pin<&mut Self>, cx: &mut Context<'_>, bufs: &[io::IoSlice<'_>]) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        match Pin::new(&mut this.stream).poll_write_vectored(cx, bufs) {
            Poll::Pending if this.preface_expired(cx) => Poll::Ready(Err(preface_timeout())),
            other => other,
        }
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }
}

impl Connected for Connection {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.stream.connect_info()
    }
}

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
