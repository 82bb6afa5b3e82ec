//! `inproc` (feature `inproc`): the model pipeline in this process, no gRPC,
//! as the floor the served latency is compared with.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use clap::Args;
use tacsushi_model::{ModelPackage, Pipeline, Runtime, RuntimeConfig};

use super::report::{LevelReport, LevelSpan, Warmup};
use super::stats::{Outcome, Recorder};
use super::{CommonArgs, Pool};
use tacsushi_client::proto::{Observation, StageDurations};

/// `inproc`: preprocess and run the pipeline in process, one observation at a time.
#[derive(Debug, Clone, Args)]
pub struct InprocArgs {
    /// Model package directory.
    #[arg(long, env = "TACSUSHI_MODEL_DIR", value_name = "DIR")]
    pub model_dir: PathBuf,
    /// ONNX Runtime shared library [default: beside the binary, else .ort/lib of the checkout it is in].
    #[arg(long, env = "ORT_DYLIB_PATH", value_name = "FILE")]
    pub ort_lib: Option<PathBuf>,
    /// Intra-op threads; match the server's `--intra-threads` (0, the default
    /// of both and of `--floor-threads`: one per core), else the floor runs
    /// with fewer threads than the served call it is compared with.
    #[arg(long, default_value_t = 0, value_name = "N")]
    pub threads: usize,
    /// Measured time.
    #[arg(long, default_value = "10s", value_parser = tacsushi_client::duration::parse_duration, value_name = "DUR")]
    pub duration: Duration,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub common: CommonArgs,
}

/// Preprocesses and runs one observation; returns the stage durations.
fn infer(package: &ModelPackage, pipeline: &mut Pipeline, obs: &Observation) -> anyhow::Result<StageDurations> {
    let t0 = Instant::now();
    let prepared = tacsushi_server::prepare::observation(package, "observation", obs).map_err(|e| anyhow::anyhow!("prepare: {e}"))?;
    let t1 = Instant::now();
    let out = pipeline.run(&[&prepared]).map_err(|e| anyhow::anyhow!("run: {e}"))?;
    let us = |d: Duration| u64::try_from(d.as_micros()).unwrap_or(u64::MAX);
    Ok(StageDurations {
        queue_us: 0,
        preprocess_us: us(t1 - t0),
        backbone_us: us(out.times.backbone),
        tactile_encoder_us: us(out.times.tactile),
        fusion_us: us(out.times.fusion),
        head_us: us(out.times.head),
        total_us: us(t0.elapsed()),
        batch_size: 1,
        // In process there is no serving: what is outside the graphs here
        // is the pipeline's own work (binding, un-normalising).
        outside_us: 0,
        receive_us: 0,
    })
}

/// The pipeline loaded in this process, run back to back in one or more
/// slices ([`run`](Self::run)); what every slice measured is pooled
/// ([`level`](Self::level)). `concurrency --floor` runs a slice between the
/// served windows, so that the host's speed drifting during the call moves
/// the floor and the served latency alike.
pub(crate) struct Floor {
    package: Arc<ModelPackage>,
    pipeline: Pipeline,
    pool: Pool,
    model_id: String,
    model_hash: String,
    /// The clock of the recorder's timeline: when the pipeline was loaded.
    origin: Instant,
    calls: u64,
    rec: Recorder,
    measured: Duration,
    slices: u32,
}

impl Floor {
    /// Loads ONNX Runtime and the package, and builds the observations.
    pub(crate) fn load(args: &InprocArgs) -> anyhow::Result<Self> {
        let config = RuntimeConfig { library: args.ort_lib.clone(), intra_threads: args.threads, ..RuntimeConfig::default() };
        let runtime = Runtime::init(&config).map_err(|e| anyhow::anyhow!("{e}"))?;
        let package = Arc::new(
            ModelPackage::load(&args.model_dir)
                .map_err(|e| anyhow::anyhow!("{e}"))
                .with_context(|| format!("cannot load {}", args.model_dir.display()))?,
        );
        let pipeline = Pipeline::load(Arc::clone(&package), &runtime).map_err(|e| anyhow::anyhow!("{e}"))?;
        let spec = Arc::new(tacsushi_server::spec::model_spec(&package, &runtime.device().to_string()));
        let pool = Pool::new(&spec, &args.common)?;
        Ok(Self {
            package,
            pipeline,
            pool,
            model_id: spec.model_id.clone(),
            model_hash: spec.model_hash.clone(),
            origin: Instant::now(),
            calls: 0,
            rec: Recorder::new(),
            measured: Duration::ZERO,
            slices: 0,
        })
    }

    /// Runs for `duration` without recording; returns the calls made.
    pub(crate) fn warm_up(&mut self, duration: Duration) -> u64 {
        self.run_for(duration).outcomes.requests
    }

    /// Runs for `duration`, one observation at a time, and adds it to what
    /// the earlier slices measured.
    pub(crate) fn run(&mut self, duration: Duration) {
        let started = Instant::now();
        let rec = self.run_for(duration);
        self.measured += started.elapsed();
        self.rec.merge(&rec);
        self.slices += 1;
    }

    /// How many times [`run`](Self::run) ran.
    pub(crate) fn slices(&self) -> u32 {
        self.slices
    }

    fn run_for(&mut self, duration: Duration) -> Recorder {
        let mut rec = Recorder::new();
        let end = Instant::now() + duration;
        loop {
            // The pool's copy of the observation is not part of the floor.
            let obs = self.pool.get(self.calls);
            self.calls += 1;
            let t0 = Instant::now();
            if t0 >= end {
                return rec;
            }
            let res = infer(&self.package, &mut self.pipeline, &obs);
            let done = Instant::now();
            match res {
                Ok(t) => rec.record(self.origin, t0, t0, done, None, Outcome::Ok, Some(t), None),
                Err(e) => rec.record(self.origin, t0, t0, done, None, Outcome::Error, None, Some(format!("{e:#}"))),
            }
        }
    }

    /// Everything the slices measured, as one level (level 1).
    pub(crate) fn level(&self) -> LevelReport {
        LevelReport::from_recorder(1.0, &self.rec, self.measured.as_secs_f64())
    }
}

/// Runs the in-process floor; returns (model id, hash, level, warm-up).
pub(crate) fn run_inproc(args: &InprocArgs) -> anyhow::Result<(String, String, Vec<LevelReport>, Warmup)> {
    let mut floor = Floor::load(args)?;
    let origin = floor.origin;
    let warm = floor.warm_up(args.common.warmup);
    let measure_start = Instant::now();
    floor.run(args.duration);
    let end = Instant::now();
    let warmup = Warmup { requests: warm, seconds: args.common.warmup.as_secs_f64() };
    let mut level = floor.level();
    // The timeline's clock starts at the first call (`origin`).
    let secs = |t: Instant| super::run_secs(t, origin);
    level.span = Some(LevelSpan {
        start: 0.0,
        measured_from: secs(measure_start),
        stats: (secs(measure_start), secs(end)),
        windows: Vec::new(),
        end: secs(end),
    });
    Ok((floor.model_id, floor.model_hash, vec![level], warmup))
}
