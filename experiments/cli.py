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


def _add_trial(sub) -> None:
    p = sub.add_parser(
        "trial",
        help="run one closed-loop trial; writes summary.json and timeseries.parquet",
        description="One virtual lifting trial (baseline stoop lifting or the walk-to-box "
        "validation protocol) with the human tracking its motion, the exoskeleton's controller "
        "in the loop, static optimisation and the EMG proxy.",
    )
    p.add_argument("--protocol", choices=("baseline", "validation"), required=True)
    p.add_argument(
        "--condition",
        choices=("no_exo", "low", "medium", "strong", "static", "adaptive"),
        required=True,
        help="baseline: no_exo/low/medium/strong; validation: no_exo/static/adaptive",
    )
    p.add_argument("--payload-kg", type=float, default=10.0, help="baseline box: 5, 10 or 15")
    p.add_argument(
        "--subject",
        type=int,
        default=None,
        help="virtual subject N of the cohort (default: the mean subject, 1.76 m / 72 kg)",
    )
    p.add_argument("--cohort-seed", type=int, default=0, help="seed of the virtual cohort")
    p.add_argument("--seed", type=int, default=0, help="trial seed (motion variation, noise)")
    p.add_argument(
        "--perception",
        choices=("vision", "oracle", "confusion"),
        default=None,
        help="payload class source for adaptive trials (default: oracle)",
    )
    p.add_argument(
        "--ablate",
        action="append",
        default=[],
        metavar="NAME",
        help="dob, velocity_term, payload_gain or sea (repeatable)",
    )
    p.add_argument("--config", type=Path, default=None, help="TOML file of further settings")
    p.add_argument("--video", action="store_true", help="also render video.mp4")
    p.add_argument("--rerun", action="store_true", help="also write trial.rrd")
    p.add_argument("--out", type=Path, required=True, help="trial folder (replaced atomically)")
    p.set_defaults(func=_run_trial)


def _run_trial(args) -> int:
    from dataclasses import replace

    from experiments.cohort import MEAN_SUBJECT, virtual_subject
    from experiments.progress import Progress
    from experiments.run_trial import TrialOptions, load_config, run_trial, write_trial
    from experiments.trial import TrialError, TrialSpec

    opts = load_config(args.config) if args.config else TrialOptions()
    changes = {}
    if args.perception:
        changes["perception"] = args.perception
    if args.ablate:
        changes["ablations"] = tuple(dict.fromkeys([*opts.ablations, *args.ablate]))
    if args.video:
        changes["video"] = True
    if args.rerun:
        changes["rerun"] = True
    opts = replace(opts, **changes)
    if args.protocol == "baseline" and args.condition in ("static", "adaptive"):
        raise TrialError(
            f"condition {args.condition} belongs to the validation protocol; "
            "use no_exo, low, medium or strong with --protocol baseline"
        )
    if args.protocol == "validation" and args.condition in ("low", "medium", "strong"):
        raise TrialError(
            f"condition {args.condition} belongs to the baseline protocol; "
            "use no_exo, static or adaptive with --protocol validation"
        )
    subject = (
        MEAN_SUBJECT
        if args.subject is None
        else virtual_subject(args.subject, cohort_seed=args.cohort_seed)
    )
    spec = TrialSpec(
        protocol=args.protocol,
        condition=args.condition,
        payload_kg=args.payload_kg,
        subject=subject,
        seed=args.seed,
        motion=opts.motion,
        physics_dt_s=opts.physics_dt_s,
        log_hz=opts.log_hz,
    )
    with Progress(f"trial {args.protocol}/{args.condition}") as bar:
        run = run_trial(spec, opts, progress=bar.update)
    files = write_trial(args.out, run, extra_files=_extras(opts))
    m = run["summary"]["metrics"]
    print(
        f"wrote {', '.join(f.name for f in files)} to {args.out}: "
        f"peak L5/S1 {m['l5s1_moment_peak_nm']:.0f} Nm, "
        f"exo hip torque peak {m['exo_hip_torque_peak_nm']:.1f} Nm, "
        f"{run['summary']['realtime_factor']:.1f}x real time"
    )
    return 0


def _extras(opts):
    def write(tmp, run):
        if opts.video:
            from experiments.video import write_video

            write_video(tmp / "video.mp4", run, fps=opts.video_fps, size=opts.video_size)
        if opts.rerun:
            from experiments.rerun_log import write_rrd

            write_rrd(tmp / "trial.rrd", run)

    return write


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
    _add_trial(sub)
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
