"""Reads a tacsushi-dataset output the way a training script would (pyarrow + numpy), checks
its LeRobotDataset v3 layout, and recomputes the paper's targets (Eq. 3-4) with numpy from
the stored tactile column, independently of the Rust code, comparing them with the stored
columns.

    .venv/bin/python dataset/tests/check_dataset.py DATASET [--outcomes success,failure] [--frames 50,40]
        [--cameras top,workspace] [--require-varying]

Exit 0 and one "ok" line, or an assertion naming what differs. Run by
`cargo test -p tacsushi-dataset` (tests/cli.rs) through `make test`.
"""

import argparse
import glob
import json
import os
import sys

try:
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq
except ImportError as e:  # the venv predates dataset/tests/requirements.txt
    sys.exit(f"check_dataset.py: {e}; the project's .venv lacks it: run scripts/setup.sh (make test runs it)")

H_C, ALPHA, EPS, K = 33, 0.90, 1e-6, 68

FRAME_COLUMNS = ["observation.state", "action", "observation.tactile"]
TAIL_COLUMNS = ["timestamp", "frame_index", "episode_index", "index", "task_index",
                "y_risk", "y_value", "rho", "b_tac", "m", "window_inside"]


def vectors(table, name, width):
    col = table.column(name).combine_chunks()
    assert pa.types.is_fixed_size_list(col.type) and col.type.list_size == width, f"{name}: type {col.type}, want [{width}]"
    return col.flatten().to_numpy().reshape(-1, width)


def expected_targets(tactile, m):
    """Eq. 3-4 from a (T, 204) array: the doc's formulas, numpy's default (linear) quantile,
    windows past the end holding the last sample."""
    T = tactile.shape[0]
    tau = np.linalg.norm(tactile.astype(np.float64).reshape(T, K, 3), axis=2)  # (T, K)
    u = tau.max(axis=1)
    q = np.quantile(u, ALPHA)
    t = np.arange(1, T + 1)
    window = t[:, None] + np.arange(1, H_C + 1)[None, :]  # 1-based S_t
    idx = np.minimum(window, T) - 1
    y_risk = np.clip(u[idx].max(axis=1) / (q + EPS), 0.0, 1.0)
    rho = np.minimum((t + H_C) / T, 1.0)
    y_value = m * rho * (1.0 - y_risk)
    end = tau[np.minimum(t + H_C, T) - 1]
    mean = tau[idx].mean(axis=1)
    b_tac = np.concatenate([end, mean, y_risk[:, None], rho[:, None]], axis=1)
    inside = np.clip(T - t, 0, H_C)
    return q, y_risk, y_value, rho, b_tac, inside


def close(name, got, want):
    got = np.asarray(got, dtype=np.float64)
    want = np.asarray(want, dtype=np.float64)
    assert got.shape == want.shape, f"{name}: shape {got.shape} != {want.shape}"
    np.testing.assert_allclose(got, want, rtol=2e-6, atol=1e-6, err_msg=name)
    return float(np.max(np.abs(got - want))) if got.size else 0.0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("root")
    ap.add_argument("--outcomes", default="")
    ap.add_argument("--frames", default="")
    ap.add_argument("--cameras", default="")
    ap.add_argument("--require-varying", action="store_true",
                    help="fail if an episode's y_risk is constant or rho never below 1 (synthetic test data)")
    args = ap.parse_args()
    root = args.root

    info = json.load(open(os.path.join(root, "meta", "info.json")))
    assert info["codebase_version"] == "v3.0", info["codebase_version"]
    assert info["fps"] == 30, info["fps"]
    targets = info["tacsushi"]["targets"]
    assert (targets["H_c"], targets["alpha"], targets["eps"]) == (H_C, ALPHA, EPS), targets
    assert "linear" in targets["quantile"] and "hold the last sample" in targets["window_past_end"]

    files = sorted(glob.glob(os.path.join(root, "data", "chunk-*", "file-*.parquet")))
    assert files, "no data/chunk-*/file-*.parquet"
    assert info["data_path"].format(chunk_index=0, file_index=0) == os.path.relpath(files[0], root)
    table = pa.concat_tables([pq.read_table(f) for f in files])
    cameras = [c for c in args.cameras.split(",") if c]
    want_columns = FRAME_COLUMNS + [f"observation.images.{c}" for c in cameras] + TAIL_COLUMNS
    if cameras:
        assert table.column_names == want_columns, f"columns {table.column_names}"
    assert set(info["features"]) == set(table.column_names), f"features {sorted(info['features'])} vs {table.column_names}"
    assert table.num_rows == info["total_frames"], (table.num_rows, info["total_frames"])

    state = vectors(table, "observation.state", 16)
    action = vectors(table, "action", 13)
    tactile = vectors(table, "observation.tactile", 204)
    b_tac = vectors(table, "b_tac", 138)
    for name, feat in info["features"].items():
        if feat["dtype"] in ("float32", "int64") and feat["shape"] != [1]:
            assert vectors(table, name, feat["shape"][0]).shape[1] == feat["shape"][0]
        if feat["dtype"] == "image":
            col = table.column(name).combine_chunks()
            assert [f.name for f in col.type] == ["bytes", "path"], col.type
            for img in col.field("bytes").to_pylist():
                assert img[:2] == b"\xff\xd8" and img[-2:] == b"\xff\xd9", f"{name}: not a whole JPEG"
    assert len(info["features"]["observation.state"]["names"]) == 16 and len(info["features"]["b_tac"]["names"]) == 138
    col = {n: table.column(n).to_numpy() for n in TAIL_COLUMNS if n != "b_tac"}
    assert np.array_equal(col["index"], np.arange(table.num_rows)), "index is not 0..N"
    assert np.isfinite(state).all() and np.isfinite(action).all()

    episodes = pq.read_table(os.path.join(root, "meta", "episodes", "chunk-000", "file-000.parquet")).to_pylist()
    assert len(episodes) == info["total_episodes"]
    tasks = pq.read_table(os.path.join(root, "meta", "tasks.parquet"))
    assert tasks.column_names == ["task_index", "task"], tasks.column_names
    assert tasks.schema.pandas_metadata["index_columns"] == ["task"]
    task_names = tasks.column("task").to_pylist()
    outcomes = [o for o in args.outcomes.split(",") if o]
    lengths = [int(n) for n in args.frames.split(",") if n]
    if outcomes:
        assert [e["tacsushi/outcome"] for e in episodes] == outcomes, [e["tacsushi/outcome"] for e in episodes]
    if lengths:
        assert [e["length"] for e in episodes] == lengths, [e["length"] for e in episodes]

    worst = 0.0
    for e in episodes:
        lo, hi = e["dataset_from_index"], e["dataset_to_index"]
        T = hi - lo
        assert T == e["length"] and e["tasks"] == [task_names[col["task_index"][lo]]]
        assert (col["episode_index"][lo:hi] == e["episode_index"]).all()
        assert np.array_equal(col["frame_index"][lo:hi], np.arange(T))
        np.testing.assert_allclose(col["timestamp"][lo:hi], np.arange(T) / 30.0, atol=1e-5)
        outcome = e["tacsushi/outcome"]
        m = {"success": 1.0, "failure": 0.0, "unlabelled": 0.0}[outcome]
        q, y_risk, y_value, rho, b, inside = expected_targets(tactile[lo:hi], m)
        np.testing.assert_allclose(e["tacsushi/tactile_quantile"], q, rtol=1e-12)
        worst = max(worst, close("y_risk", col["y_risk"][lo:hi], y_risk))
        worst = max(worst, close("rho", col["rho"][lo:hi], rho))
        worst = max(worst, close("b_tac", b_tac[lo:hi], b))
        if outcome == "unlabelled":
            assert np.isnan(col["y_value"][lo:hi]).all(), "unlabelled y_value must be NaN"
        else:
            worst = max(worst, close("y_value", col["y_value"][lo:hi], y_value))
        assert (col["m"][lo:hi] == m).all(), f"episode {e['episode_index']} ({outcome}): m != {m}"
        assert np.array_equal(col["window_inside"][lo:hi], inside)
        # The check can fail: targets that do not vary would pass a constant implementation.
        if args.require_varying:
            assert T > H_C + 1, f"episode {e['episode_index']}: {T} frames, too short to test rho"
            assert y_risk.max() > y_risk.min() and rho.min() < 1.0, "episode too flat to test the targets"
    print(f"check_dataset: ok: {len(episodes)} episodes ({','.join(e['tacsushi/outcome'] for e in episodes)}), "
          f"{table.num_rows} frames, {len(table.column_names)} columns, targets match numpy (max |diff| {worst:.2e})")


if __name__ == "__main__":
    main()
