//! Two code generators, both from files vendored in this crate, neither
//! needing a system tool:
//!
//! - the Rust types of the ROS 1 message definitions in `msgs/` (one folder
//!   per package, each with a minimal `package.xml`) into
//!   `$OUT_DIR/ros_msgs.rs`, included by `src/ros/msgs.rs`. Only `msgs/` is
//!   searched, never `ROS_PACKAGE_PATH`: the build must not depend on what ROS
//!   happens to be installed;
//! - the recording's protobuf schemas (`proto/foxglove/schemas.proto`,
//!   `proto/tacsushi/recording/v1/recording.proto`), compiled with protox (no
//!   `protoc`), with the encoded descriptor set kept: it is the schema data of
//!   the recording's protobuf channels, which Foxglove decodes messages with.

use std::path::PathBuf;

use prost::Message as _;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    ros_messages()?;
    recording_schemas()
}

fn ros_messages() -> Result<(), Box<dyn std::error::Error>> {
    let manifest = PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").ok_or("cargo sets CARGO_MANIFEST_DIR")?);
    let msgs = manifest.join("msgs");
    println!("cargo:rerun-if-changed={}", msgs.display());
    let (tokens, inputs) = roslibrust_codegen::find_and_generate_ros_messages_without_ros_package_path(vec![msgs.clone()])
        .map_err(|e| format!("cannot generate ROS message types from {}: {e}", msgs.display()))?;
    for path in inputs {
        println!("cargo:rerun-if-changed={}", path.display());
    }
    let out = PathBuf::from(std::env::var_os("OUT_DIR").ok_or("cargo sets OUT_DIR")?).join("ros_msgs.rs");
    std::fs::write(&out, tokens.to_string()).map_err(|e| format!("cannot write {}: {e}", out.display()))?;
    Ok(())
}

fn recording_schemas() -> Result<(), Box<dyn std::error::Error>> {
    let files = ["foxglove/schemas.proto", "tacsushi/recording/v1/recording.proto"];
    for f in files {
        println!("cargo:rerun-if-changed=proto/{f}");
    }
    let fds = protox::compile(files, ["proto"])?;
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out_dir.join("recording_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure().build_client(false).build_server(false).compile_fds(fds)?;
    Ok(())
}
