//! The one duration syntax of every TacSushi command line.
//!
//! The server, the executor and the bench all parse durations with
//! `humantime`: a number and a unit, optionally several (`250ms`, `1.5s`,
//! `1m 30s`, `2h`). A bare number is refused rather than guessed, so
//! `--duration 10` is an error naming the fix, never ten milliseconds or ten
//! minutes by accident. This module adds the bound the bench needs on top.

use std::time::Duration;

/// Longest duration [`parse_duration`] accepts: one week (far beyond any
/// run, and small enough that adding it to an `Instant` cannot overflow).
pub const MAX_DURATION: Duration = Duration::from_secs(7 * 24 * 3600);

/// Parses a duration with humantime, at most [`MAX_DURATION`].
pub fn parse_duration(s: &str) -> Result<Duration, String> {
    let text = s.trim();
    let d = humantime::parse_duration(text).map_err(|e| format!("invalid duration {text:?}: {e} (examples: 250ms, 10s, 1m 30s)"))?;
    if d > MAX_DURATION {
        return Err(format!("invalid duration {text:?}: at most {} (one week)", humantime::format_duration(MAX_DURATION)));
    }
    Ok(d)
}

/// Like [`parse_duration`], but zero is refused.
pub fn parse_positive_duration(s: &str) -> Result<Duration, String> {
    let d = parse_duration(s)?;
    if d.is_zero() {
        return Err(format!("invalid duration {:?}: must be > 0", s.trim()));
    }
    Ok(d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_parse_the_way_server_and_executor_do() {
        for (text, want) in [("250ms", 250), ("10s", 10_000), ("1sec", 1000), ("1m 30s", 90_000), ("1s 500ms", 1500), ("1.5s", 1500)] {
            assert_eq!(parse_duration(text), Ok(Duration::from_millis(want)), "{text}");
            // The same syntax as the server's and executor's flags.
            assert_eq!(humantime::parse_duration(text).ok(), Some(Duration::from_millis(want)));
        }
        let bare = parse_duration("10").unwrap_err();
        assert!(bare.contains("\"10\"") && bare.contains("10s"), "{bare}");
        for bad in ["x", "-1s", "inf", "8d", "1e300m"] {
            assert!(parse_duration(bad).is_err(), "{bad}: {:?}", parse_duration(bad));
        }
        assert!(parse_positive_duration("0s").is_err());
        assert_eq!(parse_positive_duration("1ms"), Ok(Duration::from_millis(1)));
    }
}
