//! Compiles `tacsushi/policy/v1/policy.proto` with protox (a pure-Rust protobuf
//! compiler), so no system `protoc` is needed, and keeps the encoded descriptor
//! set for server reflection.
use prost::Message as _;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "tacsushi/policy/v1/policy.proto";
    println!("cargo:rerun-if-changed={proto}");
    let fds = protox::compile([proto], ["."])?;
    let out_dir = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out_dir.join("policy_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure().build_client(true).build_server(true).compile_fds(fds)?;
    Ok(())
}
