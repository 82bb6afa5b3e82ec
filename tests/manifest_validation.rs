//! A package that does not match its graphs is refused, naming the file and
//! tensor at fault. Each case copies the `tiny` package and breaks one thing.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use tacsushi_model::{LoadError, ModelPackage, PackageError, Pipeline};
use tacsushi_tests::{package_dir, runtime};

fn copy_package(name: &str) -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let dst = tmp.path().join(name);
    std::fs::create_dir(&dst).unwrap();
    for entry in std::fs::read_dir(package_dir(name)).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), dst.join(entry.file_name())).unwrap();
    }
    (tmp, dst)
}

fn edit_manifest(dir: &Path, from: &str, to: &str) {
    let path = dir.join("manifest.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(text.contains(from), "manifest has no '{from}'");
    std::fs::write(&path, text.replacen(from, to, 1)).unwrap();
}

/// Loads the package and its graphs; returns the error message.
fn refusal(dir: &Path) -> String {
    let err = match ModelPackage::load(dir) {
        Err(e) => LoadError::Package(e),
        Ok(pkg) => match Pipeline::load(Arc::new(pkg), &runtime()) {
            Err(e) => e,
            Ok(_) => panic!("package in {} was accepted", dir.display()),
        },
    };
    err.to_string()
}

#[test]
fn the_reference_package_is_accepted() {
    let pkg = Arc::new(ModelPackage::load(package_dir("tiny")).unwrap());
    let pipeline = Pipeline::load(pkg, &runtime()).unwrap();
    let w = pipeline.widths();
    assert_eq!(w.visual, w.fused, "gate keeps the visual width");
}

#[test]
fn missing_graph_file_is_named() {
    let (_tmp, dir) = copy_package("tiny");
    std::fs::remove_file(dir.join("head.onnx")).unwrap();
    let msg = refusal(&dir);
    assert!(msg.contains("head.onnx"), "{msg}");
}

#[test]
fn missing_manifest_is_named() {
    let (_tmp, dir) = copy_package("tiny");
    std::fs::remove_file(dir.join("manifest.toml")).unwrap();
    let msg = refusal(&dir);
    assert!(msg.contains("manifest.toml") && msg.contains("cannot read"), "{msg}");
}

#[test]
fn renamed_output_tensor_is_named_with_its_graph() {
    let (_tmp, dir) = copy_package("tiny");
    edit_manifest(&dir, "output = \"h_v\"", "output = \"h_visual\"");
    let msg = refusal(&dir);
    assert!(msg.contains("backbone.onnx") && msg.contains("'h_visual'") && msg.contains("h_v"), "{msg}");
}

#[test]
fn renamed_input_tensor_is_named_with_its_graph() {
    let (_tmp, dir) = copy_package("tiny");
    edit_manifest(&dir, "input = \"tactile_features\"", "input = \"touch\"");
    let msg = refusal(&dir);
    assert!(msg.contains("tactile.onnx") && msg.contains("touch"), "{msg}");
}

#[test]
fn wrong_image_shape_is_named() {
    let (_tmp, dir) = copy_package("tiny");
    edit_manifest(&dir, "resize = [64, 64]", "resize = [48, 64]");
    let msg = refusal(&dir);
    assert!(msg.contains("backbone.onnx") && msg.contains("image_workspace") && msg.contains("expected [batch, 3, 48, 64]"), "{msg}");
}

#[test]
fn wrong_token_length_is_named() {
    let (_tmp, dir) = copy_package("tiny");
    edit_manifest(&dir, "max_tokens = 16", "max_tokens = 12");
    let msg = refusal(&dir);
    assert!(msg.contains("'tokens'") && msg.contains("expected [batch, 12]"), "{msg}");
}

#[test]
fn fusion_kind_that_does_not_match_the_graphs_is_refused() {
    let (_tmp, dir) = copy_package("tiny");
    edit_manifest(&dir, "fusion = \"gate\"", "fusion = \"concat\"");
    let msg = refusal(&dir);
    assert!(msg.contains("fusion.onnx") && msg.contains("concat"), "{msg}");
}

#[test]
fn static_batch_axis_is_refused() {
    let msg = refusal(&package_dir("tiny-static-batch"));
    assert!(msg.contains("static batch axis") && msg.contains("dynamic_axes"), "{msg}");
    assert!(msg.contains("backbone.onnx"), "{msg}");
}

#[test]
fn manifest_values_are_checked_before_any_graph_is_opened() {
    let cases: &[(&str, &str, &str)] = &[
        ("format_version = 1", "format_version = 2", "format_version"),
        ("default_exec_steps = 12", "default_exec_steps = 17", "default_exec_steps"),
        ("horizon = 16", "horizon = 0", "horizon"),
        ("fusion = \"gate\"", "fusion = \"sum\"", "fusion"),
        ("id = \"tacsushi-reference-tiny\"", "id = \"\"", "id is empty"),
    ];
    for (from, to, needle) in cases {
        let (_tmp, dir) = copy_package("tiny");
        edit_manifest(&dir, from, to);
        let err = ModelPackage::load(&dir).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, PackageError::Manifest { .. } | PackageError::Invalid { .. }), "{msg}");
        assert!(msg.contains("manifest.toml") && msg.contains(needle), "{to}: {msg}");
    }
    // A non-positive std would divide by zero at run time.
    let (_tmp, dir) = copy_package("tiny");
    let path = dir.join("manifest.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    let start = text.find("action_std = [").unwrap() + "action_std = [".len();
    let mut broken = text.clone();
    broken.insert_str(start, "0.0, ");
    std::fs::write(&path, broken).unwrap();
    let msg = ModelPackage::load(&dir).unwrap_err().to_string();
    assert!(msg.contains("action_std"), "{msg}");
}

#[test]
fn broken_tokenizer_is_named() {
    let (_tmp, dir) = copy_package("tiny");
    std::fs::write(dir.join("tokenizer.json"), "{\"not\": \"a tokenizer\"}").unwrap();
    let msg = ModelPackage::load(&dir).unwrap_err().to_string();
    assert!(msg.contains("tokenizer.json"), "{msg}");
}
