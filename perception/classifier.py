"""Payload classifiers on box crops: light (0), medium (1), heavy (2).

Two heads, as the paper compared (both on a backbone from :mod:`perception.backbones`; the
shipped default is the pretrained EfficientNet-Lite0, standing in for MobileNetV2 and DINOv2):

* :class:`CNNHead` ("mobilenet" style, the paper's MobileNetV2 variant): global-average-pooled
  backbone features (1280-d) -> 4 fully connected layers to a 32-d latent, concatenated with
  the box width and height (m, ``d * w / f``) and distance d (m) -> linear softmax.
* :class:`AttentionHead` ("dino" style, the paper's DINOv2 variant): the backbone's feature-map
  positions are the tokens (4x4 at 128 px crops), projected to 256-d, one single-head
  self-attention block (pre-norm, residual), mean pooling, Linear 256->256, ReLU, dropout 0.4,
  Linear 256->3, softmax.

Inputs: crops uint8 ``(N, 128, 128, 3)`` from :func:`perception.crops.crop_square`, and for
the CNN head ``geom (N, 3)`` = width, height, distance in metres.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

__all__ = [
    "HEADS",
    "AttentionHead",
    "CNNHead",
    "PayloadClassifier",
    "crops_to_input",
    "geom_features",
]

CROP_SIZE = 128
HEADS = ("cnn", "attention")
# Scale of the geometric inputs (so that they are O(1)): width, height ~0.5 m, distance ~2 m.
_GEOM_SCALE = torch.tensor([0.5, 0.5, 2.0])


def crops_to_input(crops: np.ndarray) -> torch.Tensor:
    """uint8 ``(N, S, S, 3)`` -> float ``(N, 3, S, S)`` in [0, 1]."""
    x = torch.from_numpy(np.array(crops, dtype=np.uint8, copy=True))
    if x.ndim == 3:
        x = x[None]
    return x.permute(0, 3, 1, 2).float().div_(255.0)


def geom_features(width_m, height_m, distance_m) -> torch.Tensor:
    """``(N, 3)`` float tensor of width, height, distance (m); NaN -> 0."""
    g = torch.tensor(np.stack([width_m, height_m, distance_m], -1), dtype=torch.float32)
    return torch.nan_to_num(g.reshape(-1, 3), nan=0.0)


class CNNHead(nn.Module):
    """Pooled features -> 4 FC layers -> 32-d latent ++ (w, h, d) -> linear softmax."""

    def __init__(self, channels: int = 1280) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(channels, 256),
            nn.ReLU(),
            nn.Linear(256, 128),
            nn.ReLU(),
            nn.Linear(128, 64),
            nn.ReLU(),
            nn.Linear(64, 32),
            nn.ReLU(),
        )
        self.out = nn.Linear(32 + 3, 3)

    def forward(self, fmap: torch.Tensor, geom: torch.Tensor) -> torch.Tensor:
        pooled = fmap.float() if fmap.ndim == 2 else fmap.float().mean(dim=(2, 3))
        z = self.mlp(pooled)
        return self.out(torch.cat([z, geom / _GEOM_SCALE], 1))


class AttentionHead(nn.Module):
    """Tokens -> one single-head attention block -> mean pool -> MLP (dropout 0.4) -> 3."""

    def __init__(self, channels: int = 1280, dim: int = 256, tokens: int = 16) -> None:
        super().__init__()
        self.proj = nn.Linear(channels, dim)
        self.pos = nn.Parameter(torch.zeros(1, tokens, dim))
        self.norm = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, num_heads=1, batch_first=True)
        self.mlp = nn.Sequential(nn.Linear(dim, 256), nn.ReLU(), nn.Dropout(0.4), nn.Linear(256, 3))

    def forward(self, fmap: torch.Tensor, geom: torch.Tensor | None = None) -> torch.Tensor:
        # (N, C, h, w) feature map, or (N, h*w, C) tokens already
        t = fmap.float() if fmap.ndim == 3 else fmap.float().flatten(2).transpose(1, 2)
        t = self.proj(t)
        if t.shape[1] == self.pos.shape[1]:
            t = t + self.pos
        h = self.norm(t)
        t = t + self.attn(h, h, h, need_weights=False)[0]
        return self.mlp(t.mean(dim=1))


def make_head(kind: str, channels: int = 1280) -> nn.Module:
    """A fresh head by name (``"cnn"`` or ``"attention"``)."""
    if kind == "cnn":
        return CNNHead(channels)
    if kind == "attention":
        return AttentionHead(channels)
    from exolift.perception.backbones import BackboneError

    raise BackboneError(f"unknown classifier head {kind!r}; use one of {', '.join(HEADS)}")


class PayloadClassifier(nn.Module):
    """Backbone (tap ``head``) + payload head."""

    def __init__(self, backbone: nn.Module, head: nn.Module) -> None:
        super().__init__()
        self.backbone = backbone
        self.head = head

    def forward(self, x: torch.Tensor, geom: torch.Tensor) -> torch.Tensor:
        return self.head(self.backbone(x)["head"], geom)

    @torch.no_grad()
    def predict(self, crops: np.ndarray, geom: torch.Tensor) -> np.ndarray:
        """Class probabilities ``(N, 3)`` of uint8 crops."""
        self.eval()
        return F.softmax(self(crops_to_input(crops), geom), dim=1).numpy()
