"""Reads a dataset `tacsushi-dataset` wrote (LeRobotDataset v3 layout) into training
examples, with the preprocessing of `spec`.

One example per frame t of every episode:

* inputs as the server builds them from the live observation: each camera's image
  (`spec.image_input`), the instruction's token ids (the episode's task), the normalised
  joints, the tactile features over the causal window at the package's sample rate
  (from the episode's own frames up to t, by their timestamps);
* the demonstrated chunk a*_t: the recorded targets (`action`) linearly interpolated at
  the times the executor plays the chunk's steps, t + (j + 1) * step_period_s, holding
  the last target past the episode's end; normalised with the action statistics;
* the paper's consequence targets as the dataset stores them (`y_value`, `y_risk`,
  `b_tac`) and the imitation mask `m`. The first 136 values of `b_tac` (tactile
  magnitudes, counts) are multiplied by the tactile scale, as the features are.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from . import spec as S


@dataclass
class Frames:
    """Every frame of a dataset as arrays, in dataset order."""

    images: dict[str, torch.Tensor]  # camera -> [N, 3, h, w] float32 (preprocessed)
    tokens: torch.Tensor  # [N, L] int64
    joints: torch.Tensor  # [N, 16] normalised
    tactile: torch.Tensor  # [N, 204] features
    chunk: torch.Tensor  # [N, horizon, action_dim] normalised a*_t
    m: torch.Tensor  # [N]
    y_value: torch.Tensor  # [N]
    y_risk: torch.Tensor  # [N]
    b_tac: torch.Tensor  # [N, 138], scaled
    episode: np.ndarray  # [N] episode_index
    frame: np.ndarray  # [N] frame_index

    def __len__(self) -> int:
        return len(self.m)


class Dataset:
    """A dataset directory: its rows, tasks and statistics."""

    def __init__(self, root: Path):
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        if not info_path.is_file():
            raise SystemExit(f"{self.root}: no meta/info.json; pass a directory tacsushi-dataset wrote (tacsushi-dataset EPISODES -o DIR)")
        self.info = json.loads(info_path.read_text())
        self.stats = json.loads((self.root / "meta" / "stats.json").read_text())
        files = sorted((self.root / "data").glob("chunk-*/file-*.parquet"))
        if not files:
            raise SystemExit(f"{self.root}/data: no parquet files")
        self.table = pa.concat_tables([pq.read_table(f) for f in files])
        tasks = pq.read_table(self.root / "meta" / "tasks.parquet").to_pylist()
        self.tasks = {row["task_index"]: _task_text(row) for row in tasks}
        self.fps = float(self.info["fps"])
        self.cameras = [k.removeprefix("observation.images.") for k in self.info["features"] if k.startswith("observation.images.")]

    def camera_size(self, camera: str) -> tuple[int, int]:
        """(height, width) of a camera's images."""
        f = self.info["features"][f"observation.images.{camera}"]
        names = f.get("names") or ["height", "width", "channels"]
        shape = dict(zip(names, f["shape"]))
        return int(shape["height"]), int(shape["width"])

    def column(self, name: str) -> np.ndarray:
        col = self.table.column(name).to_pylist()
        return np.asarray(col, dtype=np.float32)

    def instructions(self) -> list[str]:
        return [self.tasks[i] for i in self.table.column("task_index").to_pylist()]

    # The per-frame columns, converted once: parity reads them for every pass.
    @cached_property
    def texts(self) -> list[str]:
        """Each row's instruction (its task's text)."""
        return self.instructions()

    @cached_property
    def frame_times_ns(self) -> np.ndarray:
        """Each row's time, as the executor streams it."""
        return timestamps_ns(np.asarray(self.table.column("timestamp").to_pylist(), np.float64))

    @cached_property
    def state(self) -> np.ndarray:
        """`[N, 16]` joints, rad."""
        return self.column("observation.state")

    @cached_property
    def tactile_raw(self) -> np.ndarray:
        """`[N, 204]` tactile samples as recorded."""
        return self.column("observation.tactile")

    def jpeg(self, camera: str, row: int) -> bytes:
        return self.table.column(f"observation.images.{camera}")[row].as_py()["bytes"]


def _task_text(row: dict) -> str:
    for key in ("task", "__index_level_0__"):
        if isinstance(row.get(key), str):
            return row[key]
    raise SystemExit(f"meta/tasks.parquet: no task text in {row}")


def episode_slices(episode_index: np.ndarray) -> list[slice]:
    """Contiguous row ranges of each episode (the dataset keeps episodes whole)."""
    cuts = np.flatnonzero(np.diff(episode_index)) + 1
    bounds = [0, *cuts.tolist(), len(episode_index)]
    return [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:])]


def timestamps_ns(ts_s: np.ndarray) -> np.ndarray:
    """Frame times as the executor would stream them (ns, from the dataset's seconds)."""
    return np.rint(np.asarray(ts_s, np.float64) * 1e9).astype(np.int64)


def tactile_windows(raw: np.ndarray, ts_ns: np.ndarray, tactile: S.TactileSpec) -> np.ndarray:
    """Features of every frame of one episode, each over its own causal window."""
    out = np.empty((len(raw), S.TACTILE_FEATURES), np.float32)
    for t in range(len(raw)):
        idx = S.window_indices(ts_ns[: t + 1], t, tactile.window, tactile.sample_rate_hz)
        out[t] = S.tactile_features(raw[idx], tactile)
    return out


def chunk_targets(ds: Dataset, horizon: int, step_period_s: float) -> np.ndarray:
    """`[N, horizon, action_dim]`: for every frame, the executed targets at its chunk's
    step times (`S.resample_targets` within its episode): what the head learns to say."""
    episode = np.asarray(ds.table.column("episode_index").to_pylist(), np.int64)
    ts = np.asarray(ds.table.column("timestamp").to_pylist(), np.float64)
    action = ds.column("action")
    chunk = np.empty((len(ts), horizon, action.shape[1]), np.float32)
    steps = S.chunk_times(horizon, step_period_s)
    for sl in episode_slices(episode):
        t_ep = ts[sl] - ts[sl][0]
        for i, t in enumerate(t_ep):
            chunk[sl.start + i] = S.resample_targets(t_ep, action[sl], t + steps)
    return chunk


def load_frames(ds: Dataset, spec: S.PreprocessSpec, tokenizer: S.InstructionTokens, progress=None) -> Frames:
    """Every frame of `ds`, preprocessed by `spec`."""
    n = ds.table.num_rows
    episode = np.asarray(ds.table.column("episode_index").to_pylist(), np.int64)
    frame = np.asarray(ds.table.column("frame_index").to_pylist(), np.int64)
    ts = np.asarray(ds.table.column("timestamp").to_pylist(), np.float64)
    state = ds.state
    raw_tactile = ds.tactile_raw
    tactile = np.empty((n, S.TACTILE_FEATURES), np.float32)
    for sl in episode_slices(episode):
        tactile[sl] = tactile_windows(raw_tactile[sl], timestamps_ns(ts[sl]), spec.tactile)
    chunk = chunk_targets(ds, spec.horizon, spec.step_period_s)
    images = {}
    for cam in spec.cameras:
        batches = []
        for start in range(0, n, 512):
            rgb = np.stack([S.decode_rgb(ds.jpeg(cam.name, r)) for r in range(start, min(n, start + 512))])
            batches.append(S.image_input(rgb, cam))
            if progress:
                progress(f"decoded {min(n, start + 512)}/{n} frames of camera {cam.name}")
        images[cam.name] = torch.cat(batches)
    token_cache: dict[str, np.ndarray] = {}
    tokens = np.stack([token_cache.setdefault(text, tokenizer(text)) for text in ds.texts])
    b_tac = ds.column("b_tac").copy()
    b_tac[:, :136] *= np.float32(spec.tactile.scale)
    y_value = np.nan_to_num(ds.column("y_value"), nan=0.0)
    return Frames(
        images=images,
        tokens=torch.from_numpy(tokens),
        joints=torch.from_numpy(S.normalise_joints(state, spec.norm)),
        tactile=torch.from_numpy(tactile),
        chunk=torch.from_numpy(S.normalise_actions(chunk, spec.norm, state)),
        m=torch.from_numpy(ds.column("m")),
        y_value=torch.from_numpy(y_value),
        y_risk=torch.from_numpy(ds.column("y_risk")),
        b_tac=torch.from_numpy(b_tac),
        episode=episode,
        frame=frame,
    )


def normalisation_from_stats(stats: dict, std_floor: float, relative: tuple[tuple[int, ...], ...] = (),
                             ds: "Dataset | None" = None, horizon: int = S.HORIZON,
                             step_period_s: float = 1.1 / 16) -> S.Normalisation:
    """Joint and action statistics from `meta/stats.json`; a standard deviation below
    `std_floor` (an actuator the demonstrations never move) is raised to it, so that
    normalised values stay bounded. With `relative` actions the action statistics are
    those of what the head is trained on: the offsets `chunk[t, k] - reference(state[t])`
    over every frame of `ds` and every step `k` of its chunk (offsets grow with the lag,
    so the zero-lag `action[t] - reference(state[t])` alone would under-state them)."""

    def mean_std(key: str, n: int):
        if key not in stats:
            raise SystemExit(f"meta/stats.json has no '{key}'; rebuild the dataset with tacsushi-dataset")
        mean = np.asarray(stats[key]["mean"], np.float32).reshape(n)
        std = np.maximum(np.asarray(stats[key]["std"], np.float32).reshape(n), np.float32(std_floor))
        return mean, std

    jm, js = mean_std("observation.state", S.JOINTS)
    am, as_ = mean_std("action", S.ACTION_DIM)
    if any(relative):
        if ds is None:
            raise ValueError("relative actions need the dataset for their offsets' statistics")
        probe = S.Normalisation(jm, js, np.zeros(S.ACTION_DIM, np.float32), np.ones(S.ACTION_DIM, np.float32), relative)
        offsets = S.normalise_actions(chunk_targets(ds, horizon, step_period_s), probe, ds.state)
        offsets = offsets.reshape(-1, offsets.shape[-1]).astype(np.float64)
        am = offsets.mean(0).astype(np.float32)
        as_ = np.maximum(offsets.std(0), std_floor).astype(np.float32)
    return S.Normalisation(jm, js, am, as_, tuple(relative))
