"""The ``exolift`` command line (also ``python -m experiments``)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

# Headless rendering on the CPU; must be set before mujoco is imported anywhere.
os.environ.setdefault("MUJOCO_GL", "egl")


def _add_model(sub) -> None:
    p = sub.add_parser(
        "model",
        help="write one subject's compiled scene (model.xml), segments.csv and rendered PNGs",
        description="Build the scaled human (and exoskeleton and boxes) for one subject.",
    )
    p.add_argument("--height-m", type=float, required=True, help="stature, 1.50-2.05 m")
    p.add_argument("--mass-kg", type=float, required=True, help="body mass, 45-120 kg")
    p.add_argument("--no-exo", action="store_true", help="the human without the exoskeleton")
    p.add_argument("--no-boxes", action="store_true", help="leave the three boxes out")
    p.add_argument("--out", type=Path, required=True, help="output folder (replaced atomically)")
    p.set_defaults(func=_run_model)


def _run_model(args) -> int:
    from experiments.model_cmd import write_model
    from sim.anthropometry import Subject

    subject = Subject(height_m=args.height_m, mass_kg=args.mass_kg)
    files = write_model(subject=subject, out=args.out, exo=not args.no_exo, boxes=not args.no_boxes)
    print(f"wrote {len(files)} files to {args.out}: " + ", ".join(f.name for f in files))
    return 0


def _add_bench(sub) -> None:
    p = sub.add_parser("bench", help="run the performance benchmarks (see benchmarks/)")
    p.add_argument("--out", type=Path, default=None, help="also write the figures as JSON here")
    p.set_defaults(func=_run_bench)


def _run_bench(args) -> int:
    from benchmarks.run import main as bench_main

    return bench_main(out=args.out)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="exolift",
        description="A MuJoCo testbed for active back-support exoskeletons.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_model(sub)
    _add_bench(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    from sim.anthropometry import SubjectError
    from sim.errors import ExoliftError
    from sim.boxes import CatalogueError, UnknownBoxTypeError, UnknownLayoutError
    from sim.paths import MissingAssetError

    try:
        return args.func(args)
    except (
        ExoliftError,
        SubjectError,
        MissingAssetError,
        UnknownBoxTypeError,
        UnknownLayoutError,
        CatalogueError,
    ) as exc:
        print(f"exolift: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
