"""Train/serve parity: the chunk the server returns for a recorded frame equals the
torch model's output on the dataset row.

    python -m tacsushi_train.parity --checkpoint out/runs/m6/checkpoint.pt \\
        --package out/packages/m6 --dataset out/dataset --frames 200

It starts `tacsushi-server` on the exported package (127.0.0.1, a port the OS picks),
then, for the first `--frames` frames of the dataset (whole episodes from their first
frame):

* **torch**: the training path on the dataset row (`data`/`spec` preprocessing of the
  recorded JPEG, instruction, joints and tactile window; the model; denormalisation);
* **Predict**: one call per frame with the recorded JPEG, instruction, joints and the
  tactile samples the window rule picks, with their timestamps; then again with the JPEG
  decoded here (by `tacsushi-image-decode`, the server's decoder, as training decodes)
  and sent as RGB8, which checks the raw-image path of the contract
  (`predict_rgb8_max_abs_diff`);
* **Session**: one session per episode replaying its observation stream at the recorded
  rate (one `SensorSample` per frame, `timestamp_ns` from the dataset, paced in real
  time, and a `ChunkRequest` with the frame's image after each).

Each server chunk must equal torch's within `--tolerance` (1e-4 rad) on every target.
`--perturb` then changes one preprocessing step on the torch side at a time (what a
trainer with that bug would compute) and requires each to *fail* the same comparison,
so the check is shown to see every step. Exit 0 when everything holds, 1 when not, 2 on
bad usage. `--json` prints the figures as one JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from . import spec as S
from .data import Dataset, episode_slices
from .server import Server
from .train import load_checkpoint

REPO = Path(__file__).resolve().parents[2]

PERTURBATIONS = {
    "image-normalisation": "per-channel mean/std of 0.5 instead of the package's",
    "resize-filter": "antialiased bilinear resize instead of plain bilinear",
    "tactile-window": "a window of W - 2 samples",
    "tactile-rate": "the window taken at half the declared sample rate",
    "token-ids": "token ids shifted by one (a vocabulary off by one)",
    "normalisation": "joint statistics from another dataset (std x 1.05)",
}


def log(msg: str) -> None:
    print(f"[parity] {msg}", file=sys.stderr, flush=True)


def load_stubs():
    """The contract's stubs, compiled from the project's proto (proto/python/policy_stubs.py)."""
    sys.path.insert(0, str(REPO / "proto" / "python"))
    import policy_stubs  # noqa: E402

    try:
        return policy_stubs.load("tacsushi-parity-")
    except RuntimeError as e:
        raise SystemExit(f"parity: {e}") from e


# --- the torch side -----------------------------------------------------------------


def perturbed(spec: S.PreprocessSpec, name: str | None) -> S.PreprocessSpec:
    if name == "image-normalisation":
        return dataclasses.replace(spec, cameras=tuple(dataclasses.replace(c, mean=(0.5,) * 3, std=(0.5,) * 3) for c in spec.cameras))
    if name == "tactile-window":
        return dataclasses.replace(spec, tactile=dataclasses.replace(spec.tactile, window=spec.tactile.window - 2))
    if name == "tactile-rate":
        return dataclasses.replace(spec, tactile=dataclasses.replace(spec.tactile, sample_rate_hz=spec.tactile.sample_rate_hz / 2))
    if name == "normalisation":
        n = spec.norm
        return dataclasses.replace(spec, norm=dataclasses.replace(n, joint_std=n.joint_std * np.float32(1.05)))
    return spec


def image(rgb: np.ndarray, cam: S.CameraSpec, perturb: str | None) -> torch.Tensor:
    if perturb != "resize-filter":
        return S.image_input(rgb, cam)
    x = torch.from_numpy(np.array(rgb[None], copy=True)).permute(0, 3, 1, 2).to(torch.float32)
    x = F.interpolate(x, size=tuple(cam.resize), mode="bilinear", align_corners=False, antialias=True)
    mean = torch.tensor(cam.mean).view(1, 3, 1, 1)
    std = torch.tensor(cam.std).view(1, 3, 1, 1)
    return (x / 255.0 - mean) / std


def torch_chunks(model, spec: S.PreprocessSpec, ds: Dataset, rows: list[int], ep_start: dict[int, int], perturb: str | None) -> np.ndarray:
    """The trained model's chunks (rad) on dataset rows, through the training path."""
    sp = perturbed(spec, perturb)
    tok = S.InstructionTokens(sp.tokenizer)
    texts, ts, state, raw = ds.texts, ds.frame_times_ns, ds.state, ds.tactile_raw
    images = [torch.cat([image(S.decode_rgb(ds.jpeg(c.name, r)), c, perturb) for r in rows]) for c in sp.cameras]
    tokens, feats = [], []
    for r in rows:
        s0 = ep_start[r]
        t = tok(texts[r])
        if perturb == "token-ids":
            t = np.where(t != sp.tokenizer.pad_id, t + 1, t)
        tokens.append(t)
        idx = S.window_indices(ts[s0 : r + 1], r - s0, sp.tactile.window, sp.tactile.sample_rate_hz)
        feats.append(S.tactile_features(raw[s0 : r + 1][idx], sp.tactile))
    joints = S.normalise_joints(state[rows], sp.norm)
    with torch.no_grad():
        a = model(images, torch.from_numpy(np.stack(tokens)), torch.from_numpy(joints), torch.from_numpy(np.stack(feats)))
    return S.denormalise_actions(a.numpy(), sp.norm, state[rows])


# --- the server side ----------------------------------------------------------------


def jpeg_image(pb, cam: S.CameraSpec, data: bytes):
    return pb.Image(camera=cam.name, encoding=pb.IMAGE_ENCODING_JPEG, width=cam.width, height=cam.height, data=data)


def rgb8_image(pb, cam: S.CameraSpec, data: bytes):
    """The recorded JPEG decoded here (the server's decoder, as training does), sent as raw RGB8."""
    return pb.Image(camera=cam.name, encoding=pb.IMAGE_ENCODING_RGB8, width=cam.width, height=cam.height,
                    data=S.decode_rgb(data).tobytes())


def predict_chunks(pb, stub, spec: S.PreprocessSpec, ds: Dataset, rows: list[int], ep_start: dict[int, int],
                   encode=jpeg_image) -> np.ndarray:
    texts, ts, state, raw = ds.texts, ds.frame_times_ns, ds.state, ds.tactile_raw
    out = []
    for r in rows:
        s0 = ep_start[r]
        idx = [s0 + i for i in S.window_indices(ts[s0 : r + 1], r - s0, spec.tactile.window, spec.tactile.sample_rate_hz)]
        obs = pb.Observation(
            step_index=r, timestamp_ns=int(ts[r]), instruction=texts[r], joint_positions=state[r].tolist(),
            tactile=raw[idx].reshape(-1).tolist(), tactile_timestamps_ns=[int(ts[i]) for i in idx],
            images=[encode(pb, c, ds.jpeg(c.name, r)) for c in spec.cameras],
        )
        chunk = stub.Predict(pb.PredictRequest(observation=obs), timeout=30)
        out.append(np.asarray(chunk.targets, np.float32).reshape(chunk.horizon, chunk.action_dim))
    return np.stack(out)


def session_chunks(pb, stub, spec: S.PreprocessSpec, ds: Dataset, sl: slice, actuators: list[str]) -> np.ndarray:
    """One session replaying an episode's frames `sl` at their recorded times."""
    texts, ts, state, raw = ds.texts, ds.frame_times_ns, ds.state, ds.tactile_raw

    def requests():
        yield pb.SessionRequest(open=pb.SessionOpen(instruction=texts[sl.start], actuator_names=actuators))
        start = time.monotonic()
        for r in range(sl.start, sl.stop):
            wait = start + (ts[r] - ts[sl.start]) / 1e9 - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            step = r - sl.start
            yield pb.SessionRequest(sample=pb.SensorSample(step_index=step, timestamp_ns=int(ts[r]), joint_positions=state[r].tolist(),
                                                            tactile=raw[r].tolist()))
            yield pb.SessionRequest(chunk_request=pb.ChunkRequest(step_index=step, images=[jpeg_image(pb, c, ds.jpeg(c.name, r)) for c in spec.cameras]))

    chunks = {}
    for resp in stub.Session(requests(), timeout=600):
        kind = resp.WhichOneof("message")
        if kind == "error":
            raise SystemExit(f"parity: session error at step {resp.error.step_index}: {resp.error.field}: {resp.error.message}")
        if kind == "chunk":
            c = resp.chunk
            chunks[c.step_index] = np.asarray(c.targets, np.float32).reshape(c.horizon, c.action_dim)
            if len(chunks) == sl.stop - sl.start:
                break
    missing = [s for s in range(sl.stop - sl.start) if s not in chunks]
    if missing:
        raise SystemExit(f"parity: the session answered no chunk for steps {missing[:5]}...")
    return np.stack([chunks[s] for s in range(sl.stop - sl.start)])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tacsushi_train.parity", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--checkpoint", required=True, type=Path)
    p.add_argument("--package", required=True, type=Path, help="the package train/export.py wrote from --checkpoint")
    p.add_argument("--dataset", required=True, type=Path)
    p.add_argument("--frames", type=int, default=200, help="frames to check (whole episodes, from the first; default 200)")
    p.add_argument("--tolerance", type=float, default=1e-4, help="largest |server - torch| per target, rad (default 1e-4)")
    p.add_argument("--server-bin", type=Path, default=REPO / "target/release/tacsushi-server")
    p.add_argument("--perturb", choices=[*PERTURBATIONS, "all", "none"], default="all",
                   help="preprocessing steps to perturb on the torch side, each of which must fail (default all)")
    p.add_argument("--no-session", action="store_true", help="check Predict only")
    p.add_argument("--json", action="store_true", help="print the figures as JSON on stdout")
    args = p.parse_args(argv)
    if args.frames < 1:
        p.error("--frames must be at least 1")

    import grpc

    model, spec, ck = load_checkpoint(args.checkpoint)
    served = S.PreprocessSpec.from_package(args.package)
    ds = Dataset(args.dataset)
    episode = np.asarray(ds.table.column("episode_index").to_pylist())
    slices = []
    total = 0
    for sl in episode_slices(episode):
        if total >= args.frames:
            break
        slices.append(sl)
        total += sl.stop - sl.start
    rows = [r for sl in slices for r in range(sl.start, sl.stop)]
    ep_start = {r: sl.start for sl in slices for r in range(sl.start, sl.stop)}
    log(f"{len(rows)} frames of {len(slices)} episode(s)")

    pb, grpc_stubs = load_stubs()
    server = Server(args.server_bin, args.package)
    channel = grpc.insecure_channel(server.addr, options=[("grpc.max_receive_message_length", 64 << 20)])
    stub = grpc_stubs.PolicyStub(channel)
    spec_msg = stub.GetSpec(pb.GetSpecRequest(), timeout=60)
    log(f"server at {server.addr}: {spec_msg.model_id} {spec_msg.model_hash[:12]}")

    want = torch_chunks(model, spec, ds, rows, ep_start, None)
    results = {"frames": len(rows), "episodes": len(slices), "tolerance": args.tolerance, "model_hash": spec_msg.model_hash}
    t0 = time.monotonic()
    got_predict = predict_chunks(pb, stub, served, ds, rows, ep_start)
    results["predict_max_abs_diff"] = float(np.max(np.abs(got_predict - want)))
    log(f"Predict: {len(rows)} chunks in {time.monotonic() - t0:.1f} s, max |server - torch| = {results['predict_max_abs_diff']:.3g} rad")
    ok = results["predict_max_abs_diff"] <= args.tolerance
    # The same frames with the image decoded here and sent raw (the RGB8 path of the contract).
    got_rgb8 = predict_chunks(pb, stub, served, ds, rows, ep_start, rgb8_image)
    results["predict_rgb8_max_abs_diff"] = float(np.max(np.abs(got_rgb8 - want)))
    log(f"Predict with the image sent as RGB8: max |server - torch| = {results['predict_rgb8_max_abs_diff']:.3g} rad")
    if not args.no_session:
        t0 = time.monotonic()
        got_session = np.concatenate([session_chunks(pb, stub, served, ds, sl, [a.name for a in spec_msg.actuators]) for sl in slices])
        results["session_max_abs_diff"] = float(np.max(np.abs(got_session - want)))
        log(f"Session: {len(rows)} chunks in {time.monotonic() - t0:.1f} s (recorded rate), max |server - torch| = {results['session_max_abs_diff']:.3g} rad")
        ok = ok and results["session_max_abs_diff"] <= args.tolerance
    names = list(PERTURBATIONS) if args.perturb == "all" else [] if args.perturb == "none" else [args.perturb]
    results["perturbations"] = {}
    for name in names:
        diff = float(np.max(np.abs(got_predict - torch_chunks(model, spec, ds, rows, ep_start, name))))
        caught = diff > args.tolerance
        results["perturbations"][name] = {"max_abs_diff": diff, "caught": caught}
        log(f"perturbed {name} ({PERTURBATIONS[name]}): max diff {diff:.3g} rad -> {'caught' if caught else 'NOT CAUGHT'}")
        ok = ok and caught
    results["ok"] = ok
    server.stop()
    if args.json:
        print(json.dumps(results))
    log("parity holds" if ok else "parity FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
