//! The automatic judge of a grasp-and-hold episode.
//!
//! **It stands in for the paper's raters and is not one of them.** The
//! paper rates each finished rollout from its terminal image, by five
//! humans and three vision-language models, on a 1-5 scale
//! (`docs/scoring.md`). The simulator has no one to ask, so this judge
//! reads the sim's ground truth instead (forces, dents, where the ball went)
//! and grades it with plain thresholds. Its numbers are not comparable with
//! the paper's ratings; they only let a closed loop in the sim be scored the
//! same way (quality 1-5, success iff quality >= 3, as `s_j >= 3` in the
//! paper).
//!
//! # Inputs ([`JudgeInputs`])
//!
//! Read from the sim at the end of the episode, plus one figure kept while it
//! ran ([`super::monitor`]): the normal force on each fingertip, how many of
//! the three grasping tips (first finger, middle finger, thumb: the ring
//! finger does not reach the ball) touch it, the deepest permanent dent, how
//! far the ball was pushed from where it started, and how long the hold at
//! the end has been stable (every grasping tip inside the widest force
//! window below, continuously, up to the end).
//!
//! # Grades ([`GRADES`]): quality = the worst criterion's grade
//!
//! | criterion | 5 | 4 | 3 | 2 | 1 |
//! |---|---|---|---|---|---|
//! | grasping tips in contact (of FF, MF, TH) | 3 | - | - | 2 | 0-1 |
//! | each grasping tip's force (N) | 0.30-1.20 | 0.25-1.50 | 0.20-1.80 | outside | - |
//! | deepest dent (mm) | <= 0.10 | <= 0.30 | <= 0.60 | <= 1.50 | more |
//! | ball displacement (mm) | <= 1.0 | <= 2.0 | <= 4.0 | <= 8.0 | more |
//! | stable hold at the end (s) | >= 1.0 | >= 0.6 | >= 0.3 | less | - |
//!
//! A tip touches when its force is above [`CONTACT_FORCE_N`]. With fewer
//! than three tips in contact the force grade is not looked at (the contact
//! grade already decides). **Success iff quality >= 3.** The reasons list
//! names every criterion below 5, so a label can be explained.

use serde::{Deserialize, Serialize};

/// A fingertip touches the ball when its normal force is above this (N).
pub const CONTACT_FORCE_N: f64 = 0.05;
/// The tips that grasp (FF, MF, TH), as indices into the four tactile tips.
pub const GRASP_TIPS: [usize; 3] = [0, 1, 3];
/// Names of the four tips, FF, MF, RF, TH.
pub const TIP_NAMES: [&str; 4] = ["ff", "mf", "rf", "th"];

/// What the judge reads (SI units in the names).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct JudgeInputs {
    /// Normal force on each tip at the end (N), FF, MF, RF, TH.
    pub tip_force_n: [f64; 4],
    /// Grasping tips (FF, MF, TH) touching at the end.
    pub grasp_tips_in_contact: u32,
    /// Deepest permanent dent any tip left (mm).
    pub max_dent_mm: f64,
    /// Distance from the ball's centre at the start to its centre at the end (mm).
    pub displacement_mm: f64,
    /// How long, up to the end, every grasping tip's force has been inside
    /// the widest force window (s); 0 when it is not at the end.
    pub stable_hold_s: f64,
    /// Episode length the monitor saw (s; informational).
    pub episode_s: f64,
}

/// One criterion's thresholds: `(grade, bound)` pairs, best grade first;
/// the first pair whose bound the value meets gives the grade, else
/// `otherwise`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Criterion {
    /// Name (the key in [`Judgement::grades`]).
    pub name: &'static str,
    /// How a value meets a bound.
    pub rule: Rule,
    /// `(grade, bound)`, best first.
    pub steps: &'static [(u8, Bound)],
    /// The grade when no step is met.
    pub otherwise: u8,
}

/// How a value is compared with a [`Bound`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rule {
    /// The value is at most the bound.
    AtMost,
    /// The value is at least the bound.
    AtLeast,
    /// Every grasping tip's force lies in the window.
    Inside,
}

/// A threshold: one number, or a window `[lo, hi]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Bound {
    /// One number.
    Value(f64),
    /// A closed window.
    Window(f64, f64),
}

/// The grades of the module docs, one row per criterion.
pub const GRADES: [Criterion; 5] = [
    Criterion { name: "contact", rule: Rule::AtLeast, steps: &[(5, Bound::Value(3.0)), (2, Bound::Value(2.0))], otherwise: 1 },
    Criterion {
        name: "force",
        rule: Rule::Inside,
        steps: &[(5, Bound::Window(0.30, 1.20)), (4, Bound::Window(0.25, 1.50)), (3, Bound::Window(0.20, 1.80))],
        otherwise: 2,
    },
    Criterion {
        name: "dent",
        rule: Rule::AtMost,
        steps: &[(5, Bound::Value(0.10)), (4, Bound::Value(0.30)), (3, Bound::Value(0.60)), (2, Bound::Value(1.50))],
        otherwise: 1,
    },
    Criterion {
        name: "displacement",
        rule: Rule::AtMost,
        steps: &[(5, Bound::Value(1.0)), (4, Bound::Value(2.0)), (3, Bound::Value(4.0)), (2, Bound::Value(8.0))],
        otherwise: 1,
    },
    Criterion {
        name: "hold",
        rule: Rule::AtLeast,
        steps: &[(5, Bound::Value(1.0)), (4, Bound::Value(0.6)), (3, Bound::Value(0.3))],
        otherwise: 2,
    },
];

/// The widest window of the force criterion (N): what "stable hold" means.
pub const HOLD_WINDOW_N: (f64, f64) = (0.20, 1.80);

/// Quality at or above which an episode is a success (the paper's `s >= 3`).
pub const SUCCESS_QUALITY: u8 = 3;

/// The verdict.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Judgement {
    /// Success iff `quality >= 3`.
    pub success: bool,
    /// 1-5: the worst criterion's grade.
    pub quality: u8,
    /// Each criterion's grade, in [`GRADES`] order (`force` is absent when
    /// fewer than three tips touch).
    pub grades: Vec<(String, u8)>,
    /// One line per criterion below 5, saying why.
    pub reasons: Vec<String>,
    /// What it read.
    pub inputs: JudgeInputs,
}

impl Criterion {
    fn meets(&self, bound: Bound, value: f64, forces: &[f64]) -> bool {
        match (self.rule, bound) {
            (Rule::AtMost, Bound::Value(b)) => value <= b,
            (Rule::AtLeast, Bound::Value(b)) => value >= b,
            (Rule::Inside, Bound::Window(lo, hi)) => forces.iter().all(|f| (lo..=hi).contains(f)),
            _ => false,
        }
    }

    /// The grade of `value` (or of `forces`, for [`Rule::Inside`]).
    pub fn grade(&self, value: f64, forces: &[f64]) -> u8 {
        self.steps.iter().find(|(_, b)| self.meets(*b, value, forces)).map_or(self.otherwise, |(g, _)| *g)
    }
}

/// Whether every grasping tip's force is inside [`HOLD_WINDOW_N`] (the
/// monitor's "stable hold").
pub fn holding(tip_force_n: &[f64; 4]) -> bool {
    GRASP_TIPS.iter().all(|&i| (HOLD_WINDOW_N.0..=HOLD_WINDOW_N.1).contains(&tip_force_n[i]))
}

/// Judges one episode.
pub fn judge(inputs: &JudgeInputs) -> Judgement {
    let forces: Vec<f64> = GRASP_TIPS.iter().map(|&i| inputs.tip_force_n[i]).collect();
    let mut grades = Vec::new();
    let mut reasons = Vec::new();
    for c in &GRADES {
        let (value, text) = match c.name {
            "contact" => (f64::from(inputs.grasp_tips_in_contact), format!("{} of 3 grasping tips touch", inputs.grasp_tips_in_contact)),
            "force" => {
                if inputs.grasp_tips_in_contact < 3 {
                    continue;
                }
                let shown: Vec<String> = GRASP_TIPS.iter().map(|&i| format!("{} {:.2} N", TIP_NAMES[i], inputs.tip_force_n[i])).collect();
                (0.0, format!("tip forces {}", shown.join(", ")))
            }
            "dent" => (inputs.max_dent_mm, format!("deepest dent {:.2} mm", inputs.max_dent_mm)),
            "displacement" => (inputs.displacement_mm, format!("ball pushed {:.2} mm", inputs.displacement_mm)),
            "hold" => (inputs.stable_hold_s, format!("stable hold {:.2} s at the end", inputs.stable_hold_s)),
            _ => continue,
        };
        let g = c.grade(value, &forces);
        if g < 5 {
            reasons.push(format!("{}: {text} (grade {g})", c.name));
        }
        grades.push((c.name.to_owned(), g));
    }
    let quality = grades.iter().map(|(_, g)| *g).min().unwrap_or(1);
    Judgement { success: quality >= SUCCESS_QUALITY, quality, grades, reasons, inputs: *inputs }
}

impl Judgement {
    /// The thresholds as JSON (recorded beside the verdict, so a file says
    /// what it was judged against).
    pub fn thresholds_json() -> serde_json::Value {
        let rows: Vec<serde_json::Value> = GRADES
            .iter()
            .map(|c| {
                let steps: Vec<serde_json::Value> = c
                    .steps
                    .iter()
                    .map(|(g, b)| match b {
                        Bound::Value(v) => serde_json::json!({"grade": g, "bound": v}),
                        Bound::Window(lo, hi) => serde_json::json!({"grade": g, "window": [lo, hi]}),
                    })
                    .collect();
                let rule = match c.rule {
                    Rule::AtMost => "at_most",
                    Rule::AtLeast => "at_least",
                    Rule::Inside => "inside",
                };
                serde_json::json!({"criterion": c.name, "rule": rule, "steps": steps, "otherwise": c.otherwise})
            })
            .collect();
        serde_json::json!({
            "criteria": rows,
            "quality": "the worst criterion's grade",
            "success": format!("quality >= {SUCCESS_QUALITY}"),
            "contact_force_n": CONTACT_FORCE_N,
            "hold_window_n": [HOLD_WINDOW_N.0, HOLD_WINDOW_N.1],
        })
    }

    /// A one-line summary (the outcome note of the episode).
    pub fn note(&self) -> String {
        let verdict = if self.success { "success" } else { "failure" };
        if self.reasons.is_empty() {
            format!("judge: {verdict}, quality {}", self.quality)
        } else {
            format!("judge: {verdict}, quality {}: {}", self.quality, self.reasons.join("; "))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn good() -> JudgeInputs {
        JudgeInputs {
            tip_force_n: [0.6, 0.7, 0.0, 0.8],
            grasp_tips_in_contact: 3,
            max_dent_mm: 0.0,
            displacement_mm: 0.4,
            stable_hold_s: 1.5,
            episode_s: 3.0,
        }
    }

    fn grade_of(j: &Judgement, name: &str) -> Option<u8> {
        j.grades.iter().find(|(n, _)| n == name).map(|(_, g)| *g)
    }

    #[test]
    fn a_firm_gentle_hold_is_a_five() {
        let j = judge(&good());
        assert_eq!((j.success, j.quality), (true, 5), "{j:?}");
        assert!(j.reasons.is_empty());
    }

    /// Hand-worked rows, one criterion moved at a time: the quality is that
    /// criterion's grade from the table in the module docs.
    #[test]
    fn each_criterion_grades_by_its_table_row() {
        type Case = (fn(&mut JudgeInputs), &'static str, u8);
        let cases: [Case; 16] = [
            // dent 0.25 mm: <= 0.30 -> 4
            (|i| i.max_dent_mm = 0.25, "dent", 4),
            // dent 0.60 exactly: <= 0.60 -> 3 (bounds are inclusive)
            (|i| i.max_dent_mm = 0.60, "dent", 3),
            // dent 0.61: -> 2, a failure
            (|i| i.max_dent_mm = 0.61, "dent", 2),
            (|i| i.max_dent_mm = 2.0, "dent", 1),
            (|i| i.displacement_mm = 1.5, "displacement", 4),
            (|i| i.displacement_mm = 4.5, "displacement", 2),
            (|i| i.displacement_mm = 9.0, "displacement", 1),
            (|i| i.stable_hold_s = 0.7, "hold", 4),
            (|i| i.stable_hold_s = 0.3, "hold", 3),
            (|i| i.stable_hold_s = 0.29, "hold", 2),
            // the weakest tip 0.27 N: outside [0.30, 1.20], inside [0.25, 1.50] -> 4
            (|i| i.tip_force_n[3] = 0.27, "force", 4),
            // 1.70 N: inside [0.20, 1.80] only -> 3
            (|i| i.tip_force_n[0] = 1.70, "force", 3),
            (|i| i.tip_force_n[1] = 0.15, "force", 2),
            // The ring finger is not a grasping tip: its force is not judged.
            (|i| i.tip_force_n[2] = 3.0, "force", 5),
            (
                |i| {
                    i.grasp_tips_in_contact = 2;
                    i.tip_force_n[3] = 0.0;
                },
                "contact",
                2,
            ),
            (|i| i.grasp_tips_in_contact = 1, "contact", 1),
        ];
        for (change, name, want) in cases {
            let mut inputs = good();
            change(&mut inputs);
            let j = judge(&inputs);
            assert_eq!(grade_of(&j, name), Some(want), "{name}: {inputs:?} -> {j:?}");
            assert_eq!(j.quality, want, "{inputs:?}");
            assert_eq!(j.success, want >= 3);
            assert_eq!(j.reasons.len(), usize::from(want < 5), "{j:?}");
        }
    }

    #[test]
    fn the_worst_criterion_decides_and_missing_contact_skips_the_force_grade() {
        let mut i = good();
        i.max_dent_mm = 0.25; // 4
        i.displacement_mm = 3.0; // 3
        let j = judge(&i);
        assert_eq!((j.quality, j.success, j.reasons.len()), (3, true, 2));
        i.grasp_tips_in_contact = 0;
        i.tip_force_n = [0.0; 4];
        let j = judge(&i);
        assert_eq!((j.quality, j.success), (1, false));
        assert_eq!(grade_of(&j, "force"), None);
        assert!(j.note().starts_with("judge: failure, quality 1: contact: 0 of 3"), "{}", j.note());
    }

    #[test]
    fn holding_is_the_widest_force_window_on_every_grasping_tip() {
        assert!(holding(&[0.2, 1.8, 0.0, 1.0]));
        assert!(!holding(&[0.19, 1.0, 0.0, 1.0]));
        assert!(!holding(&[1.0, 1.0, 5.0, 1.81]));
        assert!(holding(&[1.0, 1.0, 5.0, 1.0]));
    }

    #[test]
    fn the_thresholds_are_recorded_as_the_table_says() {
        let t = Judgement::thresholds_json();
        assert_eq!(t["criteria"].as_array().map(Vec::len), Some(5));
        assert_eq!(t["criteria"][2]["criterion"], "dent");
        assert_eq!(t["criteria"][2]["steps"][2]["bound"], 0.6);
        assert_eq!(t["criteria"][1]["steps"][0]["window"][1], 1.2);
    }
}
