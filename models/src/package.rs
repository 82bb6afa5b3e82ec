//! A model package on disk: the checked manifest, the tokenizer, the
//! preprocessing it implies, and the content hash. Loading a package touches
//! no ONNX Runtime; [`crate::pipeline`] opens the graphs.

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use crate::camera::{CameraPreprocess, ImageData};
use crate::error::{InputError, PackageError};
use crate::manifest::Manifest;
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
        let manifest_path = dir.join(MANIFEST_FILE);
        let text = read_to_string(&manifest_path)?;
        let manifest = Manifest::parse(&manifest_path, &text)?;
        let tokenizer_path = dir.join(&manifest.tokenizer.file);
        let graph_files =
            [&manifest.graphs.backbone.file, &manifest.graphs.tactile.file, &manifest.graphs.fusion.file, &manifest.graphs.head.file];
        let mut hasher = Sha256::new();
        for path in std::iter::once(manifest_path.clone())
            .chain(graph_files.iter().map(|f| dir.join(f)))
            .chain(std::iter::once(tokenizer_path.clone()))
        {
            let bytes = std::fs::read(&path).map_err(|source| PackageError::Io { path: path.clone(), source })?;
            hasher.update((bytes.len() as u64).to_le_bytes());
            hasher.update(&bytes);
        }
        let hash = hex::encode(hasher.finalize());
        let tokenizer = InstructionTokenizer::load(&tokenizer_path, &manifest.tokenizer)?;
        let cameras = manifest.cameras.iter().map(CameraPreprocess::new).collect();
        let tactile = TactileFeatures::new(&manifest.tactile);
        Ok(Self { dir, manifest, hash, tokenizer, cameras, tactile })
    }

    /// Directory the package was loaded from.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The checked manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Hex sha256 of the package contents (see `models/FORMAT.md`).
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
        let norm = &self.manifest.normalization;
        for (i, ((dst, q), (mean, std))) in
            out.joints.iter_mut().zip(obs.joints).zip(norm.joint_mean.iter().zip(&norm.joint_std)).enumerate()
        {
            if !q.is_finite() {
                return Err(InputError::new(format!("joint_positions[{i}]"), format!("{} ({}) is not finite", q, joints[i])));
            }
            *dst = (q - mean) / std;
        }
        for (i, cam) in self.cameras.iter().enumerate() {
            cam.process(obs.images[i], &format!("images[{i}]"), &mut out.images[i])?;
        }
        self.tactile.compute(obs.tactile.iter().copied(), &mut out.tactile);
        Ok(())
    }

    /// Allocating form of [`prepare_into`](Self::prepare_into).
    pub fn prepare(&self, obs: ObservationRef<'_>) -> Result<Prepared, InputError> {
        let mut out = self.empty_prepared();
        self.prepare_into(obs, &mut out)?;
        Ok(out)
    }

    /// Un-normalises a chunk in place: `action = a_norm * std + mean`, per column.
    pub fn denormalize_actions(&self, actions: &mut [f32]) {
        let norm = &self.manifest.normalization;
        let dim = self.manifest.chunk.action_dim;
        for row in actions.chunks_exact_mut(dim) {
            for ((a, mean), std) in row.iter_mut().zip(&norm.action_mean).zip(&norm.action_std) {
                *a = *a * std + mean;
            }
        }
    }
}

fn read_to_string(path: &Path) -> Result<String, PackageError> {
    std::fs::read_to_string(path).map_err(|source| PackageError::Io { path: path.to_owned(), source })
}
