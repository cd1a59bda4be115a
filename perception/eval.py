"""``exolift perception eval``: the classifier heads and the detector on freshly rendered views.

Four classification groups (issue 13, part 7), each rendered at the latch range (close-range
views 1.2-2.3 m from a box, crops as the pipeline takes them) from a seed stream that no
dataset split uses (:func:`perception.dataset.render_split` with ``stream`` >= 10), so no view
was ever trained or calibrated on:

* ``train_types_train_layouts``: the catalogue's translucent training types with its training
  layouts (what the shipped heads were trained on; the trial boxes);
* ``train_types_unseen_layouts``: the same types with unseen contents: the catalogue's
  held-out layouts and layouts generated from the test index range
  (:data:`sim.boxes.GENERATED_TEST_RANGE`, total masses continuous, half of them within 1 kg of
  a class limit);
* ``unseen_translucent_unseen_layouts``: the held-out translucent types with unseen contents;
* ``unseen_opaque``: the held-out opaque type with unseen contents (no visual cue of the
  contents: chance is the honest expectation).

Training opaque types are left out of the first two groups: an opaque shell shows nothing of
its contents, so mixing them in would mix two questions.

Per head and group: accuracy, confusion matrix, expected calibration error (10 equal-width
bins) with and without the shipped temperature (``calibration.json``), the abstention rate at
:data:`perception.calibration.ABSTAIN_THRESHOLD` and the accuracy of what is not abstained on;
also split by content source (catalogue / generated) and restricted to the latch range
(:data:`perception.train.LATCH_RANGE_M`). Every head sees the same crops.

Detector: full frames of the held-out (unseen shell colour) types, recall at IoU 0.5 of boxes
within the ToF range (<= 4 m) at the pipeline's confidence threshold
(:data:`perception.selection.CONFIDENCE_THRESHOLD`), per type (the opaque one included) and
within 2.5 m, and AP@0.5.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from exolift.errors import InvalidInputError

__all__ = ["GROUPS", "EvalConfig", "evaluate", "group_pools", "markdown_table"]

GROUPS = (
    "train_types_train_layouts",
    "train_types_unseen_layouts",
    "unseen_translucent_unseen_layouts",
    "unseen_opaque",
)

COUNTING = "counting"
"""Name of the counting model (:mod:`perception.counting`) among the evaluated heads."""

_STREAM0 = 10  # seed streams of the groups: 10, 11, 12, 13; the detector's 14
DETECTOR_RANGE_M = 4.0
"""Boxes farther than this (the ToF range) are not counted in the detector's recall."""


@dataclass(frozen=True)
class EvalConfig:
    """What ``perception eval`` renders.

    Args:
        views_per_group: close-range views rendered per group (each gives 1-4 crops).
        detector_views: full frames of held-out types for the detector (0: skip).
        seed: master seed of the renders (any: the groups' seed streams are never a split's).
        heads: classifier heads to evaluate.
        workers: render processes.
        p_generated: share of generated layouts among the unseen contents (the rest are the
            catalogue's held-out layouts).
        arms_prob: fraction of views with the wearer's forearms in view.
    """

    views_per_group: int = 150
    detector_views: int = 200
    seed: int = 2026
    heads: tuple[str, ...] = ("cnn", "attention")
    workers: int = 1
    p_generated: float = 0.75
    arms_prob: float = 0.0

    def __post_init__(self) -> None:
        from exolift.perception.classifier import HEADS

        HEADS = (*HEADS, COUNTING)  # noqa: N806
        for key in ("views_per_group", "detector_views", "seed", "workers"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 0:
                raise InvalidInputError(f"{key} must be a whole number >= 0, got {v!r}")
        if self.views_per_group < 1 or self.workers < 1:
            raise InvalidInputError(
                f"views_per_group and workers must be >= 1, got {self.views_per_group}, "
                f"{self.workers}"
            )
        bad = [h for h in self.heads if h not in HEADS]
        if bad or not self.heads:
            raise InvalidInputError(
                f"heads {list(self.heads)!r}: use one or more of {', '.join(HEADS)}"
            )
        for key in ("p_generated", "arms_prob"):
            v = getattr(self, key)
            if not (isinstance(v, int | float) and 0.0 <= v <= 1.0):
                raise InvalidInputError(f"{key} must lie in [0, 1], got {v!r}")


def group_pools(p_generated: float = 0.75) -> dict:
    """The :class:`perception.dataset.ViewPool` of each group and of the detector's frames."""
    from exolift.perception.dataset import ViewPool
    from exolift.sim.boxes import GENERATED_TEST_RANGE, load_catalogue

    cat = load_catalogue()
    train_types, train_layouts = cat.split(held_out=False)
    test_types, test_layouts = cat.split(held_out=True)

    def translucent(ids, yes):
        return tuple(t for t in ids if cat.box_type(t).translucent == yes)

    unseen = {"layouts": tuple(test_layouts), "generated": GENERATED_TEST_RANGE}
    pg = float(p_generated)
    return {
        "train_types_train_layouts": ViewPool(translucent(train_types, True), tuple(train_layouts)),
        "train_types_unseen_layouts": ViewPool(
            translucent(train_types, True), **unseen, p_generated=pg
        ),
        "unseen_translucent_unseen_layouts": ViewPool(
            translucent(test_types, True), **unseen, p_generated=pg
        ),
        "unseen_opaque": ViewPool(translucent(test_types, False), **unseen, p_generated=pg),
        "detector": ViewPool(tuple(test_types), **unseen, p_generated=pg),
    }


def _render(cfg: EvalConfig, pool, stream: int, *, close: int, frames: int, progress=None):
    from exolift.perception.dataset import DatasetConfig, render_split

    dcfg = DatasetConfig(
        n_train=0,
        n_test=frames,
        n_train_close=0,
        n_test_close=close,
        views_per_scene=10,
        seed=int(cfg.seed),
        arms_prob=float(cfg.arms_prob),
    )
    return render_split(
        dcfg, "test", frames, workers=cfg.workers, progress=progress, pool=pool, stream=stream
    )


def _features(backbone, crops: np.ndarray):
    import torch

    from exolift.perception.classifier import crops_to_input

    out = []
    with torch.no_grad():
        for i in range(0, len(crops), 64):
            out.append(backbone(crops_to_input(crops[i : i + 64]))["head"])
    return torch.cat(out) if out else torch.zeros((0, 1280, 4, 4))


def _confusion(y: np.ndarray, pred: np.ndarray) -> list[list[int]]:
    cm = np.zeros((3, 3), int)
    np.add.at(cm, (y, pred), 1)
    return cm.tolist()


def head_metrics(logits: np.ndarray, y: np.ndarray, temperature: float) -> dict:
    """Accuracy, confusion, ECE (raw and at ``temperature``), abstention of one set of crops."""
    from exolift.perception.calibration import (
        ABSTAIN_THRESHOLD,
        expected_calibration_error,
        softmax_t,
    )

    n = len(y)
    if n == 0:
        return {"n": 0}
    p1, pt = softmax_t(logits, 1.0), softmax_t(logits, temperature)
    pred = pt.argmax(1)
    right = pred == y
    conf = pt.max(1)
    keep = conf >= ABSTAIN_THRESHOLD
    raw_conf = p1.max(1)
    sure = raw_conf >= 0.99
    return {
        "n": int(n),
        "accuracy": float(right.mean()),
        "confusion": _confusion(y, pred),
        "ece_uncalibrated": expected_calibration_error(p1, y),
        "ece": expected_calibration_error(pt, y),
        "abstain_rate": float(1.0 - keep.mean()),
        "accuracy_not_abstained": float(right[keep].mean()) if keep.any() else None,
        "n_raw_conf_ge_0.99": int(sure.sum()),
        "accuracy_raw_conf_ge_0.99": float(right[sure].mean()) if sure.any() else None,
    }


def gated_metrics(logits, y, temperature, called_opaque) -> dict:
    """The decision rule of the pipeline with its opacity gate, per crop: abstain where the gate
    calls the box opaque or the top calibrated probability is below the abstain threshold;
    ``sent_right`` (a class sent, and right), ``abstain_rate``, ``abstained_or_right``."""
    from exolift.perception.calibration import ABSTAIN_THRESHOLD, softmax_t

    if len(y) == 0:
        return {"n": 0}
    pt = softmax_t(logits, temperature)
    right = pt.argmax(1) == y
    abst = np.asarray(called_opaque, bool) | (pt.max(1) < ABSTAIN_THRESHOLD)
    return {
        "n": int(len(y)),
        "sent_right": float((right & ~abst).mean()),
        "abstain_rate": float(abst.mean()),
        "abstained_or_right": float((abst | right).mean()),
    }


def _group_metrics(logits, y, meta, temperature, called_opaque=None) -> dict:
    from exolift.perception.train import LATCH_RANGE_M

    d = np.array([m["depth_m"] for m in meta], float)
    gen = np.array([bool(m.get("generated")) for m in meta], bool)
    near = (d >= LATCH_RANGE_M[0]) & (d <= LATCH_RANGE_M[1])
    out = head_metrics(logits, y, temperature)
    out["latch_range"] = head_metrics(logits[near], y[near], temperature)
    out["catalogue_layouts"] = head_metrics(logits[~gen], y[~gen], temperature)
    out["generated_layouts"] = head_metrics(logits[gen], y[gen], temperature)
    if called_opaque is not None:
        out["with_gate"] = gated_metrics(logits, y, temperature, called_opaque)
    return out


def evaluate_detector(detector, data: dict) -> dict:
    """Recall at the confidence threshold (IoU 0.5) per shell type, and AP@0.5."""
    import torch

    from exolift.perception.detector import average_precision, decode, iou, to_input
    from exolift.perception.selection import CONFIDENCE_THRESHOLD

    rgb, labels = data["frames"], data["labels"]
    if not len(rgb):
        return {"frames": 0}
    h, w = rgb.shape[1:3]
    dets = []
    with torch.no_grad():
        for i in range(0, len(rgb), 32):
            f = detector.backbone(to_input(rgb[i : i + 32]))
            heat, reg = detector.head(f["s8"], f["s16"])
            dets += decode(heat, reg, (w, h))
    rows = []  # (type, translucent, depth, hit)
    gts, ignore = [], []
    for (boxes, scores), lab in zip(dets, labels, strict=True):
        kept = boxes[scores >= CONFIDENCE_THRESHOLD]
        g = np.array([b["bbox"] for b in lab["boxes"]]).reshape(-1, 4)
        gts.append(g)
        ig = []
        for b, gb in zip(lab["boxes"], g, strict=True):
            d = b["depth_m"]
            out_of_range = not (math.isfinite(d) and d <= DETECTOR_RANGE_M)
            ig.append(out_of_range)
            if not out_of_range:
                hit = any(iou(k, gb) >= 0.5 for k in kept)
                rows.append((b["type_id"], bool(b["translucent"]), float(d), bool(hit)))
        ignore.append(np.array(ig, bool))

    def recall(sel):
        hits = [r[3] for r in rows if sel(r)]
        return {"n": len(hits), "recall": float(np.mean(hits)) if hits else None}

    types = sorted({r[0] for r in rows})
    return {
        "frames": int(len(rgb)),
        "confidence_threshold": CONFIDENCE_THRESHOLD,
        "range_m": DETECTOR_RANGE_M,
        "all": recall(lambda r: True),
        "within_2.5m": recall(lambda r: r[2] <= 2.5),
        "translucent": recall(lambda r: r[1]),
        "opaque": recall(lambda r: not r[1]),
        "per_type": {t: recall(lambda r, t=t: r[0] == t) for t in types},
        "ap50_in_range": average_precision(dets, gts, ignore=ignore),
    }


def evaluate(cfg: EvalConfig, weights: Path | None = None, progress=None) -> dict:
    """Render the groups and score every head and the detector (see the module docstring)."""
    import torch

    from exolift.perception.calibration import load_temperature
    from exolift.perception.models import default_weights_dir, load_models

    folder = Path(weights) if weights is not None else default_weights_dir()
    pools = group_pools(cfg.p_generated)
    cls_heads = [h for h in cfg.heads if h != COUNTING]
    models = {h: load_models(folder, head=h) for h in (cls_heads or ["cnn"])}
    first = next(iter(models.values()))[1]
    counter = None
    if COUNTING in cfg.heads:
        from exolift.perception.counting import CountingModel

        counter = CountingModel(folder)
    gate = None
    from exolift.perception.opacity import OPACITY_WEIGHTS, OpacityGate

    if (folder / OPACITY_WEIGHTS).is_file():  # (a folder of retrained weights may lack it)
        gate = OpacityGate(folder, backbone=None if counter is None else counter.backbone)
    out = {
        "seed": int(cfg.seed),
        "weights": str(folder),
        "views_per_group": int(cfg.views_per_group),
        "p_generated": cfg.p_generated,
        "arms_prob": cfg.arms_prob,
        "temperatures": {},
        "groups": {},
    }
    for h in cls_heads:
        t, calibrated = load_temperature(folder, h)
        out["temperatures"][h] = {"temperature": t, "calibrated": calibrated}
    if counter is not None:
        out["counting_sigma_kg"] = counter.sigma_kg
        if getattr(counter, "sigma_rel", 0.0):  # the second weights' relative term
            out["counting_sigma_rel"] = counter.sigma_rel
    torch.manual_seed(int(cfg.seed))
    for k, name in enumerate(GROUPS):
        pool = pools[name]
        data = _render(
            cfg, pool, _STREAM0 + k, close=cfg.views_per_group, frames=0, progress=progress
        )
        meta = data["crop_meta"]
        y = np.array([m["payload_class"] for m in meta], int)
        entry = {
            "types": list(pool.types),
            "catalogue_layouts": list(pool.layouts),
            "generated_range": list(pool.generated) if pool.generated else None,
            "crops": len(meta),
            "crops_per_class": np.bincount(y, minlength=3).tolist(),
            "heads": {},
        }
        if len(meta):
            from exolift.perception.train import crop_arrays

            crops, geom, _ = crop_arrays(data)
            feats = _features(first.backbone, crops) if cls_heads else None
            if counter is not None:  # (its backbone taps also feed the gate)
                mass, prob, taps = counter.predict(crops, geom, features=True)
            called = None
            if gate is not None:
                p_op = gate(crops) if counter is None else gate.from_features(*taps)
                called = p_op >= gate.threshold
                entry["opacity_gate"] = {
                    "threshold": gate.threshold,
                    "mean_p_opaque": float(p_op.mean()),
                    "called_opaque": float(called.mean()),
                }
            if counter is not None:
                logp = np.log(np.clip(prob, 1e-12, None))
                entry["heads"][COUNTING] = _group_metrics(logp, y, meta, 1.0, called)
                truth = np.array([m["mass_kg"] for m in meta])
                entry["heads"][COUNTING]["mass_mae_kg"] = float(np.abs(mass - truth).mean())
            for h in cls_heads:
                head = models[h][1].head.eval()
                with torch.no_grad():
                    logits = torch.cat(
                        [
                            head(feats[i : i + 256], geom[i : i + 256])
                            for i in range(0, len(feats), 256)
                        ]
                    ).numpy()
                entry["heads"][h] = _group_metrics(
                    logits, y, meta, out["temperatures"][h]["temperature"], called
                )
        out["groups"][name] = entry
    if cfg.detector_views:
        data = _render(
            cfg,
            pools["detector"],
            _STREAM0 + len(GROUPS),
            close=0,
            frames=cfg.detector_views,
            progress=progress,
        )
        out["detector"] = {
            "types": list(pools["detector"].types),
            **evaluate_detector(next(iter(models.values()))[0], data),
        }
    return out


def _f(v) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.2f}"


def markdown_table(res: dict) -> str:
    """The groups x heads table (and the detector's recall) as markdown."""
    lines = [
        f"# perception eval (seed {res['seed']}, {res['views_per_group']} views per group)",
        "",
        "| group | head | crops | accuracy | latch range | catalogue layouts | generated "
        "layouts | ECE raw | ECE (T) | abstain | acc. not abstained |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, g in res["groups"].items():
        for h, m in g["heads"].items():
            lines.append(
                f"| {name} | {h} | {m['n']} | {_f(m['accuracy'])} | "
                f"{_f(m['latch_range'].get('accuracy'))} | "
                f"{_f(m['catalogue_layouts'].get('accuracy'))} | "
                f"{_f(m['generated_layouts'].get('accuracy'))} | {_f(m['ece_uncalibrated'])} | "
                f"{_f(m['ece'])} | {_f(m['abstain_rate'])} | {_f(m['accuracy_not_abstained'])} |"
            )
    gated = [
        (name, g, h, m["with_gate"])
        for name, g in res["groups"].items()
        for h, m in g["heads"].items()
        if "with_gate" in m
    ]
    if gated:
        lines += [
            "",
            "With the opacity gate (abstain where it calls the box opaque, or below the "
            "abstain threshold):",
            "",
            "| group | called opaque | head | class sent and right | abstain "
            "| abstained or right |",
            "|---|---|---|---|---|---|",
        ]
        lines += [
            f"| {name} | {_f(g['opacity_gate']['called_opaque'])} | {h} | {_f(w['sent_right'])} "
            f"| {_f(w['abstain_rate'])} | {_f(w['abstained_or_right'])} |"
            for name, g, h, w in gated
        ]
    if "counting_sigma_kg" in res and "counting_sigma_rel" in res:
        lines += [
            "",
            "Counting: class probabilities from N(mass, sd), sd = sqrt("
            f"{res['counting_sigma_kg']:.2f}^2 + ({res['counting_sigma_rel']:.3f} mass)^2) kg.",
        ]
    elif "counting_sigma_kg" in res:
        lines += [
            "",
            f"Counting: class probabilities from N(mass, {res['counting_sigma_kg']:.2f} kg).",
        ]
    if res["temperatures"]:  # none when only the counting model is scored
        lines += [
            "",
            "Temperatures: "
            + ", ".join(
                f"{h} T = {v['temperature']:.3f}" + ("" if v["calibrated"] else " (uncalibrated)")
                for h, v in res["temperatures"].items()
            ),
        ]
    det = res.get("detector")
    if det and det.get("frames"):
        lines += [
            "",
            f"Detector on unseen shell colours ({det['frames']} frames, boxes within "
            f"{det['range_m']:g} m, confidence >= {det['confidence_threshold']}, IoU 0.5): "
            f"recall {_f(det['all']['recall'])} (n = {det['all']['n']}), within 2.5 m "
            f"{_f(det['within_2.5m']['recall'])}, translucent {_f(det['translucent']['recall'])}, "
            f"opaque {_f(det['opaque']['recall'])}; AP@0.5 {_f(det['ap50_in_range'])}",
            "",
            "| type | boxes | recall |",
            "|---|---|---|",
        ]
        lines += [f"| {t} | {v['n']} | {_f(v['recall'])} |" for t, v in det["per_type"].items()]
    return "\n".join(lines) + "\n"


def write(res: dict, folder: Path) -> None:
    """``eval.json`` and ``eval.md`` into ``folder``."""
    folder = Path(folder)
    (folder / "eval.json").write_text(json.dumps(res, indent=2) + "\n")
    (folder / "eval.md").write_text(markdown_table(res))
