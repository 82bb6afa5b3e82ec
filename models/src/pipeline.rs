//! The in-process policy: backbone and tactile encoder, fusion, head,
//! un-normalisation, on a batch of prepared observations.
//!
//! A [`Pipeline`] owns its four sessions (`Session::run` needs `&mut self`), so it
//! is used from one thread at a time with no lock; the server puts each one
//! behind an owner thread ([`crate::worker`]).

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use ort::session::{Session, SessionInputValue};
use ort::value::TensorRef;

use crate::error::{LoadError, PackageError, RunError};
use crate::graphs::{self, Expect};
use crate::manifest::Fusion;
use crate::package::{ModelPackage, Prepared};
use crate::runtime::Runtime;

/// Time spent in each graph for one batch.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimes {
    pub backbone: Duration,
    pub tactile: Duration,
    pub fusion: Duration,
    pub head: Duration,
}

/// Result of one batch: `batch * horizon * action_dim` un-normalised targets, row-major.
#[derive(Debug, Clone)]
pub struct BatchOutput {
    pub actions: Vec<f32>,
    pub times: StageTimes,
}

/// Feature widths read from the graphs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Widths {
    pub visual: usize,
    pub tactile: usize,
    pub fused: usize,
}

struct Graph {
    name: &'static str,
    path: PathBuf,
    session: Session,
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
}

#[derive(Default)]
struct Scratch {
    images: Vec<Vec<f32>>,
    tokens: Vec<i64>,
    joints: Vec<f32>,
    tactile: Vec<f32>,
}

impl Pipeline {
    /// Opens and checks the four graphs of `package`.
    pub fn load(package: Arc<ModelPackage>, runtime: &Runtime) -> Result<Self, LoadError> {
        let m = package.manifest();
        let g = &m.graphs;
        let open = |name: &'static str, file: &str| -> Result<Graph, LoadError> {
            let path = package.file(file);
            if !path.is_file() {
                return Err(PackageError::Io {
                    path: path.clone(),
                    source: std::io::Error::new(std::io::ErrorKind::NotFound, "graph file is missing"),
                }
                .into());
            }
            let session = runtime
                .session_builder()?
                .commit_from_file(&path)
                .map_err(|e| PackageError::Graph { path: path.clone(), message: e.to_string() })?;
            Ok(Graph { name, path, session })
        };
        let backbone = open("backbone", &g.backbone.file)?;
        let tactile = open("tactile", &g.tactile.file)?;
        let fusion = open("fusion", &g.fusion.file)?;
        let head = open("head", &g.head.file)?;

        let mut bb_inputs: Vec<Expect<'_>> = m
            .cameras
            .iter()
            .map(|c| Expect::f32(&c.input, &[Some(3), Some(c.resize[0] as i64), Some(c.resize[1] as i64)]))
            .collect();
        bb_inputs.push(Expect::i64(&g.backbone.tokens, &[Some(m.tokenizer.max_tokens as i64)]));
        bb_inputs.push(Expect::f32(&g.backbone.joints, &[Some(m.robot.joint_names.len() as i64)]));
        let d_v = graphs::check(&backbone.path, &backbone.session, &bb_inputs, &[Expect::f32(&g.backbone.output, &[None])])?
            [0][0];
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
                message: format!(
                    "{message} (fusion = \"{}\" with h_v width {d_v}, h_tau width {d_tau})",
                    m.model.fusion.as_str()
                ),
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
        Ok(Self { package, backbone, tactile, fusion, head, widths, scratch: Scratch::default() })
    }

    /// The package this pipeline runs.
    pub fn package(&self) -> &Arc<ModelPackage> {
        &self.package
    }

    /// Feature widths h_v, h_tau, h_f.
    pub fn widths(&self) -> Widths {
        self.widths
    }

    /// Runs every graph once per batch size in `sizes` on neutral inputs, so the
    /// first real request does not pay for lazy initialisation.
    pub fn warm_up(&mut self, sizes: &[usize]) -> Result<(), RunError> {
        let zero = self.package.empty_prepared();
        for &n in sizes {
            let batch: Vec<&Prepared> = std::iter::repeat_n(&zero, n.max(1)).collect();
            self.run(&batch)?;
        }
        Ok(())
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
        let src: (&[Vec<f32>], &[i64], &[f32], &[f32]) = match single {
            Some(p) => (&p.images, &p.tokens, &p.joints, &p.tactile),
            None => (&self.scratch.images, &self.scratch.tokens, &self.scratch.joints, &self.scratch.tactile),
        };
        let onnx = |graph: &'static str| move |e: ort::Error| RunError::Onnx { graph, message: e.to_string() };

        let t = Instant::now();
        let mut inputs: Vec<(std::borrow::Cow<'_, str>, SessionInputValue<'_>)> = Vec::with_capacity(m.cameras.len() + 2);
        for (cam, (pre, data)) in m.cameras.iter().zip(self.package.cameras().iter().zip(src.0)) {
            let [c, h, w] = pre.output_shape();
            let v = TensorRef::from_array_view(([b, c, h, w], data.as_slice())).map_err(onnx("backbone"))?;
            inputs.push((cam.input.as_str().into(), v.into()));
        }
        let tokens = TensorRef::from_array_view(([b, src.1.len() / b], src.1)).map_err(onnx("backbone"))?;
        inputs.push((g.backbone.tokens.as_str().into(), tokens.into()));
        let joints = TensorRef::from_array_view(([b, src.2.len() / b], src.2)).map_err(onnx("backbone"))?;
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
        let feats = TensorRef::from_array_view(([b, src.3.len() / b], src.3)).map_err(onnx("tactile"))?;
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
        let actions = outputs.get(&g.head.output).ok_or_else(|| missing(self.head.name, &g.head.output))?;
        let (_, data) = actions.try_extract_tensor::<f32>().map_err(onnx(self.head.name))?;
        let want = b * m.chunk.horizon * m.chunk.action_dim;
        if data.len() != want {
            return Err(RunError::Onnx {
                graph: self.head.name,
                message: format!("returned {} values for a batch of {b}, expected {want}", data.len()),
            });
        }
        let mut actions = data.to_vec();
        drop(outputs);
        self.package.denormalize_actions(&mut actions);
        times.head = t.elapsed();
        Ok(BatchOutput { actions, times })
    }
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
