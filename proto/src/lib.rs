//! Generated types and service stubs for the TacSushi policy contract.
//!
//! The `.proto` in `proto/tacsushi/policy/v1/` is the source of truth and is
//! documented field by field; this crate only compiles it.

/// `tacsushi.policy.v1`: the policy service, its messages and the client/server stubs.
pub mod v1 {
    #![allow(clippy::all, missing_docs)]
    include!(concat!(env!("OUT_DIR"), "/tacsushi.policy.v1.rs"));
}

/// Encoded `FileDescriptorSet` of the contract, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/policy_descriptor.bin"));

/// Contract version reported in `ModelSpec.contract_version`.
pub const CONTRACT_VERSION: u32 = 1;
