use super::*;

use prost::Message as _;

use std::sync::atomic::{AtomicU32, Ordering};

/// A fresh path in the temp dir, removed on drop.
struct TempPath(PathBuf);

impl TempPath {
    fn new(tag: &str) -> Self {
        static NEXT: AtomicU32 = AtomicU32::new(0);
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        Self(std::env::temp_dir().join(format!("tacsushi-record-{}-{tag}-{n}.mcap", std::process::id())))
    }
}

impl Drop for TempPath {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

fn config() -> Value {
    json!({ "task": "sushi_pick", "control_hz": 100, "horizon": 16, "guard": { "margin_m": 0.002 } })
}

fn ms(n: u64) -> Duration {
    Duration::from_millis(n)
}

/// A small gradient frame, so the JPEG is not trivial.
fn frame(width: u32, height: u32) -> Vec<u8> {
    let mut rgb = Vec::with_capacity((width * height * 3) as usize);
    for y in 0..height {
        for x in 0..width {
            rgb.extend_from_slice(&[(x * 255 / width) as u8, (y * 255 / height) as u8, 128]);
        }
    }
    rgb
}

fn chunk_record(i: u64) -> ChunkRecord {
    ChunkRecord {
        step_index: i * 8,
        received_step: i * 8 + 2,
        latency_us: 18_000 + i,
        server: ServerTimings {
            queue_us: 100,
            preprocess_us: 900,
            backbone_us: 9_000,
            tactile_encoder_us: 400,
            fusion_us: 300,
            head_us: 1_200,
            total_us: 11_900,
            batch_size: 2,
        },
        horizon: 16,
        action_dim: 13,
        targets: (0..16 * 13).map(|k| k as f32 * 0.01).collect(),
        accepted: !i.is_multiple_of(3),
        skipped_steps: 2,
    }
}

fn episode() -> Episode {
    Episode {
        task: "rice_ball".to_owned(),
        instruction: "shape the rice ball".to_owned(),
        policy: Policy::Model { id: "m".to_owned(), hash: "h".to_owned() },
        record_hz: 30.0,
        cameras: vec![("wrist".to_owned(), 32, 24), ("scene".to_owned(), 16, 8)],
    }
}

/// Joints of frame `i`: distinct per joint, so a swapped field shows.
fn joints_of(i: u64) -> [f64; 16] {
    std::array::from_fn(|k| 0.01 * (k as f64 + 1.0) + 0.001 * i as f64)
}

fn sample(i: u64, t0: u64) -> FrameSample {
    let t_ns = ((t0 + i * 10) * 1_000_000) as i64;
    let mut tactile = vec![0.0f32; 204];
    // Tip MF (1), taxel 5: (3, 4, 12) -> magnitude 13.
    let k = tacsushi_hand::tactile::tactile_index(1, 5, 0);
    tactile[k..k + 3].copy_from_slice(&[3.0, 4.0, 12.0]);
    FrameSample {
        index: i,
        time: ms(t0 + i * 10),
        servo_tick: i * 3,
        joints: joints_of(i),
        joints_ns: t_ns - 2_000_000,
        targets: std::array::from_fn(|k| 0.02 * k as f64),
        targets_ns: t_ns - 1_000_000,
        targets_tick: i * 3,
        tactile,
        tactile_ns: t_ns - 2_000_000,
        chunk: Some(ChunkStep { request_step: 40, step: i as u32 }),
        images: vec![
            FrameImage { camera: "wrist".to_owned(), time_ns: t_ns + 500_000, width: 32, height: 24, rgb: frame(32, 24) },
            FrameImage { camera: "scene".to_owned(), time_ns: t_ns, width: 16, height: 8, rgb: frame(16, 8) },
        ],
    }
}

/// Messages per step of [`write_all`].
const PER_STEP: usize = 6 + 2 + 4 + 3;

/// Writes `n` frames (cameras `wrist` and `scene`) and one of every event,
/// starting at episode time `t0` ms.
fn write_all(rec: &mut Recorder, n: u64, t0: u64) {
    for i in 0..n {
        let t = ms(t0 + i * 10);
        rec.frame(&sample(i, t0)).unwrap();
        rec.chunk(t, &chunk_record(i)).unwrap();
        rec.intervention(
            t,
            &InterventionRecord {
                kind: "clamp".to_owned(),
                step_index: i,
                actuator: Some("FFJ3".to_owned()),
                requested: Some(1.7),
                applied: Some(1.57),
                detail: String::new(),
            },
        )
        .unwrap();
        rec.deadline_miss(t, &DeadlineMissRecord { step_index: i, waited_ms: 42.5, detail: "server slow".to_owned() }).unwrap();
        rec.event(t, "hold", "holding last safe target").unwrap();
    }
}

fn expected(n: u64) -> BTreeMap<String, u64> {
    let mut m: BTreeMap<String, u64> = [
        topics::JOINTS,
        topics::TARGETS,
        topics::TACTILE,
        topics::FRAME,
        topics::TF,
        topics::SCENE,
        "/camera/wrist",
        "/camera/scene",
        topics::CHUNK,
        topics::INTERVENTION,
        topics::DEADLINE_MISS,
        topics::EVENT,
    ]
    .iter()
    .map(|t| ((*t).to_owned(), n))
    .collect();
    m.insert(topics::LOG.to_owned(), 3 * n);
    // The command stream's channel is in every recording, used or not.
    m.insert(topics::COMMANDS.to_owned(), 0);
    m
}

/// Messages of `topic` as (log_time, payload), read with the mcap crate.
fn messages(path: &Path, topic: &str) -> Vec<(u64, Vec<u8>, String, String)> {
    let bytes = std::fs::read(path).unwrap();
    mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(Result::unwrap)
        .filter(|m| m.channel.topic == topic)
        .map(|m| {
            let schema = m.channel.schema.as_ref().unwrap();
            (m.log_time, m.data.into_owned(), m.channel.message_encoding.clone(), schema.name.clone())
        })
        .collect()
}

#[test]
fn record_round_trip_counts_and_metadata() {
    let path = TempPath::new("roundtrip");
    let mut rec = Recorder::create(&path.0, &episode(), &config()).unwrap();
    write_all(&mut rec, 5, 0);
    let summary = rec.finish(BTreeMap::from([("frames_dropped".to_owned(), "0".to_owned())])).unwrap();
    assert_eq!(summary.messages, expected(5));
    let info = inspect(&path.0).unwrap();
    assert!(info.complete);
    assert_eq!(info.messages, expected(5));
    let ep = &info.metadata[EPISODE_METADATA];
    for (k, v) in [("format", EPISODE_FORMAT), ("task", "rice_ball"), ("policy", "h"), ("outcome", "unlabelled"), ("record_hz", "30")] {
        assert_eq!(ep[k], v, "{k}");
    }
    assert!(ep["joint_names"].starts_with("FFJ4,FFJ3,FFJ2,FFJ1,"), "{}", ep["joint_names"]);
    assert_eq!(info.metadata[STATS_METADATA]["frames"], "5");
    assert_eq!(info.metadata[STATS_METADATA]["frames_dropped"], "0");
    // Compressed: the file says so in its chunks; the JSON config is kept.
    let bytes = std::fs::read(&path.0).unwrap();
    assert!(bytes.windows(4).any(|w| w == b"zstd"));
    assert_eq!(serde_json::from_str::<Value>(&info.metadata[RUN_METADATA]["config"]).unwrap(), config());
}

#[test]
fn frame_topics_are_foxglove_protobuf_with_named_joints() {
    use pb::foxglove as fg;
    use pb::tacsushi as ts;
    let path = TempPath::new("proto");
    let mut rec = Recorder::create(&path.0, &episode(), &config()).unwrap();
    write_all(&mut rec, 3, 100);
    let start = rec.start_unix_ns();
    rec.finish(BTreeMap::new()).unwrap();

    // Every synchronized message of frame i is logged at the frame's time.
    let frame_time = |i: u64| start + (100 + i * 10) * 1_000_000;
    for topic in [topics::JOINTS, topics::TARGETS, topics::TACTILE, topics::FRAME, topics::TF, topics::SCENE, "/camera/wrist"] {
        let msgs = messages(&path.0, topic);
        assert_eq!(msgs.len(), 3, "{topic}");
        for (i, (log_time, _, encoding, _)) in msgs.iter().enumerate() {
            assert_eq!((*log_time, encoding.as_str()), (frame_time(i as u64), "protobuf"), "{topic}");
        }
    }
    // Joints by name: field FFJ1 holds joint FFJ1 (the executor's index 3).
    let (_, data, _, schema) = &messages(&path.0, topics::JOINTS)[1];
    assert_eq!(schema, "tacsushi.recording.v1.JointState");
    let j = ts::JointState::decode(data.as_slice()).unwrap();
    let want = joints_of(1);
    assert_eq!(j.frame, 1);
    assert_eq!((j.ffj4, j.ffj1, j.mfj4, j.rfj1, j.thj5, j.thj1), (want[0], want[3], want[4], want[11], want[12], want[15]));
    assert_eq!(j.ffj1, want[Joint::FFJ1.index()]);
    // Its timestamp is the joint sample's: 2 ms before the frame time.
    let ts_ns = |t: &prost_types::Timestamp| t.seconds as u64 * 1_000_000_000 + t.nanos as u64;
    assert_eq!(ts_ns(j.timestamp.as_ref().unwrap()), frame_time(1) - 2_000_000);

    let (_, data, _, _) = &messages(&path.0, topics::TARGETS)[0];
    let a = ts::ActuatorTargets::decode(data.as_slice()).unwrap();
    assert_eq!((a.ffj0, a.ffj3, a.thj5), (0.0, 0.02, 0.02 * 12.0));
    assert_eq!(a.thj5, 0.02 * Actuator::THJ5.index() as f64);

    let (_, data, _, _) = &messages(&path.0, topics::TACTILE)[0];
    let t = ts::Tactile::decode(data.as_slice()).unwrap();
    assert_eq!(t.raw.len(), 204);
    assert_eq!((t.ff, t.mf, t.rf, t.th), (0.0, 13.0, 0.0, 0.0));

    let (_, data, _, _) = &messages(&path.0, topics::FRAME)[2];
    let f = ts::SyncFrame::decode(data.as_slice()).unwrap();
    assert_eq!((f.frame, f.time_ns, f.servo_tick, f.chunk_step, f.chunk_request_step), (2, 120_000_000, 6, 2, 40));
    assert_eq!((f.joints_time_ns, f.targets_time_ns), (118_000_000, 119_000_000));
    assert_eq!(f.camera_names, ["wrist", "scene"]);
    assert_eq!(f.camera_time_ns, [120_500_000, 120_000_000]);
    assert!((f.max_skew_ms - 2.0).abs() < 1e-9, "{}", f.max_skew_ms);

    let (_, data, _, schema) = &messages(&path.0, "/camera/wrist")[0];
    assert_eq!(schema, "foxglove.CompressedImage");
    let img = fg::CompressedImage::decode(data.as_slice()).unwrap();
    assert_eq!((img.format.as_str(), img.frame_id.as_str(), &img.data[..2]), ("jpeg", "wrist", &[0xFF, 0xD8][..]));

    // /tf: the palm in the forearm, then the 21 other frames in the palm,
    // at the forward kinematics of the frame's joints.
    let (_, data, _, _) = &messages(&path.0, topics::TF)[1];
    let tf = fg::FrameTransforms::decode(data.as_slice()).unwrap();
    assert_eq!(tf.transforms.len(), 22);
    assert_eq!((tf.transforms[0].parent_frame_id.as_str(), tf.transforms[0].child_frame_id.as_str()), ("forearm", "palm"));
    let pose = Kinematics::new().forward(&joints_of(1));
    let tip = tf.transforms.iter().find(|t| t.child_frame_id == "fftip").unwrap();
    let p = tip.translation.as_ref().unwrap();
    let want = pose.fingertip(tacsushi_hand::kinematics::Finger::First);
    assert_eq!((tip.parent_frame_id.as_str(), p.x, p.y, p.z), ("palm", want.x, want.y, want.z));

    // /hand/scene: all 17 links first, then only the 4 tips, coloured.
    let scenes = messages(&path.0, topics::SCENE);
    let first = fg::SceneUpdate::decode(scenes[0].1.as_slice()).unwrap();
    assert_eq!(first.entities.len(), LINK_TABLE.len());
    let ff = first.entities.iter().find(|e| e.id == "ffdistal").unwrap();
    assert_eq!((ff.frame_id.as_str(), ff.frame_locked, ff.cylinders.len(), ff.spheres.len()), ("ffdistal", true, 1, 2));
    // The capsule 0..0.0233 m along z, radius 9.6 mm.
    let c = &ff.cylinders[0];
    let size = c.size.as_ref().unwrap();
    assert!((size.x - 0.0192).abs() < 1e-12 && (size.z - 0.0233).abs() < 1e-12, "{size:?}");
    assert!((c.pose.as_ref().unwrap().position.as_ref().unwrap().z - 0.01165).abs() < 1e-12);
    let later = fg::SceneUpdate::decode(scenes[1].1.as_slice()).unwrap();
    let ids: Vec<&str> = later.entities.iter().map(|e| e.id.as_str()).collect();
    assert_eq!(ids, ["ffdistal", "mfdistal", "rfdistal", "thdistal"]);
    let colour = |e: &fg::SceneEntity| e.cylinders[0].color.as_ref().unwrap().r;
    assert!(colour(&later.entities[1]) > colour(&later.entities[0]), "the pressed tip (MF) is redder");
    assert_eq!(colour(&later.entities[1]), tip_color(13.0)[0]);
}

#[test]
fn label_rewrites_the_outcome_and_keeps_every_message() {
    let path = TempPath::new("label");
    let mut rec = Recorder::create(&path.0, &episode(), &config()).unwrap();
    write_all(&mut rec, 4, 0);
    rec.finish(BTreeMap::new()).unwrap();
    let before = inspect(&path.0).unwrap();
    label(&path.0, Outcome::Failure, "ball fell apart").unwrap();
    let after = inspect(&path.0).unwrap();
    assert!(after.complete);
    assert_eq!(after.messages, before.messages);
    assert_eq!(after.log_time_range, before.log_time_range);
    let ep = &after.metadata[EPISODE_METADATA];
    assert_eq!((ep["outcome"].as_str(), ep["outcome_note"].as_str(), ep["task"].as_str()), ("failure", "ball fell apart", "rice_ball"));
    assert_eq!(after.metadata[RUN_METADATA], before.metadata[RUN_METADATA]);
    assert_eq!(after.metadata[STATS_METADATA], before.metadata[STATS_METADATA]);
    // Payloads unchanged, and no temporary left.
    assert_eq!(messages(&path.0, topics::JOINTS).len(), 4);
    label(&path.0, Outcome::Success, "").unwrap();
    assert_eq!(inspect(&path.0).unwrap().metadata[EPISODE_METADATA]["outcome"], "success");
    let tmp = path.0.with_file_name(format!("{}.labelling.tmp", path.0.file_name().unwrap().to_str().unwrap()));
    assert!(!tmp.exists());

    // A truncated episode is refused, untouched.
    let bytes = std::fs::read(&path.0).unwrap();
    std::fs::write(&path.0, &bytes[..bytes.len() - 100]).unwrap();
    let err = label(&path.0, Outcome::Failure, "").unwrap_err().to_string();
    assert!(err.contains("not a complete recording") && err.contains("mcap recover"), "{err}");
    assert_eq!(std::fs::read(&path.0).unwrap(), bytes[..bytes.len() - 100]);
    assert!(!tmp.exists());
}

#[test]
fn label_with_writes_extra_records_and_replaces_them_on_a_second_label() {
    let path = TempPath::new("label_with");
    let mut rec = Recorder::create(&path.0, &episode(), &config()).unwrap();
    write_all(&mut rec, 3, 0);
    rec.finish(BTreeMap::new()).unwrap();
    let before = inspect(&path.0).unwrap();
    let record = |name: &str, v: &str| (name.to_owned(), BTreeMap::from([("quality".to_owned(), v.to_owned())]));
    label_with(&path.0, Outcome::Success, "judge: success", &[record("judge", "4")]).unwrap();
    label_with(&path.0, Outcome::Failure, "judge: failure", &[record("judge", "2")]).unwrap();
    let after = inspect(&path.0).unwrap();
    assert_eq!(after.messages, before.messages);
    assert_eq!(after.metadata["judge"]["quality"], "2", "the second label replaced the first record");
    assert_eq!(after.metadata[EPISODE_METADATA]["outcome"], "failure");
    assert_eq!(after.metadata.len(), before.metadata.len() + 1);
    let err = label_with(&path.0, Outcome::Success, "", &[record(EPISODE_METADATA, "5")]).unwrap_err().to_string();
    assert!(err.contains("set by the outcome"), "{err}");
}

#[test]
fn episode_paths_are_numbered_after_the_highest() {
    let dir = std::env::temp_dir().join(format!("tacsushi-episodes-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let first = episode_path(&dir).unwrap();
    assert_eq!(first.file_name().unwrap(), "episode_000001.mcap");
    std::fs::write(dir.join("episode_000007.mcap"), b"").unwrap();
    std::fs::write(dir.join("notes.txt"), b"").unwrap();
    assert_eq!(episode_path(&dir).unwrap().file_name().unwrap(), "episode_000008.mcap");
    assert_eq!(episode_path(&dir).unwrap().file_name().unwrap(), "episode_000009.mcap");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn record_killed_after_flush_keeps_flushed_messages() {
    let path = TempPath::new("killed");
    let copy = TempPath::new("killed-copy");
    let mut rec = Recorder::create(&path.0, &episode(), &config()).unwrap();
    write_all(&mut rec, 4, 0);
    rec.flush().unwrap();
    let first_flush_len = std::fs::metadata(&path.0).unwrap().len() as usize;
    write_all(&mut rec, 2, 100);
    rec.flush().unwrap();
    // What a kill right now would leave on disk.
    let at_flush = std::fs::read(&path.0).unwrap();
    std::fs::write(&copy.0, &at_flush).unwrap();

    // These are in the open in-memory chunk only, lost in a kill.
    write_all(&mut rec, 3, 200);
    // Simulate the kill: no finish, no Drop (which would finish the file).
    std::mem::forget(rec);
    assert_eq!(std::fs::read(&path.0).unwrap(), at_flush);

    for file in [&path.0, &copy.0] {
        let inspection = inspect(file).unwrap();
        assert!(!inspection.complete);
        // The kill left whole records: the file is not cut inside one.
        let why = inspection.truncation.clone().unwrap_or_default();
        assert!(why.contains("ends after its last complete record") && !why.contains("middle"), "{why}");
        assert_eq!(inspection.messages, expected(6));
        assert_eq!(inspection.metadata[RUN_METADATA]["model_id"], "m");
        assert_eq!(inspection.metadata[EPISODE_METADATA]["outcome"], "unlabelled");
        match read_counts(file) {
            Err(RecordError::Incomplete { messages, .. }) => assert_eq!(messages, expected(6)),
            other => panic!("expected Incomplete, got {other:?}"),
        }
    }

    // The mcap crate's streaming reader yields the same messages, then an error.
    let mut read = 0;
    let mut ended_in_error = false;
    for message in mcap::MessageStream::new(&at_flush).unwrap() {
        match message {
            Ok(_) => read += 1,
            Err(_) => ended_in_error = true,
        }
    }
    assert_eq!(read, 6 * PER_STEP);
    assert!(ended_in_error);

    // A torn tail (kill during the flush write) loses at most the torn
    // chunk; everything before it still reads.
    assert!(first_flush_len + 100 < at_flush.len());
    for len in [at_flush.len() - 1, at_flush.len() - 7, first_flush_len + 100, first_flush_len] {
        std::fs::write(&copy.0, &at_flush[..len]).unwrap();
        let inspection = inspect(&copy.0).unwrap();
        assert!(!inspection.complete);
        if len != first_flush_len {
            let why = inspection.truncation.clone().unwrap_or_default();
            assert!(why.contains("middle of a record"), "cut to {len}: {why}");
        }
        for (topic, &n) in inspection.messages.iter().filter(|(t, _)| *t != topics::COMMANDS) {
            let per = if topic == topics::LOG { 3 } else { 1 };
            assert!((4 * per..=6 * per).contains(&n), "{topic}: {n} after cutting to {len}");
        }
    }
}

#[test]
fn inspect_refuses_files_that_are_not_mcap() {
    let path = TempPath::new("not-mcap");
    for (content, wanted) in [(&b"hello, not mcap\n"[..], "does not start with the MCAP magic"), (&b""[..], "empty")] {
        std::fs::write(&path.0, content).unwrap();
        match inspect(&path.0) {
            Err(e @ RecordError::NotMcap { .. }) => {
                let msg = e.to_string();
                assert!(msg.contains("is not an MCAP file") && msg.contains(wanted) && !msg.contains("recover"), "{msg}");
            }
            other => panic!("expected NotMcap, got {other:?}"),
        }
    }
}

#[test]
fn record_drop_without_finish_still_finishes_file() {
    let path = TempPath::new("dropped");
    {
        let mut rec = Recorder::create(&path.0, &episode(), &config()).unwrap();
        write_all(&mut rec, 2, 0);
    }
    assert_eq!(read_counts(&path.0).unwrap(), expected(2));
}

#[test]
fn record_rejects_mismatched_input() {
    let path = TempPath::new("invalid");
    let mut rec = Recorder::create(&path.0, &episode(), &config()).unwrap();
    let mut f = sample(0, 0);
    f.images[0].rgb.pop();
    assert!(matches!(rec.frame(&f), Err(RecordError::Invalid(_))));
    f.images[0] = FrameImage { camera: String::new(), time_ns: 0, width: 4, height: 4, rgb: vec![0; 48] };
    assert!(matches!(rec.frame(&f), Err(RecordError::Invalid(_))));
    // A rejected frame writes nothing and registers no camera channel.
    let counts = rec.finish(BTreeMap::new()).unwrap().messages;
    assert!(counts.values().all(|&n| n == 0) && !counts.contains_key("/camera/wrist"), "{counts:?}");
}

#[test]
fn read_episode_joins_the_frame_topics_back_into_frames() {
    let path = TempPath::new("read-episode");
    let mut rec = Recorder::create(&path.0, &episode(), &config()).unwrap();
    write_all(&mut rec, 4, 100);
    rec.finish(BTreeMap::new()).unwrap();
    let ep = read_episode(&path.0).unwrap();
    assert_eq!(ep.cameras, ["wrist", "scene"]);
    assert_eq!(ep.episode("task"), Some("rice_ball"));
    assert_eq!(ep.frames.len(), 4);
    for (i, f) in ep.frames.iter().enumerate() {
        let want = sample(i as u64, 100);
        assert_eq!((f.index, f.time_ns), (i as u64, (100 + 10 * i as i64) * 1_000_000));
        // Every joint and actuator in its own slot (distinct values per joint).
        assert_eq!(f.joints, want.joints);
        assert_eq!(f.targets, want.targets);
        assert_eq!(f.tactile, want.tactile);
        assert_eq!((f.chunk_step, f.chunk_request_step), (i as i32, 40));
        assert_eq!(
            f.images.iter().map(|m| (m.camera.as_str(), m.format.as_str())).collect::<Vec<_>>(),
            [("wrist", "jpeg"), ("scene", "jpeg")]
        );
        let decoded = image::load_from_memory(&f.images[0].data).unwrap();
        assert_eq!((decoded.width(), decoded.height()), (32, 24));
    }
}

#[test]
fn read_episode_refuses_a_killed_runs_file() {
    let path = TempPath::new("read-episode-killed");
    let mut rec = Recorder::create(&path.0, &episode(), &config()).unwrap();
    write_all(&mut rec, 3, 100);
    rec.flush().unwrap();
    std::mem::forget(rec);
    match read_episode(&path.0) {
        Err(RecordError::Incomplete { messages, .. }) => assert_eq!(messages[topics::JOINTS], 3),
        other => panic!("{other:?}"),
    }
}

/// `/hand/commands` round trip: blocks of consecutive commands come back as one
/// stream, exact (doubles), with ticks and signed times; a recording counts them in
/// `recording_stats`; a block whose fields disagree is refused on write.
#[test]
fn command_blocks_round_trip_as_one_stream() {
    let path = TempPath::new("commands");
    let mut rec = Recorder::create(&path.0, &episode(), &config()).unwrap();
    let value = |i: u64, a: usize| 0.001 * i as f64 + 0.1 * a as f64 + 1e-13;
    let mut next = 0u64;
    for b in 0..5u64 {
        let mut block = CommandBlock::with_capacity(next, 4);
        for _ in 0..4 {
            let i = next;
            // Command 0 was sent before the episode start.
            block.push(i + 7, i as i64 * 8_000_000 - 1_000_000, &std::array::from_fn(|a| value(i, a)));
            next += 1;
        }
        rec.commands(&block).unwrap();
        if b == 2 {
            rec.frame(&sample(0, 0)).unwrap();
        }
    }
    rec.commands(&CommandBlock::with_capacity(next, 1)).unwrap();
    let bad = CommandBlock { first_index: next, ticks: vec![1], times_ns: vec![], targets: vec![[0.0; 13]] };
    assert!(matches!(rec.commands(&bad), Err(RecordError::Invalid(_))));
    assert_eq!(rec.commands_written(), 20);
    rec.finish(BTreeMap::new()).unwrap();
    let stream = read_commands(&path.0).unwrap();
    assert!(stream.present && stream.inspection.complete);
    assert_eq!((stream.blocks, stream.commands.len()), (5, 20));
    for (k, c) in stream.commands.iter().enumerate() {
        let i = k as u64;
        assert_eq!((c.index, c.tick, c.time_ns), (i, i + 7, i as i64 * 8_000_000 - 1_000_000));
        assert_eq!(c.targets, std::array::from_fn(|a| value(i, a)), "command {i}");
    }
    assert_eq!(stream.inspection.metadata[STATS_METADATA]["commands"], "20");
    let msgs = messages(&path.0, topics::COMMANDS);
    assert_eq!(msgs[0].3, "tacsushi.recording.v1.CommandBlock");
    // Logged at the block's last command: 3 x 8 ms - 1 ms after the start.
    let start: u64 = stream.inspection.metadata[EPISODE_METADATA]["start_unix_ns"].parse().unwrap();
    assert_eq!(msgs[0].0, start + 23_000_000);
    // The frame topics are untouched by it: one frame, one message each.
    assert_eq!(stream.inspection.messages[topics::TARGETS], 1);
}

/// A recording made before the stream existed has no channel: absent, not empty.
#[test]
fn a_recording_without_the_command_channel_reads_as_absent() {
    let path = TempPath::new("no-commands");
    // An MCAP file with only a frame topic, as an older recorder wrote.
    {
        let file = std::io::BufWriter::new(File::create(&path.0).unwrap());
        let mut w = mcap::Writer::new(file).unwrap();
        let schema = w.add_schema("tacsushi.recording.v1.ActuatorTargets", "protobuf", pb::DESCRIPTOR_SET).unwrap();
        let ch = w.add_channel(schema, topics::TARGETS, "protobuf", &BTreeMap::new()).unwrap();
        let header = mcap::records::MessageHeader { channel_id: ch, sequence: 0, log_time: 1, publish_time: 1 };
        w.write_to_known_channel(&header, &[]).unwrap();
        w.finish().unwrap();
    }
    let stream = read_commands(&path.0).unwrap();
    assert!(!stream.present);
    assert!(stream.commands.is_empty() && stream.inspection.complete);
}
