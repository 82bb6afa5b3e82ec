//! Watching the sim's ground truth while an episode runs, for the judge.
//!
//! [`JudgedHand`] is a [`HandDriver`] around a [`SimHand`]: it passes every
//! read and command through unchanged (the control loop, the guard and the
//! recording see exactly the sim hand), and after each read it looks at the
//! world's contacts to keep the one figure the end state alone cannot give:
//! since when the hold has been stable ([`super::judge::holding`]). At the
//! end, [`TaskMonitor::inputs`] reads the rest (forces, dents, where the
//! ball is) from the world and returns the [`JudgeInputs`].

use std::sync::{Arc, Mutex};

use super::judge::{CONTACT_FORCE_N, GRASP_TIPS, JudgeInputs, holding};
use crate::driver::{DriverError, HandDriver, SensorReading};
use crate::hand::ActuatorVector;
use crate::sim::{SharedWorld, SimHand, SimWorld};

#[derive(Debug, Default)]
struct HoldState {
    /// Sim time of the first observation.
    first: Option<f64>,
    /// Sim time since which the hold has been stable (None: not holding).
    since: Option<f64>,
}

/// The judge's view of one episode's world (cheap to clone: shared state).
#[derive(Debug, Clone)]
pub struct TaskMonitor {
    world: SharedWorld,
    start_centre: [f64; 3],
    hold: Arc<Mutex<HoldState>>,
}

impl TaskMonitor {
    /// Watches `world`; the ball's displacement is measured from where it is now.
    pub fn new(world: SharedWorld) -> Self {
        let start_centre = world.lock().map(|w| w.ball().centre.coords.into()).unwrap_or([0.0; 3]);
        Self { world, start_centre, hold: Arc::new(Mutex::new(HoldState::default())) }
    }

    fn observe_world(&self, world: &SimWorld) {
        let forces = world.contacts().map(|c| c.force);
        if let Ok(mut h) = self.hold.lock() {
            let t = world.time();
            h.first.get_or_insert(t);
            if holding(&forces) {
                h.since.get_or_insert(t);
            } else {
                h.since = None;
            }
        }
    }

    /// Records the world's state now (what [`JudgedHand`] does after each read).
    pub fn observe(&self) {
        if let Ok(world) = self.world.lock() {
            self.observe_world(&world);
        }
    }

    /// The judge's inputs from the world's state now and the hold kept so far.
    pub fn inputs(&self) -> Result<JudgeInputs, DriverError> {
        let world = self.world.lock().map_err(|_| DriverError::Internal {
            driver: "sim-hand".into(),
            detail: "simulator state lock poisoned (a thread panicked while holding it)".into(),
        })?;
        self.observe_world(&world);
        let forces = world.contacts().map(|c| c.force);
        let ball = world.ball();
        let centre: [f64; 3] = ball.centre.coords.into();
        let displacement = (0..3).map(|i| (centre[i] - self.start_centre[i]).powi(2)).sum::<f64>().sqrt();
        let (since, first) = self.hold.lock().map(|h| (h.since, h.first)).unwrap_or((None, None));
        let t = world.time();
        Ok(JudgeInputs {
            tip_force_n: forces,
            grasp_tips_in_contact: GRASP_TIPS.iter().filter(|&&i| forces[i] > CONTACT_FORCE_N).count() as u32,
            max_dent_mm: ball.dents.iter().fold(0.0, |m: f64, d| m.max(*d)) * 1e3,
            displacement_mm: displacement * 1e3,
            stable_hold_s: since.map_or(0.0, |s| t - s),
            episode_s: first.map_or(0.0, |f| t - f),
        })
    }
}

/// A sim hand whose reads also feed a [`TaskMonitor`].
#[derive(Debug)]
pub struct JudgedHand {
    hand: SimHand,
    monitor: TaskMonitor,
}

impl JudgedHand {
    /// Wraps `hand`; the monitor watches its world.
    pub fn new(hand: SimHand) -> Self {
        let monitor = TaskMonitor::new(hand.world());
        Self { hand, monitor }
    }

    /// The monitor (keep a clone to judge after the run).
    pub fn monitor(&self) -> TaskMonitor {
        self.monitor.clone()
    }
}

impl HandDriver for JudgedHand {
    fn read(&mut self) -> Result<SensorReading, DriverError> {
        let reading = self.hand.read()?;
        self.monitor.observe();
        Ok(reading)
    }

    fn command(&mut self, targets: &ActuatorVector) -> Result<(), DriverError> {
        self.hand.command(targets)
    }

    fn name(&self) -> &str {
        self.hand.name()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hand::Actuator;
    use crate::sim::SimConfig;

    /// Drives the world directly (deterministic), observing every 10 ms:
    /// the hold starts when all three grasping tips press inside the window
    /// and the dent and displacement come from the world.
    #[test]
    fn the_monitor_measures_the_stable_hold_and_the_ball() {
        let hand = SimHand::new(SimConfig { ball_slip_force: f64::INFINITY, ..SimConfig::default() }).unwrap();
        let world = hand.world();
        let monitor = JudgedHand::new(hand).monitor();
        let open = monitor.inputs().unwrap();
        assert_eq!((open.grasp_tips_in_contact, open.stable_hold_s, open.max_dent_mm), (0, 0.0, 0.0));
        // The default ball's documented contact pose: FF, MF at J3 0.8, J0 1.2
        // (2.0 and 1.6 mm in, about 1 and 0.8 N), the thumb pad 2.0 mm in.
        let mut a = [0.0; 13];
        for (act, v) in [
            (Actuator::FFJ3, 0.8),
            (Actuator::FFJ0, 1.2),
            (Actuator::MFJ3, 0.8),
            (Actuator::MFJ0, 1.2),
            (Actuator::THJ5, 0.4),
            (Actuator::THJ4, 1.1),
        ] {
            a[act.index()] = v;
        }
        world.lock().unwrap().set_actuators(&a).unwrap();
        for _ in 0..50 {
            world.lock().unwrap().step(0.01);
            monitor.observe();
        }
        let held = monitor.inputs().unwrap();
        assert_eq!(held.grasp_tips_in_contact, 3, "{held:?}");
        assert!(holding(&held.tip_force_n), "{held:?}");
        // Held since the first observation after the jump: 49 steps of 10 ms.
        assert!((held.stable_hold_s - 0.49).abs() < 1e-9, "{held:?}");
        assert_eq!((held.max_dent_mm, held.displacement_mm), (0.0, 0.0));
    }
}
