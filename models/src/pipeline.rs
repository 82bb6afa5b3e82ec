//! The in-process policy: backbone and tactile encoder, fusion, head,
//! un-normalisation, on a batch of prepared observations.
//!
//! A [`Pipeline`] owns its four sessions (`Session::run` needs `&mut self`), so it
//! is used from one thread at a time with no lock; the server puts each one
//! behind an owner thread ([`crate::worker`]).
//!
//! # Where the intermediates live
//!
//! There are two ways through the four graphs, chosen once at load time
//! ([`PipelineOptions::io_binding`]):
//!
//! - **plain** (`Session::run`): every graph returns its output in host memory and
//!   the next graph takes it from there; the host inputs are passed as borrowed
//!   views, without a copy. The default on CPU.
//! - **IoBinding** (`Session::run_binding`, one reusable [`IoBinding`] per graph,
//!   kept by the pipeline): the backbone's `h_v`, the tactile encoder's `h_tau`
//!   and the fusion's `h_f` are bound to the execution device's memory
//!   ([`Runtime::device_memory`]: the GPU for CUDA and TensorRT) and handed from
//!   session to session as device tensors; only the head's output is bound to
//!   host memory, so it is the one device-to-host copy of a batch. The host
//!   inputs (images, tokens, joints, tactile features) are copied into owned
//!   tensors and uploaded when they are bound, inside their stage. The default
//!   for CUDA and TensorRT. On CPU the "device" is host memory and the results
//!   are identical to the plain path (bit for bit in the tests), but the input
//!   copies make it a few percent slower there, hence plain on CPU by default.
//!
//! # Stage timings on a GPU
//!
//! [`StageTimes`] are wall-clock times around each stage on the calling thread.
//! GPU kernels run asynchronously, so a stage's time is only its own if the
//! device has finished that stage's work before the clock is read: ONNX Runtime
//! synchronizes the execution provider at the end of every run by default (the
//! pipeline never sets `disable_synchronize_execution_providers`), and the
//! IoBinding path also calls `SynchronizeBoundOutputs` after each stage before
//! stopping its clock (a no-op on CPU, nearly free on an idle GPU stream). So
//! each stage's time covers its uploads, its kernels and, for the head, the copy
//! back; without those synchronizations the last stage would absorb the earlier
//! stages' queued work.

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use ort::memory::MemoryInfo;
use ort::session::{IoBinding, Session, SessionInputValue};
use ort::value::{DynValue, PrimitiveTensorElementType, Tensor, TensorRef};

use crate::batching::{WARM_ROUNDS, fastest_interleaved};
use crate::error::{LoadError, PackageError, RunError, RuntimeError};
use crate::graphs::{self, Expect};
use crate::manifest::Fusion;
use crate::package::{ModelPackage, Prepared};
use crate::runtime::{Device, Runtime};

/// Environment variable read by [`PipelineOptions::from_env`] (and so by
/// [`Pipeline::load`]): `auto`, `on` or `off`, see [`IoBindingMode`].
pub const IO_BINDING_ENV: &str = "TACSUSHI_IO_BINDING";

/// Time spent in each graph for one batch, wall clock on the calling thread
/// (see the [module documentation](self) for what that means on a GPU).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimes {
    /// Backbone, including binding or wrapping its host inputs.
    pub backbone: Duration,
    /// Tactile encoder, including binding or wrapping its host input.
    pub tactile: Duration,
    /// Fusion.
    pub fusion: Duration,
    /// Head, including the copy of its output to the host and un-normalisation.
    pub head: Duration,
}

impl StageTimes {
    /// The four graphs together.
    pub fn graphs(&self) -> Duration {
        self.backbone + self.tactile + self.fusion + self.head
    }
}

/// Result of one batch.
#[derive(Debug, Clone)]
pub struct BatchOutput {
    /// `batch * horizon * action_dim` un-normalised targets, row-major.
    pub actions: Vec<f32>,
    /// Time per stage.
    pub times: StageTimes,
}

/// Feature widths read from the graphs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Widths {
    /// `D_v`, the width of `h_v`.
    pub visual: usize,
    /// `D_tau`, the width of `h_tau`.
    pub tactile: usize,
    /// `D_f`, the width of `h_f`.
    pub fused: usize,
}

/// Whether the pipeline passes its intermediates through ONNX Runtime IoBinding
/// (see the [module documentation](self)).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum IoBindingMode {
    /// IoBinding on GPU devices (CUDA, TensorRT), the plain path on CPU, where
    /// binding only adds work.
    #[default]
    Auto,
    /// IoBinding on every device, CPU included (tests and measurements).
    Always,
    /// The plain path on every device.
    Never,
}

impl IoBindingMode {
    /// Whether a pipeline on `device` uses IoBinding under this mode.
    pub fn enabled_for(self, device: Device) -> bool {
        match self {
            IoBindingMode::Auto => device != Device::Cpu,
            IoBindingMode::Always => true,
            IoBindingMode::Never => false,
        }
    }
}

/// An [`IoBindingMode`] could not be parsed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown IoBinding mode '{0}': expected auto, on or off")]
pub struct BadIoBindingMode(pub String);

impl FromStr for IoBindingMode {
    type Err = BadIoBindingMode;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "auto" => Ok(IoBindingMode::Auto),
            "on" | "always" | "1" | "true" => Ok(IoBindingMode::Always),
            "off" | "never" | "0" | "false" => Ok(IoBindingMode::Never),
            _ => Err(BadIoBindingMode(s.to_owned())),
        }
    }
}

impl fmt::Display for IoBindingMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            IoBindingMode::Auto => "auto",
            IoBindingMode::Always => "on",
            IoBindingMode::Never => "off",
        })
    }
}

/// How [`Pipeline::load_with`] sets a pipeline up.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PipelineOptions {
    /// Plain path or IoBinding.
    pub io_binding: IoBindingMode,
    /// `Some(n)`: the pipeline's sessions get their own intra-op pools of `n`
    /// threads instead of the process's shared pool (the measured schedule
    /// compares workers x threads this way; the shared pool's size is fixed
    /// for the life of the process).
    pub intra_threads: Option<usize>,
}

impl PipelineOptions {
    /// The defaults, with `io_binding` overridden by [`IO_BINDING_ENV`]
    /// (`TACSUSHI_IO_BINDING=auto|on|off`) when that is set and not empty. A
    /// value that is not one of those is an error, never ignored.
    pub fn from_env() -> Result<Self, RuntimeError> {
        let mut options = Self::default();
        if let Some(v) = std::env::var_os(IO_BINDING_ENV).filter(|v| !v.is_empty()) {
            let v = v.to_string_lossy();
            options.io_binding = v.parse().map_err(|e: BadIoBindingMode| RuntimeError::Environment(format!("{IO_BINDING_ENV}: {e}")))?;
        }
        Ok(options)
    }
}

struct Graph {
    name: &'static str,
    path: PathBuf,
    session: Session,
}

/// One reusable [`IoBinding`] per graph and the memory the outputs go to. Each
/// stage binds its inputs and outputs afresh (the batch size changes from run
/// to run, and a binding that kept last run's output would make ONNX Runtime
/// reuse a buffer of the wrong shape) and clears the binding when it is done,
/// so nothing is held between batches.
struct Bindings {
    backbone: IoBinding,
    tactile: IoBinding,
    fusion: IoBinding,
    head: IoBinding,
    /// Where `h_v`, `h_tau` and `h_f` live: the execution device.
    device: MemoryInfo<'static>,
    /// Where the head's output goes: host memory.
    host: MemoryInfo<'static>,
}

/// The four sessions of one package and reusable batch buffers.
pub struct Pipeline {
    package: Arc<ModelPackage>,
    backbone: Graph,
    tactile: Graph,
    fusion: Graph,
    head: Graph,
    widths: Widths,
    scratch: Scratch,
    /// `Some` when the IoBinding path is used.
    bindings: Option<Bindings>,
}

#[derive(Default)]
struct Scratch {
    images: Vec<Vec<f32>>,
    tokens: Vec<i64>,
    joints: Vec<f32>,
    tactile: Vec<f32>,
}

impl Pipeline {
    /// Opens and checks the four graphs of `package`, with
    /// [`PipelineOptions::from_env`] (IoBinding on GPU devices unless
    /// `TACSUSHI_IO_BINDING` says otherwise).
    pub fn load(package: Arc<ModelPackage>, runtime: &Runtime) -> Result<Self, LoadError> {
        Self::load_with(package, runtime, PipelineOptions::from_env()?)
    }

    /// Opens and checks the four graphs of `package` with explicit options.
    pub fn load_with(package: Arc<ModelPackage>, runtime: &Runtime, options: PipelineOptions) -> Result<Self, LoadError> {
        let m = package.manifest();
        let g = &m.graphs;
        let open = |name: &'static str, file: &str| -> Result<Graph, LoadError> {
            let path = package.file(file);
            if !path.is_file() {
                return Err(PackageError::Io {
                    path: path.clone(),
                    error: std::io::Error::new(std::io::ErrorKind::NotFound, "graph file is missing"),
                }
                .into());
            }
            let session = runtime
                .session_builder_threads(options.intra_threads)?
                .commit_from_file(&path)
                .map_err(|e| PackageError::Graph { path: path.clone(), message: e.to_string() })?;
            Ok(Graph { name, path, session })
        };
        let backbone = open("backbone", &g.backbone.file)?;
        let tactile = open("tactile", &g.tactile.file)?;
        let fusion = open("fusion", &g.fusion.file)?;
        let head = open("head", &g.head.file)?;

        let mut bb_inputs: Vec<Expect<'_>> =
            m.cameras.iter().map(|c| Expect::f32(&c.input, &[Some(3), Some(c.resize[0] as i64), Some(c.resize[1] as i64)])).collect();
        bb_inputs.push(Expect::i64(&g.backbone.tokens, &[Some(m.tokenizer.max_tokens as i64)]));
        bb_inputs.push(Expect::f32(&g.backbone.joints, &[Some(m.robot.joint_names.len() as i64)]));
        let d_v = graphs::check(&backbone.path, &backbone.session, &bb_inputs, &[Expect::f32(&g.backbone.output, &[None])])?[0][0];
        let taxels = package.tactile().len() as i64;
        let d_tau = graphs::check(
            &tactile.path,
            &tactile.session,
            &[Expect::f32(&g.tactile.input, &[Some(taxels)])],
            &[Expect::f32(&g.tactile.output, &[None])],
        )?[0][0];
        let d_f = match m.model.fusion {
            Fusion::Gate => d_v,
            Fusion::Concat => d_v + d_tau,
        };
        graphs::check(
            &fusion.path,
            &fusion.session,
            &[Expect::f32(&g.fusion.visual, &[Some(d_v)]), Expect::f32(&g.fusion.tactile, &[Some(d_tau)])],
            &[Expect::f32(&g.fusion.output, &[Some(d_f)])],
        )
        .map_err(|e| match e {
            PackageError::Tensor { path, tensor, message } => PackageError::Tensor {
                path,
                tensor,
                message: format!("{message} (fusion = \"{}\" with h_v width {d_v}, h_tau width {d_tau})", m.model.fusion.as_str()),
            },
            other => other,
        })?;
        graphs::check(
            &head.path,
            &head.session,
            &[Expect::f32(&g.head.input, &[Some(d_f)])],
            &[Expect::f32(&g.head.output, &[Some(m.chunk.horizon as i64), Some(m.chunk.action_dim as i64)])],
        )?;
        let widths = Widths { visual: d_v as usize, tactile: d_tau as usize, fused: d_f as usize };
        let bindings = if options.io_binding.enabled_for(runtime.device()) {
            let bind = |graph: &Graph| {
                graph.session.create_binding().map_err(|e| RuntimeError::Provider {
                    device: runtime.device().to_string(),
                    message: format!("{}: cannot create an IoBinding: {e}", graph.name),
                })
            };
            Some(Bindings {
                backbone: bind(&backbone)?,
                tactile: bind(&tactile)?,
                fusion: bind(&fusion)?,
                head: bind(&head)?,
                device: runtime.device_memory()?,
                host: runtime.host_memory()?,
            })
        } else {
            None
        };
        tracing::debug!(
            device = %runtime.device(),
            io_binding = bindings.is_some(),
            mode = %options.io_binding,
            "pipeline loaded"
        );
        Ok(Self { package, backbone, tactile, fusion, head, widths, scratch: Scratch::default(), bindings })
    }

    /// The package this pipeline runs.
    pub fn package(&self) -> &Arc<ModelPackage> {
        &self.package
    }

    /// Feature widths h_v, h_tau, h_f.
    pub fn widths(&self) -> Widths {
        self.widths
    }

    /// Whether [`run`](Self::run) keeps the intermediates on the execution
    /// device through IoBinding (see the [module documentation](self)).
    pub fn uses_io_binding(&self) -> bool {
        self.bindings.is_some()
    }

    /// Runs every graph once on neutral inputs at each batch size in `sizes`,
    /// untimed, so the first real request does not pay for lazy
    /// initialisation. [`warm_up`](Self::warm_up) does this and then times the
    /// sizes; the schedule's measurement, which times them its own way, only
    /// this.
    pub fn prime(&mut self, sizes: &[usize]) -> Result<(), RunError> {
        let zero = self.package.empty_prepared();
        for &n in sizes {
            self.run(&zero_batch(&zero, n))?;
        }
        Ok(())
    }

    /// [`prime`](Self::prime), then [`WARM_ROUNDS`] timed rounds through all
    /// sizes. Returns each size with its fastest timed run
    /// ([`fastest_interleaved`]): on a shared host noise only ever adds time,
    /// and since the rounds interleave the sizes, a busy spell slows every
    /// size alike instead of all runs of one, which the measured batching
    /// policy (comparing these costs with one another) would take for a cheap
    /// batch.
    pub fn warm_up(&mut self, sizes: &[usize]) -> Result<Vec<(usize, Duration)>, RunError> {
        self.prime(sizes)?;
        let zero = self.package.empty_prepared();
        fastest_interleaved(sizes, WARM_ROUNDS, |n| {
            let batch = zero_batch(&zero, n);
            let t = Instant::now();
            self.run(&batch)?;
            Ok(t.elapsed())
        })
    }

    /// Runs one batch. Every item must come from this package's
    /// [`ModelPackage::prepare`].
    pub fn run(&mut self, batch: &[&Prepared]) -> Result<BatchOutput, RunError> {
        let b = batch.len();
        let m = self.package.manifest();
        let g = &m.graphs;
        let mut times = StageTimes::default();
        if b == 0 {
            return Ok(BatchOutput { actions: Vec::new(), times });
        }
        let single = (b == 1).then(|| batch[0]);
        if single.is_none() {
            self.scratch.gather(batch);
        }
        let src = match single {
            Some(p) => Inputs { images: &p.images, tokens: &p.tokens, joints: &p.joints, tactile: &p.tactile },
            None => Inputs {
                images: &self.scratch.images,
                tokens: &self.scratch.tokens,
                joints: &self.scratch.joints,
                tactile: &self.scratch.tactile,
            },
        };
        let want = b * m.chunk.horizon * m.chunk.action_dim;
        let head_name = self.head.name;
        let package = &self.package;
        // The head's output, checked for length and un-normalised (both paths).
        let actions_of = |out: &DynValue| {
            let (_, data) = out.try_extract_tensor::<f32>().map_err(onnx(head_name))?;
            if data.len() != want {
                let message = format!("returned {} values for a batch of {b}, expected {want}", data.len());
                return Err(RunError::Onnx { graph: head_name, message });
            }
            let mut actions = data.to_vec();
            // The joints are the batch's own (prepared above), so a mismatch is ours.
            package
                .denormalize_actions(&mut actions, src.joints)
                .map_err(|e| RunError::Onnx { graph: head_name, message: format!("un-normalising its output: {e}") })?;
            Ok(actions)
        };

        let actions = if let Some(bind) = self.bindings.as_mut() {
            // IoBinding: h_v, h_tau, h_f stay where `bind.device` says; only the
            // head's output is bound to host memory.
            let t = Instant::now();
            let h_v = run_bound(&mut self.backbone, &mut bind.backbone, &g.backbone.output, &bind.device, |io| {
                for (cam, (pre, data)) in m.cameras.iter().zip(self.package.cameras().iter().zip(src.images)) {
                    let [c, h, w] = pre.output_shape();
                    io.bind_input(cam.input.as_str(), &owned([b, c, h, w], data)?)?;
                }
                io.bind_input(g.backbone.tokens.as_str(), &owned([b, src.tokens.len() / b], src.tokens)?)?;
                io.bind_input(g.backbone.joints.as_str(), &owned([b, src.joints.len() / b], src.joints)?)
            })?;
            times.backbone = t.elapsed();

            let t = Instant::now();
            let h_tau = run_bound(&mut self.tactile, &mut bind.tactile, &g.tactile.output, &bind.device, |io| {
                io.bind_input(g.tactile.input.as_str(), &owned([b, src.tactile.len() / b], src.tactile)?)
            })?;
            times.tactile = t.elapsed();

            let t = Instant::now();
            let h_f = run_bound(&mut self.fusion, &mut bind.fusion, &g.fusion.output, &bind.device, |io| {
                io.bind_input(g.fusion.visual.as_str(), &h_v)?;
                io.bind_input(g.fusion.tactile.as_str(), &h_tau)
            })?;
            drop((h_v, h_tau));
            times.fusion = t.elapsed();

            let t = Instant::now();
            let out =
                run_bound(&mut self.head, &mut bind.head, &g.head.output, &bind.host, |io| io.bind_input(g.head.input.as_str(), &h_f))?;
            drop(h_f);
            let actions = actions_of(&out)?;
            drop(out);
            times.head = t.elapsed();
            actions
        } else {
            let t = Instant::now();
            let mut inputs: Vec<(std::borrow::Cow<'_, str>, SessionInputValue<'_>)> = Vec::with_capacity(m.cameras.len() + 2);
            for (cam, (pre, data)) in m.cameras.iter().zip(self.package.cameras().iter().zip(src.images)) {
                let [c, h, w] = pre.output_shape();
                let v = TensorRef::from_array_view(([b, c, h, w], data.as_slice())).map_err(onnx("backbone"))?;
                inputs.push((cam.input.as_str().into(), v.into()));
            }
            let tokens = TensorRef::from_array_view(([b, src.tokens.len() / b], src.tokens)).map_err(onnx("backbone"))?;
            inputs.push((g.backbone.tokens.as_str().into(), tokens.into()));
            let joints = TensorRef::from_array_view(([b, src.joints.len() / b], src.joints)).map_err(onnx("backbone"))?;
            inputs.push((g.backbone.joints.as_str().into(), joints.into()));
            let h_v = self
                .backbone
                .session
                .run(inputs)
                .map_err(onnx(self.backbone.name))?
                .remove(&g.backbone.output)
                .ok_or_else(|| missing(self.backbone.name, &g.backbone.output))?;
            times.backbone = t.elapsed();

            let t = Instant::now();
            let feats = TensorRef::from_array_view(([b, src.tactile.len() / b], src.tactile)).map_err(onnx("tactile"))?;
            let h_tau = self
                .tactile
                .session
                .run(ort::inputs![g.tactile.input.as_str() => feats])
                .map_err(onnx(self.tactile.name))?
                .remove(&g.tactile.output)
                .ok_or_else(|| missing(self.tactile.name, &g.tactile.output))?;
            times.tactile = t.elapsed();

            let t = Instant::now();
            let h_f = self
                .fusion
                .session
                .run(ort::inputs![g.fusion.visual.as_str() => h_v, g.fusion.tactile.as_str() => h_tau])
                .map_err(onnx(self.fusion.name))?
                .remove(&g.fusion.output)
                .ok_or_else(|| missing(self.fusion.name, &g.fusion.output))?;
            times.fusion = t.elapsed();

            let t = Instant::now();
            let outputs = self.head.session.run(ort::inputs![g.head.input.as_str() => h_f]).map_err(onnx(self.head.name))?;
            let out = outputs.get(&g.head.output).ok_or_else(|| missing(self.head.name, &g.head.output))?;
            let actions = actions_of(out)?;
            drop(outputs);
            times.head = t.elapsed();
            actions
        };
        Ok(BatchOutput { actions, times })
    }
}

/// A batch of `n` (at least one) copies of `zero`, the neutral item warm-up
/// and the schedule's timing run.
pub(crate) fn zero_batch(zero: &Prepared, n: usize) -> Vec<&Prepared> {
    std::iter::repeat_n(zero, n.max(1)).collect()
}

/// The host inputs of one batch, concatenated along axis 0.
#[derive(Clone, Copy)]
struct Inputs<'a> {
    images: &'a [Vec<f32>],
    tokens: &'a [i64],
    joints: &'a [f32],
    tactile: &'a [f32],
}

/// An owned copy of host data as a tensor, for [`IoBinding::bind_input`].
///
/// Never bind a borrowed `TensorRef` there: in ort 2.0.0-rc.15, binding a borrowed
/// tensor whose memory already matches the session's input device (host data
/// into a CPU session, or into a CPU-placed input of a GPU session) makes ort
/// clone it through its internal identity session, which binds the borrowed
/// source again under the same global lock and deadlocks. An owned tensor is
/// bound as it is (a CPU session then reads it in place, a GPU session uploads
/// it at bind time), so the cost is this one host copy.
fn owned<T: PrimitiveTensorElementType + Clone + fmt::Debug + 'static, const N: usize>(
    shape: [usize; N],
    data: &[T],
) -> ort::Result<Tensor<T>> {
    Tensor::from_array((shape, data.to_vec()))
}

fn onnx(graph: &'static str) -> impl Fn(ort::Error) -> RunError {
    move |e: ort::Error| RunError::Onnx { graph, message: e.to_string() }
}

/// One stage through its IoBinding: `bind` binds the inputs, `output` is bound
/// to `to`, the session runs, the bound outputs are synchronized (so the stage's
/// device work is done before its clock stops), and the binding is cleared on
/// every path so it holds neither inputs nor outputs between batches. Returns
/// the output, which lives in `to`'s memory.
fn run_bound(
    graph: &mut Graph,
    io: &mut IoBinding,
    output: &str,
    to: &MemoryInfo<'_>,
    bind: impl FnOnce(&mut IoBinding) -> ort::Result<()>,
) -> Result<DynValue, RunError> {
    let name = graph.name;
    io.clear();
    let result = (|| {
        bind(&mut *io).map_err(onnx(name))?;
        io.bind_output_to_device(output, to).map_err(onnx(name))?;
        let mut outputs = graph.session.run_binding(&*io).map_err(onnx(name))?;
        io.synchronize_outputs().map_err(onnx(name))?;
        outputs.remove(output).ok_or_else(|| missing(name, output))
    })();
    io.clear();
    result
}

fn missing(graph: &'static str, name: &str) -> RunError {
    RunError::Onnx { graph, message: format!("produced no output named '{name}'") }
}

impl Scratch {
    /// Concatenates the batch along axis 0 into reused buffers.
    fn gather(&mut self, batch: &[&Prepared]) {
        let cameras = batch[0].images.len();
        self.images.resize_with(cameras, Vec::new);
        for (i, dst) in self.images.iter_mut().enumerate() {
            dst.clear();
            batch.iter().for_each(|p| dst.extend_from_slice(&p.images[i]));
        }
        self.tokens.clear();
        self.joints.clear();
        self.tactile.clear();
        for p in batch {
            self.tokens.extend_from_slice(&p.tokens);
            self.joints.extend_from_slice(&p.joints);
            self.tactile.extend_from_slice(&p.tactile);
        }
    }
}
