//! The `tacsushi-server` binary refuses unsafe or broken security settings
//! with one precise line, before it binds or loads anything (so these tests
//! need neither ONNX Runtime nor a model package). Lives in the server crate
//! because only there does Cargo provide the binary's path.

use std::path::PathBuf;
use std::process::{Command, Output};

/// Runs the server binary with `args` and a clean security environment.
fn server(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_tacsushi-server"));
    cmd.args(["--model-dir", "/nonexistent/tacsushi-model", "--ort-lib", "/nonexistent/libonnxruntime.so"]).args(args);
    for var in [
        "TACSUSHI_LISTEN",
        "TACSUSHI_TOKEN",
        "TACSUSHI_TOKEN_FILE",
        "TACSUSHI_TLS_CERT",
        "TACSUSHI_TLS_KEY",
        "TACSUSHI_TLS_CLIENT_CA",
        "TACSUSHI_METRICS_LISTEN",
    ] {
        cmd.env_remove(var);
    }
    cmd.envs(env.iter().copied());
    cmd.output().expect("run tacsushi-server")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn temp_file(name: &str, text: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("tacsushi-cli-security-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let path = dir.join(name);
    std::fs::write(&path, text).expect("write temp file");
    path
}

#[test]
fn an_exposed_address_without_authentication_is_refused_before_binding() {
    for listen in ["0.0.0.0:0", "[::]:0"] {
        let out = server(&["--listen", listen], &[]);
        let err = stderr(&out);
        assert!(!out.status.success(), "{listen}: {err}");
        assert!(err.contains(&format!("refusing to listen on {listen}")), "{err}");
        for fix in ["--listen 127.0.0.1", "--token-file", "TACSUSHI_TOKEN", "--tls-client-ca", "--insecure"] {
            assert!(err.contains(fix), "{err} should name {fix}");
        }
        // Nothing was bound or loaded: no "listening" line, no model or runtime error.
        assert!(!err.contains("listening") && !err.contains("nonexistent"), "{err}");
        assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
    }
}

#[test]
fn an_empty_token_and_unreadable_files_are_named() {
    let out = server(&["--listen", "127.0.0.1:0"], &[("TACSUSHI_TOKEN", "  \n")]);
    let err = stderr(&out);
    assert!(!out.status.success());
    assert!(err.contains("bearer token from TACSUSHI_TOKEN is empty"), "{err}");

    let empty = temp_file("empty.token", "\n");
    let out = server(&["--listen", "127.0.0.1:0", "--token-file", empty.to_str().unwrap()], &[]);
    let err = stderr(&out);
    assert!(!out.status.success());
    assert!(err.contains(&format!("--token-file {} is empty", empty.display())), "{err}");

    let out = server(&["--listen", "127.0.0.1:0", "--token-file", "/nonexistent/token"], &[]);
    let err = stderr(&out);
    assert!(err.contains("cannot read --token-file /nonexistent/token"), "{err}");

    let garbage = temp_file("garbage.pem", "not a certificate\n");
    let g = garbage.to_str().unwrap();
    let out = server(&["--listen", "127.0.0.1:0", "--tls-cert", g, "--tls-key", g], &[]);
    let err = stderr(&out);
    assert!(!out.status.success());
    assert!(err.contains(&format!("--tls-cert file {g}: no PEM `CERTIFICATE` block")), "{err}");

    let out = server(&["--listen", "127.0.0.1:0", "--tls-cert", g], &[]);
    assert_eq!(out.status.code(), Some(2), "--tls-cert without --tls-key is a usage error: {}", stderr(&out));
    let _ = std::fs::remove_dir_all(garbage.parent().unwrap());
}
