"""``exolift safety``: every single fault on every target it applies to, and what caught it."""

from __future__ import annotations

from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "safety",
        help="inject every single fault in closed loop; safety.md + safety.parquet",
    )
    p.add_argument("--out", type=Path, default=Path("runs/safety"), help="output folder")
    p.add_argument("--quick", action="store_true", help="a reduced set of faults (for CI)")
    p.add_argument("--overwrite", action="store_true", help="replace a folder exolift wrote")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from exolift.experiments import safety
    from exolift.experiments.progress import Progress
    from exolift.io import check_output

    check_output(args.out, overwrite=args.overwrite)
    with Progress("safety") as bar:
        rows = safety.run_campaign(safety.QUICK if args.quick else None, progress=bar)
    safety.write(rows, args.out, overwrite=args.overwrite)
    bad = [r for r in rows if not r["detected"]]
    print(f"{len(rows)} faults, {len(rows) - len(bad)} detected; {args.out / 'safety.md'}")
    return 0
