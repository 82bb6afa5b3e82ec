//! Robot-side client for the TacSushi policy service (`tacsushi.policy.v1`).
//!
//! # Why the robot side is thin
//!
//! The hand controller runs next to the robot, often on a small computer with
//! real-time duties. Everything heavy (ONNX Runtime, the model package, image
//! decoding and resizing, tokenisation, tactile feature extraction, batching)
//! lives in `tacsushi-server`. This crate therefore depends only on the
//! generated contract (`tacsushi-proto`), tonic and tokio: no `ort`, no
//! `tacsushi-model`. It is what an executor, the bench and the integration
//! tests link against.
//!
//! It follows the lessons in the system notes:
//!
//! * **Typed contract, spec discovery.** Chunk shape, actuator order, cameras,
//!   tactile layout and timing come from `GetSpec` ([`PolicyConnection::spec`]),
//!   never from constants; every chunk is checked against that spec
//!   ([`validate_chunk`]) and a mismatch is a [`ClientError::Protocol`].
//! * **Step-index tagging.** Each chunk carries the step index of the
//!   observation it answers; [`PolicyConnection::predict`] and
//!   [`SessionHandle`] check it, so latency is measured on the client's clock
//!   only and stale or misordered chunks are caught.
//! * **Precise failures.** Errors are a typed [`ClientError`] that keeps the
//!   gRPC code and the field at fault. A request the server cannot answer in
//!   time comes back as `DEADLINE_EXCEEDED` (about 1 ms before the client's
//!   deadline, or at once when it is hopeless); `CANCELLED` means the
//!   client's own timer fired (or the call was cancelled);
//!   [`ClientError::is_deadline_miss`] counts both.
//! * **Receive limit.** tonic's 4 MiB default decode limit is raised to
//!   16 MiB ([`ConnectOptions::max_decode_bytes`]).
//!
//! # Example
//!
//! ```no_run
//! use tacsushi_client::{ConnectOptions, PayloadGenerator, PolicyConnection};
//! # async fn run() -> Result<(), tacsushi_client::ClientError> {
//! let conn = PolicyConnection::connect("http://127.0.0.1:50051", ConnectOptions::default()).await?;
//! let spec = conn.spec().await?;
//! let payload = PayloadGenerator::new(spec.clone(), 7);
//!
//! // Stateless path.
//! let chunk = conn.predict(payload.observation(0, 1), None).await?;
//! assert_eq!(chunk.targets.len(), (spec.horizon * spec.action_dim) as usize);
//!
//! // Session path: stream samples, ask for chunks.
//! let names = spec.actuators.iter().map(|a| a.name.clone()).collect();
//! let mut session = conn.open_session(payload.instruction(), names).await?;
//! for step in 0..7 {
//!     session.send_sample(payload.sensor_sample(step)).await?;
//! }
//! let chunk = session.chunk(payload.chunk_request(6)).await?;
//! assert_eq!(chunk.step_index, 6);
//! session.close().await?;
//! # Ok(()) }
//! ```
//!
//! # Security
//!
//! `https://` URLs use TLS with an explicitly given CA
//! ([`ConnectOptions::tls`], [`TlsOptions`]), optionally with a client
//! certificate for mutual TLS; a bearer token is sent with
//! [`ConnectOptions::token`]. [`ConnectArgs`] provides the matching
//! command-line flags (`--tls-ca`, `--tls-cert`, `--tls-key`,
//! `--tls-server-name`, `--token-file`, `--token`).

#![warn(missing_docs)]

mod auth;
pub mod connect;
pub mod connect_args;
pub mod duration;
pub mod error;
pub mod paths;
pub mod payload;
pub mod session;
pub mod transitions;
pub mod validate;

pub use connect::{BearerAuth, ClientIdentity, ConnectOptions, PolicyConnection, RawClient, TlsOptions, check_target};
pub use connect_args::ConnectArgs;
pub use error::{ClientError, Result, TlsFault};
pub use payload::{ImageFormat, PayloadGenerator, example_spec};
pub use session::{SampleSender, SessionEvent, SessionHandle};
pub use validate::{validate_chunk, validate_spec};

pub use tacsushi_proto::code_name;
/// The generated contract types, re-exported so users need not depend on
/// `tacsushi-proto` directly.
pub use tacsushi_proto::v1 as proto;
