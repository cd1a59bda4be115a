"""``exolift regress``: a fixed, seeded trial set against a stored reference (docs/regress.md).

Exit status: 0 every value within its tolerance, 1 a regression (a value moved beyond its
tolerance, a value or a trial missing, a trial failed), 2 bad input (a missing or foreign
reference, ``--update`` without ``--reason``, a bad ``--config``).
"""

from __future__ import annotations

import sys
from pathlib import Path

#: :data:`exolift.experiments.regress.DEFAULT_REFERENCE` and ``DEFAULT_WORKERS`` (kept here so
#: that building the parser imports nothing heavy; a test holds them equal).
DEFAULT_REFERENCE = Path("regress.json")
DEFAULT_WORKERS = 2


def add_parser(sub) -> None:
    p = sub.add_parser(
        "regress",
        help="run a fixed, seeded trial set and compare it with a stored reference (for CI)",
        description="Run the fixed, seeded regression trial set (eight short baseline trials, "
        "two validation trials, three safety-case fault trials) with a controller and compare "
        "every metric, fault detection and time-series summary with a stored reference "
        "under per-metric tolerances; print what moved and exit 1 on a regression "
        "(docs/regress.md).",
    )
    p.add_argument(
        "--controller",
        default=None,
        metavar="package.module:Factory",
        help="the controller under test (as for exolift trial; default: the paper's)",
    )
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="TOML file of settings, as for exolift trial ([law], [controller], [imu], ...)",
    )
    p.add_argument(
        "--reference",
        type=Path,
        default=DEFAULT_REFERENCE,
        help=f"the reference JSON file (default {DEFAULT_REFERENCE})",
    )
    p.add_argument(
        "--update",
        action="store_true",
        help="record the reference anew from this run (needs --reason)",
    )
    p.add_argument(
        "--reason", default=None, help="why the reference changes (stored in it; with --update)"
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="one baseline trial instead of the default set (a smoke test, not a guard)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=DEFAULT_WORKERS,
        help=f"worker processes (default {DEFAULT_WORKERS}; 1 runs in this process)",
    )
    p.add_argument(
        "--verbose", action="store_true", help="list every compared value, not only regressions"
    )
    p.set_defaults(func=_run)


def _options(args):
    """The ``--config``'s options and spec settings, with ``--controller`` put in as
    ``exolift trial`` puts it (its keyword arguments from the ``[controller]`` table); the
    controller is loaded here, so a bad one fails before any trial runs."""
    from dataclasses import fields, replace

    from exolift.experiments.regress import RegressInputError
    from exolift.experiments.trial.options import TrialConfig, TrialOptions, load_config

    config = load_config(args.config) if args.config else TrialConfig()
    opts = config.options
    if args.controller is not None:
        if "controller" not in {f.name for f in fields(TrialOptions)}:
            raise RegressInputError(
                f"--controller {args.controller}: this exolift has no controller plug-in "
                "interface (TrialOptions.controller); leave --controller out to check the "
                "paper's controller"
            )
        per = getattr(config, "controllers", None) or {}
        opts = replace(
            opts,
            controller=args.controller,
            controller_kwargs=per.get(args.controller, opts.controller_kwargs),
        )
    if getattr(opts, "controller", None) is not None:
        from exolift.experiments.trial.drives import check_controller

        for condition in dict.fromkeys(t.condition for t in _trials(args)):
            check_controller(opts, condition)
    return opts, config.spec


def _trials(args):
    from exolift.experiments import regress as rg

    return rg.TRIAL_SETS["quick" if args.quick else rg.DEFAULT_TRIALS]()


def _run(args) -> int:
    from exolift.experiments import regress as rg
    from exolift.experiments.progress import Progress
    from exolift.validate import number

    number("--workers", args.workers, integer=True, ge=1, le=64, error=rg.RegressInputError)
    reason = (args.reason or "").strip()
    if args.update and not reason:
        raise rg.RegressInputError(
            "--update needs --reason TEXT saying why the reference changes; "
            'e.g. --update --reason "k_theta retuned to 28 Nm/rad"'
        )
    if args.reason is not None and not args.update:
        raise rg.RegressInputError("--reason goes with --update; add --update or drop --reason")
    set_name = "quick" if args.quick else rg.DEFAULT_TRIALS
    trials = _trials(args)
    opts, spec_settings = _options(args)
    path = Path(args.reference)

    old = None
    if args.update:
        rg.check_reference_writable(path)
        if path.exists():
            old = rg.read_reference(path)
    else:
        old = rg.read_reference(path)
        rg.check_same_set(old, trials, path)

    # the reference's own tolerance rules first, then the defaults (an --update keeps them)
    rules = (old["_rules"] if old is not None else ()) + rg.DEFAULT_TOLERANCES
    label = f"regress ({len(trials)} trials, {min(args.workers, len(trials))} workers)"
    with Progress(label, total=max(1, len(trials))) as bar:
        res = rg.run_set(trials, opts, spec_settings, workers=args.workers, progress=bar.update)
    noise = None
    if args.update and not res.failures:
        # the noise floor: the same set again with the pelvis nudged at the first step
        runs = []
        for dz in rg.NUDGES_M:
            with Progress(f"{label}, nudged {dz:g} m", total=max(1, len(trials))) as bar:
                nudged = rg.run_set(
                    trials, opts, spec_settings, workers=args.workers, progress=bar.update,
                    nudge_m=dz,
                )  # fmt: skip
            if nudged.failures:
                name, err = next(iter(nudged.failures.items()))
                print(
                    f"regress: trial {name} failed when nudged by {dz:g} m ({err}); the "
                    f"reference {path} was not written",
                    file=sys.stderr,
                )
                return 1
            runs.append(nudged.values)
            res.wall_s += nudged.wall_s
        noise = rg.noise_floor(res.values, runs, rules)
    record = rg.controller_record(
        opts, controller=getattr(opts, "controller", None), config=args.config
    )

    rows = []
    comparable = old is not None and list(old["trial_set"]["trials"]) == list(trials)
    if comparable:
        rows = rg.compare(
            old["values"],
            res.values,
            rules,
            res.failures,
            noise=old["_noise"],
        )
    elif res.failures:
        rows = [
            rg.Row(name, "(trial)", "ran", err, None, None, "-", rg.FAILED)
            for name, err in res.failures.items()
        ]
    bad = [r for r in rows if r.bad]
    n_values = sum(len(v) for v in res.values.values())

    if rows and (bad or args.verbose or any(r.status == rg.NEW for r in rows)):
        print(rg.format_table(rows, verbose=args.verbose))
    if comparable:
        first = next(iter(res.controller.values()), {})
        changes = rg.parameter_changes(old.get("controller", {}).get("parameters", {}), first)
        if changes:
            print(f"controller parameters differ from the reference's ({len(changes)}):")
            for line in changes[:12]:
                print(f"  {line}")
            if len(changes) > 12:
                print(f"  ... and {len(changes) - 12} more")

    where = f"{len(trials)} trials in {res.wall_s:.0f} s"
    if args.update:
        if res.failures:
            print(
                f"regress: {len(res.failures)} trial(s) failed; the reference {path} was not "
                "written",
                file=sys.stderr,
            )
            return 1
        tolerances = (old or {}).get("tolerances") or {}
        ref = rg.make_reference(
            set_name, trials, res, record, reason=reason, tolerances=tolerances, noise=noise
        )
        rg.write_reference(path, ref)
        moved = f", {len(bad)} values moved beyond tolerance vs the old one" if comparable else ""
        print(f"regress: wrote {path} ({n_values} values, {where}{moved}); reason: {reason}")
        print(rg.noise_summary(noise, res.values, rules))
        return 0
    made = old.get("created", "?")
    if bad:
        trials_bad = sorted({r.trial for r in bad})
        print(
            f"regress: FAIL: {len(bad)} of {len(rows)} values regressed in "
            f"{len(trials_bad)} of {len(trials)} trials ({where}; reference {path} of {made})"
        )
        return 1
    print(
        f"regress: ok: {len(rows)} values of {len(trials)} trials within tolerance ({where}; "
        f"reference {path} of {made})"
    )
    return 0
