//! `tacsushi-dataset`: recorded episodes (`tacsushi-episode/1`, `recording/RECORDING.md`)
//! in, a **LeRobotDataset v3** out, each frame with the paper's privileged targets
//! (Eq. 3-4: [`targets`]).
//!
//! Layout written under the output directory:
//!
//! - `data/chunk-000/file-000.parquet` ...: one row per frame at 30 Hz, whole episodes per
//!   file, a new file past `--file-size-mb`: `observation.state` (16 joints, rad),
//!   `action` (13 executed targets, rad), `observation.tactile` (204 tared counts),
//!   `observation.images.<camera>` (HF `Image`: `{bytes: JPEG as recorded, path: null}`),
//!   `timestamp`, `frame_index`, `episode_index`, `index`, `task_index`, `y_risk`,
//!   `y_value`, `rho`, `b_tac` (138), `m`, `window_inside`;
//! - `meta/info.json` (`codebase_version` v3.0, fps, features, totals, paths, and the
//!   targets' constants and rules under `tacsushi`);
//! - `meta/episodes/chunk-000/file-000.parquet`, `meta/tasks.parquet`;
//! - `meta/stats.json`: every feature's min, max, mean, std, count and quantiles in
//!   LeRobot's layout ([`stats`]).
//!
//! Images stay JPEG in Parquet (the `image` feature) rather than mp4: the recorder's JPEGs
//! are copied byte for byte (no second lossy encoding, no `ffmpeg` to install, every frame
//! decodable on its own), at the cost of files a few times larger than AV1 video.
//!
//! Offline only: it reads episodes through `tacsushi-recording` and the hand's tables
//! through `tacsushi-hand` (without its collision feature), and must never depend on the
//! executor, the client, tokio or a network.

pub mod decode;
pub mod source;
pub mod stats;
pub mod targets;
pub mod write;

use std::path::{Path, PathBuf};

use serde::Serialize;
use serde_json::{Value, json};
use tacsushi_hand::{Actuator, Joint};
use tacsushi_recording::{self as record, Outcome};

use source::{Allow, Camera, Source};
use targets::{ALPHA, EPS, H_C, Label, Params, QUANTILE_RULE, TARGET_HZ, WINDOW_RULE};
use write::{Columns, DataWriter, EpisodeRow};

/// Version of the `--json` summary.
pub const SUMMARY_SCHEMA: &str = "tacsushi-dataset/1";

/// Why a conversion did not happen. Every message names the file and the fix.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// Episodes refused before anything was written (one line per problem).
    #[error("{} problem(s) in the episodes; nothing written", .0.len())]
    Refused(Vec<String>),
    /// The inputs name no episode.
    #[error("{0}")]
    Inputs(String),
    /// The output exists.
    #[error("{0} already exists; pass --force to replace it, or pick another --output")]
    OutputExists(PathBuf),
    /// `--force` would move the old output aside to a path that is taken.
    #[error(
        "{0} exists (a backup, or left by an interrupted --force run); --force moves the old output there while the new one goes in: move or delete it first"
    )]
    BackupExists(PathBuf),
    /// The new output could not go in and the old one could not be put back.
    #[error("cannot write {output}: {source}; the previous output is kept at {kept}: rename it back by hand")]
    Restore {
        /// The output directory.
        output: PathBuf,
        /// Where the old output is.
        kept: PathBuf,
        /// Why the new one could not go in.
        source: std::io::Error,
    },
    /// Reading an episode failed.
    #[error("{path}: {source}")]
    Read {
        /// The episode.
        path: PathBuf,
        /// Why.
        source: record::RecordError,
    },
    /// An episode's frames cannot be converted (found while reading them).
    #[error("{path}: {detail}")]
    Frames {
        /// The episode.
        path: PathBuf,
        /// What and the fix.
        detail: String,
    },
    /// Writing the output failed.
    #[error("cannot write {path}: {source}")]
    Write {
        /// The file or directory.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// Arrow refused a column (a bug: the shapes are checked before).
    #[error("arrow: {0}")]
    Arrow(#[from] arrow_schema::ArrowError),
    /// The Parquet writer failed.
    #[error("parquet: {0}")]
    Parquet(#[from] parquet::errors::ParquetError),
}

/// Conversion options (the CLI's flags).
#[derive(Debug, Clone)]
pub struct Options {
    /// Convert unlabelled episodes (`m = 0`, `y_value = NaN`).
    pub allow_unlabelled: bool,
    /// Resample episodes at another rate, or with missing frames, to 30 Hz.
    pub resample: bool,
    /// Start a new data file once one reaches this size.
    pub file_size_mb: u64,
    /// Replace an existing output directory.
    pub force: bool,
    /// Leave a refused episode out (reported in [`Progress::Skipped`] and
    /// [`Summary::skipped`]) instead of refusing the whole run. At least one episode
    /// must remain.
    pub skip_bad: bool,
}

impl Default for Options {
    fn default() -> Self {
        Self { allow_unlabelled: false, resample: false, file_size_mb: 100, force: false, skip_bad: false }
    }
}

/// What [`convert`] reports as it goes.
#[derive(Debug)]
pub enum Progress<'a> {
    /// Every episode's metadata passed.
    Checked {
        /// Episodes.
        episodes: usize,
    },
    /// One episode was written.
    Episode {
        /// 0-based.
        index: usize,
        /// Of how many.
        of: usize,
        /// Its row of `meta/episodes`.
        row: &'a EpisodeRow,
    },
    /// An episode was left out (`--skip-bad`).
    Skipped(&'a Skipped),
}

/// An episode left out by `--skip-bad`, and why.
#[derive(Debug, Clone, Serialize)]
pub struct Skipped {
    /// The episode file.
    pub path: PathBuf,
    /// Every reason (each naming the frame and field where one is at fault).
    pub problems: Vec<String>,
}

/// The `--json` summary.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// [`SUMMARY_SCHEMA`].
    pub schema: &'static str,
    /// The dataset directory.
    pub output: PathBuf,
    /// Frames per second.
    pub fps: f64,
    /// Episodes.
    pub total_episodes: usize,
    /// Frames.
    pub total_frames: i64,
    /// Distinct tasks.
    pub total_tasks: usize,
    /// Cameras (`observation.images.<name>`).
    pub cameras: Vec<Camera>,
    /// Data files, relative to `output`.
    pub data_files: Vec<String>,
    /// Per episode.
    pub episodes: Vec<EpisodeRow>,
    /// Episodes left out by `--skip-bad` (0 without it: a bad episode refuses the run).
    pub skipped_episodes: usize,
    /// Those episodes, with their reasons.
    pub skipped: Vec<Skipped>,
}

/// Converts the episodes named by `inputs` (directories of `*.mcap`, or files) into a
/// LeRobotDataset v3 at `output`. Every episode's metadata is checked first and every
/// problem reported at once ([`DatasetError::Refused`]); each episode's frames are checked
/// ([`source::check_frames`]) as it is read. With [`Options::skip_bad`] a refused episode
/// is left out instead ([`Progress::Skipped`], [`Summary::skipped`]). The dataset is built
/// in a sibling `<output>.partial` directory and renamed into place; every error path
/// (and a panic) removes it, so a failure leaves no partial dataset.
pub fn convert(inputs: &[PathBuf], output: &Path, opts: &Options, progress: &mut dyn FnMut(Progress)) -> Result<Summary, DatasetError> {
    let files = source::expand(inputs).map_err(DatasetError::Inputs)?;
    let replacing = output.exists();
    if replacing && !opts.force {
        return Err(DatasetError::OutputExists(output.to_owned()));
    }
    let backup = sibling(output, ".old");
    if replacing && backup.exists() {
        return Err(DatasetError::BackupExists(backup));
    }
    let allow = Allow { unlabelled: opts.allow_unlabelled, resample: opts.resample };
    let mut sources = Vec::new();
    let mut bad: Vec<Skipped> = Vec::new();
    for f in &files {
        match source::check(f, allow) {
            Ok(s) => sources.push(s),
            Err(problems) => bad.push(Skipped { path: f.clone(), problems }),
        }
    }
    // One dataset has one set of cameras: the first good episode's.
    if let Some(first) = sources.first().cloned() {
        let (same, other): (Vec<Source>, Vec<Source>) = sources.into_iter().partition(|s| s.cameras == first.cameras);
        sources = same;
        for s in other {
            let problem = format!(
                "cameras {:?} differ from {:?} of {}: one dataset has one set of cameras; convert them separately",
                names(&s.cameras),
                names(&first.cameras),
                first.path.display()
            );
            bad.push(Skipped { path: s.path, problems: vec![problem] });
        }
    }
    if !bad.is_empty() && !opts.skip_bad {
        let problems = bad.iter().flat_map(|b| b.problems.iter().map(|p| format!("{}: {p}", b.path.display()))).collect();
        return Err(DatasetError::Refused(problems));
    }
    for b in &bad {
        progress(Progress::Skipped(b));
    }
    if sources.is_empty() {
        return Err(DatasetError::Refused(vec![format!(
            "every one of the {} episode(s) was left out (--skip-bad); nothing to convert",
            files.len()
        )]));
    }
    progress(Progress::Checked { episodes: sources.len() });

    let tmp = Partial::new(sibling(output, ".partial"));
    let mut summary = build(&tmp.0, &sources, opts, bad, progress)?;
    // --force: the old output moves aside until the new one is in place (and back if
    // that fails), then goes. Nothing beside the output is touched otherwise.
    if !replacing {
        std::fs::rename(&tmp.0, output).map_err(|source| DatasetError::Write { path: output.to_owned(), source })?;
    } else {
        std::fs::rename(output, &backup).map_err(|source| DatasetError::Write { path: output.to_owned(), source })?;
        let old = Partial(backup);
        if let Err(source) = std::fs::rename(&tmp.0, output) {
            let kept = old.keep();
            return Err(match std::fs::rename(&kept, output) {
                Ok(()) => DatasetError::Write { path: output.to_owned(), source },
                Err(_) => DatasetError::Restore { output: output.to_owned(), kept, source },
            });
        }
    }
    summary.output = output.to_owned();
    Ok(summary)
}

/// A directory beside the output that exists only while the conversion runs: removed
/// (with whatever is in it) when dropped, on success (renamed away by then), on every
/// error return and on a panic's unwinding. One left by a killed run is removed first.
struct Partial(PathBuf);

impl Partial {
    fn new(path: PathBuf) -> Self {
        let _ = std::fs::remove_dir_all(&path);
        Self(path)
    }

    /// Disarms the guard: the directory stays.
    fn keep(self) -> PathBuf {
        let mut this = self;
        let path = std::mem::take(&mut this.0);
        std::mem::forget(this);
        path
    }
}

impl Drop for Partial {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn names(cameras: &[Camera]) -> Vec<&str> {
    cameras.iter().map(|c| c.name.as_str()).collect()
}

fn sibling(path: &Path, suffix: &str) -> PathBuf {
    let mut name = path.file_name().map(|n| n.to_os_string()).unwrap_or_else(|| "dataset".into());
    name.push(suffix);
    path.with_file_name(name)
}

fn build(
    root: &Path,
    sources: &[Source],
    opts: &Options,
    mut skipped: Vec<Skipped>,
    progress: &mut dyn FnMut(Progress),
) -> Result<Summary, DatasetError> {
    std::fs::create_dir_all(root).map_err(|source| DatasetError::Write { path: root.to_owned(), source })?;
    let cameras = sources.first().map(|s| s.cameras.clone()).unwrap_or_default();
    let schema = write::frame_schema(&cameras);
    let mut data = DataWriter::new(root, schema, opts.file_size_mb.clamp(1, u64::MAX >> 20) << 20);
    let mut tasks: Vec<String> = Vec::new();
    let mut rows: Vec<EpisodeRow> = Vec::new();
    let mut stats = stats::Stats::new(&cameras);
    for (i, src) in sources.iter().enumerate() {
        let episode_index = rows.len();
        let frames_err = |detail: String| DatasetError::Frames { path: src.path.clone(), detail };
        // A bad episode (unreadable frames, or frames that cannot be training data) is
        // refused, or left out with --skip-bad; an I/O error of the output never is.
        let checked = record::read_episode(&src.path)
            .map_err(|source| DatasetError::Read { path: src.path.clone(), source })
            .and_then(|ep| Ok((source::frame_map(&ep, src.record_hz, &src.cameras, opts.resample).map_err(frames_err)?, ep)));
        let (map, ep) = match checked {
            Ok(v) => v,
            Err(e) if opts.skip_bad => {
                let problem = match e {
                    DatasetError::Frames { detail, .. } => detail,
                    DatasetError::Read { source, .. } => source.to_string(),
                    other => other.to_string(),
                };
                skipped.push(Skipped { path: src.path.clone(), problems: vec![problem] });
                progress(Progress::Skipped(&skipped[skipped.len() - 1]));
                continue;
            }
            Err(e) => return Err(e),
        };
        let label = match src.outcome {
            Outcome::Success => Label::Success,
            Outcome::Failure => Label::Failure,
            Outcome::Unlabelled => Label::Unlabelled,
        };
        let samples: Vec<&[f32]> = map.iter().map(|&i| ep.frames[i].tactile.as_slice()).collect();
        let t = targets::episode_targets(&samples, label, Params::PAPER).map_err(|e| frames_err(format!("tactile: {e}")))?;
        let task_index = match tasks.iter().position(|x| x == src.task()) {
            Some(i) => i,
            None => {
                tasks.push(src.task().to_owned());
                tasks.len() - 1
            }
        };
        let n = map.len();
        let mut c = Columns { images: vec![Vec::with_capacity(n); cameras.len()], ..Columns::default() };
        for (j, (&i, ft)) in map.iter().zip(&t.frames).enumerate() {
            let f = &ep.frames[i];
            c.state.extend(f.joints.iter().map(|&v| v as f32));
            c.action.extend(f.targets.iter().map(|&v| v as f32));
            c.tactile.extend_from_slice(&f.tactile);
            // JPEG at the camera's size: source::check_frames.
            for (k, img) in f.images.iter().enumerate() {
                c.images[k].push(img.data.clone());
            }
            c.timestamp.push((j as f64 / TARGET_HZ) as f32);
            c.y_risk.push(ft.y_risk as f32);
            c.y_value.push(ft.y_value as f32);
            c.rho.push(ft.rho as f32);
            c.b_tac.extend(ft.b_tac.iter().map(|&v| v as f32));
            c.m.push(ft.m as f32);
            c.window_inside.push(ft.window_inside as i64);
        }
        let first_index = rows.last().map_or(0, |r| r.placed.to);
        stats.episode(&c, episode_index as i64, task_index as i64, first_index).map_err(frames_err)?;
        let placed = data.episode(episode_index as i64, task_index as i64, c)?;
        let resampled = map.len() != ep.frames.len() || map.iter().enumerate().any(|(j, &i)| i != j);
        rows.push(EpisodeRow {
            episode_index: episode_index as i64,
            task: src.task().to_owned(),
            length: n as i64,
            placed,
            source: src.path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
            outcome: src.outcome.as_str().to_owned(),
            task_name: src.task_name.clone(),
            policy: src.policy.clone(),
            model_id: src.model_id.clone(),
            record_hz: src.record_hz,
            frames_recorded: ep.frames.len() as i64,
            resampled,
            tactile_quantile: t.quantile,
        });
        progress(Progress::Episode { index: i, of: sources.len(), row: &rows[episode_index] });
    }
    if rows.is_empty() {
        return Err(DatasetError::Refused(vec![format!(
            "every one of the {} episode(s) was left out (--skip-bad); nothing to convert",
            sources.len() + skipped.len()
        )]));
    }
    let data_files = data.finish()?;
    write::write_episodes(root, &rows)?;
    write::write_tasks(root, &tasks)?;
    stats.write(root)?;
    let total_frames = rows.iter().map(|r| r.length).sum();
    let info = info_json(&cameras, rows.len(), total_frames, tasks.len(), opts);
    let info_path = root.join("meta/info.json");
    let text = serde_json::to_string_pretty(&info).unwrap_or_default() + "\n";
    std::fs::write(&info_path, text).map_err(|source| DatasetError::Write { path: info_path, source })?;
    Ok(Summary {
        schema: SUMMARY_SCHEMA,
        output: root.to_owned(),
        fps: TARGET_HZ,
        total_episodes: rows.len(),
        total_frames,
        total_tasks: tasks.len(),
        cameras,
        data_files,
        episodes: rows,
        skipped_episodes: skipped.len(),
        skipped,
    })
}

/// Names of the 204 tactile channels: `ff_t00_x` ... `th_t16_z`.
pub fn tactile_names() -> Vec<String> {
    let mut out = Vec::with_capacity(204);
    for tip in ["ff", "mf", "rf", "th"] {
        for taxel in 0..17 {
            for axis in ["x", "y", "z"] {
                out.push(format!("{tip}_t{taxel:02}_{axis}"));
            }
        }
    }
    out
}

/// Names of the 138 values of `b_tac`.
pub fn b_tac_names() -> Vec<String> {
    let taxels: Vec<String> = ["ff", "mf", "rf", "th"].iter().flat_map(|tip| (0..17).map(move |k| format!("{tip}_t{k:02}"))).collect();
    let mut out: Vec<String> = taxels.iter().map(|t| format!("tau_end.{t}")).collect();
    out.extend(taxels.iter().map(|t| format!("tau_mean.{t}")));
    out.push("y_risk".to_owned());
    out.push("rho".to_owned());
    out
}

fn feature(dtype: &str, shape: &[usize], names: Value) -> Value {
    json!({ "dtype": dtype, "shape": shape, "names": names })
}

fn info_json(cameras: &[Camera], episodes: usize, frames: i64, tasks: usize, opts: &Options) -> Value {
    let mut features = serde_json::Map::new();
    let joint_names: Vec<&str> = Joint::ALL.iter().map(|j| j.name()).collect();
    let actuator_names: Vec<&str> = Actuator::ALL.iter().map(|a| a.name()).collect();
    features.insert("observation.state".into(), feature("float32", &[16], json!(joint_names)));
    features.insert("action".into(), feature("float32", &[13], json!(actuator_names)));
    features.insert("observation.tactile".into(), feature("float32", &[204], json!(tactile_names())));
    for c in cameras {
        let mut f = feature("image", &[c.height as usize, c.width as usize, 3], json!(["height", "width", "channel"]));
        f["info"] = json!({ "encoding": "jpeg, as recorded by tacsushi-executor (quality 80), HF datasets Image {bytes, path}" });
        features.insert(format!("observation.images.{}", c.name), f);
    }
    for (k, dtype) in
        [("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"), ("index", "int64"), ("task_index", "int64")]
    {
        features.insert(k.into(), feature(dtype, &[1], Value::Null));
    }
    for k in ["y_risk", "y_value", "rho"] {
        features.insert(k.into(), feature("float32", &[1], Value::Null));
    }
    features.insert("b_tac".into(), feature("float32", &[138], json!(b_tac_names())));
    features.insert("m".into(), feature("float32", &[1], Value::Null));
    features.insert("window_inside".into(), feature("int64", &[1], Value::Null));
    json!({
        "codebase_version": "v3.0",
        "robot_type": "shadow_dexterous_hand_lite",
        "total_episodes": episodes,
        "total_frames": frames,
        "total_tasks": tasks,
        "chunks_size": write::CHUNKS_SIZE,
        "data_files_size_in_mb": opts.file_size_mb,
        "video_files_size_in_mb": 200,
        "fps": TARGET_HZ as u64,
        "splits": { "train": format!("0:{episodes}") },
        "data_path": write::DATA_PATH,
        "video_path": Value::Null,
        "features": features,
        "tacsushi": {
            "format": SUMMARY_SCHEMA,
            "converter": concat!("tacsushi-dataset ", env!("CARGO_PKG_VERSION")),
            "source_format": record::EPISODE_FORMAT,
            "targets": {
                "reference": "docs/dataset-targets.md (TacSushi paper, Eq. 3-4)",
                "H_c": H_C,
                "alpha": ALPHA,
                "eps": EPS,
                "K": 68,
                "t": "t = frame_index + 1 (1-based), T = the episode's frames",
                "tau": "tau_s[k] = ||observation.tactile[3k..3k+3]||_2, u_s = max_k tau_s[k]",
                "y_risk": "clip(max_{s in S_t} u_s / (Q_alpha(u_1..u_T) + eps), 0, 1), S_t = {t+1, ..., t+H_c}",
                "rho": "min((t + H_c) / T, 1)",
                "y_value": "m * rho * (1 - y_risk)",
                "b_tac": "[tau_{t+H_c} (68); mean_{s in S_t} tau_s (68); y_risk; rho], 138 values",
                "quantile": QUANTILE_RULE,
                "window_past_end": WINDOW_RULE,
                "imitation_mask": "m = 1 on success, 0 on failure (consequence targets kept, actions not imitated); \
                     unlabelled episodes only with --allow-unlabelled: m = 0 and y_value = NaN",
                "precision": "computed in float64 from the float32 tactile values, stored as float32",
            },
            "rate": if opts.resample {
                "episodes not at 30 Hz or with missing frames resampled to 30 Hz: output frame j at t_0 + j/30 s takes the \
                 last recorded frame at or before it (zero-order hold, images included); meta/episodes tacsushi/resampled"
            } else {
                "every episode recorded at 30 Hz without a missing frame (others refused; --resample converts them)"
            },
            "images": "JPEG bytes in parquet (HF datasets Image), copied from the recording without re-encoding",
        }
    })
}
