"""The ``exolift`` command line (also ``python -m exolift``)."""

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
    from exolift.experiments.model_cmd import write_model
    from exolift.sim.anthropometry import Subject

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

    from exolift.experiments.cohort import MEAN_SUBJECT, virtual_subject
    from exolift.experiments.progress import Progress
    from exolift.experiments.run_trial import TrialOptions, load_config, run_trial, write_trial
    from exolift.experiments.trial import TrialError, TrialSpec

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
        held_out_boxes=opts.held_out_boxes,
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
            from exolift.experiments.video import write_video

            write_video(tmp / "video.mp4", run, fps=opts.video_fps, size=opts.video_size)
        if opts.rerun:
            from exolift.experiments.rerun_log import write_rrd

            write_rrd(tmp / "trial.rrd", run)

    return write


def _add_demo(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="the main job: a small validation campaign with report, figures and a video",
        description="Two virtual subjects walk to three boxes (5/10/15 kg) and lift each: no "
        "exoskeleton vs static vs adaptive assistance driven by the rendered hip camera; "
        "report, figures, statistics and one trial video. A few minutes on 2 cores.",
    )
    p.add_argument("--out", type=Path, default=Path("runs/demo"), help="output folder")
    p.add_argument("--subjects", type=int, default=2, help="virtual subjects (default 2)")
    p.add_argument("--rounds", type=int, default=1, help="rounds of the protocol (default 1)")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default 2)")
    p.add_argument("--perception", choices=("vision", "oracle", "confusion"), default="vision")
    p.add_argument("--no-video", action="store_true", help="skip the trial video")
    p.add_argument("--resume", action="store_true", help="finish an interrupted demo")
    p.set_defaults(func=_run_demo)


def _run_demo(args) -> int:
    from exolift.experiments.demo import run_demo

    info = run_demo(
        args.out,
        subjects=args.subjects,
        rounds=args.rounds,
        workers=args.workers,
        perception=args.perception,
        video=not args.no_video,
        resume=args.resume,
    )
    tr = info["trials"]
    print(
        f"demo: {tr['done'] + tr['skipped']} of {tr['total']} trials in "
        f"{info['wall_s']['total']:.0f} s"
    )
    for what, where in info["made"].items():
        print(f"  {what:9s} {where}")
    if info["analysis_error"]:
        print(f"exolift: error: analysis: {info['analysis_error']}", file=sys.stderr)
    if tr["failed"]:
        for tid, err in info["failures"].items():
            print(f"  failed {tid}: {err}", file=sys.stderr)
        return 1
    return 0 if not info["analysis_error"] else 1


def _add_bench(sub) -> None:
    p = sub.add_parser("bench", help="run the performance benchmarks (see benchmarks/)")
    p.add_argument("--out", type=Path, default=None, help="also write the figures as JSON here")
    p.set_defaults(func=_run_bench)


def _run_bench(args) -> int:
    from exolift.benchmarks.run import main as bench_main

    return bench_main(out=args.out)


def _add_campaign(sub) -> None:
    p = sub.add_parser(
        "campaign",
        help="run a virtual cohort's trials in parallel (resumable), then the analysis and report",
        description="A campaign: every trial of the paper's baseline study (stoop lifting, "
        "3 no-exoskeleton + 3 levels x 3 payloads, or the 8-condition fractional design) or of "
        "the validation study (no exoskeleton, static, adaptive) for N virtual subjects; each "
        "trial written atomically to DIR/trials/<trial_id>/, campaign.json tracking each "
        "trial's status, then results.parquet, the analysis and report.md (docs/campaigns.md).",
    )
    p.add_argument("protocol", choices=("baseline", "validation"))
    p.add_argument("--subjects", type=int, default=12, help="virtual subjects (default 12)")
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="trials at once (default: this machine's CPU count; the cluster's CPUs with ray)",
    )
    p.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="local worker processes (spawn) or Ray tasks (pip install exolift[ray])",
    )
    p.add_argument(
        "--ray-address",
        default=None,
        help="Ray cluster address for --backend ray (default: $RAY_ADDRESS, else a "
        "local Ray instance)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="finish the campaign in --out: skip finished trials, redo the others",
    )
    p.add_argument(
        "--design",
        choices=("full", "fractional"),
        default="full",
        help="baseline: all 12 conditions or the paper's 8-condition fractional design",
    )
    p.add_argument(
        "--perception",
        choices=("oracle", "vision", "confusion"),
        default="oracle",
        help="payload class source of the adaptive trials (default: oracle)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="campaign seed (every trial's seed "
        "derives from it, the subject, condition and payload)",
    )
    p.add_argument("--cohort-seed", type=int, default=0, help="seed of the virtual cohort")
    p.add_argument(
        "--duration-s",
        type=float,
        default=None,
        help="baseline acquisition length (default 30 s; shorter for demos/tests)",
    )
    p.add_argument("--cycles", type=int, default=None, help="baseline lifting cycles (default 7)")
    p.add_argument(
        "--rounds",
        type=int,
        default=None,
        help="validation rounds, each box lifted once per round (default 3)",
    )
    p.add_argument(
        "--held-out-boxes",
        action="store_true",
        help="validation boxes of the types and layouts the vision models never trained on",
    )
    p.add_argument(
        "--no-report",
        action="store_true",
        help="stop after results.parquet (no analysis or report)",
    )
    p.add_argument("--out", type=Path, required=True, help="campaign folder")
    p.set_defaults(func=_run_campaign)


def _run_campaign(args) -> int:
    from exolift.experiments.backends import make_backend
    from exolift.experiments.campaign import CampaignDesign, build_results, run_campaign

    design = CampaignDesign(
        protocol=args.protocol,
        design=args.design,
        subjects=args.subjects,
        seed=args.seed,
        cohort_seed=args.cohort_seed,
        perception=args.perception,
        duration_s=args.duration_s,
        cycles=args.cycles,
        rounds=args.rounds,
        held_out_boxes=args.held_out_boxes,
    )
    workers = args.workers
    if workers is not None and workers < 1:
        from exolift.experiments.backends import BackendError

        raise BackendError(f"--workers must be at least 1, got {workers}")
    with make_backend(args.backend, workers, ray_address=args.ray_address) as backend:
        res = run_campaign(
            args.out, design, backend, resume=args.resume, analyse=not args.no_report
        )
    if args.no_report and res.done + res.skipped > 0:
        try:
            build_results(args.out)
        except Exception as exc:  # noqa: BLE001 - reported below as the analysis error
            res.analysis_error = str(exc)
    print(
        f"campaign {args.protocol} in {args.out}: {res.done} run, {res.skipped} already done, "
        f"{res.failed} failed of {res.total} trials in {res.wall_s:.0f} s"
    )
    for tid, err in sorted(res.failures.items()):
        print(f"  failed {tid}: {err}", file=sys.stderr)
    if res.analysis_error:
        print(f"exolift: error: analysis: {res.analysis_error}", file=sys.stderr)
    elif not args.no_report and (args.out / "report.md").exists():
        print(f"report: {args.out / 'report.md'}")
    if res.failed:
        print(
            f"exolift: error: {res.failed} trial(s) failed (see campaign.json); "
            "rerun with --resume to retry them",
            file=sys.stderr,
        )
    return 0 if res.ok else 1


def _add_report(sub) -> None:
    p = sub.add_parser(
        "report",
        help="(re)build results.parquet if missing and write the analysis and report.md",
        description="The analysis (optimization.json / stats.json) and report.md with figures "
        "of an existing campaign folder; results.parquet is built from the trial folders if "
        "missing (or always with --rebuild).",
    )
    p.add_argument("dir", type=Path, help="campaign folder")
    p.add_argument(
        "--rebuild",
        action="store_true",
        help="rebuild results.parquet from the trial folders even if it exists",
    )
    p.set_defaults(func=_run_report)


def _run_report(args) -> int:
    from exolift.experiments.campaign import CampaignError, build_and_analyse

    if not args.dir.is_dir():
        raise CampaignError(f"{args.dir} is not a folder; pass a campaign folder")
    files = build_and_analyse(args.dir, rebuild=args.rebuild)
    print(f"wrote {len(files)} files in {args.dir}; report: {args.dir / 'report.md'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from exolift import __version__

    parser = argparse.ArgumentParser(
        prog="exolift",
        description="A MuJoCo testbed for active back-support exoskeletons.",
    )
    parser.add_argument("--version", action="version", version=f"exolift {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_demo(sub)
    _add_model(sub)
    _add_trial(sub)
    from exolift.perception.cli import add_parser as _add_perception

    _add_perception(sub)
    _add_bench(sub)
    _add_campaign(sub)
    _add_report(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    from exolift.errors import ExoliftError

    try:
        return args.func(args)
    except ExoliftError as exc:
        print(f"exolift: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
