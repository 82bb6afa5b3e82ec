//! The one place where errors become gRPC statuses.

use tacsushi_model::{InputError, RunError};
use tonic::{Code, Status};

/// Longest echo of one client-supplied string in a message, in characters.
pub const ECHO_CHARS: usize = 64;

/// Most client-supplied values one message echoes.
pub const ECHO_ITEMS: usize = 16;

/// Longest message the server puts in a status (bytes). A status message
/// travels as the `grpc-message` header, percent-encoded (up to 3 bytes per
/// byte), and common clients refuse headers over 8 KiB (grpcio's default) or
/// 16 KiB: 1 KiB keeps every message under 4 KiB on the wire.
pub const MAX_MESSAGE_BYTES: usize = 1024;

/// A client-supplied string as messages quote it: at most [`ECHO_CHARS`]
/// characters (then `…` and the full length), control characters escaped.
pub fn echo(value: &str) -> String {
    let mut out: String = value.chars().take(ECHO_CHARS).flat_map(Escaped::new).collect();
    let shown = value.char_indices().nth(ECHO_CHARS).map_or(value.len(), |(i, _)| i);
    if shown < value.len() {
        out.push_str(&format!("…({} bytes)", value.len()));
    }
    out
}

/// Client-supplied values as messages list them: the first [`ECHO_ITEMS`],
/// each through [`echo`], then how many more there were.
pub fn echo_list(values: &[String]) -> String {
    let mut out = values.iter().take(ECHO_ITEMS).map(|v| echo(v)).collect::<Vec<_>>().join(", ");
    if values.len() > ECHO_ITEMS {
        out.push_str(&format!(", … ({} more)", values.len() - ECHO_ITEMS));
    }
    out
}

/// `message` cut to at most [`MAX_MESSAGE_BYTES`] (on a character boundary):
/// the backstop behind [`echo`], for every message that can carry client input.
pub fn bounded(message: String) -> String {
    const CUT: &str = "… (message truncated)";
    if message.len() <= MAX_MESSAGE_BYTES {
        return message;
    }
    let mut end = MAX_MESSAGE_BYTES - CUT.len();
    while !message.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}{CUT}", &message[..end])
}

/// A character, or its escape when it is a control character (a client's
/// newline or escape sequence must not reach logs and terminals raw).
enum Escaped {
    Plain(Option<char>),
    Control(std::char::EscapeDebug),
}

impl Escaped {
    fn new(c: char) -> Self {
        if c.is_control() { Escaped::Control(c.escape_debug()) } else { Escaped::Plain(Some(c)) }
    }
}

impl Iterator for Escaped {
    type Item = char;
    fn next(&mut self) -> Option<char> {
        match self {
            Escaped::Plain(c) => c.take(),
            Escaped::Control(e) => e.next(),
        }
    }
}

/// An input field at fault: INVALID_ARGUMENT with the field path first.
pub fn invalid(e: &InputError) -> Status {
    Status::invalid_argument(bounded(e.to_string()))
}

/// The metadata key of the back-off hint, defined by the contract; only the
/// expected-wait refusal ([`RunError::QueueWait`]) carries it.
pub use tacsushi_proto::RETRY_AFTER_MS;

/// The back-off hint of a refusal for `expected` queue wait over `bound`:
/// the excess, which the queue ahead drains in that time, rounded up to whole
/// milliseconds and at least 1 ms.
pub fn retry_after_ms(expected: std::time::Duration, bound: std::time::Duration) -> u64 {
    let excess = expected.saturating_sub(bound);
    u64::try_from(excess.as_micros().div_ceil(1000)).unwrap_or(u64::MAX).max(1)
}

/// An inference failure.
pub fn run_error(e: &RunError) -> Status {
    match e {
        RunError::Overloaded => Status::resource_exhausted("inference queue is full; retry with backoff"),
        RunError::QueueWait { expected, bound } => {
            let mut status = Status::resource_exhausted(format!(
                "expected queue wait {:.1} ms exceeds --max-queue-wait {:.1} ms; retry with backoff",
                expected.as_secs_f64() * 1e3,
                bound.as_secs_f64() * 1e3
            ));
            status.metadata_mut().insert(RETRY_AFTER_MS, retry_after_ms(*expected, *bound).into());
            status
        }
        RunError::WorkerGone => Status::unavailable("inference workers stopped (server shutting down)"),
        RunError::DeadlineExceeded { needed, left } => Status::deadline_exceeded(format!(
            "not computed: the queue and the model need at least {:.2} ms, the deadline leaves {:.2} ms; \
             allow more time or add capacity",
            needed.as_secs_f64() * 1e3,
            left.as_secs_f64() * 1e3
        )),
        RunError::Onnx { .. } | RunError::Panicked { .. } => Status::internal(format!("inference failed: {e}")),
    }
}

/// A deadline that passed while the request was queued or computing.
pub fn deadline_passed() -> Status {
    Status::deadline_exceeded("the deadline passed while the request was queued or computing")
}

/// A call that arrived after shutdown began.
pub fn shutting_down() -> Status {
    Status::unavailable("server is shutting down; reconnect to another instance")
}

/// A Session stream the transport could not read on (a message over the size
/// limit is OUT_OF_RANGE, one that is not valid protobuf INTERNAL): the code
/// is kept, the message says the session is over.
pub fn stream_broken(cause: &Status) -> Status {
    Status::new(cause.code(), bounded(format!("session ended: a message could not be read ({}); open a new session", cause.message())))
}

/// True for the errors tonic's decoder raises on a message it cannot read
/// (over the size limit: OUT_OF_RANGE; not valid protobuf: INTERNAL), as
/// opposed to the connection itself going away (UNKNOWN, CANCELLED, ...).
pub fn is_unreadable_message(status: &Status) -> bool {
    matches!(status.code(), Code::OutOfRange | Code::Internal)
}

/// A chunk the model computed with a non-finite target: withheld, because no
/// client should receive it as a valid answer.
pub fn non_finite(step: usize, actuator: &str, value: f32) -> Status {
    Status::internal(format!(
        "the model produced {value} for actuator '{actuator}' at chunk step {step}; the chunk is withheld (check the model's numerics)"
    ))
}

/// The numeric code of a status, for `MessageError.code`.
pub fn code_number(code: Code) -> i32 {
    code as i32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn echoes_are_cut_escaped_and_counted() {
        assert_eq!(echo("front"), "front");
        let long = "é".repeat(100);
        assert_eq!(echo(&long), format!("{}…(200 bytes)", "é".repeat(64)));
        assert_eq!(echo(&"x".repeat(64)), "x".repeat(64), "exactly the limit is not cut");
        assert_eq!(echo("a\nb\u{1b}[31m"), "a\\nb\\u{1b}[31m");
        let names: Vec<String> = (0..20).map(|i| format!("n{i}")).collect();
        assert_eq!(echo_list(&names[..2]), "n0, n1");
        let listed = echo_list(&names);
        assert!(listed.starts_with("n0, n1,") && listed.ends_with("n15, … (4 more)"), "{listed}");
    }

    #[test]
    fn an_expected_wait_refusal_carries_its_retry_hint() {
        let ms = std::time::Duration::from_micros;
        let s = run_error(&RunError::QueueWait { expected: ms(62_300), bound: ms(50_000) });
        assert_eq!(s.code(), Code::ResourceExhausted);
        assert_eq!(s.metadata().get(RETRY_AFTER_MS).and_then(|v| v.to_str().ok()), Some("13"), "{s:?}");
        assert!(s.message().contains("retry with backoff"), "{}", s.message());
        // Rounded up, at least 1 ms, never negative.
        assert_eq!(retry_after_ms(ms(50_001), ms(50_000)), 1);
        assert_eq!(retry_after_ms(ms(40_000), ms(50_000)), 1);
        assert_eq!(retry_after_ms(ms(52_000), ms(50_000)), 2);
        // A full queue gives no time.
        assert!(run_error(&RunError::Overloaded).metadata().get(RETRY_AFTER_MS).is_none());
    }

    #[test]
    fn messages_are_bounded_on_a_character_boundary() {
        assert_eq!(bounded("short".into()), "short");
        for filler in ["a", "é", "寿"] {
            let m = bounded(filler.repeat(5000));
            assert!(m.len() <= MAX_MESSAGE_BYTES && m.ends_with("(message truncated)"), "{} bytes", m.len());
        }
        let worst = echo_list(&vec!["寿".repeat(10_000); 10_000]);
        assert!(worst.len() <= ECHO_ITEMS * (ECHO_CHARS * 3 + 20) + 20, "{} bytes", worst.len());
    }
}
