//! Connecting to a policy server and the unary calls (`GetSpec`, `Predict`).

use std::fmt;
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use tacsushi_proto::v1::policy_client::PolicyClient;
use tacsushi_proto::v1::{GetSpecRequest, ModelSpec, Observation, PredictRequest, SessionOpen};
use tokio::sync::OnceCell;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};

pub use crate::auth::{BearerAuth, RawClient};
use crate::error::{BoxError, ClientError, Result, TlsFault, tls_fault};
use crate::session::{self, SessionHandle};
use crate::validate::{validate_chunk, validate_spec};
use tacsushi_proto::v1::Chunk;

/// Default receive limit: 16 MiB (tonic's own default is 4 MiB).
pub const DEFAULT_MAX_DECODE_BYTES: usize = 16 * 1024 * 1024;

/// How to connect. Build with `ConnectOptions { field: value, ..Default::default() }`.
///
/// `http://` URLs are plain text; `https://` URLs need [`ConnectOptions::tls`]
/// (the CA to trust, and a client certificate for mutual TLS). The
/// [`crate::ConnectArgs`] command-line flags build these options.
#[derive(Debug, Clone)]
pub struct ConnectOptions {
    /// Limit for establishing the connection (TCP connect and HTTP/2 handshake).
    /// Default 5 s.
    pub connect_timeout: Duration,
    /// Disable Nagle's algorithm (small messages go out at once). Default true.
    pub tcp_nodelay: bool,
    /// Interval of HTTP/2 keepalive pings; `None` disables them. Default 10 s.
    pub keepalive_interval: Option<Duration>,
    /// How long to wait for a keepalive ping's answer before the connection is
    /// considered dead. Default 20 s.
    pub keepalive_timeout: Duration,
    /// Send keepalive pings even when no call is in flight. Default true.
    pub keepalive_while_idle: bool,
    /// Largest message the client accepts, in bytes. Default 16 MiB.
    pub max_decode_bytes: usize,
    /// Bearer token; when set, every call carries
    /// `authorization: Bearer <token>` metadata. Default none.
    pub token: Option<String>,
    /// TLS settings, required for `https://` URLs and refused with `http://`
    /// ones. Default none (plain text).
    pub tls: Option<TlsOptions>,
    /// Capacity of a session's outgoing message queue (samples and chunk
    /// requests). When full, [`SessionHandle::send_sample`] waits. Default 64.
    pub session_buffer: usize,
    /// Limit for a session's handshake (`SessionOpen` to `SessionReady`).
    /// Default 10 s.
    pub session_open_timeout: Duration,
}

impl Default for ConnectOptions {
    fn default() -> Self {
        ConnectOptions {
            connect_timeout: Duration::from_secs(5),
            tcp_nodelay: true,
            keepalive_interval: Some(Duration::from_secs(10)),
            keepalive_timeout: Duration::from_secs(20),
            keepalive_while_idle: true,
            max_decode_bytes: DEFAULT_MAX_DECODE_BYTES,
            token: None,
            tls: None,
            session_buffer: 64,
            session_open_timeout: Duration::from_secs(10),
        }
    }
}

/// TLS settings of a connection: PEM bytes, checked when the options are
/// built from files ([`TlsOptions::from_files`]) and again at connect.
///
/// There is no system root store: the CA that signed the server's
/// certificate is always given explicitly, which is what a robot cell with its
/// own CA needs and keeps the client free of platform certificate code.
#[derive(Clone, Default)]
pub struct TlsOptions {
    /// PEM certificate(s) of the CA(s) to trust for the server's certificate.
    pub ca_pem: Vec<u8>,
    /// Client certificate chain and private key (PEM), for servers that
    /// require mutual TLS.
    pub client_identity: Option<ClientIdentity>,
    /// Name to check the server certificate against, instead of the URL's
    /// host (for example when connecting by IP to a certificate issued for a
    /// DNS name).
    pub server_name: Option<String>,
}

/// A client certificate and its key, PEM-encoded.
#[derive(Clone)]
pub struct ClientIdentity {
    /// Certificate chain, leaf first.
    pub cert_pem: Vec<u8>,
    /// Private key (PKCS#8, PKCS#1 or SEC1).
    pub key_pem: Vec<u8>,
}

impl fmt::Debug for TlsOptions {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("TlsOptions")
            .field("ca_pem_bytes", &self.ca_pem.len())
            .field("client_identity", &self.client_identity.is_some())
            .field("server_name", &self.server_name)
            .finish()
    }
}

impl fmt::Debug for ClientIdentity {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("ClientIdentity(<redacted>)")
    }
}

impl TlsOptions {
    /// Reads the CA certificate(s) and, for mutual TLS, the client
    /// certificate and key. Errors ([`ClientError::InvalidOptions`]) name the
    /// file and the `--tls-ca`, `--tls-cert` or `--tls-key` flag.
    pub fn from_files(ca: &Path, client: Option<(&Path, &Path)>, server_name: Option<String>) -> Result<Self> {
        let ca_pem = read_pem_file("--tls-ca", ca)?;
        check_certificates(&ca_pem, &origin("--tls-ca", ca))?;
        let client_identity = match client {
            None => None,
            Some((cert, key)) => {
                let cert_pem = read_pem_file("--tls-cert", cert)?;
                check_certificates(&cert_pem, &origin("--tls-cert", cert))?;
                let key_pem = read_pem_file("--tls-key", key)?;
                check_key(&key_pem, &origin("--tls-key", key))?;
                Some(ClientIdentity { cert_pem, key_pem })
            }
        };
        Ok(TlsOptions { ca_pem, client_identity, server_name })
    }

    /// tonic's configuration, after checking the PEM content.
    fn client_config(&self) -> Result<ClientTlsConfig> {
        check_certificates(&self.ca_pem, "TLS CA certificate")?;
        let mut config = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(&self.ca_pem));
        if let Some(id) = &self.client_identity {
            check_certificates(&id.cert_pem, "TLS client certificate")?;
            check_key(&id.key_pem, "TLS client key")?;
            config = config.identity(Identity::from_pem(&id.cert_pem, &id.key_pem));
        }
        if let Some(name) = &self.server_name {
            config = config.domain_name(name.clone());
        }
        Ok(config)
    }
}

fn origin(flag: &str, path: &Path) -> String {
    format!("{flag} file {}", path.display())
}

fn read_pem_file(flag: &str, path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| ClientError::InvalidOptions(format!("cannot read {}: {e}", origin(flag, path))))
}

fn check_certificates(pem_bytes: &[u8], origin: &str) -> Result<()> {
    pem_result(tacsushi_proto::pem::certificates_problem(pem_bytes), origin)
}

fn check_key(pem_bytes: &[u8], origin: &str) -> Result<()> {
    pem_result(tacsushi_proto::pem::private_key_problem(pem_bytes), origin)
}

fn pem_result(problem: Option<String>, origin: &str) -> Result<()> {
    problem.map_or(Ok(()), |reason| Err(ClientError::InvalidOptions(format!("{origin}: {reason}"))))
}

/// A connection to a policy server.
///
/// Cheap to clone; clones share the HTTP/2 connection and the cached spec, and
/// may be used from several tasks at once (calls are multiplexed).
#[derive(Debug, Clone)]
pub struct PolicyConnection {
    client: RawClient,
    url: Arc<str>,
    spec: Arc<OnceCell<Arc<ModelSpec>>>,
    session_buffer: usize,
    session_open_timeout: Duration,
    /// How the connection was made, for explaining a first call that the
    /// transport breaks ([`Self::spec`]).
    transport: Transport,
}

/// The transport of a connection, as far as this client chose it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Transport {
    /// Made with [`PolicyConnection::from_channel`]: unknown.
    Unknown,
    /// `http://`.
    Plain,
    /// `https://`, with or without a client certificate.
    Tls { client_certificate: bool },
}

impl PolicyConnection {
    /// Connects to `url` (`http://host:port`, or `https://host:port` with
    /// [`ConnectOptions::tls`]).
    ///
    /// Fails with [`ClientError::InvalidUrl`] for a malformed URL, an
    /// unsupported scheme or `https` without TLS options, with
    /// [`ClientError::InvalidOptions`] for TLS options with `http` or with
    /// unusable PEM content, with [`ClientError::Tls`] when the TLS handshake
    /// fails for a known reason (the server's certificate is untrusted or
    /// for another name, the server speaks plain text), and with
    /// [`ClientError::Connect`] when the server cannot be reached within
    /// `opts.connect_timeout`. The spec is not fetched here; see [`Self::spec`].
    pub async fn connect(url: &str, opts: ConnectOptions) -> Result<Self> {
        let endpoint = endpoint(url, &opts)?;
        let channel = match tokio::time::timeout(opts.connect_timeout, endpoint.connect()).await {
            Ok(Ok(channel)) => channel,
            Ok(Err(source)) => {
                if let Some((fault, detail)) = tls_fault(&source) {
                    return Err(ClientError::Tls { url: url.to_owned(), fault, detail });
                }
                return Err(ClientError::Connect { url: url.to_owned(), source: Box::new(source) });
            }
            Err(_elapsed) => {
                let source: BoxError =
                    Box::new(std::io::Error::new(std::io::ErrorKind::TimedOut, format!("no connection within {:?}", opts.connect_timeout)));
                return Err(ClientError::Connect { url: url.to_owned(), source });
            }
        };
        let mut conn = Self::from_channel(channel, url, &opts)?;
        conn.transport = match &opts.tls {
            None => Transport::Plain,
            Some(tls) => Transport::Tls { client_certificate: tls.client_identity.is_some() },
        };
        Ok(conn)
    }

    /// Wraps an existing tonic [`Channel`] (for example one built with
    /// `Endpoint::connect_with_connector` over an in-process transport).
    /// `url` is only used in messages. The transport settings of `opts` are
    /// ignored; the token, receive limit and session settings apply.
    pub fn from_channel(channel: Channel, url: &str, opts: &ConnectOptions) -> Result<Self> {
        let auth = BearerAuth::new(opts.token.as_deref())?;
        let client = PolicyClient::with_interceptor(channel, auth).max_decoding_message_size(opts.max_decode_bytes);
        Ok(PolicyConnection {
            client,
            url: Arc::from(url),
            spec: Arc::new(OnceCell::new()),
            session_buffer: opts.session_buffer.max(1),
            session_open_timeout: opts.session_open_timeout,
            transport: Transport::Unknown,
        })
    }

    /// The URL this connection was made to.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// A clone of the underlying generated client (no spec caching, no chunk
    /// validation).
    pub fn raw(&self) -> RawClient {
        self.client.clone()
    }

    /// The served model's spec. Fetched with `GetSpec` on first use, checked
    /// with [`validate_spec`], then cached for the life of the connection (and
    /// its clones).
    ///
    /// When the transport breaks this first call (no status from the server),
    /// the failure is explained where it can be ([`ClientError::Tls`]): a
    /// TLS alert from the server about the client certificate, a TLS server
    /// behind an `http://` URL (found by a one-off probe of the port), or a
    /// TLS connection closed right after its handshake.
    pub async fn spec(&self) -> Result<Arc<ModelSpec>> {
        let spec = self
            .spec
            .get_or_try_init(|| async {
                let mut client = self.client.clone();
                let spec = match client.get_spec(GetSpecRequest {}).await {
                    Ok(reply) => reply.into_inner(),
                    Err(status) => return Err(self.explain_transport_failure(status).await),
                };
                validate_spec(&spec)?;
                Ok::<_, ClientError>(Arc::new(spec))
            })
            .await?;
        Ok(Arc::clone(spec))
    }

    /// A [`ClientError`] for a failed first call: [`ClientError::Tls`] when
    /// the transport failed for a TLS reason, else the status as it is.
    async fn explain_transport_failure(&self, status: tonic::Status) -> ClientError {
        // A status the server sent carries no source; the transport's own
        // failures (connection closed, broken pipe, h2 error) do.
        let Some(source) = std::error::Error::source(&status) else {
            return status.into();
        };
        let url = self.url.to_string();
        if let Some((fault, detail)) = tls_fault(source) {
            return ClientError::Tls { url, fault, detail };
        }
        let detail = crate::error::root_cause(source);
        match self.transport {
            Transport::Plain if speaks_tls(&self.url).await => ClientError::Tls { url, fault: TlsFault::ServerRequiresTls, detail },
            Transport::Tls { client_certificate } => {
                ClientError::Tls { url, fault: TlsFault::ClosedAfterHandshake { client_certificate }, detail }
            }
            Transport::Plain | Transport::Unknown => status.into(),
        }
    }

    /// Stateless inference: one observation in, one chunk out.
    ///
    /// `timeout` is sent to the server as `grpc-timeout` and enforced on the
    /// client too; a miss surfaces as a [`ClientError::Status`] for which
    /// [`ClientError::is_deadline_miss`] is true (`CANCELLED` or
    /// `DEADLINE_EXCEEDED`).
    ///
    /// The reply is checked: its shape must match the spec ([`validate_chunk`])
    /// and its `step_index` must echo the observation's, else
    /// [`ClientError::Protocol`]. The first call also fetches the spec.
    pub async fn predict(&self, observation: Observation, timeout: Option<Duration>) -> Result<Chunk> {
        let spec = self.spec().await?;
        let step_index = observation.step_index;
        let mut request = tonic::Request::new(PredictRequest { observation: Some(observation) });
        if let Some(t) = timeout {
            request.set_timeout(t);
        }
        let mut client = self.client.clone();
        let chunk = client.predict(request).await?.into_inner();
        validate_chunk(&spec, &chunk)?;
        if chunk.step_index != step_index {
            return Err(ClientError::protocol(format!(
                "Predict for step {step_index} answered with a chunk for step {}",
                chunk.step_index
            )));
        }
        Ok(chunk)
    }

    /// Opens a `Session` stream: sends `SessionOpen { instruction,
    /// actuator_names }` and waits (at most
    /// [`ConnectOptions::session_open_timeout`]) for `SessionReady`.
    ///
    /// `actuator_names` is the caller's actuator order; the server refuses a
    /// session whose order differs from the model's. See [`SessionHandle`].
    pub async fn open_session(&self, instruction: impl Into<String>, actuator_names: Vec<String>) -> Result<SessionHandle> {
        let open = SessionOpen { instruction: instruction.into(), actuator_names, ..Default::default() };
        session::open(self.client.clone(), open, self.session_buffer, self.session_open_timeout).await
    }
}

/// Checks `url` and `opts` the way [`PolicyConnection::connect`] does,
/// without connecting: a scheme (`http://` or `https://`), a host, TLS
/// options exactly with `https://`, usable PEM content. For refusing a
/// configuration before anything else starts (a robot before it moves).
pub fn check_target(url: &str, opts: &ConnectOptions) -> Result<()> {
    endpoint(url, opts).map(|_| ())
}

/// Whether the server at `url` (host and port) answers an HTTP/2 preface
/// with a TLS record (an alert): that is, it expects TLS. A one-off probe,
/// used only to explain a failed plain-text call; any doubt is `false`.
async fn speaks_tls(url: &str) -> bool {
    let Ok(uri) = url.parse::<tonic::codegen::http::Uri>() else { return false };
    let Some(host) = uri.host().map(str::to_owned) else { return false };
    let port = uri.port_u16().unwrap_or(80);
    let probe = move || -> std::io::Result<bool> {
        use std::io::{Read, Write};
        use std::net::ToSocketAddrs;
        let limit = Duration::from_secs(1);
        let Some(addr) = (host.as_str(), port).to_socket_addrs()?.next() else { return Ok(false) };
        let mut stream = std::net::TcpStream::connect_timeout(&addr, limit)?;
        stream.set_read_timeout(Some(limit))?;
        stream.set_write_timeout(Some(limit))?;
        // The client preface and an empty SETTINGS frame.
        stream.write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n\x00\x00\x00\x04\x00\x00\x00\x00\x00")?;
        let mut head = [0u8; 2];
        stream.read_exact(&mut head)?;
        // A TLS record: content type 21 (alert), then major version 3.
        Ok(head == [0x15, 0x03])
    };
    tokio::task::spawn_blocking(probe).await.ok().and_then(|r| r.ok()).unwrap_or(false)
}

/// Parses and checks `url` and applies the transport options.
fn endpoint(url: &str, opts: &ConnectOptions) -> Result<Endpoint> {
    let invalid = |reason: &str| ClientError::InvalidUrl { url: url.to_owned(), reason: reason.to_owned() };
    let endpoint = Endpoint::from_shared(url.to_owned()).map_err(|_| invalid("not a valid URI; expected http://host:port"))?;
    let https = match endpoint.uri().scheme_str() {
        Some("http") => false,
        Some("https") => true,
        Some(_) => {
            return Err(invalid("unsupported scheme; expected http://host:port or https://host:port"));
        }
        None => return Err(invalid("missing scheme; expected http://host:port")),
    };
    if endpoint.uri().host().is_none_or(str::is_empty) {
        return Err(invalid("missing host; expected http://host:port"));
    }
    let endpoint = match (https, &opts.tls) {
        (false, None) => endpoint,
        (true, Some(tls)) => endpoint
            .tls_config(tls.client_config()?)
            .map_err(|e| ClientError::InvalidOptions(format!("TLS set-up failed: {}", crate::error::root_cause(&e))))?,
        (true, None) => {
            return Err(invalid(
                "https:// needs the CA certificate to trust (--tls-ca, or ConnectOptions::tls); \
                 this client does not use a system root store",
            ));
        }
        (false, Some(_)) => {
            return Err(ClientError::InvalidOptions(format!("TLS options are set but {url} is plain text; use https://")));
        }
    };
    let mut endpoint = endpoint
        .connect_timeout(opts.connect_timeout)
        .tcp_nodelay(opts.tcp_nodelay)
        .keep_alive_timeout(opts.keepalive_timeout)
        .keep_alive_while_idle(opts.keepalive_while_idle);
    if let Some(interval) = opts.keepalive_interval {
        endpoint = endpoint.http2_keep_alive_interval(interval);
    }
    Ok(endpoint)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::service::Interceptor as _;

    #[test]
    fn refuses_bad_urls() {
        let opts = ConnectOptions::default();
        for url in ["127.0.0.1:50051", "https://127.0.0.1:50051", "https://", "ftp://x:1", "not a url", "http://"] {
            assert!(matches!(endpoint(url, &opts), Err(ClientError::InvalidUrl { .. })), "{url} should be refused");
        }
        assert!(endpoint("http://127.0.0.1:50051", &opts).is_ok());
        assert!(endpoint("http://localhost:50051", &opts).is_ok());
    }

    #[test]
    fn bearer_header_is_added_only_with_a_token() {
        let mut none = BearerAuth::new(None).unwrap();
        let req = none.call(tonic::Request::new(())).unwrap();
        assert!(req.metadata().get("authorization").is_none());

        let mut some = BearerAuth::new(Some("s3cret")).unwrap();
        let req = some.call(tonic::Request::new(())).unwrap();
        assert_eq!(req.metadata().get("authorization").unwrap(), "Bearer s3cret");

        assert!(matches!(BearerAuth::new(Some("bad\ntoken")), Err(ClientError::InvalidOptions(_))));
    }

    #[tokio::test]
    async fn connection_refused_is_a_connect_error() {
        // Bind then drop a listener to get a port that is (almost surely) closed.
        let port = {
            let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
            l.local_addr().unwrap().port()
        };
        let url = format!("http://127.0.0.1:{port}");
        let err = PolicyConnection::connect(&url, ConnectOptions::default()).await.unwrap_err();
        assert!(matches!(err, ClientError::Connect { .. }), "{err:?}");
        assert!(err.to_string().contains(&url), "{err}");
        assert!(err.is_unavailable());
    }
}
