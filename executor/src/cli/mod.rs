//! Subcommand implementations for the `tacsushi-executor` binary.

pub mod check_pose;
#[cfg(feature = "sim")]
pub mod collect;
pub mod config;
pub mod config_keys;
pub mod inspect;
pub mod label;
pub mod ros_args;
pub mod run;
pub mod sim_task;
pub mod startup;
pub mod teleop;

/// The exit statuses, one meaning each, the same for every TacSushi binary
/// (docs/exit-codes.md; the systemd unit restarts on none of 1-4).
pub mod exit {
    /// The job ran to the end (or was interrupted with Ctrl-C / SIGTERM).
    pub const OK: u8 = 0;
    /// Refused before the hand moved: a setting, file, server or pose that
    /// cannot be used (the message names it), or nothing to act on arrived.
    /// The checkers (`config-check`, `check-pose`) exit 1 for a refused input.
    pub const REFUSED: u8 = 1;
    /// Usage: the command line (or a line of input) cannot be parsed.
    pub const USAGE: u8 = 2;
    /// Stopped early and safely for a reason it prints (the hand holds its
    /// last safe target), or ran without executing anything.
    pub const STOPPED: u8 = 3;
    /// Ran to the end, but a threshold was not met: `--fail-on-miss` with
    /// misses, or the guard cut more than `--max-cut-share` of the chunks.
    pub const THRESHOLD: u8 = 4;
    /// Internal: an I/O failure on stdin/stdout, or a bug (report it).
    pub const INTERNAL: u8 = 5;
}

/// A flag whose values are a library enum's names (`Outcome`, `Mode`,
/// `CommandMode`): the library types know nothing of clap; the names and the
/// help's list come from their `ALL` and `as_str`.
pub fn named_parser<T: Copy + Send + Sync + 'static, const N: usize>(
    all: [T; N],
    name: fn(T) -> &'static str,
) -> impl clap::builder::TypedValueParser<Value = T> {
    use clap::builder::TypedValueParser as _;
    clap::builder::PossibleValuesParser::new(all.map(name))
        .try_map(move |s| all.into_iter().find(|&v| name(v) == s).ok_or_else(|| format!("unknown value {s:?}")))
}

/// The exit status of a finished run: 0, or the failure's class.
pub fn run_status(failure: Option<&tacsushi_executor::control::RunFailure>) -> u8 {
    use tacsushi_executor::control::RunFailure;
    match failure {
        None => exit::OK,
        Some(RunFailure::NeverStarted(_)) => exit::REFUSED,
        Some(RunFailure::Stopped(_)) => exit::STOPPED,
        Some(RunFailure::GuardCut(_)) => exit::THRESHOLD,
    }
}
