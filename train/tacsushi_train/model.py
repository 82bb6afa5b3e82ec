"""The paper's policy at small scale, split at the four graph boundaries of
`models/FORMAT.md`, plus the training-only action encoder and consequence decoder.

Deployed path (exported, one ONNX graph each):

* `Backbone` f(I, l, q) -> h_v: a strided conv encoder per camera with global average
  pooling, a token embedding averaged over non-pad tokens, a joint MLP; concatenated and
  projected to `D_v`. (The paper's backbone is Cosmos3-Nano; this is a stand-in of the
  same signature, trained from scratch.)
* `TactileEncoder` E(tau) -> h_tau: an MLP over the 204 window features.
* `GateFusion` (Eq. 1): g = sigmoid(W_g [h_v; h_tau]), h_f = LN(h_v + g * W_tau h_tau),
  or `ConcatFusion`: h_f = [h_v; h_tau].
* `ActionHead` A(h_f) -> `[B, 16, 13]`, normalised actuator targets.

Training only (never exported):

* `ActionEncoder` e_a = E_a(a*, q): the demonstrated chunk with the current joints.
* `ConsequenceDecoder` U(h_f, e_a) -> progress v, risk r and the 138-value tactile
  summary b. Future RGB is not predicted (lambda_vis = 0): the sim's camera carries
  little the tactile summary does not.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .spec import ACTION_DIM, HORIZON, JOINTS, TACTILE_FEATURES

B_TAC = 138


@dataclass(frozen=True)
class ModelConfig:
    """Sizes and the fusion kind; stored in the checkpoint."""

    fusion: str = "gate"  # "gate" | "concat"
    vocab_size: int = 112
    pad_id: int = 0
    cameras: tuple[str, ...] = ("workspace",)
    d_v: int = 128
    d_tau: int = 64
    d_token: int = 32
    d_hidden: int = 256
    horizon: int = HORIZON
    action_dim: int = ACTION_DIM

    @property
    def d_f(self) -> int:
        return self.d_v if self.fusion == "gate" else self.d_v + self.d_tau


class CameraEncoder(nn.Module):
    def __init__(self, out: int = 64):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(3, 16, 5, stride=2, padding=2),
            nn.ReLU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(32, out, 3, stride=2, padding=1),
            nn.ReLU(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).mean(dim=(2, 3))


class Backbone(nn.Module):
    """f(images..., tokens, joints) -> h_v; one image argument per camera, in order."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.cams = nn.ModuleList([CameraEncoder() for _ in cfg.cameras])
        self.embed = nn.Embedding(cfg.vocab_size, cfg.d_token)
        self.joints = nn.Sequential(nn.Linear(JOINTS, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU())
        self.proj = nn.Sequential(nn.Linear(64 * len(cfg.cameras) + cfg.d_token + 64, cfg.d_v), nn.ReLU(), nn.Linear(cfg.d_v, cfg.d_v))

    def forward(self, *args: torch.Tensor) -> torch.Tensor:
        *images, tokens, joints = args
        feats = [enc(img) for enc, img in zip(self.cams, images)]
        mask = (tokens != self.cfg.pad_id).to(torch.float32).unsqueeze(-1)
        text = (self.embed(tokens) * mask).sum(1) / mask.sum(1).clamp(min=1.0)
        return self.proj(torch.cat([*feats, text, self.joints(joints)], dim=-1))


class TactileEncoder(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(TACTILE_FEATURES, 128), nn.ReLU(), nn.Linear(128, cfg.d_tau))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)


class GateFusion(nn.Module):
    """Eq. (1): h_f = LN(h_v + sigmoid(W_g [h_v; h_tau]) * W_tau h_tau), per feature."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.gate = nn.Linear(cfg.d_v + cfg.d_tau, cfg.d_v)
        self.w_tau = nn.Linear(cfg.d_tau, cfg.d_v, bias=False)
        self.norm = nn.LayerNorm(cfg.d_v)

    def forward(self, h_v: torch.Tensor, h_tau: torch.Tensor) -> torch.Tensor:
        g = torch.sigmoid(self.gate(torch.cat([h_v, h_tau], dim=-1)))
        return self.norm(h_v + g * self.w_tau(h_tau))


class ConcatFusion(nn.Module):
    def forward(self, h_v: torch.Tensor, h_tau: torch.Tensor) -> torch.Tensor:
        return torch.cat([h_v, h_tau], dim=-1)


class ActionHead(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.net = nn.Sequential(
            nn.Linear(cfg.d_f, cfg.d_hidden), nn.ReLU(), nn.Linear(cfg.d_hidden, cfg.d_hidden), nn.ReLU(),
            nn.Linear(cfg.d_hidden, cfg.horizon * cfg.action_dim),
        )

    def forward(self, h_f: torch.Tensor) -> torch.Tensor:
        return self.net(h_f).view(-1, self.cfg.horizon, self.cfg.action_dim)


class ActionEncoder(nn.Module):
    """E_a(a*, q): the demonstrated (normalised) chunk and the normalised joints."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(cfg.horizon * cfg.action_dim + JOINTS, 128), nn.ReLU(), nn.Linear(128, 128))

    def forward(self, chunk: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([chunk.flatten(1), joints], dim=-1))


class ConsequenceDecoder(nn.Module):
    """U(h_f, e_a) -> (v, r, b): progress and risk in [0, 1], the tactile summary."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(cfg.d_f + 128, 256), nn.ReLU(), nn.Linear(256, 2 + B_TAC))

    def forward(self, h_f: torch.Tensor, e_a: torch.Tensor):
        out = self.net(torch.cat([h_f, e_a], dim=-1))
        v = torch.sigmoid(out[:, 0])
        r = torch.sigmoid(out[:, 1])
        return v, r, out[:, 2:]


class Policy(nn.Module):
    """The four deployed parts and the two training-only ones."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = Backbone(cfg)
        self.tactile = TactileEncoder(cfg)
        self.fusion = GateFusion(cfg) if cfg.fusion == "gate" else ConcatFusion()
        self.head = ActionHead(cfg)
        self.action_encoder = ActionEncoder(cfg)
        self.decoder = ConsequenceDecoder(cfg)

    def fused(self, images: list[torch.Tensor], tokens: torch.Tensor, joints: torch.Tensor, tactile: torch.Tensor):
        return self.fusion(self.backbone(*images, tokens, joints), self.tactile(tactile))

    def forward(self, images, tokens, joints, tactile) -> torch.Tensor:
        """The deployed path: normalised chunk `[B, horizon, action_dim]`."""
        return self.head(self.fused(images, tokens, joints, tactile))
