"""``exolift demo``, ``exolift campaign`` and ``exolift report``: many trials and their analysis."""

from __future__ import annotations

import sys
from pathlib import Path

from exolift.vocabulary import PERCEPTION_MODES, PROTOCOLS


def add_demo_parser(sub) -> None:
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
    p.add_argument(
        "--workers", type=_workers, default=None, help="worker processes, or auto (default 2)"
    )
    p.add_argument("--perception", choices=PERCEPTION_MODES, default="vision")
    p.add_argument("--no-video", action="store_true", help="skip the trial video")
    p.add_argument("--resume", action="store_true", help="finish an interrupted demo")
    p.add_argument(
        "--overwrite", action="store_true", help="start again in --out if exolift wrote it earlier"
    )
    p.set_defaults(func=_run_demo)


def _run_demo(args) -> int:
    from exolift.experiments.demo import run_demo

    _check_counts(args, ("subjects", "rounds", "workers"))
    info = run_demo(
        args.out,
        subjects=args.subjects,
        rounds=args.rounds,
        workers=args.workers,
        perception=args.perception,
        video=not args.no_video,
        resume=args.resume,
        overwrite=args.overwrite,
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


def add_campaign_parser(sub) -> None:
    p = sub.add_parser(
        "campaign",
        help="run a virtual cohort's trials in parallel (resumable), then the analysis and report",
        description="A campaign: every trial of the paper's baseline study (stoop lifting, "
        "3 no-exoskeleton + 3 levels x 3 payloads, or the 8-condition fractional design) or of "
        "the validation study (no exoskeleton, static, adaptive) for N virtual subjects; each "
        "trial written atomically to DIR/trials/<trial_id>/, campaign.json tracking each "
        "trial's status, then results.parquet, the analysis and report.md (docs/campaigns.md).",
    )
    p.add_argument("protocol", choices=PROTOCOLS)
    p.add_argument("--subjects", type=int, default=12, help="virtual subjects (default 12)")
    p.add_argument(
        "--workers",
        type=_workers,
        default=None,
        help="trials at once, or auto: the CPUs this process may use (default: auto; the "
        "cluster's CPUs with ray)",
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
        choices=PERCEPTION_MODES,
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
        "--perception-head",
        choices=("cnn", "attention", "counting"),
        default=None,
        help="classifier head of the vision pipeline (vision, fused; default counting)",
    )
    p.add_argument(
        "--perception-detector",
        choices=("shipped", "dr"),
        default=None,
        help="detector head of the vision pipeline (default shipped; dr finds the held-out "
        "opaque box)",
    )
    p.add_argument(
        "--held-out-boxes",
        action="store_true",
        help="validation boxes of the types and layouts the vision models never trained on",
    )
    p.add_argument(
        "--controller",
        action="append",
        default=[],
        metavar="PACKAGE.MODULE:FACTORY",
        help="a user controller to compare beside the paper's conditions (repeatable; a "
        "condition named after it; docs/controllers.md)",
    )
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="TOML file with the controllers' keyword arguments: [controller] (one controller) "
        'or [controller."package.module:Factory"] tables (each adds that controller)',
    )
    p.add_argument(
        "--no-report",
        action="store_true",
        help="stop after results.parquet (no analysis or report)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="start again in --out if exolift wrote it earlier (without --resume)",
    )
    p.add_argument("--out", type=Path, required=True, help="campaign folder (new, or see above)")
    p.set_defaults(func=_run_campaign)


def _run_campaign(args) -> int:
    from exolift.experiments.campaign.backends import make_backend
    from exolift.experiments.campaign.design import CampaignDesign
    from exolift.experiments.campaign.runner import run_campaign
    from exolift.experiments.campaign.tables import build_results

    controllers = _controllers(args)
    design = CampaignDesign(
        controllers=controllers,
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
        perception_head=args.perception_head,
        perception_detector=args.perception_detector,
    )
    workers = args.workers
    if workers is not None and workers < 1:
        from exolift.experiments.campaign.backends import BackendError

        raise BackendError(f"--workers must be at least 1, got {workers}")
    _check_counts(args, ("workers",))
    _check_controllers_at_door(design)
    from exolift.experiments.campaign.state import check_campaign_out

    check_campaign_out(args.out, resume=args.resume, overwrite=args.overwrite)  # before Ray starts
    with make_backend(args.backend, workers, ray_address=args.ray_address) as backend:
        res = run_campaign(
            args.out,
            design,
            backend,
            resume=args.resume,
            overwrite=args.overwrite,
            analyse=not args.no_report,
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
    for tid, why in sorted(res.redone_invalid.items()):
        print(f"  redone {tid}: its folder did not validate: {why}", file=sys.stderr)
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


def _controllers(args) -> list[dict]:
    """``--controller`` flags and ``[controller]`` tables of ``--config`` -> design entries."""

    from exolift.experiments.campaign.design import CampaignError
    from exolift.experiments.trial.options import controller_tables

    plain, per = {}, {}
    if args.config is not None:
        from exolift.experiments.trial.options import read_toml

        path = args.config
        raw = read_toml(path, CampaignError)
        other = sorted(set(raw) - {"controller"})
        if other:
            raise CampaignError(
                f"{path}: [{other[0]}] is not a campaign setting; a campaign's --config takes "
                "[controller] tables only"
            )
        table = raw.get("controller", {})
        if not isinstance(table, dict):
            raise CampaignError(f"{path}: controller must be a [controller] table")
        plain, per = controller_tables(table, path)
    specs = list(dict.fromkeys([*args.controller, *per]))
    if plain and len(specs) != 1:
        raise CampaignError(
            f"{args.config}: plain [controller] keys ({', '.join(plain)}) need exactly one "
            'controller; with several, give each a [controller."package.module:Factory"] table'
        )
    return [{"spec": s, "kwargs": per.get(s, plain)} for s in specs]


def _check_controllers_at_door(design) -> None:
    """Every user controller loads and satisfies the interface (one line, exit 2, before any
    trial runs)."""
    from exolift.experiments.campaign.design import CONTROLLER_BASE_CONDITION
    from exolift.experiments.trial.drives import check_controller
    from exolift.experiments.trial.options import TrialOptions

    for c in design.controllers:
        opts = TrialOptions(controller=c["spec"], controller_kwargs=c["kwargs"])
        check_controller(opts, CONTROLLER_BASE_CONDITION[design.protocol])


def _workers(text: str) -> int:
    """``--workers N`` or ``--workers auto`` (the CPUs this process may run on: its affinity
    mask, which a container or ``taskset`` may set below the machine's count)."""
    import argparse
    import os

    if text == "auto":
        try:
            return len(os.sched_getaffinity(0))
        except AttributeError:  # (no affinity on this platform)
            return os.cpu_count() or 1
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--workers must be a whole number or auto, got {text!r}"
        ) from None


def _check_counts(args, names) -> None:
    """``--subjects``, ``--rounds``, ``--workers``: whole numbers >= 1 (None: the default)."""
    from exolift.experiments.campaign.design import CampaignInputError
    from exolift.validate import number

    limits = {"subjects": 1000, "rounds": 100, "workers": 1024}
    for name in names:
        value = getattr(args, name)
        if value is not None:
            flag = "--" + name.replace("_", "-")
            number(flag, value, integer=True, ge=1, error=CampaignInputError)
            number(flag, value, integer=True, le=limits[name], error=CampaignInputError)


def add_report_parser(sub) -> None:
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
    p.add_argument(
        "--allow-incomplete",
        action="store_true",
        help="report on the finished trials even if some of the campaign's trials are not done",
    )
    p.set_defaults(func=_run_report)


def _run_report(args) -> int:
    from exolift.experiments.campaign.design import CampaignError
    from exolift.experiments.campaign.tables import build_and_analyse, missing_trials

    if not args.dir.is_dir():
        raise CampaignError(f"{args.dir} is not a folder; pass a campaign folder")
    missing, total = missing_trials(args.dir)
    if missing:
        shown = ", ".join(missing[:10]) + (
            f" and {len(missing) - 10} more" if len(missing) > 10 else ""
        )
        if not args.allow_incomplete:
            raise CampaignError(
                f"{args.dir}: {len(missing)} of {total} trials are not done ({shown}); finish "
                "them with exolift campaign ... --resume, or pass --allow-incomplete"
            )
        print(
            f"exolift: warning: reporting without {len(missing)} of {total} trials ({shown})",
            file=sys.stderr,
        )
    files = build_and_analyse(args.dir, rebuild=args.rebuild)
    print(f"wrote {len(files)} files in {args.dir}; report: {args.dir / 'report.md'}")
    return 0
