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
        RunError::Onnx { .. } => Status::internal(format!("inference failed: {e}")),
    }
}

/// The numeric code of a status, for `MessageError.code`.
pub fn code_number(code: Code) -> i32 {
    code as i32
}
