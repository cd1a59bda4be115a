"""``exolift bench``: the performance benchmarks."""

from __future__ import annotations

from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("bench", help="run the performance benchmarks (see benchmarks/)")
    p.add_argument("--out", type=Path, default=None, help="also write the figures as JSON here")
    p.set_defaults(func=_run_bench)


def _run_bench(args) -> int:
    from exolift.benchmarks.run import main as bench_main

    return bench_main(out=args.out)
