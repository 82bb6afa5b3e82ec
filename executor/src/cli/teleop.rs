//! `tacsushi-executor teleop`: the hand under an operator (hand landmarks
//! from `scripts/teleop_tracker.py`, stdin or a recorded file), through the
//! paper's filter and the same servo loop, guard, driver and episode
//! recording as `run`; and `teleop calibrate`, which fits a calibration to
//! one operator's open hand and fist.

use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context as _, bail};
use clap::{Args, Subcommand};
use tacsushi_executor::control::{self, Progress, RunConfig, TeleopConfig};
use tacsushi_executor::teleop::calibrate;
use tacsushi_executor::teleop::filter::TeleopFilterConfig;
use tacsushi_executor::teleop::landmarks::{FrameGate, GateConfig, Handedness};
use tacsushi_executor::teleop::retarget::Calibration;
use tacsushi_executor::teleop::source::{LandmarkSource, SourceSpec};

use super::run::EpisodeArgs;
use super::startup::{HandKind, open_hand, print_summary, progress_line, stop_on_signals};

pub const AFTER_HELP: &str = "\
Examples:
  # replay the shipped synthetic demonstration on the simulated hand, recorded:
  tacsushi-executor teleop --hand sim --landmarks executor/teleop/rice_ball_grasp.jsonl \\
      --task rice_ball --record ep.mcap
  # live: the tracker streams to udp://127.0.0.1:5005 (the default --landmarks)
  .venv/bin/python scripts/teleop_tracker.py --camera 0 &
  tacsushi-executor teleop --hand sim --episode-dir episodes --task rice_ball
  # fit a calibration to your hand first (prompts on stderr):
  tacsushi-executor teleop calibrate --out my_hand.toml

Landmark frames: executor/src/teleop/landmarks.rs (JSON lines, version 1). The run ends
when a --landmarks file or stdin has ended and the hand is at rest, at --duration, or on
Ctrl-C. Exit status (docs/exit-codes.md): 0 it ran; 1 refused before the hand moved (a
setting out of range, an unusable file) or no landmark frame was applied; 2 usage error;
3 it stopped early for the reason it prints. The real-time servo thread (--servo-sched
fifo:PRIO, --lock-memory, --servo-cpu K) works as for `run` (see `run --help`).";

/// `teleop` and its `calibrate` step.
#[derive(Debug, Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct TeleopCommand {
    /// `calibrate`: fit a calibration instead of running the hand.
    #[command(subcommand)]
    pub step: Option<TeleopStep>,

    #[command(flatten)]
    pub run: Box<TeleopArgs>,
}

/// The steps of `teleop`.
#[derive(Debug, Subcommand)]
pub enum TeleopStep {
    /// Record your open hand and your fist and write a calibration TOML (for --calibration).
    #[command(after_help = CALIBRATE_AFTER_HELP)]
    Calibrate(CalibrateArgs),
}

/// The operator's hand, as the tracker labels it (after its mirror correction).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum OperatorHand {
    /// Retarget the operator's right hand (the Lite is a right hand).
    Right,
    /// Retarget the operator's left hand (mirrored onto the right hand).
    Left,
}

/// Where landmark frames come from and which are admitted (`teleop` and `calibrate`).
#[derive(Debug, Args)]
pub struct LandmarkArgs {
    /// Landmark source: udp://HOST:PORT (what scripts/teleop_tracker.py sends to), - for
    /// stdin, or a recorded JSON-lines file, replayed at its frames' timestamps.
    #[arg(long, default_value = "udp://127.0.0.1:5005", value_name = "SOURCE")]
    landmarks: String,

    /// Which of the operator's hands drives the robot hand; frames of the other are dropped.
    #[arg(long, value_enum, default_value = "right")]
    operator_hand: OperatorHand,

    /// Frames with a tracker score below this are dropped (counted).
    #[arg(long, default_value_t = 0.5)]
    min_score: f64,

    /// A frame arriving this much later after capture than the fastest one is stale (dropped, counted).
    #[arg(long, default_value = "200ms", value_parser = humantime::parse_duration)]
    max_frame_age: Duration,

    /// A frame whose time runs ahead of this machine's clock since the last applied frame, or
    /// back, by more than this is a time jump (dropped, counted; a file's replay does not wait
    /// for it); frames that go on from it re-base the stream (a tracker clock reset, counted).
    #[arg(long, default_value = "2s", value_parser = humantime::parse_duration)]
    max_time_jump: Duration,
}

impl LandmarkArgs {
    fn source(&self) -> anyhow::Result<SourceSpec> {
        let spec = SourceSpec::parse(&self.landmarks)?;
        if let SourceSpec::File(path) = &spec
            && !path.is_file()
        {
            bail!("--landmarks {}: no such file (give a JSON-lines file, - for stdin, or udp://HOST:PORT)", path.display());
        }
        Ok(spec)
    }

    fn gate(&self) -> anyhow::Result<GateConfig> {
        if !(0.0..=1.0).contains(&self.min_score) {
            bail!("--min-score {} must be in [0, 1]", self.min_score);
        }
        let hand = match self.operator_hand {
            OperatorHand::Right => Handedness::Right,
            OperatorHand::Left => Handedness::Left,
        };
        if self.max_time_jump.is_zero() {
            bail!("--max-time-jump must be above zero");
        }
        Ok(GateConfig {
            min_score: self.min_score,
            hand,
            max_age_s: self.max_frame_age.as_secs_f64(),
            max_time_jump_s: self.max_time_jump.as_secs_f64(),
        })
    }
}

#[derive(Debug, Args)]
pub struct TeleopArgs {
    #[command(flatten)]
    landmarks: LandmarkArgs,

    /// Calibration TOML (gain and offset per actuator; `teleop calibrate` writes one)
    /// [default: the shipped executor/src/teleop/default_calibration.toml].
    #[arg(long, value_name = "FILE")]
    calibration: Option<PathBuf>,

    /// Hand driver.
    #[arg(long, value_enum, default_value = "sim")]
    hand: HandKind,

    /// Instruction stored in the episode (what the demonstration shows).
    #[arg(long, default_value = "shape the rice ball")]
    instruction: String,

    /// Stop after this long [default: when a file or stdin source ends, else at Ctrl-C].
    #[arg(long, value_parser = humantime::parse_duration)]
    duration: Option<Duration>,

    /// Record the demonstration as one episode to this MCAP file (policy `teleop`).
    #[arg(long, value_name = "FILE", conflicts_with = "episode_dir")]
    record: Option<PathBuf>,

    /// Episode recording options (--episode-dir, --task, --record-hz).
    #[command(flatten)]
    episode: EpisodeArgs,

    /// Label the recorded episode's outcome at the end (as `label` does afterwards)
    /// [default: unlabelled].
    #[arg(long, value_parser = super::named_parser(tacsushi_executor::record::Outcome::ALL, tacsushi_executor::record::Outcome::as_str))]
    outcome: Option<tacsushi_executor::record::Outcome>,

    /// Size of each recorded camera image, WIDTHxHEIGHT (the reference model's is 128x96).
    #[arg(long, default_value = "128x96", value_parser = parse_size)]
    camera_size: (u32, u32),

    /// Servo rate in Hz.
    #[arg(long, default_value_t = 100.0)]
    servo_hz: f64,

    /// Servo thread scheduling (--servo-sched).
    #[command(flatten)]
    sched: super::run::ServoSchedArg,

    /// Real-time options of the servo thread (--lock-memory, --servo-cpu).
    #[command(flatten)]
    realtime: super::run::RealtimeArgs,

    /// Filter: low-pass weight of each new target, y <- y + alpha (x - y).
    #[arg(long, default_value_t = TeleopFilterConfig::default().alpha)]
    alpha: f64,

    /// Filter: largest change of an actuator per update, rad.
    #[arg(long, default_value_t = TeleopFilterConfig::default().max_step_rad)]
    max_step: f64,

    /// Filter: updates per second (at most; each waits for the previous interpolation to end).
    #[arg(long, default_value_t = 10.0, value_parser = parse_update_hz)]
    update_hz: f64,

    /// Self-collision margin in metres (the filter's check and the guard's).
    #[arg(long, env = "TACSUSHI_COLLISION_MARGIN", default_value_t = tacsushi_executor::guard::DEFAULT_COLLISION_MARGIN_M)]
    margin: f64,

    /// No admitted landmark frame for this long holds the hand (the operator is lost).
    #[arg(long, default_value = "300ms", value_parser = humantime::parse_duration)]
    operator_timeout: Duration,

    /// Seed of the simulated hand (tactile offsets and noise).
    #[arg(long, default_value_t = 0)]
    sim_seed: u64,

    /// --hand shadow-ros settings (its --camera NAME=TOPIC cameras are recorded).
    #[command(flatten)]
    ros: Box<super::ros_args::RosArgs>,

    /// Print the summary as one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

fn parse_update_hz(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(hz) if hz.is_finite() && hz > 0.0 => Ok(hz),
        _ => Err(format!("{text:?}: updates per second must be a number above zero")),
    }
}

pub fn parse_size(text: &str) -> Result<(u32, u32), String> {
    let bad = || format!("{text:?}: expected WIDTHxHEIGHT, e.g. 128x96");
    let (w, h) = text.split_once('x').ok_or_else(bad)?;
    let (w, h) = (w.parse::<u32>().map_err(|_| bad())?, h.parse::<u32>().map_err(|_| bad())?);
    if w == 0 || h == 0 || w > 4096 || h > 4096 {
        return Err(format!("{text:?}: width and height must be in 1..=4096"));
    }
    Ok((w, h))
}

fn load_calibration(path: Option<&PathBuf>) -> anyhow::Result<Calibration> {
    Ok(match path {
        Some(p) => Calibration::load(p).with_context(|| format!("--calibration {}", p.display()))?,
        None => Calibration::default_for_lite()?,
    })
}

/// `teleop`.
pub fn run(args: &TeleopCommand) -> anyhow::Result<u8> {
    match &args.step {
        Some(TeleopStep::Calibrate(c)) => calibrate(c),
        None => run_teleop(&args.run),
    }
}

fn run_teleop(args: &TeleopArgs) -> anyhow::Result<u8> {
    // Flags that contradict each other: a usage error.
    if args.outcome.is_some() && args.record.is_none() && args.episode.episode_dir.is_none() {
        eprintln!("tacsushi-executor: teleop: --outcome labels the recorded episode: give --record FILE or --episode-dir DIR as well");
        return Ok(super::exit::USAGE);
    }
    let filter = TeleopFilterConfig {
        alpha: args.alpha,
        max_step_rad: args.max_step,
        update_period_s: 1.0 / args.update_hz,
        collision_margin_m: args.margin,
    };
    let mut teleop = TeleopConfig::new(args.landmarks.source()?, load_calibration(args.calibration.as_ref())?);
    teleop.gate = args.landmarks.gate()?;
    teleop.filter = filter;
    teleop.operator_timeout = args.operator_timeout;
    let (w, h) = args.camera_size;
    let names: Vec<String> = match args.hand {
        HandKind::ShadowRos if !args.ros.camera_placeholder => args.ros.cameras.iter().map(|c| c.name.clone()).collect(),
        _ => vec!["workspace".to_owned()],
    };
    teleop.cameras = names.into_iter().map(|n| (n, w, h)).collect();
    let mut config = RunConfig {
        instruction: args.instruction.clone(),
        // Without --duration: until the source ends or Ctrl-C (a day at most).
        duration: args.duration.unwrap_or(Duration::from_secs(24 * 3600)),
        servo_hz: args.servo_hz,
        servo_sched: args.sched.servo_sched,
        lock_memory: args.realtime.lock_memory,
        servo_cpu: args.realtime.servo_cpu,
        collision_margin_m: args.margin,
        record: args.record.clone(),
        episode_dir: args.episode.episode_dir.clone(),
        record_hz: args.episode.record_hz,
        task: args.episode.task.clone(),
        ..RunConfig::default()
    };
    let label = teleop.landmarks_label();
    config.validate()?;
    let Some((driver, camera, ros_figures)) = open_hand(args.hand, args.sim_seed, &args.ros, &mut config)? else {
        return Ok(super::exit::REFUSED);
    };
    let stop = stop_on_signals()?;
    let live = std::io::stderr().is_terminal();
    let mut print_progress = |p: &Progress| {
        let line = format!(
            "{:6.1}s  {}  updates {:5}  interventions {:4}",
            p.elapsed_s,
            if p.connected { "following the operator" } else { "holding: no operator  " },
            p.chunks_executed,
            p.interventions,
        );
        progress_line(live, p.elapsed_s, &line);
    };
    let summary = control::run_teleop(config, teleop, driver, camera, stop, Some(&mut print_progress));
    if live {
        eprintln!();
    }
    let mut summary = match summary {
        Ok(summary) => summary,
        Err(e) => {
            eprintln!("tacsushi-executor: teleop from {label} could not start: {e}");
            return Ok(super::exit::REFUSED);
        }
    };
    summary.ros = ros_figures.map(|f| f.figures());
    if let (Some(outcome), Some(path)) = (args.outcome, &summary.record_path) {
        tacsushi_executor::record::label(std::path::Path::new(path), outcome, "")
            .with_context(|| format!("--outcome: cannot label {path} (label it later with `tacsushi-executor label`)"))?;
    }
    print_summary(&summary, args.json)
}

pub const CALIBRATE_AFTER_HELP: &str = "\
Prompts on stderr: hold your hand open (fingers straight and together, thumb relaxed
beside the palm), then make a tight fist; each pose is averaged over --hold after
--settle to get into it. The fit maps your open hand to the robot hand open and your
fist to it closed (Calibration::fitted in executor/src/teleop/retarget.rs); use the file
with `teleop --calibration FILE`.

Example:
  .venv/bin/python scripts/teleop_tracker.py --camera 0 &
  tacsushi-executor teleop calibrate --out my_hand.toml";

#[derive(Debug, Args)]
pub struct CalibrateArgs {
    #[command(flatten)]
    landmarks: LandmarkArgs,

    /// Write the calibration here (TOML).
    #[arg(long, value_name = "FILE")]
    out: PathBuf,

    /// Replace --out if it exists.
    #[arg(long)]
    force: bool,

    /// Start from this calibration (its gains are kept for actuators the two poses do not move)
    /// [default: the shipped one].
    #[arg(long, value_name = "FILE")]
    base: Option<PathBuf>,

    /// Time after each prompt to get into the pose (frames ignored).
    #[arg(long, default_value = "2s", value_parser = humantime::parse_duration)]
    settle: Duration,

    /// Time each pose is recorded and averaged over.
    #[arg(long, default_value = "2s", value_parser = humantime::parse_duration)]
    hold: Duration,
}

fn calibrate(args: &CalibrateArgs) -> anyhow::Result<u8> {
    if args.out.exists() && !args.force {
        bail!("--out {} exists; pass --force to replace it", args.out.display());
    }
    if args.hold.is_zero() {
        bail!("--hold must be above zero");
    }
    tacsushi_client::paths::check_writable("--out", &args.out)?;
    let base = load_calibration(args.base.as_ref())?;
    let spec = args.landmarks.source()?;
    let gate = args.landmarks.gate()?;
    let source = LandmarkSource::start_with(&spec, &gate)?;
    let mut gate = FrameGate::new(gate);
    let stop = stop_on_signals()?;
    let epoch = Instant::now();
    let mut err = std::io::stderr();
    let mut poses = Vec::new();
    for (pose, prompt) in [
        ("open hand", "Hold your hand OPEN: fingers straight and together, thumb relaxed beside the palm, palm towards the camera."),
        ("fist", "Now make a tight FIST, palm still towards the camera."),
    ] {
        writeln!(err, "{prompt}")?;
        writeln!(err, "  recording the {pose} in {:.1} s, for {:.1} s ...", args.settle.as_secs_f64(), args.hold.as_secs_f64())?;
        let mut bar = |fraction: f64| {
            let n = (fraction * 20.0).round() as usize;
            let _ = write!(std::io::stderr(), "\r  [{}{}] {:3.0}%", "#".repeat(n), " ".repeat(20 - n.min(20)), fraction * 100.0);
            let _ = std::io::stderr().flush();
        };
        let result = calibrate::record_pose(&source, &mut gate, epoch, pose, args.settle, args.hold, &stop, &mut bar);
        writeln!(err)?;
        let (mean, frames) = result?;
        writeln!(err, "  {pose}: averaged {frames} frames")?;
        poses.push((mean, frames));
    }
    let ((open, n_open), (fist, n_fist)) = (poses[0], poses[1]);
    let cal = calibrate::fit(&base, &open, &fist)?;
    let text = calibrate::file_text(&cal, n_open, n_fist, &args.landmarks.landmarks);
    std::fs::write(&args.out, text).with_context(|| format!("--out {}", args.out.display()))?;
    let drops = gate.drops();
    writeln!(
        err,
        "wrote {} (frames dropped: {} malformed, {} low confidence, {} wrong hand, {} out of order, {} time jump, {} stale; \
         clock resets {})",
        args.out.display(),
        drops.malformed,
        drops.low_confidence,
        drops.wrong_hand,
        drops.out_of_order,
        drops.time_jump,
        drops.stale,
        gate.clock_resets()
    )?;
    Ok(super::exit::OK)
}
