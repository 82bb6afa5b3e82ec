//! Generated types and service stubs for the TacSushi policy contract.
//!
//! The `.proto` in `proto/tacsushi/policy/v1/` is the source of truth and is
//! documented field by field; this crate compiles it, and holds the few rules
//! of the contract both sides compute ([`tactile`], [`code_name`]), and the checks both
//! run on their TLS files ([`pem`]).
//!
//! Both ends and any third-party client build from it alone: it must never
//! depend on the model crate, the server, the executor or an async runtime.

/// `tacsushi.policy.v1`: the policy service, its messages and the client/server stubs.
pub mod v1 {
    #![allow(clippy::all, missing_docs)]
    include!(concat!(env!("OUT_DIR"), "/tacsushi.policy.v1.rs"));
}

pub mod pem;
pub mod tactile;

/// Encoded `FileDescriptorSet` of the contract, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/policy_descriptor.bin"));

/// Contract version reported in `ModelSpec.contract_version`.
pub const CONTRACT_VERSION: u32 = 1;

/// The metadata key of the back-off hint on a RESOURCE_EXHAUSTED Predict (in
/// its trailers): a whole number of milliseconds after which the request is
/// expected to be admitted. Only the expected-wait refusal carries it; a full
/// queue gives no time.
pub const RETRY_AFTER_MS: &str = "retry-after-ms";

/// The name of a gRPC status code as gRPC documents it (`OK`,
/// `RESOURCE_EXHAUSTED`, ...), for metrics labels and summaries.
pub fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code;
    match code {
        Code::Ok => "OK",
        Code::Cancelled => "CANCELLED",
        Code::Unknown => "UNKNOWN",
        Code::InvalidArgument => "INVALID_ARGUMENT",
        Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        Code::NotFound => "NOT_FOUND",
        Code::AlreadyExists => "ALREADY_EXISTS",
        Code::PermissionDenied => "PERMISSION_DENIED",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::FailedPrecondition => "FAILED_PRECONDITION",
        Code::Aborted => "ABORTED",
        Code::OutOfRange => "OUT_OF_RANGE",
        Code::Unimplemented => "UNIMPLEMENTED",
        Code::Internal => "INTERNAL",
        Code::Unavailable => "UNAVAILABLE",
        Code::DataLoss => "DATA_LOSS",
        Code::Unauthenticated => "UNAUTHENTICATED",
    }
}
