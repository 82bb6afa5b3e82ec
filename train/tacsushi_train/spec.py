"""The preprocessing specification, as training computes it.

`models/FORMAT.md` is the written specification; the server implements it in Rust
(`models/src/camera.rs`, `models/src/tactile.rs`, `models/src/text.rs`,
`proto/src/tactile.rs`) and this module implements the same rules for training, so
that a model sees in training exactly what it sees when served. `train/parity.py`
checks that the two agree, output for output, on recorded frames.

Each function is one step of the observation path:

* `decode_rgb`: JPEG/PNG decode by the server's own decoder (`tacsushi-image-decode`, the
  `image` crate over a pipe: Pillow's libjpeg-turbo differs by a level here and there,
  which a trained model turns into 1e-4 rad of skew).
* `image_input`: bilinear resize with half-pixel centres and
  edge clamping (`torch.nn.functional.interpolate(mode="bilinear",
  align_corners=False, antialias=False)`, the server's filter), scale to [0, 1],
  per-channel normalisation, planar `[3, H, W]`.
* `tokens`: the package's Hugging Face tokenizer, `encode(text, add_special_tokens)`,
  padded with `pad_id` to `max_tokens`; longer instructions are refused (or cut, when
  the package truncates).
* `normalise_joints`, `denormalise_actions`: `(x - mean) / std` and `a * std + mean`
  with the manifest's statistics.
* `window_indices`, `tactile_features`: the causal tactile window at the package's
  sample rate (nearest sample to each grid time, ties to the older one) and its
  `[now, peak, mean] * scale` magnitudes.
* `chunk_times`: when each chunk step is due, relative to the observation (step `j`
  at `(j + 1) * step_period_s`, as the executor plays it).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

TACTILE_TIPS = ("ff", "mf", "rf", "th")
TAXELS_PER_TIP = 17
TACTILE_AXES = 3
TAXELS = len(TACTILE_TIPS) * TAXELS_PER_TIP  # 68
TACTILE_CHANNELS = TAXELS * TACTILE_AXES  # 204
TACTILE_FEATURES = 3 * TAXELS  # now, peak, mean
JOINTS = 16
HORIZON = 16
ACTION_DIM = 13


@dataclass(frozen=True)
class CameraSpec:
    """One `[[cameras]]` entry."""

    name: str
    height: int
    width: int
    input: str
    resize: tuple[int, int]
    mean: tuple[float, float, float]
    std: tuple[float, float, float]


@dataclass(frozen=True)
class TactileSpec:
    """The `[tactile]` section."""

    window: int
    scale: float
    sample_rate_hz: float | None
    baseline: tuple[float, ...] | None = None


@dataclass(frozen=True)
class TokenizerSpec:
    """The `[tokenizer]` section, with the tokenizer file's path."""

    file: Path
    max_tokens: int
    pad_id: int
    max_instruction_bytes: int
    add_special_tokens: bool = True
    truncate: bool = False


@dataclass(frozen=True)
class Normalisation:
    """The `[normalization]` section."""

    joint_mean: np.ndarray
    joint_std: np.ndarray
    action_mean: np.ndarray
    action_std: np.ndarray
    # Per actuator, the joint indices whose summed positions its actions are offsets
    # from (the manifest's `relative_to`); empty: absolute. The action statistics are
    # then the offsets'.
    relative: tuple[tuple[int, ...], ...] = ()


@dataclass(frozen=True)
class PreprocessSpec:
    """Everything a model package fixes about its inputs and outputs."""

    cameras: tuple[CameraSpec, ...]
    tactile: TactileSpec
    tokenizer: TokenizerSpec
    norm: Normalisation
    horizon: int = HORIZON
    action_dim: int = ACTION_DIM
    step_period_s: float = 1.1 / 16
    joint_names: tuple[str, ...] = field(default_factory=tuple)
    actuator_names: tuple[str, ...] = field(default_factory=tuple)

    @staticmethod
    def from_package(pkg: Path) -> "PreprocessSpec":
        """Reads `pkg/manifest.toml`."""
        pkg = Path(pkg)
        m = tomllib.loads((pkg / "manifest.toml").read_text())
        n = m["normalization"]
        t = m["tactile"]
        tok = m["tokenizer"]
        return PreprocessSpec(
            cameras=tuple(
                CameraSpec(c["name"], c["height"], c["width"], c["input"], tuple(c["resize"]), tuple(c["mean"]), tuple(c["std"]))
                for c in m["cameras"]
            ),
            tactile=TactileSpec(
                t["window"], t["scale"], t.get("sample_rate_hz"), tuple(t["baseline"]) if "baseline" in t else None
            ),
            tokenizer=TokenizerSpec(
                pkg / tok["file"],
                tok["max_tokens"],
                tok["pad_id"],
                tok["max_instruction_bytes"],
                tok.get("add_special_tokens", True),
                tok.get("truncate", False),
            ),
            norm=Normalisation(
                np.asarray(n["joint_mean"], np.float32),
                np.asarray(n["joint_std"], np.float32),
                np.asarray(n["action_mean"], np.float32),
                np.asarray(n["action_std"], np.float32),
                tuple(tuple(m["robot"]["joint_names"].index(j) for j in a.get("relative_to", ())) for a in m["robot"]["actuators"]),
            ),
            horizon=m["chunk"]["horizon"],
            action_dim=m["chunk"]["action_dim"],
            step_period_s=m["chunk"]["step_period_s"],
            joint_names=tuple(m["robot"]["joint_names"]),
            actuator_names=tuple(a["name"] for a in m["robot"]["actuators"]),
        )


# --- images -------------------------------------------------------------------------


REPO = Path(__file__).resolve().parents[2]


class ServerDecoder:
    """`tacsushi-image-decode` as a subprocess: frames decoded exactly as the server does.

    The binary is `$TACSUSHI_IMAGE_DECODE`, else the release or debug build in the
    repository's `target/`. [`close`](ServerDecoder.close) ends the child (and is
    registered at exit for the module's shared decoder)."""

    def __init__(self, binary: Path | None = None):
        import os
        import subprocess

        if binary is None:
            env = os.environ.get("TACSUSHI_IMAGE_DECODE")
            candidates = [Path(env)] if env else [REPO / "target" / d / "tacsushi-image-decode" for d in ("release", "debug")]
            binary = next((c for c in candidates if c.is_file()), None)
            if binary is None:
                raise SystemExit(
                    f"tacsushi-image-decode not found ({', '.join(map(str, candidates))}): build it with "
                    "`cargo build --release -p tacsushi-dataset`, or set TACSUSHI_IMAGE_DECODE"
                )
        self.binary = Path(binary).resolve()
        self.proc = subprocess.Popen([str(self.binary)], stdin=subprocess.PIPE, stdout=subprocess.PIPE)

    def _gone(self, what: str) -> RuntimeError:
        code = self.proc.poll()
        status = "is still running" if code is None else f"exited with status {code}"
        return RuntimeError(f"{self.binary} {what}; it {status} (its error, if any, is above on stderr)")

    def _read(self, n: int, what: str) -> bytes:
        data = self.proc.stdout.read(n)
        if len(data) != n:
            raise self._gone(f"answered {len(data)} of the {n} bytes of {what}")
        return data

    def __call__(self, data: bytes) -> np.ndarray:
        p = self.proc
        try:
            p.stdin.write(len(data).to_bytes(4, "little") + data)
            p.stdin.flush()
        except BrokenPipeError:
            raise self._gone("stopped reading frames") from None
        head = self._read(8, "a frame's size")
        w, h = int.from_bytes(head[:4], "little"), int.from_bytes(head[4:], "little")
        if w == 0 or h == 0:
            n = int.from_bytes(self._read(4, "an error's length"), "little")
            raise ValueError(f"the image does not decode: {self._read(n, 'an error').decode(errors='replace')}")
        return np.frombuffer(self._read(w * h * 3, f"a {w}x{h} frame"), np.uint8).reshape(h, w, 3)

    def close(self) -> None:
        """Closes the pipe (the child ends at end of input) and reaps the child."""
        import subprocess

        if self.proc.stdin and not self.proc.stdin.closed:
            try:
                self.proc.stdin.close()
            except BrokenPipeError:
                pass
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        if self.proc.stdout:
            self.proc.stdout.close()


_decoder: ServerDecoder | None = None


def _close_decoder() -> None:
    if _decoder is not None:
        _decoder.close()


def decode_rgb(data: bytes) -> np.ndarray:
    """JPEG or PNG bytes to `[H, W, 3]` uint8 RGB, as the server decodes them."""
    global _decoder
    if _decoder is None or _decoder.proc.poll() is not None:
        if _decoder is None:
            import atexit

            atexit.register(_close_decoder)
        else:
            _decoder.close()  # reap the one that died
        _decoder = ServerDecoder()
    return _decoder(data)


def image_input(rgb: np.ndarray, cam: CameraSpec) -> torch.Tensor:
    """`[N, H, W, 3]` (or `[H, W, 3]`) uint8 at the camera's size to the backbone's
    `[N, 3, h, w]` float32 input: bilinear resize (half-pixel centres, edges clamped,
    no antialiasing), then `(x / 255 - mean) / std` per channel."""
    if rgb.ndim == 3:
        rgb = rgb[None]
    if rgb.shape[1:] != (cam.height, cam.width, 3):
        raise ValueError(f"camera '{cam.name}' expects {cam.width}x{cam.height} RGB, got {rgb.shape[2]}x{rgb.shape[1]}")
    x = torch.from_numpy(np.array(rgb, copy=True)).permute(0, 3, 1, 2).to(torch.float32)
    x = F.interpolate(x, size=tuple(cam.resize), mode="bilinear", align_corners=False, antialias=False)
    mean = torch.tensor(cam.mean, dtype=torch.float32).view(1, 3, 1, 1)
    std = torch.tensor(cam.std, dtype=torch.float32).view(1, 3, 1, 1)
    return (x / 255.0 - mean) / std


# --- instruction --------------------------------------------------------------------


class InstructionTokens:
    """The package's tokenizer with its padding rule."""

    def __init__(self, spec: TokenizerSpec):
        from tokenizers import Tokenizer

        self.spec = spec
        self.tok = Tokenizer.from_file(str(spec.file))
        # The manifest alone decides the length; saved padding/truncation are ignored.
        self.tok.no_padding()
        self.tok.no_truncation()

    def __call__(self, instruction: str) -> np.ndarray:
        s = self.spec
        if not instruction or len(instruction.encode()) > s.max_instruction_bytes:
            raise ValueError(f"instruction must be 1..={s.max_instruction_bytes} bytes")
        ids = self.tok.encode(instruction, add_special_tokens=s.add_special_tokens).ids
        if len(ids) > s.max_tokens:
            if not s.truncate:
                raise ValueError(f"instruction is {len(ids)} tokens, the model takes at most {s.max_tokens}")
            self.tok.enable_truncation(s.max_tokens)
            ids = self.tok.encode(instruction, add_special_tokens=s.add_special_tokens).ids
            self.tok.no_truncation()
        return np.asarray(ids + [s.pad_id] * (s.max_tokens - len(ids)), dtype=np.int64)


# --- joints and actions -------------------------------------------------------------


def normalise_joints(q: np.ndarray, norm: Normalisation) -> np.ndarray:
    return ((np.asarray(q, np.float32) - norm.joint_mean) / norm.joint_std).astype(np.float32)


def relative_reference(actuators: tuple[str, ...], joints: tuple[str, ...]) -> tuple[tuple[int, ...], ...]:
    """The Shadow Hand's relative-action references: a coupled distal actuator (`FFJ0`)
    is an offset from its pair's sum (`FFJ1 + FFJ2`), every other one from its joint."""
    out = []
    for a in actuators:
        names = (a[:-1] + "1", a[:-1] + "2") if a.endswith("J0") else (a,)
        missing = [n for n in names if n not in joints]
        if missing:
            raise ValueError(f"actuator {a}: no joint {missing[0]} among {joints} for its relative reference")
        out.append(tuple(joints.index(n) for n in names))
    return tuple(out)


def action_reference(q: np.ndarray, norm: Normalisation) -> np.ndarray:
    """`[N, action_dim]`: each actuator's reference at raw joints `q` `[N, J]` (0 where absolute)."""
    q = np.asarray(q, np.float32)
    ref = np.zeros((q.shape[0], len(norm.action_mean)), np.float32)
    for k, idx in enumerate(norm.relative):
        for j in idx:
            ref[:, k] += q[:, j]
    return ref


def normalise_actions(a: np.ndarray, norm: Normalisation, q: np.ndarray | None = None) -> np.ndarray:
    """`a` `[N, ..., action_dim]` (rad) to the head's targets; `q` `[N, J]`, the raw joints
    of each row's observation, when the actions are relative."""
    a = np.asarray(a, np.float32)
    if any(norm.relative):
        ref = action_reference(q, norm)
        a = a - ref.reshape(ref.shape[0], *([1] * (a.ndim - 2)), ref.shape[1])
    return ((a - norm.action_mean) / norm.action_std).astype(np.float32)


def denormalise_actions(a: np.ndarray, norm: Normalisation, q: np.ndarray | None = None) -> np.ndarray:
    """The inverse of `normalise_actions`: what the server does to the head's output."""
    a = np.asarray(a, np.float32) * norm.action_std + norm.action_mean
    if any(norm.relative):
        ref = action_reference(q, norm)
        a = a + ref.reshape(ref.shape[0], *([1] * (a.ndim - 2)), ref.shape[1])
    return a.astype(np.float32)


# --- tactile ------------------------------------------------------------------------


def window_indices(timestamps_ns: np.ndarray, newest: int, window: int, sample_rate_hz: float | None) -> list[int]:
    """Indices (oldest first) of the samples the causal window at sample `newest` uses.

    `timestamps_ns` strictly increase. Without a rate: the last `window` samples. With
    one: for grid times `g_k = t - k P`, the sample nearest `g_k` among those at or before
    `t` (ties to the older one); the window stops at the first grid time `P / 2` or more
    before the oldest sample.
    """
    if not sample_rate_hz:
        return list(range(max(0, newest - window + 1), newest + 1))
    period = 1e9 / sample_rate_hz
    # Ages before the newest sample, as the server takes them (exact for any clock origin).
    now = int(timestamps_ns[newest])
    age = lambda j: float(now - int(timestamps_ns[j]))  # noqa: E731
    oldest_age = age(0)
    picks: list[int] = []
    i = newest
    for k in range(window):
        target = k * period
        if target >= oldest_age + 0.5 * period:
            break
        while i > 0 and abs(age(i - 1) - target) <= abs(age(i) - target):
            i -= 1
        picks.append(i)
    return picks[::-1]


def taxel_magnitudes(raw: np.ndarray, baseline: tuple[float, ...] | None) -> np.ndarray:
    """`[..., 204]` raw counts to `[..., 68]` per-taxel magnitudes."""
    r = np.asarray(raw, np.float32)
    if baseline is not None:
        r = r - np.asarray(baseline, np.float32)
    r = r.reshape(*r.shape[:-1], TAXELS, TACTILE_AXES)
    return np.sqrt((r * r).sum(-1))


def tactile_features(window: np.ndarray, spec: TactileSpec) -> np.ndarray:
    """`[n, 204]` raw samples (oldest first, 1 <= n <= W) to the 204 features."""
    m = taxel_magnitudes(window, spec.baseline)
    return (np.concatenate([m[-1], m.max(0), m.mean(0)]) * np.float32(spec.scale)).astype(np.float32)


# --- chunk timing -------------------------------------------------------------------


def chunk_times(horizon: int, step_period_s: float) -> np.ndarray:
    """Seconds after the observation at which each chunk step is due."""
    return (np.arange(horizon, dtype=np.float64) + 1.0) * step_period_s


def resample_targets(times_s: np.ndarray, targets: np.ndarray, at_s: np.ndarray) -> np.ndarray:
    """Linear interpolation of recorded targets `[T, A]` at `at_s`; the last target holds
    past the episode's end."""
    out = np.empty((len(at_s), targets.shape[1]), np.float32)
    for a in range(targets.shape[1]):
        out[:, a] = np.interp(at_s, times_s, targets[:, a])
    return out

