//! The `tacsushi-dataset` binary on episodes written by the executor's own recorder: the
//! written dataset read back with pyarrow and its targets recomputed with numpy
//! (`check_dataset.py`, which also recomputes every value of `meta/stats.json`), and every
//! refusal with its message and exit code.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Duration;

use tacsushi_recording::{Episode, FrameImage, FrameSample, Outcome, Policy, Recorder, episode_path, label};

const BIN: &str = env!("CARGO_BIN_EXE_tacsushi-dataset");

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("dataset/ is in the workspace").to_owned()
}

/// The project's Python with numpy, pyarrow and Pillow (scripts/setup.sh installs them).
fn python() -> PathBuf {
    let path = workspace().join(".venv/bin/python");
    assert!(path.is_file(), "Python venv not found at {}: run `make test` (or `scripts/setup.sh`) to create it", path.display());
    let probe = Command::new(&path).args(["-c", "import numpy, pyarrow, PIL"]).output().expect("run the venv's python");
    assert!(
        probe.status.success(),
        "the venv at {} lacks numpy/pyarrow/pillow ({}): run `scripts/setup.sh` (make test runs it) to install dataset/tests/requirements.txt",
        path.display(),
        String::from_utf8_lossy(&probe.stderr).trim()
    );
    path
}

/// Deterministic, varied tactile channels: a few taxels of each tip pressed with a
/// strength that changes per frame (a simple LCG), the rest at rest (0).
fn tactile(seed: u64, i: u64) -> Vec<f32> {
    let mut x = seed.wrapping_mul(6364136223846793005).wrapping_add(i.wrapping_mul(1442695040888963407)) | 1;
    let mut next = || {
        x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((x >> 33) % 1000) as f32 / 1000.0
    };
    let mut r = vec![0.0f32; 204];
    for tip in 0..4 {
        for taxel in [2usize, 7, 11] {
            let base = (tip * 17 + taxel) * 3;
            let press = 400.0 * next() * next();
            r[base] = press * (next() - 0.5);
            r[base + 1] = press * (next() - 0.5);
            r[base + 2] = press;
        }
    }
    r
}

fn rgb(width: u32, height: u32, i: u64) -> Vec<u8> {
    (0..width * height).flat_map(|p| [(p * 7 + i as u32) as u8, (p / width * 20) as u8, (i * 9) as u8]).collect()
}

/// Records one episode of `n` frames at `hz` (frames in `skip` left out, as dropped ones
/// are) into `dir`, labelled `outcome`, with cameras `top` 16x12 and `workspace` 8x8;
/// returns its path.
fn record(dir: &Path, hz: f64, n: u64, skip: &[u64], outcome: Outcome, seed: u64) -> PathBuf {
    record_with_cameras(dir, hz, n, skip, outcome, seed, &[("top", 16, 12), ("workspace", 8, 8)])
}

/// [`record`] with these cameras (name, width, height).
fn record_with_cameras(dir: &Path, hz: f64, n: u64, skip: &[u64], outcome: Outcome, seed: u64, cameras: &[(&str, u32, u32)]) -> PathBuf {
    record_spoilt(dir, hz, n, skip, outcome, seed, cameras, &|_| {})
}

/// [`record_with_cameras`], each frame passed through `spoil` before it is recorded.
#[allow(clippy::too_many_arguments)]
fn record_spoilt(
    dir: &Path,
    hz: f64,
    n: u64,
    skip: &[u64],
    outcome: Outcome,
    seed: u64,
    cameras: &[(&str, u32, u32)],
    spoil: &dyn Fn(&mut FrameSample),
) -> PathBuf {
    let path = episode_path(dir).unwrap();
    let episode = Episode {
        task: "rice_ball".to_owned(),
        instruction: "shape the rice ball".to_owned(),
        policy: Policy::Model { id: "tiny".to_owned(), hash: "abc123".to_owned() },
        record_hz: hz,
        cameras: cameras.iter().map(|&(name, w, h)| (name.to_owned(), w, h)).collect(),
    };
    let mut rec = Recorder::create(&path, &episode, &serde_json::json!({})).unwrap();
    for i in (0..n).filter(|i| !skip.contains(i)) {
        let t_ns = (i as f64 * 1e9 / hz).round() as i64;
        let mut sample = FrameSample {
            index: i,
            time: Duration::from_nanos(t_ns as u64),
            servo_tick: i * 3,
            joints: std::array::from_fn(|k| 0.01 * k as f64 + 0.001 * i as f64),
            joints_ns: t_ns,
            targets: std::array::from_fn(|k| 0.02 * k as f64 - 0.001 * i as f64),
            targets_ns: t_ns,
            targets_tick: i * 3,
            tactile: tactile(seed, i),
            tactile_ns: t_ns,
            chunk: None,
            images: cameras
                .iter()
                .map(|&(name, w, h)| FrameImage { camera: name.to_owned(), time_ns: t_ns, width: w, height: h, rgb: rgb(w, h, i) })
                .collect(),
        };
        spoil(&mut sample);
        rec.frame(&sample).unwrap();
    }
    let mut stats = BTreeMap::new();
    stats.insert("frames_dropped".to_owned(), skip.len().to_string());
    rec.finish(stats).unwrap();
    if outcome != Outcome::Unlabelled {
        label(&path, outcome, "test").unwrap();
    }
    path
}

fn run(args: &[&str]) -> Output {
    Command::new(BIN).args(args).output().expect("run tacsushi-dataset")
}

fn text(o: &Output) -> (String, String) {
    (String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned())
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn check_with_numpy(dataset: &Path, extra: &[&str]) -> String {
    let script = workspace().join("dataset/tests/check_dataset.py");
    // The synthetic episodes vary: a check that cannot fail on constant targets.
    let out = Command::new(python()).arg(script).arg(dataset).arg("--require-varying").args(extra).output().expect("run check_dataset.py");
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "check_dataset.py failed:\n{stdout}\n{stderr}");
    stdout
}

#[test]
fn two_episodes_one_failed_become_a_v3_dataset_whose_targets_numpy_recomputes() {
    let tmp = tempfile::tempdir().unwrap();
    let episodes = tmp.path().join("episodes");
    record(&episodes, 30.0, 50, &[], Outcome::Success, 1);
    record(&episodes, 30.0, 40, &[], Outcome::Failure, 2);
    let out = tmp.path().join("dataset");
    let o = run(&[s(&episodes), "-o", s(&out), "--json"]);
    let (stdout, stderr) = text(&o);
    assert!(o.status.success(), "{stderr}");
    // Progress on stderr, one line per episode.
    assert!(
        stderr.contains("[1/2] episode_000001.mcap: 50 frames, success")
            && stderr.contains("[2/2] episode_000002.mcap: 40 frames, failure"),
        "{stderr}"
    );
    let summary: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(summary["schema"], "tacsushi-dataset/1");
    assert_eq!(
        (summary["total_episodes"].as_u64(), summary["total_frames"].as_u64(), summary["total_tasks"].as_u64()),
        (Some(2), Some(90), Some(1))
    );
    assert_eq!(summary["data_files"], serde_json::json!(["data/chunk-000/file-000.parquet"]));
    for f in ["meta/info.json", "meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet", "data/chunk-000/file-000.parquet"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    assert!(!tmp.path().join("dataset.partial").exists());
    let info: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("meta/info.json")).unwrap()).unwrap();
    assert_eq!(info["features"]["observation.images.top"]["shape"], serde_json::json!([12, 16, 3]));
    assert_eq!(info["features"]["observation.tactile"]["shape"], serde_json::json!([204]));
    assert_eq!(info["features"]["b_tac"]["names"][137], "rho");

    let ok = check_with_numpy(&out, &["--outcomes", "success,failure", "--frames", "50,40", "--cameras", "top,workspace"]);
    assert!(ok.contains("check_dataset: ok: 2 episodes (success,failure), 90 frames"), "{ok}");
    eprintln!("{ok}");
}

/// `meta/stats.json`: every value recomputed by numpy (check_dataset.py), LeRobot's image
/// sample (100 of 130 frames) and downsampling (a 320x240 camera: every second pixel), NaN
/// y_value left out, and a wrong value, count, shape or missing camera failing the check.
#[test]
fn stats_json_matches_numpy_and_a_wrong_value_fails() {
    let tmp = tempfile::tempdir().unwrap();
    let episodes = tmp.path().join("episodes");
    let wide = [("wide", 320, 240)];
    record_with_cameras(&episodes, 30.0, 130, &[], Outcome::Success, 7, &wide);
    let unlabelled = record_with_cameras(&episodes, 30.0, 40, &[], Outcome::Unlabelled, 8, &wide);
    let out = tmp.path().join("dataset");
    let o = run(&[s(&episodes), "-o", s(&out), "--allow-unlabelled", "-q"]);
    assert!(o.status.success(), "{}", text(&o).1);
    let ok = check_with_numpy(&out, &["--outcomes", "success,unlabelled", "--frames", "130,40", "--cameras", "wide"]);
    assert!(ok.contains("stats.json: 15 features match numpy"), "{ok}");
    eprintln!("{ok}");

    let path = out.join("meta/stats.json");
    let original = std::fs::read_to_string(&path).unwrap();
    let stats: serde_json::Value = serde_json::from_str(&original).unwrap();
    let count = |f: &str| stats[f]["count"][0].as_u64();
    // Images: 100 sampled frames of 130 plus all 40; the unlabelled episode's NaN y_value left out.
    assert_eq!(
        (count("observation.images.wide"), count("action"), count("y_value"), count("y_risk")),
        (Some(140), Some(170), Some(130), Some(170))
    );
    let mean = &stats["observation.images.wide"]["mean"];
    assert!(
        mean.as_array().is_some_and(|c| c.len() == 3 && c.iter().all(|v| v[0][0].as_f64().is_some_and(|x| (0.0..=1.0).contains(&x)))),
        "{mean}"
    );
    assert_eq!(stats["observation.tactile"]["q99"].as_array().map(Vec::len), Some(204));

    // Each of these must fail the check, naming what is wrong.
    type Mutation = fn(&mut serde_json::Value);
    let mutations: [(&str, Mutation, &str); 6] = [
        ("a quantile off by 1e-6", |v| bump(&mut v["action"]["q99"][3], 1e-6), "stats.json: action.q99"),
        ("a std off by 1e-6", |v| bump(&mut v["observation.tactile"]["std"][8], 1e-6), "stats.json: observation.tactile.std"),
        (
            "a camera's mean off by 1/255",
            |v| bump(&mut v["observation.images.wide"]["mean"][1][0][0], 1.0 / 255.0),
            "observation.images.wide.mean",
        ),
        ("a count off by one", |v| v["y_value"]["count"][0] = serde_json::json!(131), "stats.json: y_value.count"),
        ("a dimension short", |v| drop(v["observation.state"]["min"].as_array_mut().unwrap().pop()), "observation.state.min: shape"),
        ("a camera missing", |v| drop(v.as_object_mut().unwrap().remove("observation.images.wide")), "observation.images.wide missing"),
    ];
    let script = workspace().join("dataset/tests/check_dataset.py");
    for (what, mutate, want) in mutations {
        let mut v = stats.clone();
        mutate(&mut v);
        std::fs::write(&path, serde_json::to_string(&v).unwrap()).unwrap();
        let o = Command::new(python()).arg(&script).arg(&out).output().expect("run check_dataset.py");
        let (stdout, stderr) = text(&o);
        assert!(!o.status.success() && stderr.contains(want), "{what}: the check must fail with {want:?}:\n{stdout}\n{stderr}");
    }
    std::fs::write(&path, &original).unwrap();

    // Only unlabelled frames: y_value has no finite value and is left out of stats.json.
    let alone = tmp.path().join("alone");
    let o = run(&[s(&unlabelled), "-o", s(&alone), "--allow-unlabelled", "-q"]);
    assert!(o.status.success(), "{}", text(&o).1);
    check_with_numpy(&alone, &["--outcomes", "unlabelled", "--cameras", "wide"]);
    let stats: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(alone.join("meta/stats.json")).unwrap()).unwrap();
    assert!(stats.get("y_value").is_none() && stats.get("y_risk").is_some(), "{stats}");
}

/// Moves a stats value by `by` relative to its magnitude (at least `by` absolute).
fn bump(v: &mut serde_json::Value, by: f64) {
    let x = v.as_f64().expect("a number");
    *v = serde_json::json!(x + by * x.abs().max(1.0));
}

#[test]
fn unlabelled_episodes_are_refused_unless_allowed() {
    let tmp = tempfile::tempdir().unwrap();
    let episodes = tmp.path().join("episodes");
    record(&episodes, 30.0, 40, &[], Outcome::Success, 3);
    let unlabelled = record(&episodes, 30.0, 40, &[], Outcome::Unlabelled, 4);
    let out = tmp.path().join("dataset");
    let o = run(&[s(&episodes), "-o", s(&out)]);
    let (_, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    let want =
        format!("{}: the episode is unlabelled; label it with `tacsushi-executor label {}", unlabelled.display(), unlabelled.display());
    assert!(stderr.contains(&want) && stderr.contains("--allow-unlabelled"), "{stderr}");
    assert!(stderr.contains("nothing written") && !out.exists());

    let o = run(&[s(&episodes), "-o", s(&out), "--allow-unlabelled", "--quiet"]);
    assert!(o.status.success(), "{}", text(&o).1);
    check_with_numpy(&out, &["--outcomes", "success,unlabelled"]);

    // An existing output is kept unless --force.
    let o = run(&[s(&episodes), "-o", s(&out), "--allow-unlabelled"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).1.contains("already exists; pass --force"), "{}", text(&o).1);
    assert!(run(&[s(&episodes), "-o", s(&out), "--allow-unlabelled", "--force", "-q"]).status.success());

    // `<output>.old` is the user's: a new output leaves it alone, and --force refuses to
    // move the old output onto it (both stay as they were).
    let backup = tmp.path().join("dataset.old");
    std::fs::create_dir_all(&backup).unwrap();
    std::fs::write(backup.join("mine.txt"), "keep").unwrap();
    let o = run(&[s(&episodes), "-o", s(&out), "--allow-unlabelled", "--force"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o).1);
    assert!(text(&o).1.contains(&format!("{} exists", backup.display())) && text(&o).1.contains("move or delete it"), "{}", text(&o).1);
    assert!(out.join("meta/info.json").exists(), "the old output stays in place");
    std::fs::remove_dir_all(&out).unwrap();
    assert!(run(&[s(&episodes), "-o", s(&out), "--allow-unlabelled", "-q"]).status.success());
    assert_eq!(std::fs::read_to_string(backup.join("mine.txt")).unwrap(), "keep");
}

#[test]
fn other_rates_and_dropped_frames_are_refused_or_resampled_explicitly() {
    let tmp = tempfile::tempdir().unwrap();
    let slow = tmp.path().join("slow");
    let path = record(&slow, 15.0, 20, &[], Outcome::Success, 5);
    let out = tmp.path().join("dataset");
    let o = run(&[s(&slow), "-o", s(&out)]);
    let (_, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr.contains(&format!("{}: recorded at 15 Hz; the targets assume 30 Hz", path.display())) && stderr.contains("--resample"),
        "{stderr}"
    );

    // Resampled: 20 frames over 19/15 s = 1.267 s -> 38 periods of 1/30 s -> 39 frames, each
    // recorded frame held twice (the last once).
    let o = run(&[s(&slow), "-o", s(&out), "--resample", "--json", "-q"]);
    assert!(o.status.success(), "{}", text(&o).1);
    let summary: serde_json::Value = serde_json::from_str(&text(&o).0).unwrap();
    assert_eq!((summary["total_frames"].as_u64(), summary["episodes"][0]["resampled"].as_bool()), (Some(39), Some(true)));
    check_with_numpy(&out, &["--frames", "39"]);

    // Dropped frames at 30 Hz: refused naming them; resampled, the gap holds the frame before.
    let gappy = tmp.path().join("gappy");
    record(&gappy, 30.0, 45, &[10, 11], Outcome::Failure, 6);
    let out2 = tmp.path().join("dataset2");
    let o = run(&[s(&gappy), "-o", s(&out2)]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).1.contains("2 frame(s) missing") && text(&o).1.contains("--resample"), "{}", text(&o).1);
    let o = run(&[s(&gappy), "-o", s(&out2), "--resample", "--json", "-q"]);
    assert!(o.status.success(), "{}", text(&o).1);
    let summary: serde_json::Value = serde_json::from_str(&text(&o).0).unwrap();
    assert_eq!((summary["total_frames"].as_u64(), summary["episodes"][0]["frames_recorded"].as_u64()), (Some(45), Some(43)));
    check_with_numpy(&out2, &["--outcomes", "failure", "--frames", "45"]);
}

/// Issue #27: a bad episode refuses the run naming the file, frame and field, and leaves
/// neither the output nor `<output>.partial`; `--skip-bad` leaves it out with a warning
/// and counts it.
#[test]
fn bad_episodes_are_refused_or_skipped_with_a_count() {
    let tmp = tempfile::tempdir().unwrap();
    let episodes = tmp.path().join("episodes");
    let cams: &[(&str, u32, u32)] = &[("top", 16, 12), ("workspace", 8, 8)];
    record(&episodes, 30.0, 40, &[], Outcome::Success, 11);
    let nan = record_spoilt(&episodes, 30.0, 40, &[], Outcome::Success, 12, cams, &|f| {
        if f.index == 17 {
            f.joints[2] = f64::NAN; // FFJ2
        }
    });
    // The metadata says top is 16x12; frame 5's image is 16x8.
    let small = record_spoilt(&episodes, 30.0, 40, &[], Outcome::Failure, 13, cams, &|f| {
        if f.index == 5 {
            f.images[0].height = 8;
            f.images[0].rgb.truncate(16 * 8 * 3);
        }
    });
    record(&episodes, 30.0, 40, &[], Outcome::Failure, 14);
    let out = tmp.path().join("dataset");
    let partial = tmp.path().join("dataset.partial");

    let o = run(&[s(&episodes), "-o", s(&out), "-q"]);
    let (_, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains(&format!("{}: frame 17: joint FFJ2 is NaN", nan.display())), "{stderr}");
    assert!(!out.exists() && !partial.exists(), "a failed run leaves nothing behind");

    let o = run(&[s(&episodes), "-o", s(&out), "--skip-bad", "--json", "-q"]);
    let (stdout, stderr) = text(&o);
    assert!(o.status.success(), "{stderr}");
    assert!(stderr.contains(&format!("warning: skipped {}: frame 17: joint FFJ2 is NaN", nan.display())), "{stderr}");
    let want = format!(
        "warning: skipped {}: frame 5: camera top: the image is 16x8, the camera metadata says 16x12 (tolerance 0 px)",
        small.display()
    );
    assert!(stderr.contains(&want), "{stderr}");
    let summary: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!((summary["total_episodes"].as_u64(), summary["skipped_episodes"].as_u64()), (Some(2), Some(2)), "{summary}");
    assert_eq!(summary["skipped"][0]["path"].as_str(), Some(s(&nan)));
    assert_eq!(summary["total_frames"].as_u64(), Some(80));
    assert!(!partial.exists());
    check_with_numpy(&out, &["--outcomes", "success,failure", "--frames", "40,40"]);

    // Nothing left: refused, and again nothing behind.
    let only_bad = tmp.path().join("only_bad");
    std::fs::create_dir_all(&only_bad).unwrap();
    std::fs::copy(&nan, only_bad.join("episode_000001.mcap")).unwrap();
    let out2 = tmp.path().join("dataset2");
    let o = run(&[s(&only_bad), "-o", s(&out2), "--skip-bad", "-q"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o).1);
    assert!(text(&o).1.contains("was left out (--skip-bad); nothing to convert"), "{}", text(&o).1);
    assert!(!out2.exists() && !tmp.path().join("dataset2.partial").exists());
}

#[test]
fn help_teaches_and_usage_errors_exit_2() {
    let o = run(&["--help"]);
    let (stdout, _) = text(&o);
    assert!(o.status.success());
    for want in [
        "LeRobotDataset v3",
        "observation.tactile",
        "H_c = 33",
        "--allow-unlabelled",
        "--resample",
        "tacsushi-executor label",
        "EXIT CODES",
    ] {
        assert!(stdout.contains(want), "--help lacks {want:?}:\n{stdout}");
    }
    assert_eq!(run(&["somewhere"]).status.code(), Some(2), "missing -o is a usage error");
    let tmp = tempfile::tempdir().unwrap();
    let o = run(&[s(tmp.path()), "-o", s(&tmp.path().join("d"))]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).1.contains("no *.mcap episode in this directory"), "{}", text(&o).1);
}
