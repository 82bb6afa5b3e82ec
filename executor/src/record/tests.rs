use super::*;

use std::sync::atomic::{AtomicU32, Ordering};

const JOINT_NAMES: [&str; 16] =
    ["FFJ1", "FFJ2", "FFJ3", "FFJ4", "MFJ1", "MFJ2", "MFJ3", "MFJ4", "RFJ1", "RFJ2", "RFJ3", "RFJ4", "THJ1", "THJ2", "THJ4", "THJ5"];
const ACTUATOR_NAMES: [&str; 13] = ["FFJ0", "FFJ3", "FFJ4", "MFJ0", "MFJ3", "MFJ4", "RFJ0", "RFJ3", "RFJ4", "THJ1", "THJ2", "THJ4", "THJ5"];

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

/// Writes `n` messages on every topic (cameras `wrist` and `scene`),
/// starting at run time `t0` ms.
fn write_all(rec: &mut Recorder, n: u64, t0: u64) {
    let rgb = frame(32, 24);
    let small = frame(16, 8);
    for i in 0..n {
        let t = ms(t0 + i * 10);
        let joints: [f64; 16] = std::array::from_fn(|k| 0.01 * (k as f64 + i as f64));
        rec.joints(t, &joints, &JOINT_NAMES).unwrap();
        let tactile: Vec<f32> = (0..204).map(|k| k as f32 * 0.5).collect();
        rec.tactile(t, &tactile).unwrap();
        rec.camera(t, "wrist", 32, 24, &rgb).unwrap();
        rec.camera(t, "scene", 16, 8, &small).unwrap();
        rec.chunk(t, &chunk_record(i)).unwrap();
        let targets: [f64; 13] = std::array::from_fn(|k| 0.02 * k as f64);
        rec.target(t, i, &targets, &ACTUATOR_NAMES).unwrap();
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
    [
        topics::JOINTS,
        topics::TACTILE,
        "/camera/wrist",
        "/camera/scene",
        topics::CHUNK,
        topics::TARGET,
        topics::INTERVENTION,
        topics::DEADLINE_MISS,
        topics::EVENT,
    ]
    .iter()
    .map(|t| ((*t).to_owned(), n))
    .collect()
}

#[test]
fn record_round_trip_counts_and_metadata() {
    let path = TempPath::new("roundtrip");
    let mut rec = Recorder::create(&path.0, &config(), "tacsushi-v1", "sha256:abc123").unwrap();
    write_all(&mut rec, 7, 0);
    rec.flush().unwrap();
    write_all(&mut rec, 5, 1_000);
    assert_eq!(rec.counts(), expected(12));
    let summary = rec.finish().unwrap();
    assert_eq!(summary.path, path.0);
    assert_eq!(summary.messages, expected(12));
    assert_eq!(summary.bytes, std::fs::metadata(&path.0).unwrap().len());

    assert_eq!(read_counts(&path.0).unwrap(), expected(12));

    let inspection = inspect(&path.0).unwrap();
    assert!(inspection.complete);
    assert_eq!(inspection.truncation, None);
    let run = &inspection.metadata[RUN_METADATA];
    assert_eq!(run["model_id"], "tacsushi-v1");
    assert_eq!(run["model_hash"], "sha256:abc123");
    assert_eq!(serde_json::from_str::<Value>(&run["config"]).unwrap(), config());
    let start: u64 = run["start_unix_ns"].parse().unwrap();
    // Wall-clock anchored: after 2020, and log times are start + t.
    assert!(start > 1_577_836_800_000_000_000);
    assert_eq!(inspection.log_time_range, Some((start, start + ms(1_040).as_nanos() as u64)));

    // The mcap crate's own indexed view agrees (summary + footer are valid).
    let bytes = std::fs::read(&path.0).unwrap();
    let mcap_summary = mcap::Summary::read(&bytes).unwrap().expect("summary present");
    let stats = mcap_summary.stats.expect("statistics");
    assert_eq!(stats.message_count, 12 * 9);
    assert_eq!(stats.metadata_count, 1);
}

#[test]
fn record_payloads_are_json_matching_channels() {
    let path = TempPath::new("payloads");
    let mut rec = Recorder::create(&path.0, &config(), "m", "h").unwrap();
    let start = rec.start_unix_ns();
    write_all(&mut rec, 3, 500);
    rec.finish().unwrap();

    let bytes = std::fs::read(&path.0).unwrap();
    let mut cameras = 0;
    for message in mcap::MessageStream::new(&bytes).unwrap() {
        let message = message.unwrap();
        let channel = &message.channel;
        assert_eq!(channel.message_encoding, "json");
        let schema = channel.schema.as_ref().expect("every channel has a schema");
        assert_eq!(schema.encoding, "jsonschema");
        let schema: Value = serde_json::from_slice(&schema.data).unwrap();
        let body: Value = serde_json::from_slice(&message.data).unwrap();
        assert_eq!(message.log_time, message.publish_time);
        let ts = &body["timestamp"];
        assert_eq!(ts["sec"].as_u64().unwrap() * 1_000_000_000 + ts["nsec"].as_u64().unwrap(), message.log_time);
        assert!(message.log_time >= start + ms(500).as_nanos() as u64);
        for key in schema["required"].as_array().unwrap() {
            assert!(body.get(key.as_str().unwrap()).is_some(), "{}: missing {key}", channel.topic);
        }
        match channel.topic.as_str() {
            topics::JOINTS => {
                assert_eq!(body["name"].as_array().unwrap().len(), 16);
                assert_eq!(body["position"].as_array().unwrap().len(), 16);
            }
            topics::TACTILE => assert_eq!(body["raw"].as_array().unwrap().len(), 204),
            topics::TARGET => {
                assert_eq!(body["position"].as_array().unwrap().len(), 13);
                assert_eq!(body["name"][1], "FFJ3");
            }
            topics::CHUNK => {
                assert_eq!(body["targets"].as_array().unwrap().len(), 16 * 13);
                assert_eq!(body["server"]["backbone_us"], 9_000);
            }
            topics::INTERVENTION => assert_eq!(body["applied"], 1.57),
            topics::DEADLINE_MISS => assert_eq!(body["waited_ms"], 42.5),
            topics::EVENT => assert_eq!(body["kind"], "hold"),
            topic => {
                let name = topic.strip_prefix(topics::CAMERA_PREFIX).expect("camera topic");
                assert_eq!(schema["title"], "foxglove.CompressedImage");
                assert_eq!(body["frame_id"], name);
                assert_eq!(body["format"], "jpeg");
                let jpeg = base64::engine::general_purpose::STANDARD.decode(body["data"].as_str().unwrap()).unwrap();
                let img = image::load_from_memory_with_format(&jpeg, image::ImageFormat::Jpeg).unwrap();
                let want = if name == "wrist" { (32, 24) } else { (16, 8) };
                assert_eq!((img.width(), img.height()), want);
                // Lossy, but the gradient survives: left edge dark red, right edge bright.
                let rgb = img.to_rgb8();
                assert!(rgb.get_pixel(0, 0)[0] < 60);
                assert!(rgb.get_pixel(want.0 - 1, 0)[0] > 180);
                cameras += 1;
            }
        }
    }
    assert_eq!(cameras, 6);
}

#[test]
fn record_killed_after_flush_keeps_flushed_messages() {
    let path = TempPath::new("killed");
    let copy = TempPath::new("killed-copy");
    let mut rec = Recorder::create(&path.0, &config(), "m", "h").unwrap();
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
    assert_eq!(read, 6 * 9);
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
        for (topic, &n) in &inspection.messages {
            assert!((4..=6).contains(&n), "{topic}: {n} after cutting to {len}");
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
        let mut rec = Recorder::create(&path.0, &config(), "m", "h").unwrap();
        write_all(&mut rec, 2, 0);
    }
    assert_eq!(read_counts(&path.0).unwrap(), expected(2));
}

#[test]
fn record_rejects_mismatched_input() {
    let path = TempPath::new("invalid");
    let mut rec = Recorder::create(&path.0, &config(), "m", "h").unwrap();
    let joints = [0.0; 16];
    assert!(matches!(rec.joints(ms(0), &joints, &JOINT_NAMES[..15]), Err(RecordError::Invalid(_))));
    // No names is fine.
    rec.joints(ms(0), &joints, &[]).unwrap();
    assert!(matches!(rec.target(ms(0), 0, &[0.0; 13], &JOINT_NAMES), Err(RecordError::Invalid(_))));
    assert!(matches!(rec.camera(ms(0), "wrist", 4, 4, &[0; 47]), Err(RecordError::Invalid(_))));
    assert!(matches!(rec.camera(ms(0), "", 4, 4, &[0; 48]), Err(RecordError::Invalid(_))));
    // A rejected camera frame registers no channel.
    let mut want = BTreeMap::new();
    for topic in FIXED_TOPICS {
        want.insert(topic.to_owned(), 0);
    }
    want.insert(topics::JOINTS.to_owned(), 1);
    assert_eq!(rec.finish().unwrap().messages, want);
    assert_eq!(read_counts(&path.0).unwrap(), want);
}
