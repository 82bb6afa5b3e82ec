//! `tacsushi-executor label`: the operator's verdict on an episode.

use std::path::PathBuf;

use anyhow::Context as _;
use clap::Args;
use tacsushi_executor::record::{self, Outcome};

pub const AFTER_HELP: &str = "\
Example:
  tacsushi-executor label episodes/episode_000003.mcap --outcome failure --note \"ball fell apart\"

The file is rewritten atomically (a temporary next to it, fsync, rename): a crash
leaves the old file or the new one. A recording left by a killed run must be
repaired first (`mcap recover FILE -o FIXED`).";

#[derive(Debug, Args)]
pub struct LabelArgs {
    /// An episode written by `run --record` or `run --episode-dir`.
    file: PathBuf,

    /// How the trial ended.
    #[arg(long, value_parser = super::named_parser(Outcome::ALL, Outcome::as_str))]
    outcome: Outcome,

    /// Free text stored with the outcome.
    #[arg(long, default_value = "")]
    note: String,
}

pub fn run(args: &LabelArgs) -> anyhow::Result<u8> {
    record::label(&args.file, args.outcome, &args.note).with_context(|| format!("cannot label {}", args.file.display()))?;
    println!("{}: outcome {}", args.file.display(), args.outcome.as_str());
    Ok(super::exit::OK)
}
