//! The rice ball and the fingertip contacts.
//!
//! The ball is a sphere held in front of the palm (on a support the hand
//! does not see). Only the four tactile fingertips touch it: each tip is the
//! distal link's capsule from the collision table
//! ([`crate::hand::geometry::LINK_TABLE`]), and its penetration is
//! `r_ball + r_tip - distance(centre, tip axis segment)`. The other links
//! pass through the ball (a simulator for the control loop, not a physics
//! engine).
//!
//! Rice is soft and plastic: up to `yield_depth` the contact is an elastic
//! spring, `force = stiffness * elastic depth`; a fingertip pressing deeper
//! leaves a dent (recorded per tip, with its direction on the ball) so the
//! force saturates at `stiffness * yield_depth`, and coming back to the same
//! spot later, the tip meets the dented surface. When the net fingertip
//! force exceeds `slip_force` the ball slides on its support (quasi-static:
//! it moves along the net force until the excess is gone) and stays where
//! it was pushed.

use nalgebra::{Isometry3, Point3, Vector3};

use crate::driver::TACTILE_TIPS;
use crate::hand::geometry::{LinkName, Primitive};
use crate::hand::{Finger, HandPose, Kinematics};

/// A fingertip's contact geometry, in its fingertip frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TipGeometry {
    /// Capsule segment start (the J1 end of the distal link), tip frame.
    pub a: Point3<f64>,
    /// Capsule segment end (towards the fingertip), tip frame.
    pub b: Point3<f64>,
    /// Capsule radius (m).
    pub radius: f64,
}

/// The distal (tactile) link of each digit, FF, MF, RF, TH.
pub(crate) const DISTAL_LINKS: [LinkName; TACTILE_TIPS] = [LinkName::FfDistal, LinkName::MfDistal, LinkName::RfDistal, LinkName::ThDistal];

impl TipGeometry {
    /// The four tips, FF, MF, RF, TH, from the hand's collision table and
    /// kinematics (the distal capsule moved into the fingertip frame).
    pub fn all(kinematics: &Kinematics) -> [TipGeometry; TACTILE_TIPS] {
        let pose = kinematics.forward(&[0.0; crate::hand::JOINT_COUNT]);
        std::array::from_fn(|i| {
            let link = DISTAL_LINKS[i].info();
            let tip_in_distal: Isometry3<f64> = pose.frame(link.frame).inv_mul(pose.fingertip_frame(Finger::ALL[i]));
            let (a, b, radius) = link
                .primitives
                .iter()
                .find_map(|p| match *p {
                    Primitive::Capsule { a, b, radius } => Some((a, b, radius)),
                    _ => None,
                })
                .unwrap_or(([0.0; 3], [0.0; 3], 0.01));
            let to_tip = |p: [f64; 3]| tip_in_distal.inverse_transform_point(&Point3::from(p));
            TipGeometry { a: to_tip(a), b: to_tip(b), radius }
        })
    }

    /// Unit vector along the capsule axis (from `a` to `b`).
    pub fn axis(&self) -> Vector3<f64> {
        (self.b - self.a).try_normalize(1e-12).unwrap_or_else(Vector3::z)
    }

    /// Closest point of the axis segment to `p` (tip frame).
    pub fn closest_on_axis(&self, p: &Point3<f64>) -> Point3<f64> {
        let ab = self.b - self.a;
        let len2 = ab.norm_squared();
        let t = if len2 > 0.0 { ((p - self.a).dot(&ab) / len2).clamp(0.0, 1.0) } else { 0.0 };
        self.a + ab * t
    }
}

/// Parameters of the ball.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct BallParams {
    pub(crate) radius: f64,
    pub(crate) stiffness: f64,
    pub(crate) yield_depth: f64,
    pub(crate) slip_force: f64,
}

/// The ball's state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ball {
    /// Centre in the palm frame (m).
    pub centre: Point3<f64>,
    /// Undeformed radius (m).
    pub radius: f64,
    /// Permanent dent depth left by each tip (m), FF, MF, RF, TH.
    pub dents: [f64; TACTILE_TIPS],
    /// Where each dent is: unit vector from the centre (palm frame).
    pub dent_directions: [Vector3<f64>; TACTILE_TIPS],
}

/// One fingertip's contact with the ball (zeros when not touching).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TipContact {
    /// Geometric overlap of the tip capsule and the undeformed ball (m), >= 0.
    pub penetration: f64,
    /// Elastic part of it (m): penetration minus the dent there, in `[0, yield]`.
    pub elastic: f64,
    /// Normal force (N).
    pub force: f64,
    /// Contact point on the tip surface, fingertip frame.
    pub point: Point3<f64>,
    /// Outward tip-surface normal at the contact (towards the ball), fingertip frame.
    pub normal: Vector3<f64>,
    /// The same normal in the palm frame.
    pub normal_palm: Vector3<f64>,
}

impl TipContact {
    /// No contact.
    pub const NONE: TipContact = TipContact {
        penetration: 0.0,
        elastic: 0.0,
        force: 0.0,
        point: Point3::new(0.0, 0.0, 0.0),
        normal: Vector3::new(0.0, 0.0, 0.0),
        normal_palm: Vector3::new(0.0, 0.0, 0.0),
    };

    /// True when the tip presses on the ball (positive force).
    pub fn touching(&self) -> bool {
        self.force > 0.0
    }
}

/// How much of a dent in direction `dent_dir` lies under a tip in direction
/// `dir` (both unit, from the ball centre): all of it within 25 degrees,
/// none beyond 45, linear in the cosine between.
fn dent_weight(dir: &Vector3<f64>, dent_dir: &Vector3<f64>) -> f64 {
    const COS_FULL: f64 = 0.906_307_787_036_649_9; // cos 25 deg
    const COS_NONE: f64 = std::f64::consts::FRAC_1_SQRT_2; // cos 45 deg
    ((dir.dot(dent_dir) - COS_NONE) / (COS_FULL - COS_NONE)).clamp(0.0, 1.0)
}

impl Ball {
    pub(crate) fn new(centre: Point3<f64>, radius: f64) -> Self {
        Self { centre, radius, dents: [0.0; TACTILE_TIPS], dent_directions: [Vector3::z(); TACTILE_TIPS] }
    }

    /// Contacts for `pose`, updating dents and pushing the ball; returns the
    /// contact of each tip.
    pub(crate) fn interact(
        &mut self,
        params: &BallParams,
        tips: &[TipGeometry; TACTILE_TIPS],
        pose: &HandPose,
    ) -> [TipContact; TACTILE_TIPS] {
        let mut contacts = [TipContact::NONE; TACTILE_TIPS];
        let mut net = Vector3::zeros();
        let mut touching = 0usize;
        for (i, finger) in Finger::ALL.into_iter().enumerate() {
            let frame = pose.fingertip_frame(finger);
            let tip = &tips[i];
            let c = frame.inverse_transform_point(&self.centre);
            let on_axis = tip.closest_on_axis(&c);
            let v = c - on_axis;
            let dist = v.norm();
            let penetration = self.radius + tip.radius - dist;
            if penetration <= 0.0 || dist < 1e-9 {
                continue;
            }
            let normal = v / dist;
            let normal_palm = frame.rotation * normal;
            // Direction from the ball centre towards the tip (palm frame).
            let from_centre = -normal_palm;
            let dent_here = self.dents[i] * dent_weight(&from_centre, &self.dent_directions[i]);
            let mut elastic = penetration - dent_here;
            if elastic > params.yield_depth {
                self.dents[i] = penetration - params.yield_depth;
                self.dent_directions[i] = from_centre;
                elastic = params.yield_depth;
            }
            if elastic <= 0.0 {
                continue;
            }
            let force = params.stiffness * elastic;
            contacts[i] = TipContact { penetration, elastic, force, point: on_axis + normal * tip.radius, normal, normal_palm };
            net += normal_palm * force;
            touching += 1;
        }
        let f = net.norm();
        if touching > 0 && f > params.slip_force && params.stiffness > 0.0 {
            // Slide until the excess is gone (half of it per substep, for a
            // smooth response when several tips share the push).
            let shift = 0.5 * (f - params.slip_force) / (params.stiffness * touching as f64);
            self.centre += net / f * shift;
        }
        contacts
    }
}
