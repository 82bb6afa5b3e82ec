//! Rollout recorder: every rollout is written to one MCAP file that opens in
//! Foxglove.
//!
//! # Topics
//!
//! | topic                     | schema (`jsonschema`)      | written by                     |
//! |---------------------------|----------------------------|--------------------------------|
//! | `/hand/joints`            | `tacsushi.JointState`      | [`Recorder::joints`]           |
//! | `/hand/tactile`           | `tacsushi.Tactile`         | [`Recorder::tactile`]          |
//! | `/camera/<name>`          | `foxglove.CompressedImage` | [`Recorder::camera`]           |
//! | `/policy/chunk`           | `tacsushi.PolicyChunk`     | [`Recorder::chunk`]            |
//! | `/executor/target`        | `tacsushi.ExecutorTarget`  | [`Recorder::target`]           |
//! | `/executor/intervention`  | `tacsushi.Intervention`    | [`Recorder::intervention`]     |
//! | `/executor/deadline_miss` | `tacsushi.DeadlineMiss`    | [`Recorder::deadline_miss`]    |
//! | `/executor/event`         | `tacsushi.Event`           | [`Recorder::event`]            |
//!
//! Every message is JSON (`message_encoding = "json"`) and carries a
//! `timestamp: {sec, nsec}` equal to its log time. Camera frames are JPEG
//! (quality [`JPEG_QUALITY`]) in the JSON form of `foxglove.CompressedImage`
//! (`data` is base64, marked `contentEncoding: base64` in the schema so that
//! Foxglove decodes it), so the Image panel shows them directly.
//!
//! The file also holds one metadata record named [`RUN_METADATA`] (`"run"`)
//! with the run configuration (`config`, JSON text), `model_id`,
//! `model_hash`, `start_unix_ns` and the recorder version.
//!
//! # Clock
//!
//! Callers pass `t`, the time since the start of the run on a **monotonic**
//! clock ([`Recorder::elapsed`] gives the recorder's own). The MCAP
//! `log_time` and `publish_time` of a message are
//! `start_unix_ns + t` in nanoseconds, where `start_unix_ns` is the wall-clock
//! (Unix epoch) time read once in [`Recorder::create`] and stored in the
//! `"run"` metadata. So timestamps never jump with NTP or a changed system
//! clock, and Foxglove still shows the real date and time of the run;
//! `log_time - start_unix_ns` is the exact run time.
//!
//! # Crash behaviour and recovery
//!
//! Messages are collected in an in-memory MCAP chunk (uncompressed; the
//! writer does not seek, so the file only ever receives whole chunks).
//! [`Recorder::flush`] ends the chunk and hands it to the OS; the executor
//! calls it after every policy chunk. A process killed afterwards (SIGKILL,
//! panic with `abort`, ...) leaves a file without summary and footer whose
//! messages up to the last flush are all readable: [`inspect`] reads such a
//! file with the MCAP streaming reader, stops at the truncation and reports
//! `complete: false` with what it read. To turn such a file into a complete,
//! indexed one (for Foxglove's fast seeking), use the MCAP CLI:
//! `mcap recover rollout.mcap -o rollout.recovered.mcap`. Messages written
//! after the last flush are lost. `flush` does not `fsync`: what it wrote
//! survives the process, not a power cut ([`Recorder::finish`] syncs).
//!
//! Dropping a [`Recorder`] without [`Recorder::finish`] (an unwinding panic,
//! an early return) still finishes the file — the MCAP writer writes the
//! summary on drop — but ignores errors; call `finish` to see them.
//!
//! # Cost
//!
//! One `serde_json` allocation per message; JPEG encoding is the only
//! heavy work (a few ms per VGA frame in release builds). Writes go through
//! a `BufWriter`; nothing blocks on the disk except `flush` (a `write` to
//! the page cache) and `finish` (one `fsync`). [`Recorder`] is `Send`, so it
//! can live on its own thread if camera encoding should stay off the control
//! thread.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{self, BufWriter, Read};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use base64::Engine as _;
use image::ExtendedColorType;
use image::codecs::jpeg::JpegEncoder;
use mcap::records::{MessageHeader, Metadata, Record};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use mcap::write::NoSeek;
use mcap::{WriteOptions, Writer};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

/// Topic names used in recordings.
pub mod topics {
    /// Measured joint positions, [`super::Recorder::joints`].
    pub const JOINTS: &str = "/hand/joints";
    /// Raw tactile readings, [`super::Recorder::tactile`].
    pub const TACTILE: &str = "/hand/tactile";
    /// Prefix of camera topics: `/camera/<name>`.
    pub const CAMERA_PREFIX: &str = "/camera/";
    /// Policy chunks as received, [`super::Recorder::chunk`].
    pub const CHUNK: &str = "/policy/chunk";
    /// Targets sent to the driver, [`super::Recorder::target`].
    pub const TARGET: &str = "/executor/target";
    /// Safety-guard interventions, [`super::Recorder::intervention`].
    pub const INTERVENTION: &str = "/executor/intervention";
    /// Missed chunk deadlines, [`super::Recorder::deadline_miss`].
    pub const DEADLINE_MISS: &str = "/executor/deadline_miss";
    /// Other executor events, [`super::Recorder::event`].
    pub const EVENT: &str = "/executor/event";

    /// The topic of camera `name`.
    pub fn camera(name: &str) -> String {
        format!("{CAMERA_PREFIX}{name}")
    }
}

/// Name of the metadata record that describes the run.
pub const RUN_METADATA: &str = "run";
/// JPEG quality used for camera frames.
pub const JPEG_QUALITY: u8 = 80;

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

/// Topics registered in [`Recorder::create`]; the index constants below point into it.
const FIXED_TOPICS: [&str; 7] =
    [topics::JOINTS, topics::TACTILE, topics::CHUNK, topics::TARGET, topics::INTERVENTION, topics::DEADLINE_MISS, topics::EVENT];
const JOINTS: usize = 0;
const TACTILE: usize = 1;
const CHUNK: usize = 2;
const TARGET: usize = 3;
const INTERVENTION: usize = 4;
const DEADLINE_MISS: usize = 5;
const EVENT: usize = 6;

struct ChannelState {
    id: u16,
    topic: String,
    sequence: u32,
    count: u64,
}

/// Writes one rollout to an MCAP file. See the [module docs](self).
pub struct Recorder {
    writer: Writer<NoSeek<BufWriter<File>>>,
    path: PathBuf,
    start_unix_ns: u64,
    started: Instant,
    /// Fixed channels first (indices as in [`FIXED_TOPICS`]), then cameras.
    channels: Vec<ChannelState>,
    cameras: HashMap<String, usize>,
    image_schema: u16,
    jpeg: Vec<u8>,
}

#[derive(Serialize)]
struct Stamp {
    sec: u64,
    nsec: u32,
}

impl Stamp {
    fn from_ns(ns: u64) -> Self {
        Self { sec: ns / 1_000_000_000, nsec: (ns % 1_000_000_000) as u32 }
    }
}

#[derive(Serialize)]
struct NamedValues<'a, T: Serialize> {
    timestamp: Stamp,
    #[serde(skip_serializing_if = "Option::is_none")]
    step_index: Option<u64>,
    #[serde(skip_serializing_if = "<[&str]>::is_empty")]
    name: &'a [&'a str],
    position: &'a [T],
}

#[derive(Serialize)]
struct TactileMsg<'a> {
    timestamp: Stamp,
    raw: &'a [f32],
}

#[derive(Serialize)]
struct CompressedImageMsg<'a> {
    timestamp: Stamp,
    frame_id: &'a str,
    data: String,
    format: &'static str,
}

#[derive(Serialize)]
struct Stamped<'a, T: Serialize> {
    timestamp: Stamp,
    #[serde(flatten)]
    body: &'a T,
}

#[derive(Serialize)]
struct EventMsg<'a> {
    timestamp: Stamp,
    kind: &'a str,
    detail: &'a str,
}

impl Recorder {
    /// Creates (truncates) `path` and writes the `"run"` metadata record:
    /// `config` (the run configuration as JSON text), `model_id`,
    /// `model_hash`, `start_unix_ns` (see the module docs on the clock) and
    /// `recorder`. All channels except cameras are registered here; camera
    /// channels on their first frame.
    pub fn create(path: &Path, run_config: &Value, model_id: &str, model_hash: &str) -> Result<Self, RecordError> {
        let started = Instant::now();
        let start_unix_ns =
            SystemTime::now().duration_since(UNIX_EPOCH).map(|d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)).unwrap_or(0);
        let file = File::create(path).map_err(|source| RecordError::Open { path: path.to_owned(), source })?;
        let recorder_id = format!("tacsushi-executor/{} ({})", env!("CARGO_PKG_VERSION"), mcap::LIBRARY_IDENTIFIER);
        // No compression (no C build; JPEG frames would not shrink anyway).
        // Seeking disabled: each chunk is built in memory and written whole
        // when it ends, so a killed process never leaves a placeholder chunk
        // header in the file.
        let options = WriteOptions::new().compression(None).library(recorder_id.clone()).disable_seeking(true);
        let mut writer = options.create(NoSeek::new(BufWriter::with_capacity(256 * 1024, file)))?;

        let mut run = BTreeMap::new();
        run.insert("config".to_owned(), serde_json::to_string(run_config)?);
        run.insert("model_id".to_owned(), model_id.to_owned());
        run.insert("model_hash".to_owned(), model_hash.to_owned());
        run.insert("start_unix_ns".to_owned(), start_unix_ns.to_string());
        run.insert("clock".to_owned(), "log_time = start_unix_ns + monotonic time since run start".to_owned());
        run.insert("recorder".to_owned(), recorder_id);
        writer.write_metadata(&Metadata { name: RUN_METADATA.to_owned(), metadata: run })?;

        let schemas = [
            ("tacsushi.JointState", joint_like_schema("tacsushi.JointState", false)),
            ("tacsushi.Tactile", tactile_schema()),
            ("tacsushi.PolicyChunk", chunk_schema()),
            ("tacsushi.ExecutorTarget", joint_like_schema("tacsushi.ExecutorTarget", true)),
            ("tacsushi.Intervention", intervention_schema()),
            ("tacsushi.DeadlineMiss", deadline_miss_schema()),
            ("tacsushi.Event", event_schema()),
        ];
        let mut channels = Vec::with_capacity(FIXED_TOPICS.len() + 2);
        for (topic, (name, schema)) in FIXED_TOPICS.iter().zip(schemas) {
            let schema_id = writer.add_schema(name, "jsonschema", &serde_json::to_vec(&schema)?)?;
            let id = writer.add_channel(schema_id, topic, "json", &BTreeMap::new())?;
            channels.push(ChannelState { id, topic: (*topic).to_owned(), sequence: 0, count: 0 });
        }
        let image_schema = writer.add_schema("foxglove.CompressedImage", "jsonschema", &serde_json::to_vec(&compressed_image_schema())?)?;

        Ok(Self {
            writer,
            path: path.to_owned(),
            start_unix_ns,
            started,
            channels,
            cameras: HashMap::new(),
            image_schema,
            jpeg: Vec::new(),
        })
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Wall-clock time of creation, ns since the Unix epoch: the offset added
    /// to every `t`.
    pub fn start_unix_ns(&self) -> u64 {
        self.start_unix_ns
    }

    /// Monotonic time since [`Recorder::create`]; a valid `t` for the
    /// writing methods if the caller has no run clock of its own.
    pub fn elapsed(&self) -> Duration {
        self.started.elapsed()
    }

    /// Messages written so far, per topic.
    pub fn counts(&self) -> BTreeMap<String, u64> {
        self.channels.iter().map(|c| (c.topic.clone(), c.count)).collect()
    }

    /// Records the 16 measured joint positions (rad) on `/hand/joints` as
    /// `{timestamp, name, position}`. `names` must hold 16 names, or none
    /// (then `name` is left out).
    pub fn joints(&mut self, t: Duration, joints: &[f64; 16], names: &[&str]) -> Result<(), RecordError> {
        check_names("joints", names, joints.len())?;
        let log_time = self.log_time(t);
        let payload =
            serde_json::to_vec(&NamedValues { timestamp: Stamp::from_ns(log_time), step_index: None, name: names, position: joints })?;
        self.write(JOINTS, log_time, &payload)
    }

    /// Records one raw tactile frame (204 values for the Hand Lite) on
    /// `/hand/tactile` as `{timestamp, raw}`. The length is not checked;
    /// non-finite values are written as `null`.
    pub fn tactile(&mut self, t: Duration, raw: &[f32]) -> Result<(), RecordError> {
        let log_time = self.log_time(t);
        let payload = serde_json::to_vec(&TactileMsg { timestamp: Stamp::from_ns(log_time), raw })?;
        self.write(TACTILE, log_time, &payload)
    }

    /// Encodes an RGB8 frame (`width * height * 3` bytes, row-major) as JPEG
    /// and records it on `/camera/<camera>` as a `foxglove.CompressedImage`
    /// with `frame_id = camera`, `format = "jpeg"`.
    pub fn camera(&mut self, t: Duration, camera: &str, width: u32, height: u32, rgb: &[u8]) -> Result<(), RecordError> {
        if camera.is_empty() {
            return Err(RecordError::Invalid("camera name is empty".to_owned()));
        }
        let expected = u64::from(width) * u64::from(height) * 3;
        if width == 0 || height == 0 || rgb.len() as u64 != expected {
            return Err(RecordError::Invalid(format!("camera {camera}: {width}x{height} RGB8 needs {expected} bytes, got {}", rgb.len())));
        }
        let index = match self.cameras.get(camera) {
            Some(&index) => index,
            None => self.add_camera(camera)?,
        };
        self.jpeg.clear();
        JpegEncoder::new_with_quality(&mut self.jpeg, JPEG_QUALITY).encode(rgb, width, height, ExtendedColorType::Rgb8)?;
        let log_time = self.log_time(t);
        let payload = serde_json::to_vec(&CompressedImageMsg {
            timestamp: Stamp::from_ns(log_time),
            frame_id: camera,
            data: base64::engine::general_purpose::STANDARD.encode(&self.jpeg),
            format: "jpeg",
        })?;
        self.write(index, log_time, &payload)
    }

    /// Records a policy chunk on `/policy/chunk` (the [`ChunkRecord`] fields
    /// plus `timestamp`).
    pub fn chunk(&mut self, t: Duration, chunk: &ChunkRecord) -> Result<(), RecordError> {
        self.write_stamped(CHUNK, t, chunk)
    }

    /// Records the 13 actuator targets sent for control step `step_index` on
    /// `/executor/target` as `{timestamp, step_index, name, position}`.
    /// `names` must hold 13 names, or none.
    pub fn target(&mut self, t: Duration, step_index: u64, targets: &[f64; 13], names: &[&str]) -> Result<(), RecordError> {
        check_names("targets", names, targets.len())?;
        let log_time = self.log_time(t);
        let payload = serde_json::to_vec(&NamedValues {
            timestamp: Stamp::from_ns(log_time),
            step_index: Some(step_index),
            name: names,
            position: targets,
        })?;
        self.write(TARGET, log_time, &payload)
    }

    /// Records a safety-guard intervention on `/executor/intervention`.
    pub fn intervention(&mut self, t: Duration, rec: &InterventionRecord) -> Result<(), RecordError> {
        self.write_stamped(INTERVENTION, t, rec)
    }

    /// Records a missed chunk deadline on `/executor/deadline_miss`.
    pub fn deadline_miss(&mut self, t: Duration, rec: &DeadlineMissRecord) -> Result<(), RecordError> {
        self.write_stamped(DEADLINE_MISS, t, rec)
    }

    /// Records any other event (reconnect, hold, ...) on `/executor/event`
    /// as `{timestamp, kind, detail}`.
    pub fn event(&mut self, t: Duration, kind: &str, detail: &str) -> Result<(), RecordError> {
        let log_time = self.log_time(t);
        let payload = serde_json::to_vec(&EventMsg { timestamp: Stamp::from_ns(log_time), kind, detail })?;
        self.write(EVENT, log_time, &payload)
    }

    /// Ends the current MCAP chunk and writes it (and everything before it)
    /// to the file, so that a process killed afterwards leaves a file
    /// readable up to here (see the module docs). The executor calls it
    /// after every policy chunk. Does not `fsync`.
    pub fn flush(&mut self) -> Result<(), RecordError> {
        self.writer.flush()?;
        Ok(())
    }

    /// Ends the last chunk, writes the summary (statistics, indexes) and
    /// footer, flushes and syncs the file. Consumes the recorder, so it runs
    /// at most once; a recorder dropped without it is finished on drop with
    /// errors ignored.
    pub fn finish(self) -> Result<RecordingSummary, RecordError> {
        let Self { mut writer, path, channels, .. } = self;
        writer.finish()?;
        let file = writer.into_inner().into_inner().into_inner().map_err(io::IntoInnerError::into_error)?;
        file.sync_all()?;
        let bytes = file.metadata()?.len();
        Ok(RecordingSummary { path, messages: channels.into_iter().map(|c| (c.topic, c.count)).collect(), bytes })
    }

    fn log_time(&self, t: Duration) -> u64 {
        let t_ns = u64::try_from(t.as_nanos()).unwrap_or(u64::MAX);
        self.start_unix_ns.saturating_add(t_ns)
    }

    fn add_camera(&mut self, camera: &str) -> Result<usize, RecordError> {
        let topic = topics::camera(camera);
        let id = self.writer.add_channel(self.image_schema, &topic, "json", &BTreeMap::new())?;
        self.channels.push(ChannelState { id, topic, sequence: 0, count: 0 });
        let index = self.channels.len() - 1;
        self.cameras.insert(camera.to_owned(), index);
        Ok(index)
    }

    fn write_stamped<T: Serialize>(&mut self, channel: usize, t: Duration, body: &T) -> Result<(), RecordError> {
        let log_time = self.log_time(t);
        let payload = serde_json::to_vec(&Stamped { timestamp: Stamp::from_ns(log_time), body })?;
        self.write(channel, log_time, &payload)
    }

    fn write(&mut self, channel: usize, log_time: u64, payload: &[u8]) -> Result<(), RecordError> {
        let state = &mut self.channels[channel];
        let header = MessageHeader { channel_id: state.id, sequence: state.sequence, log_time, publish_time: log_time };
        self.writer.write_to_known_channel(&header, payload)?;
        state.sequence = state.sequence.wrapping_add(1);
        state.count += 1;
        Ok(())
    }
}

fn check_names(what: &str, names: &[&str], values: usize) -> Result<(), RecordError> {
    if names.is_empty() || names.len() == values {
        Ok(())
    } else {
        Err(RecordError::Invalid(format!("{what}: {} names for {values} values", names.len())))
    }
}

/// Reads a recording, finished or left by a killed process, with the MCAP
/// streaming reader (memory bounded by the largest chunk, not the file) and
/// reports messages per topic and the metadata records.
///
/// A file without summary and footer is not an error: reading stops at the
/// truncation, `complete` is `false` and `truncation` says why. This is the
/// recovery path for a killed run; `mcap recover` (MCAP CLI) rewrites such a
/// file into a complete one. Chunk and data-section CRCs are checked.
pub fn inspect(path: &Path) -> Result<Inspection, RecordError> {
    let mut file = File::open(path).map_err(|source| RecordError::Open { path: path.to_owned(), source })?;
    let len = usize::try_from(file.metadata()?.len()).unwrap_or(usize::MAX);
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_validate_chunk_crcs(true)
            .with_validate_data_section_crc(true)
            .with_validate_summary_section_crc(true)
            .with_record_length_limit(len.max(1024)),
    );
    let mut out = Inspection::default();
    let mut topics: HashMap<u16, String> = HashMap::new();
    let mut past_data_end = false;
    // Records read, and bytes read since the last one: a file that ends with
    // nothing after its last complete record was cut between records (a
    // killed recorder leaves that), not in the middle of one.
    let mut records = 0u64;
    let mut read_since_record = 0usize;
    loop {
        let record = match reader.next_event() {
            None => {
                out.complete = true;
                break;
            }
            Some(Err(err)) if records == 0 => {
                let reason = match err {
                    _ if len == 0 => "the file is empty".to_owned(),
                    mcap::McapError::BadMagic => "it does not start with the MCAP magic bytes".to_owned(),
                    other => other.to_string(),
                };
                return Err(RecordError::NotMcap { path: path.to_owned(), reason });
            }
            Some(Err(mcap::McapError::UnexpectedEof)) if read_since_record == 0 => {
                out.truncation = Some(
                    "the file ends after its last complete record, without the summary and footer of a finished recording \
                     (the recorder did not finish it: killed or crashed)"
                        .to_owned(),
                );
                break;
            }
            Some(Err(err)) => {
                out.truncation = Some(err.to_string());
                break;
            }
            Some(Ok(LinearReadEvent::ReadRequest(need))) => {
                let read = read_retrying(&mut file, reader.insert(need))?;
                read_since_record += read;
                reader.notify_read(read);
                continue;
            }
            Some(Ok(LinearReadEvent::Record { data, opcode })) => match mcap::parse_record(opcode, data) {
                Ok(record) => {
                    records += 1;
                    read_since_record = 0;
                    record
                }
                Err(err) => {
                    out.truncation = Some(err.to_string());
                    break;
                }
            },
        };
        match record {
            Record::Channel(channel) => {
                out.messages.entry(channel.topic.clone()).or_insert(0);
                topics.insert(channel.id, channel.topic);
            }
            Record::Message { header, .. } if !past_data_end => {
                let Some(topic) = topics.get(&header.channel_id) else {
                    out.truncation = Some(format!("message on unknown channel {}", header.channel_id));
                    break;
                };
                *out.messages.entry(topic.clone()).or_insert(0) += 1;
                out.log_time_range = Some(match out.log_time_range {
                    None => (header.log_time, header.log_time),
                    Some((lo, hi)) => (lo.min(header.log_time), hi.max(header.log_time)),
                });
            }
            Record::Metadata(m) => {
                out.metadata.insert(m.name, m.metadata);
            }
            Record::DataEnd(_) => past_data_end = true,
            _ => {}
        }
    }
    Ok(out)
}

/// Reads a finished (or `mcap recover`ed) recording and counts messages per
/// topic. A file that ends early gives [`RecordError::Incomplete`], which
/// still carries the counts read; use [`inspect`] to read such files without
/// an error.
pub fn read_counts(path: &Path) -> Result<BTreeMap<String, u64>, RecordError> {
    let inspection = inspect(path)?;
    if inspection.complete {
        Ok(inspection.messages)
    } else {
        Err(RecordError::Incomplete {
            path: path.to_owned(),
            messages: inspection.messages,
            reason: inspection.truncation.unwrap_or_else(|| "ends early".to_owned()),
        })
    }
}

fn read_retrying(file: &mut File, buf: &mut [u8]) -> io::Result<usize> {
    loop {
        match file.read(buf) {
            Err(err) if err.kind() == io::ErrorKind::Interrupted => continue,
            other => return other,
        }
    }
}

// ---- JSON schemas -------------------------------------------------------

fn stamp_schema() -> Value {
    json!({
        "type": "object",
        "description": "Log time: wall clock at run start + monotonic run time",
        "properties": {
            "sec": { "type": "integer", "minimum": 0 },
            "nsec": { "type": "integer", "minimum": 0, "maximum": 999_999_999 }
        },
        "required": ["sec", "nsec"]
    })
}

fn object_schema(title: &str, mut properties: Value, required: &[&str]) -> Value {
    properties["timestamp"] = stamp_schema();
    let mut required: Vec<Cow<'_, str>> = required.iter().map(|s| Cow::Borrowed(*s)).collect();
    required.insert(0, Cow::Borrowed("timestamp"));
    json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": properties,
        "required": required
    })
}

fn number_array() -> Value {
    json!({ "type": "array", "items": { "type": ["number", "null"] } })
}

fn joint_like_schema(title: &str, with_step: bool) -> Value {
    let mut properties = json!({
        "name": { "type": "array", "items": { "type": "string" } },
        "position": number_array()
    });
    let mut required = vec!["position"];
    if with_step {
        properties["step_index"] = json!({ "type": "integer", "minimum": 0 });
        required.push("step_index");
    }
    object_schema(title, properties, &required)
}

fn tactile_schema() -> Value {
    object_schema("tacsushi.Tactile", json!({ "raw": number_array() }), &["raw"])
}

fn chunk_schema() -> Value {
    let uint = json!({ "type": "integer", "minimum": 0 });
    let timings: serde_json::Map<String, Value> =
        ["queue_us", "preprocess_us", "backbone_us", "tactile_encoder_us", "fusion_us", "head_us", "total_us", "batch_size"]
            .iter()
            .map(|k| ((*k).to_owned(), uint.clone()))
            .collect();
    object_schema(
        "tacsushi.PolicyChunk",
        json!({
            "step_index": uint,
            "received_step": uint,
            "latency_us": uint,
            "server": { "type": "object", "properties": timings },
            "horizon": uint,
            "action_dim": uint,
            "targets": number_array(),
            "accepted": { "type": "boolean" },
            "skipped_steps": uint
        }),
        &["step_index", "received_step", "latency_us", "horizon", "action_dim", "targets", "accepted"],
    )
}

fn intervention_schema() -> Value {
    object_schema(
        "tacsushi.Intervention",
        json!({
            "kind": {
                "type": "string",
                "description": "clamp | rate_limit | collision_cut | rejected_chunk"
            },
            "step_index": { "type": "integer", "minimum": 0 },
            "actuator": { "type": ["string", "null"] },
            "requested": { "type": ["number", "null"] },
            "applied": { "type": ["number", "null"] },
            "detail": { "type": "string" }
        }),
        &["kind", "step_index"],
    )
}

fn deadline_miss_schema() -> Value {
    object_schema(
        "tacsushi.DeadlineMiss",
        json!({
            "step_index": { "type": "integer", "minimum": 0 },
            "waited_ms": { "type": ["number", "null"] },
            "detail": { "type": "string" }
        }),
        &["step_index", "waited_ms"],
    )
}

fn event_schema() -> Value {
    object_schema(
        "tacsushi.Event",
        json!({
            "kind": { "type": "string" },
            "detail": { "type": "string" }
        }),
        &["kind"],
    )
}

fn compressed_image_schema() -> Value {
    object_schema(
        "foxglove.CompressedImage",
        json!({
            "frame_id": { "type": "string" },
            "data": { "type": "string", "contentEncoding": "base64" },
            "format": { "type": "string" }
        }),
        &["frame_id", "data", "format"],
    )
}

#[cfg(test)]
mod tests;
