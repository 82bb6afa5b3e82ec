//! The sim task end to end (issue 24, items 1-2 and judged rollouts): the
//! `collect` command records scripted demonstrations through the servo loop,
//! the judge labels each one in the file, a re-run resumes, `tacsushi-dataset`
//! takes the set without a `label` step, and `run --task-seed` judges a policy
//! rollout on the same task. No assertion depends on how fast the machine is:
//! which outcome an episode gets may (the sim runs in real time), so the
//! tests check that the label, the judge's record and the summary agree with
//! each other and with the table-driven rule, never a particular outcome.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use tacsushi_executor::record::{self, EPISODE_METADATA};
use tacsushi_executor::task::{self, Intent};
use tacsushi_model::WorkerConfig;
use tacsushi_tests::{debug_bin, executor_bin, server_options, start_server, url, wait_serving};

type Records = BTreeMap<String, BTreeMap<String, String>>;

fn metadata(path: &Path) -> Records {
    let info = record::inspect(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(info.complete, "{} is not complete", path.display());
    info.metadata
}

/// The episode's label and the judge's record agree, and the label follows
/// the rule success iff quality >= 3.
fn check_judged(path: &Path, meta: &Records) -> (String, u8) {
    let episode = &meta[EPISODE_METADATA];
    let judge = meta.get("judge").unwrap_or_else(|| panic!("{}: no judge record", path.display()));
    let outcome = episode["outcome"].clone();
    assert!(outcome == "success" || outcome == "failure", "{}: outcome {outcome}", path.display());
    assert_eq!(judge["outcome"], outcome, "{}", path.display());
    let quality: u8 = judge["quality"].parse().expect("quality");
    assert!((1..=5).contains(&quality));
    assert_eq!(outcome == "success", quality >= 3, "{}: quality {quality}, {outcome}", path.display());
    assert!(episode["outcome_note"].starts_with(&format!("judge: {outcome}, quality {quality}")), "{episode:?}");
    let inputs: serde_json::Value = serde_json::from_str(&judge["inputs"]).expect("inputs JSON");
    for key in ["tip_force_n", "grasp_tips_in_contact", "max_dent_mm", "displacement_mm", "stable_hold_s"] {
        assert!(!inputs[key].is_null(), "{}: inputs lack {key}", path.display());
    }
    assert!(judge["judge"].contains("not one of them"));
    assert_eq!(episode["instruction"], task::INSTRUCTION);
    assert_eq!(episode["task"], task::TASK_NAME);
    (outcome, quality)
}

fn collect(dir: &Path) -> serde_json::Value {
    let out = Command::new(executor_bin())
        .args(["collect", "--out"])
        .arg(dir)
        .args(["--episodes", "3", "--seed", "11", "--failure-share", "0.34", "--duration", "1500ms", "--jobs", "2", "--json"])
        .output()
        .expect("run collect");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "collect failed: {stderr}");
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("collect --json: {e}: {}", String::from_utf8_lossy(&out.stdout)))
}

#[test]
fn collect_labels_every_episode_by_the_judge_resumes_and_feeds_the_dataset() {
    let dir = tempfile::tempdir().expect("temp dir");
    let set = dir.path().join("demos");
    let summary = collect(&set);
    assert_eq!((summary["recorded"].as_u64(), summary["skipped_complete"].as_u64()), (Some(3), Some(0)), "{summary}");
    let (mut successes, mut failures) = (0, 0);
    // floor(3 x 0.34) = 1 failure, at episode 2 (0-based): over-squeezing.
    let intents = [Intent::Grasp, Intent::Grasp, Intent::OverSqueeze];
    for (i, intent) in intents.iter().enumerate() {
        let path = set.join(format!("episode_{:06}.mcap", i + 1));
        let meta = metadata(&path);
        let (outcome, _) = check_judged(&path, &meta);
        if outcome == "success" {
            successes += 1
        } else {
            failures += 1
        }
        assert_eq!(meta[EPISODE_METADATA]["policy"], "scripted");
        assert_eq!(meta["task"]["demonstrator_intent"], intent.as_str(), "{path:?}");
        assert_eq!(meta["task"]["split"], "in_distribution");
        let line = &summary["episode_list"][i];
        assert_eq!((line["intent"].as_str(), line["outcome"].as_str()), (Some(intent.as_str()), Some(outcome.as_str())));
    }
    assert_eq!((summary["successes"].as_u64(), summary["failures"].as_u64()), (Some(successes), Some(failures)));
    assert_eq!(summary["by_intent"]["over_squeeze"].as_array().map(|a| a.iter().filter_map(|v| v.as_u64()).sum::<u64>()), Some(1));

    // Resume: episode 2 was interrupted (a partial file, no final one); the others are kept as they are.
    let second = set.join("episode_000002.mcap");
    std::fs::rename(&second, set.join("episode_000002.mcap.part")).expect("make a partial");
    let kept = std::fs::read(set.join("episode_000001.mcap")).expect("read 1");
    let again = collect(&set);
    assert_eq!((again["recorded"].as_u64(), again["skipped_complete"].as_u64()), (Some(1), Some(2)), "{again}");
    assert_eq!(again["episode_list"][1]["outcome"].as_str().map(|o| o != "skipped"), Some(true));
    check_judged(&second, &metadata(&second));
    assert!(!set.join("episode_000002.mcap.part").exists());
    assert_eq!(std::fs::read(set.join("episode_000001.mcap")).expect("read 1"), kept, "a complete episode is not redone");

    // The dataset takes the set as it is: every episode labelled, no `label` step.
    let out = Command::new(debug_bin("tacsushi-dataset"))
        .arg(&set)
        .arg("-o")
        .arg(dir.path().join("dataset"))
        .arg("--json")
        .output()
        .expect("dataset");
    assert!(out.status.success(), "tacsushi-dataset refused the set: {}", String::from_utf8_lossy(&out.stderr));
    let ds: serde_json::Value = serde_json::from_slice(&out.stdout).expect("dataset --json");
    assert_eq!(ds["total_episodes"].as_u64(), Some(3), "{ds}");
}

#[test]
fn collect_refuses_settings_it_cannot_use_naming_the_flag() {
    let dir = tempfile::tempdir().expect("temp dir");
    for (args, flag) in [
        (vec!["--failure-share", "1.5"], "--failure-share"),
        (vec!["--jobs", "0"], "--jobs"),
        (vec!["--episodes", "0"], "--episodes"),
        (vec!["--duration", "100ms"], "--duration"),
    ] {
        let out = Command::new(executor_bin()).args(["collect", "--out"]).arg(dir.path()).args(&args).output().expect("collect");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {stderr}");
        assert!(stderr.contains(flag), "{args:?}: {stderr}");
    }
    assert_eq!(std::fs::read_dir(dir.path()).expect("dir").count(), 0, "nothing recorded");
}

/// A policy rollout (the tiny random model) on the task of a seed: the
/// summary's `task` carries the ball of that seed and the verdict, and the
/// recorded episode is labelled with it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rollout_on_a_task_seed_is_judged_and_labelled() {
    let server =
        start_server(server_options("tiny", WorkerConfig { workers: 1, max_batch: 4, queue_capacity: 16, ..WorkerConfig::default() }))
            .await;
    wait_serving(&server).await;
    let dir = tempfile::tempdir().expect("temp dir");
    let file = dir.path().join("rollout.mcap");
    let (server_url, path) = (url(&server), file.clone());
    let out = tokio::task::spawn_blocking(move || {
        Command::new(executor_bin())
            .args([
                "run",
                "--server",
                &server_url,
                "--hand",
                "sim",
                "--task-seed",
                "5",
                "--held-out",
                "--duration",
                "2s",
                "--json",
                "--record",
            ])
            .arg(&path)
            .output()
            .expect("run")
    })
    .await
    .expect("join");
    let stderr = String::from_utf8_lossy(&out.stderr);
    // 0, or 4 when the random model's chunks were mostly cut by the guard: the judge runs either way.
    assert!(matches!(out.status.code(), Some(0 | 4)), "run failed: {stderr}");
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).expect("run --json");
    let t = &summary["task"];
    let spec = task::TaskSpec::draw(5, task::Split::HeldOut);
    assert_eq!((t["spec"]["seed"].as_u64(), t["spec"]["split"].as_str()), (Some(5), Some("held_out")), "{t}");
    assert_eq!(t["spec"]["radius_m"].as_f64(), Some(spec.radius_m));
    assert!(t["demonstrator"].is_null());
    let meta = metadata(&file);
    let (outcome, quality) = check_judged(&file, &meta);
    assert_eq!(t["judgement"]["quality"].as_u64(), Some(u64::from(quality)));
    assert_eq!(t["judgement"]["success"].as_bool(), Some(outcome == "success"));
    assert_eq!(meta["task"]["seed"], "5");
    assert!(stderr.contains("judge: "), "{stderr}");

    // The judge reads the simulator: not on the real hand (a usage error, before anything starts).
    let out = Command::new(executor_bin()).args(["run", "--hand", "shadow-ros", "--task-seed", "1"]).output().expect("run");
    assert_eq!(out.status.code(), Some(2), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--task-seed needs --hand sim"));
}
