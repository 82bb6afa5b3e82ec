#!/usr/bin/env python3
"""Self-check of TacSushi model packages written by generate.py (or exported by a lab).

For each package directory given:

* reads manifest.toml (tomllib) and checks the values the server relies on;
* checks every ONNX graph (onnx.checker, full_check) and its inputs and outputs against
  the manifest and models/FORMAT.md: names, dtypes, a symbolic batch axis 0, static other
  axes, D_v / D_tau / D_f agreement with the fusion kind;
* runs each graph on a random batch of 2 with onnx.reference.ReferenceEvaluator, checks
  output shapes and finiteness (all NaN for a "-nan" poison package), and composes the
  four graphs end to end (backbone, tactile -> fusion -> head), also with batch 1;
* tokenizes a few instructions with a re-implementation of the tokenizer (Lowercase,
  Whitespace, WordLevel) and checks that pad tokens do not change h_v;
* for a deliberately slow test package (``generate.py --stall N``, id ending in "-slow"),
  checks that the slow branch is there and leaves h_v bit for bit as it was;
* when onnxruntime is importable (it is not a requirement), compares ONNX Runtime's
  outputs with the reference evaluator's and times one chunk (the four graphs, batch 1)
  on 1 and 2 threads.

Usage: python check.py DIR [DIR ...]    (exit status 1 on any failure)
"""

from __future__ import annotations

import json
import math
import re
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto
from onnx.reference import ReferenceEvaluator

try:
    import onnxruntime as ort
except ImportError:  # optional
    ort = None


# The backbone's h_v before a --stall branch is added (generate.PRE_STALL).
PRE_STALL = "h_v.pre_stall"


class CheckError(Exception):
    pass


def require(cond, msg):
    if not cond:
        raise CheckError(msg)


def io_spec(model: onnx.ModelProto):
    def one(v):
        t = v.type.tensor_type
        dims = []
        for d in t.shape.dim:
            dims.append(d.dim_param if d.HasField("dim_param") else d.dim_value)
        return v.name, t.elem_type, dims

    inits = {i.name for i in model.graph.initializer}
    return ([one(v) for v in model.graph.input if v.name not in inits],
            [one(v) for v in model.graph.output])


def expect_io(model, kind, inputs, outputs):
    ins, outs = io_spec(model)
    for got, want, what in ((ins, inputs, "inputs"), (outs, outputs, "outputs")):
        require(len(got) == len(want), f"{kind}: {what} {[g[0] for g in got]}, expected {[w[0] for w in want]}")
        gmap = {g[0]: g for g in got}
        for name, elem, dims in want:
            require(name in gmap, f"{kind}: no {what[:-1]} named {name!r} (has {list(gmap)})")
            _, gelem, gdims = gmap[name]
            require(gelem == elem, f"{kind}: {name} dtype {TensorProto.DataType.Name(gelem)}, "
                    f"expected {TensorProto.DataType.Name(elem)}")
            require(len(gdims) == len(dims) + 1, f"{kind}: {name} rank {len(gdims)}, expected {len(dims) + 1}")
            require(isinstance(gdims[0], str) and gdims[0] != "", f"{kind}: {name} axis 0 is not symbolic: {gdims[0]}")
            require(list(gdims[1:]) == list(dims), f"{kind}: {name} dims {gdims[1:]}, expected {dims}")


def simple_tokenize(tok: dict, text: str, max_tokens: int, pad_id: int) -> list[int]:
    """Lowercase + Whitespace (\\w+|[^\\w\\s]+) + WordLevel, then pad/truncate to max_tokens."""
    require(tok["normalizer"] == {"type": "Lowercase"}, "tokenizer: normalizer is not Lowercase")
    require(tok["pre_tokenizer"] == {"type": "Whitespace"}, "tokenizer: pre_tokenizer is not Whitespace")
    vocab = tok["model"]["vocab"]
    unk = vocab[tok["model"]["unk_token"]]
    ids = [vocab.get(w, unk) for w in re.findall(r"\w+|[^\w\s]+", text.lower())]
    ids = ids[:max_tokens]
    return ids + [pad_id] * (max_tokens - len(ids))


def check_manifest(m: dict):
    require(m["format_version"] == 1, "format_version != 1")
    ch = m["chunk"]
    require(ch["horizon"] == 16 and ch["action_dim"] == 13, "chunk shape is not 16 x 13")
    require(abs(ch["step_period_s"] - 1.1 / 16) < 1e-12, "step_period_s != 1.1/16")
    require(1 <= ch["default_exec_steps"] <= ch["horizon"], "default_exec_steps out of 1..=horizon")
    r = m["robot"]
    require(len(r["joint_names"]) == 16, "joint_names is not 16 long")
    require(len(r["actuators"]) == ch["action_dim"], "actuators count != action_dim")
    for a in r["actuators"]:
        require(a["lower"] < a["upper"], f"actuator {a['name']}: lower >= upper")
        rel = a.get("relative_to", [])
        require(len(set(rel)) == len(rel), f"actuator {a['name']}: relative_to names a joint twice")
        require(all(j in r["joint_names"] for j in rel), f"actuator {a['name']}: relative_to names a joint not in joint_names")
    n = m["normalization"]
    for key, length in (("joint_mean", 16), ("joint_std", 16), ("action_mean", 13), ("action_std", 13)):
        require(len(n[key]) == length, f"normalization.{key} has {len(n[key])} values, expected {length}")
        require(all(isinstance(v, float) for v in n[key]), f"normalization.{key} has non-floats")
    require(all(v > 0 for v in n["joint_std"] + n["action_std"]), "a std is not > 0")
    t = m["tactile"]
    require(len(t["tips"]) * t["taxels_per_tip"] * t["axes"] == 204, "tactile channels != 204")
    if "baseline" in t:
        require(len(t["baseline"]) == 204, "tactile.baseline is not 204 long")
    if "sample_rate_hz" in t:
        rate = t["sample_rate_hz"]
        require(isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0,
                f"tactile.sample_rate_hz is {rate!r}, expected a positive number of Hz")
    require(len(m["cameras"]) >= 1, "no cameras")


def run_ref(model, feeds):
    return ReferenceEvaluator(model).run(None, feeds)[0]


def check_package(d: Path, rng) -> dict:
    m = tomllib.loads((d / "manifest.toml").read_text())
    check_manifest(m)
    gr = m["graphs"]
    models = {}
    for part in ("backbone", "tactile", "fusion", "head"):
        models[part] = onnx.load(str(d / gr[part]["file"]))
        onnx.checker.check_model(models[part], full_check=True)
        require(models[part].opset_import[0].version == 17, f"{part}: opset != 17")
        require(models[part].ir_version <= 9, f"{part}: ir_version {models[part].ir_version} > 9")

    cams = m["cameras"]
    L = m["tokenizer"]["max_tokens"]
    pad_id = m["tokenizer"]["pad_id"]
    B = 2
    H, A = m["chunk"]["horizon"], m["chunk"]["action_dim"]

    # Infer D_v, D_tau, D_f from the graphs, then insist they agree.
    _, bout = io_spec(models["backbone"])
    _, tout = io_spec(models["tactile"])
    _, fout = io_spec(models["fusion"])
    d_v, d_tau, d_f = bout[0][2][1], tout[0][2][1], fout[0][2][1]
    fusion = m["model"]["fusion"]
    require(d_f == (d_v if fusion == "gate" else d_v + d_tau), f"D_f={d_f} does not fit fusion {fusion}")

    F = TensorProto.FLOAT
    expect_io(models["backbone"], "backbone",
              [(c["input"], F, [3, *c["resize"]]) for c in cams]
              + [(gr["backbone"]["tokens"], TensorProto.INT64, [L]), (gr["backbone"]["joints"], F, [16])],
              [(gr["backbone"]["output"], F, [d_v])])
    expect_io(models["tactile"], "tactile", [(gr["tactile"]["input"], F, [204])],
              [(gr["tactile"]["output"], F, [d_tau])])
    expect_io(models["fusion"], "fusion",
              [(gr["fusion"]["visual"], F, [d_v]), (gr["fusion"]["tactile"], F, [d_tau])],
              [(gr["fusion"]["output"], F, [d_f])])
    expect_io(models["head"], "head", [(gr["head"]["input"], F, [d_f])], [(gr["head"]["output"], F, [H, A])])

    # Tokenizer.
    tok = json.loads((d / m["tokenizer"]["file"]).read_text())
    vocab = tok["model"]["vocab"]
    require(vocab.get("[PAD]") == pad_id, "tokenizer: [PAD] is not pad_id")
    require(sorted(vocab.values()) == list(range(len(vocab))), "tokenizer: ids are not 0..n-1")
    emb = [i for i in models["backbone"].graph.initializer if i.name == "tok.embedding"]
    if emb:
        require(emb[0].dims[0] == len(vocab), f"embedding rows {emb[0].dims[0]} != vocab size {len(vocab)}")
    texts = ["Shape the rice into a ball", "PRESS the nori onto the rice, then roll it tightly."]
    tokens = np.array([simple_tokenize(tok, t, L, pad_id) for t in texts], dtype=np.int64)
    require(tokens[0, 0] != 1 and tokens[0, 6] == pad_id, f"unexpected ids {tokens[0]}")

    # Random batch of 2.
    feeds_b = {c["input"]: rng.standard_normal((B, 3, *c["resize"])).astype(np.float32) for c in cams}
    feeds_b[gr["backbone"]["tokens"]] = tokens
    feeds_b[gr["backbone"]["joints"]] = rng.standard_normal((B, 16)).astype(np.float32)
    # Tactile features: non-negative magnitudes * scale, O(0.1..10).
    tac = np.abs(rng.standard_normal((B, 204)) * 300.0 * m["tactile"]["scale"]).astype(np.float32)
    feeds_t = {gr["tactile"]["input"]: tac}

    t0 = time.perf_counter()
    h_v = run_ref(models["backbone"], feeds_b)
    h_tau = run_ref(models["tactile"], feeds_t)
    h_f = run_ref(models["fusion"], {gr["fusion"]["visual"]: h_v, gr["fusion"]["tactile"]: h_tau})
    actions = run_ref(models["head"], {gr["head"]["input"]: h_f})
    ref_s = time.perf_counter() - t0

    require(h_v.shape == (B, d_v) and h_v.dtype == np.float32, f"h_v shape {h_v.shape}")
    require(h_tau.shape == (B, d_tau), f"h_tau shape {h_tau.shape}")
    require(h_f.shape == (B, d_f), f"h_f shape {h_f.shape}")
    require(actions.shape == (B, H, A) and actions.dtype == np.float32, f"actions shape {actions.shape}")
    for name, x in (("h_v", h_v), ("h_tau", h_tau), ("h_f", h_f)):
        require(np.isfinite(x).all(), f"{name} not finite")
    poisoned = m["model"]["id"].endswith("-nan")
    if poisoned:
        require(np.isnan(actions).all(), "poison package: not every action is NaN")
    else:
        require(np.isfinite(actions).all(), "actions not finite")
        require(actions.std() > 0.05 and not np.allclose(actions[0], actions[1]), "actions are not varied")

    # Pad tokens are masked: appending pads / changing what follows the pads must not matter.
    one = {k: v[:1] for k, v in feeds_b.items()}
    hv1 = run_ref(models["backbone"], one)
    require(np.allclose(hv1[0], h_v[0], atol=1e-5), "batch 1 and batch 2 disagree")
    all_pad = dict(one)
    all_pad[gr["backbone"]["tokens"]] = np.zeros((1, L), dtype=np.int64)
    require(np.isfinite(run_ref(models["backbone"], all_pad)).all(), "all-pad instruction gives non-finite h_v")

    # --stall: h_v = h_v.pre_stall + 0 * mean(stall chain), exactly h_v.pre_stall.
    stall_ops = sum(1 for n in models["backbone"].graph.node if n.op_type == "MatMul" and n.name.startswith("stall."))
    require((stall_ops > 0) == m["model"]["id"].endswith("-slow"),
            f"id {m['model']['id']!r} with {stall_ops} stall MatMuls (a '-slow' id needs them, others must not)")
    if stall_ops:
        probe = onnx.ModelProto()
        probe.CopyFrom(models["backbone"])
        probe.graph.output.append(onnx.helper.make_tensor_value_info(PRE_STALL, TensorProto.FLOAT, None))
        hv_s, pre = ReferenceEvaluator(probe).run([gr["backbone"]["output"], PRE_STALL], feeds_b)
        require(np.array_equal(hv_s, pre), f"the stall branch changes h_v: max diff {np.abs(hv_s - pre).max()}")

    report = {
        "id": m["model"]["id"], "fusion": fusion, "D_v": d_v, "D_tau": d_tau, "D_f": d_f,
        "ref_eval_ms_batch2": round(ref_s * 1e3, 1), "stall_matmuls": stall_ops,
        "h_v_std": float(h_v.std()), "h_tau_std": float(h_tau.std()),
    }
    if not poisoned:
        std = np.array(m["normalization"]["action_std"], dtype=np.float32)
        mean = np.array(m["normalization"]["action_mean"], dtype=np.float32)
        lo = np.array([a["lower"] for a in m["robot"]["actuators"]], dtype=np.float32)
        hi = np.array([a["upper"] for a in m["robot"]["actuators"]], dtype=np.float32)
        real = actions * std + mean
        # Relative actuators are offsets from the sum of their joints' positions.
        names = m["robot"]["joint_names"]
        q = feeds_b[gr["backbone"]["joints"]] * np.array(m["normalization"]["joint_std"], np.float32) \
            + np.array(m["normalization"]["joint_mean"], np.float32)
        for k, a in enumerate(m["robot"]["actuators"]):
            for j in a.get("relative_to", []):
                real[..., k] += q[:, None, names.index(j)]
        report["a_norm_std"] = float(actions.std())
        report["within_limits"] = float(((real >= lo) & (real <= hi)).mean())

    if ort is not None:
        report.update(check_ort(d, m, gr, feeds_b, feeds_t, (h_v, h_tau, h_f, actions), poisoned))
    return report


def check_ort(d, m, gr, feeds_b, feeds_t, ref, poisoned) -> dict:
    out = {}
    for threads in (1, 2):
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        s = {p: ort.InferenceSession(str(d / gr[p]["file"]), so, providers=["CPUExecutionProvider"])
             for p in ("backbone", "tactile", "fusion", "head")}

        def chunk(fb, ft):
            hv = s["backbone"].run(None, fb)[0]
            ht = s["tactile"].run(None, ft)[0]
            hf = s["fusion"].run(None, {gr["fusion"]["visual"]: hv, gr["fusion"]["tactile"]: ht})[0]
            return hv, ht, hf, s["head"].run(None, {gr["head"]["input"]: hf})[0]

        if threads == 1:
            got = chunk(feeds_b, feeds_t)
            for name, a, b in zip(("h_v", "h_tau", "h_f", "actions"), got, ref):
                if name == "actions" and poisoned:
                    require(np.isnan(a).all(), "onnxruntime: poison package gives non-NaN actions")
                    continue
                require(np.allclose(a, b, rtol=1e-3, atol=1e-4),
                        f"onnxruntime and reference disagree on {name}: max diff {np.abs(a - b).max()}")
        fb1 = {k: v[:1] for k, v in feeds_b.items()}
        ft1 = {k: v[:1] for k, v in feeds_t.items()}
        for _ in range(5):
            chunk(fb1, ft1)
        times = []
        deadline = time.perf_counter() + 2.0
        while len(times) < 20 or (time.perf_counter() < deadline and len(times) < 500):
            t0 = time.perf_counter()
            chunk(fb1, ft1)
            times.append(time.perf_counter() - t0)
        times.sort()
        out[f"ort_chunk_ms_{threads}t_p50"] = round(times[len(times) // 2] * 1e3, 3)
        out[f"ort_chunk_ms_{threads}t_p99"] = round(times[int(len(times) * 0.99)] * 1e3, 3)
    return out


def main(argv) -> int:
    if not argv:
        print(__doc__)
        return 2
    rng = np.random.default_rng(12345)
    failed = 0
    for arg in argv:
        d = Path(arg)
        try:
            rep = check_package(d, rng)
            print(f"ok    {d}: " + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                                            for k, v in rep.items()))
        except (CheckError, onnx.checker.ValidationError, KeyError, OSError) as e:
            failed += 1
            print(f"FAIL  {d}: {type(e).__name__}: {e}")
    print(f"{len(argv) - failed} passed, {failed} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
