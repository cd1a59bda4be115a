"""``exolift model``: one subject's compiled scene, its segment table and rendered pictures."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import imageio.v3 as iio
import mujoco
import numpy as np

from exolift.io import HIDDEN, atomic_dir, check_output
from exolift.provenance import provenance
from exolift.sim.anthropometry import Subject
from exolift.sim.human import SIDES
from exolift.sim.mjcf_export import portable_mjcf
from exolift.sim.render import render_cameras
from exolift.sim.scene import EXO_PREFIX, HUMAN_PREFIX, SceneConfig, build_model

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


def stand_keyframe(subject: Subject, model: mujoco.MjModel, *, exo: bool) -> dict:
    """The ``stand`` keyframe: the trial's initial state (the reference's first, standing pose
    sunk into the soft floor until it carries the subject, the exoskeleton at its coupled pose).

    Builds the baseline trial of ``subject`` (:class:`~exolift.experiments.trial.scenario.
    Scenario`), calibrates its sink and sets its initial state as the trial engine does, then
    copies the human's and the exoskeleton's joints into ``model``'s ``qpos0`` by name (the
    boxes, placed differently in the trial, stay where ``model`` puts them).
    """
    from exolift.experiments.trial.scenario import Scenario
    from exolift.experiments.trial.spec import TrialSpec

    spec = TrialSpec(subject=subject, condition="medium" if exo else "no_exo")
    scenario = Scenario(spec, np.random.default_rng(spec.seed))
    sink = scenario.calibrate_sink()
    scenario.initial_state(z_offset=-sink[0])
    trial, d = scenario.model, scenario.data
    qpos = model.qpos0.copy()
    sizes = {int(mujoco.mjtJoint.mjJNT_FREE): 7, int(mujoco.mjtJoint.mjJNT_BALL): 4}
    for j in range(model.njnt):
        name = model.joint(j).name
        if not name.startswith((HUMAN_PREFIX, EXO_PREFIX)):
            continue
        src = trial.joint(name)
        n = sizes.get(int(model.jnt_type[j]), 1)
        a, b = int(model.jnt_qposadr[j]), int(src.qposadr[0])
        qpos[a : a + n] = d.qpos[b : b + n]
    return {"qpos": qpos}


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

    ``model.xml`` is portable MJCF (:func:`exolift.sim.mjcf_export.portable_mjcf`): names
    without ``/`` (``human/pelvis`` is ``human_pelvis``), no ``<frame>``, and a ``stand``
    keyframe at the trial's initial state (:func:`stand_keyframe`).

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
    keys = {"stand": stand_keyframe(subject, model, exo=exo)}
    xml = portable_mjcf(spec.to_xml(), keys, spec=spec)
    with atomic_dir(out, overwrite=overwrite, kind="model") as tmp:
        xml_path = tmp / "model.xml"
        xml_path.write_text(xml)
        mujoco.MjModel.from_xml_path(str(xml_path))  # what we write must load on its own
        with open(tmp / "segments.csv", "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=SEGMENT_COLUMNS)
            writer.writeheader()
            writer.writerows(segment_rows(model, subject))
        for cam, img in images.items():
            iio.imwrite(tmp / f"{cam.replace('/', '_')}.png", img)
        (tmp / "provenance.json").write_text(json.dumps(provenance(), indent=2))
    return sorted(p for p in out.iterdir() if p.name not in HIDDEN)
