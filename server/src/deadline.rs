//! The gRPC deadline of a call, read from its `grpc-timeout` header.
//!
//! The header is `TimeoutValue TimeoutUnit`: at most 8 ASCII digits, then one
//! of `H`, `M`, `S`, `m`, `u`, `n` (gRPC over HTTP/2, "Requests").

use std::time::{Duration, Instant};

use tonic::metadata::MetadataMap;

/// Longest head start the server takes on the client's deadline.
const MARGIN: Duration = Duration::from_millis(1);

/// The instant by which the server gives up on the call: the client's
/// deadline counted from `received`, less a margin (1 ms, or a tenth of a
/// shorter timeout). tonic's transport also times the call and would answer
/// CANCELLED; giving up just before it lets DEADLINE_EXCEEDED, the status the
/// contract promises, reach the client, who could not use a later answer
/// anyway. `None` when the client set no deadline or the header is malformed
/// (tonic itself ignores a malformed header too).
pub fn from_metadata(metadata: &MetadataMap, received: Instant) -> Option<Instant> {
    let value = metadata.get("grpc-timeout")?.to_str().ok()?;
    let timeout = parse(value)?;
    received.checked_add(timeout - MARGIN.min(timeout / 10))
}

/// Parses a `grpc-timeout` value.
pub fn parse(value: &str) -> Option<Duration> {
    let split = value.len().checked_sub(1)?;
    let (digits, unit) = value.split_at(split);
    if digits.is_empty() || digits.len() > 8 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_deadline_counts_from_receipt_less_a_margin() {
        let t0 = Instant::now();
        let cases = [("100m", 99_000), ("5m", 4_500), ("0n", 0)];
        for (value, want_us) in cases {
            let mut m = MetadataMap::new();
            m.insert("grpc-timeout", value.parse().unwrap());
            assert_eq!(from_metadata(&m, t0), Some(t0 + Duration::from_micros(want_us)), "{value}");
        }
        assert_eq!(from_metadata(&MetadataMap::new(), t0), None);
    }

    #[test]
    fn parses_every_unit_and_refuses_malformed_values() {
        let cases: [(&str, Option<Duration>); 12] = [
            ("1H", Some(Duration::from_secs(3600))),
            ("2M", Some(Duration::from_secs(120))),
            ("3S", Some(Duration::from_secs(3))),
            ("250m", Some(Duration::from_millis(250))),
            ("99999999u", Some(Duration::from_micros(99_999_999))),
            ("7n", Some(Duration::from_nanos(7))),
            ("123456789m", None),
            ("m", None),
            ("", None),
            ("10x", None),
            ("-1S", None),
            ("1.5S", None),
        ];
        for (value, want) in cases {
            assert_eq!(parse(value), want, "{value:?}");
        }
    }
}
