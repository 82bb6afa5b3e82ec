//! Pure conversions between Shadow's ROS messages and the executor's vectors:
//! joint states by name, MSTAll slots to the 204 tactile channels, and
//! actuator targets to trajectory or per-joint position commands. No I/O, so
//! every rule here is tested against hand-written numbers.

use super::msgs::{sensor_msgs, sr_robot_msgs, std_msgs, trajectory_msgs};
use crate::driver::{TACTILE_AXES, TACTILE_CHANNELS, TACTILE_TIPS, TAXELS_PER_TIP, TIP_ABSENT, TIP_OK, tactile_index};
use crate::hand::{ACTUATOR_COUNT, Actuator, ActuatorVector, JOINT_COUNT, Joint, JointVector, SplitPolicy, actuators_to_joints};
use roslibrust::codegen::integral_types::{Duration as RosDuration, Time};

/// How a J0 target is split into the J1/J2 pair the trajectory controller
/// takes: `J2 = min(J0, pi/2)`, `J1 = J0 - J2` (the interface doc's rule;
/// only the sum reaches the coupled motor, the tendon decides the real split).
pub const TRAJECTORY_SPLIT: SplitPolicy = SplitPolicy::MiddleFirst;

/// The MSTAll slot of each executor tip (FF, MF, RF, TH): Shadow's order is
/// FF, MF, RF, LF, TH and the Lite has no LF.
pub const TIP_SLOTS: [usize; TACTILE_TIPS] = [0, 1, 2, 4];

/// Names of the executor's tips, in channel order.
pub const TIP_NAMES: [&str; TACTILE_TIPS] = ["FF", "MF", "RF", "TH"];

/// The ROS name of `joint` under `prefix` (e.g. `rh_FFJ3`).
pub fn joint_topic_name(prefix: &str, joint: Joint) -> String {
    format!("{prefix}{}", joint.name())
}

/// Why a joint-state message could not be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum JointStateError {
    /// One of the 16 Lite joints is not in the message.
    #[error("lacks joint {name} ({count} names in the message)")]
    Missing {
        /// The missing name, prefix included.
        name: String,
        /// How many names the message had.
        count: usize,
    },
    /// `position` is shorter than `name`.
    #[error("has {names} names but {positions} positions")]
    Length {
        /// `name.len()`.
        names: usize,
        /// `position.len()`.
        positions: usize,
    },
    /// A Lite joint's position is NaN or infinite.
    #[error("joint {name} position {value} is not finite")]
    NonFinite {
        /// The joint, prefix included.
        name: String,
        /// The value.
        value: f64,
    },
}

/// Maps `/joint_states` messages to [`JointVector`]s by name, caching the
/// index of each Lite joint for the last name list seen (Shadow publishes the
/// same list in the same order every time; a different list is looked up again).
#[derive(Debug, Clone)]
pub struct JointStateMap {
    names: [String; JOINT_COUNT],
    cached_for: Vec<String>,
    indices: [usize; JOINT_COUNT],
}

impl JointStateMap {
    /// A map for joints named `prefix` + Shadow's name (`rh_` on a right hand).
    pub fn new(prefix: &str) -> Self {
        Self { names: Joint::ALL.map(|j| joint_topic_name(prefix, j)), cached_for: Vec::new(), indices: [0; JOINT_COUNT] }
    }

    /// The 16 names this map looks for, in [`Joint::ALL`] order.
    pub fn names(&self) -> &[String; JOINT_COUNT] {
        &self.names
    }

    /// The 16 Lite joint positions of `msg` in wire order; other joints are ignored.
    pub fn positions(&mut self, msg: &sensor_msgs::JointState) -> Result<JointVector, JointStateError> {
        if msg.name != self.cached_for {
            let mut indices = [0; JOINT_COUNT];
            for (slot, want) in indices.iter_mut().zip(self.names.iter()) {
                *slot = msg
                    .name
                    .iter()
                    .position(|n| n == want)
                    .ok_or_else(|| JointStateError::Missing { name: want.clone(), count: msg.name.len() })?;
            }
            self.indices = indices;
            self.cached_for = msg.name.clone();
        }
        if msg.position.len() < msg.name.len() {
            return Err(JointStateError::Length { names: msg.name.len(), positions: msg.position.len() });
        }
        let mut q = [0.0; JOINT_COUNT];
        for (k, (&i, name)) in self.indices.iter().zip(self.names.iter()).enumerate() {
            let v = msg.position[i];
            if !v.is_finite() {
                return Err(JointStateError::NonFinite { name: name.clone(), value: v });
            }
            q[k] = v;
        }
        Ok(q)
    }
}

/// One decoded `/rh/tactile` sample.
#[derive(Debug, Clone, PartialEq)]
pub struct TactileSample {
    /// Raw counts in the executor's channel order ([`tactile_index`]).
    pub channels: [f32; TACTILE_CHANNELS],
    /// Status of FF, MF, RF, TH as reported.
    pub status: [i8; TACTILE_TIPS],
}

/// Why a tactile message cannot be used as touch.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TactileError {
    /// A tip is disabled (status -1): its channels carry no reading.
    #[error("fingertip {tip} is disabled (status -1); the model needs all four tips (FF, MF, RF, TH)")]
    Disabled {
        /// The tip's name.
        tip: &'static str,
    },
    /// A tip reports an error.
    #[error("fingertip {tip} reports status {status} (error)")]
    Fault {
        /// The tip's name.
        tip: &'static str,
        /// The status (> 0, or below -1).
        status: i8,
    },
    /// A tip does not carry 17 3-axis taxels (another fingertip type).
    #[error("fingertip {tip} has {taxels} taxels, expected {TAXELS_PER_TIP} (not an STF fingertip?)")]
    Taxels {
        /// The tip's name.
        tip: &'static str,
        /// How many it has.
        taxels: usize,
    },
    /// A value is NaN or infinite.
    #[error("fingertip {tip} taxel {taxel} is not finite")]
    NonFinite {
        /// The tip's name.
        tip: &'static str,
        /// The taxel.
        taxel: usize,
    },
}

/// The 204 channels of an MSTAll message: slots FF, MF, RF, TH (LF skipped),
/// each 17 taxels of (x, y, z). Any tip that is not OK refuses the whole
/// sample, so a disabled or failed tip is never read as "no touch".
pub fn tactile_from_mstall(msg: &sr_robot_msgs::MSTAll) -> Result<TactileSample, TactileError> {
    let mut channels = [0.0f32; TACTILE_CHANNELS];
    let mut status = [TIP_OK; TACTILE_TIPS];
    for (tip, &slot) in TIP_SLOTS.iter().enumerate() {
        let name = TIP_NAMES[tip];
        let mst = &msg.tactiles[slot];
        status[tip] = mst.status;
        match mst.status {
            TIP_OK => {}
            TIP_ABSENT => return Err(TactileError::Disabled { tip: name }),
            s => return Err(TactileError::Fault { tip: name, status: s }),
        }
        if mst.magnetic_data.len() != TAXELS_PER_TIP {
            return Err(TactileError::Taxels { tip: name, taxels: mst.magnetic_data.len() });
        }
        for (taxel, p) in mst.magnetic_data.iter().enumerate() {
            let v = [p.x, p.y, p.z];
            if v.iter().any(|x| !x.is_finite()) {
                return Err(TactileError::NonFinite { tip: name, taxel });
            }
            for (axis, x) in v.into_iter().enumerate().take(TACTILE_AXES) {
                channels[tactile_index(tip, taxel, axis)] = x as f32;
            }
        }
    }
    Ok(TactileSample { channels, status })
}

/// A `Duration` as ROS time (secs, nsecs).
pub fn ros_duration(d: std::time::Duration) -> RosDuration {
    RosDuration { sec: d.as_secs().min(i32::MAX as u64) as i32, nsec: d.subsec_nanos() as i32 }
}

/// One trajectory-controller command: the 16 joints named `prefix` + Shadow's
/// name (J1 and J2, never J0), J0 split by [`TRAJECTORY_SPLIT`], one point
/// `ahead` from now, `header.stamp = 0` ("now" on the hand's clock, so no
/// clock synchronisation is needed). `targets` are already guarded.
/// `header.seq` is `state_seq`, the `header.seq` of the `/joint_states`
/// message the command was computed from (controllers ignore `seq`; a log or
/// bag of both topics can tie each command to its state, and the fake hand
/// measures end to end with it).
pub fn trajectory_command(
    prefix: &str,
    targets: &ActuatorVector,
    ahead: std::time::Duration,
    state_seq: u32,
) -> trajectory_msgs::JointTrajectory {
    let joints = actuators_to_joints(targets, TRAJECTORY_SPLIT);
    trajectory_msgs::JointTrajectory {
        header: std_msgs::Header { seq: state_seq, stamp: Time { secs: 0, nsecs: 0 }, frame_id: String::new() },
        joint_names: Joint::ALL.iter().map(|&j| joint_topic_name(prefix, j)).collect(),
        points: vec![trajectory_msgs::JointTrajectoryPoint {
            positions: joints.to_vec(),
            velocities: Vec::new(),
            accelerations: Vec::new(),
            effort: Vec::new(),
            time_from_start: ros_duration(ahead),
        }],
    }
}

/// The 13 per-joint position-controller topics, in [`Actuator::ALL`] order:
/// `/sh_{prefix}{actuator, lowercase}_position_controller/command`
/// (e.g. `/sh_rh_ffj0_position_controller/command`).
pub fn position_topics(prefix: &str) -> [String; ACTUATOR_COUNT] {
    Actuator::ALL.map(|a| format!("/sh_{prefix}{}_position_controller/command", a.name().to_ascii_lowercase()))
}

/// The 13 `std_msgs/Float64` commands of the position-controller path (J0 as J0).
pub fn position_commands(targets: &ActuatorVector) -> [std_msgs::Float64; ACTUATOR_COUNT] {
    targets.map(|data| std_msgs::Float64 { data })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros::msgs::geometry_msgs::Point;
    use std::f64::consts::FRAC_PI_2;

    /// Shadow's alphabetical order with extra joints and no J0.
    fn shadow_names() -> Vec<String> {
        let mut n: Vec<String> = Joint::ALL.iter().map(|j| format!("rh_{}", j.name())).collect();
        n.extend(["rh_WRJ1", "rh_WRJ2", "rh_LFJ1"].map(String::from));
        n.sort();
        n
    }

    #[test]
    fn joint_states_map_by_name_ignoring_order_and_extras() {
        let names = shadow_names();
        // Each joint's value encodes its wire index, so a wrong mapping shows.
        let position: Vec<f64> = names
            .iter()
            .map(|n| Joint::ALL.iter().position(|j| format!("rh_{}", j.name()) == *n).map_or(-9.0, |i| 0.01 * i as f64))
            .collect();
        let msg = sensor_msgs::JointState { name: names.clone(), position, ..Default::default() };
        let mut map = JointStateMap::new("rh_");
        let q = map.positions(&msg).unwrap();
        for (i, v) in q.iter().enumerate() {
            assert!((v - 0.01 * i as f64).abs() < 1e-12, "joint {} got {v}", Joint::ALL[i].name());
        }
        // Alphabetical: rh_FFJ1 comes first in the message, FFJ1 is wire index 3.
        assert_eq!(names[0], "rh_FFJ1");
        assert_eq!(q[Joint::FFJ1.index()], 0.03);
        // The cache follows a changed name list.
        let mut rev = msg.clone();
        rev.name.reverse();
        rev.position.reverse();
        assert_eq!(map.positions(&rev).unwrap(), q);
    }

    #[test]
    fn joint_state_refusals_name_the_joint() {
        let mut map = JointStateMap::new("rh_");
        let mut names = shadow_names();
        names.retain(|n| n != "rh_THJ4");
        let msg = sensor_msgs::JointState { position: vec![0.0; names.len()], name: names, ..Default::default() };
        let err = map.positions(&msg).unwrap_err();
        assert_eq!(err, JointStateError::Missing { name: "rh_THJ4".into(), count: 18 });
        assert!(err.to_string().contains("rh_THJ4"));
        // Another prefix: none of the rh_ names match.
        let mut lh = JointStateMap::new("lh_");
        let msg = sensor_msgs::JointState { name: shadow_names(), position: vec![0.0; 19], ..Default::default() };
        assert!(matches!(lh.positions(&msg), Err(JointStateError::Missing { name, .. }) if name == "lh_FFJ4"));
        let short = sensor_msgs::JointState { name: shadow_names(), position: vec![0.0; 3], ..Default::default() };
        assert_eq!(map.positions(&short), Err(JointStateError::Length { names: 19, positions: 3 }));
        let mut nan = sensor_msgs::JointState { name: shadow_names(), position: vec![0.0; 19], ..Default::default() };
        nan.position[0] = f64::NAN;
        assert!(matches!(map.positions(&nan), Err(JointStateError::NonFinite { name, .. }) if name == "rh_FFJ1"));
    }

    fn mst(status: i8, base: f64) -> sr_robot_msgs::MST {
        sr_robot_msgs::MST {
            magnetic_data: (0..17).map(|t| Point { x: base + t as f64, y: base + 100.0 + t as f64, z: base + 200.0 + t as f64 }).collect(),
            temperature_data: vec![30.0; 17],
            status,
            ..Default::default()
        }
    }

    fn mstall(status: [i8; 5]) -> sr_robot_msgs::MSTAll {
        sr_robot_msgs::MSTAll {
            tactiles: std::array::from_fn(|slot| {
                if slot == 3 { sr_robot_msgs::MST { status: -1, ..Default::default() } } else { mst(status[slot], 1000.0 * slot as f64) }
            }),
            ..Default::default()
        }
    }

    #[test]
    fn tactile_slots_map_to_tip_taxel_axis() {
        let s = tactile_from_mstall(&mstall([0, 0, 0, -1, 0])).unwrap();
        assert_eq!(s.status, [0; 4]);
        // Independent numbers: channel (tip * 17 + taxel) * 3 + axis.
        assert_eq!(s.channels[0], 0.0); // FF taxel 0 x
        assert_eq!(s.channels[1], 100.0); // FF taxel 0 y
        assert_eq!(s.channels[50], 216.0); // FF taxel 16 z
        assert_eq!(s.channels[51], 1000.0); // MF taxel 0 x
        assert_eq!(s.channels[(2 * 17 + 5) * 3 + 1], 2105.0); // RF taxel 5 y
        // TH is MSTAll slot 4 (after the empty LF slot), executor tip 3.
        assert_eq!(s.channels[153], 4000.0);
        assert_eq!(s.channels[203], 4216.0);
    }

    #[test]
    fn a_tip_not_ok_is_never_touch() {
        assert_eq!(tactile_from_mstall(&mstall([0, -1, 0, -1, 0])), Err(TactileError::Disabled { tip: "MF" }));
        let e = tactile_from_mstall(&mstall([0, 0, 0, -1, 3])).unwrap_err();
        assert_eq!(e, TactileError::Fault { tip: "TH", status: 3 });
        assert!(e.to_string().contains("TH"));
        let mut m = mstall([0; 5]);
        m.tactiles[2].magnetic_data.truncate(12);
        assert_eq!(tactile_from_mstall(&m), Err(TactileError::Taxels { tip: "RF", taxels: 12 }));
        let mut m = mstall([0; 5]);
        m.tactiles[0].magnetic_data[4].z = f64::INFINITY;
        assert_eq!(tactile_from_mstall(&m), Err(TactileError::NonFinite { tip: "FF", taxel: 4 }));
        // The LF slot's status does not matter.
        let mut m = mstall([0; 5]);
        m.tactiles[3].status = 5;
        assert!(tactile_from_mstall(&m).is_ok());
    }

    #[test]
    fn trajectory_splits_j0_middle_first_and_names_sixteen_joints() {
        let mut t = [0.0; ACTUATOR_COUNT];
        t[Actuator::FFJ0.index()] = 1.0; // below pi/2: J2 takes it all
        t[Actuator::MFJ0.index()] = 2.5; // above: J2 = pi/2, J1 = 2.5 - pi/2
        t[Actuator::RFJ0.index()] = 0.0;
        t[Actuator::THJ5.index()] = -0.4;
        t[Actuator::FFJ4.index()] = 0.1;
        let msg = trajectory_command("rh_", &t, std::time::Duration::from_millis(20), 7);
        assert_eq!((msg.header.stamp, msg.header.seq), (Time { secs: 0, nsecs: 0 }, 7));
        assert_eq!(msg.joint_names.len(), 16);
        assert!(msg.joint_names.iter().all(|n| n.starts_with("rh_") && !n.ends_with("J0")));
        assert_eq!(msg.points.len(), 1);
        let p = &msg.points[0];
        assert_eq!(p.time_from_start, RosDuration { sec: 0, nsec: 20_000_000 });
        let at = |name: &str| p.positions[msg.joint_names.iter().position(|n| n == name).unwrap()];
        assert_eq!((at("rh_FFJ1"), at("rh_FFJ2")), (0.0, 1.0));
        assert!((at("rh_MFJ2") - FRAC_PI_2).abs() < 1e-12 && (at("rh_MFJ1") - (2.5 - FRAC_PI_2)).abs() < 1e-12);
        assert_eq!((at("rh_RFJ1"), at("rh_RFJ2")), (0.0, 0.0));
        assert_eq!(at("rh_THJ5"), -0.4);
        assert_eq!(at("rh_FFJ4"), 0.1);
        for j in ["FF", "MF", "RF"] {
            let (j1, j2) = (at(&format!("rh_{j}J1")), at(&format!("rh_{j}J2")));
            assert!(j1 <= j2, "{j}: J1 {j1} > J2 {j2}");
        }
    }

    #[test]
    fn position_topics_are_shadows_thirteen() {
        let topics = position_topics("rh_");
        assert_eq!(topics[0], "/sh_rh_ffj0_position_controller/command");
        assert_eq!(topics[12], "/sh_rh_thj5_position_controller/command");
        assert_eq!(topics.len(), 13);
        let cmds = position_commands(&std::array::from_fn(|i| i as f64));
        assert_eq!(cmds[3].data, 3.0);
    }
}
