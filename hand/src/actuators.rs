//! The 13 actuators of the Shadow Hand Lite and the joint <-> actuator maps.
//!
//! In each finger one motor drives J1 (distal) and J2 (middle) together; its
//! command is `J0 = J1 + J2`. The host never decides how J0 splits: a loopback
//! tendon keeps `J1 <= J2`, so for a commanded J0 every split with
//! `J2 in [J0/2, min(J0, pi/2)]` is reachable. [`SplitPolicy`] names the two
//! ends of that range so that a conservative check can evaluate both.

use std::f64::consts::{FRAC_PI_2, PI};

use super::joints::{JOINT_COUNT, Joint, JointVector};
use super::limits::Limits;

/// Number of actuators.
pub const ACTUATOR_COUNT: usize = 13;

/// Actuator positions in [`Actuator::ALL`] order (rad).
pub type ActuatorVector = [f64; ACTUATOR_COUNT];

/// One actuator, in Shadow's controller order (the discriminant is the index
/// in an [`ActuatorVector`]; it is *not* a wire order, which a server must
/// declare by name, see [`super::ActuatorMap`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[allow(missing_docs)]
pub enum Actuator {
    FFJ0 = 0,
    FFJ3,
    FFJ4,
    MFJ0,
    MFJ3,
    MFJ4,
    RFJ0,
    RFJ3,
    RFJ4,
    THJ1,
    THJ2,
    THJ4,
    THJ5,
}

/// How an actuator moves the sensed joints.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Drive {
    /// The actuator position is one joint's position.
    Direct(Joint),
    /// The actuator position is `distal + middle` (J0 = J1 + J2).
    Coupled {
        /// The finger's J1.
        distal: Joint,
        /// The finger's J2.
        middle: Joint,
    },
}

/// Static facts about one actuator, one row of [`ACTUATOR_TABLE`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActuatorInfo {
    /// The actuator this row describes (row index == `actuator as usize`).
    pub actuator: Actuator,
    /// Shadow's name, e.g. `"FFJ0"`.
    pub name: &'static str,
    /// Shadow's motor index (kept for logs that must match Shadow's tools).
    pub motor: u8,
    /// Which joints it moves.
    pub drive: Drive,
    /// Position limits (rad). For J0: `[0, pi]`, the sum of the J1 and J2 ranges.
    pub limits: Limits,
    /// Velocity limit (rad/s). For J0 we use 2.0, the limit of each of J1 and
    /// J2 on its own: the tendon may move only one of them (middle-first), so a
    /// faster J0 could drive that one joint past its own URDF limit.
    pub velocity: f64,
}

/// Range of a J0 command: the sum of the J1 and J2 ranges.
const J0_LIMITS: Limits = Limits::new(0.0, PI);
const J0_VELOCITY: f64 = 2.0;

const fn direct(actuator: Actuator, name: &'static str, motor: u8, joint: Joint) -> ActuatorInfo {
    let info = joint.info();
    ActuatorInfo { actuator, name, motor, drive: Drive::Direct(joint), limits: info.limits, velocity: info.velocity }
}

const fn coupled(c: Coupling, name: &'static str, motor: u8) -> ActuatorInfo {
    ActuatorInfo {
        actuator: c.actuator,
        name,
        motor,
        drive: Drive::Coupled { distal: c.distal, middle: c.middle },
        limits: J0_LIMITS,
        velocity: J0_VELOCITY,
    }
}

/// A J0 actuator and the two joints its tendon drives (`J0 = J1 + J2`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Coupling {
    /// The J0 actuator.
    pub actuator: Actuator,
    /// The finger's J1 (distal).
    pub distal: Joint,
    /// The finger's J2 (middle).
    pub middle: Joint,
}

/// The hand's coupling table, the one place it is written: FF, MF, RF.
pub const COUPLINGS: [Coupling; 3] = [
    Coupling { actuator: Actuator::FFJ0, distal: Joint::FFJ1, middle: Joint::FFJ2 },
    Coupling { actuator: Actuator::MFJ0, distal: Joint::MFJ1, middle: Joint::MFJ2 },
    Coupling { actuator: Actuator::RFJ0, distal: Joint::RFJ1, middle: Joint::RFJ2 },
];

/// The actuator table, indexed by `Actuator as usize`.
pub const ACTUATOR_TABLE: [ActuatorInfo; ACTUATOR_COUNT] = [
    coupled(COUPLINGS[0], "FFJ0", 5),
    direct(Actuator::FFJ3, "FFJ3", 6, Joint::FFJ3),
    direct(Actuator::FFJ4, "FFJ4", 15, Joint::FFJ4),
    coupled(COUPLINGS[1], "MFJ0", 2),
    direct(Actuator::MFJ3, "MFJ3", 3, Joint::MFJ3),
    direct(Actuator::MFJ4, "MFJ4", 4, Joint::MFJ4),
    coupled(COUPLINGS[2], "RFJ0", 1),
    direct(Actuator::RFJ3, "RFJ3", 0, Joint::RFJ3),
    direct(Actuator::RFJ4, "RFJ4", 10, Joint::RFJ4),
    direct(Actuator::THJ1, "THJ1", 14, Joint::THJ1),
    direct(Actuator::THJ2, "THJ2", 13, Joint::THJ2),
    direct(Actuator::THJ4, "THJ4", 12, Joint::THJ4),
    direct(Actuator::THJ5, "THJ5", 11, Joint::THJ5),
];

impl Actuator {
    /// All actuators in Shadow's controller order.
    pub const ALL: [Actuator; ACTUATOR_COUNT] = [
        Actuator::FFJ0,
        Actuator::FFJ3,
        Actuator::FFJ4,
        Actuator::MFJ0,
        Actuator::MFJ3,
        Actuator::MFJ4,
        Actuator::RFJ0,
        Actuator::RFJ3,
        Actuator::RFJ4,
        Actuator::THJ1,
        Actuator::THJ2,
        Actuator::THJ4,
        Actuator::THJ5,
    ];

    /// Index of this actuator in an [`ActuatorVector`].
    pub const fn index(self) -> usize {
        self as usize
    }

    /// This actuator's row of [`ACTUATOR_TABLE`].
    pub const fn info(self) -> &'static ActuatorInfo {
        &ACTUATOR_TABLE[self as usize]
    }

    /// Shadow's name, e.g. `"FFJ0"`.
    pub const fn name(self) -> &'static str {
        self.info().name
    }

    /// Position limits.
    pub const fn limits(self) -> Limits {
        self.info().limits
    }

    /// Velocity limit (rad/s).
    pub const fn velocity_limit(self) -> f64 {
        self.info().velocity
    }

    /// Looks an actuator up by its exact (case-sensitive) Shadow name.
    pub fn from_name(name: &str) -> Option<Actuator> {
        ACTUATOR_TABLE.iter().find(|r| r.name == name).map(|r| r.actuator)
    }
}

/// The hand's actuator limits in [`Actuator::ALL`] order.
pub fn actuator_limits() -> [Limits; ACTUATOR_COUNT] {
    ACTUATOR_TABLE.map(|r| r.limits)
}

/// One end of the range of J1/J2 splits reachable for a commanded J0.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SplitPolicy {
    /// `J1 = J2 = J0/2` (what Shadow's simulator does).
    Equal,
    /// `J2 = min(J0, pi/2)`, `J1 = J0 - J2`: the middle joint takes it all first.
    MiddleFirst,
}

impl SplitPolicy {
    /// Both ends, in the order a conservative check evaluates them.
    pub const BOTH: [SplitPolicy; 2] = [SplitPolicy::Equal, SplitPolicy::MiddleFirst];

    /// Stable lowercase name used by logs and the CLI (`equal`, `middle-first`).
    pub const fn name(self) -> &'static str {
        match self {
            SplitPolicy::Equal => "equal",
            SplitPolicy::MiddleFirst => "middle-first",
        }
    }

    /// Splits a J0 value into `(J1, J2)`. No clamping: the input is expected
    /// in `[0, pi]` (the guard clamps before it gets here).
    pub fn split(self, j0: f64) -> (f64, f64) {
        match self {
            SplitPolicy::Equal => (0.5 * j0, 0.5 * j0),
            SplitPolicy::MiddleFirst => {
                let j2 = j0.min(FRAC_PI_2);
                (j0 - j2, j2)
            }
        }
    }
}

/// Joints (16) -> actuators (13): direct joints are copied, `J0 = J1 + J2`.
pub fn joints_to_actuators(joints: &JointVector) -> ActuatorVector {
    ACTUATOR_TABLE.map(|r| match r.drive {
        Drive::Direct(j) => joints[j.index()],
        Drive::Coupled { distal, middle } => joints[distal.index()] + joints[middle.index()],
    })
}

/// Actuators (13) -> joints (16), splitting each J0 with `policy`.
pub fn actuators_to_joints(actuators: &ActuatorVector, policy: SplitPolicy) -> JointVector {
    let mut joints = [0.0; JOINT_COUNT];
    for (row, &value) in ACTUATOR_TABLE.iter().zip(actuators.iter()) {
        match row.drive {
            Drive::Direct(j) => joints[j.index()] = value,
            Drive::Coupled { distal, middle } => {
                let (j1, j2) = policy.split(value);
                joints[distal.index()] = j1;
                joints[middle.index()] = j2;
            }
        }
    }
    joints
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_rows_match_their_index() {
        for (i, r) in ACTUATOR_TABLE.iter().enumerate() {
            assert_eq!(r.actuator.index(), i, "{}", r.name);
            assert_eq!(Actuator::ALL[i], r.actuator);
            assert_eq!(Actuator::from_name(r.name), Some(r.actuator));
        }
        let names: Vec<&str> = Actuator::ALL.iter().map(|a| a.name()).collect();
        assert_eq!(names, ["FFJ0", "FFJ3", "FFJ4", "MFJ0", "MFJ3", "MFJ4", "RFJ0", "RFJ3", "RFJ4", "THJ1", "THJ2", "THJ4", "THJ5"]);
        let motors: Vec<u8> = ACTUATOR_TABLE.iter().map(|r| r.motor).collect();
        assert_eq!(motors, [5, 6, 15, 2, 3, 4, 1, 0, 10, 14, 13, 12, 11]);
    }

    #[test]
    fn every_joint_is_driven_exactly_once() {
        let mut seen = [0u8; JOINT_COUNT];
        for r in &ACTUATOR_TABLE {
            match r.drive {
                Drive::Direct(j) => seen[j.index()] += 1,
                Drive::Coupled { distal, middle } => {
                    seen[distal.index()] += 1;
                    seen[middle.index()] += 1;
                }
            }
        }
        assert_eq!(seen, [1; JOINT_COUNT]);
    }

    #[test]
    fn coupled_joints_match_the_table() {
        let mut from_table: Vec<Joint> = ACTUATOR_TABLE
            .iter()
            .filter_map(|r| match r.drive {
                Drive::Coupled { distal, middle } => Some([middle, distal]),
                Drive::Direct(_) => None,
            })
            .flatten()
            .collect();
        from_table.sort();
        // The hand doc: each J0 tendon drives its finger's J1 and J2; the
        // thumb and the J3/J4 joints are direct (transcribed, not derived).
        let mut listed = vec![Joint::FFJ2, Joint::FFJ1, Joint::MFJ2, Joint::MFJ1, Joint::RFJ2, Joint::RFJ1];
        listed.sort();
        assert_eq!(from_table, listed);
    }

    #[test]
    #[allow(clippy::approx_constant)] // 1.570796 is the URDF's number, not pi/2
    fn j0_limits_are_zero_to_pi() {
        assert_eq!(Actuator::FFJ0.limits(), Limits::new(0.0, PI));
        assert_eq!(Actuator::THJ4.limits(), Limits::new(0.0, 1.221730));
        assert_eq!(Actuator::FFJ3.limits(), Limits::new(-0.261799, 1.570796));
    }

    #[test]
    fn j0_is_j1_plus_j2() {
        let mut q = [0.0; JOINT_COUNT];
        q[Joint::FFJ1.index()] = 0.3;
        q[Joint::FFJ2.index()] = 0.6;
        q[Joint::FFJ3.index()] = 0.5;
        q[Joint::FFJ4.index()] = 0.2;
        q[Joint::THJ5.index()] = -0.7;
        let a = joints_to_actuators(&q);
        assert!((a[Actuator::FFJ0.index()] - 0.9).abs() < 1e-15);
        assert_eq!(a[Actuator::FFJ3.index()], 0.5);
        assert_eq!(a[Actuator::FFJ4.index()], 0.2);
        assert_eq!(a[Actuator::THJ5.index()], -0.7);
        assert_eq!(a[Actuator::MFJ0.index()], 0.0);
    }

    #[test]
    fn splits() {
        assert_eq!(SplitPolicy::Equal.split(1.0), (0.5, 0.5));
        assert_eq!(SplitPolicy::MiddleFirst.split(1.0), (0.0, 1.0));
        let (j1, j2) = SplitPolicy::MiddleFirst.split(2.5);
        assert!((j2 - FRAC_PI_2).abs() < 1e-15 && (j1 - (2.5 - FRAC_PI_2)).abs() < 1e-15);
        // Both ends keep J1 <= J2, as the tendon does.
        for policy in SplitPolicy::BOTH {
            for k in 0..=100 {
                let j0 = PI * f64::from(k) / 100.0;
                let (j1, j2) = policy.split(j0);
                assert!(j1 <= j2 + 1e-15 && (j1 + j2 - j0).abs() < 1e-15);
            }
        }
    }

    #[test]
    fn round_trip_through_joints() {
        let mut a = [0.0; ACTUATOR_COUNT];
        a[Actuator::RFJ0.index()] = 2.0;
        a[Actuator::THJ1.index()] = 0.4;
        for policy in SplitPolicy::BOTH {
            let q = actuators_to_joints(&a, policy);
            let back = joints_to_actuators(&q);
            for i in 0..ACTUATOR_COUNT {
                assert!((back[i] - a[i]).abs() < 1e-15);
            }
        }
        let q = actuators_to_joints(&a, SplitPolicy::MiddleFirst);
        assert!((q[Joint::RFJ2.index()] - FRAC_PI_2).abs() < 1e-15);
        assert_eq!(q[Joint::THJ1.index()], 0.4);
    }
}
