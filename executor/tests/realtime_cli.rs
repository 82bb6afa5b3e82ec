//! The real-time options of `tacsushi-executor teleop` (and `config-check`)
//! end to end, on the shipped replay: `--servo-cpu K` outside the allowed
//! set is refused at start-up naming the set; inside it, the summary reports
//! the servo thread on K (read back) and the others on the rest; a run with
//! `--lock-memory` locks or is refused naming the fix, whichever the test
//! process's own privilege (read here, independently) calls for. No timing
//! is checked.

use std::path::PathBuf;
use std::process::Command;

fn replay() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("teleop/rice_ball_grasp.jsonl")
}

/// `teleop --hand sim` on the replay for 2 s with `extra` (a loaded host still gets updates in): (exit code, stdout, stderr).
fn teleop(extra: &[&str]) -> (Option<i32>, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_tacsushi-executor"))
        .args(["teleop", "--hand", "sim", "--duration", "2s", "--json", "--landmarks"])
        .arg(replay())
        .args(extra)
        .env_remove("TACSUSHI_SERVO_CPU")
        .env_remove("TACSUSHI_LOCK_MEMORY")
        .env_remove("TACSUSHI_SERVO_SCHED")
        .output()
        .expect("run tacsushi-executor");
    (out.status.code(), String::from_utf8_lossy(&out.stdout).into_owned(), String::from_utf8_lossy(&out.stderr).into_owned())
}

/// `config-check` on a config file holding `toml` (in a scratch folder named
/// after `tag`): (exit code, stderr).
fn config_check(tag: &str, toml: &str) -> (Option<i32>, String) {
    let dir = std::env::temp_dir().join(format!("tacsushi-realtime-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("executor.toml");
    std::fs::write(&file, toml).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_tacsushi-executor")).arg("config-check").arg(&file).output().expect("config-check");
    let _ = std::fs::remove_dir_all(&dir);
    (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned())
}

/// A field of this process's `/proc/self/status`.
fn status(key: &str) -> String {
    let text = std::fs::read_to_string("/proc/self/status").expect("/proc/self/status");
    text.lines().find_map(|l| l.strip_prefix(key).and_then(|r| r.strip_prefix(':'))).map(|v| v.trim().to_owned()).expect(key)
}

/// This process's allowed CPUs (a child starts with the same), from `Cpus_allowed_list`.
fn allowed_cpus() -> Vec<usize> {
    let mut cpus = Vec::new();
    for part in status("Cpus_allowed_list").split(',') {
        match part.split_once('-') {
            Some((a, b)) => cpus.extend(a.parse::<usize>().unwrap()..=b.parse::<usize>().unwrap()),
            None => cpus.push(part.parse().unwrap()),
        }
    }
    cpus
}

#[test]
fn a_servo_cpu_outside_the_allowed_set_is_refused_naming_the_set() {
    let (code, _, err) = teleop(&["--servo-cpu", "4095"]);
    assert_eq!(code, Some(1), "{err}");
    let allowed = status("Cpus_allowed_list");
    assert!(err.contains(&format!("--servo-cpu 4095: CPU 4095 is not one this process may run on (allowed: {allowed})")), "{err}");
    assert_eq!(err.lines().count(), 1, "one line: {err}");
}

#[test]
fn config_check_refuses_the_same_cpu_naming_the_key() {
    let (code, err) = config_check("servo-cpu", "hand = \"sim\"\n[run]\nservo_cpu = 4095\n");
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("--servo-cpu (config key `run.servo_cpu`) 4095: CPU 4095 is not one"), "{err}");
}

#[test]
fn a_pinned_run_reports_the_servo_cpu_read_back_and_the_others() {
    let allowed = allowed_cpus();
    let cpu = *allowed.last().expect("a CPU");
    let (code, out, err) = teleop(&["--servo-cpu", &cpu.to_string()]);
    if allowed.len() == 1 {
        assert_eq!(code, Some(1), "{err}");
        assert!(err.contains("is the only one this process may run on"), "{err}");
        return;
    }
    assert_eq!(code, Some(0), "{err}");
    let summary: serde_json::Value = serde_json::from_str(&out).expect("the --json summary");
    let others: Vec<usize> = allowed.iter().copied().filter(|&c| c != cpu).collect();
    assert_eq!(summary["servo_cpu"], serde_json::json!({ "cpu": cpu, "servo_thread": [cpu], "others": others }), "{out}");
    assert_eq!(summary["memory_lock"], serde_json::Value::Null);
}

#[test]
fn lock_memory_locks_or_is_refused_as_the_privilege_says() {
    let cap_ipc_lock = u64::from_str_radix(&status("CapEff"), 16).expect("CapEff") & (1 << 14) != 0;
    let limit = Command::new("sh").args(["-c", "ulimit -l"]).output().expect("sh");
    let unlimited = String::from_utf8_lossy(&limit.stdout).trim() == "unlimited";
    let (code, out, err) = teleop(&["--lock-memory"]);
    if cap_ipc_lock || unlimited {
        assert_eq!(code, Some(0), "{err}");
        let summary: serde_json::Value = serde_json::from_str(&out).expect("the --json summary");
        assert!(summary["memory_lock"]["locked_kib"].as_u64().is_some_and(|k| k > 0), "{out}");
    } else {
        assert_eq!(code, Some(1), "{err}");
        assert!(err.contains("--lock-memory: the executor may lock only") && err.contains("LimitMEMLOCK=infinity"), "{err}");
    }
}

/// `config-check` tries `fifo` as `run` would: it passes when the process may
/// take SCHED_FIFO at 40 (CAP_SYS_NICE, or an RLIMIT_RTPRIO of 40 or more, read
/// here independently of the executor) and is refused naming the key and the fix
/// otherwise. (A cgroup without real-time runtime can refuse a privileged
/// process too; that refusal names the same fix.)
#[test]
fn config_check_tries_fifo_as_run_would() {
    let cap_sys_nice = u64::from_str_radix(&status("CapEff"), 16).expect("CapEff") & (1 << 23) != 0;
    let limit = Command::new("sh").args(["-c", "ulimit -r"]).output().expect("sh");
    let limit = String::from_utf8_lossy(&limit.stdout).trim().to_owned();
    let rtprio_ok = limit == "unlimited" || limit.parse::<u32>().is_ok_and(|l| l >= 40);
    let (code, err) = config_check("fifo", "hand = \"sim\"\n[run]\nservo_sched = \"fifo\"\n");
    if cap_sys_nice || rtprio_ok {
        assert_eq!(code, Some(0), "CAP_SYS_NICE {cap_sys_nice}, ulimit -r {limit}: {err}");
    } else {
        assert_eq!(code, Some(1), "{err}");
        assert!(err.contains("config key `run.servo_sched`") && err.contains("ulimit -r"), "{err}");
    }
}
