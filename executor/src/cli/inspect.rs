//! `tacsushi-executor inspect`: what a rollout recording holds.

use std::path::PathBuf;

use anyhow::Context as _;
use clap::Args;
use tacsushi_executor::record;

#[derive(Debug, Args)]
pub struct InspectArgs {
    /// An MCAP file written by `run --record` or `--episode-dir` (complete, or left by a killed run).
    file: PathBuf,

    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

/// Exit 0 for a complete file, 1 for a truncated one (readable up to the cut;
/// `mcap recover` rebuilds its index), for an episode whose frames `tacsushi-dataset`
/// would refuse (the same check, [`record::check::check_episode`]), for a command
/// stream that does not prove the guard's limits held ([`record::audit`]; a recording
/// made before the stream existed has none, which is no problem), and when it cannot
/// be read at all (not an MCAP file, unreadable).
pub fn run(args: &InspectArgs) -> anyhow::Result<u8> {
    let info = match record::inspect(&args.file) {
        Ok(info) => info,
        // Names the file already.
        Err(e @ record::RecordError::NotMcap { .. }) => return Err(e.into()),
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", args.file.display())),
    };
    // An episode's frames, checked as tacsushi-dataset checks them (a complete file
    // only: a truncated one is refused for that already).
    let problems: Vec<String> = if info.complete && info.metadata.contains_key(record::EPISODE_METADATA) {
        match record::read_episode(&args.file) {
            Ok(ep) => record::check::check_episode(&ep),
            Err(e) => vec![e.to_string()],
        }
    } else {
        Vec::new()
    };
    // Every servo command, audited against the guard's limits (what is readable of a
    // truncated file too).
    let audit = match record::read_commands(&args.file) {
        Ok(stream) => Ok(record::audit::audit(&stream)),
        Err(e) => Err(format!("{}: {e}", record::topics::COMMANDS)),
    };
    let command_problems: Vec<String> = match &audit {
        Ok(a) => a.problems.clone(),
        Err(e) => vec![e.clone()],
    };
    if args.json {
        let obj = serde_json::json!({
            "file": args.file.display().to_string(),
            "complete": info.complete,
            "truncation": info.truncation,
            "messages": info.messages,
            "metadata": info.metadata,
            "log_time_range_ns": info.log_time_range,
            "episode_problems": problems,
            "command_audit": audit.as_ref().ok(),
            "command_problems": command_problems,
        });
        println!("{}", serde_json::to_string_pretty(&obj)?);
    } else {
        println!("{}: {}", args.file.display(), if info.complete { "complete" } else { "truncated" });
        if let Some(why) = &info.truncation {
            println!("  stopped reading: {why}; what was read is below (`mcap recover` rebuilds a complete file)");
        }
        if let Some((a, b)) = info.log_time_range {
            println!("  span {:.3} s", (b.saturating_sub(a)) as f64 / 1e9);
        }
        for (topic, n) in &info.messages {
            println!("  {n:>8}  {topic}");
        }
        if let Some(episode) = info.metadata.get(record::EPISODE_METADATA) {
            for key in ["task", "instruction", "policy", "outcome", "outcome_note", "record_hz"] {
                if let Some(v) = episode.get(key) {
                    println!("  {key}: {v}");
                }
            }
        } else if let Some(run) = info.metadata.get(record::RUN_METADATA) {
            for key in ["model_id", "model_hash"] {
                if let Some(v) = run.get(key) {
                    println!("  {key}: {v}");
                }
            }
        }
        // The sim task's judge (collect, run --task-seed).
        if let Some(judge) = info.metadata.get("judge") {
            for key in ["quality", "grades", "inputs"] {
                if let Some(v) = judge.get(key) {
                    println!("  judge {key}: {v}");
                }
            }
        }
        if let Some(stats) = info.metadata.get(record::STATS_METADATA) {
            let line: Vec<String> = stats.iter().map(|(k, v)| format!("{k} {v}")).collect();
            println!("  recording: {}", line.join(", "));
        }
        if let Ok(a) = &audit {
            println!("  commands: {}", a.line());
        }
        for p in &problems {
            println!("  problem: {p}");
        }
        if !problems.is_empty() {
            println!("  tacsushi-dataset refuses this episode ({} problem(s); --skip-bad leaves it out)", problems.len());
        }
        for p in &command_problems {
            println!("  problem: {p}");
        }
        if !command_problems.is_empty() {
            println!("  the command stream does not show the guard's limits held ({} problem(s))", command_problems.len());
        }
    }
    Ok(if info.complete && problems.is_empty() && command_problems.is_empty() { 0 } else { 1 })
}
