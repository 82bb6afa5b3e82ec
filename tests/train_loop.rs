//! The trained-policy loop, small (`scripts/train-loop.sh --smoke`): scripted
//! demonstrations on the sim task, judged; the dataset; a few hundred steps
//! of the M6-like model in PyTorch; export into a package (ONNX Runtime
//! against torch per graph, `models/generator/check.py`); train/serve parity
//! on at least 200 recorded frames over Predict and a Session replayed at the
//! recorded rate, with six perturbed preprocessing steps that must each be
//! caught; and three judged closed-loop rollouts per condition through the
//! server and the executor, scored by `tacsushi-eval`.
//!
//! Nothing here depends on how well the model learned in 200 steps: the
//! success figures are the full loop's (`scripts/train-loop.sh`), measured,
//! not asserted. Needs `.venv-train` (PyTorch): `make test` creates it.

use std::path::PathBuf;
use std::process::Command;

use serde_json::Value;
use tacsushi_tests::{debug_bin, package_debug_bin, train_python, workspace};

fn json(path: PathBuf) -> Value {
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(text.trim()).unwrap_or_else(|e| panic!("{}: not JSON ({e}): {text}", path.display()))
}

#[test]
fn demonstrations_train_export_serve_at_parity_and_roll_out_judged() {
    train_python();
    // The debug binaries, built once (the script uses a directory of them), the
    // trainer's image decoder among them.
    let mut bins: Vec<PathBuf> =
        ["tacsushi-server", "tacsushi-executor", "tacsushi-dataset", "tacsushi-eval"].into_iter().map(debug_bin).collect();
    bins.push(package_debug_bin("tacsushi-dataset", "tacsushi-image-decode"));
    let bin_dir = bins[0].parent().unwrap().to_path_buf();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("loop");
    let run = Command::new("bash")
        .arg(workspace().join("scripts/train-loop.sh"))
        .arg("--smoke")
        .arg("--out")
        .arg(&out)
        .env("TACSUSHI_LOOP_NO_SETUP", "1")
        .env("TACSUSHI_LOOP_BIN", &bin_dir)
        // One torch thread: the rest of the suite runs beside it.
        .env("TACSUSHI_TRAIN_THREADS", "1")
        .current_dir(workspace())
        .output()
        .expect("cannot run scripts/train-loop.sh");
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "scripts/train-loop.sh --smoke failed ({}):\n{stderr}", run.status);

    let demos = json(out.join("demos.json"));
    assert_eq!(demos["episodes"], 8, "{demos}");
    assert_eq!(demos["successes"].as_u64().unwrap() + demos["failures"].as_u64().unwrap(), 8, "every demonstration judged");

    let train = json(out.join("runs-m6.json"));
    assert_eq!(train["steps"], 200);
    assert!(out.join("runs/m6/loss.png").is_file());

    let export = json(out.join("export-m6.json"));
    assert!(export["max_abs_diff"].as_f64().unwrap() <= 1e-5, "ORT vs torch per graph: {export}");

    let p = json(out.join("parity.json"));
    assert!(p["frames"].as_u64().unwrap() >= 200, "{p}");
    assert_eq!(p["model_hash"], export["model_hash"], "the server reports the hash export computed");
    for key in ["predict_max_abs_diff", "session_max_abs_diff"] {
        assert!(p[key].as_f64().unwrap() <= 1e-4, "{key}: {p}");
    }
    // With the image sent raw, only float rounding is left between the two sides.
    assert!(p["predict_rgb8_max_abs_diff"].as_f64().unwrap() <= 1e-5, "{p}");
    let perturbations = p["perturbations"].as_object().unwrap();
    assert_eq!(perturbations.len(), 6, "{p}");
    for (name, r) in perturbations {
        assert_eq!(r["caught"], true, "perturbing {name} must break parity: {r}");
        assert!(r["max_abs_diff"].as_f64().unwrap() > 1e-4);
    }

    let eval = json(out.join("eval/summary.json"));
    for condition in ["scripted", "random", "M6"] {
        let cell = &eval["conditions"][condition]["ID"];
        assert_eq!(cell["n"], 3, "{condition}: three judged rollouts: {eval}");
        if condition != "scripted" {
            // Every failed rollout has a criterion graded below 3 (quality is the worst grade).
            let failures = 3 - cell["successes"].as_u64().unwrap();
            let counts: Vec<u64> = cell["failed_criteria"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).collect();
            assert!(counts.iter().all(|&c| c <= failures), "{condition}: {cell}");
            assert_eq!(counts.iter().max().copied().unwrap_or(0).min(1), failures.min(1), "{condition}: {cell}");
        }
    }
    assert!(out.join("eval/eval.png").is_file());
    let table = std::fs::read_to_string(out.join("eval.txt")).unwrap();
    assert!(table.contains("Wilson"), "tacsushi-eval's table: {table}");
}
