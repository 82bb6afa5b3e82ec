//! Retargeting: operator joint angles from 21 landmarks, then the 13
//! actuator targets through a per-actuator gain and offset.
//!
//! **Angles** (all in radians, from bone vectors only, so any rotation,
//! translation or scale of the whole hand gives the same angles). The palm
//! frame: `n`, the palm normal towards the palm side (the way fingers curl),
//! from the index and little-finger knuckles about the wrist; `f`, wrist to
//! middle knuckle, in the palm plane; `r`, in the palm plane towards the
//! thumb (radial). For each of index, middle and ring:
//! - `spread` (Shadow J4): the proximal bone's angle in the palm plane from
//!   its own metacarpal, positive towards the little finger (ulnar);
//! - `j3`: the proximal bone's elevation out of the palm plane, towards `n`;
//! - `j2`, `j1`: the middle and distal bones' flexion about the finger's
//!   lateral axis (positive towards `n`).
//!
//! The thumb: `azimuth` of its metacarpal in the palm plane from `f`
//! towards `r`; `elevation` of the metacarpal towards `n`; `mcp` and `ip`,
//! the flexion of the next two bones about the axis normal to the metacarpal
//! and `n`.
//!
//! **Actuators** ([`Calibration`], a TOML file): `target = gain * source +
//! offset`, where the source of FFJ0/MFJ0/RFJ0 is the operator's `j1 + j2`,
//! of J3 `j3`, of J4 `spread`, and THJ5, THJ4, THJ2, THJ1 take azimuth,
//! elevation, mcp and ip. The little finger drives nothing.

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::{Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::landmarks::{Handedness, LANDMARK_COUNT};
use crate::hand::{ACTUATOR_COUNT, Actuator, ActuatorVector};

/// MediaPipe landmark indices.
mod lm {
    pub const WRIST: usize = 0;
    /// Thumb CMC, MCP, IP, tip.
    pub const THUMB: [usize; 4] = [1, 2, 3, 4];
    /// MCP, PIP, DIP, tip of index, middle, ring.
    pub const FINGERS: [[usize; 4]; 3] = [[5, 6, 7, 8], [9, 10, 11, 12], [13, 14, 15, 16]];
    pub const MIDDLE_MCP: usize = 9;
    pub const INDEX_MCP: usize = 5;
    pub const PINKY_MCP: usize = 17;
}

/// One finger's angles: `[spread, j3, j2, j1]`.
pub type FingerAngles = [f64; 4];

/// The operator's hand as angles.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OperatorPose {
    /// Index, middle and ring: `[spread, j3, j2, j1]` each.
    pub fingers: [FingerAngles; 3],
    /// Thumb: `[azimuth, elevation, mcp, ip]`.
    pub thumb: [f64; 4],
}

/// Why a frame gives no pose.
#[derive(Debug, Clone, Copy, PartialEq, Error)]
pub enum RetargetError {
    /// Points coincide or lie on a line, so a bone or the palm has no direction.
    #[error("degenerate landmarks: {0} has no direction")]
    Degenerate(&'static str),
}

fn unit(v: Vector3<f64>, what: &'static str) -> Result<Vector3<f64>, RetargetError> {
    let n = v.norm();
    if n > 1e-9 && n.is_finite() { Ok(v / n) } else { Err(RetargetError::Degenerate(what)) }
}

/// Signed angle from `a` to `b` about `axis` (the part of the rotation about it).
fn signed_angle(a: &Vector3<f64>, b: &Vector3<f64>, axis: &Vector3<f64>) -> f64 {
    a.cross(b).dot(axis).atan2(a.dot(b))
}

/// The palm frame `(f, r, n)` of a hand.
fn palm_frame(p: &[Vector3<f64>; LANDMARK_COUNT], hand: Handedness) -> Result<[Vector3<f64>; 3], RetargetError> {
    let w = p[lm::WRIST];
    let (index, pinky) = (p[lm::INDEX_MCP] - w, p[lm::PINKY_MCP] - w);
    let n = unit(if hand == Handedness::Right { index.cross(&pinky) } else { pinky.cross(&index) }, "palm")?;
    let forward = p[lm::MIDDLE_MCP] - w;
    let f = unit(forward - n * forward.dot(&n), "palm forward")?;
    let radial = f.cross(&n);
    let r = if hand == Handedness::Right { radial } else { -radial };
    Ok([f, r, n])
}

/// Operator angles from one frame's landmarks.
pub fn operator_pose(points: &[Vector3<f64>; LANDMARK_COUNT], hand: Handedness) -> Result<OperatorPose, RetargetError> {
    let [f, r, n] = palm_frame(points, hand)?;
    let w = points[lm::WRIST];
    let mut fingers = [[0.0; 4]; 3];
    for (out, idx) in fingers.iter_mut().zip(lm::FINGERS) {
        let meta = points[idx[0]] - w;
        let u = unit(meta - n * meta.dot(&n), "metacarpal")?;
        let prox = unit(points[idx[1]] - points[idx[0]], "proximal bone")?;
        let mid = unit(points[idx[2]] - points[idx[1]], "middle bone")?;
        let dist = unit(points[idx[3]] - points[idx[2]], "distal bone")?;
        let in_plane = prox - n * prox.dot(&n);
        let ulnar = -r;
        let spread = signed_angle(&u, &unit(in_plane, "proximal bone")?, &n) * n.cross(&u).dot(&ulnar).signum();
        let j3 = prox.dot(&n).atan2(in_plane.norm());
        let axis = unit(in_plane.cross(&n), "finger axis")?;
        *out = [spread, j3, signed_angle(&prox, &mid, &axis), signed_angle(&mid, &dist, &axis)];
    }
    let t = lm::THUMB;
    let meta = unit(points[t[1]] - points[t[0]], "thumb metacarpal")?;
    let next = unit(points[t[2]] - points[t[1]], "thumb proximal bone")?;
    let tip = unit(points[t[3]] - points[t[2]], "thumb distal bone")?;
    let in_plane = meta - n * meta.dot(&n);
    let azimuth = in_plane.dot(&r).atan2(in_plane.dot(&f));
    let elevation = meta.dot(&n).atan2(in_plane.norm());
    let axis = unit(meta.cross(&n), "thumb axis")?;
    let thumb = [azimuth, elevation, signed_angle(&meta, &next, &axis), signed_angle(&next, &tip, &axis)];
    Ok(OperatorPose { fingers, thumb })
}

/// Which operator angle drives an actuator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Source {
    /// `j1 + j2` of finger `0..3` (index, middle, ring).
    Coupled(usize),
    /// Angle `k` (`[spread, j3, j2, j1]`) of finger `0..3`.
    Finger(usize, usize),
    /// Thumb angle `k` (`[azimuth, elevation, mcp, ip]`).
    Thumb(usize),
}

/// Actuator -> source, in [`Actuator::ALL`] order (the retargeting table).
const SOURCES: [(Actuator, Source); ACTUATOR_COUNT] = [
    (Actuator::FFJ0, Source::Coupled(0)),
    (Actuator::FFJ3, Source::Finger(0, 1)),
    (Actuator::FFJ4, Source::Finger(0, 0)),
    (Actuator::MFJ0, Source::Coupled(1)),
    (Actuator::MFJ3, Source::Finger(1, 1)),
    (Actuator::MFJ4, Source::Finger(1, 0)),
    (Actuator::RFJ0, Source::Coupled(2)),
    (Actuator::RFJ3, Source::Finger(2, 1)),
    (Actuator::RFJ4, Source::Finger(2, 0)),
    (Actuator::THJ1, Source::Thumb(3)),
    (Actuator::THJ2, Source::Thumb(2)),
    (Actuator::THJ4, Source::Thumb(1)),
    (Actuator::THJ5, Source::Thumb(0)),
];

impl OperatorPose {
    fn source(&self, source: Source) -> f64 {
        match source {
            Source::Coupled(f) => self.fingers[f][2] + self.fingers[f][3],
            Source::Finger(f, k) => self.fingers[f][k],
            Source::Thumb(k) => self.thumb[k],
        }
    }

    /// The source value of every actuator, hand order (before calibration).
    pub fn sources(&self) -> ActuatorVector {
        SOURCES.map(|(_, s)| self.source(s))
    }
}

/// The operator's relaxed open hand that the shipped calibration maps to the
/// hand's open pose (all actuators 0): fingers straight, thumb relaxed beside
/// the palm (azimuth 0.6, elevation 0.1 rad).
pub const REFERENCE_OPEN: OperatorPose = OperatorPose { fingers: [[0.0; 4]; 3], thumb: [0.6, 0.1, 0.0, 0.0] };

/// A firm fist: what the shipped calibration maps to a closed hand (J0 2.6,
/// J3 1.4, thumb across the fingers). `teleop calibrate` maps the operator's
/// own fist to the same targets.
pub const REFERENCE_FIST: OperatorPose = OperatorPose { fingers: [[0.0, 1.4, 1.5, 1.1]; 3], thumb: [0.3, 0.9, 0.5, 0.6] };

/// One actuator's mapping.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Mapping {
    /// Multiplies the operator angle.
    pub gain: f64,
    /// Added after the gain (rad).
    pub offset: f64,
}

/// Per-actuator gain and offset, hand order.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// Mappings in [`Actuator::ALL`] order.
    pub mappings: [Mapping; ACTUATOR_COUNT],
}

/// The calibration file: `[actuators.FFJ0] gain = 1.0, offset = 0.0`, ...
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct CalibrationFile {
    version: u32,
    actuators: BTreeMap<String, Mapping>,
}

/// Why a calibration file was refused.
#[derive(Debug, Error)]
pub enum CalibrationError {
    /// Unreadable file.
    #[error("cannot read calibration {path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// Not the documented TOML.
    #[error("calibration {path}: {message}")]
    Invalid {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
}

/// The shipped default: an operator's relaxed open hand lands at the hand's
/// open pose, a fist at a closed one, thumb azimuth and elevation of a
/// relaxed thumb (about 0.6 and 0.1 rad) at THJ5 = THJ4 = 0.
pub const DEFAULT_CALIBRATION: &str = include_str!("default_calibration.toml");

impl Calibration {
    /// Parses the TOML text of a calibration (`origin` names it in errors).
    pub fn parse(text: &str, origin: &str) -> Result<Self, CalibrationError> {
        let invalid = |message: String| CalibrationError::Invalid { path: origin.to_owned(), message };
        let file: CalibrationFile = toml::from_str(text).map_err(|e| invalid(e.to_string()))?;
        if file.version != 1 {
            return Err(invalid(format!("version {}, this executor reads version 1", file.version)));
        }
        let mut mappings = [Mapping { gain: 0.0, offset: 0.0 }; ACTUATOR_COUNT];
        for actuator in Actuator::ALL {
            let m = file.actuators.get(actuator.name()).ok_or_else(|| invalid(format!("[actuators.{}] is missing", actuator.name())))?;
            if !(m.gain.is_finite() && m.offset.is_finite()) {
                return Err(invalid(format!("[actuators.{}]: gain and offset must be finite", actuator.name())));
            }
            mappings[actuator.index()] = *m;
        }
        if let Some(unknown) = file.actuators.keys().find(|k| Actuator::from_name(k).is_none()) {
            return Err(invalid(format!("[actuators.{unknown}] is not an actuator of the Lite")));
        }
        Ok(Self { mappings })
    }

    /// Reads a calibration file.
    pub fn load(path: &Path) -> Result<Self, CalibrationError> {
        let text = std::fs::read_to_string(path).map_err(|source| CalibrationError::Read { path: path.display().to_string(), source })?;
        Self::parse(&text, &path.display().to_string())
    }

    /// The shipped default ([`DEFAULT_CALIBRATION`], compiled in).
    ///
    /// An error here means the shipped file is broken (a bug of this build,
    /// caught by `the_shipped_calibration_parses`); it is returned, never
    /// replaced by some fallback: an all-zero mapping would silently pin
    /// every actuator at 0 whatever the operator does.
    pub fn default_for_lite() -> Result<Self, CalibrationError> {
        Self::parse(DEFAULT_CALIBRATION, "the shipped default calibration (executor/src/teleop/default_calibration.toml)")
    }

    /// Actuator targets (hand order, not yet clipped) for an operator pose.
    pub fn apply(&self, pose: &OperatorPose) -> ActuatorVector {
        let sources = pose.sources();
        std::array::from_fn(|a| self.mappings[a].gain * sources[a] + self.mappings[a].offset)
    }

    /// A calibration fitted to one operator: gains and offsets such that
    /// their `open` hand lands on `open_target` and their `fist` on
    /// `fist_target` for every actuator whose source moves between the two
    /// (by more than 0.1 rad); the others keep this calibration's gain and
    /// get the offset that puts `open` on `open_target`.
    pub fn fitted(&self, open: &OperatorPose, fist: &OperatorPose, open_target: &ActuatorVector, fist_target: &ActuatorVector) -> Self {
        let (so, sf) = (open.sources(), fist.sources());
        let mappings = std::array::from_fn(|a| {
            let span = sf[a] - so[a];
            let gain = if span.abs() > 0.1 { (fist_target[a] - open_target[a]) / span } else { self.mappings[a].gain };
            Mapping { gain, offset: open_target[a] - gain * so[a] }
        });
        Self { mappings }
    }

    /// The calibration as TOML (the file format [`Calibration::parse`] reads).
    pub fn to_toml(&self) -> String {
        let actuators = Actuator::ALL.iter().map(|a| (a.name().to_owned(), self.mappings[a.index()])).collect();
        toml::to_string(&CalibrationFile { version: 1, actuators }).unwrap_or_default()
    }
}

/// Rotation by `angle` about unit `axis` (for building synthetic hands).
fn rotate(v: &Vector3<f64>, axis: &Vector3<f64>, angle: f64) -> Vector3<f64> {
    UnitQuaternion::from_axis_angle(&Unit::new_normalize(*axis), angle) * v
}

/// A synthetic right hand with the given operator angles, in a frame where
/// the palm lies in the x-y plane, fingers along +y, thumb towards +x and
/// the palm facing +z. Bone lengths are an adult's (m). For tests, demos and
/// the shipped landmark recording; the little finger stays straight.
pub fn synthetic_hand(pose: &OperatorPose) -> [Vector3<f64>; LANDMARK_COUNT] {
    let (f, r, n) = (Vector3::y(), Vector3::x(), Vector3::z());
    let mut p = [Vector3::zeros(); LANDMARK_COUNT];
    // Knuckles across the palm, radial to ulnar; metacarpals fan slightly.
    let knuckles = [(0.025, 0.095), (0.0, 0.1), (-0.022, 0.093), (-0.042, 0.083)];
    let bones = [[0.045, 0.027, 0.022], [0.049, 0.031, 0.024], [0.046, 0.029, 0.023], [0.036, 0.021, 0.02]];
    for (k, (&(x, y), len)) in knuckles.iter().zip(&bones).enumerate() {
        let base = [5, 9, 13, 17][k];
        let mcp = r * x + f * y;
        p[base] = mcp;
        let u = mcp.normalize();
        let [spread, j3, j2, j1] = if k < 3 { pose.fingers[k] } else { [0.0; 4] };
        // Spread is positive towards the ulnar side (-r), about n.
        let in_plane = rotate(&u, &n, spread * n.cross(&u).dot(&-r).signum());
        let axis = in_plane.cross(&n).normalize();
        let prox = rotate(&in_plane, &axis, j3);
        let mid = rotate(&prox, &axis, j2);
        let dist = rotate(&mid, &axis, j1);
        p[base + 1] = p[base] + prox * len[0];
        p[base + 2] = p[base + 1] + mid * len[1];
        p[base + 3] = p[base + 2] + dist * len[2];
    }
    let [azimuth, elevation, mcp, ip] = pose.thumb;
    p[1] = r * 0.02 + f * 0.025;
    let meta = (f * azimuth.cos() + r * azimuth.sin()) * elevation.cos() + n * elevation.sin();
    let axis = meta.cross(&n).normalize();
    let next = rotate(&meta, &axis, mcp);
    let tip = rotate(&next, &axis, ip);
    p[2] = p[1] + meta * 0.04;
    p[3] = p[2] + next * 0.032;
    p[4] = p[3] + tip * 0.028;
    p
}

#[cfg(test)]
mod tests {
    use super::*;

    const FLAT: OperatorPose = REFERENCE_OPEN;
    const FIST: OperatorPose = REFERENCE_FIST;

    fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() < tol)
    }

    /// Known angles in, the same angles out, for assorted poses.
    #[test]
    fn angles_are_recovered_from_a_synthetic_hand() {
        let poses = [
            FLAT,
            FIST,
            OperatorPose { fingers: [[0.2, 0.5, 0.6, 0.3], [-0.1, 1.0, 0.2, 0.1], [0.15, 0.3, 1.2, 0.9]], thumb: [0.4, 0.6, -0.3, 0.4] },
        ];
        for pose in poses {
            let got = operator_pose(&synthetic_hand(&pose), Handedness::Right).expect("valid");
            for k in 0..3 {
                assert!(close(&got.fingers[k], &pose.fingers[k], 1e-9), "finger {k}: {:?} vs {:?}", got.fingers[k], pose.fingers[k]);
            }
            assert!(close(&got.thumb, &pose.thumb, 1e-9), "thumb: {:?} vs {:?}", got.thumb, pose.thumb);
        }
    }

    /// Angles do not depend on where the hand is, how it is turned, or the
    /// tracker's units; a mirrored (left) hand gives the same angles.
    #[test]
    fn angles_are_invariant_to_pose_scale_and_mirroring() {
        let pose = OperatorPose { fingers: [[0.2, 0.5, 0.6, 0.3]; 3], thumb: [0.4, 0.6, -0.3, 0.4] };
        let points = synthetic_hand(&pose);
        let turn = UnitQuaternion::from_euler_angles(0.3, -1.1, 2.0);
        let moved = points.map(|p| turn * p * 3.5 + Vector3::new(0.4, -2.0, 7.0));
        let got = operator_pose(&moved, Handedness::Right).expect("valid");
        assert!(close(&got.fingers[1], &pose.fingers[1], 1e-9) && close(&got.thumb, &pose.thumb, 1e-9), "{got:?}");
        let mirrored = points.map(|p| Vector3::new(-p.x, p.y, p.z));
        let left = operator_pose(&mirrored, Handedness::Left).expect("valid");
        assert!(close(&left.fingers[0], &pose.fingers[0], 1e-9) && close(&left.thumb, &pose.thumb, 1e-9), "{left:?}");
    }

    #[test]
    fn degenerate_landmarks_are_an_error_not_nan() {
        let points = [Vector3::zeros(); LANDMARK_COUNT];
        assert!(matches!(operator_pose(&points, Handedness::Right), Err(RetargetError::Degenerate(_))));
    }

    /// The shipped calibration puts a flat hand at the open pose, a fist at
    /// a closed hand, and a pinch (index and thumb flexed towards each other)
    /// at an opposed thumb with the index half closed.
    #[test]
    fn default_calibration_lands_flat_fist_and_pinch_where_a_person_expects() {
        let cal = Calibration::default_for_lite().expect("the shipped calibration parses");
        assert_eq!(cal, Calibration::parse(DEFAULT_CALIBRATION, "shipped").expect("valid"));
        let flat = cal.apply(&operator_pose(&synthetic_hand(&FLAT), Handedness::Right).expect("valid"));
        assert!(flat.iter().all(|v| v.abs() < 0.02), "flat: {flat:?}");
        let fist = cal.apply(&operator_pose(&synthetic_hand(&FIST), Handedness::Right).expect("valid"));
        for j0 in [Actuator::FFJ0, Actuator::MFJ0, Actuator::RFJ0] {
            assert!((fist[j0.index()] - 2.6).abs() < 0.02, "{}: {fist:?}", j0.name());
        }
        assert!(fist[Actuator::FFJ3.index()] > 1.3 && fist[Actuator::THJ4.index()] > 0.7, "{fist:?}");
        let pinch = OperatorPose { fingers: [[0.0, 0.6, 0.5, 0.3], [0.0; 4], [0.0; 4]], thumb: [0.35, 0.8, 0.2, 0.3] };
        let a = cal.apply(&operator_pose(&synthetic_hand(&pinch), Handedness::Right).expect("valid"));
        assert!((a[Actuator::FFJ0.index()] - 0.8).abs() < 0.02 && a[Actuator::MFJ0.index()].abs() < 0.02, "{a:?}");
        assert!(a[Actuator::THJ4.index()] > 0.6 && a[Actuator::THJ5.index()] > 0.1, "{a:?}");
    }

    /// The compiled-in default is a real mapping (not the all-zero fallback
    /// the first version returned on a parse error), and a broken default
    /// would be an error naming the file, never a silent fallback.
    #[test]
    fn the_shipped_calibration_parses() {
        let cal = Calibration::default_for_lite().expect("the shipped calibration parses");
        assert!(cal.mappings.iter().all(|m| m.gain != 0.0), "{cal:?}");
        let broken = DEFAULT_CALIBRATION.replace("gain = 1.0", "gain = one");
        let e = Calibration::parse(&broken, "the shipped default calibration").unwrap_err().to_string();
        assert!(e.contains("the shipped default calibration"), "{e}");
    }

    #[test]
    fn calibration_files_are_checked() {
        assert!(Calibration::parse("version = 2\n[actuators]\n", "x.toml").unwrap_err().to_string().contains("version 2"));
        let missing = DEFAULT_CALIBRATION.replace("[actuators.THJ5]", "[actuators.THJ6]");
        let e = Calibration::parse(&missing, "x.toml").unwrap_err().to_string();
        assert!(e.contains("x.toml") && e.contains("THJ5"), "{e}");
        let cal = Calibration::default_for_lite().expect("the shipped calibration parses");
        assert_eq!(Calibration::parse(&cal.to_toml(), "round trip").expect("valid"), cal);
    }

    /// The calibration fit: the operator's own open hand and fist land exactly
    /// on the targets.
    #[test]
    fn fitted_calibration_maps_the_operators_open_hand_and_fist() {
        let open = OperatorPose { fingers: [[0.05, 0.1, 0.1, 0.05]; 3], thumb: [0.7, 0.15, 0.05, 0.0] };
        let fist = OperatorPose { fingers: [[0.05, 1.2, 1.3, 0.9]; 3], thumb: [0.35, 0.85, 0.4, 0.5] };
        let cal = Calibration::default_for_lite().expect("the shipped calibration parses");
        let open_target = [0.0; ACTUATOR_COUNT];
        let fist_target = cal.apply(&FIST);
        let fitted = cal.fitted(&open, &fist, &open_target, &fist_target);
        assert!(close(&fitted.apply(&open), &open_target, 1e-12));
        let got = fitted.apply(&fist);
        for a in Actuator::ALL {
            // Spread does not move between open and fist: gain kept, offset refitted.
            if !matches!(a, Actuator::FFJ4 | Actuator::MFJ4 | Actuator::RFJ4) {
                assert!((got[a.index()] - fist_target[a.index()]).abs() < 1e-12, "{}", a.name());
            }
        }
    }
}
