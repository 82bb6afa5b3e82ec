//! Which episodes go in, checked before anything is written, and the uniform frame
//! sequence of each (as recorded, or resampled when asked).

use std::path::{Path, PathBuf};

use tacsushi_recording::{self as record, EPISODE_FORMAT, EPISODE_METADATA, Outcome, RecordedEpisode, STATS_METADATA, check};

use crate::targets::TARGET_HZ;

pub use tacsushi_recording::check::{
    Camera, IMAGE_SIZE_TOLERANCE_PX, MAX_CAMERA_SIDE, MAX_EPISODE_S, MAX_FRAME_TIME_ERROR_NS, MAX_RECORD_HZ, MIN_RECORD_HZ, check_episode,
    check_frames,
};

/// An episode file that passed the checks of [`check()`].
#[derive(Debug, Clone)]
pub struct Source {
    /// The file.
    pub path: PathBuf,
    /// `outcome` of its episode metadata.
    pub outcome: Outcome,
    /// `task` (`--task` of the run).
    pub task_name: String,
    /// The instruction given to the policy.
    pub instruction: String,
    /// Model hash or `teleop`.
    pub policy: String,
    /// Model id or `teleop`.
    pub model_id: String,
    /// Frames per second it was recorded at.
    pub record_hz: f64,
    /// Its cameras.
    pub cameras: Vec<Camera>,
}

impl Source {
    /// The LeRobot task of the episode: its instruction (what a policy is conditioned
    /// on), else the task name when the instruction is empty.
    pub fn task(&self) -> &str {
        if self.instruction.trim().is_empty() { &self.task_name } else { &self.instruction }
    }
}

/// What the caller allows.
#[derive(Debug, Clone, Copy, Default)]
pub struct Allow {
    /// Convert episodes whose outcome is `unlabelled`.
    pub unlabelled: bool,
    /// Resample episodes recorded at another rate, or with missing frames, to 30 Hz.
    pub resample: bool,
}

/// The `*.mcap` files named: a directory stands for its `*.mcap` files (not
/// recursive), sorted by name; a file stands for itself. Order is kept.
pub fn expand(inputs: &[PathBuf]) -> Result<Vec<PathBuf>, String> {
    let mut out = Vec::new();
    for input in inputs {
        let meta = std::fs::metadata(input).map_err(|e| format!("{}: {e}", input.display()))?;
        if meta.is_dir() {
            let mut files: Vec<PathBuf> = std::fs::read_dir(input)
                .map_err(|e| format!("{}: {e}", input.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "mcap") && p.is_file())
                .collect();
            files.sort();
            if files.is_empty() {
                return Err(format!(
                    "{}: no *.mcap episode in this directory (record some with `tacsushi-executor run --episode-dir {}`)",
                    input.display(),
                    input.display()
                ));
            }
            out.extend(files);
        } else {
            out.push(input.clone());
        }
    }
    Ok(out)
}

/// Checks one episode's metadata (cheaply: no frame is decoded) and returns what
/// the conversion needs, or every reason it is refused, each naming the fix.
pub fn check(path: &Path, allow: Allow) -> Result<Source, Vec<String>> {
    let inspection = record::inspect(path).map_err(|e| vec![e.to_string()])?;
    let mut problems = Vec::new();
    if !inspection.complete {
        problems.push(format!(
            "the recording is incomplete ({}); rebuild it with `mcap recover {} -o FIXED.mcap`, then label it",
            inspection.truncation.as_deref().unwrap_or("ends early"),
            path.display()
        ));
    }
    let Some(ep) = inspection.metadata.get(EPISODE_METADATA) else {
        problems.push(format!("no '{EPISODE_METADATA}' metadata record: not an episode written by `tacsushi-executor run --episode-dir`"));
        return Err(problems);
    };
    let get = |key: &str| ep.get(key).cloned().unwrap_or_default();
    if get("format") != EPISODE_FORMAT {
        problems.push(format!("episode format {:?}, this tool reads {EPISODE_FORMAT} (recording/RECORDING.md)", get("format")));
    }
    let outcome = Outcome::parse(&get("outcome"));
    match outcome {
        Some(Outcome::Unlabelled) if !allow.unlabelled => problems.push(format!(
            "the episode is unlabelled; label it with `tacsushi-executor label {} --outcome success|failure`, \
             or pass --allow-unlabelled (m = 0, y_value = NaN)",
            path.display()
        )),
        None => problems.push(format!("outcome {:?} is none of success, failure, unlabelled", get("outcome"))),
        _ => {}
    }
    let record_hz = match check::record_hz(&get("record_hz")) {
        Ok(hz) => hz,
        Err(p) => {
            problems.push(p);
            f64::NAN
        }
    };
    if record_hz.is_finite() && (record_hz - TARGET_HZ).abs() > 1e-9 && !allow.resample {
        problems.push(format!(
            "recorded at {record_hz} Hz; the targets assume {TARGET_HZ} Hz (H_c = 33 samples = 1.10 s): \
             record at --record-hz 30, or pass --resample to resample it to 30 Hz (hold the last frame)"
        ));
    }
    if let Some(stats) = inspection.metadata.get(STATS_METADATA) {
        let n = |k: &str| stats.get(k).and_then(|v| v.parse::<u64>().ok()).unwrap_or(0);
        let missing = n("frames_dropped").saturating_add(n("frames_skipped"));
        if missing > 0 && !allow.resample {
            problems.push(format!(
                "{missing} frame(s) missing (recording_stats: frames_dropped {}, frames_skipped {}): the rate is not uniform; \
                 pass --resample to fill them by holding the previous frame",
                n("frames_dropped"),
                n("frames_skipped")
            ));
        }
    }
    if inspection.messages.get(record::topics::FRAME).copied().unwrap_or(0) == 0 {
        problems.push("the episode has no frame (nothing on /hand/frame)".to_owned());
    }
    let cameras = check::cameras(&get("cameras")).unwrap_or_else(|p| {
        problems.extend(p);
        Vec::new()
    });
    if !problems.is_empty() {
        return Err(problems);
    }
    Ok(Source {
        path: path.to_owned(),
        outcome: outcome.unwrap_or(Outcome::Unlabelled),
        task_name: get("task"),
        instruction: get("instruction"),
        policy: get("policy"),
        model_id: get("model_id"),
        record_hz,
        cameras,
    })
}

/// For each output frame at 30 Hz, the index into `ep.frames` it comes from.
///
/// As recorded (30 Hz, no frame number missing) this is `0..n`. Otherwise, only when
/// `resample`: output frame `j` is at `t_0 + j / 30 s` (`t_0` the first frame's nominal
/// time) up to the last frame's time, and takes the last recorded frame at or before
/// that time (zero-order hold, images included); a missing frame is thereby the one
/// before it, repeated. Refused, naming the frame and field, unless the frames pass
/// [`check_frames`] (`cameras`: the episode's, whose image sizes are checked).
pub fn frame_map(ep: &RecordedEpisode, record_hz: f64, cameras: &[Camera], resample: bool) -> Result<Vec<usize>, String> {
    let frames = &ep.frames;
    let Some(first) = frames.first() else { return Err("the episode has no frame".to_owned()) };
    check_frames(ep, record_hz, cameras)?;
    let contiguous = frames.iter().enumerate().all(|(i, f)| first.index.checked_add(i as u64) == Some(f.index));
    if contiguous && (record_hz - TARGET_HZ).abs() <= 1e-9 {
        return Ok((0..frames.len()).collect());
    }
    if !resample {
        let gap = frames.windows(2).find(|w| w[1].index != w[0].index + 1).map(|w| (w[0].index, w[1].index));
        return Err(match gap {
            Some((a, b)) => format!("frames {}..{} are missing: pass --resample to fill them by holding frame {a}", a + 1, b - 1),
            None => format!("recorded at {record_hz} Hz, not {TARGET_HZ}: pass --resample"),
        });
    }
    // Nominal times are whole ns (`round(k / record_hz)`): 1 us of slack absorbs that.
    const SLACK_NS: f64 = 1_000.0;
    let period_ns = 1e9 / TARGET_HZ;
    let t0 = first.time_ns as f64;
    let span = frames[frames.len() - 1].time_ns as f64 - t0;
    let n_out = ((span + SLACK_NS) / period_ns).floor() as usize + 1;
    let mut out = Vec::with_capacity(n_out);
    let mut src = 0;
    for j in 0..n_out {
        let t = t0 + j as f64 * period_ns + SLACK_NS;
        while src + 1 < frames.len() && frames[src + 1].time_ns as f64 <= t {
            src += 1;
        }
        out.push(src);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tacsushi_hand::tactile::TACTILE_CHANNELS;
    use tacsushi_recording::RecordedFrame;

    /// Frames `index` at the recorder's nominal time `round(index / hz)`.
    fn episode(hz: f64, indices: &[u64]) -> RecordedEpisode {
        let frames = indices
            .iter()
            .map(|&index| RecordedFrame {
                index,
                time_ns: (index as f64 * 1e9 / hz).round() as i64,
                joints: [0.0; 16],
                targets: [0.0; 13],
                tactile: vec![0.0; TACTILE_CHANNELS],
                chunk_step: -1,
                chunk_request_step: 0,
                max_skew_ms: 0.0,
                images: Vec::new(),
            })
            .collect();
        RecordedEpisode { metadata: Default::default(), cameras: Vec::new(), frames }
    }

    /// Issue #27's bad episodes, each refused with the frame and field at fault.
    #[test]
    fn bad_frames_are_refused_naming_the_frame() {
        type Spoil = fn(&mut RecordedEpisode);
        let cases: [(&str, Spoil, &str); 7] = [
            ("NaN joint", |e| e.frames[3].joints[1] = f64::NAN, "frame 3: joint FFJ3 is NaN"),
            ("inf target", |e| e.frames[4].targets[0] = f64::INFINITY, "frame 4: target FFJ0 is inf"),
            ("NaN tactile", |e| e.frames[2].tactile[7] = f32::NAN, "frame 2: tactile channel 7 is NaN"),
            ("time backwards", |e| e.frames[5].time_ns = e.frames[4].time_ns - 1, "does not follow frame 4"),
            ("last time 2^40 ns", |e| e.frames[9].time_ns = 1 << 40, "frame 9 is at 1099511627776 ns"),
            ("index 2^63", |e| e.frames[9].index = 1 << 63, "a corrupt frame number or time"),
            ("index out of order", |e| e.frames.swap(6, 7), "does not follow frame 7"),
        ];
        for (what, spoil, want) in cases {
            let mut ep = episode(30.0, &(0..10).collect::<Vec<_>>());
            assert_eq!(check_frames(&ep, 30.0, &[]), Ok(()), "{what}: the unspoilt episode passes");
            spoil(&mut ep);
            let err = frame_map(&ep, 30.0, &[], true).expect_err(what);
            assert!(err.contains(want), "{what}: {err}");
        }
    }

    /// A frame's images must be the camera metadata's, one each, in its order: a
    /// missing image or another camera's is refused before any JPEG is decoded.
    #[test]
    fn images_must_match_the_camera_metadata() {
        let cams = [Camera { name: "workspace".to_owned(), width: 8, height: 8 }];
        let ep = episode(30.0, &[0, 1, 2]);
        assert_eq!(check_frames(&ep, 30.0, &cams), Err("frame 0: 0 image(s), but the camera metadata names 1".to_owned()));
        let mut ep = episode(30.0, &[0, 1, 2]);
        for f in &mut ep.frames {
            f.images = vec![record::RecordedImage { camera: "wrist".to_owned(), format: "jpeg".to_owned(), data: Vec::new() }];
        }
        assert_eq!(
            check_frames(&ep, 30.0, &cams),
            Err("frame 0: an image of camera \"wrist\" where the camera metadata has \"workspace\"".to_owned())
        );
    }

    #[test]
    fn a_consistent_but_day_long_episode_is_refused_before_resampling() {
        // Frame numbers and times agree, so only the length gives it away (and
        // resampling it would allocate one entry per 33 ms of it).
        let hz = 30.0;
        let ep = episode(hz, &[0, 1, (2.0 * 3600.0 * hz) as u64]);
        let err = frame_map(&ep, hz, &[], true).unwrap_err();
        assert!(err.contains("longer than 3600 s"), "{err}");
    }

    #[test]
    fn camera_lists_need_a_named_camera_of_a_sane_size() {
        let ok = check::cameras(r#"[{"name": "workspace", "width": 128, "height": 96}]"#).unwrap();
        assert_eq!(ok, [Camera { name: "workspace".to_owned(), width: 128, height: 96 }]);
        assert_eq!(check::cameras("[]").unwrap_err(), vec!["episode metadata 'cameras' is empty: the dataset needs at least one camera"]);
        let p = check::cameras(r#"[{"name": "", "width": 4294967424, "height": 0}]"#).unwrap_err();
        assert_eq!(p.len(), 3, "{p:?}");
        assert!(p[1].contains("cameras[0].width is 4294967424"), "{p:?}");
    }

    #[test]
    fn thirty_hz_without_gaps_is_taken_as_recorded() {
        let ep = episode(30.0, &[0, 1, 2]);
        assert_eq!(frame_map(&ep, 30.0, &[], false).unwrap(), [0, 1, 2]);
        assert_eq!(frame_map(&ep, 30.0, &[], true).unwrap(), [0, 1, 2]);
    }

    #[test]
    fn a_gap_is_refused_unless_resampled_then_held() {
        // Frame 2 (at 66.67 ms) dropped: output 2 holds frame 1.
        let ep = episode(30.0, &[0, 1, 3, 4]);
        let err = frame_map(&ep, 30.0, &[], false).unwrap_err();
        assert!(err.contains("frames 2..2 are missing") && err.contains("--resample"), "{err}");
        assert_eq!(frame_map(&ep, 30.0, &[], true).unwrap(), [0, 1, 1, 2, 3]);
    }

    /// 60 Hz frames at 0, 16.7, 33.3, ... ms: every second one lands on the 30 Hz grid.
    #[test]
    fn sixty_hz_is_resampled_to_every_second_frame() {
        let ep = episode(60.0, &[0, 1, 2, 3, 4, 5, 6]);
        assert!(frame_map(&ep, 60.0, &[], false).unwrap_err().contains("60 Hz"));
        assert_eq!(frame_map(&ep, 60.0, &[], true).unwrap(), [0, 2, 4, 6]);
    }

    /// 20 Hz frames at 0, 50, 100 ms; 30 Hz outputs at 0, 33.3, 66.7, 100 ms hold 0, 0, 1, 2.
    #[test]
    fn twenty_hz_is_held_up_to_thirty() {
        let ep = episode(20.0, &[0, 1, 2]);
        assert_eq!(frame_map(&ep, 20.0, &[], true).unwrap(), [0, 0, 1, 2]);
    }
}
