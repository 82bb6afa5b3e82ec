//! The client's typed error.
//!
//! Every failure a caller can see is one of these variants, so a robot-side
//! controller can decide what to do (retry, hold position, abort) from the
//! variant and the gRPC code rather than from a string.

use std::time::Duration;

use tonic::Code;

/// A boxed error, as a connection failure's cause.
pub type BoxError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Errors returned by [`crate::PolicyConnection`] and [`crate::SessionHandle`].
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The server URL could not be used (bad syntax, unsupported scheme).
    #[error("invalid server URL {url:?}: {reason}")]
    InvalidUrl {
        /// The URL as given.
        url: String,
        /// What is wrong with it.
        reason: String,
    },

    /// A [`crate::ConnectOptions`] value could not be used (for example a
    /// token with characters that are not allowed in an HTTP header).
    #[error("invalid connect options: {0}")]
    InvalidOptions(String),

    /// The TCP/HTTP2 connection to the server could not be established.
    #[error("cannot connect to {url}: {}", root_cause(.source.as_ref()))]
    Connect {
        /// The URL we tried.
        url: String,
        /// The transport error from tonic, or a timeout.
        #[source]
        source: BoxError,
    },

    /// TLS failed, or one side speaks TLS and the other plain text: the
    /// message says which side is at fault and what to pass. Found at
    /// connect (the server's certificate, a plain-text server behind
    /// `https://`) or at the first call, `GetSpec` (the server refused or
    /// wanted a client certificate, a TLS server behind `http://`).
    #[error("{url}: {}: {detail}; {}", fault.problem(), fault.fix())]
    Tls {
        /// The URL we tried.
        url: String,
        /// What is wrong.
        fault: TlsFault,
        /// The transport's own words (the innermost error).
        detail: String,
    },

    /// The server (or the transport) answered a call with a non-OK gRPC status.
    #[error("server returned {code:?}: {message}")]
    Status {
        /// The gRPC status code.
        code: Code,
        /// The status message (names the field at fault for INVALID_ARGUMENT).
        message: String,
        /// The server's back-off hint on RESOURCE_EXHAUSTED (the contract's
        /// `retry-after-ms` trailer, [`tacsushi_proto::RETRY_AFTER_MS`]), if it sent a valid one.
        retry_after: Option<Duration>,
    },

    /// A session message was refused by the server with a `MessageError`
    /// (the session itself goes on).
    #[error("server rejected step {step_index} ({}): {field}: {message}", Code::from_i32(*.code).description())]
    Rejected {
        /// Field at fault, for example `chunk_request.images`.
        field: String,
        /// What the server expected.
        message: String,
        /// gRPC status code number (3 = INVALID_ARGUMENT, 9 = FAILED_PRECONDITION, ...).
        code: i32,
        /// Step index of the refused message.
        step_index: u64,
    },

    /// The server broke the contract: a chunk of the wrong shape, a session
    /// reply out of order, a missing `SessionReady`, ...
    #[error("protocol violation by the server: {0}")]
    Protocol(String),

    /// The session stream is closed (by [`crate::SessionHandle::close`], or the
    /// server ended it) and cannot carry more messages.
    #[error("session closed")]
    SessionClosed,
}

/// What went wrong between TLS and the connection, as far as the client can tell.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TlsFault {
    /// The server's certificate is not signed by a CA given with `--tls-ca`.
    UntrustedServerCertificate,
    /// The server's certificate does not carry the name connected to.
    ServerNameMismatch,
    /// The server's certificate was refused for another reason (expired,
    /// wrong key usage, ...).
    InvalidServerCertificate,
    /// `https://` to a server that answered the TLS handshake in plain text.
    ServerNotTls,
    /// `http://` to a server that answered in TLS (checked by a probe).
    ServerRequiresTls,
    /// The server said it requires a client certificate and none was sent.
    ClientCertificateRequired,
    /// The server refused the client certificate that was sent.
    ClientCertificateRefused,
    /// The server closed the TLS connection at the first call, after a
    /// handshake that looked fine to the client and without a TLS alert
    /// reaching it: what a server requiring mutual TLS does to a client
    /// whose certificate is missing or refused, when its alert is lost.
    /// Not certain (a server shutting down at that moment looks the same).
    ClosedAfterHandshake {
        /// Whether a client certificate was sent.
        client_certificate: bool,
    },
}

impl TlsFault {
    /// True when the cause is known for sure, so no retry can cure it
    /// (every fault but [`TlsFault::ClosedAfterHandshake`]).
    pub fn is_certain(self) -> bool {
        !matches!(self, TlsFault::ClosedAfterHandshake { .. })
    }

    /// What is wrong, in words.
    pub fn problem(self) -> &'static str {
        match self {
            TlsFault::UntrustedServerCertificate => "the server's certificate is not signed by the CA given with --tls-ca",
            TlsFault::ServerNameMismatch => "the server's certificate is not valid for the name connected to",
            TlsFault::InvalidServerCertificate => "the server's certificate was refused",
            TlsFault::ServerNotTls => "the server does not speak TLS (it answered the TLS handshake in plain text)",
            TlsFault::ServerRequiresTls => "the server speaks TLS, but the URL is plain text (http://)",
            TlsFault::ClientCertificateRequired => "the server requires a client certificate (mutual TLS) and none was sent",
            TlsFault::ClientCertificateRefused => "the server refused the client certificate",
            TlsFault::ClosedAfterHandshake { .. } => "the server closed the TLS connection at the first call, without an answer",
        }
    }

    /// What to pass to fix it.
    pub fn fix(self) -> &'static str {
        match self {
            TlsFault::UntrustedServerCertificate => "pass the CA that signed the server's certificate with --tls-ca (TACSUSHI_TLS_CA)",
            TlsFault::ServerNameMismatch => "connect by a name the certificate carries, or give that name with --tls-server-name",
            TlsFault::InvalidServerCertificate => "check the server's --tls-cert (validity dates, key usage serverAuth)",
            TlsFault::ServerNotTls => "use http:// (and no --tls-ca) for a plain-text server",
            TlsFault::ServerRequiresTls => {
                "use https:// with --tls-ca (the CA that signed the server's certificate), and --tls-cert/--tls-key if it requires mutual TLS"
            }
            TlsFault::ClientCertificateRequired | TlsFault::ClosedAfterHandshake { client_certificate: false } => {
                "a server that requires mutual TLS does this: pass --tls-cert and --tls-key (a certificate signed by the CA in the \
                 server's --tls-client-ca)"
            }
            TlsFault::ClientCertificateRefused | TlsFault::ClosedAfterHandshake { client_certificate: true } => {
                "pass a --tls-cert/--tls-key signed by the CA in the server's --tls-client-ca"
            }
        }
    }
}

impl ClientError {
    /// True when retrying the same call with the same options cannot
    /// succeed: the URL or the options are unusable, TLS failed for a known
    /// reason ([`TlsFault::is_certain`]), or the server refused the
    /// credentials (`UNAUTHENTICATED`, `PERMISSION_DENIED`). A controller
    /// should stop and say so instead of reconnecting forever.
    pub fn is_permanent(&self) -> bool {
        match self {
            ClientError::InvalidUrl { .. } | ClientError::InvalidOptions(_) => true,
            ClientError::Tls { fault, .. } => fault.is_certain(),
            ClientError::Status { code, .. } => matches!(code, Code::Unauthenticated | Code::PermissionDenied),
            _ => false,
        }
    }

    /// True when the call missed its deadline.
    ///
    /// The server answers `DEADLINE_EXCEEDED` when it cannot (or did not)
    /// answer in time: it stamps a request's receipt when its headers arrive,
    /// so its answer comes about 1 ms before the client's own deadline, and it
    /// refuses a request that cannot make its deadline at once. `CANCELLED`
    /// (tonic's "Timeout expired") means the client's own timer fired first,
    /// or the call was cancelled; it counts as a miss too. A session
    /// `MessageError` carrying either code counts as well.
    pub fn is_deadline_miss(&self) -> bool {
        match self {
            ClientError::Status { code, .. } => is_deadline_code(*code),
            ClientError::Rejected { code, .. } => is_deadline_code(Code::from_i32(*code)),
            _ => false,
        }
    }

    /// A key for counting errors by kind: the message without the step index
    /// (for [`ClientError::Rejected`]: code, field and message), so a failure
    /// that repeats on every step is one entry, not one per step.
    pub fn breakdown_key(&self) -> String {
        match self {
            ClientError::Rejected { field, message, code, .. } => {
                format!("server rejected a step ({}): {field}: {message}", Code::from_i32(*code).description())
            }
            other => other.to_string(),
        }
    }

    /// The gRPC code of a `Status` or `Rejected` error, if it is one.
    pub fn code(&self) -> Option<Code> {
        match self {
            ClientError::Status { code, .. } => Some(*code),
            ClientError::Rejected { code, .. } => Some(Code::from_i32(*code)),
            _ => None,
        }
    }

    /// How long the server asked this client to wait before sending again
    /// (a RESOURCE_EXHAUSTED refusal's `retry-after-ms`), if it did.
    pub fn retry_after(&self) -> Option<Duration> {
        match self {
            ClientError::Status { retry_after, .. } => *retry_after,
            _ => None,
        }
    }

    /// True for connection-level failures: the URL could not be reached or
    /// the status is `UNAVAILABLE`.
    pub fn is_unavailable(&self) -> bool {
        matches!(self, ClientError::Connect { .. }) || matches!(self, ClientError::Status { code: Code::Unavailable, .. })
    }

    /// Shorthand for a [`ClientError::Protocol`] error.
    pub(crate) fn protocol(msg: impl Into<String>) -> Self {
        ClientError::Protocol(msg.into())
    }
}

fn is_deadline_code(code: Code) -> bool {
    matches!(code, Code::DeadlineExceeded | Code::Cancelled)
}

impl From<tonic::Status> for ClientError {
    fn from(status: tonic::Status) -> Self {
        let retry_after = status
            .metadata()
            .get(tacsushi_proto::RETRY_AFTER_MS)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.trim().parse::<u64>().ok())
            .map(Duration::from_millis);
        ClientError::Status { code: status.code(), message: status.message().to_owned(), retry_after }
    }
}

/// The innermost error message of a chain (tonic's transport error alone
/// only says "transport error"; the cause, such as "Connection refused", is
/// deeper).
pub(crate) fn root_cause(err: &(dyn std::error::Error + 'static)) -> String {
    let mut cur = err;
    while let Some(next) = cur.source() {
        cur = next;
    }
    cur.to_string()
}

/// The TLS fault that `err` (a transport error and its causes) shows, with
/// the innermost message; `None` when it shows none.
///
/// rustls errors reach us two ways: typed, inside the `io::Error` of a
/// failed handshake (`io::Error::source` skips its payload, so each
/// `io::Error` is opened with `get_ref`), or as text ("received fatal alert:
/// UnknownCA") when the alert arrives during a call.
pub(crate) fn tls_fault(err: &(dyn std::error::Error + 'static)) -> Option<(TlsFault, String)> {
    use rustls::{CertificateError as Cert, Error as Tls};
    // Alerts by name: typed (Debug of `AlertDescription`) or in the text.
    fn from_alert(alert: &str) -> Option<TlsFault> {
        match alert {
            "CertificateRequired" => Some(TlsFault::ClientCertificateRequired),
            "UnknownCA"
            | "BadCertificate"
            | "CertificateUnknown"
            | "UnsupportedCertificate"
            | "CertificateExpired"
            | "CertificateRevoked"
            | "AccessDenied" => Some(TlsFault::ClientCertificateRefused),
            _ => None,
        }
    }
    let detail = root_cause(err);
    let mut cur = Some(err);
    while let Some(e) = cur {
        let inner = e.downcast_ref::<std::io::Error>().and_then(|io| io.get_ref()).map(|x| x as &(dyn std::error::Error + 'static));
        for candidate in [Some(e), inner].into_iter().flatten() {
            let fault = match candidate.downcast_ref::<Tls>() {
                Some(Tls::InvalidCertificate(Cert::UnknownIssuer)) => Some(TlsFault::UntrustedServerCertificate),
                Some(Tls::InvalidCertificate(Cert::NotValidForName | Cert::NotValidForNameContext { .. })) => {
                    Some(TlsFault::ServerNameMismatch)
                }
                Some(Tls::InvalidCertificate(_)) => Some(TlsFault::InvalidServerCertificate),
                Some(Tls::InvalidMessage(rustls::InvalidMessage::InvalidContentType)) => Some(TlsFault::ServerNotTls),
                Some(Tls::AlertReceived(alert)) => from_alert(&format!("{alert:?}")),
                Some(_) => None,
                None => candidate.to_string().strip_prefix("received fatal alert: ").and_then(from_alert),
            };
            if let Some(fault) = fault {
                return Some((fault, detail));
            }
        }
        cur = e.source();
    }
    None
}

/// Result alias for this crate.
pub type Result<T, E = ClientError> = std::result::Result<T, E>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deadline_miss_counts_cancelled_and_deadline_exceeded() {
        let cancelled: ClientError = tonic::Status::cancelled("Timeout expired").into();
        let deadline: ClientError = tonic::Status::deadline_exceeded("late").into();
        let invalid: ClientError = tonic::Status::invalid_argument("observation.images").into();
        assert!(cancelled.is_deadline_miss());
        assert!(deadline.is_deadline_miss());
        assert!(!invalid.is_deadline_miss());
        assert!(!ClientError::SessionClosed.is_deadline_miss());
        let rejected = ClientError::Rejected {
            field: "chunk_request".into(),
            message: "late".into(),
            code: Code::DeadlineExceeded as i32,
            step_index: 3,
        };
        assert!(rejected.is_deadline_miss());
    }

    #[test]
    fn breakdown_key_leaves_out_the_step_index() {
        let at = |step_index| ClientError::Rejected { field: "session".into(), message: "model produced NaN".into(), code: 13, step_index };
        assert_eq!(at(3).breakdown_key(), at(4).breakdown_key());
        assert!(at(3).breakdown_key().contains("session: model produced NaN"), "{}", at(3).breakdown_key());
        assert_ne!(at(3).to_string(), at(4).to_string());
        let other = ClientError::Rejected { field: "session".into(), message: "model produced NaN".into(), code: 3, step_index: 3 };
        assert_ne!(other.breakdown_key(), at(3).breakdown_key());
    }

    #[test]
    fn status_keeps_code_and_message() {
        let err: ClientError = tonic::Status::invalid_argument("observation.joint_positions: want 16").into();
        match &err {
            ClientError::Status { code, message, retry_after } => {
                assert_eq!(*code, Code::InvalidArgument);
                assert_eq!(message, "observation.joint_positions: want 16");
                assert_eq!(*retry_after, None);
            }
            other => panic!("unexpected {other:?}"),
        }
        assert_eq!(err.code(), Some(Code::InvalidArgument));
    }

    #[test]
    fn a_refusals_back_off_hint_is_kept_when_valid() {
        let refusal = |hint: Option<&str>| {
            let mut s = tonic::Status::resource_exhausted("expected queue wait 62.3 ms exceeds --max-queue-wait 50.0 ms");
            if let Some(h) = hint {
                s.metadata_mut().insert(tacsushi_proto::RETRY_AFTER_MS, h.parse().unwrap());
            }
            ClientError::from(s)
        };
        assert_eq!(refusal(Some("13")).retry_after(), Some(Duration::from_millis(13)));
        assert_eq!(refusal(Some("soon")).retry_after(), None);
        assert_eq!(refusal(None).retry_after(), None);
        assert_eq!(ClientError::Protocol("x".into()).retry_after(), None);
    }
}
