//! `tacsushi-executor`: the robot-side executor for the Shadow Hand Lite.
//!
//! Subcommands live in [`cli`]; each returns the process exit code. Only
//! this edge uses `anyhow`; the library reports typed errors.

mod cli;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Robot-side executor for the Shadow Dexterous Hand Lite (TacSushi).
#[derive(Debug, Parser)]
#[command(name = "tacsushi-executor", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// One variant per subcommand.
#[derive(Debug, Subcommand)]
enum Command {
    /// Summarise a recording (message counts per topic, episode and run metadata).
    Inspect(cli::inspect::InspectArgs),
    /// Set the outcome of a recorded episode (success, failure, unlabelled).
    #[command(after_help = cli::label::AFTER_HELP)]
    Label(cli::label::LabelArgs),
    /// Run the hand under a policy server (receding horizon, guarded).
    // A later flag replaces an earlier one: how the command line overrides --config.
    #[command(after_help = cli::run::AFTER_HELP, args_override_self = true)]
    Run(Box<cli::run::RunArgs>),
    /// Drive the hand from an operator's hand landmarks (teleoperated demonstrations),
    /// or `teleop calibrate` to fit a calibration to your hand.
    #[command(after_help = cli::teleop::AFTER_HELP)]
    Teleop(cli::teleop::TeleopCommand),
    /// Record a seeded set of scripted, judged demonstrations of the sim task
    /// (grasp and hold the rice ball), resumable.
    #[cfg(feature = "sim")]
    #[command(after_help = cli::collect::AFTER_HELP)]
    Collect(cli::collect::CollectArgs),
    /// Record scripted demonstrations of the sim task: not in this build
    /// (it has no `sim` feature).
    #[cfg(not(feature = "sim"))]
    Collect {
        /// Ignored: the command is refused.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true, hide = true)]
        args: Vec<String>,
    },
    /// Validate a `run --config` file without a hand or a server.
    #[command(after_help = cli::config::AFTER_HELP)]
    ConfigCheck(cli::config::ConfigCheckArgs),
    /// Check hand poses (JSON lines on stdin) for self-collision.
    #[command(long_about = cli::check_pose::LONG_ABOUT, after_help = cli::check_pose::AFTER_HELP)]
    CheckPose(cli::check_pose::CheckPoseArgs),
}

fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_env("TACSUSHI_LOG").unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    // Colour codes only for a terminal: redirected logs stay plain text.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_ansi(ansi).init();
}

fn main() -> ExitCode {
    // `run --config FILE` becomes the file's flags followed by the command line's.
    let argv = match cli::config::expand(std::env::args_os().collect()) {
        Ok(argv) => argv,
        Err(e) => {
            eprintln!("tacsushi-executor: --config {e}");
            return ExitCode::from(cli::exit::REFUSED);
        }
    };
    let cli = Cli::parse_from(argv);
    // check-pose's only errors are I/O on stdin/stdout; every other command's
    // are inputs or settings it refuses (a file, a URL, a flag's value).
    let on_error = match cli.command {
        Command::CheckPose(_) => cli::exit::INTERNAL,
        _ => cli::exit::REFUSED,
    };
    let result = match cli.command {
        Command::ConfigCheck(args) => cli::config::check(&args),
        Command::CheckPose(args) => cli::check_pose::run_stdio(&args),
        Command::Inspect(args) => cli::inspect::run(&args),
        Command::Label(args) => cli::label::run(&args),
        Command::Run(args) => {
            init_tracing();
            cli::run::run(&args)
        }
        Command::Teleop(args) => {
            init_tracing();
            cli::teleop::run(&args)
        }
        #[cfg(feature = "sim")]
        Command::Collect(args) => {
            init_tracing();
            cli::collect::run(&args)
        }
        #[cfg(not(feature = "sim"))]
        Command::Collect { .. } => {
            eprintln!("tacsushi-executor: collect: {}", tacsushi_executor::task::WITHOUT_SIM);
            Ok(cli::exit::REFUSED)
        }
    };
    match result {
        Ok(code) => code.into(),
        Err(error) => {
            eprintln!("tacsushi-executor: error: {error:#}");
            ExitCode::from(on_error)
        }
    }
}
