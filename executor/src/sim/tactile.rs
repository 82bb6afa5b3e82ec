//! Simulated tactile fingertips: 17 taxels per tip, 3 axes each.
//!
//! Taxels sit on the pad (the -y side of the distal link, the side that
//! faces the palm when the finger flexes), laid out on the tip capsule in
//! five rows from the J1 end to the dome: 3, 4, 3, 4 taxels on the cylinder
//! (at 25, 45, 65, 85 % of its length; 45 degrees apart around the axis,
//! rows of 4 offset by 22.5 degrees) and 3 on the dome (45 degrees up).
//!
//! A contact of force `f` at point `c` with outward normal `n` (fingertip
//! frame) gives taxel `k` (position `p_k`, outward normal `n_k`)
//! `gain * f * max(0, n_k . n) * exp(-|p_k - c|^2 / (2 s^2))` counts along
//! `-n`, the force on the tip, in the fingertip frame's axes;
//! `s^2 = spread^2 + a^2` grows with the contact patch (Hertz radius
//! `a^2 = R d`, `R = r_ball r_tip / (r_ball + r_tip)`, `d` the elastic depth).
//! A raw reading adds a resting offset per channel (seeded, uniform in
//! `+-offset_range`) and noise (seeded, triangular, bounded by `noise`),
//! is rounded to whole counts and clamped to signed 12 bits.

use nalgebra::{Point3, Vector3};

use super::object::{TipContact, TipGeometry};
use super::rng::SplitMix64;
use crate::driver::{TACTILE_AXES, TACTILE_CHANNELS, TACTILE_MAX, TACTILE_MIN, TACTILE_TIPS, TAXELS_PER_TIP, tactile_index};

/// Taxel positions and outward normals of one tip, in its fingertip frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TaxelLayout {
    /// Taxel centres on the tip surface (m, fingertip frame).
    pub positions: [Point3<f64>; TAXELS_PER_TIP],
    /// Outward surface normals there (unit, fingertip frame).
    pub normals: [Vector3<f64>; TAXELS_PER_TIP],
}

/// Rows: (fraction along the capsule segment, or `None` for the dome row;
/// angles around the axis from the pad centre, degrees).
const ROWS: [(Option<f64>, &[f64]); 5] = [
    (Some(0.25), &[-45.0, 0.0, 45.0]),
    (Some(0.45), &[-67.5, -22.5, 22.5, 67.5]),
    (Some(0.65), &[-45.0, 0.0, 45.0]),
    (Some(0.85), &[-67.5, -22.5, 22.5, 67.5]),
    (None, &[-45.0, 0.0, 45.0]),
];
/// Elevation of the dome row above the capsule's end circle.
const DOME_ELEVATION_DEG: f64 = 45.0;

impl TaxelLayout {
    /// The layout on a tip capsule (pad on the fingertip frame's -y side).
    pub fn for_tip(tip: &TipGeometry) -> Self {
        let axis = tip.axis();
        let minus_y = -Vector3::y();
        let pad = (minus_y - axis * axis.dot(&minus_y)).try_normalize(1e-9).unwrap_or_else(|| axis.cross(&Vector3::x()).normalize());
        let side = axis.cross(&pad);
        let around = |deg: f64| {
            let (s, c) = deg.to_radians().sin_cos();
            pad * c + side * s
        };
        let mut positions = [Point3::origin(); TAXELS_PER_TIP];
        let mut normals = [Vector3::zeros(); TAXELS_PER_TIP];
        let mut k = 0;
        let (se, ce) = DOME_ELEVATION_DEG.to_radians().sin_cos();
        for (frac, angles) in ROWS {
            for &deg in angles {
                let d = around(deg);
                let (base, normal) = match frac {
                    Some(f) => (tip.a + (tip.b - tip.a) * f, d),
                    None => (tip.b, d * ce + axis * se),
                };
                positions[k] = base + normal * tip.radius;
                normals[k] = normal;
                k += 1;
            }
        }
        debug_assert_eq!(k, TAXELS_PER_TIP);
        Self { positions, normals }
    }
}

/// Tactile sensor parameters (copied from the config).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct TactileParams {
    pub(crate) gain: f64,
    pub(crate) spread: f64,
    pub(crate) noise: f64,
    pub(crate) ball_radius: f64,
}

/// The four tips' sensor state: layouts, offsets, noise source.
#[derive(Debug, Clone)]
pub(crate) struct TactileModel {
    pub(crate) layouts: [TaxelLayout; TACTILE_TIPS],
    tip_radius: [f64; TACTILE_TIPS],
    pub(crate) offsets: [f32; TACTILE_CHANNELS],
    params: TactileParams,
    noise: SplitMix64,
}

impl TactileModel {
    pub(crate) fn new(tips: &[TipGeometry; TACTILE_TIPS], params: TactileParams, offset_range: f64, seed: u64) -> Self {
        let mut offsets_rng = SplitMix64::new(seed, 1);
        let offsets = std::array::from_fn(|_| (offset_range * offsets_rng.symmetric()).round() as f32);
        Self {
            layouts: std::array::from_fn(|i| TaxelLayout::for_tip(&tips[i])),
            tip_radius: std::array::from_fn(|i| tips[i].radius),
            offsets,
            params,
            noise: SplitMix64::new(seed, 2),
        }
    }

    /// The noise-free contact signal (counts, before offsets), into `out`.
    pub(crate) fn signal(&self, contacts: &[TipContact; TACTILE_TIPS], out: &mut [f32; TACTILE_CHANNELS]) {
        out.fill(0.0);
        for (tip, contact) in contacts.iter().enumerate() {
            if !contact.touching() {
                continue;
            }
            let (rb, rt) = (self.params.ball_radius, self.tip_radius[tip]);
            let r_eff = rb * rt / (rb + rt);
            let s2 = self.params.spread * self.params.spread + r_eff * contact.elastic;
            let layout = &self.layouts[tip];
            let force_on_tip = -contact.normal;
            let scale = self.params.gain * contact.force;
            for k in 0..TAXELS_PER_TIP {
                let facing = layout.normals[k].dot(&contact.normal).max(0.0);
                if facing <= 0.0 {
                    continue;
                }
                let d2 = (layout.positions[k] - contact.point).norm_squared();
                let m = scale * facing * (-0.5 * d2 / s2).exp();
                let i = tactile_index(tip, k, 0);
                for axis in 0..TACTILE_AXES {
                    out[i + axis] = (m * force_on_tip[axis]) as f32;
                }
            }
        }
    }

    /// A raw reading: offsets + signal + noise, whole counts, 12-bit clamp.
    pub(crate) fn read(&mut self, contacts: &[TipContact; TACTILE_TIPS], out: &mut [f32; TACTILE_CHANNELS]) {
        self.signal(contacts, out);
        for (v, off) in out.iter_mut().zip(self.offsets.iter()) {
            let noise = self.params.noise * self.noise.triangular();
            let raw = (f64::from(*v) + f64::from(*off) + noise).round() as f32;
            *v = raw.clamp(TACTILE_MIN, TACTILE_MAX);
        }
    }
}
