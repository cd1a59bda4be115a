"""Compose a scene: floor and lights, the subject's human, optionally the exoskeleton, the boxes.

The human is attached with the name prefix ``human/`` and the exoskeleton with ``exo/``; boxes are
``box_<name>``. The no-exoskeleton condition is the same scene without the exoskeleton attached.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from exolift.errors import InvalidInputError
from exolift.sim.anthropometry import Subject
from exolift.sim.boxes import BoxPlacement, Catalogue, add_box, load_catalogue
from exolift.sim.exo import ExoConfig, couple, exo_spec
from exolift.sim.human import human_mjcf, landmarks, muscle_names
from exolift.sim.paths import asset_path

HUMAN_PREFIX = "human/"
EXO_PREFIX = "exo/"
FLOOR_STYLES = ("checker", "concrete", "tiles", "wood")


def default_boxes(catalogue: Catalogue | None = None) -> tuple[BoxPlacement, ...]:
    """Three training-split boxes of 5, 10 and 15 kg, 2.5 m ahead of the start, 0.8 m apart."""
    catalogue = catalogue or load_catalogue()
    types, _ = catalogue.split(held_out=False)
    out = []
    for k, (payload, y) in enumerate(((5.0, 0.8), (10.0, 0.0), (15.0, -0.8))):
        layout = catalogue.layouts_for(payload, held_out=False)[0]
        out.append(
            BoxPlacement(
                name=f"b{k}",
                type_id=types[k % len(types)],
                layout_id=layout,
                pos_xy=(2.5, y),
                yaw_rad=0.0,
            )
        )
    return tuple(out)


@dataclass(frozen=True)
class SceneConfig:
    """What goes into a scene.

    Args:
        exo: attach the exoskeleton.
        exo_config: how it is built and worn.
        boxes: box placements; ``None`` gives :func:`default_boxes`, ``()`` no boxes.
        floor: one of ``FLOOR_STYLES``.
        table: add a table beside the course.
        clutter: number of clutter objects scattered away from the course.
        seed: seed of the clutter layout.
    """

    exo: bool = True
    exo_config: ExoConfig = field(default_factory=ExoConfig)
    boxes: tuple[BoxPlacement, ...] | None = None
    floor: str = "checker"
    table: bool = False
    clutter: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.floor not in FLOOR_STYLES:
            raise InvalidInputError(
                f"unknown floor style {self.floor!r}; choose one of {', '.join(FLOOR_STYLES)}"
            )
        if self.clutter < 0:
            raise InvalidInputError("clutter must be a non-negative number of objects")


def _look_at_xyaxes(eye: np.ndarray, target: np.ndarray) -> list[float]:
    d = target - eye
    d = d / np.linalg.norm(d)
    right = np.cross(d, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, d)
    return [*right, *up]


def _add_table(spec: mujoco.MjSpec) -> None:
    body = spec.worldbody.add_body(name="table", pos=[1.2, 1.6, 0.0])
    top_h = 0.75
    body.add_geom(
        name="table_top",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.6, 0.35, 0.02],
        pos=[0, 0, top_h],
        material="table",
    )
    for k, (x, y) in enumerate(((0.55, 0.3), (-0.55, 0.3), (0.55, -0.3), (-0.55, -0.3))):
        body.add_geom(
            name=f"table_leg{k}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.025, 0.025, top_h / 2],
            pos=[x, y, top_h / 2],
            material="table",
        )


def _add_clutter(spec: mujoco.MjSpec, n: int, rng: np.random.Generator) -> None:
    """Static clutter on the floor outside the walking corridor (|y| < 1.3 m, 0 < x < 3.5 m)."""
    kinds = (
        mujoco.mjtGeom.mjGEOM_BOX,
        mujoco.mjtGeom.mjGEOM_CYLINDER,
        mujoco.mjtGeom.mjGEOM_SPHERE,
    )
    for k in range(n):
        while True:
            x, y = rng.uniform(-1.0, 5.0), rng.uniform(-3.0, 3.0)
            if not (-0.5 < x < 3.6 and abs(y) < 1.4):
                break
        kind = kinds[k % 3]
        size = rng.uniform(0.05, 0.2, 3)
        z = size[2] if kind != mujoco.mjtGeom.mjGEOM_SPHERE else size[0]
        rgba = [*rng.uniform(0.2, 0.9, 3), 1.0]
        spec.worldbody.add_geom(
            name=f"clutter{k}",
            type=kind,
            size=size,
            pos=[x, y, z],
            rgba=rgba,
            euler=[0, 0, rng.uniform(0, np.pi)],
        )


def build_spec(
    subject: Subject, config: SceneConfig | None = None, *, muscles: bool = True
) -> mujoco.MjSpec:
    """The composed scene as an MjSpec (not compiled).

    ``muscles=False``: the same scene without the human's muscle actuators and their spatial
    tendons (the muscles' sites and wrapping geoms, which neither collide nor weigh, stay, so
    bodies, joints, geoms and sites are numbered the same): a physics model for trials that
    do not drive the muscles, whose moments static optimisation computes afterwards in the
    model with them.
    """
    config = config or SceneConfig()
    spec = mujoco.MjSpec.from_file(str(asset_path("scene", "scene.xml")))
    spec.geom("floor").material = f"floor_{config.floor}"

    human = mujoco.MjSpec.from_string(human_mjcf(subject))
    if not muscles:
        for name in muscle_names():
            human.delete(human.actuator(name))
            human.delete(human.tendon(name))
    spec.attach(human, prefix=HUMAN_PREFIX, frame=spec.worldbody.add_frame())

    hip_z = landmarks(subject).hip
    if config.exo:
        exo = exo_spec(subject, config.exo_config)
        spec.attach(exo, prefix=EXO_PREFIX, frame=spec.worldbody.add_frame(pos=[0, 0, hip_z]))
        couple(spec, config=config.exo_config, human_prefix=HUMAN_PREFIX, exo_prefix=EXO_PREFIX)

    # Third-person camera that follows the subject (fixed offset, world orientation).
    pelvis = spec.body(HUMAN_PREFIX + "pelvis")
    eye = np.array([2.2, -2.6, 0.45])
    pelvis.add_camera(
        name="tracking",
        mode=mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM,
        pos=eye,
        xyaxes=_look_at_xyaxes(eye, np.array([0.0, 0.0, -0.1])),
        fovy=45,
    )
    eye = np.array([0.0, -3.2, 0.1])
    pelvis.add_camera(
        name="side",
        mode=mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM,
        pos=eye,
        xyaxes=_look_at_xyaxes(eye, np.array([0.0, 0.0, -0.1])),
        fovy=45,
    )

    catalogue = load_catalogue()
    boxes = default_boxes(catalogue) if config.boxes is None else config.boxes
    if boxes:
        for placement in boxes:
            add_box(spec, placement=placement, catalogue=catalogue)
    if config.table:
        _add_table(spec)
    if config.clutter:
        _add_clutter(spec, config.clutter, np.random.default_rng(config.seed))
    return spec


def build_model(
    subject: Subject, config: SceneConfig | None = None
) -> tuple[mujoco.MjModel, mujoco.MjSpec]:
    """Compile the scene; returns the model and the spec it came from."""
    spec = build_spec(subject, config)
    return spec.compile(), spec
