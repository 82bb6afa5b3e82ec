//! The `tacsushi-server` binary's start-up: flags it refuses, a taken metrics
//! port, where it finds ONNX Runtime when `--ort-lib` is not given, and plain
//! logs when stderr is not a terminal. None of these runs gets as far as
//! loading a model (the model directory does not exist), so each is quick.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The workspace's ONNX Runtime, as `make setup` installs it.
/// (The tests expect the build tree, `target/`, inside the workspace.)
fn workspace_library() -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("workspace root");
    let path = root.join(".ort/lib/libonnxruntime.so");
    assert!(path.is_file(), "ONNX Runtime not found at {}: run `make test` (or `scripts/setup.sh`) to install it", path.display());
    path
}

/// Runs `binary` with `args` after a model directory that does not exist,
/// without any TACSUSHI_* or ORT_DYLIB_PATH from the environment.
fn run(binary: &Path, args: &[&str]) -> Output {
    let mut cmd = Command::new(binary);
    cmd.args(["--model-dir", "/nonexistent/tacsushi-model", "--listen", "127.0.0.1:0"]).args(args);
    for (var, _) in std::env::vars_os() {
        if var.to_str().is_some_and(|v| v.starts_with("TACSUSHI_") || v == "ORT_DYLIB_PATH") {
            cmd.env_remove(var);
        }
    }
    cmd.output().expect("run tacsushi-server")
}

fn server() -> &'static Path {
    Path::new(env!("CARGO_BIN_EXE_tacsushi-server"))
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// A directory outside the workspace, with a link to the server binary in it.
fn outside_copy(name: &str) -> (PathBuf, PathBuf) {
    let dir = std::env::temp_dir().join(format!("tacsushi-cli-start-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    let exe = dir.join("tacsushi-server");
    if std::fs::hard_link(server(), &exe).is_err() {
        std::fs::copy(server(), &exe).expect("copy the server binary");
    }
    (dir, exe)
}

#[test]
fn zero_counts_are_usage_errors_naming_the_flag() {
    for flag in ["--max-batch", "--workers", "--queue", "--max-connections"] {
        let out = run(server(), &[flag, "0", "--metrics-listen", "off"]);
        let err = stderr(&out);
        assert_eq!(out.status.code(), Some(2), "{flag} 0: {err}");
        assert!(err.contains(flag) && err.contains("must be at least 1"), "{flag} 0: {err}");
    }
    let out = run(server(), &["--handshake-timeout", "0s", "--metrics-listen", "off"]);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(stderr(&out).contains("must be longer than 0"), "{}", stderr(&out));
}

#[test]
fn a_taken_metrics_port_is_one_line_naming_the_error_once_and_the_way_out() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    let addr = taken.local_addr().expect("address").to_string();
    let out = run(server(), &["--metrics-listen", &addr, "--ort-lib", "/nonexistent/libonnxruntime.so"]);
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains(&format!("cannot serve metrics on {addr}")), "{err}");
    assert_eq!(err.matches("os error").count(), 1, "the OS error once: {err}");
    assert!(err.contains("--metrics-listen off"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
}

#[test]
fn without_ort_lib_the_library_of_the_binarys_own_workspace_is_loaded_and_logged_plainly() {
    // From the build tree: target/debug/tacsushi-server finds the workspace's .ort/lib.
    let out = run(server(), &["--metrics-listen", "off"]);
    let err = stderr(&out);
    assert!(err.contains("ONNX Runtime loaded") && err.contains(&workspace_library().display().to_string()), "{err}");
    // stderr is a pipe here: no colour codes.
    assert!(!err.contains('\u{1b}'), "ANSI escapes in piped logs: {err:?}");
    // It went on to the package, which does not exist.
    assert!(err.contains("/nonexistent/tacsushi-model"), "{err}");
}

#[test]
fn a_binary_outside_any_checkout_uses_the_library_beside_it_or_says_how_to_get_one() {
    let (dir, exe) = outside_copy("library");
    let out = run(&exe, &["--metrics-listen", "off"]);
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(1), "{err}");
    for want in ["ONNX Runtime library not found", "--ort-lib", "ORT_DYLIB_PATH", "make demo", "scripts/setup.sh"] {
        assert!(err.contains(want), "{want:?} missing: {err}");
    }
    // Never the build checkout's library, which the old default pointed at.
    assert!(!err.contains("ONNX Runtime loaded"), "{err}");

    std::os::unix::fs::symlink(workspace_library(), dir.join("libonnxruntime.so")).expect("symlink the library");
    let out = run(&exe, &["--metrics-listen", "off"]);
    let err = stderr(&out);
    assert!(err.contains("ONNX Runtime loaded") && err.contains(&dir.join("libonnxruntime.so").display().to_string()), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
