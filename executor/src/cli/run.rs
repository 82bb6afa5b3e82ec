//! `tacsushi-executor run`: a rollout on a hand, driven by a policy server.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Duration;

use clap::Args;
use tacsushi_client::ConnectArgs;
use tacsushi_executor::control::{self, Mode, Progress, RunConfig};

pub use super::startup::HandKind;
use super::startup::{open_hand, print_summary, progress_line, stop_on_signals};

use super::exit;

pub const AFTER_HELP: &str = "\
Example:
  tacsushi-executor run --server http://127.0.0.1:50051 --instruction \"shape the rice ball\" \\
      --hand sim --mode async --duration 10s --record rollout.mcap

Exit status (docs/exit-codes.md):
  0  the rollout ran to the end (or was stopped with Ctrl-C / SIGTERM)
  1  refused before the hand moved: a setting out of range (named, with its range),
     an unusable --server URL, TLS or token file, --record not writable, a start pose
     already inside --margin, or no server answered within --connect-budget
  2  usage error
  3  stopped early, holding the hand, for the reason the summary's stopped_because
     gives (token or certificate refused, spec not usable by this hand, the model kept
     failing, the server kept breaking the session, driver failure), or it executed
     no chunk at all
  4  ran to the end but a threshold failed: the guard cut more than --max-cut-share
     of the chunks, or --fail-on-miss with deadline misses (a refused sync request
     counts) or steps held through an outage (outage_steps)

Real-time servo thread (docs/executor.md), opt-in; each is refused at start (exit 1),
naming the fix, when the process may not have it, and the summary says what the kernel took:
  --servo-sched fifo     SCHED_FIFO at priority 40, fifo:N for another (CAP_SYS_NICE, or ulimit -r 40 / LimitRTPRIO=40)
  --lock-memory          mlockall (CAP_IPC_LOCK, or ulimit -l unlimited / LimitMEMLOCK=infinity)
  --servo-cpu 1          the servo thread pinned to CPU 1, the recorder and network moved to the others
deploy/systemd/tacsushi-executor.service runs with all three.";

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

    /// Instruction for the policy [default: "shape the rice ball"; with --task-seed the
    /// task's, "grasp and hold the rice ball", the demonstrations' instruction].
    #[arg(long)]
    instruction: Option<String>,

    /// Hand driver.
    #[arg(long, value_enum, default_value = "sim")]
    hand: HandKind,

    /// sync: stop, observe, request, wait, execute; async: request while executing.
    #[arg(long, default_value = "async", value_parser = super::named_parser(Mode::ALL, Mode::as_str))]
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

    /// Real-time options of the servo thread (--lock-memory, --servo-cpu).
    #[command(flatten)]
    realtime: RealtimeArgs,

    /// Steps of each chunk to execute [default: the server's, 12].
    #[arg(long)]
    exec_steps: Option<usize>,

    /// Async: request the next chunk this many steps before the current one runs out.
    #[arg(long, default_value_t = 4)]
    prefetch_steps: usize,

    /// Sync: a chunk later than this after its request is a deadline miss.
    #[arg(long, default_value = "275ms", value_parser = humantime::parse_duration)]
    sync_deadline: Duration,

    /// How a new chunk takes over (--chunk-transition, --blend-weight, --ramp-steps).
    #[command(flatten)]
    transition: TransitionArgs,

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

    /// Run the sim task (grasp and hold the rice ball) on the ball of this seed and judge
    /// the rollout at its end: the verdict goes into the summary (`task`) and labels the
    /// recorded episode (docs/sim-task.md). Needs --hand sim.
    #[arg(long, value_name = "SEED")]
    task_seed: Option<u64>,

    /// With --task-seed: draw the held-out ball (smaller, softer) instead of an
    /// in-distribution one.
    #[arg(long, requires = "task_seed")]
    held_out: bool,

    /// --hand shadow-ros settings.
    #[command(flatten)]
    ros: Box<super::ros_args::RosArgs>,

    /// Print the summary as one JSON object on stdout.
    #[arg(long)]
    json: bool,

    /// Exit with status 4 when any deadline was missed.
    #[arg(long)]
    fail_on_miss: bool,

    /// The run fails (exit 4) when the guard cuts or rejects more than this share of
    /// the chunks received, in [0, 1].
    #[arg(long, default_value_t = tacsushi_executor::control::DEFAULT_MAX_CUT_SHARE, value_name = "SHARE")]
    max_cut_share: f64,

    /// Stop (exit 1) when no session has opened this long after the start: the server
    /// is not there. Once a session opened, losses are outages and are retried.
    #[arg(long, default_value = "10s", value_parser = humantime::parse_duration, value_name = "DURATION")]
    connect_budget: Duration,
}

/// How a new chunk takes over from the plan it replaces (see the executor's
/// `control::chunk_transition`). The guard checks the result like any chunk.
#[derive(Debug, Args)]
pub struct TransitionArgs {
    /// How a new chunk takes over from the current one: none (as the model gave it),
    /// blend (weighted average with the old chunk's unexecuted steps where they overlap,
    /// --blend-weight), ramp (the executed steps stay, the new chunk is entered through an
    /// exponential ramp over --ramp-steps; the default: the smallest boundary jumps and the
    /// steadiest direction across boundaries, measured in docs/executor.md, chunk transitions).
    #[arg(
        long,
        env = "TACSUSHI_CHUNK_TRANSITION",
        default_value = "ramp",
        value_name = "RULE",
        value_parser = super::named_parser(control::TransitionRule::ALL, control::TransitionRule::as_str)
    )]
    pub chunk_transition: control::TransitionRule,

    /// blend: the old chunk's weight where the chunks overlap, in [0, 1] (0.3: LeRobot's
    /// 0.3 old / 0.7 new).
    #[arg(long, env = "TACSUSHI_BLEND_WEIGHT", default_value_t = control::chunk_transition::DEFAULT_BLEND_WEIGHT, value_name = "W")]
    pub blend_weight: f64,

    /// ramp: chunk steps over which a new chunk is ramped into, 1 to 16 (more than the steps a chunk commits never reaches the model's targets).
    #[arg(long, env = "TACSUSHI_RAMP_STEPS", default_value_t = control::chunk_transition::DEFAULT_RAMP_STEPS, value_name = "N")]
    pub ramp_steps: usize,
}

/// How the servo thread is scheduled (see the executor's `sched` module).
#[derive(Debug, Args)]
pub struct ServoSchedArg {
    /// Servo thread scheduling: slice[:DUR] asks Linux (6.12+) for a short slice so a
    /// waking tick preempts the recorder and network threads (no privilege needed);
    /// fifo[:PRIO] runs it SCHED_FIFO at real-time priority PRIO, 1-99, default 40 (what
    /// other controllers call --rt-priority PRIO; needs CAP_SYS_NICE or ulimit -r PRIO,
    /// LimitRTPRIO= in systemd); inherit leaves it as started (chrt, systemd).
    #[arg(long, env = "TACSUSHI_SERVO_SCHED", default_value = "slice", value_name = "SCHED")]
    pub servo_sched: tacsushi_executor::sched::ServoSched,
}

/// The servo thread's real-time options besides its scheduling (`run` and
/// `teleop`; see the executor's `sched` module). Each is refused at start-up,
/// with the fix, when the process may not have it: never silently left out.
#[derive(Debug, Args)]
pub struct RealtimeArgs {
    /// Lock all of the executor's memory, now and as it grows (mlockall), so no servo
    /// tick waits on a page fault. Needs CAP_IPC_LOCK or `ulimit -l unlimited`
    /// (LimitMEMLOCK=infinity in systemd); refused at start otherwise.
    #[arg(long, env = "TACSUSHI_LOCK_MEMORY", value_parser = clap::builder::BoolishValueParser::new())]
    pub lock_memory: bool,

    /// Pin the servo thread to CPU K; the recorder's threads (camera render, JPEG, zstd)
    /// and the network thread move to the other CPUs the process may use (threads started
    /// before, and other processes, are not moved: keep them off K with isolcpus=). K must be
    /// one of those (`taskset -cp $$` lists them), and not the only one.
    #[arg(long, env = "TACSUSHI_SERVO_CPU", value_name = "K")]
    pub servo_cpu: Option<usize>,
}

impl RealtimeArgs {
    /// What `run` would refuse at start-up, checked without locking or pinning (config-check).
    pub fn check(&self) -> anyhow::Result<()> {
        if self.lock_memory {
            tacsushi_executor::sched::check_lock_memory()?;
        }
        if let Some(cpu) = self.servo_cpu {
            tacsushi_executor::sched::ServoCpu::for_current_thread(cpu)?;
        }
        Ok(())
    }

    /// The one-line summary's part, empty when neither is set.
    fn note(&self) -> String {
        let mut s = String::new();
        if let Some(cpu) = self.servo_cpu {
            s.push_str(&format!(", servo thread on CPU {cpu}"));
        }
        if self.lock_memory {
            s.push_str(", memory locked");
        }
        s
    }
}

/// Where and how the episode is recorded (see recording/RECORDING.md).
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
        let config = self.run_config()?;
        tacsushi_client::check_target(&self.server, &config.connect)?;
        config.validate()?;
        self.realtime.check()?;
        tacsushi_executor::sched::check_servo_sched(self.sched.servo_sched)?;
        // Every ROS setting given is checked, whichever --hand runs: a bad value in
        // the file is a mistake even on a run that overrides --hand sim.
        let ros = self.ros.config(self.servo_hz)?;
        let hand = match self.hand {
            HandKind::Sim => {
                // A build without the sim refuses here as `run` would.
                if !cfg!(feature = "sim") {
                    anyhow::bail!("--hand sim: {}", tacsushi_executor::task::WITHOUT_SIM);
                }
                "sim".to_owned()
            }
            HandKind::ShadowRos => {
                // A build without the driver refuses here as `run` would.
                if !cfg!(feature = "ros") {
                    anyhow::bail!("--hand shadow-ros: {}", tacsushi_executor::ros::WITHOUT_ROS);
                }
                self.ros.check_environment()?;
                if ros.cameras.is_empty() && !self.ros.camera_placeholder {
                    anyhow::bail!("--hand shadow-ros cannot start: {}", super::ros_args::NO_CAMERA);
                }
                let cams: Vec<String> = ros.cameras.iter().map(|k| format!("{}={}", k.name, k.topic)).collect();
                let cams = if self.ros.camera_placeholder { "placeholder-grey".to_owned() } else { cams.join(" ") };
                let mode = ros.command_mode.as_str();
                format!("shadow-ros, master {}, {mode} mode, prefix {}, cameras {cams}", ros.master_uri, ros.prefix)
            }
        };
        let record = match (&self.record, &self.episode.episode_dir) {
            (Some(p), _) => format!("record {}", p.display()),
            (_, Some(d)) => format!("episodes in {}", d.display()),
            _ => "not recorded".to_owned(),
        };
        let notes: String = config.setting_notes().iter().map(|n| format!("; note: {n}")).collect();
        Ok(format!(
            "hand {hand}; server {}; servo {} Hz{}; max-rate {} rad/s, margin {} m; {record}; instruction {:?}{notes}",
            self.server,
            self.servo_hz,
            self.realtime.note(),
            self.max_rate,
            self.margin,
            self.instruction()
        ))
    }

    /// `--instruction`, or its default (the task's with --task-seed).
    fn instruction(&self) -> String {
        match (&self.instruction, self.task_seed) {
            (Some(text), _) => text.clone(),
            (None, Some(_)) => tacsushi_executor::task::INSTRUCTION.to_owned(),
            (None, None) => "shape the rice ball".to_owned(),
        }
    }

    /// The run's typed settings (validated by [`RunConfig::validate`], which
    /// `check`, `run` and `control::run` all call).
    fn run_config(&self) -> anyhow::Result<RunConfig> {
        Ok(RunConfig {
            server: self.server.clone(),
            connect: self.connect.to_options()?,
            instruction: self.instruction(),
            mode: self.mode,
            duration: self.duration,
            servo_hz: self.servo_hz,
            servo_sched: self.sched.servo_sched,
            lock_memory: self.realtime.lock_memory,
            servo_cpu: self.realtime.servo_cpu,
            exec_steps: self.exec_steps,
            prefetch_steps: self.prefetch_steps,
            sync_deadline: self.sync_deadline,
            chunk_transition: self.transition.chunk_transition,
            blend_weight: self.transition.blend_weight,
            ramp_steps: self.transition.ramp_steps,
            max_rate_rad_s: self.max_rate,
            low_pass_alpha: self.low_pass,
            collision_margin_m: self.margin,
            record: self.record.clone(),
            episode_dir: self.episode.episode_dir.clone(),
            record_hz: self.episode.record_hz,
            task: match self.task_seed {
                Some(_) if self.episode.task == "unnamed" => tacsushi_executor::task::TASK_NAME.to_owned(),
                _ => self.episode.task.clone(),
            },
            max_cut_share: self.max_cut_share,
            connect_budget: self.connect_budget,
            ..RunConfig::default()
        })
    }
}

pub fn run(args: &RunArgs) -> anyhow::Result<u8> {
    // Flags that contradict each other: a usage error, before anything else.
    if args.task_seed.is_some() && args.hand != HandKind::Sim {
        eprintln!(
            "tacsushi-executor: run: --task-seed needs --hand sim (the judge reads the simulator's ground truth); \
             drop --task-seed on the real hand and label the episode with `tacsushi-executor label`"
        );
        return Ok(exit::USAGE);
    }
    // What config-check checks, checked the same way before anything starts.
    if let Err(e) = args.check() {
        // With a config file, say which key set the flag at fault.
        let why = format!("{e:#}");
        let why = if args.config.is_some() { super::config_keys::name_keys(&why) } else { why };
        eprintln!("tacsushi-executor: run: {why}");
        return Ok(exit::REFUSED);
    }
    let mut config = args.run_config()?;
    for note in config.setting_notes() {
        eprintln!("tacsushi-executor: note: {note}");
    }
    if let (Some(_), Some(given)) = (args.task_seed, &args.instruction)
        && given != tacsushi_executor::task::INSTRUCTION
    {
        eprintln!(
            "tacsushi-executor: note: --instruction {given:?} is not the demonstrations' {:?} (collect's)",
            tacsushi_executor::task::INSTRUCTION
        );
    }
    let task = args.task_seed.map(|seed| super::sim_task::task_hand(seed, args.held_out, args.sim_seed)).transpose()?;
    let (driver, camera, ros_figures, task) = match task {
        Some((driver, camera, task)) => (driver, camera, None, Some(task)),
        None => {
            let Some((driver, camera, ros_figures)) = open_hand(args.hand, args.sim_seed, &args.ros, &mut config)? else {
                return Ok(exit::REFUSED);
            };
            (driver, camera, ros_figures, None)
        }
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
    // A run that could not start (bad rate, tare or first read failed, a start
    // pose inside the margin) has no summary: refused before the hand moved.
    let mut summary = match summary {
        Ok(summary) => summary,
        Err(e) => {
            eprintln!("tacsushi-executor: rollout against {} could not start: {e}", args.server);
            return Ok(exit::REFUSED);
        }
    };
    summary.ros = ros_figures.map(|f| f.figures());
    if let Some(task) = task {
        task.finish(&mut summary)?;
    }
    let status = print_summary(&summary, args.json)?;
    if status != exit::OK {
        return Ok(status);
    }
    if args.fail_on_miss && summary.missed() > 0 {
        eprintln!("tacsushi-executor: --fail-on-miss: {} deadline misses and outage steps", summary.missed());
        return Ok(exit::THRESHOLD);
    }
    Ok(exit::OK)
}
