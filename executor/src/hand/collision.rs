//! Self-collision check of the capsule/sphere/box model in [`super::geometry`].
//!
//! Distances are computed by parry3d. A capsule is a segment swept by a ball
//! and a sphere is a point swept by a ball, so the signed distance between two
//! rounded shapes is `distance(core_a, core_b) - r_a - r_b`, where a core is
//! parry's [`Segment`] (a capsule's `segment`), a zero-radius [`Ball`] (a
//! point) or a [`Cuboid`]. This is exact when positive and, unlike parry's
//! `distance` (0 for any overlap), also gives a penetration depth. Segment vs
//! segment and point vs anything are closed form in parry; segment vs box
//! goes through parry's GJK.
//!
//! Units: parry is fed **millimetres**. parry3d (f32) uses absolute
//! tolerances of the order of `f32::EPSILON` in its closed forms and GJK,
//! sized for objects about one unit across. With the hand's 1-5 cm links in
//! metres, parry 0.25.3 misreports badly: its segment-segment routine treats
//! segments less than ~40 degrees apart as parallel (its denominator
//! `|d1|^2 |d2|^2 sin^2` falls under the epsilon) and returns a non-minimal
//! pair, and GJK stops early (neighbouring fingertips offset 4 mm along their
//! axes read 6.0 mm instead of 2.8 mm; thumb middle to palm reads 30 mm
//! instead of 19 mm between cores). In millimetres links are 10-50 units and
//! every query agrees with an independent f64 oracle to well under a
//! micrometre (see the tests). Reports are in metres.
//!
//! Hot path: forward kinematics, place the 23 primitives, then walk a
//! precomputed pair table (ordered closest-first at q = 0) with an AABB lower
//! bound that skips pairs which can neither collide nor beat the current
//! minimum (branch and bound, so `min_distance` is still exact). Nothing is
//! allocated unless a pair collides.

use nalgebra::{Isometry3, Point3, Translation3, Vector3};
use parry3d::query;
use parry3d::shape::{Ball, Cuboid, Segment, Shape};
#[cfg(test)]
use parry3d::shape::Capsule;
use thiserror::Error;

use super::actuators::{ACTUATOR_COUNT, ActuatorVector, SplitPolicy, actuators_to_joints};
use super::geometry::{LINK_COUNT, LINK_TABLE, LinkName, Primitive};
use super::joints::{Joint, JointVector};
use super::kinematics::{HandPose, Kinematics};

/// Total number of primitives in the model (7 palm boxes + 16 rounded shapes).
const PRIMITIVE_COUNT: usize = {
    let mut n = 0;
    let mut i = 0;
    while i < LINK_COUNT {
        n += LINK_TABLE[i].primitives.len();
        i += 1;
    }
    n
};

/// Why a collision query could not be answered.
#[derive(Debug, Clone, Copy, PartialEq, Error)]
pub enum CollisionError {
    /// A joint position is NaN or infinite.
    #[error("joint {} is not finite ({value})", joint.name())]
    NonFiniteJoint {
        /// The joint.
        joint: Joint,
        /// Its value.
        value: f64,
    },
    /// An actuator position is NaN or infinite.
    #[error("actuator {index} is not finite ({value})")]
    NonFiniteActuator {
        /// Index in hand order.
        index: usize,
        /// Its value.
        value: f64,
    },
    /// The margin is negative or not finite.
    #[error("collision margin must be finite and >= 0, got {0}")]
    InvalidMargin(f64),
}

/// The distance between two bodies.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairDistance {
    /// First body.
    pub a: LinkName,
    /// Second body.
    pub b: LinkName,
    /// Signed surface distance (m); negative = penetration depth.
    pub distance: f64,
}

/// Result of one configuration check.
#[derive(Debug, Clone, PartialEq)]
pub struct CollisionReport {
    /// Smallest signed distance over all checked pairs (m).
    pub min_distance: f64,
    /// The pair that achieves `min_distance`.
    pub closest_pair: (LinkName, LinkName),
    /// Every pair closer than the margin, in pair-table order.
    pub colliding_pairs: Vec<PairDistance>,
}

impl CollisionReport {
    /// True when at least one pair is closer than the margin.
    pub fn collides(&self) -> bool {
        !self.colliding_pairs.is_empty()
    }
}

/// Results for both ends of the J1/J2 split of an actuator configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct SplitReport {
    /// `J1 = J2 = J0/2`.
    pub equal: CollisionReport,
    /// `J2 = min(J0, pi/2)`, `J1 = J0 - J2`.
    pub middle_first: CollisionReport,
}

impl SplitReport {
    /// The report for one split end.
    pub fn get(&self, policy: SplitPolicy) -> &CollisionReport {
        match policy {
            SplitPolicy::Equal => &self.equal,
            SplitPolicy::MiddleFirst => &self.middle_first,
        }
    }

    /// The worse end: the smaller minimum distance (ties go to `Equal`). A
    /// colliding end always has the smaller minimum, so it is always chosen.
    pub fn worse(&self) -> (SplitPolicy, &CollisionReport) {
        if self.middle_first.min_distance < self.equal.min_distance {
            (SplitPolicy::MiddleFirst, &self.middle_first)
        } else {
            (SplitPolicy::Equal, &self.equal)
        }
    }

    /// True when either end collides.
    pub fn collides(&self) -> bool {
        self.equal.collides() || self.middle_first.collides()
    }
}

/// A primitive's core (the shape without its rounding radius), link frame.
#[derive(Debug, Clone, Copy)]
enum LocalCore {
    Point(Point3<f64>),
    Segment(Point3<f64>, Point3<f64>),
    Cuboid(Point3<f64>, Vector3<f64>),
}

#[derive(Debug, Clone, Copy)]
struct LocalPrimitive {
    link: usize,
    /// Core geometry in the link frame (m).
    core: LocalCore,
    /// Rounding radius (mm).
    radius_mm: f32,
}

/// A primitive's core placed in the palm frame (f32 millimetres, for parry).
#[derive(Debug, Clone, Copy)]
enum WorldCore {
    Point(Isometry3<f32>),
    Segment(Segment),
    Cuboid(Isometry3<f32>, Cuboid),
}

#[derive(Debug, Clone, Copy)]
struct WorldPrimitive {
    core: WorldCore,
    /// Rounding radius (mm).
    radius: f32,
    /// AABB of the rounded shape (core grown by `radius`), mm.
    lo: [f32; 3],
    hi: [f32; 3],
}

impl WorldPrimitive {
    const EMPTY: WorldPrimitive = WorldPrimitive {
        core: WorldCore::Point(Isometry3 {
            rotation: nalgebra::UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(
                1.0, 0.0, 0.0, 0.0,
            )),
            translation: Translation3 { vector: Vector3::new(0.0, 0.0, 0.0) },
        }),
        radius: 0.0,
        lo: [0.0; 3],
        hi: [0.0; 3],
    };
}

/// Euclidean gap between two AABBs: a lower bound on the distance between
/// anything inside them. `-inf` when they overlap (no bound on penetration).
fn aabb_gap(a: &WorldPrimitive, b: &WorldPrimitive) -> f32 {
    let mut sq = 0.0f32;
    let mut separated = false;
    for k in 0..3 {
        let g = (b.lo[k] - a.hi[k]).max(a.lo[k] - b.hi[k]);
        if g > 0.0 {
            sq += g * g;
            separated = true;
        }
    }
    if separated { sq.sqrt() } else { f32::NEG_INFINITY }
}

/// Millimetres per metre: parry works in millimetres (see the module docs).
const MM_PER_M: f64 = 1000.0;

/// A point in metres (f64) to parry's millimetres (f32).
fn mm(p: &Point3<f64>) -> Point3<f32> {
    let p = p * MM_PER_M;
    Point3::new(p.x as f32, p.y as f32, p.z as f32)
}

/// A distance in parry's millimetres back to metres.
fn metres(d_mm: f32) -> f64 {
    f64::from(d_mm) / MM_PER_M
}

/// The precomputed collision model: kinematics, primitives and pair table.
#[derive(Debug, Clone)]
pub struct CollisionModel {
    kinematics: Kinematics,
    primitives: [LocalPrimitive; PRIMITIVE_COUNT],
    /// Primitive index range `[start, end)` of each link.
    link_range: [(usize, usize); LINK_COUNT],
    /// The checked pairs (all but the skipped ones), closest-first at q = 0.
    pairs: Vec<(LinkName, LinkName)>,
    /// A point, as parry sees it.
    point: Ball,
}

impl Default for CollisionModel {
    fn default() -> Self {
        Self::new()
    }
}

impl CollisionModel {
    /// Builds the model from [`LINK_TABLE`] and orders the pair table.
    pub fn new() -> Self {
        let mut primitives = [LocalPrimitive {
            link: 0,
            core: LocalCore::Point(Point3::origin()),
            radius_mm: 0.0,
        }; PRIMITIVE_COUNT];
        let mut link_range = [(0, 0); LINK_COUNT];
        let mut n = 0;
        for (link, row) in LINK_TABLE.iter().enumerate() {
            let start = n;
            for prim in row.primitives {
                let v = |p: &[f64; 3]| Point3::new(p[0], p[1], p[2]);
                let (core, radius) = match prim {
                    Primitive::Sphere { center, radius } => (LocalCore::Point(v(center)), *radius),
                    Primitive::Capsule { a, b, radius } => {
                        (LocalCore::Segment(v(a), v(b)), *radius)
                    }
                    Primitive::Box { center, size } => (
                        LocalCore::Cuboid(
                            v(center),
                            Vector3::new(0.5 * size[0], 0.5 * size[1], 0.5 * size[2]),
                        ),
                        0.0,
                    ),
                };
                primitives[n] = LocalPrimitive { link, core, radius_mm: (radius * MM_PER_M) as f32 };
                n += 1;
            }
            link_range[link] = (start, n);
        }
        let mut pairs = Vec::new();
        for (i, &a) in LinkName::ALL.iter().enumerate() {
            for &b in &LinkName::ALL[i + 1..] {
                if !LinkName::is_skipped_pair(a, b) {
                    pairs.push((a, b));
                }
            }
        }
        let mut model = Self {
            kinematics: Kinematics::new(),
            primitives,
            link_range,
            pairs,
            point: Ball::new(0.0),
        };
        // Closest-first at q = 0 so that the branch-and-bound bound tightens
        // on the first few pairs (neighbouring fingers) in typical poses.
        let world = model.place(&model.kinematics.forward(&[0.0; Joint::ALL.len()]));
        let mut keyed: Vec<(f32, (LinkName, LinkName))> =
            model.pairs.iter().map(|&(a, b)| (model.link_distance(&world, a, b), (a, b))).collect();
        keyed.sort_by(|x, y| x.0.total_cmp(&y.0));
        model.pairs = keyed.into_iter().map(|(_, p)| p).collect();
        model
    }

    /// The kinematics the model uses (for callers that also want frames).
    pub fn kinematics(&self) -> &Kinematics {
        &self.kinematics
    }

    /// The checked pairs (every pair except parent-child and palm-proximal).
    pub fn checked_pairs(&self) -> &[(LinkName, LinkName)] {
        &self.pairs
    }

    /// Checks one joint configuration (observation order). A pair collides
    /// when its signed distance is below `margin` (m).
    pub fn check(&self, joints: &JointVector, margin: f64) -> Result<CollisionReport, CollisionError> {
        validate_margin(margin)?;
        validate_joints(joints)?;
        Ok(self.check_unchecked(joints, (margin * MM_PER_M) as f32))
    }

    /// Checks an actuator configuration (hand order) at both ends of every
    /// finger's J1/J2 split: equal and middle-first.
    pub fn check_actuators(
        &self,
        actuators: &ActuatorVector,
        margin: f64,
    ) -> Result<SplitReport, CollisionError> {
        validate_margin(margin)?;
        for (index, &value) in actuators.iter().enumerate().take(ACTUATOR_COUNT) {
            if !value.is_finite() {
                return Err(CollisionError::NonFiniteActuator { index, value });
            }
        }
        let m = (margin * MM_PER_M) as f32;
        let equal = self.check_unchecked(&actuators_to_joints(actuators, SplitPolicy::Equal), m);
        let middle_first =
            self.check_unchecked(&actuators_to_joints(actuators, SplitPolicy::MiddleFirst), m);
        Ok(SplitReport { equal, middle_first })
    }

    /// Signed distance between two bodies, no broad phase (for tests and tools).
    /// Returns `None` for a skipped pair.
    pub fn distance_between(
        &self,
        joints: &JointVector,
        a: LinkName,
        b: LinkName,
    ) -> Result<Option<f64>, CollisionError> {
        validate_joints(joints)?;
        if LinkName::is_skipped_pair(a, b) {
            return Ok(None);
        }
        let world = self.place(&self.kinematics.forward(joints));
        Ok(Some(metres(self.link_distance(&world, a, b))))
    }

    fn check_unchecked(&self, joints: &JointVector, margin_mm: f32) -> CollisionReport {
        let world = self.place(&self.kinematics.forward(joints));
        self.sweep(&world, margin_mm)
    }

    /// Places every primitive in the palm frame.
    fn place(&self, pose: &HandPose) -> [WorldPrimitive; PRIMITIVE_COUNT] {
        let mut world = [WorldPrimitive::EMPTY; PRIMITIVE_COUNT];
        for (out, prim) in world.iter_mut().zip(self.primitives.iter()) {
            let iso = pose.frame(LINK_TABLE[prim.link].frame);
            let r = prim.radius_mm;
            *out = match prim.core {
                LocalCore::Point(c) => {
                    let c = mm(&(iso * c));
                    WorldPrimitive {
                        core: WorldCore::Point(Isometry3::translation(c.x, c.y, c.z)),
                        radius: r,
                        lo: [c.x - r, c.y - r, c.z - r],
                        hi: [c.x + r, c.y + r, c.z + r],
                    }
                }
                LocalCore::Segment(a, b) => {
                    let (a, b) = (mm(&(iso * a)), mm(&(iso * b)));
                    WorldPrimitive {
                        core: WorldCore::Segment(Segment::new(a, b)),
                        radius: r,
                        lo: [a.x.min(b.x) - r, a.y.min(b.y) - r, a.z.min(b.z) - r],
                        hi: [a.x.max(b.x) + r, a.y.max(b.y) + r, a.z.max(b.z) + r],
                    }
                }
                LocalCore::Cuboid(c, half) => {
                    let placed = iso * Translation3::from(c.coords);
                    let half = half * MM_PER_M;
                    let extent = placed.rotation.to_rotation_matrix().matrix().abs() * half;
                    let t = placed.translation.vector * MM_PER_M;
                    let mut pose = placed.cast::<f32>();
                    pose.translation.vector = t.cast::<f32>();
                    WorldPrimitive {
                        core: WorldCore::Cuboid(pose, Cuboid::new(half.cast::<f32>())),
                        radius: 0.0,
                        lo: std::array::from_fn(|k| (t[k] - extent[k]) as f32),
                        hi: std::array::from_fn(|k| (t[k] + extent[k]) as f32),
                    }
                }
            };
        }
        world
    }

    /// The core as parry sees it: a pose and a shape.
    fn parry_core<'a>(&'a self, prim: &'a WorldPrimitive) -> (Isometry3<f32>, &'a dyn Shape) {
        match &prim.core {
            WorldCore::Point(iso) => (*iso, &self.point),
            WorldCore::Segment(seg) => (Isometry3::identity(), seg),
            WorldCore::Cuboid(iso, cuboid) => (*iso, cuboid),
        }
    }

    /// Signed distance (mm) between two primitives. If parry ever refused a shape
    /// pair, report `-inf` (a collision): fail safe, never fail open.
    fn primitive_distance(&self, a: &WorldPrimitive, b: &WorldPrimitive) -> f32 {
        let (ia, sa) = self.parry_core(a);
        let (ib, sb) = self.parry_core(b);
        match query::distance(&ia, sa, &ib, sb) {
            Ok(d) => d - a.radius - b.radius,
            Err(_) => f32::NEG_INFINITY,
        }
    }

    /// Exact link-pair distance (mm): minimum over primitive pairs, no pruning.
    fn link_distance(&self, world: &[WorldPrimitive; PRIMITIVE_COUNT], a: LinkName, b: LinkName) -> f32 {
        let (a0, a1) = self.link_range[a as usize];
        let (b0, b1) = self.link_range[b as usize];
        let mut best = f32::INFINITY;
        for pa in &world[a0..a1] {
            for pb in &world[b0..b1] {
                best = best.min(self.primitive_distance(pa, pb));
            }
        }
        best
    }

    /// Branch-and-bound walk of the pair table (margin and work in mm).
    fn sweep(&self, world: &[WorldPrimitive; PRIMITIVE_COUNT], margin: f32) -> CollisionReport {
        let mut best = f32::INFINITY;
        let mut best_pair = (LinkName::Palm, LinkName::Palm);
        let mut colliding = Vec::new();
        for &(a, b) in &self.pairs {
            // A pair matters if it may collide or may become the new minimum.
            let threshold = best.max(margin);
            let (a0, a1) = self.link_range[a as usize];
            let (b0, b1) = self.link_range[b as usize];
            let mut pair_min = f32::INFINITY;
            for pa in &world[a0..a1] {
                for pb in &world[b0..b1] {
                    if aabb_gap(pa, pb) >= threshold.min(pair_min) {
                        continue;
                    }
                    pair_min = pair_min.min(self.primitive_distance(pa, pb));
                }
            }
            if pair_min < margin {
                colliding.push(PairDistance { a, b, distance: metres(pair_min) });
            }
            if pair_min < best {
                best = pair_min;
                best_pair = (a, b);
            }
        }
        CollisionReport {
            min_distance: metres(best),
            closest_pair: best_pair,
            colliding_pairs: colliding,
        }
    }
}

fn validate_margin(margin: f64) -> Result<(), CollisionError> {
    if margin.is_finite() && margin >= 0.0 {
        Ok(())
    } else {
        Err(CollisionError::InvalidMargin(margin))
    }
}

fn validate_joints(joints: &JointVector) -> Result<(), CollisionError> {
    for joint in Joint::ALL {
        let value = joints[joint.index()];
        if !value.is_finite() {
            return Err(CollisionError::NonFiniteJoint { joint, value });
        }
    }
    Ok(())
}

/// The model's primitives as full parry shapes (`Capsule`, `Ball`, `Cuboid`)
/// in the palm frame, every length multiplied by `scale`, for cross-checking
/// the core decomposition against parry's own shapes in tests.
#[cfg(test)]
fn full_shapes(
    model: &CollisionModel,
    joints: &JointVector,
    scale: f64,
) -> Vec<(usize, Isometry3<f32>, Box<dyn Shape>)> {
    let pose = model.kinematics.forward(joints);
    let s = |p: &Point3<f64>| {
        let p = p * scale;
        Point3::new(p.x as f32, p.y as f32, p.z as f32)
    };
    model
        .primitives
        .iter()
        .map(|prim| {
            let frame = pose.frame(LINK_TABLE[prim.link].frame);
            let mut iso = frame.cast::<f32>();
            iso.translation.vector = (frame.translation.vector * scale).cast::<f32>();
            let r = (f64::from(prim.radius_mm) / MM_PER_M * scale) as f32;
            let (local, shape): (Isometry3<f32>, Box<dyn Shape>) = match prim.core {
                LocalCore::Point(c) => {
                    let c = s(&c);
                    (Isometry3::translation(c.x, c.y, c.z), Box::new(Ball::new(r)))
                }
                LocalCore::Segment(a, b) => (Isometry3::identity(), Box::new(Capsule::new(s(&a), s(&b), r))),
                LocalCore::Cuboid(c, h) => {
                    let c = s(&c);
                    let h = (h * scale).cast::<f32>();
                    (Isometry3::translation(c.x, c.y, c.z), Box::new(Cuboid::new(h)))
                }
            };
            (prim.link, iso * local, shape)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hand::actuators::{Actuator, joints_to_actuators};
    use crate::hand::joints::JOINT_COUNT;
    use LinkName as L;

    const ZERO: JointVector = [0.0; JOINT_COUNT];
    const MARGIN: f64 = 0.001;

    fn q_from(pairs: &[(Joint, f64)]) -> JointVector {
        let mut q = ZERO;
        for &(j, v) in pairs {
            q[j.index()] = v;
        }
        q
    }

    fn dist(model: &CollisionModel, q: &JointVector, a: L, b: L) -> f64 {
        model.distance_between(q, a, b).expect("finite").expect("checked pair")
    }

    fn has_pair(report: &CollisionReport, a: L, b: L) -> bool {
        report
            .colliding_pairs
            .iter()
            .any(|p| (p.a == a && p.b == b) || (p.a == b && p.b == a))
    }

    #[test]
    fn pair_table_size() {
        // 17 bodies -> 136 pairs, minus 16 parent-child and 4 palm-proximal.
        assert_eq!(CollisionModel::new().checked_pairs().len(), 116);
        assert_eq!(PRIMITIVE_COUNT, 23);
    }

    /// Doc sanity: at q = 0 nothing touches.
    #[test]
    fn zero_pose_is_free() {
        let model = CollisionModel::new();
        let report = model.check(&ZERO, 0.0).expect("valid");
        assert!(!report.collides(), "{report:?}");
        assert!(report.min_distance > 0.0);
        let report = model.check(&ZERO, MARGIN).expect("valid");
        assert!(!report.collides(), "{report:?}");
    }

    /// Doc sanity: neighbouring proximals 4.0 mm, neighbouring fingertips 2.8 mm.
    #[test]
    fn zero_pose_neighbour_clearances() {
        let model = CollisionModel::new();
        for (a, b) in [(L::FfProximal, L::MfProximal), (L::MfProximal, L::RfProximal)] {
            let d = dist(&model, &ZERO, a, b);
            assert!((d - 0.0040).abs() < 1e-4, "{a}-{b}: {d}");
        }
        for (a, b) in [(L::FfDistal, L::MfDistal), (L::MfDistal, L::RfDistal)] {
            let d = dist(&model, &ZERO, a, b);
            assert!((d - 0.0028).abs() < 1e-4, "{a}-{b}: {d}");
        }
        // The fingertips are the closest pair of the whole hand at q = 0.
        let report = model.check(&ZERO, MARGIN).expect("valid");
        assert!((report.min_distance - 0.0028).abs() < 1e-4, "{report:?}");
        let (a, b) = report.closest_pair;
        assert!(matches!((a, b), (L::FfDistal, L::MfDistal) | (L::MfDistal, L::RfDistal)));
    }

    /// Doc sanity: FFJ4 = +20 deg with the rest at 0 hits the middle finger.
    #[test]
    fn ffj4_20_degrees_hits_middle_finger() {
        let model = CollisionModel::new();
        let q = q_from(&[(Joint::FFJ4, 20f64.to_radians())]);
        let report = model.check(&q, 0.0).expect("valid");
        assert!(report.collides());
        assert!(has_pair(&report, L::FfProximal, L::MfProximal), "{report:?}");
        assert!(report.colliding_pairs.iter().all(|p| p.distance < 0.0));
        let (a, b) = report.closest_pair;
        let names = [a.name(), b.name()];
        assert!(names.iter().any(|n| n.starts_with("ff")) && names.iter().any(|n| n.starts_with("mf")));
        // Spreading the other way (negative) is free.
        let q = q_from(&[(Joint::FFJ4, -20f64.to_radians())]);
        assert!(!model.check(&q, MARGIN).expect("valid").collides());
    }

    /// Doc sanity: the thumb can reach the palm. Opposed and curled
    /// (THJ5 0.7, THJ4 1.2, THJ2 0.6, THJ1 1.5) the thumb tip sinks into the
    /// palm boxes, and the palm is the only thing it hits.
    #[test]
    fn thumb_reaches_palm() {
        let model = CollisionModel::new();
        let q = q_from(&[(Joint::THJ5, 0.7), (Joint::THJ4, 1.2), (Joint::THJ2, 0.6), (Joint::THJ1, 1.5)]);
        let report = model.check(&q, MARGIN).expect("valid");
        assert!(has_pair(&report, L::Palm, L::ThDistal), "{report:?}");
        assert!(
            report.colliding_pairs.iter().all(|p| p.a == L::Palm || p.b == L::Palm),
            "{report:?}"
        );
        assert!(report.min_distance < 0.0);
        assert!(report.closest_pair == (L::Palm, L::ThDistal));
    }

    /// Doc sanity: the thumb can reach the first finger. Swung across at
    /// THJ5 -0.17, THJ4 0, THJ2 0.69, THJ1 1.0 the thumb tip hits the first
    /// finger's proximal.
    #[test]
    fn thumb_reaches_first_finger() {
        let model = CollisionModel::new();
        let q = q_from(&[(Joint::THJ5, -0.17), (Joint::THJ4, 0.0), (Joint::THJ2, 0.69), (Joint::THJ1, 1.0)]);
        let report = model.check(&q, MARGIN).expect("valid");
        assert!(has_pair(&report, L::FfProximal, L::ThDistal), "{report:?}");
    }

    /// Distance between two convex sets each given by a point map over
    /// `[0, 1]^k` (k = 0 or 1), by nested ternary search: the distance is
    /// jointly convex in the parameters, so this converges to the exact
    /// minimum. Boxes are handled by an exact point-to-box distance.
    fn oracle_core_distance(a: &LocalCore, fa: &Isometry3<f64>, b: &LocalCore, fb: &Isometry3<f64>) -> f64 {
        fn ternary(f: impl Fn(f64) -> f64) -> f64 {
            let (mut lo, mut hi) = (0.0f64, 1.0f64);
            for _ in 0..80 {
                let m1 = lo + (hi - lo) / 3.0;
                let m2 = hi - (hi - lo) / 3.0;
                if f(m1) <= f(m2) { hi = m2 } else { lo = m1 }
            }
            f(0.5 * (lo + hi)).min(f(0.0)).min(f(1.0))
        }
        // Point on a core at parameter t (points ignore t).
        fn at(core: &LocalCore, f: &Isometry3<f64>, t: f64) -> Option<Point3<f64>> {
            match core {
                LocalCore::Point(c) => Some(f * c),
                LocalCore::Segment(p, q) => Some(f * (p + (q - p) * t)),
                LocalCore::Cuboid(..) => None,
            }
        }
        fn to_box(p: &Point3<f64>, core: &LocalCore, f: &Isometry3<f64>) -> f64 {
            let LocalCore::Cuboid(c, h) = core else { return f64::NAN };
            let local = f.inverse_transform_point(p) - c;
            let out = Vector3::new(
                (local.x.abs() - h.x).max(0.0),
                (local.y.abs() - h.y).max(0.0),
                (local.z.abs() - h.z).max(0.0),
            );
            out.norm()
        }
        let d = |s: f64, t: f64| -> f64 {
            match (at(a, fa, s), at(b, fb, t)) {
                (Some(p), Some(q)) => (p - q).norm(),
                (Some(p), None) => to_box(&p, b, fb),
                (None, Some(q)) => to_box(&q, a, fa),
                (None, None) => f64::NAN,
            }
        };
        ternary(|s| ternary(|t| d(s, t)))
    }

    fn spread_poses(count: u32, a: f64, b: f64) -> Vec<JointVector> {
        (0..count)
            .map(|k| {
                std::array::from_fn(|i| {
                    let l = Joint::ALL[i].limits();
                    let t = (f64::from(k) * a + i as f64 * b).fract();
                    l.lower + t * (l.upper - l.lower)
                })
            })
            .collect()
    }

    /// Every pair distance matches an independent oracle (nested ternary
    /// search, no parry, f64) to 1 micrometre, in 60 poses across the ranges.
    #[test]
    fn agrees_with_independent_oracle() {
        let model = CollisionModel::new();
        let mut poses = vec![ZERO];
        poses.extend(spread_poses(60, 0.618_034, 0.414_213));
        for q in &poses {
            let pose = model.kinematics.forward(q);
            for &(a, b) in model.checked_pairs() {
                let (a0, a1) = model.link_range[a as usize];
                let (b0, b1) = model.link_range[b as usize];
                let mut want = f64::INFINITY;
                for pa in &model.primitives[a0..a1] {
                    for pb in &model.primitives[b0..b1] {
                        let fa = pose.frame(LINK_TABLE[pa.link].frame);
                        let fb = pose.frame(LINK_TABLE[pb.link].frame);
                        let core = oracle_core_distance(&pa.core, fa, &pb.core, fb);
                        want = want.min(core - metres(pa.radius_mm) - metres(pb.radius_mm));
                    }
                }
                let got = dist(&model, q, a, b);
                assert!((got - want).abs() < 1e-6, "{a}-{b}: got {got}, oracle {want}, q {q:?}");
            }
        }
    }

    /// The core decomposition agrees with parry's `distance` (GJK) on the
    /// full `Capsule`/`Ball`/`Cuboid` shapes, built in millimetres. GJK on
    /// rounded shapes stops at a relative tolerance of about 1e-3, hence the
    /// looser bound than against the oracle.
    #[test]
    fn agrees_with_parry_full_shapes() {
        const SCALE: f64 = MM_PER_M;
        let model = CollisionModel::new();
        let mut poses = vec![ZERO];
        poses.extend(spread_poses(30, 0.754_877, 0.569_840));
        let mut compared = 0;
        for q in &poses {
            let full = full_shapes(&model, q, SCALE);
            for &(a, b) in model.checked_pairs() {
                let mut want = f32::INFINITY;
                for (la, ia, sa) in full.iter().filter(|s| s.0 == a as usize) {
                    for (_, ib, sb) in full.iter().filter(|s| s.0 == b as usize) {
                        let _ = la;
                        let d = query::distance(ia, sa.as_ref(), ib, sb.as_ref()).expect("supported");
                        want = want.min(d);
                    }
                }
                let want = f64::from(want) / SCALE;
                let got = dist(&model, q, a, b);
                if want > 1e-4 {
                    let tolerance = 1e-7 + 2e-3 * want;
                    assert!((got - want).abs() < tolerance, "{a}-{b}: core {got} vs parry {want}");
                    compared += 1;
                } else {
                    // parry reports 0 for any overlap; ours is signed.
                    assert!(got < 1e-4 + 2e-6, "{a}-{b}: core {got} vs parry {want}");
                }
            }
        }
        assert!(compared > 1000, "{compared}");
    }

    /// The branch-and-bound sweep reports the same minimum and the same
    /// colliding set as an exhaustive walk.
    #[test]
    fn sweep_matches_exhaustive() {
        let model = CollisionModel::new();
        for (k, q) in spread_poses(300, 0.754_877, 0.569_840).iter().enumerate() {
            for margin in [0.0, MARGIN, 0.005] {
                let report = model.check(q, margin).expect("valid");
                let mut min = f64::INFINITY;
                let mut colliding = 0;
                for &(a, b) in model.checked_pairs() {
                    let d = dist(&model, q, a, b);
                    min = min.min(d);
                    if d < margin {
                        colliding += 1;
                    }
                }
                assert_eq!(report.min_distance, min, "pose {k}");
                assert_eq!(report.colliding_pairs.len(), colliding, "pose {k}");
                let (a, b) = report.closest_pair;
                assert_eq!(dist(&model, q, a, b), min);
            }
        }
    }

    /// Both ends of the J1/J2 split are evaluated. First finger FFJ3 0.1,
    /// FFJ0 1.2; middle finger MFJ3 0.8, MFJ4 -0.14 (leaning toward the first
    /// finger). Equal split (J1 = J2 = 0.6) clears the middle finger;
    /// middle-first (J2 = 1.2, J1 = 0) drives the first fingertip into it.
    #[test]
    fn both_split_ends_are_evaluated() {
        let model = CollisionModel::new();
        let mut act = [0.0; ACTUATOR_COUNT];
        act[Actuator::FFJ3.index()] = 0.1;
        act[Actuator::FFJ0.index()] = 1.2;
        act[Actuator::MFJ3.index()] = 0.8;
        act[Actuator::MFJ4.index()] = -0.14;
        let report = model.check_actuators(&act, MARGIN).expect("valid");
        assert!(!report.equal.collides(), "{report:?}");
        assert!(report.middle_first.collides(), "{report:?}");
        assert!(has_pair(&report.middle_first, L::FfDistal, L::MfDistal)
            || has_pair(&report.middle_first, L::FfDistal, L::MfMiddle), "{report:?}");
        assert!(report.collides());
        let (policy, worst) = report.worse();
        assert_eq!(policy, SplitPolicy::MiddleFirst);
        assert!(worst.collides());
        // Each end matches a direct joint-space check of that split.
        for policy in SplitPolicy::BOTH {
            let q = actuators_to_joints(&act, policy);
            assert_eq!(&model.check(&q, MARGIN).expect("valid"), report.get(policy));
            assert_eq!(joints_to_actuators(&q), act);
        }
    }

    #[test]
    fn rejects_non_finite_input_and_bad_margin() {
        let model = CollisionModel::new();
        let q = q_from(&[(Joint::MFJ3, f64::NAN)]);
        assert!(matches!(
            model.check(&q, MARGIN),
            Err(CollisionError::NonFiniteJoint { joint: Joint::MFJ3, .. })
        ));
        assert_eq!(model.check(&ZERO, -0.001), Err(CollisionError::InvalidMargin(-0.001)));
        let mut act = [0.0; ACTUATOR_COUNT];
        act[3] = f64::INFINITY;
        assert!(matches!(
            model.check_actuators(&act, MARGIN),
            Err(CollisionError::NonFiniteActuator { index: 3, .. })
        ));
    }
}
