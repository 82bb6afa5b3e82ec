//! `tacsushi-dataset`: recorded episodes in, a LeRobotDataset v3 with the paper's targets
//! out. Exit codes: 0 ok, 1 refused episodes or an output error, 2 usage.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use tacsushi_dataset::{DatasetError, Options, Progress, Summary, convert};

const AFTER_HELP: &str = "\
INPUT: episodes written by `tacsushi-executor run --episode-dir DIR --task NAME` (format
  tacsushi-episode/1, recording/RECORDING.md). A directory stands for its *.mcap files, sorted
  by name; files are taken in the order given. Each episode must be labelled first:
    tacsushi-executor label DIR/episode_000001.mcap --outcome success|failure

OUTPUT (LeRobotDataset v3, readable by pyarrow, HF datasets and LeRobot):
  data/chunk-000/file-000.parquet   one row per frame at 30 Hz, whole episodes per file:
      observation.state (16 joints, rad)   action (13 executed targets, rad)
      observation.tactile (204 tared counts: FF MF RF TH x 17 taxels x xyz)
      observation.images.<camera> ({bytes: JPEG as recorded, path: null})
      timestamp  frame_index  episode_index  index  task_index
      y_risk  y_value  rho  b_tac (138)  m  window_inside     (the paper's targets, below)
  meta/info.json   fps, features (dtype, shape, names), totals, paths, the targets' constants
  meta/episodes/chunk-000/file-000.parquet   one row per episode (length, indices, outcome, ...)
  meta/tasks.parquet   task_index -> task (the episode's instruction)
  meta/stats.json   per feature (cameras too): min max mean std count q01 q10 q50 q90 q99,
      as LeRobot normalises with (docs/dataset.md)

TARGETS (paper Eq. 3-4; t = frame_index + 1, T frames, H_c = 33, alpha = 0.90, eps = 1e-6):
  tau_s[k] = |tactile_s[3k..3k+3]|, u_s = max_k tau_s[k], S_t = {t+1 .. t+33}
  y_risk = clip(max_{S_t} u / (Q_0.90(u_1..u_T) + eps), 0, 1)    rho = min((t+33)/T, 1)
  y_value = m rho (1 - y_risk)     b_tac = [tau_{t+33}; mean_{S_t} tau; y_risk; rho]
  m = 1 success, 0 failure. Quantile: linear interpolation (numpy's default). A window past
  the end holds the last sample (s > T counts as T; window_inside says how many are real).

REFUSED (each message names the file and the fix; nothing is written):
  unlabelled episodes (label them, or --allow-unlabelled: m = 0, y_value = NaN); episodes not
  recorded at 30 Hz, or with dropped frames (--resample: hold the last frame on a 30 Hz grid);
  killed runs' files (mcap recover); cameras differing between episodes; an existing output
  (--force). Frames that cannot be training data, naming the file, frame and field: a joint,
  target or tactile value that is not finite; frame numbers or times that do not increase or
  disagree with record_hz (1 ms); an episode over an hour; record_hz outside [1, 1000]; an empty
  or absurd camera list; an image that is not JPEG at its camera's width x height (0 px).
  --skip-bad leaves such an episode out instead, with a warning on stderr and the count in the
  summary (skipped_episodes, skipped[] in --json); at least one episode must remain. A failed
  run leaves neither the output nor OUTPUT.partial behind.

EXAMPLE:
  tacsushi-dataset out/episodes -o out/dataset
  .venv/bin/python -c \"import pyarrow.parquet as pq; print(pq.read_table('out/dataset/data/chunk-000/file-000.parquet').slice(0, 3))\"

EXIT CODES: 0 ok, 1 refused episodes or an output error, 2 usage.";

/// Turns recorded episodes into a LeRobotDataset v3 (parquet frames at 30 Hz with state,
/// action, tactile, images and the paper's privileged targets y_risk, y_value, rho, b_tac
/// and the imitation mask m).
#[derive(Parser)]
#[command(name = "tacsushi-dataset", version, after_long_help = AFTER_HELP, after_help = "Columns, targets, refusals and exit codes: --help.")]
struct Cli {
    /// Episode directories (their *.mcap files) or episode files.
    #[arg(required = true, value_name = "EPISODES")]
    inputs: Vec<PathBuf>,
    /// The dataset directory to create.
    #[arg(short, long, value_name = "DIR")]
    output: PathBuf,
    /// Convert unlabelled episodes too (m = 0, y_value = NaN).
    #[arg(long)]
    allow_unlabelled: bool,
    /// Resample episodes recorded at another rate, or with dropped frames, to 30 Hz
    /// (each output frame takes the last recorded frame at or before its time).
    #[arg(long)]
    resample: bool,
    /// Start a new data file once one reaches this size.
    #[arg(long, value_name = "MB", default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..))]
    file_size_mb: u64,
    /// Replace the output directory if it exists.
    #[arg(long)]
    force: bool,
    /// Leave a refused episode out (a warning naming the file, frame and field; the count
    /// in the summary) instead of refusing the whole run.
    #[arg(long)]
    skip_bad: bool,
    /// Print the summary as JSON (schema "tacsushi-dataset/1") on stdout.
    #[arg(long)]
    json: bool,
    /// No progress lines on stderr.
    #[arg(short, long)]
    quiet: bool,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let opts = Options {
        allow_unlabelled: cli.allow_unlabelled,
        resample: cli.resample,
        file_size_mb: cli.file_size_mb,
        force: cli.force,
        skip_bad: cli.skip_bad,
    };
    let quiet = cli.quiet;
    let mut progress = |p: Progress| {
        // A left-out episode is a warning even with --quiet.
        if let Progress::Skipped(s) = &p {
            for problem in &s.problems {
                eprintln!("tacsushi-dataset: warning: skipped {}: {problem}", s.path.display());
            }
        }
        if quiet {
            return;
        }
        match p {
            Progress::Skipped(_) => {}
            Progress::Checked { episodes } => eprintln!("tacsushi-dataset: {episodes} episode(s) checked; converting"),
            Progress::Episode { index, of, row } => eprintln!(
                "tacsushi-dataset: [{}/{of}] {}: {} frames, {}, task {:?} -> data/chunk-{:03}/file-{:03}.parquet",
                index + 1,
                row.source,
                row.length,
                row.outcome,
                row.task,
                row.placed.chunk,
                row.placed.file
            ),
        }
    };
    let summary = match convert(&cli.inputs, &cli.output, &opts, &mut progress) {
        Ok(s) => s,
        Err(DatasetError::Refused(problems)) => {
            for p in &problems {
                eprintln!("{p}");
            }
            eprintln!("tacsushi-dataset: {} problem(s) in the episodes; nothing written", problems.len());
            return ExitCode::from(1);
        }
        Err(e) => {
            eprintln!("tacsushi-dataset: {e}");
            return ExitCode::from(1);
        }
    };
    match print(&summary, cli.json) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("tacsushi-dataset: writing the summary: {e}");
            ExitCode::from(1)
        }
    }
}

fn print(s: &Summary, json: bool) -> std::io::Result<()> {
    let mut out = std::io::stdout().lock();
    if json {
        serde_json::to_writer_pretty(&mut out, s)?;
        return writeln!(out);
    }
    writeln!(
        out,
        "{}: {} episode(s), {} frames at {} Hz, {} task(s), cameras [{}]",
        s.output.display(),
        s.total_episodes,
        s.total_frames,
        s.fps,
        s.total_tasks,
        s.cameras.iter().map(|c| format!("{} {}x{}", c.name, c.width, c.height)).collect::<Vec<_>>().join(", ")
    )?;
    writeln!(out, "  episode  frames  outcome     m  Q_0.90(u)  source")?;
    for e in &s.episodes {
        let m = if e.outcome == "success" { 1 } else { 0 };
        writeln!(out, "  {:>7}  {:>6}  {:<10} {:>2}  {:>9.2}  {}", e.episode_index, e.length, e.outcome, m, e.tactile_quantile, e.source)?;
    }
    writeln!(out, "  data: {}", s.data_files.join(", "))?;
    if s.skipped_episodes > 0 {
        writeln!(out, "  skipped: {} episode(s) (--skip-bad):", s.skipped_episodes)?;
        for k in &s.skipped {
            writeln!(out, "    {}: {}", k.path.display(), k.problems.join("; "))?;
        }
    }
    Ok(())
}
