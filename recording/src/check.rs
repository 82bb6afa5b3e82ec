//! Whether an episode can be training data: the one check that `tacsushi-dataset`
//! refuses with and `tacsushi-executor inspect` reports with (issue #27, item 2).
//!
//! Every problem names the frame and the field at fault; callers prefix the file.
//! Nothing here allocates in proportion to a number written in the file (a frame time,
//! an index, a rate): only in proportion to the frames read.

use std::io::Cursor;

use serde_json::Value;
use tacsushi_hand::tactile::TACTILE_CHANNELS;
use tacsushi_hand::{Actuator, Joint};

use crate::{EPISODE_METADATA, RecordedEpisode};

/// Highest recording rate an episode may declare (Hz): the executor records at most this.
pub const MAX_RECORD_HZ: f64 = 1000.0;
/// Lowest recording rate an episode may declare (Hz): slower, a frame is no observation
/// of a grasp (and `1e-300` puts frame 1 at an infinite time).
pub const MIN_RECORD_HZ: f64 = 1.0;
/// Largest camera side an episode may declare (pixels), as the sim renders at most.
pub const MAX_CAMERA_SIDE: u64 = 4096;
/// Longest episode taken (s): a later frame time is a corrupt timestamp, not a trial.
pub const MAX_EPISODE_S: f64 = 3600.0;
/// Largest gap between a frame's time and its number's nominal time `k / record_hz`
/// (ns): the recorder writes the nominal time rounded to whole ns, so 1 ms is
/// generous and still catches a corrupt number or time.
pub const MAX_FRAME_TIME_ERROR_NS: f64 = 1e6;
/// How far (pixels, each side) a recorded image may differ from its camera's
/// metadata `width` x `height`: none. The recorder encodes every image at the
/// camera's size, and a dataset's `observation.images.*` feature declares one shape.
pub const IMAGE_SIZE_TOLERANCE_PX: u32 = 0;

/// A camera of an episode (all episodes of a dataset have the same ones).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Camera {
    /// Name (`observation.images.<name>`, `/camera/<name>`).
    pub name: String,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
}

/// The episode metadata's `record_hz` (text) as a rate in [[`MIN_RECORD_HZ`],
/// [`MAX_RECORD_HZ`]] Hz.
pub fn record_hz(text: &str) -> Result<f64, String> {
    let hz: f64 = text.trim().parse().unwrap_or(f64::NAN);
    if (MIN_RECORD_HZ..=MAX_RECORD_HZ).contains(&hz) {
        Ok(hz)
    } else {
        let shown = if text.len() > 40 { format!("{hz:e}") } else { format!("{text:?}") };
        Err(format!("record_hz {shown} is not a recording rate in [{MIN_RECORD_HZ}, {MAX_RECORD_HZ}] Hz"))
    }
}

/// The episode metadata's camera list (JSON), or every reason it is unusable: not JSON,
/// empty, a camera without a name, a side outside 1..=[`MAX_CAMERA_SIDE`].
pub fn cameras(text: &str) -> Result<Vec<Camera>, Vec<String>> {
    let list = match serde_json::from_str::<Vec<Value>>(text) {
        Ok(list) => list,
        Err(e) => return Err(vec![format!("episode metadata 'cameras' is not a JSON list: {e}")]),
    };
    if list.is_empty() {
        return Err(vec!["episode metadata 'cameras' is empty: the dataset needs at least one camera".to_owned()]);
    }
    let mut problems = Vec::new();
    let mut out = Vec::with_capacity(list.len());
    for (i, c) in list.iter().enumerate() {
        let name = c["name"].as_str().unwrap_or_default();
        if name.is_empty() {
            problems.push(format!("cameras[{i}] has no name"));
        }
        let mut side = |key: &str| match c[key].as_u64() {
            Some(v) if (1..=MAX_CAMERA_SIDE).contains(&v) => v as u32,
            _ => {
                problems.push(format!("cameras[{i}].{key} is {}, not 1..={MAX_CAMERA_SIDE} pixels", c[key]));
                0
            }
        };
        let (width, height) = (side("width"), side("height"));
        if out.iter().any(|o: &Camera| o.name == name) && !name.is_empty() {
            problems.push(format!("cameras[{i}] repeats the name {name:?}"));
        }
        out.push(Camera { name: name.to_owned(), width, height });
    }
    if problems.is_empty() { Ok(out) } else { Err(problems) }
}

/// The first frame whose values cannot be training data, said: a joint, target or
/// tactile value that is not finite, or not [`TACTILE_CHANNELS`] tactile values; a frame
/// number or time that does not increase; a time that is not its number's nominal time;
/// an episode longer than [`MAX_EPISODE_S`]; an image that is not JPEG, or whose size
/// is not its camera's (within [`IMAGE_SIZE_TOLERANCE_PX`]). `cameras` are the episode
/// metadata's, in the order of each frame's images. Bad data that reaches a training
/// set is worse than a refusal: nobody notices it.
pub fn check_frames(ep: &RecordedEpisode, record_hz: f64, cameras: &[Camera]) -> Result<(), String> {
    let Some(first) = ep.frames.first() else { return Err("the episode has no frame".to_owned()) };
    for (i, f) in ep.frames.iter().enumerate() {
        let k = f.index;
        if let Some(j) = f.joints.iter().position(|v| !v.is_finite()) {
            return Err(format!("frame {k}: joint {:?} is {}", Joint::ALL[j], f.joints[j]));
        }
        if let Some(a) = f.targets.iter().position(|v| !v.is_finite()) {
            return Err(format!("frame {k}: target {:?} is {}", Actuator::ALL[a], f.targets[a]));
        }
        if f.tactile.len() != TACTILE_CHANNELS {
            return Err(format!(
                "frame {k}: {} tactile channels, expected {TACTILE_CHANNELS} (4 tips x 17 taxels x 3 axes)",
                f.tactile.len()
            ));
        }
        if let Some(c) = f.tactile.iter().position(|v| !v.is_finite()) {
            return Err(format!("frame {k}: tactile channel {c} is {}", f.tactile[c]));
        }
        if i > 0 {
            let prev = &ep.frames[i - 1];
            if k <= prev.index || f.time_ns <= prev.time_ns {
                return Err(format!(
                    "frame {k} (at {} ns) does not follow frame {} (at {} ns): frame numbers and times must increase",
                    f.time_ns, prev.index, prev.time_ns
                ));
            }
        }
        let nominal = k as f64 * 1e9 / record_hz;
        if (f.time_ns as f64 - nominal).abs() > MAX_FRAME_TIME_ERROR_NS {
            return Err(format!(
                "frame {k} is at {} ns, but frame {k} at {record_hz} Hz is due at {nominal:.0} ns: a corrupt frame number or time",
                f.time_ns
            ));
        }
        let span_s = (f.time_ns as f64 - first.time_ns as f64) / 1e9;
        if span_s > MAX_EPISODE_S {
            return Err(format!("frame {k} is {span_s:.0} s after the first: longer than {MAX_EPISODE_S} s, a corrupt timestamp"));
        }
        if f.images.len() != cameras.len() {
            return Err(format!("frame {k}: {} image(s), but the camera metadata names {}", f.images.len(), cameras.len()));
        }
        for (img, cam) in f.images.iter().zip(cameras) {
            if img.camera != cam.name {
                return Err(format!("frame {k}: an image of camera {:?} where the camera metadata has {:?}", img.camera, cam.name));
            }
            if img.format != "jpeg" {
                return Err(format!("frame {k}: camera {}: format {:?}, expected jpeg", img.camera, img.format));
            }
            let dims = image::ImageReader::with_format(Cursor::new(&img.data), image::ImageFormat::Jpeg).into_dimensions();
            let (w, h) = dims.map_err(|e| format!("frame {k}: camera {}: the JPEG does not decode ({e})", img.camera))?;
            if w.abs_diff(cam.width) > IMAGE_SIZE_TOLERANCE_PX || h.abs_diff(cam.height) > IMAGE_SIZE_TOLERANCE_PX {
                return Err(format!(
                    "frame {k}: camera {}: the image is {w}x{h}, the camera metadata says {}x{} (tolerance {IMAGE_SIZE_TOLERANCE_PX} px)",
                    img.camera, cam.width, cam.height
                ));
            }
        }
    }
    Ok(())
}

/// Every reason `ep` (as [`crate::read_episode`] read it) cannot be training data: its
/// episode metadata's `record_hz` and `cameras`, then the first bad frame
/// ([`check_frames`]). Empty when none of them rules it out. `tacsushi-dataset` refuses
/// (or with `--skip-bad` leaves out) an episode with any; `tacsushi-executor inspect`
/// lists them. The dataset tool asks more of an episode than this (a label, 30 Hz, no
/// dropped frames unless `--resample`), so a clean check is not a promise it converts.
pub fn check_episode(ep: &RecordedEpisode) -> Vec<String> {
    let Some(meta) = ep.metadata.get(EPISODE_METADATA) else {
        return vec![format!("no '{EPISODE_METADATA}' metadata record: not an episode written by `tacsushi-executor run --episode-dir`")];
    };
    let get = |key: &str| meta.get(key).map(String::as_str).unwrap_or_default();
    let mut problems = Vec::new();
    let hz = record_hz(get("record_hz")).map_err(|p| problems.push(p)).ok();
    let cams = cameras(get("cameras")).map_err(|p| problems.extend(p)).ok();
    if let (Some(hz), Some(cams)) = (hz, cams)
        && let Err(p) = check_frames(ep, hz, &cams)
    {
        problems.push(p);
    }
    problems
}
