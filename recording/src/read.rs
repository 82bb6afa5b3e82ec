//! Reading recordings back: `inspect` (counts and metadata, truncation-tolerant), `read_counts`,
//! and `read_episode` (the synchronized frames, decoded, for dataset tools).

use super::*;

/// Reads a recording, finished or left by a killed process, with the MCAP
/// streaming reader (memory bounded by the largest chunk, not the file) and
/// reports messages per topic and the metadata records.
///
/// A file without summary and footer is not an error: reading stops at the
/// truncation, `complete` is `false` and `truncation` says why. This is the
/// recovery path for a killed run; `mcap recover` (MCAP CLI) rewrites such a
/// file into a complete one. Chunk and data-section CRCs are checked.
pub fn inspect(path: &Path) -> Result<Inspection, RecordError> {
    scan(path, &mut |_, _, _| Ok(()))
}

/// Receives each message of a scan: topic, header, payload.
type Visit<'a> = &'a mut dyn FnMut(&str, &MessageHeader, &[u8]) -> Result<(), RecordError>;

/// What [`inspect`] does, handing every message of the data section to
/// `visit` (topic, header, payload) as it is read; an error from `visit`
/// stops the scan and is returned.
fn scan(path: &Path, visit: Visit) -> Result<Inspection, RecordError> {
    let mut file = File::open(path).map_err(|source| RecordError::Open { path: path.to_owned(), source })?;
    let len = file.metadata()?.len();
    let limit = crate::record_length_limit(len);
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_validate_chunk_crcs(true)
            .with_validate_data_section_crc(true)
            .with_validate_summary_section_crc(true)
            .with_record_length_limit(limit),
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
            // A record longer than the whole file (the limit) was cut by the
            // end of the file: a torn tail, not a corrupt length. (Compressed
            // chunks are large compared with what follows them.)
            Some(Err(mcap::McapError::RecordTooLarge { opcode, len: record_len })) => {
                out.truncation = Some(format!(
                    "unexpected end of file in the middle of a record (opcode {opcode:02x}, {record_len} bytes, past the end of the file)"
                ));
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
            Record::Message { header, data } if !past_data_end => {
                let Some(topic) = topics.get(&header.channel_id) else {
                    out.truncation = Some(format!("message on unknown channel {}", header.channel_id));
                    break;
                };
                visit(topic, &header, &data)?;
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

/// One camera image of a [`RecordedFrame`], encoded as recorded.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedImage {
    /// Camera name (`/camera/<camera>`).
    pub camera: String,
    /// `foxglove.CompressedImage.format`: `jpeg` from this recorder.
    pub format: String,
    /// The encoded image, byte for byte as in the file.
    pub data: Vec<u8>,
}

/// One synchronized frame read back from an episode: the frame topics of
/// one `frame` number, joined.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedFrame {
    /// Frame number `k` (0-based; numbers of dropped frames are missing).
    pub index: u64,
    /// Nominal frame time, ns since the episode start (`k / record_hz`).
    pub time_ns: i64,
    /// The 16 joint positions (rad), [`Joint::ALL`] order.
    pub joints: [f64; 16],
    /// The 13 targets last sent (rad), [`Actuator::ALL`] order.
    pub targets: [f64; 13],
    /// Tared tactile channels as recorded (204 for the Hand Lite).
    pub tactile: Vec<f32>,
    /// Step of the executing chunk, -1 while holding.
    pub chunk_step: i32,
    /// `step_index` of that chunk.
    pub chunk_request_step: u64,
    /// Largest skew of a source from the nominal time, ms.
    pub max_skew_ms: f64,
    /// One image per camera of the episode metadata, in that order.
    pub images: Vec<RecordedImage>,
}

/// An episode read by [`read_episode`].
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedEpisode {
    /// Metadata records by name ([`EPISODE_METADATA`], [`RUN_METADATA`], [`STATS_METADATA`]).
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Camera names of the episode metadata, in its order.
    pub cameras: Vec<String>,
    /// The frames in frame-number order.
    pub frames: Vec<RecordedFrame>,
}

impl RecordedEpisode {
    /// A key of the [`EPISODE_METADATA`] record.
    pub fn episode(&self, key: &str) -> Option<&str> {
        self.metadata.get(EPISODE_METADATA)?.get(key).map(String::as_str)
    }
}

#[derive(Default)]
struct PartFrame {
    joints: Option<[f64; 16]>,
    targets: Option<[f64; 13]>,
    tactile: Option<Vec<f32>>,
    sync: Option<pb::tacsushi::SyncFrame>,
    images: BTreeMap<String, RecordedImage>,
}

/// Reads the synchronized frames of a complete episode (`tacsushi-episode/1`,
/// `recording/RECORDING.md`): the frame topics joined on their `frame`
/// number, every camera of the episode metadata, images as encoded. A file
/// left by a killed run is refused ([`RecordError::Incomplete`]: `mcap
/// recover` it first), as is a frame that lacks one of its topics.
/// Memory: every frame of the episode (the encoded images included).
pub fn read_episode(path: &Path) -> Result<RecordedEpisode, RecordError> {
    use prost::Message as _;
    let invalid = |what: String| RecordError::Invalid(format!("{}: {what}", path.display()));
    let mut parts: BTreeMap<u64, PartFrame> = BTreeMap::new();
    let mut frame_at: HashMap<u64, u64> = HashMap::new();
    let mut visit = |topic: &str, header: &MessageHeader, data: &[u8]| -> Result<(), RecordError> {
        let bad = |e: prost::DecodeError| invalid(format!("{topic}: not a valid protobuf message: {e}"));
        // Two messages of one frame on one topic: which one is the frame's is unknown.
        let twice = |frame: u64, topic: &str| invalid(format!("frame {frame} has two {topic} messages: a frame number repeats"));
        match topic {
            topics::JOINTS => {
                let j = pb::tacsushi::JointState::decode(data).map_err(bad)?;
                // Field order of recording.proto = Joint::ALL (tested by the round trip).
                let v = [
                    j.ffj4, j.ffj3, j.ffj2, j.ffj1, j.mfj4, j.mfj3, j.mfj2, j.mfj1, j.rfj4, j.rfj3, j.rfj2, j.rfj1, j.thj5, j.thj4, j.thj2,
                    j.thj1,
                ];
                let part = parts.entry(j.frame).or_default();
                if part.joints.replace(v).is_some() {
                    return Err(twice(j.frame, topic));
                }
            }
            topics::TARGETS => {
                let a = pb::tacsushi::ActuatorTargets::decode(data).map_err(bad)?;
                let v = [a.ffj0, a.ffj3, a.ffj4, a.mfj0, a.mfj3, a.mfj4, a.rfj0, a.rfj3, a.rfj4, a.thj1, a.thj2, a.thj4, a.thj5];
                let part = parts.entry(a.frame).or_default();
                if part.targets.replace(v).is_some() {
                    return Err(twice(a.frame, topic));
                }
            }
            topics::TACTILE => {
                let t = pb::tacsushi::Tactile::decode(data).map_err(bad)?;
                let part = parts.entry(t.frame).or_default();
                if part.tactile.replace(t.raw).is_some() {
                    return Err(twice(t.frame, topic));
                }
            }
            topics::FRAME => {
                let f = pb::tacsushi::SyncFrame::decode(data).map_err(bad)?;
                frame_at.insert(header.log_time, f.frame);
                let frame = f.frame;
                if parts.entry(frame).or_default().sync.replace(f).is_some() {
                    return Err(twice(frame, topic));
                }
            }
            _ => {
                if let Some(camera) = topic.strip_prefix(topics::CAMERA_PREFIX) {
                    let img = pb::foxglove::CompressedImage::decode(data).map_err(bad)?;
                    // An image message has no frame number: it belongs to the
                    // frame logged at the same time (RECORDING.md, "Clock").
                    let Some(&frame) = frame_at.get(&header.log_time) else {
                        return Err(invalid(format!("{topic}: image at log time {} belongs to no /hand/frame message", header.log_time)));
                    };
                    let image = RecordedImage { camera: camera.to_owned(), format: img.format, data: img.data };
                    if parts.entry(frame).or_default().images.insert(camera.to_owned(), image).is_some() {
                        return Err(twice(frame, topic));
                    }
                }
            }
        }
        Ok(())
    };
    let inspection = scan(path, &mut visit)?;
    if !inspection.complete {
        return Err(RecordError::Incomplete {
            path: path.to_owned(),
            messages: inspection.messages,
            reason: inspection.truncation.unwrap_or_else(|| "ends early".to_owned()),
        });
    }
    let episode = inspection.metadata.get(EPISODE_METADATA).ok_or_else(|| {
        invalid(format!("no '{EPISODE_METADATA}' metadata record (not an episode written by tacsushi-executor --episode-dir/--record)"))
    })?;
    let cameras: Vec<String> = match episode.get("cameras") {
        None => Vec::new(),
        Some(text) => {
            let list: Vec<Value> =
                serde_json::from_str(text).map_err(|e| invalid(format!("episode metadata 'cameras' is not JSON: {e}")))?;
            list.iter().filter_map(|c| c.get("name").and_then(Value::as_str).map(str::to_owned)).collect()
        }
    };
    let mut frames = Vec::with_capacity(parts.len());
    for (index, mut part) in parts {
        let missing = |topic: &str| invalid(format!("frame {index} has no {topic} message"));
        let sync = part.sync.ok_or_else(|| missing(topics::FRAME))?;
        let mut images = Vec::with_capacity(cameras.len());
        for camera in &cameras {
            images.push(part.images.remove(camera).ok_or_else(|| missing(&topics::camera(camera)))?);
        }
        frames.push(RecordedFrame {
            index,
            time_ns: sync.time_ns,
            joints: part.joints.ok_or_else(|| missing(topics::JOINTS))?,
            targets: part.targets.ok_or_else(|| missing(topics::TARGETS))?,
            tactile: part.tactile.ok_or_else(|| missing(topics::TACTILE))?,
            chunk_step: sync.chunk_step,
            chunk_request_step: sync.chunk_request_step,
            max_skew_ms: sync.max_skew_ms,
            images,
        });
    }
    Ok(RecordedEpisode { metadata: inspection.metadata, cameras, frames })
}

/// Reads the command stream of a recording (`/hand/commands`, every servo
/// command sent to the hand), finished or left by a killed run (what is
/// readable; `inspection.complete` says which). A file without the channel
/// (recorded before the stream existed) gives `present: false` and no
/// commands. A block whose fields disagree in length, or that is not a valid
/// `CommandBlock`, is refused naming the block. Memory: every command of the
/// file (13 doubles each), in proportion to the file's size.
pub fn read_commands(path: &Path) -> Result<CommandStream, RecordError> {
    use prost::Message as _;
    let invalid = |what: String| RecordError::Invalid(format!("{}: {}: {what}", path.display(), topics::COMMANDS));
    let mut commands = Vec::new();
    let mut blocks = 0u64;
    let mut visit = |topic: &str, _: &MessageHeader, data: &[u8]| -> Result<(), RecordError> {
        if topic != topics::COMMANDS {
            return Ok(());
        }
        let b =
            pb::tacsushi::CommandBlock::decode(data).map_err(|e| invalid(format!("block {blocks}: not a valid protobuf message: {e}")))?;
        let n = b.servo_tick.len();
        if b.time_ns.len() != n || b.targets.len() != n * 13 {
            return Err(invalid(format!(
                "block {blocks} (commands from {}): {n} ticks, {} times and {} values (13 per command) disagree",
                b.first_index,
                b.time_ns.len(),
                b.targets.len()
            )));
        }
        for (i, ((tick, time_ns), values)) in b.servo_tick.iter().zip(&b.time_ns).zip(b.targets.chunks_exact(13)).enumerate() {
            let mut targets = [0.0; 13];
            targets.copy_from_slice(values);
            let index = b.first_index.saturating_add(i as u64);
            commands.push(RecordedCommand { index, tick: *tick, time_ns: *time_ns, targets });
        }
        blocks += 1;
        Ok(())
    };
    let inspection = scan(path, &mut visit)?;
    let present = inspection.messages.contains_key(topics::COMMANDS);
    Ok(CommandStream { present, blocks, commands, inspection })
}
