//! Synthetic observations shaped by a [`ModelSpec`], for the bench, the
//! integration tests and the demo.
//!
//! Every value is a pure function of `(seed, step_index)`: the same generator
//! gives the same bytes for the same step no matter how many calls came
//! before, and two generators with the same spec and seed agree. The random
//! numbers come from a small built-in SplitMix64 generator, so the output does
//! not change with a dependency's version.
//!
//! What is generated:
//!
//! * **Joints**: one value per `spec.joint_names`, moving slowly within the
//!   joint's range (the matching actuator's limits when a joint shares an
//!   actuator's name, the Shadow Hand Lite's ranges for the coupled J1/J2
//!   joints, else 0..1 rad), with J1 <= J2 as the Lite's tendon enforces.
//! * **Tactile**: `channels` raw counts per sample in the signed 12-bit range
//!   (-2048..=2047): a per-channel resting offset, a few counts of noise, and
//!   occasional contact episodes on a fingertip (mostly along the normal axis).
//! * **Images**: one per camera at the spec's height x width, a smooth
//!   gradient with a moving disc and a little noise, as raw RGB8, JPEG or PNG.
//! * **Instruction**: one of a few sushi tasks chosen by the seed, cut to
//!   `max_instruction_bytes`.
//!
//! Timestamps are virtual (`step_index` times a period); a caller driving a
//! real loop may overwrite `timestamp_ns` with its monotonic clock. Sensor
//! samples are one per step at 100 Hz by default ([`PayloadGenerator::with_sample_period`]);
//! a Predict observation for a spec with a tactile sample rate takes its
//! window from that stream at the model's rate, as a Session would.

use std::f64::consts::{FRAC_PI_2, FRAC_PI_3, PI, TAU};
use std::sync::Arc;
use std::time::Duration;

use image::codecs::jpeg::JpegEncoder;
use image::codecs::png::PngEncoder;
use image::{ExtendedColorType, ImageEncoder};
use rand_core::{Rng, SeedableRng};
use tacsushi_proto::tactile::window_indices;
use tacsushi_proto::v1::{
    Actuator, Camera, ChunkRequest, FusionKind, Image, ImageEncoding, ModelSpec, Observation, SensorSample, SessionOpen, TactileLayout,
};

/// How generated images are encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ImageFormat {
    /// Interleaved RGB8, `height * width * 3` bytes.
    #[default]
    Raw,
    /// A baseline JPEG file.
    Jpeg,
    /// A PNG file.
    Png,
}

/// Instructions in the spirit of the paper's tasks.
const INSTRUCTIONS: &[&str] =
    &["shape the rice into a ball", "wrap the seaweed around the rice", "place the surf clam on the rice", "press the rice ball gently"];

/// Signed 12-bit raw count range of the STF Hall sensors.
const RAW_MIN: f32 = -2048.0;
const RAW_MAX: f32 = 2047.0;
/// Samples per contact block (at 100 Hz, 0.64 s).
const CONTACT_BLOCK: u64 = 64;

// Stream tags that keep independent quantities decorrelated.
const TAG_JOINT_PHASE: u64 = 1;
const TAG_JOINT_NOISE: u64 = 2;
const TAG_TACTILE_OFFSET: u64 = 3;
const TAG_TACTILE_NOISE: u64 = 4;
const TAG_CONTACT: u64 = 5;
const TAG_TAXEL_WEIGHT: u64 = 6;
const TAG_IMAGE: u64 = 7;
const TAG_INSTRUCTION: u64 = 8;

/// Deterministic synthetic payloads for one spec and seed.
#[derive(Debug, Clone)]
pub struct PayloadGenerator {
    spec: Arc<ModelSpec>,
    seed: u64,
    format: ImageFormat,
    jpeg_quality: u8,
    instruction: String,
    sample_period_ns: u64,
    /// Per joint: (lower, upper, phase, index of the J2 partner for a J1 joint).
    joints: Vec<JointModel>,
    /// Resting offset per tactile channel.
    tactile_offsets: Vec<f32>,
    /// Contact sensitivity per (tip, taxel), in 0.2..1.
    taxel_weights: Vec<f32>,
}

#[derive(Debug, Clone)]
struct JointModel {
    lower: f64,
    upper: f64,
    phase: f64,
    period: f64,
    j2_partner: Option<usize>,
}

impl PayloadGenerator {
    /// A generator for `spec` (usually from `GetSpec`) and `seed`. Raw RGB8
    /// images by default.
    pub fn new(spec: impl Into<Arc<ModelSpec>>, seed: u64) -> Self {
        let spec: Arc<ModelSpec> = spec.into();
        let joints = joint_models(&spec, seed);
        let (channels, tips, taxels) = tactile_dims(&spec);
        let mut rng = SplitMix64::keyed(seed, TAG_TACTILE_OFFSET, 0);
        let tactile_offsets = (0..channels).map(|_| (rng.uniform(-200.0, 200.0)).round() as f32).collect();
        let mut rng = SplitMix64::keyed(seed, TAG_TAXEL_WEIGHT, 0);
        let taxel_weights = (0..tips * taxels).map(|_| rng.uniform(0.2, 1.0) as f32).collect();
        let instruction = truncate_utf8(
            INSTRUCTIONS[(SplitMix64::keyed(seed, TAG_INSTRUCTION, 0).next_u64() % INSTRUCTIONS.len() as u64) as usize],
            spec.max_instruction_bytes as usize,
        );
        PayloadGenerator {
            spec,
            seed,
            format: ImageFormat::Raw,
            jpeg_quality: 85,
            instruction,
            sample_period_ns: 10_000_000,
            joints,
            tactile_offsets,
            taxel_weights,
        }
    }

    /// Encode images as `format`.
    #[must_use]
    pub fn with_image_format(mut self, format: ImageFormat) -> Self {
        self.format = format;
        self
    }

    /// JPEG quality, 1..=100 (default 85).
    #[must_use]
    pub fn with_jpeg_quality(mut self, quality: u8) -> Self {
        self.jpeg_quality = quality.clamp(1, 100);
        self
    }

    /// Use this instruction instead of the seeded one (not truncated, so an
    /// over-long one can be used to test the server's check).
    #[must_use]
    pub fn with_instruction(mut self, instruction: impl Into<String>) -> Self {
        self.instruction = instruction.into();
        self
    }

    /// Period of sensor samples for their virtual timestamps (default 10 ms, a
    /// 100 Hz sensor).
    #[must_use]
    pub fn with_sample_period(mut self, period: Duration) -> Self {
        self.sample_period_ns = u64::try_from(period.as_nanos()).unwrap_or(u64::MAX);
        self
    }

    /// The spec this generator shapes payloads for.
    pub fn spec(&self) -> &Arc<ModelSpec> {
        &self.spec
    }

    /// The seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The image encoding in use.
    pub fn image_format(&self) -> ImageFormat {
        self.format
    }

    /// The instruction text.
    pub fn instruction(&self) -> &str {
        &self.instruction
    }

    /// Actuator names in the spec's order (what a `SessionOpen` must declare).
    pub fn actuator_names(&self) -> Vec<String> {
        self.spec.actuators.iter().map(|a| a.name.clone()).collect()
    }

    /// A `SessionOpen` with this generator's instruction and the spec's actuator order.
    pub fn session_open(&self) -> SessionOpen {
        SessionOpen { instruction: self.instruction.clone(), actuator_names: self.actuator_names(), ..Default::default() }
    }

    /// Joint positions (radians, spec `joint_names` order) at `step_index`.
    pub fn joint_positions(&self, step_index: u64) -> Vec<f32> {
        let mut noise = SplitMix64::keyed(self.seed, TAG_JOINT_NOISE, step_index);
        let t = step_index as f64;
        let mut q: Vec<f64> = self
            .joints
            .iter()
            .map(|j| {
                let span = j.upper - j.lower;
                let s = 0.5 + 0.35 * (TAU * t / j.period + j.phase).sin();
                (j.lower + span * s + noise.uniform(-0.003, 0.003)).clamp(j.lower, j.upper)
            })
            .collect();
        for (i, j) in self.joints.iter().enumerate() {
            if let Some(p) = j.j2_partner {
                q[i] = q[i].min(q[p]).max(j.lower);
            }
        }
        q.into_iter().map(|v| v as f32).collect()
    }

    /// One raw tactile sample (`channels` values) at `step_index`.
    pub fn tactile_sample(&self, step_index: u64) -> Vec<f32> {
        let (channels, tips, taxels) = tactile_dims(&self.spec);
        // Derived from `channels` so indexing stays in bounds for any spec.
        let axes = channels.checked_div(tips * taxels).unwrap_or(0);
        let mut noise = SplitMix64::keyed(self.seed, TAG_TACTILE_NOISE, step_index);
        let mut out: Vec<f32> =
            self.tactile_offsets.iter().map(|&o| o + (noise.uniform(-3.0, 3.0) + noise.uniform(-3.0, 3.0)).round() as f32).collect();
        for tip in 0..tips {
            let press = self.contact_level(tip as u64, step_index);
            if press <= 0.0 {
                continue;
            }
            for taxel in 0..taxels {
                let w = self.taxel_weights[tip * taxels + taxel];
                for axis in 0..axes {
                    // Normal force on the last axis, smaller shear on the others.
                    let gain = if axis + 1 == axes { 1.0 } else { 0.15 * if axis % 2 == 0 { 1.0 } else { -1.0 } };
                    let ch = (tip * taxels + taxel) * axes + axis;
                    out[ch] += (press * w * gain).round();
                }
            }
        }
        for v in &mut out {
            *v = v.clamp(RAW_MIN, RAW_MAX);
        }
        out
    }

    /// Contact intensity (raw counts at full taxel weight) of `tip` at `step_index`.
    fn contact_level(&self, tip: u64, step_index: u64) -> f32 {
        // Blocks are staggered per tip so tips do not touch in lockstep.
        let shifted = step_index + tip * (CONTACT_BLOCK / 4);
        let block = shifted / CONTACT_BLOCK;
        let mut rng = SplitMix64::keyed(self.seed, TAG_CONTACT, (block << 8) | tip);
        if rng.uniform(0.0, 1.0) >= 0.3 {
            return 0.0;
        }
        let peak = rng.uniform(200.0, 900.0);
        let pos = (shifted % CONTACT_BLOCK) as f64 / CONTACT_BLOCK as f64;
        (peak * (PI * pos).sin()) as f32
    }

    /// `n_samples` tactile samples ending at `step_index`, oldest first,
    /// concatenated (the `Observation.tactile` layout). Not clamped to the
    /// spec's window, so out-of-range counts can be used in negative tests.
    pub fn tactile_window(&self, step_index: u64, n_samples: usize) -> Vec<f32> {
        if n_samples == 0 {
            return Vec::new();
        }
        let first = step_index.saturating_sub(n_samples.saturating_sub(1) as u64);
        let mut out = Vec::with_capacity(n_samples * self.tactile_offsets.len());
        // Before step 0 there is nothing newer to repeat than step 0 itself.
        let pad = (n_samples as u64).saturating_sub(step_index - first + 1);
        for _ in 0..pad {
            out.extend(self.tactile_sample(first));
        }
        for s in first..=step_index {
            out.extend(self.tactile_sample(s));
        }
        out
    }

    /// One image for `camera` at `step_index`, in the configured format.
    ///
    /// Should encoding fail (a camera of zero or enormous size), the image is
    /// sent with empty data so the server reports the problem precisely.
    pub fn image(&self, camera: &Camera, step_index: u64) -> Image {
        let (w, h) = (camera.width, camera.height);
        let rgb = self.render(camera, step_index);
        let (encoding, data) = match self.format {
            ImageFormat::Raw => (ImageEncoding::Rgb8, rgb),
            ImageFormat::Jpeg => {
                let mut buf = Vec::new();
                let res = JpegEncoder::new_with_quality(&mut buf, self.jpeg_quality).write_image(&rgb, w, h, ExtendedColorType::Rgb8);
                (ImageEncoding::Jpeg, encoded_or_empty(res, buf, &camera.name))
            }
            ImageFormat::Png => {
                let mut buf = Vec::new();
                let res = PngEncoder::new(&mut buf).write_image(&rgb, w, h, ExtendedColorType::Rgb8);
                (ImageEncoding::Png, encoded_or_empty(res, buf, &camera.name))
            }
        };
        Image { camera: camera.name.clone(), encoding: encoding as i32, width: w, height: h, data }
    }

    /// One image per camera in the spec, at `step_index`.
    pub fn images(&self, step_index: u64) -> Vec<Image> {
        self.spec.cameras.iter().map(|c| self.image(c, step_index)).collect()
    }

    /// Raw RGB8 pixels: gradient background, a disc that moves with the step, light noise.
    fn render(&self, camera: &Camera, step_index: u64) -> Vec<u8> {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let mut rng = SplitMix64::keyed(self.seed, TAG_IMAGE, step_index);
        let t = step_index as f64 * 0.05;
        let (cx, cy) = (w as f64 * (0.5 + 0.25 * t.cos()), h as f64 * (0.5 + 0.25 * (1.3 * t).sin()));
        let r2 = (w.min(h) as f64 * 0.18).powi(2);
        let tint = (self.seed % 64) as f64;
        let mut px = Vec::with_capacity(w * h * 3);
        for y in 0..h {
            for x in 0..w {
                let n = (rng.next_u64() & 0x0f) as f64 - 7.5;
                let (dx, dy) = (x as f64 - cx, y as f64 - cy);
                let (r, g, b) = if dx * dx + dy * dy < r2 {
                    (235.0, 232.0, 220.0) // rice
                } else {
                    let fx = x as f64 / w.max(1) as f64;
                    let fy = y as f64 / h.max(1) as f64;
                    (60.0 + 120.0 * fx + tint, 50.0 + 90.0 * fy, 40.0 + 60.0 * (1.0 - fx))
                };
                px.push((r + n).clamp(0.0, 255.0) as u8);
                px.push((g + n).clamp(0.0, 255.0) as u8);
                px.push((b + n).clamp(0.0, 255.0) as u8);
            }
        }
        px
    }

    /// A complete observation for `Predict` at `step_index`, with
    /// `n_tactile_samples` tactile samples (1..=window is what the server
    /// accepts) and one image per camera.
    ///
    /// When the spec declares `tactile.sample_rate_hz`, the samples are the
    /// ones a Session streamed by [`sensor_sample`](Self::sensor_sample) would
    /// have in its window at that rate, with their timestamps
    /// (`tactile_timestamps_ns`); near step 0 there are fewer of them.
    /// Otherwise they are the last `n_tactile_samples` steps (step 0 repeated
    /// before the start), as [`tactile_window`](Self::tactile_window).
    pub fn observation(&self, step_index: u64, n_tactile_samples: usize) -> Observation {
        let period_ns = (self.spec.step_period_s * 1e9).max(0.0) as u64;
        let rate = self.spec.tactile.as_ref().map_or(0.0, |t| t.sample_rate_hz);
        let (tactile, tactile_timestamps_ns) = if rate > 0.0 && n_tactile_samples > 0 && self.sample_period_ns > 0 {
            let time = |s: u64| s.saturating_mul(self.sample_period_ns);
            let steps = window_at_rate(time, step_index, rate, n_tactile_samples);
            (steps.iter().flat_map(|&s| self.tactile_sample(s)).collect(), steps.iter().map(|&s| time(s)).collect())
        } else {
            (self.tactile_window(step_index, n_tactile_samples), Vec::new())
        };
        Observation {
            step_index,
            timestamp_ns: step_index.saturating_mul(period_ns),
            instruction: self.instruction.clone(),
            joint_positions: self.joint_positions(step_index),
            tactile,
            images: self.images(step_index),
            tactile_timestamps_ns,
        }
    }

    /// One session sensor sample (joints and one tactile sample) at `step_index`.
    pub fn sensor_sample(&self, step_index: u64) -> SensorSample {
        SensorSample {
            step_index,
            timestamp_ns: step_index.saturating_mul(self.sample_period_ns),
            joint_positions: self.joint_positions(step_index),
            tactile: self.tactile_sample(step_index),
        }
    }

    /// A session chunk request for `step_index` (which must be the latest
    /// sample's) with one image per camera.
    pub fn chunk_request(&self, step_index: u64) -> ChunkRequest {
        ChunkRequest { step_index, images: self.images(step_index), ..Default::default() }
    }
}

fn encoded_or_empty(res: image::ImageResult<()>, buf: Vec<u8>, camera: &str) -> Vec<u8> {
    match res {
        Ok(()) => buf,
        Err(e) => {
            tracing::warn!(camera, error = %e, "cannot encode synthetic image; sending it empty");
            Vec::new()
        }
    }
}

/// The samples, oldest first, of a stream whose sample `i` was taken at
/// `time_ns(i)` (not decreasing) that make the tactile window of at most `n`
/// samples at `rate_hz` ending at sample `newest`: the contract's rule
/// ([`window_indices`]), applied to the part of the stream it can pick from.
pub fn window_at_rate(time_ns: impl Fn(u64) -> u64, newest: u64, rate_hz: f64, n: usize) -> Vec<u64> {
    let now = time_ns(newest);
    let oldest_grid = now.saturating_sub((n.saturating_sub(1) as f64 * 1e9 / rate_hz) as u64);
    // Nothing older than the newest sample at or before the oldest grid time
    // can be picked, so the rule sees the same candidates as on the whole stream.
    let mut first = newest;
    while first > 0 && time_ns(first) > oldest_grid {
        first -= 1;
    }
    let times: Vec<u64> = (first..=newest).map(&time_ns).collect();
    window_indices(&times, rate_hz, n).into_iter().map(|i| first + i as u64).collect()
}

/// (channels, tips, taxels_per_tip) from the spec, zeros when absent.
fn tactile_dims(spec: &ModelSpec) -> (usize, usize, usize) {
    spec.tactile.as_ref().map(|t| (t.channels as usize, t.tips.len(), t.taxels_per_tip as usize)).unwrap_or((0, 0, 0))
}

fn joint_models(spec: &ModelSpec, seed: u64) -> Vec<JointModel> {
    let mut rng = SplitMix64::keyed(seed, TAG_JOINT_PHASE, 0);
    let names = &spec.joint_names;
    names
        .iter()
        .map(|name| {
            let (lower, upper) = joint_range(spec, name);
            let j2_partner = name
                .strip_suffix("J1")
                .filter(|finger| matches!(*finger, "FF" | "MF" | "RF"))
                .and_then(|finger| names.iter().position(|n| *n == format!("{finger}J2")));
            JointModel { lower, upper, phase: rng.uniform(0.0, TAU), period: rng.uniform(300.0, 900.0), j2_partner }
        })
        .collect()
}

/// A plausible range for an observed joint.
fn joint_range(spec: &ModelSpec, name: &str) -> (f64, f64) {
    if let Some(a) = spec.actuators.iter().find(|a| a.name == name)
        && a.lower.is_finite()
        && a.upper.is_finite()
        && a.lower < a.upper
    {
        return (a.lower, a.upper);
    }
    // The coupled J1/J2 joints have no actuator of their own (J0 drives them).
    if name.ends_with("J1") || name.ends_with("J2") {
        return (0.0, FRAC_PI_2);
    }
    (0.0, 1.0)
}

fn truncate_utf8(s: &str, max_bytes: usize) -> String {
    if max_bytes == 0 || s.len() <= max_bytes {
        return s.to_owned();
    }
    let mut end = max_bytes;
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    s[..end].to_owned()
}

/// A SplitMix64 stream (Steele, Lea and Flood; `rand_xoshiro`'s): tiny, fast,
/// and good enough for synthetic sensor data. Keyed by (seed, stream tag,
/// index) so each value is independent of call order.
#[derive(Debug, Clone)]
pub struct SplitMix64(rand_xoshiro::SplitMix64);

impl SplitMix64 {
    /// A plain stream from `seed` (the bench's arrivals and phases).
    pub fn seeded(seed: u64) -> Self {
        Self::from_state(seed ^ 0x9E37_79B9_7F4A_7C15)
    }

    /// Uniform in [0, 1).
    pub fn next_f64(&mut self) -> f64 {
        self.uniform(0.0, 1.0)
    }

    fn from_state(state: u64) -> Self {
        SplitMix64(rand_xoshiro::SplitMix64::seed_from_u64(state))
    }

    fn keyed(seed: u64, tag: u64, index: u64) -> Self {
        Self::from_state(mix(seed ^ mix(tag.wrapping_mul(0xA24B_AED4_963E_E407) ^ mix(index.wrapping_add(0x9FB2_1C65_1E98_DF25)))))
    }

    fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }

    /// Uniform in [lo, hi): the top 53 bits, as `rand` makes an `f64`.
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        let unit = (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64);
        lo + (hi - lo) * unit
    }
}

/// SplitMix64's output function, here as a hash of the stream key.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A spec with the paper's Shadow Hand Lite shape (16 x 13 chunks, 16 joints,
/// 204 tactile channels, one 224 x 224 workspace camera), for unit tests and
/// offline examples. Clients talking to a server must use `GetSpec` instead:
/// the served model decides the real values.
pub fn example_spec() -> ModelSpec {
    let fingers = ["FF", "MF", "RF"];
    let mut actuators = Vec::new();
    for f in fingers {
        actuators.push(actuator(&format!("{f}J0"), 0.0, PI));
        actuators.push(actuator(&format!("{f}J3"), -0.261_799, FRAC_PI_2));
        actuators.push(actuator(&format!("{f}J4"), -0.349_066, 0.349_066));
    }
    actuators.push(actuator("THJ1", -0.261_799, FRAC_PI_2));
    actuators.push(actuator("THJ2", -0.698_132, 0.698_132));
    actuators.push(actuator("THJ4", 0.0, 1.221_730));
    actuators.push(actuator("THJ5", -FRAC_PI_3, FRAC_PI_3));
    let mut joint_names = Vec::new();
    for f in fingers {
        for j in 1..=4 {
            joint_names.push(format!("{f}J{j}"));
        }
    }
    joint_names.extend(["THJ1", "THJ2", "THJ4", "THJ5"].map(String::from));
    ModelSpec {
        contract_version: tacsushi_proto::CONTRACT_VERSION,
        model_id: "example-lite".into(),
        model_hash: "0".repeat(64),
        horizon: 16,
        action_dim: actuators.len() as u32,
        actuators,
        joint_names,
        cameras: vec![Camera { name: "workspace".into(), height: 224, width: 224 }],
        tactile: Some(TactileLayout {
            tips: ["ff", "mf", "rf", "th"].map(String::from).to_vec(),
            taxels_per_tip: 17,
            axes: 3,
            channels: 204,
            window: 33,
            sample_rate_hz: 30.0,
        }),
        step_period_s: 1.1 / 16.0,
        default_exec_steps: 12,
        fusion: FusionKind::Gate as i32,
        execution_provider: "cpu".into(),
        max_instruction_bytes: 256,
        max_instruction_tokens: 16,
        truncates_long_instructions: false,
    }
}

fn actuator(name: &str, lower: f64, upper: f64) -> Actuator {
    Actuator { name: name.into(), lower, upper }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> ModelSpec {
        example_spec()
    }

    #[test]
    fn streams_keep_their_published_values() {
        // Worked out apart (Python) from the seeding rules: the bench's and
        // the payloads' figures were published from these streams.
        assert_eq!(SplitMix64::seeded(1).next_u64(), 0xE99F_F867_DBF6_82C9);
        assert_eq!(SplitMix64::keyed(3, 5, 7).next_u64(), 0x2D01_C849_7200_4426);
    }

    #[test]
    fn observation_has_the_spec_shape() {
        let spec = spec();
        let g = PayloadGenerator::new(spec.clone(), 1);
        let obs = g.observation(40, 5);
        assert_eq!(obs.step_index, 40);
        assert_eq!(obs.joint_positions.len(), 16);
        assert_eq!(obs.tactile.len(), 204 * 5);
        assert_eq!(obs.images.len(), spec.cameras.len());
        let img = &obs.images[0];
        assert_eq!(img.camera, "workspace");
        assert_eq!(img.encoding, ImageEncoding::Rgb8 as i32);
        assert_eq!((img.width, img.height), (224, 224));
        assert_eq!(img.data.len(), 224 * 224 * 3);
        assert!(!obs.instruction.is_empty());
        assert!(obs.instruction.len() <= spec.max_instruction_bytes as usize);
    }

    #[test]
    fn one_image_per_camera_of_the_right_size() {
        let mut spec = spec();
        spec.cameras = vec![Camera { name: "front".into(), height: 48, width: 64 }, Camera { name: "top".into(), height: 30, width: 20 }];
        let g = PayloadGenerator::new(spec, 2);
        let imgs = g.images(3);
        assert_eq!(imgs.len(), 2);
        assert_eq!((imgs[0].camera.as_str(), imgs[0].data.len()), ("front", 48 * 64 * 3));
        assert_eq!((imgs[1].camera.as_str(), imgs[1].data.len()), ("top", 30 * 20 * 3));
    }

    #[test]
    fn jpeg_and_png_decode_to_the_camera_size() {
        for (format, want) in [(ImageFormat::Jpeg, image::ImageFormat::Jpeg), (ImageFormat::Png, image::ImageFormat::Png)] {
            let g = PayloadGenerator::new(spec(), 3).with_image_format(format);
            let img = g.chunk_request(9).images.remove(0);
            assert_eq!(img.encoding, if format == ImageFormat::Jpeg { ImageEncoding::Jpeg } else { ImageEncoding::Png } as i32);
            let decoded = image::load_from_memory_with_format(&img.data, want).unwrap();
            assert_eq!((decoded.width(), decoded.height()), (224, 224));
            assert!(img.data.len() < 224 * 224 * 3, "compressed image should be smaller than raw");
        }
    }

    #[test]
    fn joints_stay_in_range_and_respect_coupling() {
        let spec = spec();
        let g = PayloadGenerator::new(spec.clone(), 4);
        for step in (0..2000).step_by(37) {
            let q = g.joint_positions(step);
            for (i, name) in spec.joint_names.iter().enumerate() {
                let (lo, hi) = joint_range(&spec, name);
                assert!(q[i] as f64 >= lo - 1e-6 && q[i] as f64 <= hi + 1e-6, "{name}={} outside [{lo},{hi}]", q[i]);
            }
            for f in ["FF", "MF", "RF"] {
                let j1 = spec.joint_names.iter().position(|n| *n == format!("{f}J1")).unwrap();
                let j2 = spec.joint_names.iter().position(|n| *n == format!("{f}J2")).unwrap();
                assert!(q[j1] <= q[j2], "{f}: J1 {} > J2 {}", q[j1], q[j2]);
            }
        }
    }

    #[test]
    fn tactile_is_raw_counts_with_occasional_contact() {
        let g = PayloadGenerator::new(spec(), 5);
        let mut contact_steps = 0;
        for step in 0..1000 {
            let s = g.tactile_sample(step);
            assert_eq!(s.len(), 204);
            assert!(s.iter().all(|v| (RAW_MIN..=RAW_MAX).contains(v) && v.fract() == 0.0));
            let max_dev = s.iter().zip(&g.tactile_offsets).map(|(v, o)| (v - o).abs()).fold(0.0, f32::max);
            if max_dev > 50.0 {
                contact_steps += 1;
            }
        }
        assert!(contact_steps > 50 && contact_steps < 900, "contact in {contact_steps} of 1000 samples");
    }

    #[test]
    fn tactile_window_is_oldest_first_and_matches_samples() {
        let g = PayloadGenerator::new(spec(), 6);
        let w = g.tactile_window(10, 3);
        assert_eq!(&w[..204], g.tactile_sample(8).as_slice());
        assert_eq!(&w[408..], g.tactile_sample(10).as_slice());
        // Early steps are padded, still n samples.
        assert_eq!(g.tactile_window(1, 5).len(), 5 * 204);
        assert!(g.tactile_window(1, 0).is_empty());
    }

    #[test]
    fn deterministic_for_the_same_seed() {
        let a = PayloadGenerator::new(spec(), 42).with_image_format(ImageFormat::Jpeg);
        let b = PayloadGenerator::new(spec(), 42).with_image_format(ImageFormat::Jpeg);
        // Order of calls does not matter.
        let _ = a.observation(3, 2);
        assert_eq!(a.observation(7, 4), b.observation(7, 4));
        assert_eq!(a.sensor_sample(11), b.sensor_sample(11));
        assert_eq!(a.chunk_request(11), b.chunk_request(11));

        let c = PayloadGenerator::new(spec(), 43);
        let d = PayloadGenerator::new(spec(), 42);
        assert_ne!(c.sensor_sample(11), d.sensor_sample(11));
        // Varies per step.
        assert_ne!(d.sensor_sample(11), d.sensor_sample(12));
        assert_ne!(d.images(1), d.images(2));
    }

    #[test]
    fn a_predict_window_at_the_spec_rate_is_the_sessions() {
        let spec = spec();
        let g = PayloadGenerator::new(spec.clone(), 3);
        // 100 Hz steps, 30 Hz window ending at step 100 (1 s): 1000, 970, 930,
        // 900, 870, 830, 800, 770 ms.
        let obs = g.observation(100, 8);
        let ms = |v: &[u64]| v.iter().map(|t| t / 1_000_000).collect::<Vec<_>>();
        assert_eq!(ms(&obs.tactile_timestamps_ns), vec![770, 800, 830, 870, 900, 930, 970, 1000]);
        assert_eq!(&obs.tactile[..204], g.tactile_sample(77).as_slice());
        assert_eq!(&obs.tactile[7 * 204..], g.tactile_sample(100).as_slice());
        // The same as the rule over the whole stream.
        let all: Vec<u64> = (0..=100).map(|s| s * 10_000_000).collect();
        let steps: Vec<u64> = window_indices(&all, 30.0, 8).into_iter().map(|i| i as u64 * 10_000_000).collect();
        assert_eq!(obs.tactile_timestamps_ns, steps);
        // Near the start there are fewer samples; without a rate, the last steps.
        assert_eq!(g.observation(3, 8).tactile_timestamps_ns, vec![0, 30_000_000]);
        // The oldest sample (0 ms) is 13.3 ms from the 30 Hz grid time before
        // 20 ms, within half a period: it is taken. At 10 ms it is 23.3 ms off.
        assert_eq!(g.observation(2, 8).tactile_timestamps_ns, vec![0, 20_000_000]);
        assert_eq!(g.observation(1, 8).tactile_timestamps_ns, vec![10_000_000]);
        let mut old = spec;
        old.tactile.as_mut().unwrap().sample_rate_hz = 0.0;
        let o = PayloadGenerator::new(old, 3).observation(100, 8);
        assert!(o.tactile_timestamps_ns.is_empty());
        assert_eq!(o.tactile, g.tactile_window(100, 8));
    }

    #[test]
    fn session_messages_use_the_spec_order() {
        let spec = spec();
        let g = PayloadGenerator::new(spec.clone(), 7);
        let open = g.session_open();
        assert_eq!(open.actuator_names.len(), 13);
        assert_eq!(open.actuator_names[0], spec.actuators[0].name);
        let s = g.sensor_sample(5);
        assert_eq!((s.step_index, s.joint_positions.len(), s.tactile.len()), (5, 16, 204));
        assert_eq!(s.timestamp_ns, 50_000_000);
        let r = g.chunk_request(5);
        assert_eq!((r.step_index, r.images.len()), (5, 1));
    }

    #[test]
    fn instruction_is_cut_to_the_limit() {
        let mut spec = spec();
        spec.max_instruction_bytes = 5;
        let g = PayloadGenerator::new(spec, 0);
        assert!(g.instruction().len() <= 5);
        assert_eq!(truncate_utf8("héllo", 2), "h");
    }
}
