//! The episode writer, [`Recorder`]: channels, schemas and the message
//! encoding of every topic (see the crate docs for the format).

use super::*;

struct ChannelState {
    id: u16,
    topic: String,
    sequence: u32,
    count: u64,
}

/// Fixed channels, registered in [`Recorder::create`].
#[derive(Clone, Copy)]
enum Ch {
    Joints = 0,
    Targets,
    Tactile,
    Frame,
    Tf,
    Scene,
    Chunk,
    Intervention,
    DeadlineMiss,
    Event,
    Log,
    Commands,
}

/// Writes one episode to an MCAP file. See the [crate docs](crate).
pub struct Recorder {
    writer: Writer<NoSeek<BufWriter<File>>>,
    path: PathBuf,
    start_unix_ns: u64,
    started: Instant,
    /// Fixed channels first (indices as in [`Ch`]), then cameras.
    channels: Vec<ChannelState>,
    cameras: HashMap<String, usize>,
    image_schema: u16,
    jpeg: Vec<u8>,
    buf: Vec<u8>,
    kinematics: Kinematics,
    frames: u64,
    /// Servo commands written by [`Recorder::commands`].
    commands: u64,
}

fn stamp(ns: u64) -> prost_types::Timestamp {
    prost_types::Timestamp { seconds: (ns / 1_000_000_000) as i64, nanos: (ns % 1_000_000_000) as i32 }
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
    /// Creates (truncates) `path` and writes the [`EPISODE_METADATA`] and
    /// [`RUN_METADATA`] records (`config` is the run configuration as JSON
    /// text). Every channel except cameras is registered here; a camera's on
    /// its first frame.
    pub fn create(path: &Path, episode: &Episode, run_config: &Value) -> Result<Self, RecordError> {
        let started = Instant::now();
        let start_unix_ns =
            SystemTime::now().duration_since(UNIX_EPOCH).map(|d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)).unwrap_or(0);
        let file = File::create(path).map_err(|source| RecordError::Open { path: path.to_owned(), source })?;
        let recorder_id = format!("tacsushi-executor/{} ({})", env!("CARGO_PKG_VERSION"), mcap::LIBRARY_IDENTIFIER);
        // zstd, on this thread only (the machine's other cores belong to the
        // servo loop and the network). Seeking disabled: each chunk is built
        // in memory and written whole, so a killed process never leaves a
        // placeholder chunk header in the file.
        let options = WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_threads(0)
            .library(recorder_id.clone())
            .disable_seeking(true);
        let mut writer = options.create(NoSeek::new(BufWriter::with_capacity(256 * 1024, file)))?;

        writer.write_metadata(&Metadata { name: EPISODE_METADATA.to_owned(), metadata: episode.metadata(start_unix_ns) })?;
        let mut run = BTreeMap::new();
        run.insert("config".to_owned(), serde_json::to_string(run_config)?);
        run.insert("model_id".to_owned(), episode.policy.model_id().to_owned());
        run.insert("model_hash".to_owned(), episode.policy.as_metadata());
        run.insert("start_unix_ns".to_owned(), start_unix_ns.to_string());
        run.insert("clock".to_owned(), "log_time = start_unix_ns + monotonic time since the episode start".to_owned());
        run.insert("recorder".to_owned(), recorder_id);
        writer.write_metadata(&Metadata { name: RUN_METADATA.to_owned(), metadata: run })?;

        let proto_schema = |name: &str, writer: &mut Writer<_>| writer.add_schema(name, "protobuf", pb::DESCRIPTOR_SET);
        let fixed: [(&str, Result<u16, mcap::McapError>, &str); 6] = [
            (topics::JOINTS, proto_schema("tacsushi.recording.v1.JointState", &mut writer), "protobuf"),
            (topics::TARGETS, proto_schema("tacsushi.recording.v1.ActuatorTargets", &mut writer), "protobuf"),
            (topics::TACTILE, proto_schema("tacsushi.recording.v1.Tactile", &mut writer), "protobuf"),
            (topics::FRAME, proto_schema("tacsushi.recording.v1.SyncFrame", &mut writer), "protobuf"),
            (topics::TF, proto_schema("foxglove.FrameTransforms", &mut writer), "protobuf"),
            (topics::SCENE, proto_schema("foxglove.SceneUpdate", &mut writer), "protobuf"),
        ];
        let mut channels = Vec::with_capacity(16);
        for (topic, schema, encoding) in fixed {
            let id = writer.add_channel(schema?, topic, encoding, &BTreeMap::new())?;
            channels.push(ChannelState { id, topic: topic.to_owned(), sequence: 0, count: 0 });
        }
        let json_topics = [
            (topics::CHUNK, "tacsushi.PolicyChunk", chunk_schema()),
            (topics::INTERVENTION, "tacsushi.Intervention", intervention_schema()),
            (topics::DEADLINE_MISS, "tacsushi.DeadlineMiss", deadline_miss_schema()),
            (topics::EVENT, "tacsushi.Event", event_schema()),
        ];
        for (topic, name, schema) in json_topics {
            let schema_id = writer.add_schema(name, "jsonschema", &serde_json::to_vec(&schema)?)?;
            let id = writer.add_channel(schema_id, topic, "json", &BTreeMap::new())?;
            channels.push(ChannelState { id, topic: topic.to_owned(), sequence: 0, count: 0 });
        }
        let log_schema = writer.add_schema("foxglove.Log", "protobuf", pb::DESCRIPTOR_SET)?;
        let id = writer.add_channel(log_schema, topics::LOG, "protobuf", &BTreeMap::new())?;
        channels.push(ChannelState { id, topic: topics::LOG.to_owned(), sequence: 0, count: 0 });
        let commands_schema = writer.add_schema("tacsushi.recording.v1.CommandBlock", "protobuf", pb::DESCRIPTOR_SET)?;
        let id = writer.add_channel(commands_schema, topics::COMMANDS, "protobuf", &BTreeMap::new())?;
        channels.push(ChannelState { id, topic: topics::COMMANDS.to_owned(), sequence: 0, count: 0 });
        let image_schema = writer.add_schema("foxglove.CompressedImage", "protobuf", pb::DESCRIPTOR_SET)?;

        Ok(Self {
            writer,
            path: path.to_owned(),
            start_unix_ns,
            started,
            channels,
            cameras: HashMap::new(),
            image_schema,
            jpeg: Vec::new(),
            buf: Vec::with_capacity(4096),
            kinematics: Kinematics::new(),
            frames: 0,
            commands: 0,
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
    /// writing methods if the caller has no episode clock of its own.
    pub fn elapsed(&self) -> Duration {
        self.started.elapsed()
    }

    /// Messages written so far, per topic.
    pub fn counts(&self) -> BTreeMap<String, u64> {
        self.channels.iter().map(|c| (c.topic.clone(), c.count)).collect()
    }

    /// Frames written so far by [`Recorder::frame`].
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Servo commands written so far by [`Recorder::commands`].
    pub fn commands_written(&self) -> u64 {
        self.commands
    }

    /// Writes a block of consecutive servo commands on `/hand/commands`
    /// (`tacsushi.recording.v1.CommandBlock`), logged at its last command's
    /// time (0 if before the episode start). An empty block writes nothing.
    pub fn commands(&mut self, block: &CommandBlock) -> Result<(), RecordError> {
        let n = block.len();
        if block.ticks.len() != n || block.times_ns.len() != n {
            return Err(RecordError::Invalid(format!(
                "command block at {}: {} ticks and {} times for {n} commands",
                block.first_index,
                block.ticks.len(),
                block.times_ns.len()
            )));
        }
        let (Some(&first), Some(&last)) = (block.times_ns.first(), block.times_ns.last()) else { return Ok(()) };
        let at = |ns: i64| Duration::from_nanos(u64::try_from(ns).unwrap_or(0));
        let log_time = self.log_time(at(last));
        let msg = pb::tacsushi::CommandBlock {
            timestamp: Some(stamp(self.start_unix_ns.saturating_add_signed(first))),
            first_index: block.first_index,
            servo_tick: block.ticks.clone(),
            time_ns: block.times_ns.clone(),
            targets: block.targets.iter().flatten().copied().collect(),
        };
        self.write_proto(Ch::Commands as usize, log_time, &msg)?;
        self.commands += n as u64;
        Ok(())
    }

    /// Writes one synchronized frame: one message on every synchronized
    /// topic (and `/camera/<name>` per image), all at the frame's log time.
    /// Images are JPEG-encoded here.
    pub fn frame(&mut self, f: &FrameSample) -> Result<(), RecordError> {
        for img in &f.images {
            check_image(&img.camera, img.width, img.height, &img.rgb)?;
        }
        let log_time = self.log_time(f.time);
        let start = self.start_unix_ns;
        let at = move |ns: i64| stamp(start.saturating_add_signed(ns));
        let frame = f.index;
        let nominal_ns = i64::try_from(f.time.as_nanos()).unwrap_or(i64::MAX);

        // Joints and targets: one named double per joint/actuator, field
        // numbers in table order (see recording.proto).
        let mut buf = std::mem::take(&mut self.buf);
        buf.clear();
        encode_header(&mut buf, &at(f.joints_ns), frame);
        for (k, v) in f.joints.iter().enumerate() {
            prost::encoding::double::encode(JOINT_FIELD0 + k as u32, v, &mut buf);
        }
        self.write(Ch::Joints as usize, log_time, &buf)?;
        buf.clear();
        encode_header(&mut buf, &at(f.targets_ns), frame);
        prost::encoding::uint64::encode(3, &f.targets_tick, &mut buf);
        for (k, v) in f.targets.iter().enumerate() {
            prost::encoding::double::encode(TARGET_FIELD0 + k as u32, v, &mut buf);
        }
        self.write(Ch::Targets as usize, log_time, &buf)?;
        self.buf = buf;

        let tips = tip_magnitudes(&f.tactile);
        let tactile = pb::tacsushi::Tactile {
            timestamp: Some(at(f.tactile_ns)),
            frame,
            raw: f.tactile.clone(),
            ff: tips[0],
            mf: tips[1],
            rf: tips[2],
            th: tips[3],
        };
        self.write_proto(Ch::Tactile as usize, log_time, &tactile)?;

        let skews = [f.joints_ns, f.tactile_ns, f.targets_ns].into_iter().chain(f.images.iter().map(|i| i.time_ns));
        let max_skew_ms = skews.map(|ns| (ns - nominal_ns).unsigned_abs()).max().unwrap_or(0) as f64 / 1e6;
        let sync = pb::tacsushi::SyncFrame {
            timestamp: Some(stamp(log_time)),
            frame,
            time_ns: nominal_ns,
            servo_tick: f.servo_tick,
            joints_time_ns: f.joints_ns,
            tactile_time_ns: f.tactile_ns,
            targets_time_ns: f.targets_ns,
            camera_names: f.images.iter().map(|i| i.camera.clone()).collect(),
            camera_time_ns: f.images.iter().map(|i| i.time_ns).collect(),
            chunk_step: f.chunk.map_or(-1, |c| i32::try_from(c.step).unwrap_or(i32::MAX)),
            chunk_request_step: f.chunk.map_or(0, |c| c.request_step),
            max_skew_ms,
        };
        self.write_proto(Ch::Frame as usize, log_time, &sync)?;

        let tf = self.transforms(&f.joints, at(f.joints_ns));
        self.write_proto(Ch::Tf as usize, log_time, &tf)?;
        let scene = hand_scene(frame == 0 || self.frames == 0, &tips, at(f.joints_ns));
        self.write_proto(Ch::Scene as usize, log_time, &scene)?;

        for img in &f.images {
            self.image(log_time, at(img.time_ns), img)?;
        }
        self.frames += 1;
        Ok(())
    }

    /// Records a policy chunk on `/policy/chunk` (the [`ChunkRecord`] fields
    /// plus `timestamp`).
    pub fn chunk(&mut self, t: Duration, chunk: &ChunkRecord) -> Result<(), RecordError> {
        self.write_stamped(Ch::Chunk as usize, t, chunk)
    }

    /// Records a safety-guard intervention on `/executor/intervention`.
    pub fn intervention(&mut self, t: Duration, rec: &InterventionRecord) -> Result<(), RecordError> {
        self.write_stamped(Ch::Intervention as usize, t, rec)?;
        let text = format!("{} at step {}: {}", rec.kind, rec.step_index, rec.detail);
        self.log(t, pb::foxglove::log::Level::Warning, &text, "guard")
    }

    /// Records a missed chunk deadline on `/executor/deadline_miss`.
    pub fn deadline_miss(&mut self, t: Duration, rec: &DeadlineMissRecord) -> Result<(), RecordError> {
        self.write_stamped(Ch::DeadlineMiss as usize, t, rec)?;
        let text = format!("deadline miss at step {} ({:.1} ms): {}", rec.step_index, rec.waited_ms, rec.detail);
        self.log(t, pb::foxglove::log::Level::Warning, &text, "servo")
    }

    /// Records any other event (reconnect, hold, ...) on `/executor/event`
    /// as `{timestamp, kind, detail}`, and on `/log`.
    pub fn event(&mut self, t: Duration, kind: &str, detail: &str) -> Result<(), RecordError> {
        let log_time = self.log_time(t);
        let payload = serde_json::to_vec(&EventMsg { timestamp: Stamp::from_ns(log_time), kind, detail })?;
        self.write(Ch::Event as usize, log_time, &payload)?;
        self.log(t, pb::foxglove::log::Level::Info, &format!("{kind}: {detail}"), "executor")
    }

    /// Ends the current MCAP chunk and writes it (and everything before it)
    /// to the file, so that a process killed afterwards leaves a file
    /// readable up to here (see the module docs). Does not `fsync`.
    pub fn flush(&mut self) -> Result<(), RecordError> {
        self.writer.flush()?;
        Ok(())
    }

    /// Writes the [`STATS_METADATA`] record (`stats`: string values, e.g.
    /// frames written and dropped), ends the last chunk, writes the summary
    /// and footer, flushes and syncs the file. Consumes the recorder; a
    /// recorder dropped without it is finished on drop with errors ignored.
    pub fn finish(self, stats: BTreeMap<String, String>) -> Result<RecordingSummary, RecordError> {
        let Self { mut writer, path, channels, frames, commands, .. } = self;
        let mut stats = stats;
        stats.insert("frames".to_owned(), frames.to_string());
        stats.insert("commands".to_owned(), commands.to_string());
        writer.write_metadata(&Metadata { name: STATS_METADATA.to_owned(), metadata: stats })?;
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

    fn log(&mut self, t: Duration, level: pb::foxglove::log::Level, message: &str, name: &str) -> Result<(), RecordError> {
        let log_time = self.log_time(t);
        let msg = pb::foxglove::Log {
            timestamp: Some(stamp(log_time)),
            level: level as i32,
            message: message.to_owned(),
            name: name.to_owned(),
            file: String::new(),
            line: 0,
        };
        self.write_proto(Ch::Log as usize, log_time, &msg)
    }

    fn image(&mut self, log_time: u64, at: prost_types::Timestamp, img: &FrameImage) -> Result<(), RecordError> {
        let index = match self.cameras.get(&img.camera) {
            Some(&index) => index,
            None => self.add_camera(&img.camera)?,
        };
        self.jpeg.clear();
        JpegEncoder::new_with_quality(&mut self.jpeg, JPEG_QUALITY).encode(&img.rgb, img.width, img.height, ExtendedColorType::Rgb8)?;
        let msg = pb::foxglove::CompressedImage {
            timestamp: Some(at),
            frame_id: img.camera.clone(),
            data: std::mem::take(&mut self.jpeg),
            format: "jpeg".to_owned(),
        };
        let result = self.write_proto(index, log_time, &msg);
        self.jpeg = msg.data;
        result
    }

    /// `/tf`: the palm in [`ROOT_FRAME`], every other frame in the palm.
    fn transforms(&self, joints: &[f64; 16], at: prost_types::Timestamp) -> pb::foxglove::FrameTransforms {
        let pose = self.kinematics.forward(joints);
        let tf = |parent: &str, child: &str, iso: &Isometry3<f64>| {
            let t = iso.translation.vector;
            let q = iso.rotation.quaternion();
            pb::foxglove::FrameTransform {
                timestamp: Some(at),
                parent_frame_id: parent.to_owned(),
                child_frame_id: child.to_owned(),
                translation: Some(pb::foxglove::Vector3 { x: t.x, y: t.y, z: t.z }),
                rotation: Some(pb::foxglove::Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }),
            }
        };
        let mut transforms = Vec::with_capacity(ALL_FRAMES.len());
        transforms.push(tf(ROOT_FRAME, frame_name(Frame::Palm), &palm_in_forearm()));
        for frame in ALL_FRAMES.iter().skip(1) {
            transforms.push(tf(frame_name(Frame::Palm), frame_name(*frame), pose.frame(*frame)));
        }
        pb::foxglove::FrameTransforms { transforms }
    }

    fn add_camera(&mut self, camera: &str) -> Result<usize, RecordError> {
        let topic = topics::camera(camera);
        let id = self.writer.add_channel(self.image_schema, &topic, "protobuf", &BTreeMap::new())?;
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

    fn write_proto<M: prost::Message>(&mut self, channel: usize, log_time: u64, msg: &M) -> Result<(), RecordError> {
        let mut buf = std::mem::take(&mut self.buf);
        buf.clear();
        // Encoding into a Vec cannot run out of space.
        msg.encode(&mut buf).map_err(|e| RecordError::Invalid(e.to_string()))?;
        let result = self.write(channel, log_time, &buf);
        self.buf = buf;
        result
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

/// Field number of the first joint in `JointState` (then one per joint).
const JOINT_FIELD0: u32 = 3;
/// Field number of the first actuator in `ActuatorTargets`.
const TARGET_FIELD0: u32 = 4;

/// `timestamp = 1`, `frame = 2` of the recording's messages.
fn encode_header(buf: &mut Vec<u8>, at: &prost_types::Timestamp, frame: u64) {
    prost::encoding::message::encode(1, at, buf);
    prost::encoding::uint64::encode(2, &frame, buf);
}

fn check_image(camera: &str, width: u32, height: u32, rgb: &[u8]) -> Result<(), RecordError> {
    if camera.is_empty() {
        return Err(RecordError::Invalid("camera name is empty".to_owned()));
    }
    let expected = u64::from(width) * u64::from(height) * 3;
    if width == 0 || height == 0 || rgb.len() as u64 != expected {
        return Err(RecordError::Invalid(format!("camera {camera}: {width}x{height} RGB8 needs {expected} bytes, got {}", rgb.len())));
    }
    Ok(())
}
