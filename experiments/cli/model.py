"""``exolift model``: one subject's compiled scene, segment table and pictures."""

from __future__ import annotations

from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "model",
        help="write one subject's compiled scene (model.xml), segments.csv and rendered PNGs",
        description="Build the scaled human (and exoskeleton and boxes) for one subject.",
    )
    p.add_argument("--height-m", type=float, required=True, help="stature, 1.50-2.05 m")
    p.add_argument("--mass-kg", type=float, required=True, help="body mass, 45-120 kg")
    p.add_argument("--no-exo", action="store_true", help="the human without the exoskeleton")
    p.add_argument("--no-boxes", action="store_true", help="leave the three boxes out")
    p.add_argument(
        "--out", type=Path, required=True, help="output folder (new, or see --overwrite)"
    )
    p.add_argument(
        "--overwrite", action="store_true", help="replace --out if exolift wrote it earlier"
    )
    p.set_defaults(func=_run_model)


def _run_model(args) -> int:
    from exolift.experiments.model_cmd import write_model
    from exolift.sim.anthropometry import HEIGHT_RANGE_M, MASS_RANGE_KG, Subject, SubjectError
    from exolift.validate import number

    for flag, value, (lo, hi) in (
        ("--height-m", args.height_m, HEIGHT_RANGE_M),
        ("--mass-kg", args.mass_kg, MASS_RANGE_KG),
    ):
        number(flag, value, ge=lo, le=hi, why="the model's valid range", error=SubjectError)
    subject = Subject(height_m=args.height_m, mass_kg=args.mass_kg)
    files = write_model(
        subject=subject,
        out=args.out,
        exo=not args.no_exo,
        boxes=not args.no_boxes,
        overwrite=args.overwrite,
    )
    print(f"wrote {len(files)} files to {args.out}: " + ", ".join(f.name for f in files))
    return 0
