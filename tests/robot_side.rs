//! The robot side stays thin: as the hand controller builds them, the executor
//! and the client library depend on neither ONNX Runtime nor the model crate.
//!
//! `cargo test --workspace` itself compiles the client with its `inproc`
//! feature (a dev-dependency of this crate), so the check asks Cargo for each
//! package's own dependency tree, as `cargo build -p tacsushi-executor` sees it.

use std::process::Command;

/// Runs `cargo tree -p PACKAGE -e normal -i DEP` and returns (success, output).
fn inverted_tree(package: &str, dep: &str) -> (bool, String) {
    let out = Command::new(env!("CARGO"))
        .current_dir(tacsushi_tests::workspace())
        .args(["tree", "--locked", "--offline", "-p", package, "-e", "normal", "-i", dep])
        .output()
        .expect("cannot run cargo tree");
    (out.status.success(), format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
}

#[test]
fn executor_and_client_do_not_depend_on_onnx_runtime_or_the_model() {
    for package in ["tacsushi-executor", "tacsushi-client"] {
        for dep in ["ort", "ort-sys", "tacsushi-model", "tokenizers"] {
            let (found, output) = inverted_tree(package, dep);
            assert!(!found && output.contains("did not match any packages"), "{package} depends on {dep}:\n{output}");
        }
    }
    // The check can fail: the server does depend on them.
    let (found, output) = inverted_tree("tacsushi-server", "ort");
    assert!(found && output.contains("ort v"), "{output}");
}
