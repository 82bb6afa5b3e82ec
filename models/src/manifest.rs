//! `manifest.toml`: the schema of a model package (see `models/FORMAT.md`) and the
//! checks that need no ONNX Runtime. Checks against the graphs live in
//! [`crate::graphs`].

use std::path::{Component, Path};

use serde::Deserialize;

use crate::error::PackageError;

/// The only manifest format this build reads.
pub const FORMAT_VERSION: u32 = 1;

/// A parsed `manifest.toml`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format_version: u32,
    pub model: ModelSection,
    pub chunk: ChunkSection,
    pub robot: RobotSection,
    pub normalization: Normalization,
    pub cameras: Vec<CameraSection>,
    pub tokenizer: TokenizerSection,
    pub tactile: TactileSection,
    pub graphs: Graphs,
}

/// `[model]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    pub id: String,
    pub fusion: Fusion,
}

/// How h_v and h_tau are combined (the paper's gate, or the concatenation ablation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Fusion {
    Gate,
    Concat,
}

impl Fusion {
    /// The manifest spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Fusion::Gate => "gate",
            Fusion::Concat => "concat",
        }
    }
}

/// `[chunk]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChunkSection {
    pub horizon: usize,
    pub action_dim: usize,
    pub step_period_s: f64,
    pub default_exec_steps: usize,
}

/// `[robot]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotSection {
    pub joint_names: Vec<String>,
    pub actuators: Vec<ActuatorSection>,
}

/// One `[[robot.actuators]]` entry.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActuatorSection {
    pub name: String,
    pub lower: f64,
    pub upper: f64,
    /// Joints (names from `robot.joint_names`) whose positions at the observation,
    /// summed, are this actuator's reference: the head's un-normalised value is an
    /// offset from it (a relative action). Empty (the default): absolute targets.
    #[serde(default)]
    pub relative_to: Vec<String>,
}

/// `[normalization]`: `x_norm = (x - mean) / std`, `action = a_norm * std + mean`
/// (plus the observed joints' sum for an actuator with `relative_to`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalization {
    pub joint_mean: Vec<f32>,
    pub joint_std: Vec<f32>,
    pub action_mean: Vec<f32>,
    pub action_std: Vec<f32>,
}

/// One `[[cameras]]` entry.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSection {
    pub name: String,
    pub height: u32,
    pub width: u32,
    /// Backbone input tensor fed by this camera.
    pub input: String,
    /// `[height, width]` the backbone sees.
    pub resize: [u32; 2],
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

/// `[tokenizer]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TokenizerSection {
    pub file: String,
    /// L, the backbone's token length.
    pub max_tokens: usize,
    pub pad_id: i64,
    pub max_instruction_bytes: usize,
    /// Run the tokenizer file's post-processor (BERT's `[CLS]`/`[SEP]`, CLIP's and
    /// T5's BOS/EOS), as Hugging Face does by default. Default `true`.
    #[serde(default = "yes")]
    pub add_special_tokens: bool,
    /// Cut an instruction longer than `max_tokens` to fit (special tokens kept)
    /// instead of refusing it. Default `false`.
    #[serde(default)]
    pub truncate: bool,
}

fn yes() -> bool {
    true
}

/// `[tactile]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TactileSection {
    pub tips: Vec<String>,
    pub taxels_per_tip: usize,
    pub axes: usize,
    pub window: usize,
    pub scale: f32,
    #[serde(default)]
    pub baseline: Option<Vec<f32>>,
    /// Rate of the samples in the window (the training logs' rate), Hz. `None`
    /// (not declared): the window is the last `window` samples as sent.
    #[serde(default)]
    pub sample_rate_hz: Option<f64>,
}

impl TactileSection {
    /// Raw channels per sample.
    pub fn channels(&self) -> usize {
        self.tips.len() * self.taxels_per_tip * self.axes
    }

    /// Taxels per sample.
    pub fn taxels(&self) -> usize {
        self.tips.len() * self.taxels_per_tip
    }
}

/// `[graphs]`: the four ONNX files and their tensor names.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Graphs {
    pub backbone: BackboneGraph,
    pub tactile: TactileGraph,
    pub fusion: FusionGraph,
    pub head: HeadGraph,
}

/// `[graphs.backbone]`; camera inputs are named in `[[cameras]]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BackboneGraph {
    pub file: String,
    pub tokens: String,
    pub joints: String,
    pub output: String,
}

/// `[graphs.tactile]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TactileGraph {
    pub file: String,
    pub input: String,
    pub output: String,
}

/// `[graphs.fusion]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FusionGraph {
    pub file: String,
    pub visual: String,
    pub tactile: String,
    pub output: String,
}

/// `[graphs.head]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeadGraph {
    pub file: String,
    pub input: String,
    pub output: String,
}

impl Manifest {
    /// Parses `text` (read from `path`, used in messages) and checks it.
    pub fn parse(path: &Path, text: &str) -> Result<Self, PackageError> {
        let manifest: Manifest = toml::from_str(text)
            .map_err(|e| PackageError::Manifest { path: path.to_owned(), message: e.to_string().trim_end().replace('\n', " ") })?;
        manifest.check(path)?;
        Ok(manifest)
    }

    /// Semantic checks: counts, ranges, positivity, uniqueness.
    fn check(&self, path: &Path) -> Result<(), PackageError> {
        let bad = |section: &str, message: String| PackageError::Invalid { path: path.to_owned(), section: section.to_owned(), message };
        if self.format_version != FORMAT_VERSION {
            return Err(bad("format_version", format!("is {}, this server reads format {FORMAT_VERSION}", self.format_version)));
        }
        if self.model.id.trim().is_empty() {
            return Err(bad("model", "id is empty".into()));
        }
        let c = &self.chunk;
        if c.horizon == 0 || c.action_dim == 0 {
            return Err(bad("chunk", "horizon and action_dim must be positive".into()));
        }
        if !(c.step_period_s.is_finite() && c.step_period_s > 0.0) {
            return Err(bad("chunk", format!("step_period_s must be a positive number, got {}", c.step_period_s)));
        }
        if c.default_exec_steps == 0 || c.default_exec_steps > c.horizon {
            return Err(bad("chunk", format!("default_exec_steps must be in 1..={}, got {}", c.horizon, c.default_exec_steps)));
        }
        let r = &self.robot;
        if r.actuators.len() != c.action_dim {
            return Err(bad("robot", format!("{} actuators declared but chunk.action_dim is {}", r.actuators.len(), c.action_dim)));
        }
        unique(r.joint_names.iter().map(String::as_str)).map_err(|n| bad("robot", format!("joint '{n}' listed twice")))?;
        unique(r.actuators.iter().map(|a| a.name.as_str())).map_err(|n| bad("robot.actuators", format!("actuator '{n}' listed twice")))?;
        for a in &r.actuators {
            if !(a.lower.is_finite() && a.upper.is_finite() && a.lower < a.upper) {
                return Err(bad(
                    "robot.actuators",
                    format!("'{}' limits must be finite with lower < upper, got [{}, {}]", a.name, a.lower, a.upper),
                ));
            }
        }
        for a in &r.actuators {
            unique(a.relative_to.iter().map(String::as_str))
                .map_err(|n| bad("robot.actuators", format!("'{}': relative_to lists joint '{n}' twice", a.name)))?;
            if let Some(j) = a.relative_to.iter().find(|j| !r.joint_names.contains(j)) {
                return Err(bad(
                    "robot.actuators",
                    format!("'{}': relative_to names joint '{j}', which is not in robot.joint_names", a.name),
                ));
            }
        }
        let n = &self.normalization;
        let joints = r.joint_names.len();
        for (name, v, len, positive) in [
            ("joint_mean", &n.joint_mean, joints, false),
            ("joint_std", &n.joint_std, joints, true),
            ("action_mean", &n.action_mean, c.action_dim, false),
            ("action_std", &n.action_std, c.action_dim, true),
        ] {
            if v.len() != len {
                return Err(bad("normalization", format!("{name} has {} values, expected {len}", v.len())));
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite() || (positive && *x <= 0.0)) {
                let want = if positive { "a positive finite number" } else { "finite" };
                return Err(bad("normalization", format!("{name}[{i}] = {} must be {want}", v[i])));
            }
        }
        if self.cameras.is_empty() {
            return Err(bad("cameras", "at least one camera is required".into()));
        }
        unique(self.cameras.iter().map(|c| c.name.as_str())).map_err(|n| bad("cameras", format!("camera '{n}' listed twice")))?;
        for cam in &self.cameras {
            if cam.height == 0 || cam.width == 0 || cam.resize[0] == 0 || cam.resize[1] == 0 {
                return Err(bad("cameras", format!("'{}': sizes must be positive", cam.name)));
            }
            if cam.std.iter().any(|s| !(s.is_finite() && *s > 0.0)) || cam.mean.iter().any(|m| !m.is_finite()) {
                return Err(bad("cameras", format!("'{}': mean must be finite and std positive", cam.name)));
            }
        }
        let t = &self.tokenizer;
        if t.max_tokens == 0 || t.max_instruction_bytes == 0 {
            return Err(bad("tokenizer", "max_tokens and max_instruction_bytes must be positive".into()));
        }
        let g = &self.graphs;
        for (section, name) in [
            ("tokenizer", &t.file),
            ("graphs.backbone", &g.backbone.file),
            ("graphs.tactile", &g.tactile.file),
            ("graphs.fusion", &g.fusion.file),
            ("graphs.head", &g.head.file),
        ] {
            if package_path(name).is_none() {
                return Err(bad(
                    section,
                    format!(
                        "file '{name}' must be a relative path inside the package directory, with no '..' and no name starting \
                         with '.' (the content hash covers only such files)"
                    ),
                ));
            }
        }
        // Each input of a graph is fed by name, so two entries naming the same tensor
        // would only fail later, inside ONNX Runtime.
        let mut backbone: Vec<(&str, String, &str)> = self
            .cameras
            .iter()
            .enumerate()
            .map(|(i, cam)| ("cameras", format!("cameras[{i}].input (camera '{}')", cam.name), cam.input.as_str()))
            .collect();
        backbone.push(("graphs.backbone", "graphs.backbone.tokens".into(), &g.backbone.tokens));
        backbone.push(("graphs.backbone", "graphs.backbone.joints".into(), &g.backbone.joints));
        let fusion = [
            ("graphs.fusion", "graphs.fusion.visual".to_owned(), g.fusion.visual.as_str()),
            ("graphs.fusion", "graphs.fusion.tactile".to_owned(), g.fusion.tactile.as_str()),
        ];
        for (graph, inputs) in [("backbone", &backbone[..]), ("fusion", &fusion[..])] {
            for (j, (section, second, name)) in inputs.iter().enumerate() {
                if let Some((_, first, _)) = inputs[..j].iter().find(|(_, _, n)| n == name) {
                    return Err(bad(
                        section,
                        format!("{graph} input '{name}' is named twice, by {first} and by {second}; each input needs its own tensor name"),
                    ));
                }
            }
        }
        let tac = &self.tactile;
        if tac.tips.is_empty() || tac.taxels_per_tip == 0 || tac.axes == 0 || tac.window == 0 {
            return Err(bad("tactile", "tips, taxels_per_tip, axes and window must be positive".into()));
        }
        if !(tac.scale.is_finite() && tac.scale > 0.0) {
            return Err(bad("tactile", format!("scale must be positive, got {}", tac.scale)));
        }
        if let Some(b) = &tac.baseline {
            if b.len() != tac.channels() {
                return Err(bad("tactile", format!("baseline has {} values, expected {} channels", b.len(), tac.channels())));
            }
            if let Some(i) = b.iter().position(|x| !x.is_finite()) {
                return Err(bad("tactile", format!("baseline[{i}] is not finite")));
            }
        }
        if let Some(rate) = tac.sample_rate_hz
            && !(rate.is_finite() && rate > 0.0)
        {
            return Err(bad(
                "tactile",
                format!("sample_rate_hz must be a positive number of Hz (the rate of the training logs), got {rate}"),
            ));
        }
        Ok(())
    }
}

/// `name`, a file named by the manifest, as a `/`-separated path relative to the
/// package directory; `None` when it is absolute, climbs out with `..`, or passes
/// through a name starting with `.` (which the content hash skips).
pub(crate) fn package_path(name: &str) -> Option<String> {
    let mut parts = Vec::new();
    for component in Path::new(name).components() {
        match component {
            Component::CurDir => {}
            Component::Normal(part) => {
                let part = part.to_str()?;
                if part.starts_with('.') {
                    return None;
                }
                parts.push(part);
            }
            Component::ParentDir | Component::RootDir | Component::Prefix(_) => return None,
        }
    }
    (!parts.is_empty()).then(|| parts.join("/"))
}

/// Returns the first name that appears twice.
fn unique<'a>(names: impl Iterator<Item = &'a str>) -> Result<(), &'a str> {
    let mut seen = std::collections::HashSet::new();
    for n in names {
        if !seen.insert(n) {
            return Err(n);
        }
    }
    Ok(())
}
