"""``exolift model``: one subject's compiled scene, its segment table and rendered pictures."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import imageio.v3 as iio
import mujoco

from exolift.io import HIDDEN, atomic_dir, check_output
from exolift.provenance import provenance
from exolift.sim.anthropometry import Subject
from exolift.sim.human import SIDES
from exolift.sim.render import render_cameras
from exolift.sim.scene import HUMAN_PREFIX, SceneConfig, build_model

#: Model body -> de Leva segment.
BODY_SEGMENTS = {
    "pelvis": "lower_trunk",
    "lumbar": "middle_trunk",
    "thorax": "upper_trunk",
    "head": "head",
    **{
        f"{b}_{s}": b
        for b in ("upper_arm", "forearm", "hand", "thigh", "shank", "foot")
        for s in SIDES
    },
}

#: A rough upper bound of what ``exolift model`` writes (for the free-space check).
MODEL_BYTES = 20_000_000

SEGMENT_COLUMNS = [
    "segment",
    "deleva_segment",
    "mass_kg",
    "length_m",
    "com_x_m",
    "com_y_m",
    "com_z_m",
    "ixx_kg_m2",
    "iyy_kg_m2",
    "izz_kg_m2",
]


def segment_rows(model: mujoco.MjModel, subject: Subject) -> list[dict]:
    """One row per human body: its mass, de Leva length, centre of mass (body frame), inertia."""
    rows = []
    for body, seg_name in BODY_SEGMENTS.items():
        b = model.body(HUMAN_PREFIX + body)
        seg = subject.segment(seg_name)
        rows.append(
            {
                "segment": body,
                "deleva_segment": seg_name,
                "mass_kg": float(b.mass[0]),
                "length_m": seg.length_m,
                "com_x_m": float(b.ipos[0]),
                "com_y_m": float(b.ipos[1]),
                "com_z_m": float(b.ipos[2]),
                "ixx_kg_m2": float(b.inertia[0]),
                "iyy_kg_m2": float(b.inertia[1]),
                "izz_kg_m2": float(b.inertia[2]),
            }
        )
    return rows


def write_model(
    *,
    subject: Subject,
    out: Path,
    exo: bool = True,
    boxes: bool = True,
    width: int = 640,
    height: int = 480,
    overwrite: bool = False,
) -> list[Path]:
    """Write ``model.xml``, ``segments.csv`` and PNGs of ``subject``'s scene to ``out``.

    ``out`` must be new, or a folder exolift wrote and ``overwrite``; anything else is refused
    before the model is built (:func:`exolift.io.check_output`).
    """
    out = Path(out)
    check_output(out, overwrite=overwrite, size_bytes=MODEL_BYTES)
    config = SceneConfig(exo=exo, boxes=None if boxes else ())
    model, spec = build_model(subject, config)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    cameras = ["tracking", "side"] + (["exo/hip_rgb"] if exo else [])
    images = render_cameras(model, data, cameras, width=width, height=height)
    with atomic_dir(out, overwrite=overwrite, kind="model") as tmp:
        xml_path = tmp / "model.xml"
        xml_path.write_text(spec.to_xml())
        mujoco.MjModel.from_xml_path(str(xml_path))  # what we write must load on its own
        with open(tmp / "segments.csv", "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=SEGMENT_COLUMNS)
            writer.writeheader()
            writer.writerows(segment_rows(model, subject))
        for cam, img in images.items():
            iio.imwrite(tmp / f"{cam.replace('/', '_')}.png", img)
        (tmp / "provenance.json").write_text(json.dumps(provenance(), indent=2))
    return sorted(p for p in out.iterdir() if p.name not in HIDDEN)
