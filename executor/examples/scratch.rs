use tacsushi_executor::hand::*;
fn main() {
    let m = CollisionModel::new();
    let n = 10;
    let lerp = |l: Limits, k: usize| l.lower + (l.upper - l.lower) * k as f64 / n as f64;
    let mut best: Vec<(f64, String)> = vec![];
    for f4 in 0..=n { for f3 in 0..=n { for f0 in 0..=n { for m3 in 0..=n { for m4 in [3usize, 5, 7] {
        let mut act = [0.0; 13];
        act[Actuator::FFJ4.index()] = lerp(Actuator::FFJ4.limits(), f4);
        act[Actuator::FFJ3.index()] = lerp(Actuator::FFJ3.limits(), f3);
        act[Actuator::FFJ0.index()] = lerp(Actuator::FFJ0.limits(), f0);
        act[Actuator::MFJ3.index()] = lerp(Actuator::MFJ3.limits(), m3);
        act[Actuator::MFJ4.index()] = lerp(Actuator::MFJ4.limits(), m4);
        let r = m.check_actuators(&act, 0.001).unwrap();
        let (e, f) = (r.equal.min_distance, r.middle_first.min_distance);
        let score = (-e.min(f)).min(e.max(f) - 0.001);
        if e.min(f) < 0.0 && e.max(f) > 0.001 {
            best.push((score, format!("{:?} eq {:.4} {:?} mf {:.4} {:?}", act.map(|x| (x*1000.0).round()/1000.0), e, r.equal.closest_pair, f, r.middle_first.closest_pair)));
        }
    }}}}}
    best.sort_by(|a, b| b.0.total_cmp(&a.0));
    for b in best.iter().take(8) { println!("{:.4} {}", b.0, b.1); }
    println!("found {}", best.len());
}
