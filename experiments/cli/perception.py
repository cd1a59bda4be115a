"""``exolift perception {dataset,train,eval}``: synthetic data, training, evaluation.

Wired into ``exolift`` by :mod:`experiments.cli.main` (``add_parser(subparsers)``); uses only
the public API of ``perception`` (dataset, train, models, classifier). Outputs are written
atomically (a temporary folder renamed into place when complete).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from exolift.errors import ExoliftError  # noqa: E402

__all__ = ["add_parser"]


class PerceptionCliError(ExoliftError):
    """Bad command-line input for ``exolift perception``."""


def _positive(kind):
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        return value  # the range is checked in the handler (one line, exit 2)

    return parse


def add_parser(subparsers) -> None:
    """Add the ``perception`` subcommand (with ``dataset``, ``train``, ``eval``)."""
    p = subparsers.add_parser(
        "perception",
        help="synthetic hip-camera data, detector/classifier training and evaluation",
        description="Render labelled data, train the box detector and payload classifiers, "
        "evaluate them on held-out box types and layouts.",
    )
    sub = p.add_subparsers(dest="perception_command", required=True, metavar="STEP")

    d = sub.add_parser(
        "dataset",
        help="render labelled images (train + held-out test split)",
        description="Render labelled hip-camera images with exact boxes.",
    )
    d.add_argument(
        "--out", type=Path, required=True, help="output folder (new, or see --overwrite)"
    )
    _add_overwrite(d)
    d.add_argument("--seed", type=int, default=0, help="master seed (default 0)")
    d.add_argument("--n-train", type=_positive(int), default=1600, help="training views (1600)")
    d.add_argument("--n-test", type=_positive(int), default=500, help="held-out views (500)")
    d.add_argument(
        "--n-train-close",
        type=_positive(int),
        default=0,
        help="extra close-range training views that only add classifier crops (0)",
    )
    d.add_argument(
        "--n-test-close",
        type=_positive(int),
        default=0,
        help="extra close-range held-out views for classifier crops (0)",
    )
    d.add_argument("--views-per-scene", type=int, default=16, help="views per random scene (16)")
    d.add_argument(
        "--close-range",
        type=float,
        nargs=2,
        default=(1.2, 2.3),
        metavar=("MIN", "MAX"),
        help="camera-to-box distance of the close-range views, m (1.2 2.3: the latch range)",
    )
    d.add_argument(
        "--crop-jitter",
        type=_positive(int),
        default=0,
        help="extra crops per box with jittered box edges (detector-like errors; 0)",
    )
    d.add_argument(
        "--layouts",
        choices=("catalogue", "generated", "mixed"),
        default="catalogue",
        help="box contents: the catalogue's layouts of each split, generated ones (disjoint "
        "index ranges for train and test), or half and half (catalogue)",
    )
    d.add_argument(
        "--randomize",
        action="store_true",
        help="domain randomisation: shell tints and opacity, floor tint, more clutter",
    )
    d.add_argument(
        "--arms-prob",
        type=_positive(float),
        default=0.0,
        help="fraction of views with the wearer's forearms and hands in view (0)",
    )
    d.add_argument(
        "--approach",
        action="store_true",
        help="each scene's views follow one walking approach to a box, with gait motion",
    )
    d.add_argument(
        "--crop-size", type=_positive(int), default=128, help="classifier crop side, px (128)"
    )
    d.add_argument("--workers", type=int, default=2, help="render processes (2)")
    d.set_defaults(func=_run_dataset)

    t = sub.add_parser(
        "train",
        help="train the detector and classifiers on a dataset",
        description="Train the detector head and both payload heads (frozen "
        "pretrained backbone), and the from-scratch comparison.",
    )
    t.add_argument(
        "--data",
        type=Path,
        nargs="+",
        required=True,
        help="folder(s) from `perception dataset` (several are concatenated)",
    )
    t.add_argument(
        "--out", type=Path, required=True, help="weights folder (new, or see --overwrite)"
    )
    _add_overwrite(t)
    t.add_argument(
        "--detector-from",
        type=Path,
        default=None,
        help="keep the detector head (and its metrics) of this weights folder instead of "
        "training one",
    )
    t.add_argument(
        "--feature-cache",
        type=Path,
        default=None,
        help="file caching the frozen backbone's crop features between runs (numpy arrays "
        "only, read without pickle; a cache in another format is ignored and rewritten)",
    )
    t.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    t.add_argument("--det-epochs", type=_positive(int), default=30, help="detector epochs (30)")
    t.add_argument(
        "--cls-epochs",
        type=_positive(int),
        default=80,
        help="most classifier-head epochs (80; early stopping on validation, patience 12)",
    )
    t.add_argument(
        "--scratch-epochs",
        type=_positive(int),
        default=4,
        help="most epochs of the from-scratch comparison networks (4; early stopping on "
        "validation, patience 3; 0 skips them)",
    )
    t.set_defaults(func=_run_train)

    e = sub.add_parser(
        "eval",
        help="evaluate the heads and the detector on freshly rendered views (four groups)",
        description="Render views never used in training and score every classifier head on "
        "four groups (training types x training layouts, training types x unseen layouts, "
        "unseen translucent types x unseen layouts, unseen opaque types): accuracy, confusion, "
        "calibration error and abstention under the shipped temperature; and the detector's "
        "recall on unseen shell colours. Writes eval.json and eval.md. With --data, the "
        "earlier evaluation of a dataset's test split instead (metrics.json).",
    )
    e.add_argument(
        "--data",
        type=Path,
        nargs="+",
        default=None,
        help="score these `perception dataset` folders' test splits instead of rendering",
    )
    e.add_argument("--weights", type=Path, default=None, help="weights (default: shipped)")
    e.add_argument("--out", type=Path, required=True, help="output folder (new, or --overwrite)")
    _add_overwrite(e)
    e.add_argument(
        "--seed",
        type=int,
        default=2026,
        help="render seed (2026; the groups' seed streams are never a dataset split's)",
    )
    e.add_argument(
        "--views-per-group",
        type=_positive(int),
        default=150,
        help="close-range views rendered per group, 1-4 crops each (150)",
    )
    e.add_argument(
        "--detector-views",
        type=_positive(int),
        default=200,
        help="full frames of held-out box types for the detector's recall (200; 0 skips)",
    )
    e.add_argument(
        "--heads",
        nargs="+",
        default=["cnn", "attention"],
        help="heads: cnn, attention, counting (the item-density model; default cnn attention)",
    )
    e.add_argument(
        "--p-generated",
        type=_positive(float),
        default=0.75,
        help="share of generated layouts among unseen contents (0.75; the rest: the "
        "catalogue's held-out layouts)",
    )
    e.add_argument(
        "--arms-prob",
        type=_positive(float),
        default=0.0,
        help="fraction of views with the wearer's forearms in view (0)",
    )
    e.add_argument("--workers", type=int, default=1, help="render processes (1)")
    e.set_defaults(func=_run_eval)


def _add_overwrite(p) -> None:
    p.add_argument(
        "--overwrite", action="store_true", help="replace --out if exolift wrote it earlier"
    )


def _check_out(args, size_bytes: int) -> None:
    """Refuse an --out exolift may not write, before any work (exolift.io.check_output)."""
    from exolift.io import check_output

    check_output(args.out, overwrite=args.overwrite, size_bytes=size_bytes)


def _number(flag: str, value, **kw):
    from exolift.validate import number

    return number(flag, value, error=PerceptionCliError, **kw)


def _check_flags(args, *, at_least_1: tuple[str, ...], at_least_0: tuple[str, ...]) -> None:
    """Counts and seeds: whole numbers in range, before any work (one line, exit 2)."""
    for names, lo in ((at_least_1, 1), (at_least_0, 0)):
        for name in names:
            flag = "--" + name.replace("_", "-")
            value = _number(flag, getattr(args, name), integer=True, ge=lo)
            _number(flag, value, integer=True, le=2**63 - 1 if name == "seed" else 10**7)


def _bar(total: int, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="img", file=sys.stderr, dynamic_ncols=True)


def _run_dataset(args) -> int:
    from exolift.io import atomic_dir
    from exolift.perception.dataset import DatasetConfig, generate

    if args.views_per_scene < 1 or args.workers < 1:
        raise PerceptionCliError("--views-per-scene and --workers must be >= 1")
    _check_flags(
        args,
        at_least_1=("n_train", "n_test", "views_per_scene", "workers"),
        at_least_0=("seed", "n_train_close", "n_test_close", "crop_jitter"),
    )
    _number("--arms-prob", args.arms_prob, ge=0.0, le=1.0)
    _number("--crop-size", args.crop_size, integer=True, ge=16, le=1024)
    lo, hi = (_number("--close-range", v, gt=0.0, le=20.0) for v in args.close_range)
    if lo >= hi:
        raise PerceptionCliError(
            f"--close-range MIN MAX must have MIN < MAX, got {lo:g} {hi:g}; pass e.g. 1.2 2.3"
        )
    cfg = DatasetConfig(
        n_train=args.n_train,
        n_test=args.n_test,
        n_train_close=args.n_train_close,
        n_test_close=args.n_test_close,
        views_per_scene=args.views_per_scene,
        close_range_m=tuple(args.close_range),
        crop_jitter=args.crop_jitter,
        seed=args.seed,
        layouts=args.layouts,
        randomize=args.randomize,
        arms_prob=float(args.arms_prob),
        approach=args.approach,
        crop_size=args.crop_size,
    )
    total = args.n_train + args.n_test + args.n_train_close + args.n_test_close
    _check_out(args, total * 100_000)
    with _bar(total, "rendering") as bar, atomic_dir(args.out, overwrite=args.overwrite) as tmp:
        info = generate(cfg, tmp, workers=args.workers, progress=bar.update)
    for split, s in info["splits"].items():
        print(
            f"{split}: {s['frames']} frames, {s['boxes']} labelled boxes, {s['crops']} crops "
            f"(per class {s['crops_per_class']}), types {', '.join(s['types'])}"
        )
    print(f"wrote {args.out}")
    return 0


def _run_train(args) -> int:
    import torch

    from exolift.io import atomic_dir
    from exolift.perception import train as tr

    _check_flags(
        args, at_least_1=("det_epochs", "cls_epochs"), at_least_0=("seed", "scratch_epochs")
    )
    _check_out(args, 50_000_000)
    torch.manual_seed(args.seed)
    train, test = tr.load_data(args.data)
    n = len(train["rgb"])
    # what training needs, checked before it starts (the payload heads are scored on the test
    # split's crops only after the detector's epochs: an empty split used to fail there)
    data = " ".join(str(d) for d in args.data)
    for split, have, fix in (
        ("training", len(train["crops"]), "--n-train N or --n-train-close N"),
        ("test", len(test["crops"]), "--n-test N or --n-test-close N (e.g. 50)"),
    ):
        if not have:
            raise PerceptionCliError(
                f"--data {data}: the {split} split has no classifier crops; render them with "
                f"`exolift perception dataset {fix}` or add a folder that has them"
            )
    if not n and args.detector_from is None:
        raise PerceptionCliError(
            f"--data {data}: no training frames for the detector; render some with "
            "`exolift perception dataset --n-train N` or keep a trained one with --detector-from"
        )
    kept = None
    if args.detector_from is not None:
        src = Path(args.detector_from)
        if not (src / "detector_head.pt").is_file():
            raise PerceptionCliError(f"{src / 'detector_head.pt'} not found (--detector-from)")
        from exolift.perception.models import verify_weights

        verify_weights(src / "detector_head.pt")  # never re-bless a tampered detector
        kept = {"bytes": (src / "detector_head.pt").read_bytes(), "metrics": None}
        if (src / "metrics.json").is_file():
            kept["metrics"] = json.loads((src / "metrics.json").read_text()).get("detector")
    with (
        _bar(2 * n + 6 * len(train["crops"]), "training") as bar,
        atomic_dir(args.out, overwrite=args.overwrite) as tmp,
    ):
        if kept is None:
            det_head, det_metrics = tr.train_detector(
                train, seed=args.seed, epochs=args.det_epochs, progress=bar.update
            )
        heads, cls_metrics = tr.train_classifiers(
            train,
            test,
            seed=args.seed,
            epochs=args.cls_epochs,
            scratch_epochs=args.scratch_epochs,
            scratch=args.scratch_epochs > 0,
            progress=bar.update,
            feature_cache=args.feature_cache,
        )
        if kept is None:
            from exolift.perception.backbones import load_backbone

            det_test = tr.evaluate_detector(
                load_backbone(upto="s16").eval(), det_head, test["rgb"], test["labels"]
            )
            det_all = {**det_metrics, "test_held_out": det_test}
        else:
            det_all = {**(kept["metrics"] or {}), "kept_from": str(args.detector_from)}
        metrics = {
            "seed": args.seed,
            "detector": det_all,
            "classifiers": cls_metrics,
            "dataset": [json.loads((Path(d) / "dataset.json").read_text()) for d in args.data],
        }
        if len(metrics["dataset"]) == 1:
            metrics["dataset"] = metrics["dataset"][0]
        if kept is None:
            tr.save_weights(tmp, det_head, heads)
        else:
            tr.save_weights(tmp, None, heads)
            (tmp / "detector_head.pt").write_bytes(kept["bytes"])
        cmd = (
            "exolift perception train " + " ".join(shlex.quote(a) for a in sys.argv[3:])
            if sys.argv[1:3] == ["perception", "train"]
            else "exolift perception train "
            + f"--data {' '.join(map(str, args.data))} --out {args.out} --seed {args.seed} "
            f"--det-epochs {args.det_epochs} "
            f"--cls-epochs {args.cls_epochs} --scratch-epochs {args.scratch_epochs}"
            + (f" --detector-from {args.detector_from}" if args.detector_from else "")
        )
        tr.write_manifest(tmp, cmd, metrics)
    _print_metrics(metrics)
    print(f"wrote {args.out}")
    return 0


def _run_eval(args) -> int:
    if args.data is None:
        return _run_eval_groups(args)
    return _run_eval_data(args)


def _run_eval_groups(args) -> int:
    from exolift.errors import InvalidInputError
    from exolift.io import atomic_dir
    from exolift.perception import eval as ev
    from exolift.perception.classifier import HEADS
    from exolift.perception.models import default_weights_dir, verify_weights

    _check_flags(
        args,
        at_least_1=("views_per_group", "workers"),
        at_least_0=("seed", "detector_views"),
    )
    for flag, v in (("--p-generated", args.p_generated), ("--arms-prob", args.arms_prob)):
        _number(flag, v, ge=0.0, le=1.0)
    known = (*HEADS, ev.COUNTING)
    bad = [h for h in args.heads if h not in known]
    if bad:
        raise PerceptionCliError(
            f"--heads {bad[0]!r} unknown; use one or more of {', '.join(known)}"
        )
    folder = Path(args.weights) if args.weights is not None else default_weights_dir()
    if not folder.is_dir():
        raise PerceptionCliError(f"--weights {folder} is not a folder; pass a weights folder")
    from exolift.perception.counting import COUNTING_WEIGHTS

    names = [COUNTING_WEIGHTS if h == ev.COUNTING else f"classifier_{h}.pt" for h in args.heads]
    if all(h == ev.COUNTING for h in args.heads):
        names.append("classifier_cnn.pt")  # its backbone and the detector come with it
    for name in ("detector_head.pt", *names):
        verify_weights(folder / name)  # refuse missing or tampered weights before rendering
    try:
        cfg = ev.EvalConfig(
            views_per_group=args.views_per_group,
            detector_views=args.detector_views,
            seed=args.seed,
            heads=tuple(dict.fromkeys(args.heads)),
            workers=args.workers,
            p_generated=float(args.p_generated),
            arms_prob=float(args.arms_prob),
        )
    except InvalidInputError as exc:
        raise PerceptionCliError(str(exc)) from None
    _check_out(args, 2_000_000)
    total = len(ev.GROUPS) * args.views_per_group + args.detector_views
    with _bar(total, "rendering") as bar, atomic_dir(args.out, overwrite=args.overwrite) as tmp:
        res = ev.evaluate(cfg, folder, progress=bar.update)
        ev.write(res, tmp)
    print(ev.markdown_table(res), end="")
    print(f"wrote {args.out}")
    return 0


def _run_eval_data(args) -> int:
    import torch

    from exolift.io import atomic_dir
    from exolift.perception import dataset as ds
    from exolift.perception import train as tr
    from exolift.perception.classifier import HEADS, crops_to_input
    from exolift.perception.models import load_models

    _check_flags(args, at_least_1=(), at_least_0=("seed",))
    _check_out(args, 1_000_000)
    torch.manual_seed(args.seed)
    test = tr.concat_splits([ds.load(d, "test") for d in args.data])
    out = {"seed": args.seed, "weights": str(args.weights or "shipped"), "classifiers": {}}
    with atomic_dir(args.out, overwrite=args.overwrite) as tmp:
        for head in HEADS:
            det, cls = load_models(args.weights, head=head)
            if "detector" not in out:
                out["detector"] = tr.evaluate_detector(
                    det.backbone, det.head, test["rgb"], test["labels"]
                )
            crops, geom, y = tr.crop_arrays(test)
            with torch.no_grad():
                logits = torch.cat(
                    [
                        cls(crops_to_input(crops[i : i + 64]), geom[i : i + 64])
                        for i in range(0, len(crops), 64)
                    ]
                )
            out["classifiers"][head] = tr.accuracy_metrics(logits, y, test["crop_meta"])
        (tmp / "metrics.json").write_text(json.dumps(out, indent=2))
    d = out["detector"]
    print(f"detector AP@0.5 held out: {d['ap50_all']:.3f} (in ToF range {d['ap50_in_range']:.3f})")
    for head, m in out["classifiers"].items():
        print(
            f"classifier {head}: held-out accuracy {m['accuracy']:.3f} (n={m['n']}; per class "
            + ", ".join(f"{a:.2f}" for a in m["accuracy_per_class"])
            + f"; latch range {m['accuracy_latch_range']:.3f}, n={m['n_latch_range']})"
        )
    print(f"wrote {args.out}")
    return 0


def _print_metrics(m: dict) -> None:
    d = m["detector"]
    if "val" in d and "test_held_out" in d:
        print(
            f"detector AP@0.5: val (in-distribution) {d['val']['ap50_all']:.3f}, "
            f"held out {d['test_held_out']['ap50_all']:.3f} "
            f"(in ToF range {d['test_held_out']['ap50_in_range']:.3f})"
        )
    for k, v in m["classifiers"].items():
        if isinstance(v, dict) and "test_held_out" in v:
            t = v["test_held_out"]
            print(
                f"classifier {k}: val {v['val_in_distribution']['accuracy']:.3f}, "
                f"held out {t['accuracy']:.3f} (per class "
                + ", ".join(f"{a:.2f}" for a in t["accuracy_per_class"])
                + f"; latch range {t['accuracy_latch_range']:.3f}, n={t['n_latch_range']})"
            )
