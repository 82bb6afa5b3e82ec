//! The `check-pose` binary end to end: stdin in, JSON lines and exit codes out.

use std::io::Write;
use std::process::{Command, Stdio};

fn check_pose(args: &[&str], stdin: &str) -> (i32, String, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_tacsushi-executor"))
        .arg("check-pose")
        .args(args)
        .env_remove("TACSUSHI_COLLISION_MARGIN")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn tacsushi-executor");
    // A usage error exits before reading stdin; the write then sees a closed pipe.
    match child.stdin.take().expect("stdin").write_all(stdin.as_bytes()) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => {}
        Err(e) => panic!("write stdin: {e}"),
    }
    let out = child.wait_with_output().expect("wait");
    (out.status.code().unwrap_or(-1), String::from_utf8_lossy(&out.stdout).into_owned(), String::from_utf8_lossy(&out.stderr).into_owned())
}

const OPEN: &str = "[0,0,0,0, 0,0,0,0, 0,0,0,0, 0,0,0,0]\n";
const FFJ4_20DEG: &str = "{\"actuators\":[0,0,0.349, 0,0,0, 0,0,0, 0,0,0,0]}\n";

#[test]
fn exit_codes() {
    assert_eq!(check_pose(&[], OPEN).0, 0);
    assert_eq!(check_pose(&[], FFJ4_20DEG).0, 1);
    let (code, out, err) = check_pose(&[], &format!("{OPEN}[1,2,3]\n{FFJ4_20DEG}"));
    assert_eq!(code, 2);
    assert_eq!(out.lines().count(), 2);
    let e: serde_json::Value = serde_json::from_str(err.lines().next().expect("error line")).expect("JSON");
    assert_eq!(e["line"], 2);
}

#[test]
fn margin_flag_and_env() {
    // At a 3 mm margin the open hand's 2.8 mm fingertip gap counts as colliding.
    assert_eq!(check_pose(&["--margin", "0.003"], OPEN).0, 1);
    let mut child = Command::new(env!("CARGO_BIN_EXE_tacsushi-executor"))
        .args(["check-pose"])
        .env("TACSUSHI_COLLISION_MARGIN", "0.003")
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn");
    child.stdin.take().expect("stdin").write_all(OPEN.as_bytes()).expect("write");
    assert_eq!(child.wait().expect("wait").code(), Some(1));
    // A negative margin is a usage error.
    assert_eq!(check_pose(&["--margin", "-0.001"], OPEN).0, 2);
}

#[test]
fn output_shape() {
    let (_, out, _) = check_pose(&["--split", "both"], FFJ4_20DEG);
    let v: serde_json::Value = serde_json::from_str(out.trim()).expect("JSON");
    for key in ["line", "min_distance", "closest_pair", "colliding_pairs", "fingertips", "collides", "split"] {
        assert!(v.get(key).is_some(), "missing {key}: {v}");
    }
    for tip in ["ff", "mf", "rf", "th"] {
        assert_eq!(v["fingertips"][tip].as_array().map(Vec::len), Some(3));
    }
}

#[test]
fn help_has_an_example() {
    let out = Command::new(env!("CARGO_BIN_EXE_tacsushi-executor")).args(["check-pose", "--help"]).output().expect("run --help");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("Examples:") && text.contains("--margin") && text.contains("middle-first"), "{text}");
}
