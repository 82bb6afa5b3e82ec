//! `--config executor.toml` for `tacsushi-executor run`, and
//! `tacsushi-executor config-check executor.toml`.
//!
//! The file holds what differs per hand or lab (see
//! `deploy/executor.example.toml`). It is turned into the `run` flags it
//! stands for, placed before the command line's own, and parsed by the same
//! clap definitions, so a file value is checked exactly as the flag is.
//! Precedence, highest first: **command-line flag > config file >
//! environment variable (ROS_MASTER_URI, TACSUSHI_SERVER, ...) > built-in
//! default**. A `--camera NAME=TOPIC` flag replaces the file's camera of that
//! name and adds the others. Relative paths in the file are relative to the
//! file's folder.

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use clap::{Args, FromArgMatches as _};

use super::config_keys::{KEYS, Kind, TABLES, known_keys, name_keys};
use super::run::RunArgs;

/// A config file problem, naming the file and the key.
#[derive(Debug, thiserror::Error)]
#[error("{file}: {message}")]
pub struct ConfigError {
    file: String,
    message: String,
}

fn err(file: &Path, message: impl Into<String>) -> ConfigError {
    ConfigError { file: file.display().to_string(), message: message.into() }
}

/// The `run` flags `file` stands for, in a stable order (the key table's,
/// then the cameras in file order). Unknown keys and wrong value types are
/// errors naming the key.
pub fn flags_of(file: &Path) -> Result<Vec<OsString>, ConfigError> {
    let text = std::fs::read_to_string(file).map_err(|e| err(file, format!("cannot read the config file: {e}")))?;
    let doc: toml::Table = text.parse().map_err(|e: toml::de::Error| err(file, format!("not valid TOML: {}", e.to_string().trim_end())))?;
    let base = file.parent().map(Path::to_path_buf).unwrap_or_default();
    // Unknown keys first: a typo must not be silently ignored.
    for (k, v) in &doc {
        match v.as_table() {
            Some(t) if TABLES.contains(&k.as_str()) => {
                for sub in t.keys() {
                    let full = format!("{k}.{sub}");
                    if k != "cameras" && !KEYS.iter().any(|(key, _, _)| *key == full) {
                        return Err(err(file, format!("unknown key `{full}` (known: {})", known_keys(k))));
                    }
                }
            }
            Some(_) => return Err(err(file, format!("unknown table [{k}] (known: {})", TABLES.join(", ")))),
            None if KEYS.iter().any(|(key, _, _)| key == k) => {}
            None if TABLES.contains(&k.as_str()) => return Err(err(file, format!("`{k}` must be a table ([{k}])"))),
            None => return Err(err(file, format!("unknown key `{k}` (known at the top level: hand, instruction)"))),
        }
    }
    let mut flags: Vec<OsString> = Vec::new();
    for &(key, flag, kind) in KEYS {
        let value = match key.split_once('.') {
            Some((table, sub)) => doc.get(table).and_then(|t| t.get(sub)),
            None => doc.get(key),
        };
        let Some(value) = value else { continue };
        let bad = |want: &str| err(file, format!("key `{key}` ({flag}) must be {want}, not {}", value.type_str()));
        // `--flag=value`, one argument: a value such as "-1" is never taken for a flag.
        let with = |v: &std::ffi::OsStr| -> OsString {
            let mut a = OsString::from(format!("{flag}="));
            a.push(v);
            a
        };
        match (kind, value) {
            (Kind::Str, toml::Value::String(s)) => flags.push(with(s.as_ref())),
            (Kind::Path, toml::Value::String(s)) => {
                let p = Path::new(s);
                let p = if p.is_relative() { base.join(p) } else { p.to_path_buf() };
                flags.push(with(p.as_os_str()));
            }
            (Kind::Num, toml::Value::Integer(i)) => flags.push(with(i.to_string().as_ref())),
            (Kind::Num, toml::Value::Float(f)) => flags.push(with(f.to_string().as_ref())),
            (Kind::Bool, toml::Value::Boolean(b)) => {
                if *b {
                    flags.push(flag.into());
                }
            }
            (Kind::Str, _) => return Err(bad("a string")),
            (Kind::Path, _) => return Err(bad("a path string")),
            (Kind::Num, _) => return Err(bad("a number")),
            (Kind::Bool, _) => return Err(bad("true or false")),
        }
    }
    if let Some(cams) = doc.get("cameras").and_then(|t| t.as_table()) {
        for (name, topic) in cams {
            let Some(topic) = topic.as_str() else {
                return Err(err(
                    file,
                    format!("key `cameras.{name}` must be a topic string, e.g. \"/camera/{name}/image_raw/compressed\""),
                ));
            };
            flags.push(format!("--camera={name}={topic}").into());
        }
    }
    Ok(flags)
}

/// `argv` with `run --config FILE` expanded: the file's flags are put right
/// after `run`, before the command line's own, which override them (the
/// `run` parser lets a later flag replace an earlier one). Other commands are
/// returned unchanged.
pub fn expand(argv: Vec<OsString>) -> Result<Vec<OsString>, ConfigError> {
    let Some(run) = argv.iter().skip(1).position(|a| !a.to_string_lossy().starts_with('-')).map(|i| i + 1) else {
        return Ok(argv);
    };
    if argv[run] != "run" {
        return Ok(argv);
    }
    let mut files = Vec::new();
    let mut i = run + 1;
    while i < argv.len() {
        let a = argv[i].to_string_lossy();
        if a == "--" {
            break;
        }
        if a == "--config" {
            if let Some(f) = argv.get(i + 1) {
                files.push(PathBuf::from(f));
            }
            i += 2;
            continue;
        }
        if let Some(f) = a.strip_prefix("--config=") {
            files.push(PathBuf::from(f));
        }
        i += 1;
    }
    match files.as_slice() {
        [] => Ok(argv),
        [file] => {
            let flags = flags_of(file)?;
            let mut out = argv[..=run].to_vec();
            out.extend(flags);
            out.extend_from_slice(&argv[run + 1..]);
            Ok(out)
        }
        _ => Err(err(&files[1], "--config is given more than once; merge the files into one")),
    }
}

/// `tacsushi-executor config-check FILE`.
#[derive(Debug, Args)]
pub struct ConfigCheckArgs {
    /// The config file to validate (the file `run --config` would read).
    file: PathBuf,
}

pub const AFTER_HELP: &str = "\
Checks FILE as `tacsushi-executor run --config FILE` would read it (every key, its
type and value, the server URL and TLS/token files, the guard settings, the ROS
settings and cameras) without connecting to a hand or a server. Environment
variables still fill what the file leaves out, as they would for the run.

Exit status: 0 valid (a summary is printed); 1 invalid (one line naming the key, the
value, the allowed range and why); `run` refuses exactly what this refuses.";

/// Validates the file; 0 when usable, 1 with one line naming the key otherwise.
pub fn check(args: &ConfigCheckArgs) -> anyhow::Result<u8> {
    match check_file(&args.file) {
        Ok(summary) => {
            println!("{}: ok: {summary}", args.file.display());
            Ok(super::exit::OK)
        }
        Err(e) => {
            eprintln!("tacsushi-executor: config-check: {e}");
            Ok(super::exit::REFUSED)
        }
    }
}

fn check_file(file: &Path) -> Result<String, ConfigError> {
    let mut argv: Vec<OsString> = vec!["run".into()];
    argv.extend(flags_of(file)?);
    let cmd = RunArgs::augment_args(clap::Command::new("run")).args_override_self(true);
    let matches = cmd.try_get_matches_from(&argv).map_err(|e| err(file, clap_error(&e)))?;
    let run = RunArgs::from_arg_matches(&matches).map_err(|e| err(file, clap_error(&e)))?;
    run.check().map_err(|e| err(file, name_keys(&format!("{e:#}"))))
}

/// A clap error about a file-made flag, as one line naming the key.
fn clap_error(e: &clap::Error) -> String {
    let text = e.render().to_string();
    let line = text.lines().next().unwrap_or_default().trim_start_matches("error: ");
    name_keys(line)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(text: &str) -> (tempfile_dir::Dir, PathBuf) {
        let dir = tempfile_dir::Dir::new();
        let path = dir.0.join("executor.toml");
        std::fs::write(&path, text).unwrap();
        (dir, path)
    }

    /// A scratch folder removed on drop (no tempfile dependency in this crate).
    mod tempfile_dir {
        pub struct Dir(pub std::path::PathBuf);
        impl Dir {
            pub fn new() -> Self {
                static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
                let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let p = std::env::temp_dir().join(format!("tacsushi-config-test-{}-{n}", std::process::id()));
                std::fs::create_dir_all(&p).unwrap();
                Self(p)
            }
        }
        impl Drop for Dir {
            fn drop(&mut self) {
                let _ = std::fs::remove_dir_all(&self.0);
            }
        }
    }

    #[test]
    fn keys_become_flags_and_relative_paths_follow_the_file() {
        let (dir, path) = write(
            "hand = \"shadow-ros\"\n[guard]\nmax_rate = 0.2\nmargin = 0.01\n[record]\npath = \"out/x.mcap\"\n\
             [ros]\nmaster_uri = \"http://hand:11311\"\ncamera_placeholder = false\n[cameras]\nfront = \"/front/compressed\"\n",
        );
        let flags: Vec<String> = flags_of(&path).unwrap().into_iter().map(|f| f.into_string().unwrap()).collect();
        let rec = dir.0.join("out/x.mcap").display().to_string();
        let rec = format!("--record={rec}");
        assert_eq!(
            flags,
            [
                "--hand=shadow-ros",
                "--max-rate=0.2",
                "--margin=0.01",
                rec.as_str(),
                "--ros-master-uri=http://hand:11311",
                "--camera=front=/front/compressed"
            ]
        );
    }

    #[test]
    fn errors_name_the_key() {
        for (text, want) in [
            ("[guard]\nmax_rat = 1.0\n", "unknown key `guard.max_rat`"),
            ("[gaurd]\nmax_rate = 1.0\n", "unknown table [gaurd]"),
            ("hnad = \"sim\"\n", "unknown key `hnad`"),
            ("[guard]\nmax_rate = \"fast\"\n", "key `guard.max_rate` (--max-rate) must be a number"),
            ("[ros]\nstale_after = 30\n", "key `ros.stale_after` (--ros-stale-after) must be a string"),
            ("[cameras]\nfront = 3\n", "key `cameras.front` must be a topic string"),
            ("[ros\n", "not valid TOML"),
        ] {
            let (_dir, path) = write(text);
            let e = flags_of(&path).unwrap_err().to_string();
            assert!(e.contains(want), "{text:?}: {e}");
        }
    }

    #[test]
    fn command_line_flags_follow_the_file_and_win() {
        let (_dir, path) = write("[guard]\nmax_rate = 0.2\n[cameras]\nfront = \"/a\"\n");
        let argv = ["tacsushi-executor", "run", "--config", path.to_str().unwrap(), "--max-rate", "0.1"];
        let out: Vec<String> =
            expand(argv.iter().map(OsString::from).collect()).unwrap().into_iter().map(|a| a.into_string().unwrap()).collect();
        assert_eq!(&out[..2], ["tacsushi-executor", "run"]);
        assert_eq!(&out[2..4], ["--max-rate=0.2", "--camera=front=/a"]);
        assert_eq!(&out[4..], &argv[2..]);
        // And clap takes the last --max-rate.
        let cmd = RunArgs::augment_args(clap::Command::new("run")).args_override_self(true);
        let m = cmd.try_get_matches_from(&out[1..]).unwrap();
        assert_eq!(m.get_one::<f64>("max_rate"), Some(&0.1));
        // Other commands are untouched.
        let other: Vec<OsString> = ["x", "inspect", "--config", "y"].iter().map(OsString::from).collect();
        assert_eq!(expand(other.clone()).unwrap(), other);
    }

    #[test]
    fn real_time_keys_become_the_run_flags() {
        let (_dir, path) = write("[run]\nservo_sched = \"fifo:50\"\nlock_memory = true\nservo_cpu = 1\n");
        let flags: Vec<String> = flags_of(&path).unwrap().into_iter().map(|f| f.into_string().unwrap()).collect();
        assert_eq!(flags, ["--servo-sched=fifo:50", "--lock-memory", "--servo-cpu=1"]);
        let cmd = RunArgs::augment_args(clap::Command::new("run")).args_override_self(true);
        let m = cmd.try_get_matches_from(std::iter::once("run".to_owned()).chain(flags)).unwrap();
        assert!(m.get_flag("lock_memory"));
        assert_eq!(m.get_one::<usize>("servo_cpu"), Some(&1));
        let (_dir, path) = write("[run]\nlock_memory = false\n");
        assert!(flags_of(&path).unwrap().is_empty());
        let (_dir, path) = write("[run]\nservo_cpu = \"1\"\n");
        let e = flags_of(&path).unwrap_err().to_string();
        assert!(e.contains("key `run.servo_cpu` (--servo-cpu) must be a number"), "{e}");
    }
}
