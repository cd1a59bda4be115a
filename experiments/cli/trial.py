"""``exolift trial``: one closed-loop trial to a trial folder."""

from __future__ import annotations

import math
from pathlib import Path

from exolift.vocabulary import CONDITIONS, PERCEPTION_MODES, PROTOCOLS


def add_parser(sub) -> None:
    p = sub.add_parser(
        "trial",
        help="run one closed-loop trial; writes summary.json and timeseries.parquet",
        description="One virtual lifting trial (baseline stoop lifting or the walk-to-box "
        "validation protocol) with the human tracking its motion, the exoskeleton's controller "
        "in the loop, static optimisation and the EMG proxy.",
    )
    p.add_argument("--protocol", choices=PROTOCOLS, required=True)
    p.add_argument(
        "--condition",
        choices=CONDITIONS,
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
        choices=PERCEPTION_MODES,
        default=None,
        help="payload class source for adaptive trials (default: oracle)",
    )
    p.add_argument(
        "--perception-head",
        choices=("cnn", "attention", "counting"),
        default=None,
        help="classifier head of the vision pipeline (vision, fused; default counting, or "
        "[perception] head)",
    )
    p.add_argument(
        "--perception-detector",
        choices=("shipped", "dr"),
        default=None,
        help="detector head of the vision pipeline (default shipped, or [perception] detector)",
    )
    p.add_argument(
        "--ablate",
        action="append",
        default=[],
        metavar="NAME",
        help="dob, velocity_term, payload_gain or sea (repeatable)",
    )
    p.add_argument("--config", type=Path, default=None, help="TOML file of further settings")
    p.add_argument(
        "--controller",
        default=None,
        metavar="PACKAGE.MODULE:FACTORY",
        help="a user controller through the documented interface (keyword arguments from a "
        "[controller] table in --config; docs/controllers.md); the safety layer stays",
    )
    p.add_argument(
        "--motion",
        type=Path,
        default=None,
        metavar="FILE.mot",
        help="drive the human with a recorded OpenSim motion (see docs/opensim.md)",
    )
    p.add_argument("--video", action="store_true", help="also render video.mp4")
    p.add_argument("--rerun", action="store_true", help="also write trial.rrd")
    p.add_argument("--out", type=Path, required=True, help="trial folder (new, or see --overwrite)")
    p.add_argument(
        "--overwrite", action="store_true", help="replace --out if exolift wrote it earlier"
    )
    p.set_defaults(func=_run_trial)


def _run_trial(args) -> int:
    from dataclasses import replace

    from exolift.experiments.campaign.cohort import MEAN_SUBJECT, virtual_subject
    from exolift.experiments.progress import Progress
    from exolift.experiments.trial.options import TrialConfig, load_config
    from exolift.experiments.trial.outputs import write_trial
    from exolift.experiments.trial.run import run_trial
    from exolift.experiments.trial.spec import TrialError, TrialSpec

    _check_flags(args)
    config = load_config(args.config) if args.config else TrialConfig()
    opts = config.options
    changes = {}
    if args.perception:
        changes["perception"] = args.perception
    if args.perception_head:
        changes["perception_head"] = args.perception_head
    if args.perception_detector:
        changes["perception_detector"] = args.perception_detector
    if args.ablate:
        changes["ablations"] = tuple(dict.fromkeys([*opts.ablations, *args.ablate]))
    if args.video:
        changes["video"] = True
    if args.rerun:
        changes["rerun"] = True
    if args.controller:
        changes["controller"] = args.controller
        changes["controller_kwargs"] = config.controllers.get(
            args.controller, opts.controller_kwargs
        )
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
        **config.spec,
        **({"motion_file": str(args.motion)} if getattr(args, "motion", None) else {}),
    )
    if spec.motion_file:  # a bad motion file fails here, before any simulation
        from exolift.sim.recorded import reference_from_mot

        reference_from_mot(spec.motion_file)
    from exolift.experiments.trial.drives import check_controller

    check_controller(opts, spec.condition)  # loads it: a bad one fails before any work
    _check_outputs_at_door(args, opts, spec)
    with Progress(f"trial {args.protocol}/{args.condition}") as bar:
        run = run_trial(spec, opts, progress=bar.update)
    files = write_trial(args.out, run, extra_files=_extras(opts), overwrite=args.overwrite)
    m = run["summary"]["metrics"]
    print(
        f"wrote {', '.join(f.name for f in files)} to {args.out}: "
        f"peak L5/S1 {m['l5s1_moment_peak_nm']:.0f} Nm, "
        f"exo hip torque peak {m['exo_hip_torque_peak_nm']:.1f} Nm, "
        f"{run['summary']['realtime_factor']:.1f}x real time"
    )
    return 0


def _check_outputs_at_door(args, opts, spec) -> None:
    """Every check that could fail after the simulation, run before it: the output folder
    (new or ``--overwrite``, writable, free space) and the video's fps, size and encoder."""
    from exolift.io import check_output

    minutes = max(1.0, _duration_s(spec) / 60.0)
    size = int(minutes * TRIAL_BYTES_PER_MIN)
    if opts.video:
        from exolift.experiments.media.video import VideoError, _check_size

        fps = opts.video_fps
        if not (isinstance(fps, int | float) and math.isfinite(fps) and 1 <= fps <= 240):
            raise VideoError(f"video fps must lie in [1, 240], got {fps!r}")
        w, h = _check_size(opts.video_size)
        try:
            import imageio_ffmpeg

            imageio_ffmpeg.get_ffmpeg_exe()
        except Exception as exc:  # noqa: BLE001 - missing package or binary
            msg = f"--video needs ffmpeg with libx264 (imageio-ffmpeg): {exc}"
            raise VideoError(msg) from None
        size += int(minutes * 60 * fps * w * h * VIDEO_BYTES_PER_PIXEL)
    if opts.rerun:
        size += int(minutes * TRIAL_BYTES_PER_MIN)
    check_output(args.out, overwrite=args.overwrite, size_bytes=size)


#: Rough sizes for the free-space check: a trial folder per simulated minute, and video
#: bytes per pixel per frame (h264 at exolift's quality).
TRIAL_BYTES_PER_MIN = 5_000_000
VIDEO_BYTES_PER_PIXEL = 0.05


def _duration_s(spec) -> float:
    for obj in (spec, getattr(spec, "motion", None)):
        for name in ("duration_s", "total_s"):
            v = getattr(obj, name, None)
            if isinstance(v, int | float) and math.isfinite(v) and v > 0:
                return float(v)
    return 60.0


def _check_flags(args) -> None:
    """The numeric flags, before anything is read or run (one line each, exit 2)."""
    from exolift.experiments.trial.spec import MAX_SEED, TrialInputError
    from exolift.validate import choice, number
    from exolift.vocabulary import PAYLOADS_KG

    for flag, value in (("--seed", args.seed), ("--cohort-seed", args.cohort_seed)):
        number(flag, value, integer=True, ge=0, error=TrialInputError)
        number(flag, value, integer=True, le=MAX_SEED, why="a random seed", error=TrialInputError)
    if args.subject is not None:
        number("--subject", args.subject, integer=True, ge=0, error=TrialInputError)
    if args.protocol == "baseline":
        choice("--payload-kg", args.payload_kg, PAYLOADS_KG, what="box", error=TrialInputError)


def _extras(opts):
    def write(tmp, run):
        if opts.video:
            from exolift.experiments.media.video import write_video

            write_video(tmp / "video.mp4", run, fps=opts.video_fps, size=opts.video_size)
        if opts.rerun:
            from exolift.experiments.media.rerun_log import write_rrd

            write_rrd(tmp / "trial.rrd", run)

    return write
