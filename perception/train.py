"""Training and evaluation of the detector and the payload classifiers from a rendered dataset.

Everything is seeded (``torch.manual_seed``, numpy generators; single-threaded determinism is
not guaranteed by torch across machines, but a rerun on the same machine gives the same
numbers). Every 7th scene of the training split is kept out as an *in-distribution*
validation set (same box types and layouts, new scenes); the *held-out* figures are on the
test split (box types and layouts never trained on).

Weights written: ``detector_head.pt``, ``classifier_cnn.pt``, ``classifier_attention.pt``
(heads only, float16; the frozen pretrained backbone is loaded from its package), with
``metrics.json``, ``SHA256SUMS`` and ``COMMAND.txt``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from perception import dataset as ds
from perception.backbones import load_backbone
from perception.classifier import HEADS, PayloadClassifier, crops_to_input, geom_features, make_head
from perception.detector import (
    DetectorHead,
    average_precision,
    backbone_features,
    decode,
    detector_loss,
    detector_targets,
)
from sim.errors import ExoliftError

log = logging.getLogger(__name__)

WEIGHT_FILES = ("detector_head.pt", "classifier_cnn.pt", "classifier_attention.pt")


class TrainingError(ExoliftError):
    """Training data that cannot be used."""


def _is_val(scene: int) -> bool:
    """Every 7th scene of the training split is in-distribution validation (~14 %)."""
    return scene % 7 == 6


def _split_val(labels: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    val = np.array([_is_val(lab["scene"]) for lab in labels], bool)
    return np.nonzero(~val)[0], np.nonzero(val)[0]


def _gt(labels: list[dict], idx) -> list[np.ndarray]:
    return [np.array([b["bbox"] for b in labels[i]["boxes"]]).reshape(-1, 4) for i in idx]


def _flip_boxes(boxes: np.ndarray, width: int) -> np.ndarray:
    b = boxes.copy()
    b[:, [0, 2]] = width - boxes[:, [2, 0]]
    return b


def train_detector(
    data: dict, *, seed: int, epochs: int = 30, progress=None
) -> tuple[DetectorHead, dict]:
    """Train the detector head on frozen backbone features of the training frames."""
    torch.manual_seed(seed)
    rgb, labels = data["rgb"], data["labels"]
    tr, va = _split_val(labels)
    h, w = rgb.shape[1:3]
    backbone = load_backbone(upto="s16").eval()
    imgs = np.concatenate([rgb[tr], rgb[tr][:, :, ::-1]])
    gts = _gt(labels, tr)
    gts = gts + [_flip_boxes(g, w) for g in gts]
    s8, s16 = backbone_features(backbone, imgs, progress=progress)
    t_heat, t_reg, t_mask = detector_targets(gts, (w, h))
    head = DetectorHead()
    opt = torch.optim.AdamW(head.parameters(), lr=2e-3, weight_decay=1e-4)
    steps = epochs * int(np.ceil(len(imgs) / 32))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=2e-3, total_steps=steps)
    gen = torch.Generator().manual_seed(seed)
    head.train()
    for _ in range(epochs):
        perm = torch.randperm(len(imgs), generator=gen)
        for i in range(0, len(imgs), 32):
            b = perm[i : i + 32]
            heat, reg = head(s8[b], s16[b])
            loss = detector_loss(heat, reg, t_heat[b], t_reg[b], t_mask[b])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        if progress:
            progress(0)
    head.eval()
    ap_val = evaluate_detector(backbone, head, rgb[va], [labels[i] for i in va])
    return head, {"train_frames": int(len(tr)), "val_frames": int(len(va)), "val": ap_val}


@torch.no_grad()
def evaluate_detector(backbone, head, rgb: np.ndarray, labels: list[dict], batch: int = 32) -> dict:
    """AP@0.5 over frames: all labelled boxes, and boxes within the ToF range (depth <= 4 m)."""
    h, w = rgb.shape[1:3]
    dets = []
    for i in range(0, len(rgb), batch):
        from perception.detector import to_input

        f = backbone(to_input(rgb[i : i + batch]))
        heat, reg = head(f["s8"], f["s16"])
        dets += decode(heat, reg, (w, h))
    gts = _gt(labels, range(len(labels)))
    out_of_range = [
        np.array(
            [not (np.isfinite(b["depth_m"]) and b["depth_m"] <= 4.0) for b in lab["boxes"]], bool
        )
        for lab in labels
    ]
    thr = [(b[s >= 0.65], s[s >= 0.65]) for b, s in dets]
    n_gt = sum(len(g) for g in gts)
    recall65 = _recall(thr, gts, out_of_range)
    return {
        "ap50_all": average_precision(dets, gts),
        "ap50_in_range": average_precision(dets, gts, ignore=out_of_range),
        "recall_at_0.65_in_range": recall65,
        "frames": len(labels),
        "boxes": n_gt,
    }


def _recall(dets, gts, ignore) -> float:
    from perception.detector import iou

    hit = tot = 0
    for (boxes, _), g, ig in zip(dets, gts, ignore, strict=False):
        for j, gb in enumerate(g):
            if ig[j]:
                continue
            tot += 1
            hit += any(iou(b, gb) >= 0.5 for b in boxes)
    return hit / tot if tot else float("nan")


def _crop_arrays(data: dict, idx=None):
    meta = data["crop_meta"]
    idx = np.arange(len(meta)) if idx is None else np.asarray(idx)
    crops = data["crops"][idx]
    geom = geom_features(
        [meta[i]["width_m"] for i in idx],
        [meta[i]["height_m"] for i in idx],
        [meta[i]["depth_m"] for i in idx],
    )
    y = torch.tensor([meta[i]["payload_class"] for i in idx])
    return crops, geom, y


def _crop_val_split(data: dict) -> tuple[np.ndarray, np.ndarray]:
    val = np.array([_is_val(m["scene"]) for m in data["crop_meta"]], bool)
    return np.nonzero(~val)[0], np.nonzero(val)[0]


@torch.no_grad()
def _features(backbone, crops: np.ndarray, batch: int = 64, progress=None) -> torch.Tensor:
    out = []
    for i in range(0, len(crops), batch):
        out.append(backbone(crops_to_input(crops[i : i + batch]))["head"].half())
        if progress:
            progress(min(batch, len(crops) - i))
    return torch.cat(out)


def _fit_head(head, feats, geom, y, *, seed, epochs, lr=1e-3, batch=64):
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=1e-3)
    # balanced classes: weight by inverse frequency
    counts = torch.bincount(y, minlength=3).float().clamp(min=1)
    wts = counts.sum() / (3 * counts)
    head.train()
    for _ in range(epochs):
        perm = torch.randperm(len(y), generator=gen)
        for i in range(0, len(y), batch):
            b = perm[i : i + batch]
            loss = F.cross_entropy(head(feats[b], geom[b]), y[b], weight=wts)
            opt.zero_grad()
            loss.backward()
            opt.step()
    head.eval()
    return head


def _accuracy(logits: torch.Tensor, y: torch.Tensor, meta: list[dict] | None = None) -> dict:
    pred = logits.argmax(1)
    out = {"accuracy": float((pred == y).float().mean()), "n": int(len(y))}
    cm = np.zeros((3, 3), int)
    for t, p in zip(y.tolist(), pred.tolist(), strict=False):
        cm[t, p] += 1
    out["confusion"] = cm.tolist()
    if meta is not None:
        tr = np.array([m["translucent"] for m in meta])
        ok = (pred == y).numpy()
        out["accuracy_translucent"] = float(ok[tr].mean()) if tr.any() else float("nan")
        out["accuracy_opaque"] = float(ok[~tr].mean()) if (~tr).any() else float("nan")
    return out


def train_classifiers(
    train: dict,
    test: dict,
    *,
    seed: int,
    epochs: int = 40,
    scratch_epochs: int = 6,
    scratch: bool = True,
    progress=None,
) -> tuple[dict[str, nn.Module], dict]:
    """Frozen-pretrained heads (shipped) and, for comparison, trained-from-scratch networks."""
    tr, va = _crop_val_split(train)
    if len(tr) < 30:
        raise TrainingError(f"only {len(tr)} training crops; render more data (--n-train)")
    backbone = load_backbone(upto="head").eval()
    c_tr, g_tr, y_tr = _crop_arrays(train, tr)
    c_va, g_va, y_va = _crop_arrays(train, va)
    c_te, g_te, y_te = _crop_arrays(test)
    # frozen: features once (plus horizontally flipped training crops)
    f_tr = torch.cat(
        [
            _features(backbone, c_tr, progress=progress),
            _features(backbone, c_tr[:, :, ::-1], progress=progress),
        ]
    )
    g_tr2, y_tr2 = torch.cat([g_tr, g_tr]), torch.cat([y_tr, y_tr])
    f_va = _features(backbone, c_va, progress=progress)
    f_te = _features(backbone, c_te, progress=progress)
    meta_va = [train["crop_meta"][i] for i in va]
    heads, metrics = (
        {},
        {
            "train_crops": int(len(tr)),
            "val_crops": int(len(va)),
            "test_crops": int(len(y_te)),
            "train_crops_per_class": torch.bincount(y_tr, minlength=3).tolist(),
        },
    )
    for kind in HEADS:
        t0 = time.perf_counter()
        head = _fit_head(make_head(kind), f_tr, g_tr2, y_tr2, seed=seed, epochs=epochs)
        with torch.no_grad():
            metrics[f"{kind}_frozen"] = {
                "val_in_distribution": _accuracy(head(f_va, g_va), y_va, meta_va),
                "test_held_out": _accuracy(head(f_te, g_te), y_te, test["crop_meta"]),
                "train_s": time.perf_counter() - t0,
            }
        heads[kind] = head
        if progress:
            progress(0)
    if scratch:
        for kind in HEADS:
            t0 = time.perf_counter()
            net = _train_scratch(
                kind, c_tr, g_tr, y_tr, seed=seed, epochs=scratch_epochs, progress=progress
            )
            with torch.no_grad():
                metrics[f"{kind}_scratch"] = {
                    "val_in_distribution": _accuracy(_logits(net, c_va, g_va), y_va, meta_va),
                    "test_held_out": _accuracy(_logits(net, c_te, g_te), y_te, test["crop_meta"]),
                    "train_s": time.perf_counter() - t0,
                    "epochs": scratch_epochs,
                }
    return heads, metrics


SCRATCH_SIZE = 64
"""Crop side for the from-scratch networks, px (a quarter of the pixels, for 2 CPU cores)."""


def _small(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, size=(SCRATCH_SIZE, SCRATCH_SIZE), mode="bilinear", align_corners=False)


@torch.no_grad()
def _logits(net, crops, geom, batch: int = 64) -> torch.Tensor:
    net.eval()
    return torch.cat(
        [
            net(_small(crops_to_input(crops[i : i + batch])), geom[i : i + batch])
            for i in range(0, len(crops), batch)
        ]
    )


def _train_scratch(kind, crops, geom, y, *, seed, epochs, batch=32, progress=None):
    """The same backbone architecture from random initialisation, trained end to end.

    Trained on crops downscaled to ``SCRATCH_SIZE`` to fit the CPU budget (the frozen variants
    see 128 px crops), which this comparison's figures must be read with.
    """
    torch.manual_seed(seed)
    net = PayloadClassifier(load_backbone(upto="head", pretrained=False), make_head(kind))
    opt = torch.optim.AdamW(net.parameters(), lr=2e-3, weight_decay=1e-4)
    gen = torch.Generator().manual_seed(seed)
    counts = torch.bincount(y, minlength=3).float().clamp(min=1)
    wts = counts.sum() / (3 * counts)
    for _ in range(epochs):
        net.train()
        perm = torch.randperm(len(y), generator=gen)
        for i in range(0, len(y), batch):
            b = perm[i : i + batch].numpy()
            x = _small(crops_to_input(crops[b]))
            flip = torch.rand(len(b), generator=gen) < 0.5
            x[flip] = x[flip].flip(-1)
            loss = F.cross_entropy(net(x, geom[b]), y[b], weight=wts)
            opt.zero_grad()
            loss.backward()
            opt.step()
            if progress:
                progress(0)
    net.eval()
    return net


def save_weights(out: Path, det_head: nn.Module, heads: dict[str, nn.Module]) -> None:
    """Write the heads as float16 state dicts."""
    out.mkdir(parents=True, exist_ok=True)

    def half(m):
        return {k: (v.half() if v.is_floating_point() else v) for k, v in m.state_dict().items()}

    torch.save(half(det_head), out / "detector_head.pt")
    for kind, h in heads.items():
        torch.save(half(h), out / f"classifier_{kind}.pt")


def sha256sums(folder: Path, names=WEIGHT_FILES) -> dict[str, str]:
    """sha256 of each weights file."""
    return {n: hashlib.sha256((folder / n).read_bytes()).hexdigest() for n in names}


def write_manifest(folder: Path, command: str, metrics: dict) -> None:
    sums = sha256sums(folder)
    (folder / "SHA256SUMS").write_text("".join(f"{h}  {n}\n" for n, h in sums.items()))
    (folder / "COMMAND.txt").write_text(command.strip() + "\n")
    (folder / "metrics.json").write_text(json.dumps(metrics, indent=2))


def load_data(folder: Path) -> tuple[dict, dict]:
    return ds.load(folder, "train"), ds.load(folder, "test")
