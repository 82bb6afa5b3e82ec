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

/// Loads the package, which must be refused before any graph is opened; returns the message.
fn manifest_refusal(dir: &Path) -> String {
    let err = ModelPackage::load(dir).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, PackageError::Invalid { .. }), "{msg}");
    msg
}

#[test]
fn a_backbone_input_named_twice_is_refused_naming_both_entries() {
    // A second camera fed into the first camera's tensor.
    let (_tmp, dir) = copy_package("tiny");
    let wrist = "[[cameras]]\nname = \"wrist\"\nheight = 96\nwidth = 128\ninput = \"image_workspace\"\nresize = [64, 64]\n\
                 mean = [0.485, 0.456, 0.406]\nstd = [0.229, 0.224, 0.225]\n\n[tokenizer]";
    edit_manifest(&dir, "[tokenizer]", wrist);
    let msg = manifest_refusal(&dir);
    assert!(msg.contains("manifest.toml") && msg.contains("[cameras]") && msg.contains("'image_workspace'"), "{msg}");
    assert!(msg.contains("cameras[0].input (camera 'workspace')") && msg.contains("cameras[1].input (camera 'wrist')"), "{msg}");

    // A camera fed into the token tensor.
    let (_tmp, dir) = copy_package("tiny");
    edit_manifest(&dir, "input = \"image_workspace\"", "input = \"tokens\"");
    let msg = manifest_refusal(&dir);
    assert!(msg.contains("manifest.toml") && msg.contains("'tokens'"), "{msg}");
    assert!(msg.contains("cameras[0].input (camera 'workspace')") && msg.contains("graphs.backbone.tokens"), "{msg}");

    // Tokens and joints in one tensor, and the two fusion inputs in one.
    for (from, to, first, second) in [
        ("joints = \"joints\"", "joints = \"tokens\"", "graphs.backbone.tokens", "graphs.backbone.joints"),
        ("tactile = \"h_tau\"", "tactile = \"h_v\"", "graphs.fusion.visual", "graphs.fusion.tactile"),
    ] {
        let (_tmp, dir) = copy_package("tiny");
        edit_manifest(&dir, from, to);
        let msg = manifest_refusal(&dir);
        assert!(msg.contains("manifest.toml") && msg.contains(first) && msg.contains(second), "{to}: {msg}");
    }
}

#[test]
fn files_outside_the_package_directory_are_refused() {
    for to in ["file = \"../tokenizer.json\"", "file = \"/tmp/tokenizer.json\"", "file = \".tokenizer.json\""] {
        let (_tmp, dir) = copy_package("tiny");
        edit_manifest(&dir, "file = \"tokenizer.json\"", to);
        let msg = manifest_refusal(&dir);
        assert!(
            msg.contains("manifest.toml") && msg.contains("[tokenizer]") && msg.contains("inside the package directory"),
            "{to}: {msg}"
        );
    }
}

#[test]
fn the_hash_covers_external_weights_but_not_dotfiles() {
    let reference = ModelPackage::load(package_dir("tiny")).unwrap();
    let (_tmp, dir) = copy_package("tiny");
    assert_eq!(ModelPackage::load(&dir).unwrap().hash(), reference.hash(), "a copy has the same hash");
    // What torch.onnx.export writes beside a model over 2 GB: external data, by relative location.
    let weights = dir.join("backbone.onnx.data");
    std::fs::write(&weights, [7u8; 4096]).unwrap();
    let with_weights = ModelPackage::load(&dir).unwrap().hash().to_owned();
    assert_ne!(with_weights, reference.hash());
    let mut bytes = std::fs::read(&weights).unwrap();
    bytes[1234] ^= 1;
    std::fs::write(&weights, &bytes).unwrap();
    assert_ne!(ModelPackage::load(&dir).unwrap().hash(), with_weights, "one byte of the external data");
    // In a subdirectory too.
    std::fs::create_dir(dir.join("weights")).unwrap();
    std::fs::rename(&weights, dir.join("weights/backbone.bin")).unwrap();
    let moved = ModelPackage::load(&dir).unwrap().hash().to_owned();
    assert_ne!(moved, reference.hash());
    std::fs::remove_dir_all(dir.join("weights")).unwrap();
    // Dotfiles such as the generator's record of its arguments are not part of the package.
    std::fs::write(dir.join(".generator-args"), "--size small\n").unwrap();
    std::fs::write(dir.join(".notes"), "anything").unwrap();
    assert_eq!(ModelPackage::load(&dir).unwrap().hash(), reference.hash());
}

#[test]
fn a_tactile_sample_rate_that_is_not_a_positive_number_is_refused() {
    for bad in ["0.0", "-30.0", "nan", "inf"] {
        let (_tmp, dir) = copy_package("tiny");
        edit_manifest(&dir, "sample_rate_hz = 30.0", &format!("sample_rate_hz = {bad}"));
        let msg = refusal(&dir);
        assert!(msg.contains("tactile") && msg.contains("sample_rate_hz must be a positive number"), "{bad}: {msg}");
    }
}

#[test]
fn relative_to_must_name_known_joints_once() {
    for (to, needle) in [
        ("name = \"FFJ0\"\nrelative_to = [\"FFJ9\"]", "relative_to names joint 'FFJ9'"),
        ("name = \"FFJ0\"\nrelative_to = [\"FFJ1\", \"FFJ1\"]", "lists joint 'FFJ1' twice"),
    ] {
        let (_tmp, dir) = copy_package("tiny");
        edit_manifest(&dir, "name = \"FFJ0\"", to);
        let msg = manifest_refusal(&dir);
        assert!(msg.contains("robot.actuators") && msg.contains("'FFJ0'") && msg.contains(needle), "{msg}");
    }
}

#[test]
fn relative_actions_are_offsets_from_the_observed_joints() {
    // FFJ0 (the coupled distal pair) relative to FFJ1 + FFJ2, FFJ3 to FFJ3; the rest absolute.
    let (_tmp, dir) = copy_package("tiny");
    edit_manifest(&dir, "name = \"FFJ0\"", "name = \"FFJ0\"\nrelative_to = [\"FFJ1\", \"FFJ2\"]");
    edit_manifest(&dir, "name = \"FFJ3\"", "name = \"FFJ3\"\nrelative_to = [\"FFJ3\"]");
    let pkg = ModelPackage::load(&dir).unwrap();
    assert!(pkg.has_relative_actions());
    let m = pkg.manifest();
    let n = &m.normalization;
    let pos = |name: &str| m.robot.joint_names.iter().position(|j| j == name).unwrap();
    // Two observations: raw joints FFJ1 = 0.3, FFJ2 = 0.2, FFJ3 = 0.7, then all zero.
    // FFJ0's reference is FFJ1 + FFJ2 = 0.5 and FFJ3's is 0.7: different, so swapped
    // references fail.
    let mut joints = vec![0.0f32; 2 * 16];
    for (b, raw) in [(0usize, [0.3f32, 0.2, 0.7]), (1, [0.0, 0.0, 0.0])] {
        for j in 0..16 {
            joints[b * 16 + j] = (0.0 - n.joint_mean[j]) / n.joint_std[j];
        }
        for (name, v) in ["FFJ1", "FFJ2", "FFJ3"].iter().zip(raw) {
            let j = pos(name);
            joints[b * 16 + j] = (v - n.joint_mean[j]) / n.joint_std[j];
        }
    }
    // A normalised output of 0.5 everywhere, so the std term is in every value.
    let mut a = vec![0.5f32; 2 * 16 * 13];
    pkg.denormalize_actions(&mut a, &joints).expect("two observations' joints");
    let absolute = |k: usize| 0.5 * n.action_std[k] + n.action_mean[k];
    for step in 0..16 {
        let first = &a[step * 13..(step + 1) * 13];
        let second = &a[(16 + step) * 13..(16 + step + 1) * 13];
        assert!((first[0] - (absolute(0) + 0.5)).abs() < 1e-5, "FFJ0 {}", first[0]);
        assert!((first[1] - (absolute(1) + 0.7)).abs() < 1e-5, "FFJ3 {}", first[1]);
        assert!((first[2] - absolute(2)).abs() < 1e-6, "FFJ4 is absolute");
        assert!((second[0] - absolute(0)).abs() < 1e-5 && (second[1] - absolute(1)).abs() < 1e-5);
    }
    // One observation's joints for two chunks: refused, never served as absolute.
    let mut a = vec![0.5f32; 2 * 16 * 13];
    let err = pkg.denormalize_actions(&mut a, &joints[..16]).expect_err("short joints");
    assert_eq!(err.field, "joint_positions", "{err}");
    assert!(err.to_string().contains("16 joint positions for each of the 2 chunk(s), got 16"), "{err}");
}
