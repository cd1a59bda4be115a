"""Is the box's shell opaque? A gate that makes the vision pipeline abstain on boxes whose
contents it cannot see (issue 13, part 5: calibrated doubt).

An opaque shell shows nothing of what is inside: any class the payload heads give such a box is
a guess from its size and context (offline 0.39-0.51 on the held-out opaque type, chance 0.33;
``docs/perception.md``). Rather than send that guess to the controller, the pipeline asks this
gate and abstains when the box is opaque; the controller keeps its fallback level and, with
``fused``, the insoles decide alone once the box leaves the floor.

Model: logistic regression (scikit-learn) on the frozen backbone's features of the 128 px crop
that the payload heads see, pooled over the crop: per channel the mean and the maximum of the
stride-8 (40 channels) and stride-16 (112 channels) taps, 304 features, standardised; the
regularisation chosen by 5-fold cross-validation on the log loss. The counting head computes
these taps anyway (:class:`perception.counting.CountingModel`), so in the loop the gate costs
one small matrix product; with the paper's heads it runs the backbone once more.

Data: close-range crops of domain-randomised views (:mod:`perception.dataset`, ``randomize``:
shell hues redrawn, translucent shells' opacity drawn from 0.20-0.50) of the training box types
only (four translucent, two opaque), labelled by the catalogue's ``translucent`` (alpha < 1);
evaluated on crops of the three held-out types (two translucent, one opaque in a colour no
training view used) with unseen layouts. Both renders and the training are one command each
(``opacity.json`` records them)::

    python -m exolift.perception.opacity render --split train --seed 41 --views 1200 \
        --out /tmp/opq/train
    python -m exolift.perception.opacity render --split eval --seed 42 --views 500 \
        --out /tmp/opq/eval
    python -m exolift.perception.opacity train --data /tmp/opq/train --eval /tmp/opq/eval \
        --out assets/perception

The weights (``opacity_gate.pt``: the scaler's mean and scale, the coefficients and intercept)
are checksum-verified like every other weight file (``SHA256SUMS``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from exolift.errors import InvalidInputError

__all__ = [
    "OPACITY_META",
    "OPACITY_THRESHOLD",
    "OPACITY_WEIGHTS",
    "OpacityGate",
    "fit_gate",
    "pooled_features",
]

OPACITY_WEIGHTS = "opacity_gate.pt"
OPACITY_META = "opacity.json"
OPACITY_THRESHOLD = 0.5
"""Mean P(opaque) over a track's classified frames at or above which the pipeline abstains
(the Bayes decision between the two labels at equal costs; the gate's probabilities are a
logistic fit's, calibrated on its training distribution)."""
C_GRID = tuple(float(c) for c in np.logspace(-3, 2, 11))
"""Inverse regularisation strengths the cross-validation chooses from."""


def pooled_features(s8, s16) -> np.ndarray:
    """``(N, 304)`` float64: per-channel mean and max of the stride-8 and stride-16 taps."""
    a8, a16 = s8.float(), s16.float()
    parts = [a8.mean((2, 3)), a16.mean((2, 3)), a8.amax((2, 3)), a16.amax((2, 3))]
    return np.concatenate([p.numpy() for p in parts], axis=1).astype(np.float64)


def fit_gate(x: np.ndarray, opaque: np.ndarray, *, seed: int = 0) -> tuple[dict, dict]:
    """Fit the gate: ``(state, info)``, state the tensors' values as numpy arrays (``mean``,
    ``scale``, ``coef``, ``intercept``), info the chosen ``C`` and its cross-validated log loss.
    """
    from sklearn.linear_model import LogisticRegression
    from sklearn.model_selection import GridSearchCV, StratifiedKFold
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(opaque, dtype=int)
    if x.ndim != 2 or len(x) != len(y) or len(set(y.tolist())) != 2:
        raise InvalidInputError(
            f"the gate needs features (N, F) and both labels; got {x.shape}, labels "
            f"{sorted(set(y.tolist()))}"
        )
    search = GridSearchCV(
        make_pipeline(StandardScaler(), LogisticRegression(max_iter=5000)),
        {"logisticregression__C": list(C_GRID)},
        scoring="neg_log_loss",
        cv=StratifiedKFold(5, shuffle=True, random_state=seed),
    ).fit(x, y)
    best = search.best_estimator_
    scaler, lr = best[0], best[-1]
    state = {
        "mean": scaler.mean_.astype(np.float32),
        "scale": scaler.scale_.astype(np.float32),
        "coef": lr.coef_[0].astype(np.float32),
        "intercept": np.float32(lr.intercept_[0]),
    }
    c = float(search.best_params_["logisticregression__C"])
    info = {
        "C": c,
        "C_grid": [float(v) for v in C_GRID],
        "C_on_grid_bound": c in (C_GRID[0], C_GRID[-1]),
        "cv_log_loss": float(-search.best_score_),
    }
    return state, info


def _p_opaque(state: dict, x: np.ndarray) -> np.ndarray:
    z = (np.asarray(x, np.float64) - state["mean"]) / state["scale"]
    logit = z @ np.asarray(state["coef"], np.float64) + float(state["intercept"])
    return 1.0 / (1.0 + np.exp(-logit))


class OpacityGate:
    """The shipped gate: P(opaque) of crops, or of the backbone taps the counting model made.

    ``folder`` (default: the shipped weights) holds ``opacity_gate.pt`` (checksum-verified)
    and ``opacity.json``; ``backbone`` is the frozen stride-16 backbone to share (the counting
    model's), else one is loaded on first use."""

    def __init__(self, folder: Path | None = None, backbone=None) -> None:
        from exolift.perception.models import _state, default_weights_dir

        folder = Path(folder) if folder is not None else default_weights_dir()
        raw = _state(folder / OPACITY_WEIGHTS)
        self.state = {k: v.numpy().astype(np.float64) for k, v in raw.items()}
        meta = folder / OPACITY_META
        self.meta = json.loads(meta.read_text()) if meta.is_file() else {}
        self.threshold = float(self.meta.get("threshold", OPACITY_THRESHOLD))
        self._backbone = backbone

    def from_features(self, s8, s16) -> np.ndarray:
        """P(opaque) ``(N,)`` from the backbone's stride-8 and stride-16 taps."""
        return _p_opaque(self.state, pooled_features(s8, s16))

    def __call__(self, crops: np.ndarray) -> np.ndarray:
        """P(opaque) ``(N,)`` of uint8 128 px crops."""
        from exolift.perception.counting import crop_features

        if self._backbone is None:
            from exolift.perception.backbones import load_backbone

            self._backbone = load_backbone(upto="s16").eval()
        return self.from_features(*crop_features(self._backbone, crops))


# -- data and training (the module's command line) -------------------------------------------
def render(split: str, seed: int, views: int, *, workers: int = 1) -> dict:
    """Close-range crops: ``train``, domain-randomised views of the training types (opaque ones
    included) with training and generated training-range layouts; ``eval``, plain views of the
    held-out types with the held-out and generated test-range layouts (a stream no training
    render uses)."""
    from exolift.perception.dataset import DatasetConfig, ViewPool, render_split
    from exolift.sim.boxes import GENERATED_TEST_RANGE, GENERATED_TRAIN_RANGE, load_catalogue

    cat = load_catalogue()
    held = split == "eval"
    types, layouts = cat.split(held_out=held)
    rng_range = GENERATED_TEST_RANGE if held else GENERATED_TRAIN_RANGE
    pool = ViewPool(tuple(types), tuple(layouts), rng_range, p_generated=0.75)
    if held:
        cfg = DatasetConfig(
            n_train=0, n_test=0, n_test_close=views, views_per_scene=10, seed=seed, arms_prob=0.25
        )
        return render_split(cfg, "test", 0, pool=pool, stream=7, workers=workers)
    cfg = DatasetConfig(
        n_train=0,
        n_test=0,
        n_train_close=views,
        views_per_scene=16,
        seed=seed,
        randomize=True,
        arms_prob=0.25,
    )
    return render_split(cfg, "train", 0, pool=pool, workers=workers)


def _load(prefix: Path) -> tuple[np.ndarray, list[dict]]:
    """A render's crops and labels (``_train`` checks both files exist before any work)."""
    return np.load(str(prefix) + ".npz")["crops"], json.loads(
        Path(str(prefix) + ".json").read_text()
    )


def gate_metrics(p: np.ndarray, metas: list[dict], threshold: float) -> dict:
    """Per box type and overall: crops, mean P(opaque), fraction called opaque; the opaque
    recall and the translucent false-opaque rate at ``threshold``."""
    opaque = np.array([not m["translucent"] for m in metas])
    called = p >= threshold
    per_type = {}
    for t in sorted({m["type_id"] for m in metas}):
        k = np.array([m["type_id"] == t for m in metas])
        per_type[t] = {
            "crops": int(k.sum()),
            "opaque": bool(opaque[k][0]),
            "mean_p_opaque": float(p[k].mean()),
            "called_opaque": float(called[k].mean()),
        }
    return {
        "crops": len(metas),
        "opaque_recall": float(called[opaque].mean()) if opaque.any() else None,
        "translucent_called_opaque": float(called[~opaque].mean()) if (~opaque).any() else None,
        "per_type": per_type,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m exolift.perception.opacity",
        description="Render crops for, train and evaluate the opaque-shell gate.",
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("render", help="render close-range crops with their labels")
    r.add_argument("--split", choices=("train", "eval"), required=True)
    r.add_argument("--seed", type=int, required=True)
    r.add_argument("--views", type=int, required=True, help="close-range views to render")
    r.add_argument("--workers", type=int, default=1)
    r.add_argument("--out", type=Path, required=True, help="prefix of <out>.npz / <out>.json")
    t = sub.add_parser("train", help="fit the gate and write it into a weights folder")
    t.add_argument("--data", type=Path, nargs="+", required=True, help="training prefix(es)")
    t.add_argument("--eval", type=Path, required=True, help="held-out prefix")
    t.add_argument("--out", type=Path, required=True, help="weights folder (with SHA256SUMS)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--data-command", default="", help="recorded: how --data/--eval were made")
    args = ap.parse_args(argv)
    try:
        return _run(args)
    except InvalidInputError as exc:  # at the door, before any work: one line, exit 2
        import sys

        print(f"{ap.prog}: error: {exc}", file=sys.stderr)
        return 2


def _run(args) -> int:
    import torch

    torch.set_num_threads(1)
    if args.cmd == "render":
        if args.views < 1:
            raise InvalidInputError(f"--views must be >= 1, got {args.views}")
        for suffix in (".npz", ".json"):
            if Path(str(args.out) + suffix).exists():
                raise InvalidInputError(
                    f"--out {args.out}: {args.out}{suffix} exists; choose a new prefix"
                )
        t0 = time.perf_counter()
        out = render(args.split, args.seed, args.views, workers=args.workers)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(str(args.out) + ".npz", crops=out["crops"])
        Path(str(args.out) + ".json").write_text(json.dumps(out["crop_meta"]))
        print(f"{len(out['crops'])} crops in {time.perf_counter() - t0:.0f} s -> {args.out}.npz")
        return 0
    return _train(args)


def _train(args) -> int:
    import torch

    for prefix in (*args.data, args.eval):  # all inputs checked before any work
        if not Path(str(prefix) + ".npz").is_file() or not Path(str(prefix) + ".json").is_file():
            raise InvalidInputError(
                f"--data/--eval {prefix}: {prefix}.npz or {prefix}.json not found; render it "
                "first (python -m exolift.perception.opacity render ...)"
            )

    from exolift.perception.backbones import load_backbone
    from exolift.perception.counting import crop_features
    from exolift.perception.models import record_sum

    backbone = load_backbone(upto="s16").eval()
    xs, ys, metas = [], [], []
    for prefix in args.data:
        crops, meta = _load(prefix)
        xs.append(pooled_features(*crop_features(backbone, crops)))
        ys.append([not m["translucent"] for m in meta])
        metas += meta
    x, y = np.concatenate(xs), np.concatenate(ys)
    t0 = time.perf_counter()
    state, info = fit_gate(x, y, seed=args.seed)
    fit_s = time.perf_counter() - t0
    ecrops, emeta = _load(args.eval)
    p_eval = _p_opaque(state, pooled_features(*crop_features(backbone, ecrops)))
    p_train = _p_opaque(state, x)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.save({k: torch.as_tensor(v) for k, v in state.items()}, out / OPACITY_WEIGHTS)
    digest = record_sum(out / OPACITY_WEIGHTS)
    meta = {
        "method": "logistic regression (scikit-learn) on pooled frozen backbone features",
        "threshold": OPACITY_THRESHOLD,
        "weights_sha256": digest,
        "command": "python -m exolift.perception.opacity train --data "
        + " ".join(str(d) for d in args.data)
        + f" --eval {args.eval} --out {args.out} --seed {args.seed}",
        "data_command": args.data_command,
        "fit": {**info, "train_crops": len(y), "train_opaque": int(y.sum()), "fit_s": fit_s},
        "train": gate_metrics(p_train, metas, OPACITY_THRESHOLD),
        "eval_held_out_types": gate_metrics(p_eval, emeta, OPACITY_THRESHOLD),
    }
    (out / OPACITY_META).write_text(json.dumps(meta, indent=2) + "\n")
    print(json.dumps({k: meta[k] for k in ("fit", "eval_held_out_types")}, indent=1))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
