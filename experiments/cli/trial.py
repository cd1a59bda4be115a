"""``exolift trial``: one closed-loop trial to a trial folder."""

from __future__ import annotations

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

    from exolift.experiments.campaign.cohort import MEAN_SUBJECT, virtual_subject
    from exolift.experiments.progress import Progress
    from exolift.experiments.trial.options import TrialConfig, load_config
    from exolift.experiments.trial.outputs import write_trial
    from exolift.experiments.trial.run import run_trial
    from exolift.experiments.trial.spec import TrialError, TrialSpec

    config = load_config(args.config) if args.config else TrialConfig()
    opts = config.options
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
        **config.spec,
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
            from exolift.experiments.media.video import write_video

            write_video(tmp / "video.mp4", run, fps=opts.video_fps, size=opts.video_size)
        if opts.rerun:
            from exolift.experiments.media.rerun_log import write_rrd

            write_rrd(tmp / "trial.rrd", run)

    return write
