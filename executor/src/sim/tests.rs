use std::time::Duration;

use super::*;
use crate::driver::{Tare, TareConfig, TareError, taxel_magnitude};
use crate::hand::{Actuator, Finger};

const DT: f64 = 0.001;

fn world() -> SimWorld {
    SimWorld::new(SimConfig::default()).unwrap()
}

fn actuators(pairs: &[(Actuator, f64)]) -> ActuatorVector {
    let mut a = [0.0; ACTUATOR_COUNT];
    for &(act, v) in pairs {
        a[act.index()] = v;
    }
    a
}

/// FF, MF and RF all at `J3 = j3`, `J0 = j0`; thumb and J4 at 0.
fn fingers(j3: f64, j0: f64) -> ActuatorVector {
    use Actuator::*;
    actuators(&[(FFJ3, j3), (FFJ0, j0), (MFJ3, j3), (MFJ0, j0), (RFJ3, j3), (RFJ0, j0)])
}

/// Only the first finger flexed.
fn first_finger(j3: f64, j0: f64) -> ActuatorVector {
    actuators(&[(Actuator::FFJ3, j3), (Actuator::FFJ0, j0)])
}

fn run(w: &mut SimWorld, seconds: f64) {
    let n = (seconds / DT).round() as usize;
    for _ in 0..n {
        w.step(DT);
    }
}

fn max_tip_magnitude(tactile: &[f32; TACTILE_CHANNELS], tip: usize) -> f32 {
    (0..17).map(|k| taxel_magnitude(tactile, tip, k)).fold(0.0, f32::max)
}

#[test]
fn step_response_has_the_configured_time_constant() {
    for tau in [0.05, 0.1] {
        let mut w = SimWorld::new(SimConfig::default().with_time_constant(tau)).unwrap();
        // Small enough that the initial rate (A / tau) stays under 2 rad/s.
        let amp = 0.08;
        w.set_targets(&actuators(&[(Actuator::FFJ3, amp)])).unwrap();
        run(&mut w, tau);
        let frac = w.actuators()[Actuator::FFJ3.index()] / amp;
        assert!((frac - 0.632).abs() < 0.01, "tau {tau}: {frac} at t = tau");
        run(&mut w, 4.0 * tau);
        let frac = w.actuators()[Actuator::FFJ3.index()] / amp;
        assert!((frac - 0.993).abs() < 0.005, "tau {tau}: {frac} at 5 tau");
        run(&mut w, 5.0 * tau);
        assert!((w.actuators()[Actuator::FFJ3.index()] - amp).abs() < 1e-3);
    }
    // The substep size does not change the response (exact exponential).
    let mut coarse = world();
    coarse.set_targets(&actuators(&[(Actuator::THJ2, 0.05)])).unwrap();
    coarse.step(0.05);
    let frac = coarse.actuators()[Actuator::THJ2.index()] / 0.05;
    assert!((frac - 0.632).abs() < 0.01, "{frac}");
}

#[test]
fn velocity_is_capped_at_the_actuator_limits() {
    let mut w = world();
    let target = actuators(&[(Actuator::FFJ3, 1.5), (Actuator::THJ1, 1.5), (Actuator::RFJ0, 3.0)]);
    w.set_targets(&target).unwrap();
    let mut prev = w.actuators();
    for _ in 0..100 {
        w.step(DT);
        let now = w.actuators();
        for (i, a) in Actuator::ALL.into_iter().enumerate() {
            let v = (now[i] - prev[i]).abs() / DT;
            assert!(v <= a.velocity_limit() + 1e-9, "{}: {v} rad/s", a.name());
        }
        prev = now;
    }
    // 0.1 s at the cap: FFJ3 and RFJ0 at 2 rad/s, THJ1 at 4 rad/s.
    let a = w.actuators();
    assert!((a[Actuator::FFJ3.index()] - 0.2).abs() < 1e-9);
    assert!((a[Actuator::RFJ0.index()] - 0.2).abs() < 1e-9);
    assert!((a[Actuator::THJ1.index()] - 0.4).abs() < 1e-9);
    run(&mut w, 3.0);
    for (i, v) in w.actuators().iter().enumerate() {
        assert!((v - target[i]).abs() < 1e-6, "{}", Actuator::ALL[i].name());
    }
}

#[test]
fn targets_are_clamped_and_non_finite_ones_rejected() {
    let mut w = world();
    let wild = actuators(&[(Actuator::FFJ0, 9.0), (Actuator::FFJ4, -2.0), (Actuator::THJ4, -1.0)]);
    w.set_targets(&wild).unwrap();
    let t = w.targets();
    assert_eq!(t[Actuator::FFJ0.index()], std::f64::consts::PI);
    assert_eq!(t[Actuator::FFJ4.index()], -0.349066);
    assert_eq!(t[Actuator::THJ4.index()], 0.0);
    let mut bad = fingers(0.5, 0.5);
    bad[Actuator::MFJ3.index()] = f64::NAN;
    let err = w.set_targets(&bad).unwrap_err();
    assert!(matches!(err, DriverError::NonFiniteTarget { actuator: "MFJ3", .. }));
    assert_eq!(w.targets(), t, "a rejected command changes nothing");
    bad[Actuator::MFJ3.index()] = f64::INFINITY;
    assert!(w.set_targets(&bad).is_err());
}

#[test]
fn j0_splits_equally_and_joints_stay_in_limits() {
    let mut w = world();
    let mut rng = rng::SplitMix64::new(42, 0);
    for _ in 0..40 {
        // Targets up to 50 % beyond each limit.
        let t: ActuatorVector = std::array::from_fn(|i| {
            let l = Actuator::ALL[i].limits();
            let span = l.upper - l.lower;
            l.lower - 0.5 * span + 2.0 * span * rng.next_f64()
        });
        w.set_targets(&t).unwrap();
        for _ in 0..25 {
            w.step(0.002);
            let q = w.joints();
            let a = w.actuators();
            for (j, v) in Joint::ALL.into_iter().zip(q) {
                assert!(j.limits().contains(v), "{} = {v}", j.name());
            }
            for (j0, j1, j2) in [
                (Actuator::FFJ0, Joint::FFJ1, Joint::FFJ2),
                (Actuator::MFJ0, Joint::MFJ1, Joint::MFJ2),
                (Actuator::RFJ0, Joint::RFJ1, Joint::RFJ2),
            ] {
                let (d, m) = (q[j1.index()], q[j2.index()]);
                assert!(d <= m, "{} {d} > {} {m}", j1.name(), j2.name());
                assert!((d - m).abs() < 1e-12, "equal split");
                assert!((d + m - a[j0.index()]).abs() < 1e-12);
            }
            assert_eq!(q[Joint::THJ5.index()], a[Actuator::THJ5.index()]);
            assert_eq!(q[Joint::FFJ3.index()], a[Actuator::FFJ3.index()]);
        }
    }
}

#[test]
fn initial_pose_is_open_or_configured() {
    assert_eq!(world().joints(), [0.0; JOINT_COUNT]);
    let config = SimConfig { initial_actuators: actuators(&[(Actuator::FFJ0, 1.0), (Actuator::THJ4, 5.0)]), ..SimConfig::default() };
    let w = SimWorld::new(config).unwrap();
    let q = w.joints();
    assert_eq!(q[Joint::FFJ1.index()], 0.5);
    assert_eq!(q[Joint::FFJ2.index()], 0.5);
    assert_eq!(q[Joint::THJ4.index()], 1.221730, "clamped");
    assert_eq!(w.targets(), w.actuators(), "at rest");
}

#[test]
fn ball_placement_checked_with_forward_kinematics() {
    let mut w = world();
    // Open hand: nothing touches, every tip well clear.
    assert!(w.contacts().iter().all(|c| !c.touching()));
    let pose = w.pose();
    let centre = w.ball().centre;
    for (i, f) in Finger::ALL.into_iter().enumerate() {
        let gap = (pose.fingertip(f) - centre).norm() - 0.022 - w.tip_geometry(i).radius;
        assert!(gap > 0.03, "{f:?} gap {gap}");
    }
    // Fingers curled a little less: still free.
    w.set_actuators(&fingers(0.7, 1.0)).unwrap();
    assert!(w.contacts().iter().all(|c| !c.touching()));
    // J3 = 0.8, J0 = 1.2: first and middle fingertips on the ball, with the pad.
    w.set_actuators(&fingers(0.8, 1.2)).unwrap();
    let c = *w.contacts();
    assert!((c[0].penetration - 0.0020).abs() < 0.0002, "{}", c[0].penetration);
    assert!((c[1].penetration - 0.0016).abs() < 0.0002, "{}", c[1].penetration);
    assert!(!c[2].touching() && !c[3].touching());
    for tip in &c[..2] {
        assert!(-tip.normal.y > 0.8, "pad faces the ball: {:?}", tip.normal);
    }
    // The thumb reaches it with its pad.
    w.set_actuators(&actuators(&[(Actuator::THJ5, 0.4), (Actuator::THJ4, 1.1)])).unwrap();
    let th = w.contacts()[3];
    assert!((th.penetration - 0.002).abs() < 0.0003, "{}", th.penetration);
    assert!(-th.normal.y > 0.9);
}

#[test]
fn at_rest_readings_are_offsets_plus_noise_and_tare_to_zero() {
    let mut w = world();
    let offsets = *w.tactile_offsets();
    assert!(offsets.iter().all(|o| o.abs() <= 60.0 && o.fract() == 0.0));
    let spread = offsets.iter().cloned().fold(f32::MIN, f32::max) - offsets.iter().cloned().fold(f32::MAX, f32::min);
    assert!(spread > 90.0, "offsets vary per channel: {spread}");
    let mut readings = Vec::new();
    let mut noise_seen = false;
    for _ in 0..200 {
        w.step(0.001);
        let r = w.sense();
        assert_eq!(r.tip_status, [0; 4]);
        for (v, o) in r.tactile.iter().zip(offsets.iter()) {
            assert!((v - o).abs() <= 3.0, "{v} vs offset {o}");
            noise_seen |= v != o;
        }
        readings.push(r);
    }
    assert!(noise_seen);
    let tare = Tare::from_readings(&readings[..100], 40.0).unwrap();
    for (b, o) in tare.baseline().iter().zip(offsets.iter()) {
        assert!((b - o).abs() < 1.0, "baseline {b} vs offset {o}");
    }
    let mut sum = 0.0f64;
    for r in &readings[100..] {
        let t = tare.tared(r);
        assert!(t.iter().all(|v| v.abs() <= 4.0));
        sum += t.iter().map(|&v| f64::from(v)).sum::<f64>();
    }
    let mean = sum / (100.0 * TACTILE_CHANNELS as f64);
    assert!(mean.abs() < 0.2, "tared mean {mean}");
}

#[test]
fn pressing_the_first_finger_grows_its_signal_only() {
    let mut w = world();
    let mut readings = Vec::new();
    for _ in 0..50 {
        readings.push(w.sense());
    }
    let tare = Tare::from_readings(&readings, 40.0).unwrap();
    let mut last = (0.0, 0.0f32);
    let mut touched = 0;
    for k in 0..=12 {
        let j0 = 1.10 + 0.0125 * k as f64; // 0 .. about 3.5 mm in
        w.reset_ball();
        w.set_actuators(&first_finger(0.8, j0)).unwrap();
        let c = w.contacts()[0];
        let signal = w.tactile_signal();
        let tared = tare.tared(&w.sense());
        // Other tips: at rest.
        for tip in 1..4 {
            assert!(!w.contacts()[tip].touching());
            let i0 = crate::driver::tactile_index(tip, 0, 0);
            assert!(signal[i0..i0 + 51].iter().all(|&v| v == 0.0));
            assert!(tared[i0..i0 + 51].iter().all(|v| v.abs() <= 6.0));
        }
        let peak = max_tip_magnitude(&signal, 0);
        if !c.touching() {
            assert_eq!(peak, 0.0);
            assert!(max_tip_magnitude(&tared, 0) <= 6.0 * 3f32.sqrt());
            continue;
        }
        touched += 1;
        assert!(c.penetration > last.0 && peak > last.1, "j0 {j0}: {c:?} {peak}");
        assert!(c.penetration < 0.004, "stays elastic in this sweep");
        // Raw reading carries it too (noise is tiny against it).
        assert!((max_tip_magnitude(&tared, 0) - peak).abs() < 12.0);
        // The signal is the force on the tip: into the tip, along the normal.
        let k_peak = (0..17).max_by(|&a, &b| taxel_magnitude(&signal, 0, a).total_cmp(&taxel_magnitude(&signal, 0, b))).unwrap();
        let i = crate::driver::tactile_index(0, k_peak, 0);
        let v = nalgebra::Vector3::new(signal[i], signal[i + 1], signal[i + 2]).cast::<f64>();
        assert!(v.normalize().dot(&c.normal) < -0.999);
        assert!(w.taxel_layout(0).normals[k_peak].dot(&c.normal) > 0.5);
        // Taxels facing away get nothing.
        for k in 0..17 {
            if w.taxel_layout(0).normals[k].dot(&c.normal) <= 0.0 {
                assert_eq!(taxel_magnitude(&signal, 0, k), 0.0);
            }
        }
        last = (c.penetration, peak);
    }
    assert!(touched >= 8, "{touched}");
    // About 2 mm gives a few hundred counts.
    w.reset_ball();
    w.set_actuators(&first_finger(0.8, 1.2)).unwrap();
    let peak = max_tip_magnitude(&w.tactile_signal(), 0);
    assert!((200.0..500.0).contains(&peak), "{peak}");
}

#[test]
fn ball_dents_beyond_yield_and_slides_when_pushed_hard() {
    let mut w = world();
    let rest = w.ball().centre;
    // 1 N-ish press: elastic, no dent, no slide.
    w.set_actuators(&first_finger(0.8, 1.2)).unwrap();
    let fresh = w.contacts()[0].force;
    assert_eq!(w.ball().dents, [0.0; 4]);
    // Deep press: dents, force saturates at stiffness * yield.
    w.set_actuators(&first_finger(0.8, 1.3)).unwrap();
    let deep = w.contacts()[0];
    assert!(deep.penetration > 0.004);
    assert!((deep.force - 500.0 * 0.004).abs() < 1e-9);
    assert!(w.ball().dents[0] > 0.0);
    // Back to the 2 mm pose: the dent is still there, so less force.
    w.set_actuators(&first_finger(0.8, 1.2)).unwrap();
    assert!(w.contacts()[0].force < fresh - 0.1, "{fresh}");
    assert_eq!((w.ball().centre - rest).norm(), 0.0, "one finger never slides it");
    // Two fingers curled deep together exceed the slip force: the ball moves.
    w.reset_ball();
    w.set_targets(&fingers(0.9, 1.4)).unwrap();
    run(&mut w, 1.0);
    assert!((w.ball().centre - rest).norm() > 0.001);
    // A fixed ball does not.
    let mut fixed = SimWorld::new(SimConfig { ball_slip_force: f64::INFINITY, ..SimConfig::default() }).unwrap();
    fixed.set_targets(&fingers(0.9, 1.4)).unwrap();
    run(&mut fixed, 1.0);
    assert_eq!(fixed.ball().centre, rest);
    // No ball: no contact.
    let mut none = SimWorld::new(SimConfig { ball_enabled: false, ..SimConfig::default() }).unwrap();
    none.set_actuators(&fingers(0.9, 1.4)).unwrap();
    assert!(none.contacts().iter().all(|c| !c.touching()));
}

fn differing_pixels(a: &CameraFrame, b: &CameraFrame) -> usize {
    a.rgb.chunks(3).zip(b.rgb.chunks(3)).filter(|(p, q)| p != q).count()
}

#[test]
fn camera_frames_have_the_size_asked_and_follow_the_hand() {
    let mut w = world();
    for view in [CameraView::top(), CameraView::palm(), CameraView::side()] {
        w.set_actuators(&[0.0; ACTUATOR_COUNT]).unwrap();
        let open = w.render(&view, 128, 96).unwrap();
        assert_eq!((open.width, open.height, open.rgb.len()), (128, 96, 128 * 96 * 3));
        let bg = view.background;
        let background = open.rgb.chunks(3).filter(|p| *p == bg).count();
        assert!(background > 128 * 96 / 4 && background < 128 * 96 * 9 / 10);
        w.set_actuators(&fingers(0.8, 1.2)).unwrap();
        let closed = w.render(&view, 128, 96).unwrap();
        let d = differing_pixels(&open, &closed);
        assert!(d > 128 * 96 / 50, "{view:?}: {d} pixels differ");
        let big = w.render(&view, 224, 224).unwrap();
        assert_eq!(big.rgb.len(), 224 * 224 * 3);
        let odd = w.render(&view, 1, 333).unwrap();
        assert_eq!(odd.rgb.len(), 333 * 3);
    }
    // The ball is visible: rice-white pixels.
    let f = w.render(&CameraView::top(), 160, 120).unwrap();
    assert!(f.rgb.chunks(3).filter(|p| p[0] > 200 && p[1] > 200 && p[2] > 190).count() > 100);
    for (wd, ht) in [(0, 10), (10, 0), (5000, 10)] {
        assert!(matches!(w.render(&CameraView::top(), wd, ht), Err(DriverError::InvalidFrameSize { .. })));
    }
}

#[test]
fn same_seed_same_run_other_seed_other_offsets() {
    let script = |seed: u64| {
        let mut w = SimWorld::new(SimConfig { seed, ..SimConfig::default() }).unwrap();
        let mut out = Vec::new();
        for (i, t) in [fingers(0.8, 1.25), first_finger(0.2, 0.3), fingers(0.9, 1.4)].iter().enumerate() {
            w.set_targets(t).unwrap();
            for _ in 0..30 {
                w.step(0.01 + 0.001 * i as f64);
                let r = w.sense();
                out.push((r.joints, r.tactile));
            }
        }
        let frame = w.render(&CameraView::top(), 64, 48).unwrap();
        (out, *w.tactile_offsets(), frame.rgb, w.ball().centre)
    };
    let a = script(7);
    let b = script(7);
    assert!(a == b, "same seed, same everything");
    let c = script(8);
    assert_ne!(a.1, c.1, "offsets depend on the seed");
    assert_eq!(a.3, c.3, "the physics does not");
}

#[test]
fn config_validation_and_serde() {
    assert!(SimConfig::default().validate().is_ok());
    for bad in [
        SimConfig::default().with_time_constant(0.0),
        SimConfig::default().with_time_constant(f64::NAN),
        SimConfig { ball_radius: -1.0, ..SimConfig::default() },
        SimConfig { tactile_noise: f64::INFINITY, ..SimConfig::default() },
        SimConfig { max_substep: 0.0, ..SimConfig::default() },
    ] {
        assert!(matches!(SimWorld::new(bad), Err(DriverError::InvalidConfig(_))));
    }
    let c: SimConfig = serde_json::from_str(r#"{"seed": 5, "tactile_noise": 0.0}"#).unwrap();
    assert_eq!(c.seed, 5);
    assert_eq!(c.ball_radius, 0.022);
    assert!(serde_json::from_str::<SimConfig>(r#"{"sead": 5}"#).is_err());
    let back: SimConfig = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
    assert_eq!(back, c);
}

#[test]
fn sim_hand_runs_in_real_time() {
    let mut hand = SimHand::new(SimConfig::default()).unwrap();
    assert_eq!(HandDriver::name(&hand), "sim-hand");
    let mut camera = hand.camera(CameraView::top());
    let first = hand.read().unwrap();
    let frame0 = camera.capture(96, 72).unwrap();
    hand.command(&first_finger(0.05, 0.0)).unwrap();
    std::thread::sleep(Duration::from_millis(60));
    let second = hand.read().unwrap();
    assert!(second.timestamp > first.timestamp);
    let q = second.joints[Joint::FFJ3.index()];
    assert!(q > 0.02 && q <= 0.05 + 1e-9, "moved toward the target: {q}");
    assert!(hand.command(&[f64::NAN; ACTUATOR_COUNT]).is_err());
    hand.command(&fingers(0.8, 1.25)).unwrap();
    std::thread::sleep(Duration::from_millis(50));
    let frame1 = camera.capture(96, 72).unwrap();
    assert_eq!((frame1.width, frame1.height), (96, 72));
    assert!(frame1.timestamp > frame0.timestamp);
    assert!(differing_pixels(&frame0, &frame1) > 0);
    // Boxed, as the control loop may hold them.
    let mut boxed: Box<dyn HandDriver> = Box::new(hand.clone());
    assert!(boxed.read().is_ok());
    let mut cam: Box<dyn Camera> = Box::new(camera);
    assert!(cam.capture(8, 8).is_ok());
    assert!(cam.capture(0, 8).is_err());
}

#[test]
fn faults_reach_the_caller() {
    let mut hand = SimHand::new(SimConfig::default()).unwrap();
    let world = hand.world();
    world.lock().unwrap().set_tip_status(2, 3);
    assert_eq!(hand.read().unwrap().tip_status, [0, 0, 3, 0]);
    assert!(matches!(
        Tare::capture(&mut hand, &TareConfig { samples: 3, interval: Duration::ZERO, ..TareConfig::default() }),
        Err(TareError::TipStatus { tip: 2, status: 3 })
    ));
    world.lock().unwrap().set_tip_status(2, 0);
    world.lock().unwrap().set_connected(false);
    assert!(matches!(hand.read(), Err(DriverError::Disconnected { .. })));
    assert!(matches!(hand.command(&[0.0; ACTUATOR_COUNT]), Err(DriverError::Disconnected { .. })));
    world.lock().unwrap().set_connected(true);
    assert!(hand.read().is_ok());
    // A thread that panics holding the lock poisons it: an error, not a panic.
    let w2 = hand.world();
    let _ = std::thread::spawn(move || {
        let _guard = w2.lock().unwrap();
        panic!("poisoning the simulator lock on purpose");
    })
    .join();
    assert!(matches!(hand.read(), Err(DriverError::Internal { .. })));
    assert!(matches!(hand.command(&[0.0; ACTUATOR_COUNT]), Err(DriverError::Internal { .. })));
    let mut camera = hand.camera(CameraView::top());
    assert!(matches!(camera.capture(8, 8), Err(DriverError::Internal { .. })));
}

#[test]
fn tare_capture_through_the_driver() {
    let mut hand = SimHand::new(SimConfig::default()).unwrap();
    let config = TareConfig { samples: 20, interval: Duration::from_micros(200), ..TareConfig::default() };
    let tare = Tare::capture(&mut hand, &config).unwrap();
    assert_eq!(tare.samples(), 20);
    let mut t = hand.read().unwrap().tactile;
    tare.apply(&mut t);
    assert!(t.iter().all(|v| v.abs() <= 6.0));
    assert!(matches!(Tare::capture(&mut hand, &TareConfig { samples: 0, ..config }), Err(TareError::NoSamples)));
}

/// Writes PPM images of a few poses to `$SIM_RENDER_DIR` (for eyeballing).
#[test]
#[ignore]
fn dump_renders() {
    let Ok(dir) = std::env::var("SIM_RENDER_DIR") else {
        return;
    };
    let mut w = world();
    let poses = [
        ("open", [0.0; ACTUATOR_COUNT]),
        ("touch", fingers(0.8, 1.2)),
        ("thumb", actuators(&[(Actuator::THJ5, 0.4), (Actuator::THJ4, 1.1)])),
    ];
    for (name, a) in poses {
        w.set_actuators(&a).unwrap();
        for (vname, view) in [("top", CameraView::top()), ("palm", CameraView::palm()), ("side", CameraView::side())] {
            let f = w.render(&view, 224, 224).unwrap();
            let mut ppm = format!("P6\n{} {}\n255\n", f.width, f.height).into_bytes();
            ppm.extend_from_slice(&f.rgb);
            std::fs::write(format!("{dir}/{name}_{vname}.ppm"), ppm).unwrap();
        }
    }
}
