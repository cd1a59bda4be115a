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

Metric scale (``scale="cube"``, the shipped model since the second training): an item's mass
is its volume times a density, and its volume is its size in crop pixels cubed times the
crop's metres per pixel cubed. The crop is the square of side 1.1 max(w, h) around the box
(:func:`perception.crops.crop_square`), so the metres per crop pixel are proportional to
``k = max(width_m, height_m)``; the head's per-cell output is multiplied by ``(k / 0.5 m)^3``
and so only has to say how much of the crop's cube each cell's items fill, which does not
depend on the box's size or distance. Without it (``scale="none"``, the first weights) the
network had to learn that cubic law from three constant input planes.

Class probabilities: the predicted mass m is taken as Gaussian with sd
``sqrt(sigma_kg^2 + (sigma_rel m)^2)``, both fitted by maximum likelihood on the validation
residuals (``counting.json``; ``sigma_rel`` 0 in the first weights: the RMSE), p(class) = the
mass of that Gaussian between the class limits; the pipeline's abstain rule (top probability
< 0.5) then abstains near a limit. A relative term is expected: the generator draws each
item's mass per volume from 3100-3900 kg/m^3 (``sim.boxes.ITEM_DENSITY_RANGE_KG_M3``), which
no image shows, so even exact volumes leave an error that grows with the mass.

Train (the data and train commands in ``counting.json``; several ``--data`` prefixes are
concatenated, ``--feature-cache`` keeps the frozen features between runs)::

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
    "fit_sigma",
    "load_training_data",
    "mass_sd",
    "train_counting",
]

COUNTING_WEIGHTS = "counting_density.pt"
COUNTING_META = "counting.json"
GRID = 16
"""Density grid side (stride 8 of the 128 px crop)."""
KINDS = ("none", "plate", "dumbbell", "kettlebell")
LIMITS_KG = (7.5, 12.5)
SCALES = ("none", "cube")
"""How the head's map scales with the box's metric size (module docstring)."""
SCALE_REF_M = 0.5
"""Reference box extent of the ``cube`` scaling, m (a mid-size catalogue box)."""


class ItemDensityHead(nn.Module):
    """s8 (40 ch) + upsampled s16 (112 ch) + 3 geometry planes -> density and item kind."""

    def __init__(self, c8: int = 40, c16: int = 112, width: int = 64, scale: str = "none") -> None:
        super().__init__()
        if scale not in SCALES:
            raise InvalidInputError(f"scale {scale!r} unknown; use one of {', '.join(SCALES)}")
        self.scale = scale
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

    def forward(
        self,
        s8: torch.Tensor,
        s16: torch.Tensor,
        geom: torch.Tensor,
        geom_in: torch.Tensor | None = None,
    ):
        """``geom`` (N, 3) width, height, distance (m) scales the map; ``geom_in`` (default
        ``geom``) is what the input planes show (training perturbs only these)."""
        geom_in = geom if geom_in is None else geom_in
        x = self.lat8(s8.float()) + F.interpolate(
            self.lat16(s16.float()), size=s8.shape[-2:], mode="nearest"
        )
        g = (geom_in / torch.tensor([0.5, 0.5, 2.0]))[:, :, None, None]
        g = g.expand(-1, -1, *x.shape[-2:])
        x = self.trunk(torch.cat([F.relu(x), g], 1))
        dens = F.softplus(self.density(x)[:, 0])
        if self.scale == "cube":
            k = torch.clamp(torch.maximum(geom[:, 0], geom[:, 1]), min=0.05) / SCALE_REF_M
            dens = dens * (k**3)[:, None, None]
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


def mass_sd(mass_kg: np.ndarray, sigma_kg: float, sigma_rel: float = 0.0) -> np.ndarray:
    """The predicted mass's sd, ``sqrt(sigma_kg^2 + (sigma_rel * m)^2)`` (m clipped at 0)."""
    m = np.clip(np.asarray(mass_kg, np.float64), 0.0, None)
    return np.sqrt(float(sigma_kg) ** 2 + (float(sigma_rel) * m) ** 2)


def fit_sigma(pred_kg: np.ndarray, true_kg: np.ndarray) -> tuple[float, float]:
    """``(sigma_kg, sigma_rel)`` maximising the Gaussian likelihood of the residuals (grid
    search, 0.05 kg and 0.005 steps; ``sigma_kg`` >= 0.1 kg)."""
    pred, true = np.asarray(pred_kg, np.float64), np.asarray(true_kg, np.float64)
    if len(pred) < 2:
        raise InvalidInputError(f"fit_sigma needs >= 2 residuals, got {len(pred)}")
    r2 = (pred - true)[None, None, :] ** 2
    a = np.arange(0.1, 6.0, 0.05)[:, None, None]
    b = np.arange(0.0, 0.5, 0.005)[None, :, None]
    var = a**2 + (b * np.clip(pred, 0.0, None)[None, None, :]) ** 2
    nll = (np.log(var) + r2 / var).sum(-1)
    i, j = np.unravel_index(np.argmin(nll), nll.shape)
    return float(a[i, 0, 0]), float(b[0, j, 0])


def class_probabilities(mass_kg: np.ndarray, sigma_kg: float, sigma_rel: float = 0.0) -> np.ndarray:
    """``(N, 3)``: the mass of N(m, sd) below 7.5, between 7.5 and 12.5, above 12.5 kg, with
    sd from :func:`mass_sd` (``sigma_kg`` alone by default)."""
    from scipy.stats import norm

    m = np.asarray(mass_kg, np.float64)[:, None]
    lo, hi = LIMITS_KG
    sd = mass_sd(m, sigma_kg, sigma_rel)
    c = norm.cdf(np.array([lo, hi])[None, :], loc=m, scale=sd)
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


def _features_with_mirror(backbone, crops: np.ndarray, cache: Path | None):
    """Features of the crops and of their mirror images (``(s8, s16, m8, m16)``), read from /
    written to ``cache`` (a ``.pt`` file) when given; the cache is keyed by the crops' bytes."""
    import hashlib

    key = hashlib.sha256(np.ascontiguousarray(crops).tobytes()).hexdigest()
    if cache is not None and Path(cache).is_file():
        blob = torch.load(cache, map_location="cpu", weights_only=True)
        if blob.get("key") == key:
            return blob["s8"], blob["s16"], blob["m8"], blob["m16"]
    s8, s16 = crop_features(backbone, crops)
    m8, m16 = crop_features(backbone, np.ascontiguousarray(crops[:, :, ::-1]))
    if cache is not None:
        Path(cache).parent.mkdir(parents=True, exist_ok=True)
        torch.save({"key": key, "s8": s8, "s16": s16, "m8": m8, "m16": m16}, cache)
    return s8, s16, m8, m16


def train_counting(
    crops: np.ndarray,
    items: np.ndarray,
    metas: list[dict],
    *,
    seed: int = 0,
    epochs: int = 40,
    scale: str = "cube",
    feature_cache: Path | None = None,
    features: tuple | None = None,
    patience: int = 8,
    select_on: str = "all",
) -> tuple[ItemDensityHead, dict]:
    """Train the density head on frozen features (mirror images added); every 7th scene is
    validation (early stopping on its mean absolute mass error, patience 8; ``scene`` is a
    crop's scene index, or ``(dataset, scene)`` when several renders are concatenated, via the
    optional ``part`` key of the labels). ``features``: precomputed ``(s8, s16, mirrored s8,
    mirrored s16)`` of ``crops`` (see :func:`_features_with_mirror`). ``select_on``: the
    validation crops whose mean absolute error picks the epoch, ``"all"`` (the first weights)
    or ``"translucent"`` (the boxes whose contents can be seen; opaque ones are a guess from
    context whose large errors made the choice noisy); the noise model is fitted on all."""
    from exolift.perception.backbones import load_backbone
    from exolift.vocabulary import payload_class

    if scale not in SCALES:
        raise InvalidInputError(f"scale {scale!r} unknown; use one of {', '.join(SCALES)}")
    for key, v in (("epochs", epochs), ("patience", patience)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise InvalidInputError(f"{key} must be a whole number >= 1, got {v!r}")
    if select_on not in ("all", "translucent"):
        raise InvalidInputError(f"select_on {select_on!r} unknown; use all or translucent")
    torch.manual_seed(seed)
    t0 = time.perf_counter()
    val = np.array([m["scene"] % 7 == 6 for m in metas], bool)
    tr, va = np.nonzero(~val)[0], np.nonzero(val)[0]
    backbone = load_backbone(upto="s16").eval()
    dens, kind = density_targets(items, metas)
    f8, f16, m8, m16 = (
        features if features is not None else _features_with_mirror(backbone, crops, feature_cache)
    )
    t_tr = torch.from_numpy(tr)
    s8, s16 = torch.cat([f8[t_tr], m8[t_tr]]), torch.cat([f16[t_tr], m16[t_tr]])
    d_tr = torch.from_numpy(np.concatenate([dens[tr], dens[tr][:, :, ::-1]]).copy())
    k_tr = torch.from_numpy(np.concatenate([kind[tr], kind[tr][:, :, ::-1]]).copy())
    m_tr = [metas[i] for i in tr] * 2
    y_tr = torch.tensor([m["mass_kg"] for m in m_tr], dtype=torch.float32)
    g_tr = _geom(m_tr)
    t_va = torch.from_numpy(va)
    v8, v16 = f8[t_va], f16[t_va]
    m_va = [metas[i] for i in va]
    g_va, y_va = _geom(m_va), np.array([m["mass_kg"] for m in m_va])
    pick = np.array([select_on == "all" or bool(m.get("translucent", True)) for m in m_va], bool)
    head = ItemDensityHead(scale=scale)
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
            # 5 % noise on the input planes (a detector's box errs); the map's metric scale
            # stays the labelled one, so the targets keep their physical meaning
            g_in = g_tr[b] * (1 + 0.05 * torch.randn(len(b), 3, generator=gen))
            g = g_tr[b] if scale == "cube" else g_in
            total, d, k = head(s8[b], s16[b], g, g_in)
            loss = (
                F.huber_loss(total, y_tr[b], delta=1.0)
                + ((d - d_tr[b]) ** 2).sum(dim=(1, 2)).mean()
                + 0.2 * F.cross_entropy(k, k_tr[b])
            )
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        err = np.abs(_predict(head, v8, v16, g_va) - y_va)
        mae = float(err[pick].mean()) if pick.any() else 0.0
        hist.append({"epoch": epoch + 1, "val_mae_kg": float(err.mean()) if len(va) else 0.0})
        if select_on != "all":
            hist[-1][f"val_mae_{select_on}_kg"] = mae
        if mae < best_mae:
            best_mae, since = mae, 0
            best = {k: v.detach().clone() for k, v in head.state_dict().items()}
        else:
            since += 1
            if since >= patience:
                break
    if best is not None:
        head.load_state_dict(best)
    pred = _predict(head, v8, v16, g_va)
    resid = pred - y_va
    sigma, sigma_rel = fit_sigma(pred, y_va) if len(va) >= 2 else (1.0, 0.0)
    cls_true = np.array([payload_class(m) for m in y_va])
    cls_pred = class_probabilities(pred, sigma, sigma_rel).argmax(1)
    metrics = {
        "train_crops": int(len(tr)),
        "val_crops": int(len(va)),
        "val_mae_kg": float(np.abs(resid).mean()),
        "val_rmse_kg": float(np.sqrt(np.mean(resid**2))) if len(va) else None,
        "val_bias_kg": float(resid.mean()) if len(va) else None,
        "val_accuracy": float((cls_true == cls_pred).mean()) if len(va) else None,
        "val_translucent_crops": int(sum(bool(m.get("translucent", True)) for m in m_va)),
        "val_mae_translucent_kg": float(
            np.mean(
                [abs(r) for r, m in zip(resid, m_va, strict=True) if m.get("translucent", True)]
            )
        )
        if len(va)
        else None,
        "select_on": select_on,
        "patience": patience,
        "sigma_kg": sigma,
        "sigma_rel": sigma_rel,
        "scale": scale,
        "epochs_run": len(hist),
        "history": hist,
        "train_s": time.perf_counter() - t0,
    }
    return head.eval(), metrics


class CountingModel:
    """The shipped density head with its backbone; predicts masses and class probabilities.

    ``counting.json`` gives ``sigma_kg``, and for the second weights on ``scale`` (the map's
    metric scaling) and ``sigma_rel``; files without them load as the first weights did
    (``scale="none"``, ``sigma_rel`` 0)."""

    def __init__(self, folder: Path | None = None) -> None:
        from exolift.perception.backbones import load_backbone
        from exolift.perception.models import _state, default_weights_dir

        folder = Path(folder) if folder is not None else default_weights_dir()
        meta = json.loads((folder / COUNTING_META).read_text())
        self.head = ItemDensityHead(scale=str(meta.get("scale", "none")))
        self.head.load_state_dict(_state(folder / COUNTING_WEIGHTS))  # checksum-verified
        self.head.eval()
        self.sigma_kg = float(meta["sigma_kg"])
        self.sigma_rel = float(meta.get("sigma_rel", 0.0))
        self.backbone = load_backbone(upto="s16").eval()

    def predict(self, crops: np.ndarray, geom: torch.Tensor, *, features: bool = False):
        """``(mass_kg (N,), class probabilities (N, 3))`` of uint8 128 px crops, and with
        ``features`` the backbone's ``(s8, s16)`` taps as a third item (for the opacity gate)."""
        s8, s16 = crop_features(self.backbone, crops)
        mass = _predict(self.head, s8, s16, geom)
        prob = class_probabilities(mass, self.sigma_kg, self.sigma_rel)
        return (mass, prob, (s8, s16)) if features else (mass, prob)


def load_training_data(prefixes: list[Path]) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Concatenate ``<prefix>.npz`` (``crops``, ``items``) / ``<prefix>.json`` renders; scene
    indices are made distinct (``scene + 7e6 * part``, a multiple of 7: validation stays every
    7th scene of each render)."""
    crops, items, metas = [], [], []
    for part, prefix in enumerate(prefixes):
        f = Path(str(prefix) + ".npz")
        if not f.is_file():
            raise InvalidInputError(
                f"data {prefix}: {f} not found; render it first (see counting.json data_command)"
            )
        z = np.load(f)
        crops.append(z["crops"])
        items.append(z["items"])
        for m in json.loads(Path(str(prefix) + ".json").read_text()):
            metas.append({**m, "scene": int(m["scene"]) + 7_000_000 * part})
    return np.concatenate(crops), np.concatenate(items), metas


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m exolift.perception.counting",
        description="Train the item-density counting model on crops with item masks.",
    )
    ap.add_argument(
        "--data", type=Path, nargs="+", required=True, help="prefix(es) of <data>.npz / .json"
    )
    ap.add_argument("--out", type=Path, required=True, help="weights folder (with SHA256SUMS)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--scale", choices=SCALES, default="cube", help="metric scaling of the map")
    ap.add_argument(
        "--feature-cache", type=Path, default=None, help="folder caching the frozen features"
    )
    ap.add_argument("--patience", type=int, default=8, help="early-stopping patience, epochs")
    ap.add_argument(
        "--select-on", choices=("all", "translucent"), default="all", help="validation crops"
    )
    ap.add_argument("--data-command", default="", help="recorded: how --data was rendered")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    crops, items, metas = load_training_data(args.data)
    features = None
    if args.feature_cache is not None:  # one cache file per render
        from exolift.perception.backbones import load_backbone

        backbone = load_backbone(upto="s16").eval()
        parts, start = [], 0
        for prefix in args.data:
            n = len(json.loads(Path(str(prefix) + ".json").read_text()))
            cache = Path(args.feature_cache) / (Path(prefix).name + ".pt")
            parts.append(_features_with_mirror(backbone, crops[start : start + n], cache))
            start += n
        features = tuple(torch.cat([p[k] for p in parts]) for k in range(4))
    head, metrics = train_counting(
        crops,
        items,
        metas,
        seed=args.seed,
        epochs=args.epochs,
        scale=args.scale,
        features=features,
        patience=args.patience,
        select_on=args.select_on,
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.save(
        {k: v.half() if v.is_floating_point() else v for k, v in head.state_dict().items()},
        out / COUNTING_WEIGHTS,
    )
    from exolift.perception.models import record_sum

    digest = record_sum(out / COUNTING_WEIGHTS)
    meta = {
        "method": "item-mass density map (Lempitsky & Zisserman 2010) on frozen backbone features",
        "scale": metrics["scale"],
        "sigma_kg": metrics["sigma_kg"],
        "sigma_rel": metrics["sigma_rel"],
        "weights_sha256": digest,
        "command": "python -m exolift.perception.counting --data "
        + " ".join(str(d) for d in args.data)
        + f" --out {args.out} --seed {args.seed} --epochs {args.epochs} --scale {args.scale}"
        + f" --patience {args.patience} --select-on {args.select_on}",
        "data_command": args.data_command,
        "metrics": metrics,
    }
    (out / COUNTING_META).write_text(json.dumps(meta, indent=2) + "\n")
    print(json.dumps({k: v for k, v in metrics.items() if k != "history"}, indent=1))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
