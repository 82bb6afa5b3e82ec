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

/// One variant per subcommand. The control loop (`run`) is added here later.
#[derive(Debug, Subcommand)]
enum Command {
    /// Check hand poses (JSON lines on stdin) for self-collision.
    #[command(long_about = cli::check_pose::LONG_ABOUT, after_help = cli::check_pose::AFTER_HELP)]
    CheckPose(cli::check_pose::CheckPoseArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::CheckPose(args) => cli::check_pose::run_stdio(&args),
    };
    match result {
        Ok(code) => code.into(),
        Err(error) => {
            eprintln!("tacsushi-executor: error: {error:#}");
            ExitCode::from(cli::EXIT_FAILURE)
        }
    }
}
