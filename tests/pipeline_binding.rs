//! The IoBinding path of the pipeline (intermediates bound to the execution
//! device between the four sessions) against the plain `Session::run` path, on
//! CPU with the `tiny` package, where the "device" is host memory: the two must
//! give the same chunks (within 1e-6) at batch 1 and 4, with distinct
//! observations in every row of a batch.

use std::sync::Arc;

use tacsushi_model::pipeline::{IoBindingMode, PipelineOptions};
use tacsushi_model::{ImageData, ModelPackage, ObservationRef, Pipeline, Prepared};
use tacsushi_tests::{package, runtime};

const TOL: f32 = 1e-6;

/// A small deterministic generator (splitmix64), so the test needs no extra crate.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[lo, hi)`.
    fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * ((self.next() >> 40) as f32 / (1u64 << 24) as f32)
    }
}

/// One observation per seed: its own instruction, joints within limits-ish
/// ranges, 1..=W tactile samples and random RGB8 images, preprocessed by the
/// package as the server does.
fn observation(pkg: &ModelPackage, seed: u64) -> Prepared {
    let m = pkg.manifest();
    let mut rng = Rng(seed);
    let instructions = ["shape the rice ball", "press gently", "roll the nigiri", "place the fish on top"];
    let instruction = instructions[seed as usize % instructions.len()];
    let joints: Vec<f32> = (0..m.robot.joint_names.len()).map(|_| rng.range(-0.2, 1.4)).collect();
    let channels = m.tactile.tips.len() * m.tactile.taxels_per_tip * m.tactile.axes;
    let samples = 1 + (seed as usize) % m.tactile.window;
    let tactile: Vec<Vec<f32>> = (0..samples).map(|_| (0..channels).map(|_| rng.range(-5.0, 5.0)).collect()).collect();
    let tactile: Vec<&[f32]> = tactile.iter().map(Vec::as_slice).collect();
    let pixels: Vec<Vec<u8>> =
        m.cameras.iter().map(|c| (0..c.height as usize * c.width as usize * 3).map(|_| (rng.next() >> 56) as u8).collect()).collect();
    let images: Vec<ImageData<'_>> =
        m.cameras.iter().zip(&pixels).map(|(c, data)| ImageData::Rgb8 { width: c.width, height: c.height, data }).collect();
    pkg.prepare(ObservationRef { instruction: instruction.into(), joints: &joints, tactile: &tactile, images: &images })
        .unwrap_or_else(|e| panic!("prepare: {e}"))
}

fn pipeline(pkg: &Arc<ModelPackage>, io_binding: IoBindingMode) -> Pipeline {
    Pipeline::load_with(pkg.clone(), &runtime(), PipelineOptions { io_binding, ..Default::default() })
        .unwrap_or_else(|e| panic!("load: {e}"))
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "lengths differ");
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max)
}

#[test]
fn binding_path_equals_plain_path_at_batch_1_and_4() {
    let pkg = package("tiny");
    let m = pkg.manifest();
    let chunk = m.chunk.horizon * m.chunk.action_dim;
    let mut plain = pipeline(&pkg, IoBindingMode::Never);
    let mut bound = pipeline(&pkg, IoBindingMode::Always);
    assert!(!plain.uses_io_binding(), "Never must take the plain path");
    assert!(bound.uses_io_binding(), "Always must take the IoBinding path, on CPU too");

    let observations: Vec<Prepared> = (0..8).map(|i| observation(&pkg, 1000 + i)).collect();
    // Alternate batch sizes on the same pipelines: a binding must not keep a
    // buffer of the previous batch's shape.
    for (round, size) in [1usize, 4, 1, 4, 4, 1].into_iter().enumerate() {
        let start = (round * 3) % (observations.len() - size + 1);
        let batch: Vec<&Prepared> = observations[start..start + size].iter().collect();
        let a = plain.run(&batch).unwrap_or_else(|e| panic!("plain run: {e}"));
        let b = bound.run(&batch).unwrap_or_else(|e| panic!("bound run: {e}"));
        assert_eq!(a.actions.len(), size * chunk, "round {round}: plain output length");
        assert!(a.actions.iter().all(|v| v.is_finite()), "round {round}: non-finite plain output");
        let d = max_abs_diff(&a.actions, &b.actions);
        assert!(d <= TOL, "round {round}, batch {size}: max abs difference {d} > {TOL}");
        assert!(b.times.backbone > std::time::Duration::ZERO && b.times.head > std::time::Duration::ZERO);

        // Each row of a batch is that observation's own chunk.
        for (row, p) in batch.iter().enumerate() {
            let single = bound.run(&[*p]).unwrap_or_else(|e| panic!("bound single run: {e}"));
            let d = max_abs_diff(&single.actions, &b.actions[row * chunk..(row + 1) * chunk]);
            assert!(d <= 1e-5, "round {round}, row {row}: batched vs single differ by {d}");
        }
    }
    // Rows are distinct, so the comparison above is not between constant outputs.
    let batch: Vec<&Prepared> = observations[..4].iter().collect();
    let out = bound.run(&batch).unwrap_or_else(|e| panic!("bound run: {e}"));
    assert!(max_abs_diff(&out.actions[..chunk], &out.actions[chunk..2 * chunk]) > 1e-4, "observations gave equal chunks");
}

#[test]
fn binding_path_equals_plain_path_with_concat_fusion() {
    let pkg = package("tiny-concat");
    let mut plain = pipeline(&pkg, IoBindingMode::Never);
    let mut bound = pipeline(&pkg, IoBindingMode::Always);
    let observations: Vec<Prepared> = (0..4).map(|i| observation(&pkg, 2000 + i)).collect();
    for size in [1usize, 4] {
        let batch: Vec<&Prepared> = observations[..size].iter().collect();
        let a = plain.run(&batch).unwrap_or_else(|e| panic!("plain run: {e}"));
        let b = bound.run(&batch).unwrap_or_else(|e| panic!("bound run: {e}"));
        let d = max_abs_diff(&a.actions, &b.actions);
        assert!(d <= TOL, "concat, batch {size}: max abs difference {d} > {TOL}");
    }
}

#[test]
fn auto_mode_keeps_the_plain_path_on_cpu_and_warm_up_works_on_both() {
    let pkg = package("tiny");
    let mut auto = pipeline(&pkg, IoBindingMode::Auto);
    assert!(!auto.uses_io_binding(), "Auto must take the plain path on CPU");
    auto.warm_up(&[1, 4]).unwrap_or_else(|e| panic!("warm-up plain: {e}"));
    let mut bound = pipeline(&pkg, IoBindingMode::Always);
    bound.warm_up(&[1, 4, 8]).unwrap_or_else(|e| panic!("warm-up bound: {e}"));
    assert!(bound.run(&[]).unwrap_or_else(|e| panic!("empty batch: {e}")).actions.is_empty());
}

#[test]
fn io_binding_modes_parse() {
    assert_eq!("auto".parse::<IoBindingMode>().ok(), Some(IoBindingMode::Auto));
    assert_eq!("ON".parse::<IoBindingMode>().ok(), Some(IoBindingMode::Always));
    assert_eq!("off".parse::<IoBindingMode>().ok(), Some(IoBindingMode::Never));
    assert!("sometimes".parse::<IoBindingMode>().is_err());
    assert!(IoBindingMode::Auto.enabled_for(tacsushi_model::Device::Cuda(0)));
    assert!(IoBindingMode::Auto.enabled_for(tacsushi_model::Device::TensorRt(1)));
    assert!(!IoBindingMode::Auto.enabled_for(tacsushi_model::Device::Cpu));
}
