//! `tacsushi-executor run`: a rollout on a hand, driven by a policy server.

use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use anyhow::Context as _;
use clap::Args;
use tacsushi_client::ConnectArgs;
use tacsushi_executor::control::{self, Mode, Progress, RunConfig};
use tacsushi_executor::sim::{CameraView, SimConfig, SimHand};

pub const AFTER_HELP: &str = "\
Example:
  tacsushi-executor run --server http://127.0.0.1:50051 --instruction \"shape the rice ball\" \\
      --hand sim --mode async --duration 10s --record rollout.mcap

Exit status: 0 the rollout ran to the end (or was interrupted by Ctrl-C); 1 it
could not start (unusable --server URL or TLS files, --record not writable), it
never received a chunk, or it stopped early: the summary is still printed and its
stopped_because says why (token or client certificate refused, server
certificate not trusted, server spec not usable by this hand, spec changed on
reconnect, the model kept failing with INTERNAL, the server kept breaking the
session, driver failure, the network thread died); 2 usage error; 4 it ran but
had deadline misses (a refused sync request counts) or held through an outage
(outage_steps), and --fail-on-miss was given.";

/// Which hand to drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum HandKind {
    /// The built-in simulated hand (first-order actuators, a rice ball, tactile, top camera).
    Sim,
    /// The real Shadow Hand Lite through Shadow's ROS 1 stack (see the --ros-* flags).
    #[value(name = "shadow-ros")]
    ShadowRos,
}

#[derive(Debug, Args)]
pub struct RunArgs {
    /// Read settings from this TOML file (see deploy/executor.example.toml); flags
    /// on the command line override it, and it overrides environment variables.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,

    /// Policy server URL (http://host:port, or https://host:port with --tls-ca).
    #[arg(long, env = "TACSUSHI_SERVER", default_value = "http://127.0.0.1:50051")]
    server: String,

    /// TLS and bearer token (--tls-ca, --tls-cert, --tls-key, --tls-server-name,
    /// --token-file, --token).
    #[command(flatten)]
    connect: ConnectArgs,

    /// Instruction for the policy.
    #[arg(long, default_value = "shape the rice ball")]
    instruction: String,

    /// Hand driver.
    #[arg(long, value_enum, default_value = "sim")]
    hand: HandKind,

    /// sync: stop, observe, request, wait, execute; async: request while executing.
    #[arg(long, value_enum, default_value = "async")]
    mode: Mode,

    /// How long to run, e.g. 10s, 1m30s.
    #[arg(long, default_value = "10s", value_parser = humantime::parse_duration)]
    duration: Duration,

    /// Record the rollout as one episode to this MCAP file (opens in Foxglove).
    #[arg(long, value_name = "FILE", conflicts_with = "episode_dir")]
    record: Option<PathBuf>,

    /// Episode recording options (--episode-dir, --task, --record-hz).
    #[command(flatten)]
    episode: EpisodeArgs,

    /// Servo rate in Hz.
    #[arg(long, default_value_t = 100.0)]
    servo_hz: f64,

    /// Servo thread scheduling (--servo-sched).
    #[command(flatten)]
    sched: ServoSchedArg,

    /// Steps of each chunk to execute [default: the server's, 12].
    #[arg(long)]
    exec_steps: Option<usize>,

    /// Async: request the next chunk this many steps before the current one runs out.
    #[arg(long, default_value_t = 4)]
    prefetch_steps: usize,

    /// Sync: a chunk later than this after its request is a deadline miss.
    #[arg(long, default_value = "275ms", value_parser = humantime::parse_duration)]
    sync_deadline: Duration,

    /// Guard: largest actuator speed, rad/s (the paper's teleoperation filter: 0.10 rad per 0.1 s).
    #[arg(long, default_value_t = tacsushi_executor::guard::DEFAULT_MAX_RATE_RAD_S)]
    max_rate: f64,

    /// Guard: low-pass alpha in (0, 1] (the paper's filter used 0.30); off by default.
    #[arg(long)]
    low_pass: Option<f64>,

    /// Guard: self-collision margin in metres.
    #[arg(long, env = "TACSUSHI_COLLISION_MARGIN", default_value_t = tacsushi_executor::guard::DEFAULT_COLLISION_MARGIN_M)]
    margin: f64,

    /// Seed of the simulated hand (tactile offsets and noise).
    #[arg(long, default_value_t = 0)]
    sim_seed: u64,

    /// --hand shadow-ros settings.
    #[command(flatten)]
    ros: Box<super::ros_args::RosArgs>,

    /// Print the summary as one JSON object on stdout.
    #[arg(long)]
    json: bool,

    /// Exit with status 4 when any deadline was missed.
    #[arg(long)]
    fail_on_miss: bool,
}

/// How the servo thread is scheduled (see the executor's `sched` module).
#[derive(Debug, Args)]
pub struct ServoSchedArg {
    /// Servo thread scheduling: slice[:DUR] asks Linux (6.12+) for a short slice so a
    /// waking tick preempts the recorder and network threads (no privilege needed);
    /// fifo[:PRIO] runs it SCHED_FIFO (needs CAP_SYS_NICE or ulimit -r); inherit
    /// leaves it as started (chrt, systemd).
    #[arg(long, env = "TACSUSHI_SERVO_SCHED", default_value = "slice", value_name = "SCHED")]
    pub servo_sched: tacsushi_executor::sched::ServoSched,
}

/// Where and how the episode is recorded (see executor/RECORDING.md).
#[derive(Debug, Args)]
pub struct EpisodeArgs {
    /// Record into the next episode_NNNNNN.mcap of this directory (created if missing).
    #[arg(long, value_name = "DIR")]
    pub episode_dir: Option<PathBuf>,

    /// Task name stored in the episode, e.g. rice_ball.
    #[arg(long, default_value = "unnamed")]
    pub task: String,

    /// Synchronized frames per second of the recording (every camera, joints, targets, tactile).
    #[arg(long, default_value_t = tacsushi_executor::record::DEFAULT_RECORD_HZ)]
    pub record_hz: f64,
}

impl RunArgs {
    /// What `run` checks before it touches the hand or the server (server URL,
    /// TLS and token files, guard settings, ROS settings and cameras), for
    /// `config-check`; a one-line summary when all is usable.
    pub fn check(&self) -> anyhow::Result<String> {
        let connect = self.connect.to_options()?;
        tacsushi_client::check_target(&self.server, &connect)?;
        if !(self.servo_hz.is_finite() && self.servo_hz > 0.0 && self.servo_hz <= 2000.0) {
            anyhow::bail!("--servo-hz {} must be in (0, 2000]", self.servo_hz);
        }
        let guard = tacsushi_executor::guard::GuardConfig {
            max_rate_rad_s: self.max_rate,
            low_pass_alpha: self.low_pass,
            collision_margin_m: self.margin,
            ..Default::default()
        };
        guard.validate().context("--max-rate, --margin or --low-pass")?;
        let hand = match self.hand {
            HandKind::Sim => "sim".to_owned(),
            HandKind::ShadowRos => {
                let c = self.ros.config(self.servo_hz)?;
                if c.cameras.is_empty() && !self.ros.camera_placeholder {
                    anyhow::bail!("--hand shadow-ros needs --camera NAME=TOPIC per camera the model declares (or --camera-placeholder)");
                }
                let cams: Vec<String> = c.cameras.iter().map(|k| format!("{}={}", k.name, k.topic)).collect();
                let cams = if self.ros.camera_placeholder { "placeholder-grey".to_owned() } else { cams.join(" ") };
                let mode = format!("{:?}", c.command_mode).to_lowercase();
                format!("shadow-ros, master {}, {mode} mode, prefix {}, cameras {cams}", c.master_uri, c.prefix)
            }
        };
        let record = match (&self.record, &self.episode.episode_dir) {
            (Some(p), _) => format!("record {}", p.display()),
            (_, Some(d)) => format!("episodes in {}", d.display()),
            _ => "not recorded".to_owned(),
        };
        Ok(format!(
            "hand {hand}; server {}; max-rate {} rad/s, margin {} m; {record}; instruction {:?}",
            self.server, self.max_rate, self.margin, self.instruction
        ))
    }
}

/// A started hand, its camera, and (for the ROS hand) the driver's timing
/// figures for the summary's `ros` section.
pub type OpenedHand = (
    Box<dyn tacsushi_executor::driver::HandDriver>,
    Box<dyn tacsushi_executor::driver::Camera>,
    Option<tacsushi_executor::ros::FigureSink>,
);

/// The hand driver and camera of `--hand` (`run` and `teleop`); `None` when
/// the ROS hand refused to start (said on stderr: exit 1, nothing commanded).
pub fn open_hand(
    kind: HandKind,
    sim_seed: u64,
    ros: &super::ros_args::RosArgs,
    config: &mut RunConfig,
) -> anyhow::Result<Option<OpenedHand>> {
    Ok(match kind {
        HandKind::Sim => {
            let hand = SimHand::new(SimConfig { seed: sim_seed, ..SimConfig::default() }).context("cannot set up the simulated hand")?;
            let camera = hand.camera(CameraView::top());
            Some((
                Box::new(hand) as Box<dyn tacsushi_executor::driver::HandDriver>,
                Box::new(camera) as Box<dyn tacsushi_executor::driver::Camera>,
                None,
            ))
        }
        HandKind::ShadowRos => match super::ros_args::hand(ros, config.servo_hz, config)? {
            Ok((driver, camera, figures)) => Some((driver, camera, Some(figures))),
            Err(refusal) => {
                eprintln!("tacsushi-executor: --hand shadow-ros cannot start: {refusal}");
                None
            }
        },
    })
}

/// Writes a progress line to stderr: over the previous one on a terminal
/// (`live`), else one line every 2 s.
pub fn progress_line(live: bool, elapsed_s: f64, line: &str) {
    let mut err = std::io::stderr();
    if live {
        let _ = write!(err, "\r{line}");
    } else if ((elapsed_s * 4.0).round() as u64).is_multiple_of(8) {
        let _ = writeln!(err, "{line}");
    }
    let _ = err.flush();
}

/// Prints a run's summary: one JSON object on stdout with `--json` (the
/// failure, if any, also on stderr), else the human text. False when the run
/// failed (the caller's exit 1).
pub fn print_summary(summary: &control::RunSummary, json: bool) -> anyhow::Result<bool> {
    if json {
        println!("{}", serde_json::to_string_pretty(summary)?);
    } else {
        println!("{}", summary.human());
    }
    match summary.failure() {
        Some(why) => {
            if json {
                eprintln!("tacsushi-executor: {why}");
            }
            Ok(false)
        }
        None => Ok(true),
    }
}

/// Stops the run on Ctrl-C and SIGTERM (the flag the servo loop watches).
pub fn stop_on_signals() -> anyhow::Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGINT, stop.clone()).context("cannot watch Ctrl-C")?;
    signal_hook::flag::register(signal_hook::consts::SIGTERM, stop.clone()).context("cannot watch SIGTERM")?;
    Ok(stop)
}

pub fn run(args: &RunArgs) -> anyhow::Result<u8> {
    let mut config = RunConfig {
        server: args.server.clone(),
        connect: args.connect.to_options()?,
        instruction: args.instruction.clone(),
        mode: args.mode,
        duration: args.duration,
        servo_hz: args.servo_hz,
        servo_sched: args.sched.servo_sched,
        exec_steps: args.exec_steps,
        prefetch_steps: args.prefetch_steps,
        sync_deadline: args.sync_deadline,
        max_rate_rad_s: args.max_rate,
        low_pass_alpha: args.low_pass,
        collision_margin_m: args.margin,
        record: args.record.clone(),
        episode_dir: args.episode.episode_dir.clone(),
        record_hz: args.episode.record_hz,
        task: args.episode.task.clone(),
        ..RunConfig::default()
    };
    let Some((driver, camera, ros_figures)) = open_hand(args.hand, args.sim_seed, &args.ros, &mut config)? else {
        return Ok(1);
    };
    let stop = stop_on_signals()?;

    let live = std::io::stderr().is_terminal();
    let mut print_progress = |p: &Progress| {
        let line = format!(
            "{:6.1}s  {}  chunks {:4}  misses {:3}  interventions {:4}  latency {:6.2} ms",
            p.elapsed_s,
            if p.connected { "connected   " } else { "holding: no server" },
            p.chunks_executed,
            p.deadline_misses,
            p.interventions,
            p.last_latency_ms
        );
        progress_line(live, p.elapsed_s, &line);
    };
    let summary = control::run(config, driver, camera, stop, Some(&mut print_progress));
    if live {
        eprintln!();
    }
    // A run that could not start (bad rate, tare or first read failed) has no
    // summary; it is still "stopped early", the documented exit 1, not the
    // generic failure code.
    let mut summary = match summary {
        Ok(summary) => summary,
        Err(e) => {
            eprintln!("tacsushi-executor: rollout against {} could not start: {e}", args.server);
            return Ok(1);
        }
    };
    summary.ros = ros_figures.map(|f| f.figures());
    if !print_summary(&summary, args.json)? {
        return Ok(1);
    }
    if args.fail_on_miss && summary.missed() > 0 {
        return Ok(4);
    }
    Ok(0)
}
