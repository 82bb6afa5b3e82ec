//! A model package on disk: the checked manifest, the tokenizer, the
//! preprocessing it implies, and the content hash. Loading a package touches
//! no ONNX Runtime; [`crate::pipeline`] opens the graphs.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use crate::camera::{CameraPreprocess, ImageData};
use crate::error::{InputError, PackageError};
use crate::manifest::{self, Manifest};
use crate::tactile::TactileFeatures;
use crate::text::InstructionTokenizer;

/// File name of the manifest inside a package directory.
pub const MANIFEST_FILE: &str = "manifest.toml";

/// A loaded, checked model package.
#[derive(Debug)]
pub struct ModelPackage {
    dir: PathBuf,
    manifest: Manifest,
    hash: String,
    tokenizer: InstructionTokenizer,
    cameras: Vec<CameraPreprocess>,
    tactile: TactileFeatures,
    /// Per actuator, the joint indices of its `relative_to` reference (empty: absolute).
    relative: Vec<Vec<usize>>,
}

/// The model inputs of one observation, ready to batch.
#[derive(Debug, Clone, Default)]
pub struct Prepared {
    /// One planar `[3, H, W]` image per camera, in manifest order.
    pub images: Vec<Vec<f32>>,
    /// `[L]` token ids.
    pub tokens: Vec<i64>,
    /// `[J]` normalised joint positions.
    pub joints: Vec<f32>,
    /// `[3 * taxels]` tactile features.
    pub tactile: Vec<f32>,
}

/// One observation as the pipeline sees it, after the wire-level checks
/// (counts, finiteness, camera order) done by the caller.
#[derive(Debug, Clone, Copy)]
pub struct ObservationRef<'a> {
    /// The instruction, as text or already tokenized.
    pub instruction: Instruction<'a>,
    /// Joint positions, radians, manifest order.
    pub joints: &'a [f32],
    /// Raw tactile samples, oldest first, the last one current.
    pub tactile: &'a [&'a [f32]],
    /// One image per camera, manifest order.
    pub images: &'a [ImageData<'a>],
}

/// An instruction as a caller has it: text, or ids from this package's
/// tokenizer (a session tokenizes its instruction once, at open, instead of on
/// every chunk request).
#[derive(Debug, Clone, Copy)]
pub enum Instruction<'a> {
    /// Text, tokenized by [`ModelPackage::prepare`].
    Text(&'a str),
    /// `max_tokens` ids from [`crate::text::InstructionTokenizer::encode`].
    Tokens(&'a [i64]),
}

impl<'a> From<&'a str> for Instruction<'a> {
    fn from(text: &'a str) -> Self {
        Instruction::Text(text)
    }
}

impl ModelPackage {
    /// Reads and checks the package in `dir`.
    pub fn load(dir: impl AsRef<Path>) -> Result<Self, PackageError> {
        let dir = dir.as_ref().to_owned();
        match std::fs::metadata(&dir) {
            Ok(m) if m.is_dir() => {}
            Ok(_) => return Err(PackageError::MissingDir { path: dir, what: "is not a directory" }),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(PackageError::MissingDir { path: dir, what: "does not exist" });
            }
            // Permissions, a symlink loop: say what the OS said.
            Err(error) => return Err(PackageError::Io { path: dir, error }),
        }
        let manifest_path = dir.join(MANIFEST_FILE);
        let text = read_to_string(&manifest_path)?;
        let manifest = Manifest::parse(&manifest_path, &text)?;
        let files = package_files(&dir)?;
        let g = &manifest.graphs;
        for (section, name) in [
            ("graphs.backbone", &g.backbone.file),
            ("graphs.tactile", &g.tactile.file),
            ("graphs.fusion", &g.fusion.file),
            ("graphs.head", &g.head.file),
            ("tokenizer", &manifest.tokenizer.file),
        ] {
            // `Manifest::parse` has checked that the name is such a path.
            if !manifest::package_path(name).is_some_and(|rel| files.contains_key(&rel)) {
                let path = dir.join(name);
                let message = format!("no such regular file (named by [{section}] file in {MANIFEST_FILE})");
                return Err(PackageError::Io { path, error: std::io::Error::new(std::io::ErrorKind::NotFound, message) });
            }
        }
        let hash = content_hash(&files)?;
        let tokenizer_path = dir.join(&manifest.tokenizer.file);
        let tokenizer = InstructionTokenizer::load(&tokenizer_path, &manifest.tokenizer)?;
        let cameras = manifest.cameras.iter().map(CameraPreprocess::new).collect();
        let tactile = TactileFeatures::new(&manifest.tactile);
        // `Manifest::parse` has checked that every name is a joint.
        let joint_index = |name: &String| manifest.robot.joint_names.iter().position(|j| j == name);
        let relative = manifest.robot.actuators.iter().map(|a| a.relative_to.iter().filter_map(joint_index).collect()).collect();
        Ok(Self { dir, manifest, hash, tokenizer, cameras, tactile, relative })
    }

    /// Directory the package was loaded from.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The checked manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Hex sha256 of every file in the package directory but dotfiles (see "Content hash" in `models/FORMAT.md`).
    pub fn hash(&self) -> &str {
        &self.hash
    }

    /// Camera preprocessing, manifest order.
    pub fn cameras(&self) -> &[CameraPreprocess] {
        &self.cameras
    }

    /// Tactile feature definition.
    pub fn tactile(&self) -> &TactileFeatures {
        &self.tactile
    }

    /// The instruction tokenizer.
    pub fn tokenizer(&self) -> &InstructionTokenizer {
        &self.tokenizer
    }

    /// Path of a file named in the manifest.
    pub fn file(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// An empty [`Prepared`] with every buffer at its final size.
    pub fn empty_prepared(&self) -> Prepared {
        Prepared {
            images: self.cameras.iter().map(|c| vec![0.0; c.output_len()]).collect(),
            tokens: vec![self.manifest.tokenizer.pad_id; self.tokenizer.max_tokens()],
            joints: vec![0.0; self.manifest.robot.joint_names.len()],
            tactile: vec![0.0; self.tactile.len()],
        }
    }

    /// Preprocesses one observation into `out` (from [`empty_prepared`](Self::empty_prepared)).
    /// Field names in errors are those of the wire `Observation`.
    pub fn prepare_into(&self, obs: ObservationRef<'_>, out: &mut Prepared) -> Result<(), InputError> {
        let joints = &self.manifest.robot.joint_names;
        if obs.joints.len() != joints.len() {
            return Err(InputError::new(
                "joint_positions",
                format!("expected {} values ({}), got {}", joints.len(), joints.join(", "), obs.joints.len()),
            ));
        }
        if obs.images.len() != self.cameras.len() {
            return Err(InputError::new(
                "images",
                format!("expected {} image(s), one per camera, got {}", self.cameras.len(), obs.images.len()),
            ));
        }
        if obs.tactile.is_empty() {
            return Err(InputError::new("tactile", "at least one tactile sample is required"));
        }
        match obs.instruction {
            Instruction::Text(text) => self.tokenizer.encode_into(text, "instruction", &mut out.tokens)?,
            Instruction::Tokens(ids) if ids.len() == out.tokens.len() => out.tokens.copy_from_slice(ids),
            Instruction::Tokens(ids) => {
                return Err(InputError::new("instruction", format!("expected {} token ids, got {}", out.tokens.len(), ids.len())));
            }
        }
        for (i, (dst, &q)) in out.joints.iter_mut().zip(obs.joints).enumerate() {
            *dst = self.normalize_joint(i, q)?;
        }
        for (i, cam) in self.cameras.iter().enumerate() {
            cam.process(obs.images[i], &format!("images[{i}]"), &mut out.images[i])?;
        }
        self.tactile.compute(obs.tactile.iter().copied(), &mut out.tactile);
        if out.tactile.iter().any(|v| !v.is_finite()) {
            return Err(InputError::new("tactile", "values so large that the taxel magnitudes overflow; check the sensor's units"));
        }
        Ok(())
    }

    /// Checks that every joint reading can be normalised, as
    /// [`prepare_into`](Self::prepare_into) would: a client that keeps state
    /// (a session) checks each reading when it arrives, so that an absurd one is
    /// blamed on the message that carried it. Errors name `joint_positions[i]`;
    /// the caller checks the length.
    pub fn check_joints(&self, joints: &[f32]) -> Result<(), InputError> {
        joints.iter().enumerate().try_for_each(|(i, &q)| self.normalize_joint(i, q).map(drop))
    }

    /// `(q - mean) / std` for joint `i`, refusing a reading that is not finite
    /// or that overflows: a finite but absurd reading (a glitching sensor's
    /// 1e38) is the input's fault, not the model's.
    fn normalize_joint(&self, i: usize, q: f32) -> Result<f32, InputError> {
        let norm = &self.manifest.normalization;
        let name = self.manifest.robot.joint_names.get(i).map_or("?", String::as_str);
        if !q.is_finite() {
            return Err(InputError::new(format!("joint_positions[{i}]"), format!("{q} ({name}) is not finite")));
        }
        let (Some(mean), Some(std)) = (norm.joint_mean.get(i), norm.joint_std.get(i)) else {
            return Err(InputError::new(format!("joint_positions[{i}]"), "more values than joints"));
        };
        let v = (q - mean) / std;
        if !v.is_finite() {
            return Err(InputError::new(format!("joint_positions[{i}]"), format!("{q} ({name}) is out of any plausible range")));
        }
        Ok(v)
    }

    /// Allocating form of [`prepare_into`](Self::prepare_into).
    pub fn prepare(&self, obs: ObservationRef<'_>) -> Result<Prepared, InputError> {
        let mut out = self.empty_prepared();
        self.prepare_into(obs, &mut out)?;
        Ok(out)
    }

    /// Un-normalises the chunks of a batch in place: `action = a_norm * std + mean`,
    /// per column, plus, for an actuator with `relative_to`, the sum of those joints'
    /// positions in its observation. `joints` holds the batch's normalised joints
    /// (`[B, J]`, as [`Prepared::joints`]); `actions` is `[B, horizon, action_dim]`.
    /// With relative actuators, `joints` must hold exactly `B` observations' joints:
    /// an offset never goes out as an absolute target.
    pub fn denormalize_actions(&self, actions: &mut [f32], joints: &[f32]) -> Result<(), InputError> {
        let norm = &self.manifest.normalization;
        let dim = self.manifest.chunk.action_dim;
        let per_obs = self.manifest.chunk.horizon * dim;
        let n_joints = self.manifest.robot.joint_names.len();
        let relative = self.has_relative_actions();
        let batch = actions.len() / per_obs.max(1);
        if actions.len() % per_obs.max(1) != 0 {
            return Err(InputError::new("actions", format!("{} values are not whole chunks of {per_obs}", actions.len())));
        }
        if relative && joints.len() != batch * n_joints {
            return Err(InputError::new(
                "joint_positions",
                format!("relative actions need {n_joints} joint positions for each of the {batch} chunk(s), got {}", joints.len()),
            ));
        }
        // One buffer for the batch; empty (no allocation) when every actuator is absolute.
        let mut reference = vec![0.0f32; if relative { dim } else { 0 }];
        for (b, chunk) in actions.chunks_exact_mut(per_obs).enumerate() {
            if relative {
                let q = &joints[b * n_joints..(b + 1) * n_joints];
                let raw = |j: usize| q[j] * norm.joint_std[j] + norm.joint_mean[j];
                for (r, idx) in reference.iter_mut().zip(&self.relative) {
                    *r = idx.iter().map(|&j| raw(j)).sum();
                }
            }
            for row in chunk.chunks_exact_mut(dim) {
                for (k, ((a, mean), std)) in row.iter_mut().zip(&norm.action_mean).zip(&norm.action_std).enumerate() {
                    *a = *a * std + mean + reference.get(k).copied().unwrap_or(0.0);
                }
            }
        }
        Ok(())
    }

    /// Whether any actuator's actions are offsets from joint positions (`relative_to`).
    pub fn has_relative_actions(&self) -> bool {
        self.relative.iter().any(|r| !r.is_empty())
    }
}

/// Deepest directory nesting [`package_files`] follows (a guard against symlink loops).
const MAX_DEPTH: usize = 16;

/// Every regular file under `dir`, by `/`-separated relative path (sorted), following
/// symbolic links; names starting with `.` (files and directories) are skipped.
fn package_files(dir: &Path) -> Result<BTreeMap<String, PathBuf>, PackageError> {
    let io = |path: &Path| {
        let path = path.to_owned();
        move |error| PackageError::Io { path, error }
    };
    let refuse = |path: PathBuf, message: &str| PackageError::Io {
        path,
        error: std::io::Error::new(std::io::ErrorKind::InvalidData, format!("{message} (see \"Content hash\" in models/FORMAT.md)")),
    };
    let mut files = BTreeMap::new();
    let mut pending = vec![(dir.to_owned(), String::new(), 0)];
    while let Some((path, prefix, depth)) = pending.pop() {
        for entry in std::fs::read_dir(&path).map_err(io(&path))? {
            let child = entry.map_err(io(&path))?.path();
            let Some(name) = child.file_name().and_then(|n| n.to_str()) else {
                return Err(refuse(child, "file name is not UTF-8, which the content hash needs"));
            };
            if name.starts_with('.') {
                continue;
            }
            let rel = format!("{prefix}{name}");
            let meta = std::fs::metadata(&child).map_err(io(&child))?;
            if meta.is_dir() {
                if depth == MAX_DEPTH {
                    return Err(refuse(child, "directories nested too deep (a symbolic link loop?)"));
                }
                pending.push((child, format!("{rel}/"), depth + 1));
            } else if meta.is_file() {
                files.insert(rel, child);
            } else {
                return Err(refuse(child, "neither a regular file nor a directory"));
            }
        }
    }
    Ok(files)
}

/// Hex sha256 over `files` in order: for each, the relative path's length (u64
/// little-endian) and UTF-8 bytes, then the content's length and bytes.
fn content_hash(files: &BTreeMap<String, PathBuf>) -> Result<String, PackageError> {
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    for (rel, path) in files {
        let io = |error| PackageError::Io { path: path.clone(), error };
        let mut file = std::fs::File::open(path).map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        hasher.update((rel.len() as u64).to_le_bytes());
        hasher.update(rel.as_bytes());
        hasher.update(len.to_le_bytes());
        let mut read = 0u64;
        loop {
            let n = match file.read(&mut buf) {
                Ok(0) => break,
                Ok(n) => n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(io(e)),
            };
            hasher.update(&buf[..n]);
            read += n as u64;
        }
        if read != len {
            return Err(io(std::io::Error::other(format!("changed while being hashed ({len} bytes, then {read})"))));
        }
    }
    Ok(hex::encode(hasher.finalize()))
}

fn read_to_string(path: &Path) -> Result<String, PackageError> {
    std::fs::read_to_string(path).map_err(|error| PackageError::Io { path: path.to_owned(), error })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hash_of(dir: &Path) -> String {
        content_hash(&package_files(dir).unwrap()).unwrap()
    }

    fn write(dir: &Path, rel: &str, bytes: &[u8]) {
        let path = dir.join(rel);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, bytes).unwrap();
    }

    #[test]
    fn the_hash_covers_every_file_and_its_path_but_not_dotfiles() {
        let files: [(&str, &[u8]); 4] =
            [("manifest.toml", b"m"), ("backbone.onnx", b"graph"), ("backbone.onnx.data", b"weights"), ("weights/w1.bin", b"more")];
        // Same files written in opposite orders: the listing order does not matter.
        let a = tempfile::tempdir().unwrap();
        let b = tempfile::tempdir().unwrap();
        for (rel, bytes) in files {
            write(a.path(), rel, bytes);
        }
        for (rel, bytes) in files.iter().rev() {
            write(b.path(), rel, bytes);
        }
        let base = hash_of(a.path());
        assert_eq!(base, hash_of(b.path()));
        // Dotfiles and dot-directories are skipped.
        write(b.path(), ".generator-args", b"--size tiny");
        write(b.path(), ".cache/x", b"x");
        assert_eq!(base, hash_of(b.path()));
        // One byte of an external-data file, in the top directory or below it.
        write(b.path(), "backbone.onnx.data", b"weightz");
        assert_ne!(base, hash_of(b.path()));
        write(b.path(), "backbone.onnx.data", b"weights");
        write(b.path(), "weights/w1.bin", b"mora");
        assert_ne!(base, hash_of(b.path()));
        write(b.path(), "weights/w1.bin", b"more");
        assert_eq!(base, hash_of(b.path()));
        // A renamed file, or bytes moved from one file to the next, is another package.
        std::fs::rename(b.path().join("weights/w1.bin"), b.path().join("weights/w2.bin")).unwrap();
        assert_ne!(base, hash_of(b.path()));
        std::fs::rename(b.path().join("weights/w2.bin"), b.path().join("weights/w1.bin")).unwrap();
        write(b.path(), "backbone.onnx", b"graphw");
        write(b.path(), "backbone.onnx.data", b"eights");
        assert_ne!(base, hash_of(b.path()));
        // A new file is part of the package too.
        write(a.path(), "README.md", b"notes");
        assert_ne!(base, hash_of(a.path()));
    }
}
