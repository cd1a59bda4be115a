"""``exolift bench``: the performance benchmarks."""

from __future__ import annotations

from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("bench", help="run the performance benchmarks (see benchmarks/)")
    p.add_argument("--out", type=Path, default=None, help="also write the figures as JSON here")
    p.add_argument(
        "--overwrite", action="store_true", help="replace an earlier exolift bench file --out"
    )
    p.set_defaults(func=_run_bench)


def _run_bench(args) -> int:
    from exolift.benchmarks.run import main as bench_main
    from exolift.io import check_output_file

    if args.out is not None:
        check_output_file(args.out, overwrite=args.overwrite)
    return bench_main(out=args.out)
