//! `tacsushi-executor collect`: a seeded set of scripted demonstrations of
//! the sim task (grasp and hold the rice ball), each judged and labelled.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context as _, bail};
use clap::Args;
use serde::Serialize;
use tacsushi_executor::control::{self, RunConfig, ScriptConfig};
use tacsushi_executor::sim::rng_seed;
use tacsushi_executor::sim::{CameraView, SimConfig, SimHand};
use tacsushi_executor::task::{self, DemoPlan, Intent, JudgedHand, Split, TaskSpec, outcome::TaskResult};

use super::exit;
use super::startup::stop_on_signals;

pub const AFTER_HELP: &str = "\
Each episode i (0-based) of a set is DIR/episode_{i+1:06}.mcap: the ball drawn from the
episode's seed (derived from --seed and i; --held-out draws the smaller, softer balls), a
scripted demonstrator closing the first and middle fingers and the thumb until their tips
report contact, regulating to a target reading and holding to the end, through the same
servo loop, guard and recorder as `run` and `teleop`. Every --failure-share-th episode
(evenly spread) is a failure the way real ones happen: over-squeezing, closing too early,
closing too late, in turn. The judge labels every episode from the sim's ground truth (it
stands in for human and VLM raters, it is not one); the demonstrator's intent is recorded
beside the label. The files are ready for `tacsushi-dataset DIR -o OUT` (no `label` step).

Resumable: an episode is written as episode_NNNNNN.mcap.part and renamed when it is
complete and labelled, so re-running the same command skips finished episodes and redoes
an interrupted one (a larger --episodes extends the set). DIR/collect.json holds the set's
settings; a re-run with other settings (seed, split, share, duration, rates, camera) is
refused, so a set never mixes two. The sim runs in real time: about --duration + 0.4 s per episode,
divided by --jobs (episodes run at once, each with its own servo thread, which mostly
sleeps: 4 jobs on 2 cores kept every tick; the summary's servo_overruns says whether ticks
kept time).

Example:
  tacsushi-executor collect --out out/demos --seed 0 --jobs 2   # 240 episodes, 40 failing on purpose
  tacsushi-dataset out/demos -o out/dataset

Exit status (docs/exit-codes.md): 0 every episode is there (or Ctrl-C stopped it: re-run
to go on); 1 refused before any hand moved (a flag out of range, DIR not writable) or an
episode could not run; 2 usage error.";

#[derive(Debug, Args)]
pub struct CollectArgs {
    /// Directory of the set (created if missing; re-running resumes it).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,

    /// Episodes in the set.
    #[arg(long, default_value_t = 240)]
    episodes: usize,

    /// Seed of the set: every episode's ball, plan and sensor noise derive from it.
    #[arg(long, default_value_t = 0)]
    seed: u64,

    /// Draw the held-out balls (smaller, softer, denting sooner) instead of the
    /// in-distribution ones.
    #[arg(long)]
    held_out: bool,

    /// Share of episodes the demonstrator fails on purpose, in [0, 1].
    #[arg(long, default_value_t = 0.17, value_name = "SHARE")]
    failure_share: f64,

    /// Length of each episode (grasp and hold).
    #[arg(long, default_value = "3s", value_parser = humantime::parse_duration)]
    duration: Duration,

    /// Episodes run at once.
    #[arg(long, default_value_t = 1)]
    jobs: usize,

    /// Size of the recorded camera image, WIDTHxHEIGHT (the reference model's is 128x96).
    #[arg(long, default_value = "128x96", value_parser = super::teleop::parse_size)]
    camera_size: (u32, u32),

    /// Servo rate in Hz.
    #[arg(long, default_value_t = 100.0)]
    servo_hz: f64,

    /// Synchronized frames per second of the recording.
    #[arg(long, default_value_t = tacsushi_executor::record::DEFAULT_RECORD_HZ)]
    record_hz: f64,

    /// Servo thread scheduling (--servo-sched).
    #[command(flatten)]
    sched: super::run::ServoSchedArg,

    /// Print the summary as one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

/// One episode of the set, as the summary reports it.
#[derive(Debug, Clone, Serialize)]
struct EpisodeLine {
    index: usize,
    file: String,
    seed: u64,
    intent: &'static str,
    /// `success`, `failure`, or `skipped` (already complete).
    outcome: String,
    quality: Option<u8>,
    servo_overruns: u64,
    servo_lateness_p99_us: f64,
}

#[derive(Debug, Default, Serialize)]
struct CollectSummary {
    schema: &'static str,
    out: String,
    split: &'static str,
    seed: u64,
    episodes: usize,
    recorded: usize,
    skipped_complete: usize,
    redone_partial: usize,
    successes: usize,
    failures: usize,
    /// Intent -> [successes, failures] among the recorded episodes.
    by_intent: std::collections::BTreeMap<&'static str, [usize; 2]>,
    /// Recorded episodes whose judged outcome differs from the intent's expectation.
    intent_mismatches: usize,
    servo_overruns: u64,
    servo_lateness_p99_us_max: f64,
    wall_s: f64,
    interrupted: bool,
    episode_list: Vec<EpisodeLine>,
}

/// Writes `DIR/collect.json` (the set's settings), or refuses a re-run whose
/// settings differ from the ones the set was started with.
fn check_manifest(args: &CollectArgs, split: Split) -> anyhow::Result<()> {
    let manifest = serde_json::json!({
        "schema": "tacsushi-collect/1",
        "seed": args.seed,
        "split": split.as_str(),
        "failure_share": args.failure_share,
        "duration_s": args.duration.as_secs_f64(),
        "camera_size": [args.camera_size.0, args.camera_size.1],
        "servo_hz": args.servo_hz,
        "record_hz": args.record_hz,
    });
    let path = args.out.join("collect.json");
    match std::fs::read_to_string(&path) {
        Ok(text) => {
            let old: serde_json::Value =
                serde_json::from_str(&text).with_context(|| format!("{} is not a collect manifest (JSON)", path.display()))?;
            if old != manifest {
                bail!(
                    "--out {} holds a set collected with other settings ({old}); give another --out, or the same \
                     --seed, --held-out, --failure-share, --duration, --camera-size, --servo-hz and --record-hz",
                    args.out.display()
                );
            }
            Ok(())
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            std::fs::write(&path, serde_json::to_string_pretty(&manifest)?).with_context(|| format!("cannot write {}", path.display()))
        }
        Err(e) => Err(e).with_context(|| format!("cannot read {}", path.display())),
    }
}

/// The seed of episode `index` of the set of `seed`.
pub fn episode_seed(seed: u64, index: usize) -> u64 {
    rng_seed(seed, index as u64)
}

/// The intent of episode `index` at failure share `share`: a failure
/// wherever `floor((i + 1) share)` steps up (so `floor(n share)` failures,
/// evenly spread), taking the failure kinds in turn.
pub fn intent_of(index: usize, share: f64) -> Intent {
    let before = (index as f64 * share).floor();
    let after = ((index + 1) as f64 * share).floor();
    if after > before { Intent::FAILURES[(after as usize).saturating_sub(1) % Intent::FAILURES.len()] } else { Intent::Grasp }
}

fn file_name(index: usize) -> String {
    format!("episode_{:06}.mcap", index + 1)
}

fn part_path(dir: &Path, index: usize) -> PathBuf {
    dir.join(format!("{}.part", file_name(index)))
}

pub fn run(args: &CollectArgs) -> anyhow::Result<u8> {
    if !(0.0..=1.0).contains(&args.failure_share) {
        bail!("--failure-share {} must be in [0, 1] (e.g. 0.14 for 14 % failures)", args.failure_share);
    }
    if args.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if args.jobs == 0 || args.jobs > 16 {
        bail!("--jobs {} must be in 1..=16 (episodes run at once; servo_overruns in the summary says whether ticks kept time)", args.jobs);
    }
    if args.duration < Duration::from_millis(500) {
        bail!("--duration {:?} is too short for a grasp (give at least 500ms; 3s is the default)", args.duration);
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("--out {}: cannot create the directory", args.out.display()))?;
    tacsushi_client::paths::check_writable("--out", &args.out.join(".collect-probe"))?;
    let _ = std::fs::remove_file(args.out.join(".collect-probe"));
    let split = if args.held_out { Split::HeldOut } else { Split::InDistribution };
    check_manifest(args, split)?;
    let base = RunConfig {
        instruction: task::INSTRUCTION.to_owned(),
        duration: args.duration,
        servo_hz: args.servo_hz,
        servo_sched: args.sched.servo_sched,
        record_hz: args.record_hz,
        task: task::TASK_NAME.to_owned(),
        ..RunConfig::default()
    };
    base.validate().map_err(|e| anyhow::anyhow!("{e}"))?;

    let stop = stop_on_signals()?;
    let started = Instant::now();
    let summary = Mutex::new(CollectSummary {
        schema: "tacsushi-collect/1",
        out: args.out.display().to_string(),
        split: split.as_str(),
        seed: args.seed,
        episodes: args.episodes,
        ..CollectSummary::default()
    });
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let failed: Mutex<Option<anyhow::Error>> = Mutex::new(None);
    std::thread::scope(|scope| {
        for _ in 0..args.jobs {
            scope.spawn(|| {
                loop {
                    let index = next.fetch_add(1, Ordering::Relaxed);
                    if index >= args.episodes || stop.load(Ordering::Relaxed) || failed.lock().is_ok_and(|f| f.is_some()) {
                        break;
                    }
                    match collect_one(args, &base, split, index, &stop) {
                        Ok(Some(line)) => {
                            let n = done.fetch_add(1, Ordering::Relaxed) + 1;
                            eprintln!(
                                "[{n:>4}/{}] {}  {:<12} {:<7} {}  ({:.0} s)",
                                args.episodes,
                                line.file,
                                line.intent,
                                line.outcome,
                                line.quality.map_or(String::new(), |q| format!("quality {q}")),
                                started.elapsed().as_secs_f64()
                            );
                            if let Ok(mut s) = summary.lock() {
                                s.add(line);
                            }
                        }
                        Ok(None) => break, // interrupted
                        Err(e) => {
                            if let Ok(mut f) = failed.lock() {
                                f.get_or_insert(e);
                            }
                            break;
                        }
                    }
                }
            });
        }
    });
    let mut summary = summary.into_inner().map_err(|_| anyhow::anyhow!("a collect worker panicked"))?;
    summary.wall_s = started.elapsed().as_secs_f64();
    summary.interrupted = stop.load(Ordering::Relaxed);
    summary.episode_list.sort_by_key(|l| l.index);
    if let Some(e) = failed.into_inner().ok().flatten() {
        return Err(e);
    }
    let rate = if summary.recorded > 0 { summary.wall_s / summary.recorded as f64 } else { 0.0 };
    eprintln!(
        "{}: {} episodes ({} recorded, {} already complete): {} success, {} failure; {} intent mismatches; {:.0} s ({rate:.2} s per recorded episode){}",
        summary.out,
        summary.episodes,
        summary.recorded,
        summary.skipped_complete,
        summary.successes,
        summary.failures,
        summary.intent_mismatches,
        summary.wall_s,
        if summary.interrupted { "; interrupted: re-run the same command to go on" } else { "" }
    );
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    }
    Ok(exit::OK)
}

impl CollectSummary {
    fn add(&mut self, line: EpisodeLine) {
        match line.outcome.as_str() {
            "skipped" => self.skipped_complete += 1,
            outcome => {
                self.recorded += 1;
                let success = outcome == "success";
                if success {
                    self.successes += 1;
                } else {
                    self.failures += 1;
                }
                let slot = self.by_intent.entry(line.intent).or_default();
                slot[usize::from(!success)] += 1;
                if success != (line.intent == Intent::Grasp.as_str()) {
                    self.intent_mismatches += 1;
                }
                self.servo_overruns += line.servo_overruns;
                self.servo_lateness_p99_us_max = self.servo_lateness_p99_us_max.max(line.servo_lateness_p99_us);
            }
        }
        self.episode_list.push(line);
    }
}

/// Runs episode `index` unless it is complete; `None` when interrupted.
fn collect_one(
    args: &CollectArgs,
    base: &RunConfig,
    split: Split,
    index: usize,
    stop: &Arc<AtomicBool>,
) -> anyhow::Result<Option<EpisodeLine>> {
    let seed = episode_seed(args.seed, index);
    let intent = intent_of(index, args.failure_share);
    let final_path = args.out.join(file_name(index));
    let part = part_path(&args.out, index);
    let mut line = EpisodeLine {
        index,
        file: file_name(index),
        seed,
        intent: intent.as_str(),
        outcome: "skipped".into(),
        quality: None,
        servo_overruns: 0,
        servo_lateness_p99_us: 0.0,
    };
    if final_path.exists() {
        return Ok(Some(line));
    }
    // A partial episode of an interrupted run (and its labelling temporary) is redone.
    for leftover in [part.clone(), part.with_file_name(format!("{}.part.labelling.tmp", file_name(index)))] {
        if leftover.exists() {
            std::fs::remove_file(&leftover).with_context(|| format!("cannot remove the partial {}", leftover.display()))?;
        }
    }
    let spec = TaskSpec::draw(seed, split);
    let plan = DemoPlan::draw(seed, intent, args.duration.as_secs_f64());
    let hand = SimHand::new(spec.apply(SimConfig { seed, ..SimConfig::default() })).context("cannot set up the simulated hand")?;
    let camera = hand.camera(CameraView::top());
    let judged = JudgedHand::new(hand);
    let monitor = judged.monitor();
    let (w, h) = args.camera_size;
    let script = ScriptConfig { plan, cameras: vec![("workspace".to_owned(), w, h)], task: spec.to_json() };
    let config = RunConfig { record: Some(part.clone()), ..base.clone() };
    let summary = control::run_scripted(config, script, Box::new(judged), Box::new(camera), stop.clone(), None)
        .with_context(|| format!("episode {} could not run", file_name(index)))?;
    if summary.stopped_because.as_deref() == Some("interrupted") {
        let _ = std::fs::remove_file(&part);
        return Ok(None);
    }
    if let Some(why) = &summary.stopped_because {
        bail!("episode {} stopped: {why}", file_name(index));
    }
    let judgement = task::judge(&monitor.inputs().context("cannot read the sim for the judge")?);
    let result = TaskResult { spec, demonstrator: Some(plan), judgement };
    result.label_episode(&part).with_context(|| format!("cannot label {}", part.display()))?;
    std::fs::rename(&part, &final_path).with_context(|| format!("cannot rename {} to {}", part.display(), final_path.display()))?;
    line.outcome = result.outcome().as_str().to_owned();
    line.quality = Some(result.judgement.quality);
    line.servo_overruns = summary.servo_overruns;
    line.servo_lateness_p99_us = summary.servo_lateness_us.p99;
    Ok(Some(line))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 240 episodes at 0.17 (the defaults): floor(240 x 0.17) = 40
    /// failures, 14 over-squeezes and 13 of each other kind; the first
    /// failure is episode 5 (floor(6 x 0.17) = 1 > floor(5 x 0.17) = 0).
    #[test]
    fn failures_are_spread_evenly_and_take_the_kinds_in_turn() {
        let intents: Vec<Intent> = (0..240).map(|i| intent_of(i, 0.17)).collect();
        let count = |k: Intent| intents.iter().filter(|&&i| i == k).count();
        assert_eq!(count(Intent::Grasp), 200);
        assert_eq!([count(Intent::OverSqueeze), count(Intent::CloseEarly), count(Intent::CloseLate)], [14, 13, 13]);
        assert_eq!(intents.iter().position(|&i| i != Intent::Grasp), Some(5));
        assert_eq!((intents[5], intents[11]), (Intent::OverSqueeze, Intent::CloseEarly));
        assert!((0..240).all(|i| intent_of(i, 0.0) == Intent::Grasp));
        assert!((0..240).all(|i| intent_of(i, 1.0) != Intent::Grasp));
    }

    #[test]
    fn episode_seeds_differ_between_episodes_and_sets() {
        assert_ne!(episode_seed(0, 0), episode_seed(0, 1));
        assert_ne!(episode_seed(0, 1), episode_seed(1, 0));
        assert_eq!(episode_seed(3, 4), episode_seed(3, 4));
    }
}
