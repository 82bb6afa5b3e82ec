//! TacSushi model packages and the in-process policy pipeline.
//!
//! - [`package`]: a package directory (manifest, tokenizer, content hash) and the
//!   preprocessing it defines ([`camera`], [`tactile`], [`text`]);
//! - [`runtime`]: ONNX Runtime loading and execution providers;
//! - [`pipeline`]: the four graphs run as one policy, with a batch axis;
//! - [`worker`]: owner threads that serve a pipeline to many callers, with
//!   dynamic batching ([`batching`] holds its policy);
//! - [`schedule`]: workers, threads and batching chosen from costs measured at warm-up;
//! - [`path`]: per batch, the latency set (all cores) or the schedule's workers.
//!
//! The format is documented in `models/FORMAT.md`.

pub mod batching;
pub mod camera;
pub mod error;
mod graphs;
pub mod manifest;
pub mod package;
pub mod path;
pub mod pipeline;
pub mod runtime;
pub mod schedule;
pub mod tactile;
pub mod text;
pub mod worker;

pub use batching::BatchPolicy;
pub use camera::ImageData;
pub use error::{InputError, LoadError, PackageError, RunError, RuntimeError};
pub use manifest::{Fusion, Manifest};
pub use package::{Instruction, ModelPackage, ObservationRef, Prepared};
pub use path::{ComputePath, PathCosts};
pub use pipeline::{BatchOutput, Pipeline, StageTimes};
pub use runtime::{Device, Runtime, RuntimeConfig};
pub use schedule::{Schedule, SchedulePlan};
pub use worker::{
    BatchReport, DropReason, InferenceHandle, JobOutput, LatencySet, NoObserver, Pending, Ticket, WorkerConfig, WorkerObserver, WorkerPool,
};
