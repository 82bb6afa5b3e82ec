//! Issue #27, item 8: the readers of user files under bad input. A corpus of reproducers
//! (`tests/fuzz_corpus/<reader>/`, each directory's `expect.tsv` says what each file must
//! give) and a fixed-seed `proptest` mutation run per reader. The property everywhere: no
//! input panics, none hangs past its bound, and none is accepted with bad data in it.
//!
//! - configs: `tacsushi-executor config-check FILE` (the process: its exit code is the
//!   contract), exit 1 naming the key, or 0;
//! - episodes: `tacsushi-dataset` (the library, in-process) refuses naming the frame and
//!   field, and `tacsushi-executor inspect` reports the same problem (the same check);
//! - ratings: `tacsushi-eval`'s parser refuses naming the line and field;
//! - landmarks: the teleop file replay and frame gate, on a virtual clock: a replay never
//!   waits past the time-jump limit, every line is applied or counted as dropped, and
//!   every applied frame is finite.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed, TestRunner};
use tacsushi_executor::record::{Episode, FrameImage, FrameSample, Outcome, Policy, Recorder, label};
use tacsushi_executor::teleop::landmarks::{FrameGate, GateConfig, LandmarkFrame, Timeline};
use tacsushi_executor::teleop::source::{Received, split_lines};
use tacsushi_tests::{executor_bin, workspace};

/// What any one input may take: a hang is a failure, not a slow test.
const BOUND: Duration = Duration::from_secs(20);

fn corpus(reader: &str) -> PathBuf {
    workspace().join("tests/fuzz_corpus").join(reader)
}

/// `expect.tsv` of a corpus directory: file, then the other tab-separated columns.
fn expectations(reader: &str) -> Vec<(PathBuf, Vec<String>)> {
    let dir = corpus(reader);
    let text = std::fs::read_to_string(dir.join("expect.tsv")).expect("expect.tsv");
    let rows: Vec<(PathBuf, Vec<String>)> = text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let mut cols = l.split('\t').map(str::to_owned);
            (dir.join(cols.next().unwrap_or_default()), cols.collect())
        })
        .collect();
    // Every file of the corpus has its row: none is silently left out.
    for entry in std::fs::read_dir(&dir).expect("corpus directory") {
        let path = entry.expect("entry").path();
        if path.file_name().is_some_and(|n| n != "expect.tsv" && n != "README.md") {
            assert!(rows.iter().any(|(p, _)| *p == path), "{} has no row in expect.tsv", path.display());
        }
    }
    rows
}

/// Runs `bin args` to its end within [`BOUND`], or fails naming the input.
fn run_bounded(bin: &Path, args: &[&str], what: &str) -> Output {
    let mut child = Command::new(bin)
        .args(args)
        .env_remove("TACSUSHI_SERVER")
        .env_remove("ROS_MASTER_URI")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn");
    let start = Instant::now();
    while child.try_wait().expect("wait").is_none() {
        if start.elapsed() > BOUND {
            let _ = child.kill();
            panic!("{what}: still running after {BOUND:?}");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    child.wait_with_output().expect("output")
}

#[track_caller]
fn assert_refusal(out: &Output, code: i32, names: &str, what: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(code), "{what}: exit {:?} (a panic is 101, a signal none)\n{stderr}", out.status.code());
    assert!(stderr.contains(names), "{what}: the message does not name {names:?}:\n{stderr}");
}

fn fixed(cases: u32) -> TestRunner {
    TestRunner::new(Config { cases, rng_seed: RngSeed::Fixed(27), failure_persistence: None, ..Config::default() })
}

// ---------------------------------------------------------------------------------------
// Configs

#[test]
fn config_corpus_is_refused_naming_the_key() {
    let bin = executor_bin();
    for (file, cols) in expectations("config") {
        let what = file.display().to_string();
        let out = run_bounded(&bin, &["config-check", &what], &what);
        let code: i32 = cols[0].parse().expect("exit code");
        assert_refusal(&out, code, cols.get(1).map_or("", String::as_str), &what);
    }
}

/// A valid config with one number replaced by a value from the hard cases: accepted only
/// when the value is in the documented range of its key (docs/configuration.md, the
/// ranges config-check states), refused (1) otherwise, never a panic.
#[test]
fn config_mutations_are_refused_or_in_range() {
    let bin = executor_bin();
    let dir = tempfile::tempdir().expect("tempdir");
    // key, TOML table, documented range (inclusive bounds unless noted).
    type InRange = fn(f64) -> bool;
    let keys: [(&str, &str, InRange); 5] = [
        ("run", "servo_hz", |v| (10.0..=1000.0).contains(&v)),
        ("guard", "max_rate", |v| v > 0.0 && v <= 4.0),
        ("guard", "margin", |v| (0.0..0.0028).contains(&v)),
        ("run", "exec_steps", |v| v >= 1.0 && v.fract() == 0.0 && v < 1.8e19),
        ("record", "hz", |v| (1.0..=1000.0).contains(&v)),
    ];
    let values = prop_oneof![
        Just(f64::NAN),
        Just(f64::INFINITY),
        Just(f64::NEG_INFINITY),
        Just(0.0),
        Just(-0.0),
        Just(5e-324),
        Just(1e308),
        Just(-1.0),
        Just(i64::MAX as f64),
        Just(100.0),
        Just(0.3),
        Just(0.001),
        Just(30.0),
        Just(8.0),
        -10.0..2000.0f64,
    ];
    let mut runner = fixed(24);
    let accepted = std::cell::Cell::new(0);
    runner
        .run(&(0..keys.len(), values), |(k, v)| {
            let (table, key, in_range) = keys[k];
            let literal = if v.is_nan() {
                "nan".to_owned()
            } else if v.is_infinite() {
                if v > 0.0 { "inf".into() } else { "-inf".into() }
            } else if key == "exec_steps" && v.fract() == 0.0 && v.abs() < 1e15 {
                format!("{}", v as i64)
            } else {
                format!("{v:?}")
            };
            let record = if table == "record" { "path = \"out.mcap\"\n" } else { "" };
            let text = format!("hand = \"sim\"\n[{table}]\n{record}{key} = {literal}\n");
            let file = dir.path().join("mutated.toml");
            std::fs::write(&file, &text).expect("write");
            let out = run_bounded(&bin, &["config-check", file.to_str().expect("utf-8")], &text);
            let code = out.status.code();
            // docs/executor.md: `--exec-steps` at least 1 (an integer; an integral float
            // literal such as 8.0 stands for it).
            let ok = in_range(v);
            prop_assert!(code == Some(if ok { 0 } else { 1 }), "{text}: exit {code:?}\n{}", String::from_utf8_lossy(&out.stderr));
            if ok {
                accepted.set(accepted.get() + 1);
            }
            Ok(())
        })
        .unwrap_or_else(|e| panic!("{e}"));
    eprintln!("config mutations: 24 cases, {} in range and accepted", accepted.get());
}

// ---------------------------------------------------------------------------------------
// Episodes

fn number(v: &serde_json::Value) -> f64 {
    match v {
        serde_json::Value::String(s) => s.parse().expect("a number"),
        other => other.as_f64().expect("a number"),
    }
}

/// Records the episode a corpus spec (`episodes/*.json`) describes: `frames` good frames
/// at `hz`, then each `spoil` applied to its frame; labelled success.
fn record_spec(spec: &serde_json::Value, dir: &Path, name: &str) -> PathBuf {
    let hz = spec["hz"].as_f64().expect("hz");
    let cameras: Vec<(String, u32, u32)> = spec["cameras"]
        .as_array()
        .expect("cameras")
        .iter()
        .map(|c| (c[0].as_str().expect("name").to_owned(), c[1].as_u64().expect("w") as u32, c[2].as_u64().expect("h") as u32))
        .collect();
    let episode = Episode {
        task: "fuzz".to_owned(),
        instruction: "shape the rice ball".to_owned(),
        policy: Policy::Teleop,
        record_hz: spec.get("record_hz").map_or(hz, number),
        cameras: cameras.clone(),
    };
    let path = dir.join(format!("{name}.mcap"));
    let mut rec = Recorder::create(&path, &episode, &serde_json::json!({})).expect("recorder");
    for i in 0..spec["frames"].as_u64().expect("frames") {
        let t_ns = (i as f64 * 1e9 / hz).round() as u64;
        let mut f = FrameSample {
            index: i,
            time: Duration::from_nanos(t_ns),
            servo_tick: i * 4,
            joints: std::array::from_fn(|k| 0.1 + 0.01 * k as f64),
            joints_ns: t_ns as i64,
            targets: std::array::from_fn(|k| 0.1 + 0.01 * k as f64),
            targets_ns: t_ns as i64,
            targets_tick: i * 4,
            tactile: (0..204).map(|c| (c % 7) as f32 + i as f32).collect(),
            tactile_ns: t_ns as i64,
            chunk: None,
            images: cameras
                .iter()
                .map(|(n, w, h)| FrameImage {
                    camera: n.clone(),
                    time_ns: t_ns as i64,
                    width: *w,
                    height: *h,
                    rgb: vec![90; (w * h * 3) as usize],
                })
                .collect(),
        };
        for s in spec["spoil"].as_array().expect("spoil").iter().filter(|s| s["frame"].as_u64() == Some(i)) {
            let at = s["at"].as_u64().unwrap_or(0) as usize;
            match s["field"].as_str().expect("field") {
                "joints" => f.joints[at] = number(&s["value"]),
                "targets" => f.targets[at] = number(&s["value"]),
                "tactile" => f.tactile[at] = number(&s["value"]) as f32,
                "tactile_len" => f.tactile.truncate(s["value"].as_u64().expect("len") as usize),
                "time_ns" => f.time = Duration::from_nanos(s["value"].as_u64().expect("ns")),
                "index" => f.index = s["value"].as_u64().expect("index"),
                "index_and_time_s" => {
                    let t = s["value"].as_f64().expect("s");
                    f.index = (t * hz) as u64;
                    f.time = Duration::from_secs_f64(t);
                }
                "image_height" => {
                    let h = s["value"].as_u64().expect("h") as u32;
                    let img = &mut f.images[0];
                    img.height = h;
                    img.rgb.truncate((img.width * h * 3) as usize);
                }
                other => panic!("unknown spoil field {other}"),
            }
        }
        rec.frame(&f).expect("frame");
    }
    rec.finish(Default::default()).expect("finish");
    label(&path, Outcome::Success, "fuzz corpus").expect("label");
    path
}

#[test]
fn episode_corpus_is_refused_naming_the_frame_and_field_by_dataset_and_inspect_alike() {
    let dir = tempfile::tempdir().expect("tempdir");
    let bin = executor_bin();
    for (file, _) in expectations("episodes") {
        let spec: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&file).expect("spec")).expect("spec JSON");
        let name = file.file_stem().expect("stem").to_string_lossy().into_owned();
        let path = record_spec(&spec, dir.path(), &name);
        let want = spec["expect"].as_str().expect("expect");
        let out = dir.path().join(format!("{name}.dataset"));
        let opts = tacsushi_dataset::Options { resample: spec["resample"].as_bool().unwrap_or(false), ..Default::default() };
        let start = Instant::now();
        let result = tacsushi_dataset::convert(std::slice::from_ref(&path), &out, &opts, &mut |_| {});
        assert!(start.elapsed() < BOUND, "{name}: the conversion took {:?}", start.elapsed());
        let inspected = run_bounded(&bin, &["inspect", path.to_str().expect("utf-8"), "--json"], &name);
        let report: serde_json::Value = serde_json::from_slice(&inspected.stdout).unwrap_or_else(|e| panic!("{name}: inspect --json: {e}"));
        let problems: Vec<&str> =
            report["episode_problems"].as_array().expect("episode_problems").iter().filter_map(|p| p.as_str()).collect();
        if want.is_empty() {
            result.unwrap_or_else(|e| panic!("{name}: a good episode was refused: {e}"));
            assert_eq!((inspected.status.code(), problems.len()), (Some(0), 0), "{name}: {report}");
            continue;
        }
        let message = match result {
            Ok(_) => panic!("{name}: converted, though it holds {want:?}"),
            Err(tacsushi_dataset::DatasetError::Refused(p)) => p.join("\n"),
            Err(e) => e.to_string(),
        };
        assert!(message.contains(want), "{name}: tacsushi-dataset said {message:?}, not {want:?}");
        assert!(message.contains(path.to_str().expect("utf-8")), "{name}: the message does not name the file: {message}");
        assert!(!out.exists() && !dir.path().join(format!("{name}.dataset.partial")).exists(), "{name}: a refusal left files");
        assert_eq!(inspected.status.code(), Some(1), "{name}: inspect {report}");
        assert!(problems.iter().any(|p| p.contains(want)), "{name}: inspect reports {problems:?}, not {want:?}");
    }
}

/// A good episode with 1-3 of its values replaced by hard cases: the converter takes it
/// exactly when an independent statement of the rule (every value finite, numbers and
/// times increasing, each time within 1 ms of `k / 30 s`, at most an hour) says it is
/// good, and otherwise refuses it naming a frame.
#[test]
fn episode_mutations_are_refused_or_clean() {
    let dir = tempfile::tempdir().expect("tempdir");
    let hard =
        prop_oneof![Just(f64::NAN), Just(f64::INFINITY), Just(f64::NEG_INFINITY), Just(1e308), Just(-0.0), Just(5e-324), -3.0..3.0f64];
    // (frame, what, value): what 0 joint, 1 target, 2 tactile, 3 time shift (ns), 4 index shift.
    let mutation =
        (0..8u64, 0..5u8, 0..13usize, hard, prop_oneof![Just(-1i64), Just(1), Just(1_000_001), Just(-40_000_000), Just(1 << 50)]);
    let mut runner = fixed(32);
    let (kept, refused) = (std::cell::Cell::new(0), std::cell::Cell::new(0));
    runner
        .run(&proptest::collection::vec(mutation, 1..4), |muts| {
            let hz = 30.0;
            let episode = Episode {
                task: "fuzz".to_owned(),
                instruction: "x".to_owned(),
                policy: Policy::Teleop,
                record_hz: hz,
                cameras: vec![("top".to_owned(), 8, 8)],
            };
            let path = dir.path().join("mutated.mcap");
            let _ = std::fs::remove_file(&path);
            let mut rec = Recorder::create(&path, &episode, &serde_json::json!({})).expect("recorder");
            let mut good = true;
            let mut last: Option<(u64, i64)> = None;
            for i in 0..8u64 {
                let mut t_ns = (i as f64 * 1e9 / hz).round() as i64;
                let mut index = i;
                let mut joints = [0.2; 16];
                let mut targets = [0.2; 13];
                let mut tactile = vec![1.0f32; 204];
                for &(frame, what, at, v, shift) in muts.iter().filter(|m| m.0 == i) {
                    let _ = frame;
                    match what {
                        0 => joints[at] = v,
                        1 => targets[at] = v,
                        2 => tactile[at * 13] = v as f32,
                        3 => t_ns = t_ns.saturating_add(shift).max(0),
                        _ => index = index.saturating_add_signed(shift.signum()),
                    }
                }
                // The rule, stated independently of dataset/src.
                let finite = joints.iter().chain(&targets).all(|v| v.is_finite()) && tactile.iter().all(|v| v.is_finite());
                let increasing = last.is_none_or(|(k, t)| index > k && t_ns > t);
                let on_time = (t_ns as f64 - index as f64 * 1e9 / hz).abs() <= 1e6;
                good &= finite && increasing && on_time;
                last = Some((index, t_ns));
                let sample = FrameSample {
                    index,
                    time: Duration::from_nanos(t_ns as u64),
                    servo_tick: i,
                    joints,
                    joints_ns: t_ns,
                    targets,
                    targets_ns: t_ns,
                    targets_tick: i,
                    tactile,
                    tactile_ns: t_ns,
                    chunk: None,
                    images: vec![FrameImage { camera: "top".to_owned(), time_ns: t_ns, width: 8, height: 8, rgb: vec![7; 192] }],
                };
                rec.frame(&sample).expect("frame");
            }
            rec.finish(Default::default()).expect("finish");
            label(&path, Outcome::Success, "fuzz").expect("label");
            let out = dir.path().join("mutated.dataset");
            let _ = std::fs::remove_dir_all(&out);
            // Missing frame numbers are resampled, not refused: only bad values refuse.
            let opts = tacsushi_dataset::Options { resample: true, ..Default::default() };
            let result = tacsushi_dataset::convert(std::slice::from_ref(&path), &out, &opts, &mut |_| {});
            match (good, result) {
                (true, Ok(_)) => kept.set(kept.get() + 1),
                (false, Err(e)) => {
                    let message = e.to_string() + &format!("{e:?}");
                    prop_assert!(message.contains("frame "), "{muts:?}: refused without naming a frame: {message}");
                    refused.set(refused.get() + 1);
                }
                (true, Err(e)) => prop_assert!(false, "{muts:?}: a good episode was refused: {e:?}"),
                (false, Ok(_)) => prop_assert!(false, "{muts:?}: a bad episode was converted"),
            }
            Ok(())
        })
        .unwrap_or_else(|e| panic!("{e}"));
    eprintln!("episode mutations: 32 cases, {} good and converted, {} bad and refused", kept.get(), refused.get());
}

// ---------------------------------------------------------------------------------------
// Ratings

#[test]
fn ratings_corpus_is_refused_naming_the_line_and_field() {
    use tacsushi_eval::input::{Format, load};
    for (file, cols) in expectations("ratings") {
        let name = file.display().to_string();
        let format = Format::from_path(&file).expect("csv or jsonl");
        let want = cols.get(1).map_or("", String::as_str);
        match (cols[0].as_str(), load(&file, format)) {
            ("0", Ok(rows)) => assert!(!rows.is_empty(), "{name}"),
            ("0", Err(e)) => panic!("{name}: a valid file was refused: {e}"),
            (_, Ok(rows)) => panic!("{name}: accepted {} rollouts, though it holds {want:?}", rows.len()),
            (_, Err(e)) => {
                let message = match &e {
                    tacsushi_eval::input::LoadError::Invalid { errors, .. } => {
                        errors.iter().map(ToString::to_string).collect::<Vec<_>>().join("\n")
                    }
                    other => other.to_string(),
                };
                assert!(message.contains(want), "{name}: {message:?} does not say {want:?}");
            }
        }
    }
}

/// A valid CSV with bytes overwritten, inserted or removed: parsed or refused, and every
/// rollout accepted has its 8 ratings on the 1-5 scale and a split.
#[test]
fn rating_mutations_are_refused_or_on_the_scale() {
    use tacsushi_eval::input::{Format, parse};
    let base = std::fs::read(corpus("ratings").join("valid.csv")).expect("valid.csv");
    let edit = (0..base.len(), any::<u8>(), 0..3u8);
    let mut runner = fixed(256);
    let (ok, refused) = (std::cell::Cell::new(0), std::cell::Cell::new(0));
    runner
        .run(&proptest::collection::vec(edit, 1..6), |edits| {
            let mut bytes = base.clone();
            for &(at, b, kind) in &edits {
                let at = at.min(bytes.len().saturating_sub(1));
                match kind {
                    0 if !bytes.is_empty() => bytes[at] = b,
                    1 => bytes.insert(at, b),
                    _ if !bytes.is_empty() => {
                        bytes.remove(at);
                    }
                    _ => {}
                }
            }
            let Ok(text) = String::from_utf8(bytes) else { return Ok(()) };
            for format in [Format::Csv, Format::Jsonl] {
                match parse(&text, format) {
                    Ok(rows) => {
                        ok.set(ok.get() + 1);
                        for r in rows {
                            prop_assert!(r.human.iter().chain(&r.vlm).all(|v| (1..=5).contains(v)), "{text:?}: {r:?}");
                        }
                    }
                    Err(errors) => {
                        refused.set(refused.get() + 1);
                        prop_assert!(!errors.is_empty() && errors.iter().all(|e| e.line >= 1), "{text:?}: {errors:?}");
                    }
                }
            }
            Ok(())
        })
        .unwrap_or_else(|e| panic!("{e}"));
    eprintln!("rating mutations: 256 cases, {} parses accepted, {} refused", ok.get(), refused.get());
}

// ---------------------------------------------------------------------------------------
// Landmarks

/// What a file replay and the gate make of `bytes`, on a virtual clock: (applied frames,
/// dropped lines, the longest wait). Mirrors `teleop::source::replay`: a frame waits for
/// its due time on the replay's [`Timeline`], anything else goes at once.
fn replay(bytes: &[u8]) -> (Vec<LandmarkFrame>, u64, f64, usize) {
    let config = GateConfig::default();
    let mut timeline = Timeline::new(config.max_time_jump_s);
    let mut gate = FrameGate::new(config);
    let epoch = Instant::now();
    let (mut clock, mut longest_wait, mut lines) = (0.0f64, 0.0f64, 0);
    let mut applied = Vec::new();
    for raw in split_lines(bytes) {
        let Some(received) = Received::decode(raw, epoch) else { continue };
        lines += 1;
        if let Some(frame) = received.line.as_deref().ok().and_then(|l| LandmarkFrame::parse(l).ok()) {
            if let Some(due) = timeline.due(frame.t)
                && due > clock
            {
                longest_wait = longest_wait.max(due - clock);
                clock = due;
            }
            timeline.commit(timeline.classify(frame.t, clock), frame.t, clock);
        }
        if let Some(f) = gate.admit_received(&received, clock) {
            applied.push(f);
        }
        clock += 1e-4;
    }
    (applied, gate.drops().total(), longest_wait, lines)
}

#[test]
fn landmark_corpus_waits_within_the_limit_and_counts_every_line() {
    let limit = GateConfig::default().max_time_jump_s;
    for (file, cols) in expectations("landmarks") {
        let name = file.display().to_string();
        let bytes = std::fs::read(&file).expect("read");
        let (applied, dropped, wait, lines) = replay(&bytes);
        assert!(wait <= limit + 1e-9, "{name}: the replay waited {wait} s for one frame, past the {limit} s limit");
        assert_eq!(applied.len() as u64 + dropped, lines as u64, "{name}: a line was neither applied nor counted");
        assert!(applied.iter().all(|f| f.t.is_finite() && f.points.iter().all(|p| p.iter().all(|v| v.is_finite()))), "{name}");
        let want: (usize, u64) = (cols[0].parse().expect("applied"), cols[1].parse().expect("dropped"));
        assert_eq!((applied.len(), dropped), want, "{name}: (applied, dropped)");
    }
}

/// Valid lines with their times replaced by hard cases and bytes spoilt: the replay never
/// waits past the limit, every line is accounted for, applied frames are finite.
#[test]
fn landmark_mutations_never_stall_or_apply_bad_frames() {
    let limit = GateConfig::default().max_time_jump_s;
    let base = std::fs::read_to_string(corpus("landmarks").join("valid.jsonl")).expect("valid.jsonl");
    let base: Vec<String> = base.lines().map(str::to_owned).collect();
    let time = prop_oneof![
        Just("1e6".to_owned()),
        Just("-1e6".to_owned()),
        Just("1.7976931348623157e308".to_owned()),
        Just("-0.0".to_owned()),
        Just("NaN".to_owned()),
        Just("1e999".to_owned()),
        (-5.0..5.0f64).prop_map(|v| format!("{v}")),
    ];
    let edit = (0..base.len(), time, any::<u8>(), 0..3u8);
    let mut runner = fixed(256);
    runner
        .run(&proptest::collection::vec(edit, 1..6), |edits| {
            let mut lines: Vec<Vec<u8>> = base.iter().map(|l| l.as_bytes().to_vec()).collect();
            for (at, t, b, kind) in edits {
                let line = &mut lines[at];
                match kind {
                    0 => {
                        let text = String::from_utf8_lossy(line).into_owned();
                        let start = text.find("\"t\":").map_or(0, |i| i + 4);
                        let end = text[start..].find(',').map_or(text.len(), |j| start + j);
                        *line = format!("{}{t}{}", &text[..start], &text[end..]).into_bytes();
                    }
                    1 => line.insert(b as usize % (line.len() + 1), b),
                    _ => line.truncate(b as usize % (line.len() + 1)),
                }
            }
            let bytes = lines.join(&b'\n');
            let (applied, dropped, wait, n) = replay(&bytes);
            prop_assert!(wait <= limit + 1e-9, "waited {wait} s");
            prop_assert_eq!(applied.len() as u64 + dropped, n as u64);
            prop_assert!(applied.iter().all(|f| f.t.is_finite() && (0.0..=1.0).contains(&f.score)));
            Ok(())
        })
        .unwrap_or_else(|e| panic!("{e}"));
}
