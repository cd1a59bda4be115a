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
    p.add_argument("--out", type=Path, required=True, help="output folder (replaced atomically)")
    p.set_defaults(func=_run_model)


def _run_model(args) -> int:
    from exolift.experiments.model_cmd import write_model
    from exolift.sim.anthropometry import Subject

    subject = Subject(height_m=args.height_m, mass_kg=args.mass_kg)
    files = write_model(subject=subject, out=args.out, exo=not args.no_exo, boxes=not args.no_boxes)
    print(f"wrote {len(files)} files to {args.out}: " + ", ".join(f.name for f in files))
    return 0
