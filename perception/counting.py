"""A payload model that counts what it sees: an item-mass density map inside the box crop.

Density-map counting (Lempitsky & Zisserman 2010, "Learning to count objects in images",
NeurIPS): the model predicts, on the 16x16 stride-8 grid of the 128 px box crop, how many kg of
content items each cell shows; the map's sum plus a learned shell mass is the box's mass, and
its class follows from the class limits (7.5, 12.5 kg). The training targets come from the
dataset's per-item segmentation (``DatasetConfig.item_masks``): each item's mass is spread
evenly over the pixels where it is seen (translucent shells seen through), summed per cell.
Items hidden behind other items or opaque walls have no pixels: the model can only learn
their mass from context, so opaque boxes stay a guess (honestly so).

Network: the frozen pretrained backbone (:mod:`perception.backbones`, the same as the
classifier heads), its stride-8 and stride-16 taps merged FPN-style, with the box's metric
width, height and distance (``geom_features``) as three constant input planes (an item's
size in the crop means a mass only with the box's scale); two 3x3 conv layers; outputs: the
density (softplus, kg per cell) and, as an auxiliary target, the item kind per cell (none,
plate, dumbbell, kettlebell). Loss: Huber on the total mass (1 kg), squared error of the
density map, 0.2 x cross entropy of the kinds.

Class probabilities: the predicted mass m is taken as Gaussian with the sd sigma of the
validation residuals (``counting.json``), p(class) = the mass of N(m, sigma) between the
class limits; the pipeline's abstain rule (top probability < 0.5) then abstains near a limit.

Train (about 6 min on one core for ~2500 crops; the data command in ``counting.json``)::

    python -m exolift.perception.counting --data /tmp/count/train --out assets/perception
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from exolift.errors import InvalidInputError

__all__ = [
    "COUNTING_META",
    "COUNTING_WEIGHTS",
    "GRID",
    "CountingModel",
    "ItemDensityHead",
    "class_probabilities",
    "density_targets",
    "train_counting",
]

COUNTING_WEIGHTS = "counting_density.pt"
COUNTING_META = "counting.json"
GRID = 16
"""Density grid side (stride 8 of the 128 px crop)."""
KINDS = ("none", "plate", "dumbbell", "kettlebell")
LIMITS_KG = (7.5, 12.5)


class ItemDensityHead(nn.Module):
    """s8 (40 ch) + upsampled s16 (112 ch) + 3 geometry planes -> density and item kind."""

    def __init__(self, c8: int = 40, c16: int = 112, width: int = 64) -> None:
        super().__init__()
        self.lat8 = nn.Conv2d(c8, width, 1)
        self.lat16 = nn.Conv2d(c16, width, 1)
        self.trunk = nn.Sequential(
            nn.Conv2d(width + 3, width, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(width, width, 3, padding=1),
            nn.ReLU(),
        )
        self.density = nn.Conv2d(width, 1, 1)
        self.kind = nn.Conv2d(width, len(KINDS), 1)
        self.shell_kg = nn.Parameter(torch.tensor(1.1))
        nn.init.constant_(self.density.bias, -4.0)

    def forward(self, s8: torch.Tensor, s16: torch.Tensor, geom: torch.Tensor):
        x = self.lat8(s8.float()) + F.interpolate(
            self.lat16(s16.float()), size=s8.shape[-2:], mode="nearest"
        )
        g = (geom / torch.tensor([0.5, 0.5, 2.0]))[:, :, None, None].expand(-1, -1, *x.shape[-2:])
        x = self.trunk(torch.cat([F.relu(x), g], 1))
        dens = F.softplus(self.density(x)[:, 0])
        total = dens.sum(dim=(1, 2)) + self.shell_kg
        return total, dens, self.kind(x)


def density_targets(item_maps: np.ndarray, metas: list[dict], grid: int = GRID):
    """Per-cell visible item mass (kg) and majority item kind from per-item pixel maps.

    Args:
        item_maps: uint8 ``(N, S, S)``: k + 1 where item k of the crop's box is seen.
        metas: each crop's label with ``items`` (kind, mass_kg) in item order.

    Returns:
        ``(density (N, grid, grid) float32, kind (N, grid, grid) int64)``; ``density`` sums,
        per crop, to the mass of the items with at least one visible pixel.
    """
    n, s = item_maps.shape[:2]
    if s % grid:
        raise InvalidInputError(f"crop side {s} is not a multiple of the grid {grid}")
    cell = s // grid
    dens = np.zeros((n, grid, grid), np.float32)
    kind = np.zeros((n, grid, grid), np.int64)
    for i, (m, meta) in enumerate(zip(item_maps, metas, strict=True)):
        per_px = np.zeros(s * s, np.float64)
        kind_px = np.zeros(s * s, np.int64)
        flat = m.reshape(-1).astype(np.int64)
        counts = np.bincount(flat, minlength=len(meta["items"]) + 1)
        for k, item in enumerate(meta["items"]):
            if counts[k + 1]:
                sel = flat == k + 1
                per_px[sel] = item["mass_kg"] / counts[k + 1]
                kind_px[sel] = KINDS.index(item["kind"])
        dens[i] = per_px.reshape(grid, cell, grid, cell).sum(axis=(1, 3))
        blocks = (
            kind_px.reshape(grid, cell, grid, cell).transpose(0, 2, 1, 3).reshape(grid, grid, -1)
        )
        for a in range(grid):
            for b in range(grid):
                kind[i, a, b] = np.bincount(blocks[a, b], minlength=len(KINDS)).argmax()
    return dens, kind


def class_probabilities(mass_kg: np.ndarray, sigma_kg: float) -> np.ndarray:
    """``(N, 3)``: the mass of N(m, sigma) below 7.5, between 7.5 and 12.5, above 12.5 kg."""
    from scipy.stats import norm

    m = np.asarray(mass_kg, np.float64)[:, None]
    lo, hi = LIMITS_KG
    c = norm.cdf(np.array([lo, hi])[None, :], loc=m, scale=float(sigma_kg))
    return np.concatenate([c[:, :1], c[:, 1:] - c[:, :1], 1.0 - c[:, 1:]], axis=1)


@torch.no_grad()
def crop_features(backbone, crops: np.ndarray, batch: int = 64):
    """Stride-8 and stride-16 features of uint8 crops (float16)."""
    from exolift.perception.classifier import crops_to_input

    s8, s16 = [], []
    for i in range(0, len(crops), batch):
        f = backbone(crops_to_input(crops[i : i + batch]))
        s8.append(f["s8"].half())
        s16.append(f["s16"].half())
    return torch.cat(s8), torch.cat(s16)


def _geom(metas: list[dict]) -> torch.Tensor:
    from exolift.perception.classifier import geom_features

    return geom_features(
        [m["width_m"] for m in metas], [m["height_m"] for m in metas], [m["depth_m"] for m in metas]
    )


def _predict(head, s8, s16, geom, batch: int = 256) -> np.ndarray:
    head.eval()
    with torch.no_grad():
        return torch.cat(
            [
                head(s8[i : i + batch], s16[i : i + batch], geom[i : i + batch])[0]
                for i in range(0, len(s8), batch)
            ]
        ).numpy()


def train_counting(
    crops: np.ndarray, items: np.ndarray, metas: list[dict], *, seed: int = 0, epochs: int = 40
) -> tuple[ItemDensityHead, dict]:
    """Train the density head on frozen features (mirror images added); every 7th scene is
    validation (early stopping on its mean absolute mass error, patience 8)."""
    from exolift.perception.backbones import load_backbone
    from exolift.vocabulary import payload_class

    torch.manual_seed(seed)
    t0 = time.perf_counter()
    val = np.array([m["scene"] % 7 == 6 for m in metas], bool)
    tr, va = np.nonzero(~val)[0], np.nonzero(val)[0]
    backbone = load_backbone(upto="s16").eval()
    dens, kind = density_targets(items, metas)
    c_tr = np.concatenate([crops[tr], crops[tr][:, :, ::-1]])
    d_tr = torch.from_numpy(np.concatenate([dens[tr], dens[tr][:, :, ::-1]]).copy())
    k_tr = torch.from_numpy(np.concatenate([kind[tr], kind[tr][:, :, ::-1]]).copy())
    m_tr = [metas[i] for i in tr] * 2
    y_tr = torch.tensor([m["mass_kg"] for m in m_tr], dtype=torch.float32)
    g_tr = _geom(m_tr)
    s8, s16 = crop_features(backbone, c_tr)
    v8, v16 = crop_features(backbone, crops[va])
    m_va = [metas[i] for i in va]
    g_va, y_va = _geom(m_va), np.array([m["mass_kg"] for m in m_va])
    head = ItemDensityHead()
    opt = torch.optim.AdamW(head.parameters(), lr=2e-3, weight_decay=1e-3)
    steps = epochs * math.ceil(len(y_tr) / 64)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=2e-3, total_steps=steps)
    gen = torch.Generator().manual_seed(seed)
    best, best_mae, since, hist = None, math.inf, 0, []
    for epoch in range(epochs):
        head.train()
        perm = torch.randperm(len(y_tr), generator=gen)
        for i in range(0, len(y_tr), 64):
            b = perm[i : i + 64]
            g = g_tr[b] * (1 + 0.05 * torch.randn(len(b), 3, generator=gen))
            total, d, k = head(s8[b], s16[b], g)
            loss = (
                F.huber_loss(total, y_tr[b], delta=1.0)
                + ((d - d_tr[b]) ** 2).sum(dim=(1, 2)).mean()
                + 0.2 * F.cross_entropy(k, k_tr[b])
            )
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        mae = float(np.abs(_predict(head, v8, v16, g_va) - y_va).mean()) if len(va) else 0.0
        hist.append({"epoch": epoch + 1, "val_mae_kg": mae})
        if mae < best_mae:
            best_mae, since = mae, 0
            best = {k: v.detach().clone() for k, v in head.state_dict().items()}
        else:
            since += 1
            if since >= 8:
                break
    if best is not None:
        head.load_state_dict(best)
    pred = _predict(head, v8, v16, g_va)
    resid = pred - y_va
    sigma = float(np.sqrt(np.mean(resid**2))) if len(va) else 1.0
    cls_true = np.array([payload_class(m) for m in y_va])
    cls_pred = class_probabilities(pred, sigma).argmax(1)
    metrics = {
        "train_crops": int(len(tr)),
        "val_crops": int(len(va)),
        "val_mae_kg": float(np.abs(resid).mean()),
        "val_rmse_kg": sigma,
        "val_accuracy": float((cls_true == cls_pred).mean()) if len(va) else None,
        "sigma_kg": sigma,
        "epochs_run": len(hist),
        "history": hist,
        "train_s": time.perf_counter() - t0,
    }
    return head.eval(), metrics


class CountingModel:
    """The shipped density head with its backbone; predicts masses and class probabilities."""

    def __init__(self, folder: Path | None = None) -> None:
        from exolift.perception.backbones import load_backbone
        from exolift.perception.models import _state, default_weights_dir

        folder = Path(folder) if folder is not None else default_weights_dir()
        self.head = ItemDensityHead()
        self.head.load_state_dict(_state(folder / COUNTING_WEIGHTS))  # checksum-verified
        self.head.eval()
        meta = json.loads((folder / COUNTING_META).read_text())
        self.sigma_kg = float(meta["sigma_kg"])
        self.backbone = load_backbone(upto="s16").eval()

    def predict(self, crops: np.ndarray, geom: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """``(mass_kg (N,), class probabilities (N, 3))`` of uint8 128 px crops."""
        s8, s16 = crop_features(self.backbone, crops)
        mass = _predict(self.head, s8, s16, geom)
        return mass, class_probabilities(mass, self.sigma_kg)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m exolift.perception.counting",
        description="Train the item-density counting model on crops with item masks.",
    )
    ap.add_argument("--data", type=Path, required=True, help="prefix of <data>.npz / .json")
    ap.add_argument("--out", type=Path, required=True, help="weights folder (with SHA256SUMS)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--data-command", default="", help="recorded: how --data was rendered")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    z = np.load(str(args.data) + ".npz")
    metas = json.loads(Path(str(args.data) + ".json").read_text())
    head, metrics = train_counting(
        z["crops"], z["items"], metas, seed=args.seed, epochs=args.epochs
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.save(
        {k: v.half() if v.is_floating_point() else v for k, v in head.state_dict().items()},
        out / COUNTING_WEIGHTS,
    )
    from exolift.perception.calibration import _sha

    digest = _sha(out / COUNTING_WEIGHTS)
    sums = out / "SHA256SUMS"
    lines = [
        ln
        for ln in (sums.read_text().splitlines() if sums.is_file() else [])
        if ln.strip() and not ln.endswith("  " + COUNTING_WEIGHTS)
    ]
    sums.write_text("".join(ln + "\n" for ln in lines) + f"{digest}  {COUNTING_WEIGHTS}\n")
    meta = {
        "method": "item-mass density map (Lempitsky & Zisserman 2010) on frozen backbone features",
        "sigma_kg": metrics["sigma_kg"],
        "weights_sha256": digest,
        "command": f"python -m exolift.perception.counting --data {args.data} --out {args.out} "
        f"--seed {args.seed} --epochs {args.epochs}",
        "data_command": args.data_command,
        "metrics": metrics,
    }
    (out / COUNTING_META).write_text(json.dumps(meta, indent=2) + "\n")
    print(json.dumps({k: v for k, v in metrics.items() if k != "history"}, indent=1))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
