"""``exolift export``: a trial folder in other tools' formats (``exolift export opensim``)."""

from __future__ import annotations

from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "export",
        help="export a trial folder to other tools (opensim)",
        description="Write a trial folder's model, motion and loads in another tool's formats.",
    )
    fmt = p.add_subparsers(dest="format", required=True, metavar="FORMAT")
    o = fmt.add_parser(
        "opensim",
        help="model.osim, kinematics.mot, external_loads.xml + grf.mot, moments.sto, "
        "activations.sto, emg.sto",
        description="The subject's model (the same bodies, masses, inertias and joints as the "
        "MuJoCo model), the trial's coordinates, ground and hand loads, exolift's joint moments, "
        "activations and EMG, as OpenSim 4 files (see docs/opensim.md).",
    )
    o.add_argument("trial_dir", type=Path, metavar="TRIAL_DIR", help="an `exolift trial` folder")
    o.add_argument("--out", type=Path, required=True, help="output folder (new, or --overwrite)")
    o.add_argument(
        "--overwrite", action="store_true", help="replace --out if exolift wrote it earlier"
    )
    o.set_defaults(func=_run_opensim)


def _run_opensim(args) -> int:
    from exolift.experiments.export.opensim import export_opensim
    from exolift.experiments.progress import Progress

    with Progress("export opensim") as bar:
        files = export_opensim(args.trial_dir, args.out, overwrite=args.overwrite)
        bar.update(1.0)
    print(f"wrote {', '.join(f.name for f in files)} to {args.out}")
    return 0
