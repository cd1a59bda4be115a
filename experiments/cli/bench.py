"""``exolift bench``: the performance benchmarks."""

from __future__ import annotations

from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("bench", help="run the performance benchmarks (see benchmarks/)")
    p.add_argument("--out", type=Path, default=None, help="also write the figures as JSON here")
    p.add_argument(
        "--overwrite", action="store_true", help="replace an earlier exolift bench file --out"
    )
    p.add_argument(
        "--campaigns",
        action="store_true",
        help="also run the baseline and validation campaigns whole on 1 and 2 workers "
        "(about an hour at 12 subjects)",
    )
    p.add_argument(
        "--campaign-subjects",
        type=int,
        default=12,
        metavar="N",
        help="subjects of the --campaigns campaigns (default 12, the issue's 12 x 12 and 12 x 3)",
    )
    p.set_defaults(func=_run_bench)


def _run_bench(args) -> int:
    from exolift.benchmarks.run import main as bench_main
    from exolift.io import check_output_file

    if args.campaign_subjects < 1:
        from exolift.errors import InvalidInputError

        raise InvalidInputError(
            f"--campaign-subjects must be at least 1, got {args.campaign_subjects}"
        )
    if args.out is not None:
        check_output_file(args.out, overwrite=args.overwrite)
    return bench_main(
        out=args.out, campaigns=args.campaigns, campaign_subjects=args.campaign_subjects
    )
