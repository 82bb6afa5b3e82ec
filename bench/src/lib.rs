//! Load modes of `tacsushi-bench` (`rate`, `concurrency`, `robot`), as a
//! library so they can be tested against a real server.
//!
//! The binary parses a [`LoadCommand`], calls [`execute`] and prints the
//! [`Report`] with [`print`]. See [`LONG_ABOUT_COMMON`] for the JSON schema and
//! the exit codes.

/// Concatenates a mode's text with [`LONG_ABOUT_COMMON`] at compile time.
macro_rules! const_format_about {
    ($head:literal) => {
        concat!($head, include_str!("schema.txt"))
    };
}

pub mod backoff;
#[cfg(feature = "inproc")]
mod inproc;
mod load;
pub mod report;
mod robot;
pub mod stats;

use std::io::IsTerminal as _;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use clap::{Args, CommandFactory as _, Parser, Subcommand, ValueEnum};

use crate::replay::Replay;
use tacsushi_client::duration::{parse_duration, parse_positive_duration};
use tacsushi_client::proto::{Image, ModelSpec, Observation, SensorSample};

pub mod replay;
#[cfg(feature = "inproc")]
pub use inproc::InprocArgs;
pub use report::{LevelReport, LevelSpan, Report, Threshold};
use stats::parse_bounded_f64;
use tacsushi_client::{ImageFormat, PayloadGenerator, PolicyConnection};

/// Exit code: no request ended in an error and every `--fail-if` threshold
/// held. Deadline misses and shed requests are not errors: gate them with
/// `--fail-if miss-rate<..` / `shed-rate<..` (a latency threshold on a level
/// with no latency samples, such as one where everything was shed, fails).
pub const EXIT_OK: u8 = 0;
/// Exit code: no server could be used at `--server` (refused before the
/// load started), or an input file was refused (docs/exit-codes.md).
pub const EXIT_REFUSED: u8 = 1;
/// Exit code: the run started, and a request ended in an error (not a miss
/// or shed): the figures do not describe a healthy server.
pub const EXIT_ERRORS: u8 = 3;
/// Exit code: usage error (from clap, or [`LoadCommand::validate`]).
pub const EXIT_USAGE: u8 = 2;

/// Lowest `--rate` (req/s).
pub const RATE_MIN: f64 = 1e-3;
/// Highest `--rate` (req/s).
pub const RATE_MAX: f64 = 1e6;
/// Lowest `--sensor-hz`.
pub const SENSOR_HZ_MIN: f64 = 1e-2;
/// Highest `--sensor-hz`.
pub const SENSOR_HZ_MAX: f64 = 1e5;

fn parse_rate(s: &str) -> Result<f64, String> {
    parse_bounded_f64(s, RATE_MIN, RATE_MAX)
}

fn parse_sensor_hz(s: &str) -> Result<f64, String> {
    parse_bounded_f64(s, SENSOR_HZ_MIN, SENSOR_HZ_MAX)
}
/// Exit code: a `--fail-if` threshold was violated (the run went to the end).
pub const EXIT_THRESHOLD: u8 = 4;

/// The schema and exit codes, shared by the long help of every load mode.
pub const LONG_ABOUT_COMMON: &str = include_str!("schema.txt");

/// Options shared by the load modes.
#[derive(Debug, Clone, Args)]
#[command(next_help_heading = "Output and payload")]
pub struct CommonArgs {
    /// Print one JSON object (schema above) instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Write one CSV row per level to FILE.
    #[arg(long, value_name = "FILE")]
    pub csv: Option<PathBuf>,
    /// Write an SVG plot (percentile spectrum, latency over time) to FILE.
    #[arg(long, value_name = "FILE.svg")]
    pub plot: Option<PathBuf>,
    /// Threshold that must hold, e.g. `p99<50ms`; repeatable. Exit 3 when violated.
    #[arg(long = "fail-if", value_name = "EXPR", value_parser = Threshold::parse)]
    pub fail_if: Vec<Threshold>,
    /// Per-request deadline. rate and concurrency: sent as grpc-timeout on
    /// each Predict. robot: not sent (chunk deadlines come from the control
    /// clock); only how long a robot waits for a chunk before giving up (at
    /// least one horizon of steps).
    #[arg(long, default_value = "1s", value_parser = parse_duration, value_name = "DUR")]
    pub timeout: Duration,
    /// Warm-up before measuring (excluded from the levels).
    #[arg(long, default_value = "1s", value_parser = parse_duration, value_name = "DUR")]
    pub warmup: Duration,
    /// Seed of the synthetic payloads (and of Poisson arrivals / random phases).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Send images as JPEG instead of raw RGB8.
    #[arg(long)]
    pub jpeg: bool,
    /// Tactile samples per Predict observation [default: the spec's window].
    #[arg(long, value_name = "N")]
    pub tactile_samples: Option<usize>,
    /// Distinct pre-generated observations cycled through.
    #[arg(long, default_value_t = 8, value_name = "N", value_parser = clap::value_parser!(u32).range(1..))]
    pub payloads: u32,
    /// Replay the observations of a rollout recorded with `tacsushi-executor
    /// run --record FILE.mcap` instead of synthetic ones, in order and looping:
    /// Predict sends the recorded chunk requests (joints, tactile window, camera
    /// frames as recorded, JPEG); robots stream the recorded samples (robot r
    /// starts r/N of the way in) with the latest recorded frames. The file must
    /// fit the served model (joints, tactile channels, cameras and sizes);
    /// `--seed` then only seeds arrivals and phases.
    #[arg(long, value_name = "FILE.mcap", conflicts_with_all = ["jpeg", "payloads"])]
    pub replay: Option<PathBuf>,
    /// No progress line on stderr.
    #[arg(long)]
    pub quiet: bool,
    /// Also run the in-process pipeline on this model package (feature
    /// `inproc`) and report each level's serving overhead as a ratio to it.
    /// `concurrency` runs it for one --window before each of the first
    /// level's windows and after the last, its clients held meanwhile, so
    /// that a host whose speed drifts moves both alike; `rate` and `robot`
    /// run it once, for --floor-duration, before the load.
    #[cfg(feature = "inproc")]
    #[arg(long, value_name = "MODEL_DIR")]
    pub floor: Option<PathBuf>,
    /// How long the in-process floor runs before a `rate` or `robot` load.
    #[cfg(feature = "inproc")]
    #[arg(long, default_value = "3s", value_parser = parse_duration, value_name = "DUR")]
    pub floor_duration: Duration,
    /// Intra-op threads of the in-process floor; match the server's
    /// `--intra-threads` (0, the default of both: one per core).
    #[cfg(feature = "inproc")]
    #[arg(long, default_value_t = 0, value_name = "N")]
    pub floor_threads: usize,
}

/// Arrival process of `rate` mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Arrivals {
    /// Evenly spaced.
    Constant,
    /// Exponential inter-arrival times.
    Poisson,
}

/// `rate`: open-loop Predict.
#[derive(Debug, Clone, Args)]
pub struct RateArgs {
    /// Request rate(s) in requests per second; a list runs one level each.
    #[arg(long, required = true, value_delimiter = ',', value_parser = parse_rate, value_name = "R[,R..]")]
    pub rate: Vec<f64>,
    /// Measured time per level.
    #[arg(long, default_value = "10s", value_parser = parse_duration, value_name = "DUR")]
    pub duration: Duration,
    /// Arrival process.
    #[arg(long, value_enum, default_value_t = Arrivals::Constant)]
    pub arrivals: Arrivals,
    /// Most requests in flight; when reached, sends wait (and the wait counts in corrected latency).
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u32).range(1..))]
    pub max_in_flight: u32,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub common: CommonArgs,
}

/// `concurrency`: closed-loop sweep.
#[derive(Debug, Clone, Args)]
pub struct ConcurrencyArgs {
    /// Concurrency levels (requests kept in flight).
    #[arg(long, value_delimiter = ',', default_value = "1,2,4,8", value_name = "N[,N..]", value_parser = clap::value_parser!(u32).range(1..))]
    pub levels: Vec<u32>,
    /// Length of one measurement window.
    #[arg(long, default_value = "1s", value_parser = parse_positive_duration, value_name = "DUR")]
    pub window: Duration,
    /// Two successive windows agree when p50 and throughput differ by at most this (percent).
    #[arg(long, default_value = "10", value_parser = parse_percent, value_name = "PCT")]
    pub stability: f64,
    /// Most windows per level.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(2..))]
    pub max_windows: u32,
    /// After a shed request (RESOURCE_EXHAUSTED): `backoff` waits before the
    /// client's next request, as a client told to back off would: the
    /// server's `retry-after-ms` hint (plus up to a quarter, jittered), else
    /// 1 ms doubling per shed in a row up to 50 ms (half to all of it,
    /// jittered; reset by a request not shed); jitter seeded from --seed.
    /// `retry` resends at once. Sheds are counted either way; the waits are
    /// reported as backoffs / backoff_ms.
    #[arg(long, value_enum, env = "TACSUSHI_BENCH_ON_SHED", default_value_t = backoff::OnShed::Backoff, value_name = "POLICY")]
    pub on_shed: backoff::OnShed,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub common: CommonArgs,
}

/// Sync or async executor in `robot` mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RobotMode {
    /// Execute K steps, stop, observe, wait for the chunk.
    Sync,
    /// Ask for the next chunk `--prefetch-steps` before the switch, keep executing.
    Async,
}

/// Start phases of the virtual robots.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Phases {
    /// Each robot starts at a random offset within one chunk's execution.
    Random,
    /// All robots start together (worst case for the server).
    Aligned,
}

/// `robot`: virtual robots on Session streams.
#[derive(Debug, Clone, Args)]
pub struct RobotArgs {
    /// Number(s) of robots; a list runs one level each.
    #[arg(long, value_delimiter = ',', default_value = "1", value_name = "N[,N..]", value_parser = clap::value_parser!(u32).range(1..))]
    pub robots: Vec<u32>,
    /// Measured time per level.
    #[arg(long, default_value = "10s", value_parser = parse_duration, value_name = "DUR")]
    pub duration: Duration,
    /// Executor mode.
    #[arg(long, value_enum, default_value_t = RobotMode::Async)]
    pub mode: RobotMode,
    /// Steps executed per chunk [default: spec.default_exec_steps].
    #[arg(long, value_name = "K")]
    pub exec_steps: Option<u32>,
    /// Control step period [default: spec.step_period_s].
    #[arg(long, value_parser = parse_positive_duration, value_name = "DUR")]
    pub step_period: Option<Duration>,
    /// Async: request the next chunk this many steps before the switch.
    #[arg(long, default_value_t = 4)]
    pub prefetch_steps: u32,
    /// Sensor samples per second streamed on each session.
    #[arg(long, default_value_t = 100.0, value_parser = parse_sensor_hz, value_name = "HZ")]
    pub sensor_hz: f64,
    /// Start phases.
    #[arg(long, value_enum, default_value_t = Phases::Random)]
    pub phases: Phases,
    /// Sync: deadline of a chunk after its request [default: one step period].
    #[arg(long, value_parser = parse_duration, value_name = "DUR")]
    pub sync_deadline: Option<Duration>,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub common: CommonArgs,
}

/// The load modes, as `tacsushi-bench` subcommands.
#[derive(Debug, Clone, Subcommand)]
pub enum LoadCommand {
    /// Open-loop Predict at a fixed rate (constant or Poisson arrivals).
    #[command(long_about = RATE_ABOUT)]
    Rate(RateArgs),
    /// Closed-loop Predict sweep over concurrency levels, each until stable.
    #[command(long_about = CONCURRENCY_ABOUT)]
    Concurrency(ConcurrencyArgs),
    /// Virtual robots on Session streams, measuring control-loop deadline misses.
    #[command(long_about = ROBOT_ABOUT)]
    Robot(RobotArgs),
    /// The model pipeline in this process, no gRPC: the floor (feature `inproc`).
    #[cfg(feature = "inproc")]
    #[command(long_about = INPROC_ABOUT)]
    Inproc(InprocArgs),
}

#[cfg(feature = "inproc")]
const INPROC_ABOUT: &str = const_format_about!(
    "Loads the model package (--model-dir) and ONNX Runtime in this process and \
runs preprocess + pipeline on one observation at a time for --duration: the \
floor that Predict and Session latency can be compared with (the ratio is the \
serving overhead). No server is contacted. level is 1; server_us holds the \
in-process stage durations (queue 0).\n\n"
);

const RATE_ABOUT: &str = const_format_about!(
    "Open-loop Predict at --rate R requests per second (constant or Poisson \
arrivals) for --duration per rate; each request has a deadline (--timeout). At \
most --max-in-flight requests are outstanding; beyond that sends wait, and the \
wait shows in the corrected latency.\n\n"
);
const CONCURRENCY_ABOUT: &str = const_format_about!(
    "Closed-loop Predict: N workers each send the next request as soon as the \
previous one ends, for each N of --levels. Each level is measured in windows of \
--window until two successive windows agree on p50 and throughput within \
--stability percent (as perf_analyzer), or --max-windows; the level reports \
the last two windows. A client whose request was shed (RESOURCE_EXHAUSTED) \
waits before its next one (--on-shed backoff, the default: the server's \
retry-after-ms hint, else exponential back-off from 1 ms to 50 ms, both \
jittered) or resends at once (--on-shed retry); the waits are in no \
request's latency and are reported per level (backoffs, backoffs_hinted, \
backoff_ms).\n\n"
);
const ROBOT_ABOUT: &str = const_format_about!(
    "N virtual robots, each with its own Session and control clock from the spec \
(step period, K_exec = default_exec_steps, horizon), streaming sensor samples \
at --sensor-hz and asking for chunks as the executor would. async: the next \
chunk is requested --prefetch-steps before the switch; it must arrive before \
the current chunk runs out (horizon steps after it started), else a deadline \
miss and a stall until it arrives. sync: the robot executes K steps, stops, \
requests, and waits; a chunk later than --sync-deadline is a miss, and all \
waiting counts as stall. Per chunk: slack (deadline minus arrival, negative \
when late), delay in control steps (observation to arrival). The first chunk \
of each robot (start-up) is not counted.\n\n"
);

#[derive(Debug, Parser)]
#[command(name = "tacsushi-bench")]
struct Wrapper {
    #[command(subcommand)]
    cmd: LoadCommand,
}

/// Parses a load command line (`["rate", "--rate", "50", ...]`, without the program name).
pub fn parse_command<I, T>(args: I) -> Result<LoadCommand, clap::Error>
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    let all = std::iter::once(std::ffi::OsString::from("tacsushi-bench")).chain(args.into_iter().map(Into::into));
    let cmd = Wrapper::try_parse_from(all)?.cmd;
    cmd.validate()?;
    Ok(cmd)
}

fn parse_percent(s: &str) -> Result<f64, String> {
    let v: f64 = s.trim().trim_end_matches('%').parse().map_err(|_| format!("invalid percentage {s:?}"))?;
    if !(0.0..=100.0).contains(&v) {
        return Err(format!("percentage {s:?} out of 0..100"));
    }
    Ok(v / 100.0)
}

impl LoadCommand {
    /// Checks what clap cannot: a `--fail-if` metric that only robot mode
    /// measures (`stall-fraction`, `deadline-miss-rate`, `slack-min`) in
    /// another mode. The error is a usage error (exit 2 with `Error::exit`).
    pub fn validate(&self) -> Result<(), clap::Error> {
        if matches!(self, LoadCommand::Robot(_)) {
            return Ok(());
        }
        if let Some(t) = self.common().fail_if.iter().find(|t| t.is_robot_only()) {
            let msg = format!("--fail-if {:?}: this metric is measured in robot mode only, not in {} mode", t.expr(), self.mode());
            return Err(clap::Error::raw(clap::error::ErrorKind::ArgumentConflict, msg).format(&mut Wrapper::command()));
        }
        Ok(())
    }

    /// The shared options.
    pub fn common(&self) -> &CommonArgs {
        match self {
            LoadCommand::Rate(a) => &a.common,
            LoadCommand::Concurrency(a) => &a.common,
            LoadCommand::Robot(a) => &a.common,
            #[cfg(feature = "inproc")]
            LoadCommand::Inproc(a) => &a.common,
        }
    }

    fn mode(&self) -> &'static str {
        match self {
            LoadCommand::Rate(_) => "rate",
            LoadCommand::Concurrency(_) => "concurrency",
            LoadCommand::Robot(_) => "robot",
            #[cfg(feature = "inproc")]
            LoadCommand::Inproc(_) => "inproc",
        }
    }
}

/// A finished run: the report and the exit code it implies.
#[derive(Debug, Clone)]
pub struct RunOutcome {
    /// The report (what `--json` prints).
    pub report: Report,
    /// [`EXIT_OK`], [`EXIT_ERRORS`] or [`EXIT_THRESHOLD`].
    pub exit_code: u8,
}

/// Runs a load mode against `conn` and writes `--csv` / `--plot` files.
/// Prints nothing on stdout (see [`print`]); a progress line goes to stderr
/// when it is a terminal.
pub async fn execute(conn: &PolicyConnection, cmd: &LoadCommand) -> anyhow::Result<RunOutcome> {
    cmd.validate().map_err(|e| anyhow::anyhow!("{}", e.to_string().trim_end()))?;
    check_output_paths(cmd.common())?;
    let spec = conn.spec().await.context("GetSpec failed")?;
    let common = cmd.common();
    let progress = Progress::start(!common.quiet && std::io::stderr().is_terminal());
    #[cfg(feature = "inproc")]
    let floor = match &common.floor {
        Some(dir) if !matches!(cmd, LoadCommand::Inproc(_)) => {
            let args = InprocArgs {
                model_dir: dir.clone(),
                ort_lib: std::env::var_os("ORT_DYLIB_PATH").map(PathBuf::from),
                threads: common.floor_threads,
                duration: common.floor_duration,
                common: CommonArgs { fail_if: Vec::new(), csv: None, plot: None, floor: None, ..common.clone() },
            };
            progress.set_label("in-process floor".into());
            let warmup = common.warmup;
            // Off the runtime's thread, which may be the only one (`--client-threads 1`).
            let floor = blocking(move || {
                let mut floor = inproc::Floor::load(&args)?;
                floor.warm_up(warmup);
                Ok(floor)
            })
            .await?;
            Some(Arc::new(std::sync::Mutex::new(floor)))
        }
        _ => None,
    };
    // `concurrency` runs the floor in slices of one window between the first
    // level's windows; the other modes run it once, before the load.
    #[cfg(feature = "inproc")]
    let slice = match (&floor, cmd) {
        (Some(floor), LoadCommand::Concurrency(a)) => Some(floor_slice(Arc::clone(floor), a.window)),
        (Some(floor), _) => {
            floor_slice(Arc::clone(floor), common.floor_duration)().await?;
            None
        }
        (None, _) => None,
    };
    #[cfg(feature = "inproc")]
    let interlude = slice.as_ref().map(|f| f as load::Interlude<'_>);
    #[cfg(not(feature = "inproc"))]
    let interlude = None;
    let (levels, warmup) = match cmd {
        LoadCommand::Rate(a) => load::run_rate(conn, &spec, a, &progress).await?,
        LoadCommand::Concurrency(a) => load::run_concurrency(conn, &spec, a, &progress, interlude).await?,
        LoadCommand::Robot(a) => robot::run_robots(conn, &spec, a, &progress).await?,
        #[cfg(feature = "inproc")]
        LoadCommand::Inproc(a) => {
            progress.finish();
            return execute_inproc(a);
        }
    };
    progress.finish();
    #[cfg_attr(not(feature = "inproc"), allow(unused_mut))]
    let mut outcome = finish(cmd.mode(), conn.url(), &spec.model_id, &spec.model_hash, levels, warmup, common)?;
    #[cfg(feature = "inproc")]
    if let Some(floor) = floor {
        let (level, slices) = blocking(move || lock_floor(&floor).map(|f| (f.level(), f.slices()))).await?;
        outcome.report.set_floor(level, slices);
        // Rewrite the files with the ratios.
        write_files(&outcome.report, common)?;
    }
    Ok(outcome)
}

/// Runs `f` on tokio's blocking pool: the floor computes there, off the
/// runtime's thread, which may be the only one (`--client-threads 1`).
#[cfg(feature = "inproc")]
async fn blocking<T: Send + 'static>(f: impl FnOnce() -> anyhow::Result<T> + Send + 'static) -> anyhow::Result<T> {
    tokio::task::spawn_blocking(f).await.context("the in-process floor's thread ended abnormally")?
}

/// One run of the floor for `duration`, as often as called (the `--floor` interlude).
#[cfg(feature = "inproc")]
fn floor_slice(
    floor: Arc<std::sync::Mutex<inproc::Floor>>,
    duration: Duration,
) -> impl Fn() -> std::pin::Pin<Box<dyn std::future::Future<Output = anyhow::Result<()>> + Send>> + Sync {
    move || {
        let floor = Arc::clone(&floor);
        Box::pin(blocking(move || lock_floor(&floor).map(|mut f| f.run(duration))))
    }
}

#[cfg(feature = "inproc")]
fn lock_floor(floor: &std::sync::Mutex<inproc::Floor>) -> anyhow::Result<std::sync::MutexGuard<'_, inproc::Floor>> {
    floor.lock().map_err(|_| anyhow::anyhow!("the in-process floor panicked in an earlier slice"))
}

/// Runs `inproc` (no server); writes `--csv` / `--plot` files like [`execute`].
#[cfg(feature = "inproc")]
pub fn execute_inproc(args: &InprocArgs) -> anyhow::Result<RunOutcome> {
    check_output_paths(&args.common)?;
    let (model, hash, levels, warmup) = inproc::run_inproc(args)?;
    finish("inproc", "in-process", &model, &hash, levels, warmup, &args.common)
}

/// Evaluates thresholds, builds the report and writes the files.
fn finish(
    mode: &str,
    server: &str,
    model: &str,
    model_hash: &str,
    levels: Vec<LevelReport>,
    warmup: report::Warmup,
    common: &CommonArgs,
) -> anyhow::Result<RunOutcome> {
    let thresholds: Vec<_> = common.fail_if.iter().map(|t| t.evaluate(&levels)).collect();
    let any_errors = levels.iter().any(|l| l.outcomes.errors > 0);
    let any_failed = thresholds.iter().any(|t| !t.ok);
    let (verdict, exit_code) = if any_errors {
        ("errors", EXIT_ERRORS)
    } else if any_failed {
        ("failed", EXIT_THRESHOLD)
    } else {
        ("ok", EXIT_OK)
    };
    let report = Report {
        schema_version: report::SCHEMA_VERSION,
        mode: mode.to_owned(),
        server: server.to_owned(),
        model: model.to_owned(),
        model_hash: model_hash.to_owned(),
        levels,
        warmup,
        thresholds,
        verdict: verdict.to_owned(),
        floor: None,
    };
    write_files(&report, common)?;
    Ok(RunOutcome { report, exit_code })
}

/// `--csv` and `--plot` must be writable before the load starts, not found
/// unwritable after it.
fn check_output_paths(common: &CommonArgs) -> anyhow::Result<()> {
    for (flag, path) in [("--csv", &common.csv), ("--plot", &common.plot)] {
        if let Some(path) = path {
            tacsushi_client::paths::check_writable(flag, path)?;
        }
    }
    Ok(())
}

fn write_files(report: &Report, common: &CommonArgs) -> anyhow::Result<()> {
    if let Some(path) = &common.csv {
        std::fs::write(path, report::render_csv(report)).with_context(|| format!("cannot write {}", path.display()))?;
    }
    if let Some(path) = &common.plot {
        std::fs::write(path, report::render_svg(report)).with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

/// Prints the report: JSON with `--json`, else the human table.
pub fn print(outcome: &RunOutcome, cmd: &LoadCommand) -> anyhow::Result<()> {
    if cmd.common().json {
        println!("{}", serde_json::to_string_pretty(&outcome.report)?);
    } else {
        print!("{}", report::render_human(&outcome.report));
    }
    Ok(())
}

/// Reads `--replay FILE` (if given) and checks it against `spec`.
pub(crate) fn load_replay(spec: &ModelSpec, common: &CommonArgs) -> anyhow::Result<Option<Arc<Replay>>> {
    let Some(path) = &common.replay else {
        return Ok(None);
    };
    let replay = Replay::load(path, spec)?;
    tracing::info!(
        file = %path.display(),
        samples = replay.samples(),
        requests = replay.requests(),
        complete = replay.complete(),
        "replaying a recorded rollout"
    );
    Ok(Some(Arc::new(replay)))
}

/// Pre-generated (or replayed) observations for Predict, cycled through.
pub(crate) struct Pool {
    obs: Vec<Observation>,
}

impl Pool {
    /// Synthetic observations, or with `--replay` every recorded request in order.
    pub(crate) fn new(spec: &Arc<ModelSpec>, common: &CommonArgs) -> anyhow::Result<Self> {
        let window = spec.tactile.as_ref().map_or(1, |t| t.window.max(1) as usize);
        let n_tactile = common.tactile_samples.unwrap_or(window);
        if let Some(replay) = load_replay(spec, common)? {
            let obs = (0..replay.requests() as u64).map(|i| replay.observation(i, n_tactile)).collect();
            return Ok(Pool { obs });
        }
        let format = if common.jpeg { ImageFormat::Jpeg } else { ImageFormat::Raw };
        let gen_ = PayloadGenerator::new(Arc::clone(spec), common.seed).with_image_format(format);
        let obs = (0..u64::from(common.payloads)).map(|i| gen_.observation(i * 7, n_tactile)).collect();
        Ok(Pool { obs })
    }

    pub(crate) fn get(&self, i: u64) -> Observation {
        let mut o = self.obs[(i % self.obs.len() as u64) as usize].clone();
        o.step_index = i;
        o
    }
}

/// Where a virtual robot's sensor samples and chunk-request images come from.
pub(crate) enum Feed {
    /// Synthetic samples; images cycled per request.
    Synthetic { gen_: PayloadGenerator, images: Vec<Vec<Image>> },
    /// A recorded rollout, starting `offset` samples in.
    Replay { replay: Arc<Replay>, offset: u64 },
}

impl Feed {
    /// Sensor sample number `i` of this robot (`step_index = i`).
    pub(crate) fn sensor_sample(&self, i: u64) -> SensorSample {
        match self {
            Feed::Synthetic { gen_, .. } => gen_.sensor_sample(i),
            Feed::Replay { replay, offset } => {
                let mut s = replay.sensor_sample(i.wrapping_add(*offset));
                s.step_index = i;
                s
            }
        }
    }

    /// Images of chunk request number `req_no`, asked at sample `sample`.
    pub(crate) fn images(&self, req_no: usize, sample: u64) -> Vec<Image> {
        match self {
            Feed::Synthetic { images, .. } => images[req_no % images.len()].clone(),
            Feed::Replay { replay, offset } => replay.images_at_sample(sample.wrapping_add(*offset)),
        }
    }
}

/// Seconds from `zero` (the run's first request) to `t`, the plot's clock.
pub(crate) fn run_secs(t: Instant, zero: Instant) -> f64 {
    t.saturating_duration_since(zero).as_secs_f64()
}

/// tokio's timer fires up to one tick (1 ms) late. A robot whose requests
/// left that late would charge the bench's own timer to the server (corrected
/// latency counts from the intended time), so request times are met by
/// sleeping until [`TIMER_SLACK`] before and yielding the rest, the way the
/// executor's servo thread meets its ticks.
pub(crate) const TIMER_SLACK: Duration = Duration::from_millis(2);

pub(crate) fn before(t: Instant) -> Instant {
    t.checked_sub(TIMER_SLACK).unwrap_or(t)
}

/// Returns at `t` (within a scheduler yield), after [`before`]`(t)` has passed.
pub(crate) async fn until(t: Instant) {
    while Instant::now() < t {
        tokio::task::yield_now().await;
    }
}

/// Sleeps until `t` without tokio's up-to-1-ms lateness: [`before`] on the
/// timer, then [`until`].
pub(crate) async fn sleep_until_precise(t: Instant) {
    tokio::time::sleep_until(before(t).into()).await;
    until(t).await;
}

/// Counters behind the progress line.
pub(crate) struct Progress {
    pub(crate) sent: AtomicU64,
    pub(crate) done: AtomicU64,
    pub(crate) failed: AtomicU64,
    pub(crate) label: std::sync::Mutex<String>,
    stop: AtomicBool,
    enabled: bool,
}

impl Progress {
    fn start(enabled: bool) -> Arc<Progress> {
        let p = Arc::new(Progress {
            sent: AtomicU64::new(0),
            done: AtomicU64::new(0),
            failed: AtomicU64::new(0),
            label: std::sync::Mutex::new(String::new()),
            stop: AtomicBool::new(false),
            enabled,
        });
        if enabled {
            let q = Arc::clone(&p);
            tokio::spawn(async move {
                let t0 = std::time::Instant::now();
                while !q.stop.load(Ordering::Relaxed) {
                    tokio::time::sleep(Duration::from_millis(250)).await;
                    let label = q.label.lock().map(|l| l.clone()).unwrap_or_default();
                    eprint!(
                        "\r\x1b[2K{label}  t={:.1}s  sent {}  done {}  failed {}",
                        t0.elapsed().as_secs_f64(),
                        q.sent.load(Ordering::Relaxed),
                        q.done.load(Ordering::Relaxed),
                        q.failed.load(Ordering::Relaxed)
                    );
                }
            });
        }
        p
    }

    pub(crate) fn set_label(&self, label: String) {
        if let Ok(mut l) = self.label.lock() {
            *l = label;
        }
    }

    fn finish(&self) {
        self.stop.store(true, Ordering::Relaxed);
        if self.enabled {
            eprint!("\r\x1b[2K");
        }
    }
}
