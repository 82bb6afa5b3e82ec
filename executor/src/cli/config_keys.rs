//! The config file's vocabulary: every key, the `run` flag it stands for and
//! its kind, and the annotation that names the key beside a flag in a
//! message. The file reader (`config`) and `run`'s error path both use it.

/// How a key's TOML value becomes flag arguments.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Kind {
    /// A string, passed as is.
    Str,
    /// A path: relative ones are taken from the config file's folder.
    Path,
    /// An integer or a float.
    Num,
    /// `true` passes the flag, `false` leaves it out.
    Bool,
}

/// Every key the file may hold, the `run` flag it sets, and its kind
/// (`[cameras]` is separate: one `--camera NAME=TOPIC` per entry).
pub(super) const KEYS: &[(&str, &str, Kind)] = &[
    ("hand", "--hand", Kind::Str),
    ("instruction", "--instruction", Kind::Str),
    ("server.url", "--server", Kind::Str),
    ("server.tls_ca", "--tls-ca", Kind::Path),
    ("server.tls_cert", "--tls-cert", Kind::Path),
    ("server.tls_key", "--tls-key", Kind::Path),
    ("server.tls_server_name", "--tls-server-name", Kind::Str),
    ("server.token_file", "--token-file", Kind::Path),
    ("run.mode", "--mode", Kind::Str),
    ("run.duration", "--duration", Kind::Str),
    ("run.servo_hz", "--servo-hz", Kind::Num),
    ("run.servo_sched", "--servo-sched", Kind::Str),
    ("run.lock_memory", "--lock-memory", Kind::Bool),
    ("run.servo_cpu", "--servo-cpu", Kind::Num),
    ("run.exec_steps", "--exec-steps", Kind::Num),
    ("run.prefetch_steps", "--prefetch-steps", Kind::Num),
    ("run.sync_deadline", "--sync-deadline", Kind::Str),
    ("run.chunk_transition", "--chunk-transition", Kind::Str),
    ("run.blend_weight", "--blend-weight", Kind::Num),
    ("run.ramp_steps", "--ramp-steps", Kind::Num),
    ("guard.max_rate", "--max-rate", Kind::Num),
    ("guard.margin", "--margin", Kind::Num),
    ("guard.low_pass", "--low-pass", Kind::Num),
    ("record.path", "--record", Kind::Path),
    ("record.episode_dir", "--episode-dir", Kind::Path),
    ("record.task", "--task", Kind::Str),
    ("record.hz", "--record-hz", Kind::Num),
    ("ros.master_uri", "--ros-master-uri", Kind::Str),
    ("ros.command_mode", "--command-mode", Kind::Str),
    ("ros.joint_prefix", "--joint-prefix", Kind::Str),
    ("ros.joint_states_topic", "--joint-states-topic", Kind::Str),
    ("ros.tactile_topic", "--tactile-topic", Kind::Str),
    ("ros.trajectory_topic", "--trajectory-topic", Kind::Str),
    ("ros.stale_after", "--ros-stale-after", Kind::Str),
    ("ros.loss_timeout", "--ros-loss-timeout", Kind::Str),
    ("ros.startup_timeout", "--ros-startup-timeout", Kind::Str),
    ("ros.camera_max_age", "--camera-max-age", Kind::Str),
    ("ros.camera_placeholder", "--camera-placeholder", Kind::Bool),
];

/// The tables keys may live in (besides the top level).
pub(super) const TABLES: &[&str] = &["server", "run", "guard", "record", "ros", "cameras"];

/// The key that sets `flag`, for messages (`--camera` is `[cameras]`).
fn key_of(flag: &str) -> Option<&'static str> {
    if flag == "--camera" {
        return Some("cameras");
    }
    KEYS.iter().find(|(_, f, _)| *f == flag).map(|(k, _, _)| *k)
}

/// The keys of `table` (`run.servo_hz` is `servo_hz` of `run`), for a message.
pub(super) fn known_keys(table: &str) -> String {
    let prefix = format!("{table}.");
    KEYS.iter().filter_map(|(k, _, _)| k.strip_prefix(&prefix)).collect::<Vec<_>>().join(", ")
}

/// Names the config key next to each `--flag` a message mentions.
pub fn name_keys(message: &str) -> String {
    let mut out = String::with_capacity(message.len() + 32);
    let mut rest = message;
    while let Some(i) = rest.find("--") {
        out.push_str(&rest[..i]);
        let tail = &rest[i..];
        let end = tail[2..].find(|c: char| !(c.is_ascii_alphanumeric() || c == '-')).map_or(tail.len(), |e| e + 2);
        let flag = &tail[..end];
        out.push_str(flag);
        if let Some(key) = key_of(flag) {
            out.push_str(&format!(" (config key `{key}`)"));
        }
        rest = &tail[end..];
    }
    out.push_str(rest);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn name_keys_annotates_flags() {
        assert_eq!(
            name_keys("--ros-loss-timeout (1ms) must be at least --ros-stale-after (30ms)"),
            "--ros-loss-timeout (config key `ros.loss_timeout`) (1ms) must be at least --ros-stale-after (config key `ros.stale_after`) (30ms)"
        );
        assert_eq!(name_keys("--nope x"), "--nope x");
    }
}
