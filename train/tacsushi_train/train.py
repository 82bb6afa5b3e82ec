"""Train a TacSushi policy on a dataset `tacsushi-dataset` wrote.

    python -m tacsushi_train.train --dataset out/dataset --config train/configs/m6.toml --out out/runs/m6

Writes `OUT/checkpoint.pt` (weights, model config and the whole preprocessing
specification, which `export.py` turns into a package), `OUT/loss.csv` and
`OUT/loss.png`. Fixed seeds, CPU; the same arguments give the same weights.

The loss is the paper's Eq. (5) and (7):

    L = m_t L_action + L_aux
    L_aux = l_value (v - y_value)^2 + l_risk (r - y_risk)^2
            + l_tac / 138 ||b - b_tac||^2 + l_cons (r - b[136])^2

with L_action the mean squared error over the normalised 16 x 13 chunk (the paper does
not publish its form), m_t = 0 on failed episodes (their consequence terms stay), and
the lambdas from the config's `[loss]`; `consequence = false` (M3, M5) drops L_aux and
the decoder. Future RGB is not predicted (lambda_vis = 0).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import torch

from . import spec as S
from .data import Dataset, Frames, load_frames, normalisation_from_stats
from .model import ModelConfig, Policy

CHECKPOINT_SCHEMA = "tacsushi-checkpoint/1"


def log(msg: str) -> None:
    print(f"[train] {msg}", file=sys.stderr, flush=True)


def load_config(path: Path) -> dict:
    try:
        cfg = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise SystemExit(f"--config {path}: no such file (the variants are in train/configs/)")
    except tomllib.TOMLDecodeError as e:
        raise SystemExit(f"--config {path}: {e}")
    for section in ("model", "loss", "optim", "inputs"):
        if section not in cfg:
            raise SystemExit(f"--config {path}: missing [{section}] (see train/configs/m6.toml)")
    if cfg["model"].get("fusion") not in ("gate", "concat"):
        raise SystemExit(f"--config {path}: [model] fusion must be \"gate\" or \"concat\"")
    return cfg


def build_spec(cfg: dict, ds: Dataset, tokenizer: Path) -> S.PreprocessSpec:
    """The preprocessing the model is trained with, and exported with."""
    inp = cfg["inputs"]
    cams = []
    for name in ds.cameras:
        h, w = ds.camera_size(name)
        cams.append(S.CameraSpec(name, h, w, f"image_{name}", tuple(inp["resize"]), tuple(inp["mean"]), tuple(inp["std"])))
    rate = float(inp.get("tactile_sample_rate_hz", ds.fps))
    joints = tuple(ds.info["features"]["observation.state"]["names"])
    actuators = tuple(ds.info["features"]["action"]["names"])
    actions = inp.get("actions", "absolute")
    if actions not in ("absolute", "relative"):
        raise SystemExit(f'[inputs] actions must be "absolute" or "relative", got {actions!r}')
    relative = S.relative_reference(actuators, joints) if actions == "relative" else ()
    return S.PreprocessSpec(
        cameras=tuple(cams),
        tactile=S.TactileSpec(int(inp["tactile_window"]), float(inp["tactile_scale"]), rate),
        tokenizer=S.TokenizerSpec(Path(tokenizer), int(inp["max_tokens"]), int(inp.get("pad_id", 0)), 512),
        norm=normalisation_from_stats(ds.stats, float(inp["std_floor"]), relative, ds),
        joint_names=joints,
        actuator_names=actuators,
    )


def losses(model: Policy, batch: dict, lam: dict, consequence: bool) -> dict[str, torch.Tensor]:
    images = [batch["images"][c] for c in model.cfg.cameras]
    h_f = model.fused(images, batch["tokens"], batch["joints"], batch["tactile"])
    pred = model.head(h_f)
    per_example = ((pred - batch["chunk"]) ** 2).mean(dim=(1, 2))
    m = batch["m"]
    out = {"action": (m * per_example).sum() / m.sum().clamp(min=1.0)}
    total = out["action"]
    if consequence:
        e_a = model.action_encoder(batch["chunk"], batch["joints"])
        v, r, b = model.decoder(h_f, e_a)
        out["value"] = ((v - batch["y_value"]) ** 2).mean()
        out["risk"] = ((r - batch["y_risk"]) ** 2).mean()
        out["tac"] = ((b - batch["b_tac"]) ** 2).sum(-1).mean() / b.shape[-1]
        out["cons"] = ((r - b[:, 136]) ** 2).mean()
        total = total + lam["lambda_value"] * out["value"] + lam["lambda_risk"] * out["risk"]
        total = total + lam["lambda_tac"] * out["tac"] + lam["lambda_cons"] * out["cons"]
    out["total"] = total
    return out


def take(frames: Frames, idx: torch.Tensor) -> dict:
    return {
        "images": {k: v[idx] for k, v in frames.images.items()},
        "tokens": frames.tokens[idx],
        "joints": frames.joints[idx],
        "tactile": frames.tactile[idx],
        "chunk": frames.chunk[idx],
        "m": frames.m[idx],
        "y_value": frames.y_value[idx],
        "y_risk": frames.y_risk[idx],
        "b_tac": frames.b_tac[idx],
    }


def vocab_size(tokenizer: Path) -> int:
    from tokenizers import Tokenizer

    return Tokenizer.from_file(str(tokenizer)).get_vocab_size(with_added_tokens=True)


def spec_to_json(spec: S.PreprocessSpec) -> dict:
    d = dataclasses.asdict(spec)
    d["tokenizer"]["file"] = str(spec.tokenizer.file)
    d["norm"] = {k: [list(r) for r in v] if k == "relative" else np.asarray(v).tolist() for k, v in d["norm"].items()}
    return d


def spec_from_json(d: dict) -> S.PreprocessSpec:
    return S.PreprocessSpec(
        cameras=tuple(S.CameraSpec(**{**c, "resize": tuple(c["resize"]), "mean": tuple(c["mean"]), "std": tuple(c["std"])}) for c in d["cameras"]),
        tactile=S.TactileSpec(**{**d["tactile"], "baseline": None if d["tactile"]["baseline"] is None else tuple(d["tactile"]["baseline"])}),
        tokenizer=S.TokenizerSpec(**{**d["tokenizer"], "file": Path(d["tokenizer"]["file"])}),
        norm=S.Normalisation(**{k: np.asarray(v, np.float32) for k, v in d["norm"].items() if k != "relative"},
                             relative=tuple(tuple(int(j) for j in r) for r in d["norm"].get("relative", ()))),
        horizon=d["horizon"],
        action_dim=d["action_dim"],
        step_period_s=d["step_period_s"],
        joint_names=tuple(d["joint_names"]),
        actuator_names=tuple(d["actuator_names"]),
    )


def load_checkpoint(path: Path) -> tuple[Policy, S.PreprocessSpec, dict]:
    """The model (eval mode), its preprocessing and the stored metadata."""
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise SystemExit(f"{path}: no such checkpoint (python -m tacsushi_train.train writes OUT/checkpoint.pt)")
    if ck.get("schema") != CHECKPOINT_SCHEMA:
        raise SystemExit(f"{path}: not a {CHECKPOINT_SCHEMA} checkpoint")
    mc = ck["model_config"]
    model = Policy(ModelConfig(**{**mc, "cameras": tuple(mc["cameras"])}))
    model.load_state_dict(ck["state_dict"])
    model.eval()
    spec = spec_from_json(ck["spec"])
    # The tokenizer travels inside the checkpoint.
    tok = Path(path).with_name("tokenizer.json")
    if not tok.exists() or tok.read_text() != ck["tokenizer_json"]:
        tok.write_text(ck["tokenizer_json"])
    spec = dataclasses.replace(spec, tokenizer=dataclasses.replace(spec.tokenizer, file=tok))
    return model, spec, ck


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m tacsushi_train.train",
        description="Train a TacSushi policy (the paper's loss, small scale, CPU) on a tacsushi-dataset directory.",
        epilog="Example: python -m tacsushi_train.train --dataset out/dataset --config train/configs/m6.toml --out out/runs/m6",
    )
    p.add_argument("--dataset", required=True, type=Path, help="a directory tacsushi-dataset wrote")
    p.add_argument("--config", required=True, type=Path, help="variant config: train/configs/{m3,m5,m6}.toml")
    p.add_argument("--out", required=True, type=Path, help="run directory: checkpoint.pt, loss.csv, loss.png")
    p.add_argument("--tokenizer", type=Path, default=Path("models/generated/tiny/tokenizer.json"),
                   help="Hugging Face tokenizers file (default: the reference packages'; make test installs it)")
    p.add_argument("--steps", type=int, help="override [optim] steps")
    p.add_argument("--seed", type=int, help="override [optim] seed")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    args = p.parse_args(argv)

    cfg = load_config(args.config)
    opt_cfg, lam = cfg["optim"], cfg["loss"]
    steps = args.steps if args.steps is not None else int(opt_cfg["steps"])
    seed = args.seed if args.seed is not None else int(opt_cfg["seed"])
    if steps < 1:
        raise SystemExit("--steps must be at least 1")
    if not args.tokenizer.is_file():
        raise SystemExit(f"--tokenizer {args.tokenizer}: no such file (make test or scripts/setup.sh installs the reference one)")
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(seed)
    np.random.seed(seed)
    torch.use_deterministic_algorithms(True)

    t0 = time.monotonic()
    ds = Dataset(args.dataset)
    spec = build_spec(cfg, ds, args.tokenizer)
    tokenizer = S.InstructionTokens(spec.tokenizer)
    frames = load_frames(ds, spec, tokenizer, progress=log)
    n_ep = len(np.unique(frames.episode))
    ok = int(sum(frames.m[frames.episode == e][0] > 0 for e in np.unique(frames.episode)))
    log(f"{len(frames)} frames, {n_ep} episodes ({ok} successful), loaded in {time.monotonic() - t0:.1f} s")

    mcfg = ModelConfig(fusion=cfg["model"]["fusion"], vocab_size=vocab_size(args.tokenizer), pad_id=spec.tokenizer.pad_id,
                       cameras=tuple(c.name for c in spec.cameras))
    model = Policy(mcfg)
    consequence = bool(lam.get("consequence", False))
    params = [p for name, p in model.named_parameters() if consequence or not name.startswith(("action_encoder.", "decoder."))]
    opt = torch.optim.AdamW(params, lr=float(opt_cfg["lr"]), weight_decay=float(opt_cfg["weight_decay"]))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps)
    gen = torch.Generator().manual_seed(seed)
    batch = int(opt_cfg["batch"])
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    model.train()
    for step in range(1, steps + 1):
        idx = torch.randint(0, len(frames), (batch,), generator=gen)
        out = losses(model, take(frames, idx), lam, consequence)
        opt.zero_grad(set_to_none=True)
        out["total"].backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sched.step()
        rows.append({"step": step, **{k: float(v.detach()) for k, v in out.items()}})
        if step % max(1, steps // 20) == 0 or step == steps:
            log(f"step {step}/{steps}: " + ", ".join(f"{k} {float(v):.4f}" for k, v in out.items()))
    model.eval()

    ck = {
        "schema": CHECKPOINT_SCHEMA,
        "model_config": dataclasses.asdict(mcfg),
        "state_dict": model.state_dict(),
        "spec": spec_to_json(spec),
        "tokenizer_json": args.tokenizer.read_text(),
        "train_config": cfg,
        "variant": args.config.stem,
        "steps": steps,
        "seed": seed,
        "dataset": str(args.dataset),
        "frames": len(frames),
        "episodes": n_ep,
    }
    torch.save(ck, args.out / "checkpoint.pt")
    with open(args.out / "loss.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[-1].keys()))
        w.writeheader()
        w.writerows(rows)
    plot_loss(rows, args.out / "loss.png", f"{args.config.stem}: {n_ep} episodes, {len(frames)} frames")
    summary = {"checkpoint": str(args.out / "checkpoint.pt"), "steps": steps, "seconds": round(time.monotonic() - t0, 1),
               "final": {k: v for k, v in rows[-1].items() if k != "step"}}
    print(json.dumps(summary))
    return 0


def plot_loss(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    steps = [r["step"] for r in rows]
    k = max(1, len(rows) // 50)
    for key in [k_ for k_ in rows[0] if k_ != "step"]:
        v = np.convolve([r[key] for r in rows], np.ones(k) / k, mode="valid")
        ax.plot(steps[k - 1:], v, label=key)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss (moving mean)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
