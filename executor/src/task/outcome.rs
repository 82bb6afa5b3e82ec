//! The task's result of one episode, and how it goes into the episode file.
//!
//! [`TaskResult::label_episode`] labels the episode with the judge's outcome
//! exactly as `tacsushi-executor label` does (the `episode` record's
//! `outcome`, `outcome_note` = [`Judgement::note`], `labelled_unix_ns`; the
//! same atomic rewrite), and adds two metadata records
//! (`recording/RECORDING.md`): `task` (the ball, and the demonstrator's plan
//! when a script acted) and `judge` (inputs, grades, verdict, thresholds).
//! `tacsushi-dataset` then accepts the episode without a manual `label`.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Serialize;

use super::demonstrator::DemoPlan;
use super::judge::Judgement;
use super::spec::TaskSpec;
use crate::record::{Outcome, RecordError};

/// `format` of the `task` record.
pub const TASK_FORMAT: &str = "tacsushi-sim-task/1";
/// `judge` key of the `judge` record: who judged.
pub const JUDGE_NAME: &str =
    "tacsushi-judge/1 (automatic, from the sim's ground truth; stands in for the paper's human and VLM raters, not one of them)";
/// Name of the metadata record holding the task spec.
pub const TASK_METADATA: &str = "task";
/// Name of the metadata record holding the judge's inputs and verdict.
pub const JUDGE_METADATA: &str = "judge";

/// What the task says about one episode (in the run summary under `task`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TaskResult {
    /// The ball.
    pub spec: TaskSpec,
    /// The scripted demonstrator's plan (`None` for a policy rollout).
    pub demonstrator: Option<DemoPlan>,
    /// The verdict.
    pub judgement: Judgement,
}

impl TaskResult {
    /// The episode's outcome.
    pub fn outcome(&self) -> Outcome {
        if self.judgement.success { Outcome::Success } else { Outcome::Failure }
    }

    /// The `task` and `judge` metadata records.
    pub fn metadata(&self) -> Vec<(String, BTreeMap<String, String>)> {
        let s = &self.spec;
        let mut task: BTreeMap<String, String> = [
            ("format", TASK_FORMAT.to_owned()),
            ("name", super::TASK_NAME.to_owned()),
            ("seed", s.seed.to_string()),
            ("split", s.split.as_str().to_owned()),
            ("ball_radius_m", s.radius_m.to_string()),
            ("ball_centre_m", json(&s.centre_m)),
            ("ball_stiffness_n_per_m", s.stiffness_n_per_m.to_string()),
            ("ball_yield_depth_m", s.yield_depth_m.to_string()),
            ("ball_yield_force_n", s.yield_force_n().to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_owned(), v))
        .collect();
        if let Some(plan) = &self.demonstrator {
            task.insert("demonstrator_intent".into(), plan.intent.as_str().to_owned());
            task.insert("demonstrator_plan".into(), plan.to_json().to_string());
        }
        let j = &self.judgement;
        let grades: serde_json::Map<String, serde_json::Value> = j.grades.iter().map(|(n, g)| (n.clone(), (*g).into())).collect();
        let judge: BTreeMap<String, String> = [
            ("judge", JUDGE_NAME.to_owned()),
            ("outcome", self.outcome().as_str().to_owned()),
            ("quality", j.quality.to_string()),
            ("grades", serde_json::Value::Object(grades).to_string()),
            ("reasons", json(&j.reasons)),
            ("inputs", json(&j.inputs)),
            ("thresholds", Judgement::thresholds_json().to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_owned(), v))
        .collect();
        vec![(TASK_METADATA.to_owned(), task), (JUDGE_METADATA.to_owned(), judge)]
    }

    /// Labels the finished episode at `path` with the judge's outcome and
    /// writes the `task` and `judge` records (one atomic rewrite).
    pub fn label_episode(&self, path: &Path) -> Result<(), RecordError> {
        crate::record::label_with(path, self.outcome(), &self.judgement.note(), &self.metadata())
    }
}

/// JSON text of a value (`null` if it cannot be serialized).
fn json<T: Serialize>(value: &T) -> String {
    serde_json::to_string(value).unwrap_or_else(|_| "null".to_owned())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::task::{Intent, JudgeInputs, Split, judge};

    #[test]
    fn the_records_hold_the_spec_the_plan_and_the_verdict() {
        let spec = TaskSpec::draw(5, Split::HeldOut);
        let inputs = JudgeInputs {
            tip_force_n: [0.5, 0.5, 0.0, 0.5],
            grasp_tips_in_contact: 3,
            max_dent_mm: 0.9,
            displacement_mm: 0.2,
            stable_hold_s: 2.0,
            episode_s: 3.0,
        };
        let result = TaskResult { spec, demonstrator: Some(DemoPlan::draw(5, Intent::OverSqueeze, 3.0)), judgement: judge(&inputs) };
        assert_eq!(result.outcome(), Outcome::Failure);
        let records = result.metadata();
        let (task, judged) = (&records[0].1, &records[1].1);
        assert_eq!((records[0].0.as_str(), records[1].0.as_str()), ("task", "judge"));
        assert_eq!(
            (task["split"].as_str(), task["seed"].as_str(), task["demonstrator_intent"].as_str()),
            ("held_out", "5", "over_squeeze")
        );
        assert_eq!((judged["outcome"].as_str(), judged["quality"].as_str()), ("failure", "2"));
        let back: JudgeInputs = serde_json::from_str(&judged["inputs"]).unwrap();
        assert_eq!(back, inputs);
        let grades: serde_json::Value = serde_json::from_str(&judged["grades"]).unwrap();
        assert_eq!(grades["dent"], 2);
        assert!(judged["judge"].contains("not one of them"));
    }
}
