//! `check-pose`: self-collision and fingertip positions for poses on stdin.
//!
//! One JSON value per line: an array of 16 joint values (observation order)
//! or 13 actuator values (hand order), or an object `{"joints": [...]}` /
//! `{"actuators": [...]}`. One JSON object per line goes to stdout; a
//! malformed line gets a JSON error object on stderr instead. Blank lines
//! are skipped (line numbers still count them).

use std::io::{BufRead, Write};

use anyhow::Context;
use clap::{Args, ValueEnum};
use serde::Serialize;
use serde_json::Value;

use tacsushi_executor::guard::DEFAULT_COLLISION_MARGIN_M;
use tacsushi_executor::hand::{
    ACTUATOR_COUNT, Actuator, ActuatorVector, CollisionModel, CollisionReport, Finger, JOINT_COUNT, Joint, JointVector, SplitPolicy,
    actuators_to_joints,
};

/// Long description shown by `check-pose --help`.
pub const LONG_ABOUT: &str = "\
Check hand poses for self-collision with the capsule model of the Shadow Hand Lite.

Reads one pose per line on stdin, as JSON:
  [16 numbers]                 joints, observation order: FFJ4 FFJ3 FFJ2 FFJ1 MFJ4..MFJ1
                               RFJ4..RFJ1 THJ5 THJ4 THJ2 THJ1 (rad)
  [13 numbers]                 actuators, hand order: FFJ0 FFJ3 FFJ4 MFJ0 MFJ3 MFJ4 RFJ0 RFJ3
                               RFJ4 THJ1 THJ2 THJ4 THJ5 (rad; J0 = J1 + J2)
  {\"joints\": [16 numbers]} or {\"actuators\": [13 numbers]}

An actuator pose leaves each finger's J1/J2 split free: the tendon allows every
J2 in [J0/2, min(J0, pi/2)] with J1 = J0 - J2. By default (--split interval) the whole
interval of every finger is checked, as the executor's guard does; the reported distances
and fingertips are those of the worst split found. A joint pose must have J1 <= J2 in every
finger (the tendon keeps it so); one that does not is refused as an invalid line.

Writes one JSON object per pose on stdout: line, input, split (actuator input: interval,
equal or middle-first), split_j2 (J2 of ff, mf, rf at the evaluated split), min_distance
(m, signed; negative = penetration), min_distance_lower_bound (interval: a proven bound over
the whole interval), closest_pair, colliding_pairs (closer than the margin), fingertips
(ff, mf, rf, th fingertip frame origins in the palm frame, m), limit_violations, collides.
A malformed or unreachable line writes {\"line\", \"error\", \"expected\"} to stderr and is
skipped.

Exit status: 0 if every line parsed and none collides, 1 if any pose collides, 2 if any line
was malformed (or on a usage error), 3 if stdin or stdout failed.";

/// Examples shown after the options.
pub const AFTER_HELP: &str = "\
Examples:
  # The open hand: free (neighbouring fingertips 2.8 mm apart), exit 0.
  echo '[0,0,0,0, 0,0,0,0, 0,0,0,0, 0,0,0,0]' | tacsushi-executor check-pose

  # FFJ4 = +20 deg (actuator order) drives the first finger into the middle one, exit 1.
  echo '{\"actuators\":[0,0,0.349, 0,0,0, 0,0,0, 0,0,0,0]}' | tacsushi-executor check-pose

  # A stricter margin, evaluating only the equal J1/J2 split (a diagnostic: not conservative).
  tacsushi-executor check-pose --margin 0.002 --split equal < poses.jsonl";

/// Options of `check-pose`.
#[derive(Debug, Clone, Args)]
pub struct CheckPoseArgs {
    /// Collision margin in metres: a pair closer than this counts as colliding.
    /// Must stay below 0.0028 (the open hand's fingertip gap) to be useful.
    #[arg(long, env = "TACSUSHI_COLLISION_MARGIN", default_value_t = DEFAULT_COLLISION_MARGIN_M, value_parser = parse_margin)]
    pub margin: f64,

    /// For actuator input: which J1/J2 splits of each J0 to evaluate.
    /// `interval` checks every reachable split and reports the worst;
    /// `equal` and `middle-first` evaluate one end only (not conservative).
    #[arg(long, value_enum, default_value_t = SplitArg::Interval)]
    pub split: SplitArg,
}

/// `--split` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum SplitArg {
    /// J1 = J2 = J0/2.
    Equal,
    /// J2 = min(J0, pi/2), J1 = J0 - J2.
    MiddleFirst,
    /// The whole interval between the two ends; report the worst split.
    #[value(alias = "both")]
    Interval,
}

fn parse_margin(text: &str) -> Result<f64, String> {
    let value: f64 = text.trim().parse().map_err(|e| format!("{text:?} is not a number: {e}"))?;
    if value.is_finite() && value >= 0.0 { Ok(value) } else { Err(format!("margin must be a finite number of metres >= 0, got {text}")) }
}

/// A parsed input line.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Pose {
    Joints(JointVector),
    Actuators(ActuatorVector),
}

const EXPECTED: &str = "a JSON array of 16 joint values (FFJ4..THJ1) or 13 actuator values (FFJ0..THJ5), or {\"joints\":[16 numbers]} or {\"actuators\":[13 numbers]}";

fn numbers<const N: usize>(values: &[Value], what: &str) -> Result<[f64; N], String> {
    if values.len() != N {
        return Err(format!("{what} needs {N} values, got {}", values.len()));
    }
    let mut out = [0.0; N];
    for (i, (slot, v)) in out.iter_mut().zip(values).enumerate() {
        match v.as_f64() {
            Some(x) if x.is_finite() => *slot = x,
            _ => return Err(format!("{what} value {i} is not a finite number: {v}")),
        }
    }
    Ok(out)
}

/// Refuses a joint pose the coupling cannot reach: J1 > J2 in a finger.
fn reachable(pose: Pose) -> Result<Pose, String> {
    if let Pose::Joints(q) = &pose {
        for (j2, j1) in [(Joint::FFJ2, Joint::FFJ1), (Joint::MFJ2, Joint::MFJ1), (Joint::RFJ2, Joint::RFJ1)] {
            let (v2, v1) = (q[j2.index()], q[j1.index()]);
            if v1 > v2 {
                return Err(format!(
                    "{} {v1} > {} {v2}: unreachable, the tendon keeps J1 <= J2 (give actuators to check every split of J0 = J1 + J2)",
                    j1.name(),
                    j2.name()
                ));
            }
        }
    }
    Ok(pose)
}

fn parse_line(text: &str) -> Result<Pose, String> {
    parse_json(text).and_then(reachable)
}

fn parse_json(text: &str) -> Result<Pose, String> {
    let value: Value = serde_json::from_str(text).map_err(|e| format!("not JSON: {e}"))?;
    match &value {
        Value::Array(values) => match values.len() {
            JOINT_COUNT => numbers(values, "joints").map(Pose::Joints),
            ACTUATOR_COUNT => numbers(values, "actuators").map(Pose::Actuators),
            n => Err(format!("an array needs 16 (joints) or 13 (actuators) values, got {n}")),
        },
        Value::Object(map) => {
            let keys: Vec<&String> = map.keys().collect();
            match (map.get("joints"), map.get("actuators"), keys.len()) {
                (Some(Value::Array(v)), None, 1) => numbers(v, "joints").map(Pose::Joints),
                (None, Some(Value::Array(v)), 1) => numbers(v, "actuators").map(Pose::Actuators),
                _ => Err(format!("an object needs exactly one key, \"joints\" or \"actuators\", holding an array; got keys {keys:?}")),
            }
        }
        other => Err(format!("expected an array or an object, got {other}")),
    }
}

#[derive(Debug, Serialize)]
struct PairOut {
    a: &'static str,
    b: &'static str,
    distance: f64,
}

#[derive(Debug, Serialize)]
struct SplitOut {
    ff: f64,
    mf: f64,
    rf: f64,
}

#[derive(Debug, Serialize)]
struct Fingertips {
    ff: [f64; 3],
    mf: [f64; 3],
    rf: [f64; 3],
    th: [f64; 3],
}

#[derive(Debug, Serialize)]
struct LimitViolation {
    name: &'static str,
    value: f64,
    lower: f64,
    upper: f64,
}

#[derive(Debug, Serialize)]
struct PoseOut {
    line: usize,
    input: &'static str,
    split: Option<&'static str>,
    split_j2: Option<SplitOut>,
    min_distance: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    min_distance_lower_bound: Option<f64>,
    closest_pair: [&'static str; 2],
    colliding_pairs: Vec<PairOut>,
    fingertips: Fingertips,
    limit_violations: Vec<LimitViolation>,
    collides: bool,
}

#[derive(Debug, Serialize)]
struct LineErrorOut<'a> {
    line: usize,
    error: &'a str,
    expected: &'a str,
}

/// What one pose was evaluated to.
struct Evaluated {
    report: CollisionReport,
    /// The joints the report is for.
    joints: JointVector,
    /// The split mode, for actuator input.
    split: Option<&'static str>,
    /// Interval mode: the proven lower bound over the interval (m).
    lower_bound: Option<f64>,
    collides: bool,
}

/// Evaluates one pose.
fn evaluate(model: &CollisionModel, pose: &Pose, args: &CheckPoseArgs) -> anyhow::Result<Evaluated> {
    let single = |q: JointVector, split: Option<&'static str>| -> anyhow::Result<Evaluated> {
        let report = model.check(&q, args.margin)?;
        Ok(Evaluated { collides: report.collides(), report, joints: q, split, lower_bound: None })
    };
    match (pose, args.split) {
        (Pose::Joints(q), _) => single(*q, None),
        (Pose::Actuators(a), SplitArg::Equal | SplitArg::MiddleFirst) => {
            let policy = if args.split == SplitArg::Equal { SplitPolicy::Equal } else { SplitPolicy::MiddleFirst };
            single(actuators_to_joints(a, policy), Some(policy.name()))
        }
        (Pose::Actuators(a), SplitArg::Interval) => {
            let r = model.check_actuators(a, args.margin)?;
            Ok(Evaluated {
                collides: r.collides,
                joints: r.worst_joints,
                split: Some("interval"),
                lower_bound: Some(r.lower_bound),
                report: r.worst,
            })
        }
    }
}

fn limit_violations(pose: &Pose) -> Vec<LimitViolation> {
    let mut out = Vec::new();
    let mut push = |name: &'static str, value: f64, lower: f64, upper: f64| {
        if !(value >= lower && value <= upper) {
            out.push(LimitViolation { name, value, lower, upper });
        }
    };
    match pose {
        Pose::Joints(q) => Joint::ALL.iter().for_each(|j| {
            let l = j.limits();
            push(j.name(), q[j.index()], l.lower, l.upper);
        }),
        Pose::Actuators(a) => Actuator::ALL.iter().for_each(|act| {
            let l = act.limits();
            push(act.name(), a[act.index()], l.lower, l.upper);
        }),
    }
    out
}

/// Rounds to `1 / per_metre` m: distances come from parry in f32
/// millimetres, good to about 10 nm, so more digits would only show float
/// noise. Dividing by the exact power of ten prints the short decimal.
fn round_to(value: f64, per_metre: f64) -> f64 {
    (value * per_metre).round() / per_metre
}

/// Distance output resolution: 10 nm.
const DISTANCE_PER_M: f64 = 1e8;
/// Position output resolution: 1 nm (forward kinematics is f64).
const POSITION_PER_M: f64 = 1e9;

fn pose_output(line: usize, model: &CollisionModel, pose: &Pose, args: &CheckPoseArgs) -> anyhow::Result<PoseOut> {
    let Evaluated { report, joints: q, split, lower_bound, collides } = evaluate(model, pose, args)?;
    let frames = model.kinematics().forward(&q);
    let tip = |f: Finger| {
        let p = frames.fingertip(f);
        [p.x, p.y, p.z].map(|v| round_to(v, POSITION_PER_M))
    };
    Ok(PoseOut {
        line,
        input: match pose {
            Pose::Joints(_) => "joints",
            Pose::Actuators(_) => "actuators",
        },
        split,
        split_j2: split.map(|_| SplitOut { ff: q[Joint::FFJ2.index()], mf: q[Joint::MFJ2.index()], rf: q[Joint::RFJ2.index()] }),
        min_distance: round_to(report.min_distance, DISTANCE_PER_M),
        min_distance_lower_bound: lower_bound.map(|d| round_to(d, DISTANCE_PER_M)),
        closest_pair: [report.closest_pair.0.name(), report.closest_pair.1.name()],
        colliding_pairs: report
            .colliding_pairs
            .iter()
            .map(|p| PairOut { a: p.a.name(), b: p.b.name(), distance: round_to(p.distance, DISTANCE_PER_M) })
            .collect(),
        fingertips: Fingertips { ff: tip(Finger::First), mf: tip(Finger::Middle), rf: tip(Finger::Ring), th: tip(Finger::Thumb) },
        limit_violations: limit_violations(pose),
        collides,
    })
}

/// Runs `check-pose` over `input`, writing results to `out` and line errors
/// to `err`. Returns the exit code (0, 1 or 2); `Err` only for I/O failures.
pub fn run(args: &CheckPoseArgs, input: impl BufRead, mut out: impl Write, mut err: impl Write) -> anyhow::Result<u8> {
    let model = CollisionModel::new();
    let (mut any_collides, mut any_malformed) = (false, false);
    for (index, line) in input.lines().enumerate() {
        let number = index + 1;
        let text = line.with_context(|| format!("reading line {number} of stdin"))?;
        if text.trim().is_empty() {
            continue;
        }
        match parse_line(&text) {
            Ok(pose) => {
                let result = pose_output(number, &model, &pose, args)?;
                any_collides |= result.collides;
                serde_json::to_writer(&mut out, &result).context("writing stdout")?;
                writeln!(out).context("writing stdout")?;
            }
            Err(message) => {
                any_malformed = true;
                let e = LineErrorOut { line: number, error: &message, expected: EXPECTED };
                serde_json::to_writer(&mut err, &e).context("writing stderr")?;
                writeln!(err).context("writing stderr")?;
            }
        }
    }
    out.flush().context("writing stdout")?;
    Ok(if any_malformed {
        2
    } else if any_collides {
        1
    } else {
        0
    })
}

/// [`run`] on the process's stdin, stdout and stderr.
pub fn run_stdio(args: &CheckPoseArgs) -> anyhow::Result<u8> {
    let stdin = std::io::stdin();
    run(args, stdin.lock(), std::io::stdout().lock(), std::io::stderr().lock())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(split: SplitArg) -> CheckPoseArgs {
        CheckPoseArgs { margin: DEFAULT_COLLISION_MARGIN_M, split }
    }

    fn run_text(text: &str, split: SplitArg) -> (u8, Vec<Value>, Vec<Value>) {
        let (mut out, mut err) = (Vec::new(), Vec::new());
        let code = run(&args(split), text.as_bytes(), &mut out, &mut err).expect("in-memory I/O");
        let parse =
            |b: &[u8]| -> Vec<Value> { String::from_utf8_lossy(b).lines().map(|l| serde_json::from_str(l).expect("JSON line")).collect() };
        (code, parse(&out), parse(&err))
    }

    #[test]
    fn parses_every_form() {
        let zeros16 = format!("[{}]", vec!["0"; 16].join(","));
        let zeros13 = format!("[{}]", vec!["0"; 13].join(","));
        assert_eq!(parse_line(&zeros16), Ok(Pose::Joints([0.0; 16])));
        assert_eq!(parse_line(&zeros13), Ok(Pose::Actuators([0.0; 13])));
        assert_eq!(parse_line(&format!("{{\"joints\":{zeros16}}}")), Ok(Pose::Joints([0.0; 16])));
        assert_eq!(parse_line(&format!("{{\"actuators\":{zeros13}}}")), Ok(Pose::Actuators([0.0; 13])));
        assert!(parse_line("[1,2,3]").unwrap_err().contains("got 3"));
        assert!(parse_line(&format!("{{\"joints\":{zeros13}}}")).unwrap_err().contains("16"));
        assert!(parse_line(&format!("{{\"joints\":{zeros16},\"x\":1}}")).is_err());
        assert!(parse_line("[0,0,0,0, 0,0,0,0, 0,0,0,0, 0,0,0,\"a\"]").unwrap_err().contains("value 15"));
        assert!(parse_line("[0,0,0,0, 0,0,0,0, 0,0,0,0, 0,0,0,1e999]").is_err());
        assert!(parse_line("nope").unwrap_err().starts_with("not JSON"));
        assert!(parse_line("3").is_err());
    }

    #[test]
    fn open_hand_is_free() {
        let (code, out, err) = run_text("[0,0,0,0, 0,0,0,0, 0,0,0,0, 0,0,0,0]\n", SplitArg::Interval);
        assert_eq!(code, 0);
        assert!(err.is_empty());
        let o = &out[0];
        assert_eq!(o["line"], 1);
        assert_eq!(o["collides"], false);
        assert_eq!(o["input"], "joints");
        assert_eq!(o["split"], Value::Null);
        let d = o["min_distance"].as_f64().expect("number");
        assert!((d - 0.0028).abs() < 1e-4, "{d}");
        // Doc FK vector 1.
        let ff: Vec<f64> = o["fingertips"]["ff"].as_array().expect("array").iter().filter_map(Value::as_f64).collect();
        assert!((ff[0] - 0.033).abs() < 1e-6 && ff[1].abs() < 1e-6 && (ff[2] - 0.191).abs() < 1e-6);
        let th = o["fingertips"]["th"][0].as_f64().expect("number");
        assert!((th - 0.102943).abs() < 1e-6);
        assert_eq!(o["colliding_pairs"].as_array().map(Vec::len), Some(0));
    }

    #[test]
    fn collision_sets_exit_one_and_names_the_pair() {
        let text = "{\"actuators\":[0,0,0.349, 0,0,0, 0,0,0, 0,0,0,0]}\n";
        let (code, out, _) = run_text(text, SplitArg::Interval);
        assert_eq!(code, 1);
        assert_eq!(out[0]["collides"], true);
        assert_eq!(out[0]["input"], "actuators");
        let pairs = out[0]["colliding_pairs"].as_array().expect("array");
        assert!(
            pairs.iter().any(|p| p["a"] == "ffproximal" && p["b"] == "mfproximal" || p["a"] == "mfproximal" && p["b"] == "ffproximal"),
            "{pairs:?}"
        );
    }

    #[test]
    fn split_choice_matters() {
        // Clear with the equal split, colliding middle-first (see the collision tests).
        let text = "[1.2,0.1,0, 0,0.8,-0.14, 0,0,0, 0,0,0,0]\n";
        let (code, out, _) = run_text(text, SplitArg::Equal);
        assert_eq!((code, out[0]["split"].as_str()), (0, Some("equal")));
        let (code, out, _) = run_text(text, SplitArg::MiddleFirst);
        assert_eq!((code, out[0]["split"].as_str()), (1, Some("middle-first")));
        let (code, out, _) = run_text(text, SplitArg::Interval);
        assert_eq!((code, out[0]["split"].as_str()), (1, Some("interval")));
        assert!(out[0]["split_j2"]["ff"].as_f64().expect("number") > 0.9, "{:?}", out[0]);
    }

    /// The review's pose: both split ends clear the margin (1.001 mm), an
    /// interior split collides; the default mode catches it.
    #[test]
    fn interior_split_collision_exits_one() {
        let text = "{\"actuators\":[1.534249, 0.975435, -0.120586, 0.766188, 0.937229, 0.167678, 2.102556, 1.167729, -0.158456, 0.66466, 0.217258, 0.942569, -0.012371]}\n";
        for end in [SplitArg::Equal, SplitArg::MiddleFirst] {
            assert_eq!(run_text(text, end).0, 0);
        }
        let (code, out, _) = run_text(text, SplitArg::Interval);
        assert_eq!(code, 1, "{out:?}");
        assert_eq!(out[0]["closest_pair"], serde_json::json!(["ffdistal", "thdistal"]));
        let j2 = out[0]["split_j2"]["ff"].as_f64().expect("number");
        assert!(j2 > 0.82 && j2 < 1.52, "{j2}");
        assert!(out[0]["min_distance_lower_bound"].as_f64().expect("number") <= out[0]["min_distance"].as_f64().expect("number"));
    }

    /// A joint pose with J1 > J2 cannot be reached: refused, exit 2.
    #[test]
    fn unreachable_joint_pose_is_refused() {
        let text = "[0,0,0.2,1.0, 0,0,0,0, 0,0,0,0, 0,0,0,0]\n"; // FFJ2 0.2, FFJ1 1.0
        let (code, out, err) = run_text(text, SplitArg::Interval);
        assert_eq!((code, out.len(), err.len()), (2, 0, 1));
        let message = err[0]["error"].as_str().expect("string");
        assert!(message.contains("FFJ1 1 > FFJ2 0.2") && message.contains("J1 <= J2"), "{message}");
        // J1 == J2 is reachable.
        assert_eq!(run_text("[0,0,0.5,0.5, 0,0,0,0, 0,0,0,0, 0,0,0,0]\n", SplitArg::Interval).0, 0);
    }

    #[test]
    fn malformed_lines_are_reported_and_win_the_exit_code() {
        let text = "[0,0,0,0, 0,0,0,0, 0,0,0,0, 0,0,0,0]\n\n[1,2]\n{\"actuators\":[0,0,0.349, 0,0,0, 0,0,0, 0,0,0,0]}\n";
        let (code, out, err) = run_text(text, SplitArg::Interval);
        assert_eq!(code, 2);
        assert_eq!(out.len(), 2);
        assert_eq!(out[1]["line"], 4);
        assert_eq!(err.len(), 1);
        assert_eq!(err[0]["line"], 3);
        assert!(err[0]["error"].as_str().expect("string").contains("got 2"));
        assert!(err[0]["expected"].as_str().expect("string").contains("16 joint values"));
    }

    #[test]
    fn limit_violations_are_listed() {
        let text = "[0,0,0,0, 0,0,0,0, 0,0,0,0, 0,1.5,0,0]\n"; // THJ4 > 1.22173
        let (_, out, _) = run_text(text, SplitArg::Interval);
        let v = out[0]["limit_violations"].as_array().expect("array");
        assert_eq!(v.len(), 1);
        assert_eq!(v[0]["name"], "THJ4");
    }

    #[test]
    fn margin_parser() {
        assert_eq!(parse_margin("0.002"), Ok(0.002));
        assert!(parse_margin("-1").is_err());
        assert!(parse_margin("inf").is_err());
        assert!(parse_margin("x").is_err());
    }
}
