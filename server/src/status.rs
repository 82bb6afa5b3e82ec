//! The one place where errors become gRPC statuses.

use tacsushi_model::{InputError, RunError};
use tonic::{Code, Status};

/// An input field at fault: INVALID_ARGUMENT with the field path first.
pub fn invalid(e: &InputError) -> Status {
    Status::invalid_argument(e.to_string())
}

/// An inference failure.
pub fn run_error(e: &RunError) -> Status {
    match e {
        RunError::Overloaded => Status::resource_exhausted("inference queue is full; retry with backoff"),
        RunError::WorkerGone => Status::unavailable("inference workers stopped (server shutting down)"),
        RunError::DeadlineExceeded { needed, left } => Status::deadline_exceeded(format!(
            "not computed: the queue and the model need at least {:.2} ms, the deadline leaves {:.2} ms; \
             allow more time or add capacity",
            needed.as_secs_f64() * 1e3,
            left.as_secs_f64() * 1e3
        )),
        RunError::Onnx { .. } => Status::internal(format!("inference failed: {e}")),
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
    Status::new(cause.code(), format!("session ended: a message could not be read ({}); open a new session", cause.message()))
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
