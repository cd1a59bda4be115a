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
import zipfile
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from exolift.errors import ExoliftError
from exolift.perception import dataset as ds
from exolift.perception.backbones import load_backbone
from exolift.perception.classifier import (
    HEADS,
    PayloadClassifier,
    crops_to_input,
    geom_features,
    make_head,
)
from exolift.perception.detector import (
    DetectorHead,
    average_precision,
    backbone_features,
    decode,
    detector_loss,
    detector_targets,
)

log = logging.getLogger(__name__)

WEIGHT_FILES = ("detector_head.pt", "classifier_cnn.pt", "classifier_attention.pt")


__all__ = [
    "LATCH_RANGE_M",
    "WEIGHT_FILES",
    "TrainingError",
    "accuracy_metrics",
    "concat_splits",
    "crop_arrays",
    "evaluate_detector",
    "load_data",
    "save_weights",
    "sha256sums",
    "train_classifiers",
    "train_detector",
    "write_manifest",
]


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
        from exolift.perception.detector import to_input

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
    from exolift.perception.detector import iou

    hit = tot = 0
    for (boxes, _), g, ig in zip(dets, gts, ignore, strict=False):
        for j, gb in enumerate(g):
            if ig[j]:
                continue
            tot += 1
            hit += any(iou(b, gb) >= 0.5 for b in boxes)
    return hit / tot if tot else float("nan")


def crop_arrays(data: dict, idx=None):
    """The classifier's inputs and labels of a split's crops ``idx`` (default: all).

    Returns:
        ``(crops, geom, y)``: uint8 crops ``(N, 128, 128, 3)``, their geometry features
        (:func:`perception.classifier.geom_features`) and payload classes (``torch.long``).
    """
    meta = data["crop_meta"]
    idx = np.arange(len(meta)) if idx is None else np.asarray(idx)
    crops = data["crops"][idx]
    geom = geom_features(
        [meta[i]["width_m"] for i in idx],
        [meta[i]["height_m"] for i in idx],
        [meta[i]["depth_m"] for i in idx],
    )
    y = torch.tensor([meta[i]["payload_class"] for i in idx], dtype=torch.long)
    return crops, geom, y


def _jitter_arrays(data: dict, idx) -> np.ndarray:
    """The jittered-box copies of the crops ``idx`` (the crops themselves where none)."""
    jit = data.get("crops_jitter")
    idx = np.asarray(idx)
    if jit is None or jit.shape[1] == 0:
        return data["crops"][idx][:, None]
    return jit[idx]


def _crop_val_split(data: dict) -> tuple[np.ndarray, np.ndarray]:
    val = np.array([_is_val(m["scene"]) for m in data["crop_meta"]], bool)
    return np.nonzero(~val)[0], np.nonzero(val)[0]


LATCH_RANGE_M = (1.2, 2.2)
"""Distances at which the pipeline latches and classifies (reported separately)."""


@torch.no_grad()
def _features(backbone, crops: np.ndarray, batch: int = 64, progress=None) -> torch.Tensor:
    out = []
    for i in range(0, len(crops), batch):
        out.append(backbone(crops_to_input(crops[i : i + batch]))["head"].half())
        if progress:
            progress(min(batch, len(crops) - i))
    if not out:
        return torch.zeros((0, 1280, 4, 4), dtype=torch.float16)
    return torch.cat(out)


def _pooled(f: torch.Tensor) -> torch.Tensor:
    return f.float().mean(dim=(2, 3))


def _tokens(f: torch.Tensor) -> torch.Tensor:
    return f.float().flatten(2).transpose(1, 2).contiguous()


def _train_views(train: dict, tr: np.ndarray) -> tuple[np.ndarray, torch.Tensor, torch.Tensor]:
    """Training crops with their augmented copies: the crop, its mirror image, the
    jittered-box crop(s) and their mirror images (labels and geometry repeated)."""
    c, g, y = crop_arrays(train, tr)
    jit = _jitter_arrays(train, tr)
    views = [c, c[:, :, ::-1]]
    for k in range(jit.shape[1]):
        views += [jit[:, k], jit[:, k, :, ::-1]]
    reps = len(views)
    return np.concatenate(views), g.repeat(reps, 1), y.repeat(reps)


def _eval_logits(head, feats, geom, batch: int = 512) -> torch.Tensor:
    head.eval()
    with torch.no_grad():
        return torch.cat(
            [head(feats[i : i + batch], geom[i : i + batch]) for i in range(0, len(feats), batch)]
        )


def _fit_head(
    head,
    feats,
    geom,
    y,
    *,
    seed,
    epochs,
    lr=1e-3,
    batch=64,
    val=None,
    patience=12,
    feat_dropout=0.2,
    geom_noise=0.05,
):
    """AdamW on precomputed features, class-balanced cross entropy, cosine learning rate.

    Augmentation on the features: dropout of input channels (``feat_dropout``) and
    multiplicative noise on width/height/distance (``geom_noise``, sd; the detector's box and
    the ToF reading err). With ``val = (feats, geom, y)``: early stopping on validation
    accuracy (ties broken by loss), keeping the best epoch's weights.
    """
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=1e-2)
    steps = max(1, epochs * int(np.ceil(len(y) / batch)))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps)
    counts = torch.bincount(y, minlength=3).float().clamp(min=1)
    wts = counts.sum() / (3 * counts)
    best, best_key, since, history = None, None, 0, []
    for epoch in range(epochs):
        head.train()
        perm = torch.randperm(len(y), generator=gen)
        for i in range(0, len(y), batch):
            b = perm[i : i + batch]
            f = feats[b].float()
            if feat_dropout:
                f = F.dropout(f, feat_dropout, training=True)
            g = geom[b] * (1 + geom_noise * torch.randn(len(b), 3, generator=gen))
            loss = F.cross_entropy(head(f, g), y[b], weight=wts)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        if val is None:
            continue
        logits = _eval_logits(head, *val[:2])
        acc = float((logits.argmax(1) == val[2]).float().mean())
        vloss = float(F.cross_entropy(logits, val[2], weight=wts))
        history.append({"epoch": epoch + 1, "val_accuracy": acc, "val_loss": vloss})
        key = (acc, -vloss)
        if best_key is None or key > best_key:
            best_key, since = key, 0
            best = {k: v.detach().clone() for k, v in head.state_dict().items()}
        else:
            since += 1
            if since >= patience:
                break
    if best is not None:
        head.load_state_dict(best)
    head.eval()
    head.history = history
    return head


def accuracy_metrics(logits: torch.Tensor, y: torch.Tensor, meta: list[dict] | None = None) -> dict:
    """Classifier accuracy, per class and confusion matrix; with the crops' ``meta``, also on
    translucent/opaque boxes and in the latch range (:data:`LATCH_RANGE_M`)."""
    pred = logits.argmax(1)
    out = {"accuracy": float((pred == y).float().mean()), "n": int(len(y))}
    cm = np.zeros((3, 3), int)
    for t, p in zip(y.tolist(), pred.tolist(), strict=False):
        cm[t, p] += 1
    out["confusion"] = cm.tolist()
    out["accuracy_per_class"] = [
        float(cm[c, c] / cm[c].sum()) if cm[c].sum() else float("nan") for c in range(3)
    ]
    if meta is not None:
        tr = np.array([m["translucent"] for m in meta], bool)
        ok = (pred == y).numpy()
        out["accuracy_translucent"] = float(ok[tr].mean()) if tr.any() else float("nan")
        out["accuracy_opaque"] = float(ok[~tr].mean()) if (~tr).any() else float("nan")
        d = np.array([m["depth_m"] for m in meta], float)
        lo, hi = LATCH_RANGE_M
        near = (d >= lo) & (d <= hi)
        out["latch_range_m"] = list(LATCH_RANGE_M)
        out["n_latch_range"] = int(near.sum())
        out["accuracy_latch_range"] = float(ok[near].mean()) if near.any() else float("nan")
        both = near & tr
        out["accuracy_latch_range_translucent"] = (
            float(ok[both].mean()) if both.any() else float("nan")
        )
        if near.any():
            cm2 = np.zeros((3, 3), int)
            for t, p in zip(y[near].tolist(), pred[near].tolist(), strict=False):
                cm2[t, p] += 1
            out["confusion_latch_range"] = cm2.tolist()
    return out


def _cached_features(backbone, arrays: dict, cache: Path | None, progress=None) -> dict:
    """Backbone features of each named crop array, from ``cache`` when its key matches."""
    key = {
        k: [
            int(v.shape[0]),
            hashlib.sha256(np.ascontiguousarray(v[:: max(1, len(v) // 64)]).tobytes()).hexdigest(),
        ]
        for k, v in arrays.items()
    }
    if cache is not None and Path(cache).is_file():
        stored = _read_feature_cache(Path(cache), key)
        if stored is not None:
            log.info("features from %s", cache)
            return stored
    feats = {k: _features(backbone, v, progress=progress) for k, v in arrays.items()}
    if cache is not None:
        _write_feature_cache(Path(cache), key, feats)
    return feats


def _write_feature_cache(cache: Path, key: dict, feats: dict[str, torch.Tensor]) -> None:
    """Arrays only (``numpy.savez``; the key as a JSON string): loading it runs no code.

    Written through a file handle so that numpy keeps the name as given (no ``.npz`` added).
    """
    arrays = {f"feat_{k}": v.numpy() for k, v in feats.items()}
    with open(cache, "wb") as f:
        np.savez(f, key=np.array(json.dumps(key, sort_keys=True)), **arrays)


def _read_feature_cache(cache: Path, key: dict) -> dict[str, torch.Tensor] | None:
    """The cached features if ``cache`` is a feature cache for ``key``, else None.

    ``allow_pickle=False``: a crafted file cannot run code; an unreadable or old-format
    (pickled) cache is ignored and rewritten.
    """
    try:
        with np.load(cache, allow_pickle=False) as z:
            if str(z["key"][()]) != json.dumps(key, sort_keys=True):
                return None
            return {
                name[len("feat_") :]: torch.from_numpy(np.array(z[name]))
                for name in z.files
                if name.startswith("feat_")
            }
    except (ValueError, KeyError, OSError, zipfile.BadZipFile) as exc:
        log.warning("ignoring feature cache %s (%s); recomputing", cache, exc)
        return None


def train_classifiers(
    train: dict,
    test: dict,
    *,
    seed: int,
    epochs: int = 80,
    scratch_epochs: int = 6,
    scratch: bool = True,
    progress=None,
    feature_cache: Path | None = None,
    patience: int = 12,
    scratch_patience: int = 3,
    attention_epochs: int = 25,
    attention_patience: int = 5,
) -> tuple[dict[str, nn.Module], dict]:
    """Frozen-pretrained heads (shipped) and, for comparison, trained-from-scratch networks.

    Both see the same crops at the same 128 px resolution with the same augmentations
    (mirror images, jittered-box crops, geometry noise) and stop early on the validation split.
    """
    tr, va = _crop_val_split(train)
    if len(tr) < 30:
        raise TrainingError(f"only {len(tr)} training crops; render more data (--n-train)")
    backbone = load_backbone(upto="head").eval()
    c_aug, g_aug, y_aug = _train_views(train, tr)
    c_va, g_va, y_va = crop_arrays(train, va)
    c_te, g_te, y_te = crop_arrays(test)
    feats = _cached_features(
        backbone, {"train": c_aug, "val": c_va, "test": c_te}, feature_cache, progress
    )
    meta_va = [train["crop_meta"][i] for i in va]
    y_tr = torch.tensor([train["crop_meta"][i]["payload_class"] for i in tr])
    close_tr = sum(bool(train["crop_meta"][i].get("close")) for i in tr)
    heads, metrics = (
        {},
        {
            "train_crops": int(len(tr)),
            "train_crops_close_range": int(close_tr),
            "train_views_augmented": int(len(y_aug)),
            "val_crops": int(len(va)),
            "test_crops": int(len(y_te)),
            "train_crops_per_class": torch.bincount(y_tr, minlength=3).tolist(),
            "val_crops_per_class": torch.bincount(y_va, minlength=3).tolist(),
            "test_crops_per_class": torch.bincount(y_te, minlength=3).tolist(),
        },
    )
    for kind in HEADS:
        t0 = time.perf_counter()
        # the CNN head only sees pooled features: pool once; the attention head its tokens
        # (float32 once: converting half tensors per step dominated the training time)
        prep = _pooled if kind == "cnn" else _tokens
        f_tr, f_va, f_te = (prep(feats[k]) for k in ("train", "val", "test"))
        head = _fit_head(
            make_head(kind),
            f_tr,
            g_aug,
            y_aug,
            seed=seed,
            epochs=epochs if kind == "cnn" else min(epochs, attention_epochs),
            val=(f_va, g_va, y_va),
            patience=patience if kind == "cnn" else min(patience, attention_patience),
        )
        metrics[f"{kind}_frozen"] = {
            "val_in_distribution": accuracy_metrics(_eval_logits(head, f_va, g_va), y_va, meta_va),
            "test_held_out": accuracy_metrics(
                _eval_logits(head, f_te, g_te), y_te, test["crop_meta"]
            ),
            "train_s": time.perf_counter() - t0,
            "epochs_run": len(head.history),
            "best_epoch": max(head.history, key=lambda h: (h["val_accuracy"], -h["val_loss"]))[
                "epoch"
            ]
            if head.history
            else epochs,
        }
        heads[kind] = head
        log.info("%s frozen: %s", kind, metrics[f"{kind}_frozen"]["test_held_out"]["accuracy"])
        if progress:
            progress(0)
    if scratch:
        for kind in HEADS:
            t0 = time.perf_counter()
            net, hist = _train_scratch(
                kind,
                c_aug,
                g_aug,
                y_aug,
                seed=seed,
                epochs=scratch_epochs,
                val=(c_va, g_va, y_va),
                patience=scratch_patience,
                progress=progress,
                epoch_size=len(tr),
            )
            with torch.no_grad():
                metrics[f"{kind}_scratch"] = {
                    "val_in_distribution": accuracy_metrics(
                        _logits(net, c_va, g_va), y_va, meta_va
                    ),
                    "test_held_out": accuracy_metrics(
                        _logits(net, c_te, g_te), y_te, test["crop_meta"]
                    ),
                    "train_s": time.perf_counter() - t0,
                    "epochs": scratch_epochs,
                    "epochs_run": len(hist),
                    "history": hist,
                }
            log.info(
                "%s scratch: %s", kind, metrics[f"{kind}_scratch"]["test_held_out"]["accuracy"]
            )
    return heads, metrics


SCRATCH_SIZE = 128
"""Crop side for the from-scratch networks, px (the same as the frozen variants see)."""


def _small(x: torch.Tensor) -> torch.Tensor:
    if x.shape[-1] == SCRATCH_SIZE and x.shape[-2] == SCRATCH_SIZE:
        return x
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


def _train_scratch(
    kind,
    crops,
    geom,
    y,
    *,
    seed,
    epochs,
    batch=32,
    val=None,
    patience=3,
    progress=None,
    epoch_size=None,
):
    """The same backbone architecture from random initialisation, trained end to end.

    Same crops (and augmented copies), same 128 px resolution as the frozen variants; an
    epoch is ``epoch_size`` samples drawn from the augmented set (default: all of it; the
    distinct crops' count makes it one view of each crop on average). Early stopping on
    validation accuracy.
    """
    epoch_size = len(y) if epoch_size is None else min(int(epoch_size), len(y))
    torch.manual_seed(seed)
    net = PayloadClassifier(load_backbone(upto="head", pretrained=False), make_head(kind))
    opt = torch.optim.AdamW(net.parameters(), lr=2e-3, weight_decay=1e-4)
    steps = max(1, epochs * int(np.ceil(epoch_size / batch)))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=2e-3, total_steps=steps)
    gen = torch.Generator().manual_seed(seed)
    counts = torch.bincount(y, minlength=3).float().clamp(min=1)
    wts = counts.sum() / (3 * counts)
    best, best_acc, since, hist = None, -1.0, 0, []
    for epoch in range(epochs):
        net.train()
        perm = torch.randperm(len(y), generator=gen)[:epoch_size]
        for i in range(0, epoch_size, batch):
            b = perm[i : i + batch].numpy()
            x = _small(crops_to_input(crops[b]))
            g = geom[b] * (1 + 0.05 * torch.randn(len(b), 3, generator=gen))
            loss = F.cross_entropy(net(x, g), y[b], weight=wts)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            if progress:
                progress(0)
        if val is None:
            continue
        acc = float((_logits(net, *val[:2]).argmax(1) == val[2]).float().mean())
        hist.append({"epoch": epoch + 1, "val_accuracy": acc})
        log.info("scratch %s epoch %d val %.3f", kind, epoch + 1, acc)
        if acc > best_acc:
            best_acc, since = acc, 0
            best = {k: v.detach().clone() for k, v in net.state_dict().items()}
        else:
            since += 1
            if since >= patience:
                break
    if best is not None:
        net.load_state_dict(best)
    net.eval()
    return net, hist


def save_weights(out: Path, det_head: nn.Module, heads: dict[str, nn.Module]) -> None:
    """Write the heads as float16 state dicts."""
    out.mkdir(parents=True, exist_ok=True)

    def half(m):
        return {k: (v.half() if v.is_floating_point() else v) for k, v in m.state_dict().items()}

    if det_head is not None:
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


def concat_splits(parts: list[dict]) -> dict:
    """One split from several (:func:`perception.dataset.load` of each folder), concatenated."""
    if len(parts) == 1:
        return parts[0]
    out = {k: np.concatenate([p[k] for p in parts]) for k in ("rgb", "depth_m", "crops")}
    out["labels"] = [lab for p in parts for lab in p["labels"]]
    out["crop_meta"] = [m for p in parts for m in p["crop_meta"]]
    jits = []
    k = max(
        (p["crops_jitter"].shape[1] for p in parts if p.get("crops_jitter") is not None), default=0
    )
    for p in parts:
        j = p.get("crops_jitter")
        if j is None or j.shape[1] < k:
            # no jittered copies in this folder: repeat the crops themselves
            j = np.repeat(p["crops"][:, None], k, axis=1)
        jits.append(j[:, :k])
    out["crops_jitter"] = np.concatenate(jits) if jits else None
    return out


def load_data(folder) -> tuple[dict, dict]:
    """Train and test splits of one dataset folder, or several concatenated (e.g. the
    default views and extra close-range crops rendered separately; scene numbers of
    close-range views are offset, so the validation split stays by scene)."""
    folders = [folder] if isinstance(folder, (str, Path)) else list(folder)
    return (
        concat_splits([ds.load(f, "train") for f in folders]),
        concat_splits([ds.load(f, "test") for f in folders]),
    )
