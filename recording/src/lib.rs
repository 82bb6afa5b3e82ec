//! `tacsushi-recording`: the episode format. Every rollout is one
//! **episode**, written to one MCAP file that opens in Foxglove and that
//! dataset tools read: the schemas, the topic names, the writer
//! ([`Recorder`]), the readers ([`inspect`], [`read_frames`]), the episode
//! metadata and its labels. The format (topics, schemas, metadata keys) is
//! specified in `recording/RECORDING.md`; this is a summary.
//!
//! It must never depend on tokio, a network, a driver or the control loop:
//! the robot's live recorder (in `tacsushi-executor`), `tacsushi-dataset`
//! and the bench's `--replay` all read and write through it.
//!
//! # Topics
//!
//! Synchronized at the record rate (default [`DEFAULT_RECORD_HZ`], the
//! paper's 30 Hz), written by [`Recorder::frame`]: every message of frame `k`
//! has the same MCAP `log_time` (the frame's nominal time, `k / record_hz`
//! after the episode start) and carries `frame = k`; its `timestamp` is the
//! time its own source was sampled, so the skew of each source can be
//! checked.
//!
//! | topic              | schema (`protobuf`)                    |
//! |--------------------|----------------------------------------|
//! | `/camera/<name>`   | `foxglove.CompressedImage` (JPEG)      |
//! | `/hand/joints`     | `tacsushi.recording.v1.JointState`     |
//! | `/hand/targets`    | `tacsushi.recording.v1.ActuatorTargets`|
//! | `/hand/tactile`    | `tacsushi.recording.v1.Tactile`        |
//! | `/hand/frame`      | `tacsushi.recording.v1.SyncFrame`      |
//! | `/tf`              | `foxglove.FrameTransforms`             |
//! | `/hand/scene`      | `foxglove.SceneUpdate`                 |
//!
//! At the servo rate, in blocks (about one per frame), written by
//! [`Recorder::commands`]: `/hand/commands` (`tacsushi.recording.v1.CommandBlock`),
//! every command sent to the hand with its servo tick and time, so that the
//! guard's limits can be audited afterwards ([`read_commands`]).
//!
//! Per event (JSON, `jsonschema`): `/policy/chunk`, `/executor/intervention`,
//! `/executor/deadline_miss`, `/executor/event`, and every event also as a
//! `foxglove.Log` on `/log`.
//!
//! Protobuf schema records hold the encoded `FileDescriptorSet` of
//! `proto/foxglove/schemas.proto` and `proto/tacsushi/recording/v1/recording.proto`
//! (with `google/protobuf/*`), so any protobuf reader decodes them.
//!
//! # Metadata
//!
//! [`EPISODE_METADATA`] (`"episode"`): task, instruction, policy (model hash
//! or `teleop`), outcome (`unlabelled` until [`label`] sets it), record rate,
//! cameras, names. [`RUN_METADATA`] (`"run"`): the run configuration.
//! [`STATS_METADATA`] (`"recording_stats"`, at finish): frames and commands
//! written and dropped.
//!
//! # Clock
//!
//! Callers pass `t`, the time since the episode start on a **monotonic**
//! clock. The MCAP `log_time` of a message is `start_unix_ns + t`, where
//! `start_unix_ns` is the wall-clock time read once in [`Recorder::create`]
//! and stored in the metadata: timestamps never jump with NTP, and Foxglove
//! still shows the real date and time.
//!
//! # Compression, crash behaviour and recovery
//!
//! Chunks are zstd-compressed (single-threaded, on the recording thread).
//! Each chunk is built in memory and written whole when it ends (the writer
//! does not seek). [`Recorder::flush`] ends the chunk and hands it to the OS;
//! a process killed afterwards leaves a file without summary and footer whose
//! messages up to the last flush are readable: [`inspect`] reads such a file
//! and reports `complete: false`; `mcap recover FILE -o FIXED` (MCAP CLI)
//! rebuilds a complete one. `flush` does not `fsync`; [`Recorder::finish`] does.
//!
//! # Threads
//!
//! [`Recorder`] is synchronous (JPEG encoding, protobuf encoding and
//! compression happen in its calls); the executor's live recorder runs it on
//! its own thread behind a bounded queue, with a frame sampler on another, so
//! the servo loop never waits for it.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{self, BufWriter};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use image::ExtendedColorType;
use image::codecs::jpeg::JpegEncoder;
use mcap::records::{MessageHeader, Metadata, Record};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use mcap::write::NoSeek;
use mcap::{WriteOptions, Writer};
use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use tacsushi_hand::geometry::{LINK_TABLE, Primitive};
use tacsushi_hand::kinematics::{Frame, Kinematics, palm_in_forearm};
#[allow(unused_imports)] // doc links
use tacsushi_hand::{Actuator, Joint};

pub mod check;
pub mod episode;

pub use episode::{EPISODE_FORMAT, Episode, Outcome, Policy, episode_path, label, label_with};

/// Generated protobuf types of the recording (prost) and their descriptor set.
pub mod pb {
    /// Foxglove's well-known schemas (the subset used).
    #[allow(missing_docs, clippy::all)]
    pub mod foxglove {
        include!(concat!(env!("OUT_DIR"), "/foxglove.rs"));
    }
    /// The executor's own messages, `tacsushi.recording.v1`.
    #[allow(missing_docs, clippy::all)]
    pub mod tacsushi {
        include!(concat!(env!("OUT_DIR"), "/tacsushi.recording.v1.rs"));
    }
    /// Encoded `FileDescriptorSet` of both files and their imports: the data
    /// of every protobuf schema record.
    pub const DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/recording_descriptor.bin"));
}

/// Topic names used in recordings.
pub mod topics {
    /// Measured joint positions, one message per frame.
    pub const JOINTS: &str = "/hand/joints";
    /// Actuator targets last sent, one message per frame.
    pub const TARGETS: &str = "/hand/targets";
    /// Tared tactile channels, one message per frame.
    pub const TACTILE: &str = "/hand/tactile";
    /// Sample times and chunk step of each frame.
    pub const FRAME: &str = "/hand/frame";
    /// Hand link frames (forward kinematics), one message per frame.
    pub const TF: &str = "/tf";
    /// Collision capsules (first frame) and fingertip colours (every frame).
    pub const SCENE: &str = "/hand/scene";
    /// Prefix of camera topics: `/camera/<name>`.
    pub const CAMERA_PREFIX: &str = "/camera/";
    /// Policy chunks as received, [`super::Recorder::chunk`].
    pub const CHUNK: &str = "/policy/chunk";
    /// Safety-guard interventions, [`super::Recorder::intervention`].
    pub const INTERVENTION: &str = "/executor/intervention";
    /// Missed chunk deadlines, [`super::Recorder::deadline_miss`].
    pub const DEADLINE_MISS: &str = "/executor/deadline_miss";
    /// Other executor events, [`super::Recorder::event`].
    pub const EVENT: &str = "/executor/event";
    /// Every event as a `foxglove.Log` (Foxglove's Log panel).
    pub const LOG: &str = "/log";
    /// Every servo command sent to the hand, in blocks of consecutive commands,
    /// [`super::Recorder::commands`] (not a frame topic: about one block per frame).
    pub const COMMANDS: &str = "/hand/commands";

    /// The topic of camera `name`.
    pub fn camera(name: &str) -> String {
        format!("{CAMERA_PREFIX}{name}")
    }
}

/// Name of the metadata record that describes the run configuration.
pub const RUN_METADATA: &str = "run";
/// Name of the metadata record that describes the episode (see [`Episode`]).
pub const EPISODE_METADATA: &str = "episode";
/// Name of the metadata record written at finish (frames written, dropped).
pub const STATS_METADATA: &str = "recording_stats";
/// JPEG quality used for camera frames.
pub const JPEG_QUALITY: u8 = 80;
/// The record rate used unless configured (the paper's logging rate).
pub const DEFAULT_RECORD_HZ: f64 = 30.0;
/// Tip magnitude (counts) drawn fully red in the 3D scene.
pub const TACTILE_FULL_SCALE: f32 = 300.0;
/// The frame the transforms on `/tf` hang from (the palm in the forearm).
pub const ROOT_FRAME: &str = "forearm";

/// Errors from recording or reading a recording.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// The file could not be created or opened.
    #[error("cannot open recording {path}: {source}")]
    Open {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: io::Error,
    },
    /// Reading, writing, flushing or syncing failed.
    #[error("recording I/O failed: {0}")]
    Io(#[from] io::Error),
    /// The MCAP writer failed. After a write error every later write fails
    /// too; the file is readable up to the last successful flush.
    #[error("MCAP error: {0}")]
    Mcap(#[from] mcap::McapError),
    /// A payload could not be serialized.
    #[error("JSON error: {0}")]
    Json(#[from] serde_json::Error),
    /// A camera frame could not be encoded as JPEG.
    #[error("JPEG encoding failed: {0}")]
    Jpeg(#[from] image::ImageError),
    /// The arguments do not fit (names vs. values, image size vs. bytes).
    #[error("invalid recording input: {0}")]
    Invalid(String),
    /// The file is not an MCAP file (it does not start with the MCAP magic
    /// bytes, or is empty).
    #[error("{path} is not an MCAP file: {reason}")]
    NotMcap {
        /// The file.
        path: PathBuf,
        /// What was found instead.
        reason: String,
    },
    /// The file ends before its summary and footer (e.g. the recording
    /// process was killed); `messages` counts what could be read.
    #[error("recording {path} is incomplete ({reason}); {} messages readable", messages.values().sum::<u64>())]
    Incomplete {
        /// The file.
        path: PathBuf,
        /// Messages per topic read before the truncation.
        messages: BTreeMap<String, u64>,
        /// Why reading stopped.
        reason: String,
    },
}

/// Server-side timings of one policy chunk, in microseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ServerTimings {
    /// Time in the batching queue.
    pub queue_us: u64,
    /// Image/state preprocessing.
    pub preprocess_us: u64,
    /// Vision-language backbone.
    pub backbone_us: u64,
    /// Tactile encoder.
    pub tactile_encoder_us: u64,
    /// Fusion.
    pub fusion_us: u64,
    /// Action head.
    pub head_us: u64,
    /// Total server time.
    pub total_us: u64,
    /// Size of the batch the request was served in.
    pub batch_size: u32,
}

/// A policy chunk as the executor received and judged it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ChunkRecord {
    /// Control step the chunk was requested for.
    pub step_index: u64,
    /// Control step at which it arrived.
    pub received_step: u64,
    /// Round-trip latency seen by the executor, microseconds.
    pub latency_us: u64,
    /// Timings reported by the server.
    pub server: ServerTimings,
    /// Steps in the chunk.
    pub horizon: u32,
    /// Values per step.
    pub action_dim: u32,
    /// `horizon * action_dim` values, step-major.
    pub targets: Vec<f32>,
    /// Whether the executor used the chunk.
    pub accepted: bool,
    /// Leading steps skipped because they were already in the past.
    pub skipped_steps: u32,
}

/// One intervention of the safety guard.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct InterventionRecord {
    /// `clamp`, `rate_limit`, `collision_cut` or `rejected_chunk`.
    pub kind: String,
    /// Control step concerned.
    pub step_index: u64,
    /// Actuator concerned, if one.
    pub actuator: Option<String>,
    /// Value the policy asked for, if one.
    pub requested: Option<f64>,
    /// Value actually applied, if one.
    pub applied: Option<f64>,
    /// Free text.
    pub detail: String,
}

/// A chunk that did not arrive in time.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DeadlineMissRecord {
    /// Control step whose chunk was late.
    pub step_index: u64,
    /// How long the executor waited, milliseconds.
    pub waited_ms: f64,
    /// Free text.
    pub detail: String,
}

/// What [`Recorder::finish`] wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordingSummary {
    /// The file.
    pub path: PathBuf,
    /// Messages written per topic.
    pub messages: BTreeMap<String, u64>,
    /// File size in bytes.
    pub bytes: u64,
}

/// What [`inspect`] read from a recording.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Inspection {
    /// Messages per topic (every channel seen, even with zero messages).
    pub messages: BTreeMap<String, u64>,
    /// Metadata records by name (the run description is [`RUN_METADATA`]).
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// First and last message log time (ns since the Unix epoch).
    pub log_time_range: Option<(u64, u64)>,
    /// Whether the file was read to its end magic (summary and footer
    /// present). `false` for a file left by a killed process.
    pub complete: bool,
    /// Why reading stopped early, if it did.
    pub truncation: Option<String>,
}

/// One camera image of a frame, RGB8 (`width * height * 3` bytes, row-major).
#[derive(Debug, Clone, PartialEq)]
pub struct FrameImage {
    /// Camera name (`/camera/<camera>`).
    pub camera: String,
    /// When it was captured, ns since the episode start (may be negative).
    pub time_ns: i64,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Pixels.
    pub rgb: Vec<u8>,
}

/// The current chunk at a frame: which chunk, and which of its steps runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkStep {
    /// `step_index` of the chunk (the servo tick it was requested at).
    pub request_step: u64,
    /// Step of the chunk being executed (0-based).
    pub step: u32,
}

/// One synchronized frame. Sample times are ns since the episode start.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameSample {
    /// Frame number `k` (0-based).
    pub index: u64,
    /// Nominal frame time since the episode start (`k / record_hz`).
    pub time: Duration,
    /// Servo tick of the joint and tactile sample.
    pub servo_tick: u64,
    /// The 16 joint positions (rad), [`Joint::ALL`] order.
    pub joints: [f64; 16],
    /// When the joints were sampled.
    pub joints_ns: i64,
    /// The 13 targets last sent (rad), [`Actuator::ALL`] order.
    pub targets: [f64; 13],
    /// When they were sent.
    pub targets_ns: i64,
    /// Servo tick they were sent on.
    pub targets_tick: u64,
    /// Tared tactile channels (204 for the Hand Lite; the length is not checked).
    pub tactile: Vec<f32>,
    /// When the tactile channels were sampled.
    pub tactile_ns: i64,
    /// The chunk being executed, `None` while holding.
    pub chunk: Option<ChunkStep>,
    /// Every camera's image.
    pub images: Vec<FrameImage>,
}

/// Consecutive servo commands for [`Recorder::commands`]: command
/// `first_index + i` was sent on tick `ticks[i]` at `times_ns[i]` with `targets[i]`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CommandBlock {
    /// Index of the first command in the episode's command stream (0-based).
    pub first_index: u64,
    /// Servo tick of each command.
    pub ticks: Vec<u64>,
    /// When each was sent, ns since the episode start (negative: before it).
    pub times_ns: Vec<i64>,
    /// The 13 values of each command (rad), [`Actuator::ALL`] order.
    pub targets: Vec<[f64; 13]>,
}

impl CommandBlock {
    /// An empty block starting at command `first_index`, with room for `capacity` commands.
    pub fn with_capacity(first_index: u64, capacity: usize) -> Self {
        Self {
            first_index,
            ticks: Vec::with_capacity(capacity),
            times_ns: Vec::with_capacity(capacity),
            targets: Vec::with_capacity(capacity),
        }
    }

    /// Commands in the block.
    pub fn len(&self) -> usize {
        self.targets.len()
    }

    /// True when it holds no command.
    pub fn is_empty(&self) -> bool {
        self.targets.is_empty()
    }

    /// Appends a command.
    pub fn push(&mut self, tick: u64, time_ns: i64, targets: &[f64; 13]) {
        self.ticks.push(tick);
        self.times_ns.push(time_ns);
        self.targets.push(*targets);
    }
}

/// One servo command read back from `/hand/commands` ([`read_commands`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecordedCommand {
    /// Index in the episode's command stream (0 = in force at the start).
    pub index: u64,
    /// Servo tick it was sent on.
    pub tick: u64,
    /// When it was sent, ns since the episode start.
    pub time_ns: i64,
    /// The 13 values (rad), [`Actuator::ALL`] order.
    pub targets: [f64; 13],
}

/// The command stream of a recording, as [`read_commands`] read it.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CommandStream {
    /// Whether the file has a `/hand/commands` channel at all (recordings made
    /// before the stream existed have none).
    pub present: bool,
    /// Blocks read.
    pub blocks: u64,
    /// The commands, in file order (index order unless the file is corrupt).
    pub commands: Vec<RecordedCommand>,
    /// What the scan read (counts, metadata, completeness).
    pub inspection: Inspection,
}

mod read;
mod scene;
mod schemas;
#[cfg(test)]
mod tests;
mod writer;

pub use read::{RecordedEpisode, RecordedFrame, RecordedImage, inspect, read_commands, read_counts, read_episode};
use scene::hand_scene;
pub use scene::{ALL_FRAMES, frame_name, tip_color, tip_magnitudes};
use schemas::*;
pub use writer::Recorder;
/// `read` that retries on `Interrupted` (a signal during a read is not an
/// end of file); shared by every MCAP reader of the workspace.
pub fn read_retrying(file: &mut File, buf: &mut [u8]) -> io::Result<usize> {
    loop {
        match std::io::Read::read(file, buf) {
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            other => return other,
        }
    }
}

/// The largest MCAP record a reader of a `file_len`-byte file accepts. It
/// guards against a torn or corrupt length field asking for an absurd
/// allocation, but must allow a compressed chunk's *decompressed* records,
/// which can be many times the whole file (a zstd chunk of similar camera
/// frames): 16 times the file, and never less than 256 MiB.
pub fn record_length_limit(file_len: u64) -> usize {
    usize::try_from(file_len.saturating_mul(16)).unwrap_or(usize::MAX).max(256 << 20)
}
