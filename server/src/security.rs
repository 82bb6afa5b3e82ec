//! Transport security and client authentication: TLS (optionally mutual),
//! bearer tokens, and the rule that keeps an unauthenticated server off the
//! network.
//!
//! # What is authenticated
//!
//! With a token configured, every call to `tacsushi.policy.v1.Policy` and to
//! server reflection must carry `authorization: Bearer <token>`; anything else
//! is `UNAUTHENTICATED` with a message saying what was missing or wrong (the
//! token itself is never echoed). `grpc.health.v1.Health` stays open on
//! purpose: load balancers and Kubernetes probes check it without credentials,
//! and it only reveals SERVING / NOT_SERVING.
//!
//! With a client CA configured (mutual TLS), the TLS handshake itself refuses
//! clients without a certificate signed by that CA, for every service
//! including health.
//!
//! # Exposure rule ([`check_exposure`])
//!
//! A loopback address (127.0.0.0/8, ::1) is always allowed. Any other address,
//! including the wildcards 0.0.0.0 and ::, needs something that authenticates
//! clients: a bearer token, or mutual TLS. TLS without a client CA encrypts
//! but lets anyone in, so on its own it is refused like plain text. `--insecure`
//! overrides the rule (with a warning in the log).
//!
//! # Why `subtle`
//!
//! `==` on byte slices returns at the first differing byte, so its timing tells
//! an attacker how much of a guess was right. The presented token and the
//! configured one are both hashed with SHA-256 and the digests are compared
//! with [`subtle::ConstantTimeEq`], which takes the same time whatever they
//! contain and, through the fixed-size digests, hides the token's length too.

use std::fmt;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;
use tonic::service::Interceptor;
use tonic::transport::{Certificate, Identity, ServerTlsConfig};

/// Environment variable holding the bearer token itself (the alternative to a token file).
pub const TOKEN_ENV: &str = "TACSUSHI_TOKEN";

/// Why the security configuration cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum SecurityError {
    /// A non-loopback address without client authentication.
    #[error(
        "refusing to listen on {addr} without client authentication{detail}: the address is reachable from the network. \
         Fix: (1) listen on loopback (--listen 127.0.0.1:PORT), (2) require a bearer token (--token-file FILE or TACSUSHI_TOKEN) \
         or mutual TLS (--tls-cert, --tls-key and --tls-client-ca), or (3) pass --insecure to accept the risk"
    )]
    Exposed {
        /// The address that was refused.
        addr: SocketAddr,
        /// Extra context (TLS configured without a client CA).
        detail: &'static str,
    },
    /// A file could not be read.
    #[error("cannot read {origin} {}: {source}", path.display())]
    Read {
        /// Which setting named the file (`--tls-cert`, ...).
        origin: String,
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A PEM file (or PEM bytes) without the expected content.
    #[error("{origin}: {reason}")]
    Pem {
        /// Which setting and file, e.g. `--tls-key file certs/server.key`.
        origin: String,
        /// What is wrong.
        reason: String,
    },
    /// Certificate and key do not form a usable TLS identity (rustls refused them).
    #[error("TLS set-up with {cert} and {key} failed: {reason}")]
    Tls {
        /// Origin of the certificate.
        cert: String,
        /// Origin of the key.
        key: String,
        /// rustls' reason (for example a key that does not match the certificate).
        reason: String,
    },
    /// The bearer token is empty after trimming.
    #[error("the bearer token from {origin} is empty (after trimming whitespace); put a token there or unset it")]
    EmptyToken {
        /// Where the token came from.
        origin: String,
    },
    /// The bearer token cannot travel in an HTTP header.
    #[error("the bearer token from {origin} contains characters not allowed in an HTTP header (only printable ASCII is)")]
    InvalidToken {
        /// Where the token came from.
        origin: String,
    },
    /// Both a token file and the token environment variable are set.
    #[error("both --token-file ({}) and {TOKEN_ENV} are set; give the token one way only", path.display())]
    TokenConflict {
        /// The token file.
        path: PathBuf,
    },
}

/// How connections are protected at the transport level.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transport {
    /// Plain-text HTTP/2.
    Plain,
    /// TLS, any client may connect.
    Tls,
    /// TLS, clients must present a certificate signed by the client CA.
    MutualTls,
}

/// The exposure rule: a server on a non-loopback address must authenticate
/// its clients (a bearer token, or mutual TLS) unless `insecure` is set.
///
/// Pure, so that `tacsushi-server` can call it before binding and
/// [`crate::serve`] / [`crate::start`] again on the bound address.
pub fn check_exposure(addr: SocketAddr, transport: Transport, has_token: bool, insecure: bool) -> Result<(), SecurityError> {
    let ip = addr.ip().to_canonical();
    if ip.is_loopback() || has_token || transport == Transport::MutualTls || insecure {
        return Ok(());
    }
    let detail = if transport == Transport::Tls { " (TLS without --tls-client-ca encrypts but lets any client in)" } else { "" };
    Err(SecurityError::Exposed { addr, detail })
}

/// PEM material for TLS, checked when built.
#[derive(Clone)]
pub struct TlsOptions {
    cert_pem: Vec<u8>,
    key_pem: Vec<u8>,
    client_ca_pem: Option<Vec<u8>>,
    cert_origin: String,
    key_origin: String,
}

impl fmt::Debug for TlsOptions {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("TlsOptions")
            .field("cert", &self.cert_origin)
            .field("key", &self.key_origin)
            .field("mutual", &self.client_ca_pem.is_some())
            .finish()
    }
}

impl TlsOptions {
    /// Reads the server certificate chain, its private key and optionally a
    /// client CA (which turns on mutual TLS: a client certificate signed by it
    /// is then required). Errors name the file and its flag (`--tls-cert`,
    /// `--tls-key`, `--tls-client-ca`).
    pub fn from_files(cert: &Path, key: &Path, client_ca: Option<&Path>) -> Result<Self, SecurityError> {
        let cert_pem = read_file("--tls-cert file", cert)?;
        let key_pem = read_file("--tls-key file", key)?;
        let client_ca_pem = client_ca.map(|p| read_file("--tls-client-ca file", p)).transpose()?;
        Self::build(
            cert_pem,
            key_pem,
            client_ca_pem,
            format!("--tls-cert file {}", cert.display()),
            format!("--tls-key file {}", key.display()),
            client_ca.map(|p| format!("--tls-client-ca file {}", p.display())),
        )
    }

    /// The same from PEM bytes already in memory (embedders, tests).
    pub fn from_pem(
        cert_pem: impl Into<Vec<u8>>,
        key_pem: impl Into<Vec<u8>>,
        client_ca_pem: Option<Vec<u8>>,
    ) -> Result<Self, SecurityError> {
        let ca_origin = client_ca_pem.as_ref().map(|_| "TLS client CA".to_owned());
        Self::build(cert_pem.into(), key_pem.into(), client_ca_pem, "TLS certificate".into(), "TLS key".into(), ca_origin)
    }

    fn build(
        cert_pem: Vec<u8>,
        key_pem: Vec<u8>,
        client_ca_pem: Option<Vec<u8>>,
        cert_origin: String,
        key_origin: String,
        ca_origin: Option<String>,
    ) -> Result<Self, SecurityError> {
        check_certificates(&cert_pem, &cert_origin)?;
        pem_result(tacsushi_proto::pem::private_key_problem(&key_pem), &key_origin)?;
        if let (Some(ca), Some(origin)) = (&client_ca_pem, &ca_origin) {
            check_certificates(ca, origin)?;
        }
        let options = TlsOptions { cert_pem, key_pem, client_ca_pem, cert_origin, key_origin };
        // rustls checks that the key matches the certificate and that the CA
        // is usable; doing it here makes a bad pair fail before the port opens.
        tonic::transport::Server::builder().tls_config(options.server_config(crate::connections::DEFAULT_HANDSHAKE_TIMEOUT)).map_err(
            |e| SecurityError::Tls {
                cert: options.cert_origin.clone(),
                key: options.key_origin.clone(),
                reason: match root_cause(&e) {
                    r if r.contains("KeyMismatch") => "the private key does not belong to the certificate".to_owned(),
                    r => r,
                },
            },
        )?;
        Ok(options)
    }

    /// True when a client CA is configured (mutual TLS).
    pub fn is_mutual(&self) -> bool {
        self.client_ca_pem.is_some()
    }

    /// tonic's configuration for these files; a client gets `handshake_timeout`
    /// for the TLS handshake.
    pub(crate) fn server_config(&self, handshake_timeout: Duration) -> ServerTlsConfig {
        let mut config = ServerTlsConfig::new().identity(Identity::from_pem(&self.cert_pem, &self.key_pem)).timeout(handshake_timeout);
        if let Some(ca) = &self.client_ca_pem {
            config = config.client_ca_root(Certificate::from_pem(ca)).client_auth_optional(false);
        }
        config
    }
}

/// A bearer token, trimmed and checked; never printed.
#[derive(Clone)]
pub struct BearerToken {
    digest: [u8; 32],
}

impl fmt::Debug for BearerToken {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("BearerToken(<redacted>)")
    }
}

impl BearerToken {
    /// A token from a string; `origin` says where it came from, for errors.
    /// Surrounding whitespace (a trailing newline in a file) is removed; an
    /// empty token, or one with characters outside printable ASCII, is refused.
    pub fn new(token: &str, origin: &str) -> Result<Self, SecurityError> {
        let token = token.trim();
        if token.is_empty() {
            return Err(SecurityError::EmptyToken { origin: origin.to_owned() });
        }
        if !token.bytes().all(|b| (0x20..0x7f).contains(&b)) {
            return Err(SecurityError::InvalidToken { origin: origin.to_owned() });
        }
        Ok(BearerToken { digest: Sha256::digest(token.as_bytes()).into() })
    }

    /// Reads the token from a file (the `--token-file` flag).
    pub fn from_file(path: &Path) -> Result<Self, SecurityError> {
        let bytes = read_file("--token-file", path)?;
        let origin = format!("--token-file {}", path.display());
        let text = String::from_utf8(bytes).map_err(|_| SecurityError::InvalidToken { origin: origin.clone() })?;
        Self::new(&text, &origin)
    }

    /// The token from `--token-file` or [`TOKEN_ENV`] (its value passed in as
    /// `env_token`); `None` when neither is set, an error when both are.
    pub fn from_file_or_env(file: Option<&Path>, env_token: Option<&str>) -> Result<Option<Self>, SecurityError> {
        match (file, env_token) {
            (Some(path), Some(_)) => Err(SecurityError::TokenConflict { path: path.to_owned() }),
            (Some(path), None) => Self::from_file(path).map(Some),
            (None, Some(token)) => Self::new(token, TOKEN_ENV).map(Some),
            (None, None) => Ok(None),
        }
    }

    /// Constant-time check of a presented token.
    fn matches(&self, presented: &[u8]) -> bool {
        let digest: [u8; 32] = Sha256::digest(presented).into();
        self.digest.ct_eq(&digest).into()
    }
}

/// The server's security settings. The default is plain text without a
/// token, which [`check_exposure`] allows on loopback only.
#[derive(Debug, Clone, Default)]
pub struct SecurityOptions {
    /// Serve TLS with these files.
    pub tls: Option<TlsOptions>,
    /// Require this bearer token on the Policy service and reflection.
    pub token: Option<BearerToken>,
    /// Serve on a non-loopback address without client authentication.
    pub insecure: bool,
}

impl SecurityOptions {
    /// The transport these options give.
    pub fn transport(&self) -> Transport {
        match &self.tls {
            None => Transport::Plain,
            Some(tls) if tls.is_mutual() => Transport::MutualTls,
            Some(_) => Transport::Tls,
        }
    }

    /// [`check_exposure`] for these options on `addr`, logging the
    /// combinations that are allowed but weak.
    pub fn check_exposure(&self, addr: SocketAddr) -> Result<(), SecurityError> {
        let transport = self.transport();
        let has_token = self.token.is_some();
        check_exposure(addr, transport, has_token, self.insecure)?;
        if !addr.ip().to_canonical().is_loopback() {
            if check_exposure(addr, transport, has_token, false).is_err() {
                tracing::warn!(%addr, "--insecure: serving without client authentication on a non-loopback address");
            } else if has_token && transport == Transport::Plain {
                tracing::warn!(%addr, "bearer token over plain text: anyone on the network path can read it; add --tls-cert/--tls-key");
            }
        }
        Ok(())
    }

    /// The interceptor that enforces the token (a no-op without one).
    pub(crate) fn authenticator(&self) -> Authenticator {
        Authenticator { token: self.token.clone().map(Arc::new) }
    }
}

/// Checks `authorization: Bearer <token>` on every call of the services it
/// wraps; lets everything through when no token is configured.
#[derive(Debug, Clone)]
pub struct Authenticator {
    token: Option<Arc<BearerToken>>,
}

impl Interceptor for Authenticator {
    fn call(&mut self, request: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        let Some(token) = &self.token else {
            return Ok(request);
        };
        let Some(value) = request.metadata().get("authorization") else {
            return Err(tonic::Status::unauthenticated(
                "missing `authorization` metadata: this server requires `authorization: Bearer <token>`",
            ));
        };
        let bytes = value.as_bytes();
        let Some(presented) = strip_bearer(bytes) else {
            return Err(tonic::Status::unauthenticated("`authorization` metadata is not of the form `Bearer <token>`"));
        };
        if token.matches(presented) {
            Ok(request)
        } else {
            Err(tonic::Status::unauthenticated("bearer token rejected: it does not match the server's token"))
        }
    }
}

/// The token after a case-insensitive `Bearer ` scheme, trimmed.
fn strip_bearer(value: &[u8]) -> Option<&[u8]> {
    const SCHEME: &[u8] = b"bearer ";
    if value.len() < SCHEME.len() || !value[..SCHEME.len()].eq_ignore_ascii_case(SCHEME) {
        return None;
    }
    let token = value[SCHEME.len()..].trim_ascii();
    (!token.is_empty()).then_some(token)
}

fn read_file(origin: &str, path: &Path) -> Result<Vec<u8>, SecurityError> {
    std::fs::read(path).map_err(|source| SecurityError::Read { origin: origin.to_owned(), path: path.to_owned(), source })
}

fn check_certificates(pem_bytes: &[u8], origin: &str) -> Result<(), SecurityError> {
    pem_result(tacsushi_proto::pem::certificates_problem(pem_bytes), origin)
}

fn pem_result(problem: Option<String>, origin: &str) -> Result<(), SecurityError> {
    problem.map_or(Ok(()), |reason| Err(SecurityError::Pem { origin: origin.to_owned(), reason }))
}

fn root_cause(err: &(dyn std::error::Error + 'static)) -> String {
    let mut cur = err;
    while let Some(next) = cur.source() {
        cur = next;
    }
    cur.to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn call(auth: &mut Authenticator, header: Option<&str>) -> Result<(), tonic::Status> {
        let mut request = tonic::Request::new(());
        if let Some(h) = header {
            request.metadata_mut().insert("authorization", h.parse().unwrap());
        }
        auth.call(request).map(|_| ())
    }

    #[test]
    fn tokens_are_trimmed_and_checked() {
        assert!(matches!(BearerToken::new(" \n", "test"), Err(SecurityError::EmptyToken { .. })));
        assert!(matches!(BearerToken::new("a\u{e9}b", "test"), Err(SecurityError::InvalidToken { .. })));
        let token = BearerToken::new("  s3cret\n", "test").unwrap();
        assert!(token.matches(b"s3cret"));
        assert!(!token.matches(b"s3cre"));
        assert!(!format!("{token:?}").contains("s3cret"));
        let err = BearerToken::from_file_or_env(Some(Path::new("/x")), Some("t")).unwrap_err();
        assert!(err.to_string().contains("TACSUSHI_TOKEN"), "{err}");
        assert!(BearerToken::from_file_or_env(None, None).unwrap().is_none());
    }

    #[test]
    fn the_interceptor_says_what_is_wrong() {
        let mut open = SecurityOptions::default().authenticator();
        assert!(call(&mut open, None).is_ok());

        let options = SecurityOptions { token: Some(BearerToken::new("s3cret", "test").unwrap()), ..Default::default() };
        let mut auth = options.authenticator();
        let missing = call(&mut auth, None).unwrap_err();
        assert_eq!(missing.code(), tonic::Code::Unauthenticated);
        assert!(missing.message().contains("missing `authorization`"), "{}", missing.message());
        let scheme = call(&mut auth, Some("Basic s3cret")).unwrap_err();
        assert!(scheme.message().contains("Bearer <token>"), "{}", scheme.message());
        let wrong = call(&mut auth, Some("Bearer guess")).unwrap_err();
        assert!(wrong.message().contains("does not match") && !wrong.message().contains("guess"), "{}", wrong.message());
        assert!(call(&mut auth, Some("Bearer s3cret")).is_ok());
        assert!(call(&mut auth, Some("bearer  s3cret ")).is_ok());
    }

    #[test]
    fn bad_pem_names_the_origin() {
        let err = TlsOptions::from_pem("not pem", "not pem", None).unwrap_err();
        assert!(err.to_string().starts_with("TLS certificate: no PEM `CERTIFICATE` block"), "{err}");
        let err = TlsOptions::from_files(Path::new("/nonexistent/cert.pem"), Path::new("/k"), None).unwrap_err();
        assert!(err.to_string().contains("--tls-cert file /nonexistent/cert.pem"), "{err}");
    }
}
