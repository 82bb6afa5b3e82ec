#!/usr/bin/env python3
"""A BASELINE, not part of TacSushi: the policy served the way a competent lab
would write it in Python, for scripts/bench-peer.sh to compare the Rust server
with (issue #15).

grpcio's thread-pool server in front of onnxruntime, on the same model package
and the same proto (tacsushi.policy.v1.Policy: GetSpec, Predict, Session):

- one InferenceSession per graph (backbone, tactile, fusion, head), shared by
  every handler thread (InferenceSession.run is thread-safe), so several
  requests run at once;
- ONNX Runtime's spinning off (intra and inter op), the one tuning that
  matters on a shared CPU;
- no batching, no admission control, no deadlines, no health service;
- preprocessing in numpy, as models/FORMAT.md describes it (bilinear resize,
  per-channel normalisation, tactile magnitude/peak/mean features, the
  package's word-level tokenizer); raw RGB8 images only; the Session keeps the
  last `window` samples (no resampling at the model's rate).

It is checked against nothing beyond "answers chunks of the right shape"; use
it for throughput, latency and CPU, not for outputs.

    python scripts/peer/peer_server.py --model-dir models/generated/small --port 50061
"""

import argparse
import hashlib
import json
import os
import re
import sys
import tomllib
from concurrent import futures
from pathlib import Path

import grpc
import numpy as np
import onnxruntime as ort

ROOT = Path(__file__).resolve().parents[2]


def load_stubs():
    """The contract's stubs, compiled from the project's proto (proto/python/policy_stubs.py)."""
    sys.path.insert(0, str(ROOT / "proto" / "python"))
    import policy_stubs  # noqa: E402

    try:
        return policy_stubs.load("tacsushi-peer-")
    except RuntimeError as e:
        sys.exit(f"peer: {e}")


def simple_tokenize(tok: dict, text: str, max_tokens: int, pad_id: int) -> list:
    """The reference packages' tokenizer (Lowercase, Whitespace, WordLevel), as in
    models/generator/check.py's, which is not imported: it would pull in onnx."""
    vocab = tok["model"]["vocab"]
    unk = vocab[tok["model"]["unk_token"]]
    ids = [vocab.get(w, unk) for w in re.findall(r"\w+|[^\w\s]+", text.lower())][:max_tokens]
    return ids + [pad_id] * (max_tokens - len(ids))


def package_hash(d: Path) -> str:
    """sha256 over (path, bytes) of every non-dot file: the peer's own, not the contract's rule."""
    h = hashlib.sha256()
    for p in sorted(q for q in d.rglob("*") if q.is_file() and not any(s.startswith(".") for s in q.relative_to(d).parts)):
        h.update(str(p.relative_to(d)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()


class Resizer:
    """Bilinear resize (half-pixel centres) from a fixed source size, indices precomputed."""

    def __init__(self, src_hw, dst_hw, mean, std):
        (sh, sw), (dh, dw) = src_hw, dst_hw

        def axis(s, d):
            x = (np.arange(d) + 0.5) * (s / d) - 0.5
            x = np.clip(x, 0, s - 1)
            x0 = np.floor(x).astype(np.int64)
            x1 = np.minimum(x0 + 1, s - 1)
            return x0, x1, (x - x0).astype(np.float32)

        self.y0, self.y1, self.wy = axis(sh, dh)
        self.x0, self.x1, self.wx = axis(sw, dw)
        self.src = (sh, sw)
        self.mean = np.asarray(mean, np.float32).reshape(3, 1, 1)
        self.std = np.asarray(std, np.float32).reshape(3, 1, 1)

    def __call__(self, rgb8: bytes) -> np.ndarray:
        img = np.frombuffer(rgb8, np.uint8).reshape(self.src[0], self.src[1], 3).astype(np.float32) / 255.0
        top = img[self.y0][:, self.x0] * (1 - self.wx)[None, :, None] + img[self.y0][:, self.x1] * self.wx[None, :, None]
        bot = img[self.y1][:, self.x0] * (1 - self.wx)[None, :, None] + img[self.y1][:, self.x1] * self.wx[None, :, None]
        out = top * (1 - self.wy)[:, None, None] + bot * self.wy[:, None, None]
        return (out.transpose(2, 0, 1) - self.mean) / self.std


class Model:
    def __init__(self, d: Path, intra_threads: int):
        self.dir = d
        self.m = tomllib.loads((d / "manifest.toml").read_text())
        self.tok = json.loads((d / self.m["tokenizer"]["file"]).read_text())
        so = ort.SessionOptions()
        so.intra_op_num_threads = intra_threads
        so.inter_op_num_threads = 1
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        so.add_session_config_entry("session.inter_op.allow_spinning", "0")
        g = self.m["graphs"]
        open_ = lambda key: ort.InferenceSession(str(d / g[key]["file"]), so, providers=["CPUExecutionProvider"])
        self.backbone, self.tactile, self.fusion, self.head = (open_(k) for k in ("backbone", "tactile", "fusion", "head"))
        self.cams = [(c, Resizer((c["height"], c["width"]), c["resize"], c["mean"], c["std"])) for c in self.m["cameras"]]
        if any(a.get("relative_to") for a in self.m["robot"]["actuators"]):
            # A benchmark peer for the reference packages; it does not add joints back.
            raise SystemExit(f"{d}: relative actions (relative_to) are not supported by this peer")
        n = self.m["normalization"]
        self.jmean, self.jstd = np.asarray(n["joint_mean"], np.float32), np.asarray(n["joint_std"], np.float32)
        self.amean, self.astd = np.asarray(n["action_mean"], np.float32), np.asarray(n["action_std"], np.float32)
        t = self.m["tactile"]
        self.channels = len(t["tips"]) * t["taxels_per_tip"] * t["axes"]
        self.axes = t["axes"]
        self.window = t["window"]
        self.scale = t["scale"]
        self.baseline = np.asarray(t.get("baseline", [0.0] * self.channels), np.float32)
        self.hash = package_hash(d)

    def spec(self, pb):
        m, t = self.m, self.m["tactile"]
        return pb.ModelSpec(
            contract_version=1, model_id=m["model"]["id"], model_hash=self.hash,
            horizon=m["chunk"]["horizon"], action_dim=m["chunk"]["action_dim"],
            actuators=[pb.Actuator(name=a["name"], lower=a["lower"], upper=a["upper"]) for a in m["robot"]["actuators"]],
            joint_names=m["robot"]["joint_names"],
            cameras=[pb.Camera(name=c["name"], height=c["height"], width=c["width"]) for c in m["cameras"]],
            tactile=pb.TactileLayout(tips=t["tips"], taxels_per_tip=t["taxels_per_tip"], axes=t["axes"], channels=self.channels,
                                     window=t["window"], sample_rate_hz=t.get("sample_rate_hz", 0.0)),
            step_period_s=m["chunk"]["step_period_s"], default_exec_steps=m["chunk"]["default_exec_steps"],
            fusion=1 if m["model"]["fusion"] == "gate" else 2, execution_provider="cpu (python peer)",
            max_instruction_bytes=m["tokenizer"]["max_instruction_bytes"], max_instruction_tokens=m["tokenizer"]["max_tokens"],
        )

    def tokens(self, text):
        k = self.m["tokenizer"]
        return np.asarray([simple_tokenize(self.tok, text, k["max_tokens"], k["pad_id"])], np.int64)

    def features(self, samples: np.ndarray) -> np.ndarray:
        s = samples[-self.window:].reshape(-1, self.channels // self.axes, self.axes) - self.baseline.reshape(-1, self.axes)
        mag = np.linalg.norm(s, axis=2)
        return (np.concatenate([mag[-1], mag.max(axis=0), mag.mean(axis=0)]) * self.scale).astype(np.float32)[None, :]

    def infer(self, tokens, joints, tactile, images):
        g = self.m["graphs"]
        feeds = {g["backbone"]["tokens"]: tokens, g["backbone"]["joints"]: ((np.asarray(joints, np.float32) - self.jmean) / self.jstd)[None, :]}
        by_name = {im.camera: im for im in images}
        for cam, resize in self.cams:
            feeds[cam["input"]] = resize(by_name[cam["name"]].data)[None, ...]
        (h_v,) = self.backbone.run(None, feeds)
        (h_tau,) = self.tactile.run(None, {g["tactile"]["input"]: self.features(tactile)})
        (h_f,) = self.fusion.run(None, {g["fusion"]["visual"]: h_v, g["fusion"]["tactile"]: h_tau})
        (a,) = self.head.run(None, {g["head"]["input"]: h_f})
        return (a[0] * self.astd + self.amean).reshape(-1).tolist()


def make_servicer(pb, pb_grpc, model: Model):
    spec = model.spec(pb)

    class Peer(pb_grpc.PolicyServicer):
        def GetSpec(self, request, context):
            return spec

        def Predict(self, request, context):
            o = request.observation
            tactile = np.asarray(o.tactile, np.float32).reshape(-1, model.channels)
            targets = model.infer(model.tokens(o.instruction), o.joint_positions, tactile, o.images)
            return pb.Chunk(step_index=o.step_index, horizon=spec.horizon, action_dim=spec.action_dim, targets=targets,
                            model_hash=spec.model_hash)

        def Session(self, request_iterator, context):
            tokens, joints, history, n = None, None, [], 0
            for req in request_iterator:
                kind = req.WhichOneof("message")
                if kind == "open":
                    tokens = model.tokens(req.open.instruction)
                    n += 1
                    yield pb.SessionResponse(ready=pb.SessionReady(session_id=f"peer-{id(self)}-{n}", spec=spec))
                elif kind == "sample":
                    joints = list(req.sample.joint_positions)
                    history.append(np.asarray(req.sample.tactile, np.float32))
                    del history[:-model.window]
                elif kind == "chunk_request":
                    r = req.chunk_request
                    targets = model.infer(tokens, joints, np.stack(history), r.images)
                    yield pb.SessionResponse(chunk=pb.Chunk(step_index=r.step_index, horizon=spec.horizon, action_dim=spec.action_dim,
                                                            targets=targets, model_hash=spec.model_hash))

    return Peer()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", required=True, type=Path)
    ap.add_argument("--port", required=True, type=int)
    ap.add_argument("--threads", type=int, default=16, help="grpcio handler threads (Session streams hold one each)")
    ap.add_argument("--intra-threads", type=int, default=0, help="ONNX Runtime intra-op threads per session (0: its default)")
    a = ap.parse_args()
    pb, pb_grpc = load_stubs()
    model = Model(a.model_dir, a.intra_threads)
    opts = [("grpc.max_receive_message_length", 64 << 20), ("grpc.max_send_message_length", 64 << 20)]
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=a.threads), options=opts)
    pb_grpc.add_PolicyServicer_to_server(make_servicer(pb, pb_grpc, model), server)
    server.add_insecure_port(f"127.0.0.1:{a.port}")
    server.start()
    print(f"peer: serving {a.model_dir} on 127.0.0.1:{a.port} (pid {os.getpid()})", file=sys.stderr, flush=True)
    server.wait_for_termination()


if __name__ == "__main__":
    main()
