"""Export a checkpoint into a model package (format version 1, `models/FORMAT.md`).

    python train/export.py out/runs/m6/checkpoint.pt -o out/packages/m6

Writes the four graphs (`torch.onnx.export`, opset 17, dynamic batch axis), the
manifest with the training's normalisation statistics, camera preprocessing, tactile
window and sample rate, and the tokenizer; prints the package's content hash (the one
the server reports as `ModelSpec.model_hash`). Then it checks the package:

* ONNX Runtime and torch agree within `--tolerance` (1e-5) per graph, at batch 1 and 3;
* `models/generator/check.py` passes on it (unless `--no-check`).

Exit 0 when the package is written and checked, 1 when a check fails, 2 on bad usage.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from . import spec as S
from .train import load_checkpoint

HAND_ACTUATORS = {
    "FFJ0": (0.0, 3.141592653589793), "FFJ3": (-0.261799, 1.570796), "FFJ4": (-0.349066, 0.349066),
    "MFJ0": (0.0, 3.141592653589793), "MFJ3": (-0.261799, 1.570796), "MFJ4": (-0.349066, 0.349066),
    "RFJ0": (0.0, 3.141592653589793), "RFJ3": (-0.261799, 1.570796), "RFJ4": (-0.349066, 0.349066),
    "THJ1": (-0.261799, 1.570796), "THJ2": (-0.698132, 0.698132), "THJ4": (0.0, 1.22173), "THJ5": (-1.047198, 1.047198),
}
"""Position limits (rad) of the Shadow Hand Lite's actuators, as the reference packages
declare them (docs/hand-model.md)."""

OPSET = 17
REPO = Path(__file__).resolve().parents[2]


def log(msg: str) -> None:
    print(f"[export] {msg}", file=sys.stderr, flush=True)


def content_hash(pkg: Path) -> str:
    """`ModelSpec.model_hash`: sha256 over every non-dot file, by relative path (FORMAT.md)."""
    files = []
    for root, dirs, names in os.walk(pkg, followlinks=True):
        dirs[:] = [d for d in dirs if not d.startswith(".")]
        for n in names:
            if not n.startswith("."):
                full = Path(root) / n
                files.append((full.relative_to(pkg).as_posix().encode(), full))
    h = hashlib.sha256()
    for rel, full in sorted(files):
        data = full.read_bytes()
        h.update(len(rel).to_bytes(8, "little") + rel + len(data).to_bytes(8, "little") + data)
    return h.hexdigest()


def toml_list(v) -> str:
    return "[" + ", ".join(repr(float(x)) if not isinstance(x, str) else json.dumps(x) for x in v) + "]"


def manifest(spec: S.PreprocessSpec, model_id: str, fusion: str, graphs: dict[str, str]) -> str:
    n = spec.norm
    lines = [
        "# Exported by train/export.py from a trained checkpoint (models/FORMAT.md, format version 1)",
        "format_version = 1",
        "",
        "[model]",
        f"id = {json.dumps(model_id)}",
        f'fusion = "{fusion}"',
        "",
        "[chunk]",
        f"horizon = {spec.horizon}",
        f"action_dim = {spec.action_dim}",
        f"step_period_s = {spec.step_period_s!r}",
        "default_exec_steps = 12",
        "",
        "[robot]",
        f"joint_names = {toml_list(spec.joint_names)}",
    ]
    for k, name in enumerate(spec.actuator_names):
        lo, hi = HAND_ACTUATORS[name]
        lines += ["", "[[robot.actuators]]", f'name = "{name}"', f"lower = {lo!r}", f"upper = {hi!r}"]
        if n.relative and n.relative[k]:
            lines.append(f"relative_to = {toml_list([spec.joint_names[j] for j in n.relative[k]])}")
    lines += [
        "",
        "[normalization]",
        f"joint_mean = {toml_list(n.joint_mean)}",
        f"joint_std = {toml_list(n.joint_std)}",
        f"action_mean = {toml_list(n.action_mean)}",
        f"action_std = {toml_list(n.action_std)}",
    ]
    for c in spec.cameras:
        lines += [
            "", "[[cameras]]", f'name = "{c.name}"', f"height = {c.height}", f"width = {c.width}", f'input = "{c.input}"',
            f"resize = [{c.resize[0]}, {c.resize[1]}]", f"mean = {toml_list(c.mean)}", f"std = {toml_list(c.std)}",
        ]
    t, tok = spec.tactile, spec.tokenizer
    lines += [
        "",
        "[tokenizer]",
        'file = "tokenizer.json"',
        f"max_tokens = {tok.max_tokens}",
        f"pad_id = {tok.pad_id}",
        f"max_instruction_bytes = {tok.max_instruction_bytes}",
        f"add_special_tokens = {str(tok.add_special_tokens).lower()}",
        f"truncate = {str(tok.truncate).lower()}",
        "",
        "[tactile]",
        'tips = ["ff", "mf", "rf", "th"]',
        f"taxels_per_tip = {S.TAXELS_PER_TIP}",
        f"axes = {S.TACTILE_AXES}",
        f"window = {t.window}",
        f"scale = {t.scale!r}",
    ]
    if t.baseline is not None:
        lines.append(f"baseline = {toml_list(t.baseline)}")
    if t.sample_rate_hz:
        lines.append(f"sample_rate_hz = {float(t.sample_rate_hz)!r}")
    lines += [
        "",
        "[graphs.backbone]",
        f'file = "{graphs["backbone"]}"',
        'tokens = "tokens"',
        'joints = "joints"',
        'output = "h_v"',
        "",
        "[graphs.tactile]",
        f'file = "{graphs["tactile"]}"',
        'input = "tactile_features"',
        'output = "h_tau"',
        "",
        "[graphs.fusion]",
        f'file = "{graphs["fusion"]}"',
        'visual = "h_v"',
        'tactile = "h_tau"',
        'output = "h_f"',
        "",
        "[graphs.head]",
        f'file = "{graphs["head"]}"',
        'input = "h_f"',
        'output = "actions"',
        "",
    ]
    return "\n".join(lines)


def example_inputs(model, spec: S.PreprocessSpec, batch: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    images = [torch.randn(batch, 3, *c.resize, generator=g) for c in spec.cameras]
    tokens = torch.randint(0, model.cfg.vocab_size, (batch, spec.tokenizer.max_tokens), generator=g)
    tokens[:, -3:] = spec.tokenizer.pad_id
    joints = torch.randn(batch, S.JOINTS, generator=g)
    tactile = torch.rand(batch, S.TACTILE_FEATURES, generator=g)
    return images, tokens, joints, tactile


def graph_parts(model, spec: S.PreprocessSpec):
    """(name, module, input names, output name, example-input builder) per graph."""
    cams = [c.input for c in spec.cameras]

    def backbone_in(b, s):
        images, tokens, joints, _ = example_inputs(model, spec, b, s)
        return (*images, tokens, joints)

    def tactile_in(b, s):
        return (example_inputs(model, spec, b, s)[3],)

    def fusion_in(b, s):
        g = torch.Generator().manual_seed(s)
        return (torch.randn(b, model.cfg.d_v, generator=g), torch.randn(b, model.cfg.d_tau, generator=g))

    def head_in(b, s):
        g = torch.Generator().manual_seed(s)
        return (torch.randn(b, model.cfg.d_f, generator=g),)

    return [
        ("backbone", model.backbone, [*cams, "tokens", "joints"], "h_v", backbone_in),
        ("tactile", model.tactile, ["tactile_features"], "h_tau", tactile_in),
        ("fusion", model.fusion, ["h_v", "h_tau"], "h_f", fusion_in),
        ("head", model.head, ["h_f"], "actions", head_in),
    ]


def static_output_dims(path: Path, output: str, shape) -> None:
    """Writes the output's non-batch sizes into the graph: the exporter leaves the sizes
    after a reshape symbolic, and the format requires every axis but the batch static."""
    import onnx

    g = onnx.load(str(path))
    for out in g.graph.output:
        if out.name == output:
            dims = out.type.tensor_type.shape.dim
            for axis, size in enumerate(shape):
                if axis > 0:
                    dims[axis].ClearField("dim_param")
                    dims[axis].dim_value = int(size)
    onnx.save(g, str(path))


def export(ckpt: Path, out: Path, tolerance: float, force: bool, run_check: bool) -> int:
    import onnxruntime as ort

    model, spec, ck = load_checkpoint(ckpt)
    if out.exists():
        if not force:
            log(f"{out} exists; pass --force to replace it")
            return 2
        shutil.rmtree(out)
    out.mkdir(parents=True)
    graphs = {}
    worst = 0.0
    for name, module, inputs, output, make in graph_parts(model, spec):
        path = out / f"{name}.onnx"
        with torch.no_grad():
            torch.onnx.export(
                module, make(1, 0), str(path), input_names=inputs, output_names=[output],
                dynamic_axes={n: {0: "batch"} for n in [*inputs, output]}, opset_version=OPSET, dynamo=False,
            )
        with torch.no_grad():
            shape = module(*make(1, 0)).shape
        static_output_dims(path, output, shape)
        graphs[name] = path.name
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        for batch, seed in ((1, 1), (3, 2)):
            args = make(batch, seed)
            with torch.no_grad():
                want = module(*args).numpy()
            got = sess.run(None, {n: a.numpy() for n, a in zip(inputs, args)})[0]
            diff = float(np.max(np.abs(got - want)))
            worst = max(worst, diff)
            if not diff <= tolerance:
                log(f"{name}: ONNX Runtime and torch differ by {diff:.3g} at batch {batch} (tolerance {tolerance:g})")
                return 1
        log(f"{name}.onnx: inputs {inputs} -> {output}; ORT vs torch within {tolerance:g}")
    shutil.copyfile(spec.tokenizer.file, out / "tokenizer.json")
    model_id = f"tacsushi-trained-{ck['variant']}"
    (out / "manifest.toml").write_text(manifest(spec, model_id, model.cfg.fusion, graphs))
    digest = content_hash(out)
    (out / ".export.json").write_text(json.dumps({
        "checkpoint": str(ckpt), "variant": ck["variant"], "steps": ck["steps"], "seed": ck["seed"],
        "dataset": ck["dataset"], "torch": torch.__version__, "onnxruntime": ort.__version__,
        "max_abs_diff": worst, "model_hash": digest,
    }, indent=2) + "\n")
    if run_check:
        check = REPO / "models" / "generator" / "check.py"
        rc = subprocess.run([sys.executable, str(check), str(out)], stdout=sys.stderr).returncode
        if rc != 0:
            log(f"models/generator/check.py refused {out} (exit {rc})")
            return 1
    print(json.dumps({"package": str(out), "model_id": model_id, "model_hash": digest, "max_abs_diff": worst}))
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="train/export.py",
        description="Export a tacsushi_train checkpoint into a model package the server loads (--model-dir).",
        epilog="Example: python train/export.py out/runs/m6/checkpoint.pt -o out/packages/m6 --force",
    )
    p.add_argument("checkpoint", type=Path)
    p.add_argument("-o", "--out", type=Path, required=True, help="package directory to write")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.add_argument("--tolerance", type=float, default=1e-5, help="largest |ORT - torch| per graph output (default 1e-5)")
    p.add_argument("--no-check", action="store_true", help="skip models/generator/check.py")
    args = p.parse_args(argv)
    return export(args.checkpoint, args.out, args.tolerance, args.force, not args.no_check)


if __name__ == "__main__":
    sys.exit(main())
