"""The hip camera's view of a state: its frames and the boxes seen in them.

One home for what the in-loop pipeline (:mod:`perception.pipeline`) and the trial videos and
recordings (``experiments.media``) both need: the scene's boxes (:func:`scene_boxes`), setting
a logged state for rendering (:func:`set_state`), which scene box a detection is
(:func:`match_detections`), and :class:`HipView`: the hip RGB (and ToF) frames of a state with
the boxes seen in them (the shipped detector's, or the scene's true boxes projected) and the
one :func:`perception.selection.select` picks.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from exolift.errors import ExoliftError
from exolift.perception.models import DETECTOR_WEIGHTS, default_weights_dir
from exolift.perception.selection import select
from exolift.perception.sensors import HipSensors

__all__ = [
    "DetectorUnavailableError",
    "HipDetections",
    "HipView",
    "match_detections",
    "scene_boxes",
    "set_state",
]


class DetectorUnavailableError(ExoliftError):
    """``detections="detector"`` was asked for but the detector cannot be loaded."""


def scene_boxes(model: mujoco.MjModel) -> dict[str, int]:
    """The scene's boxes: body name ``box_<name>`` -> body id (bodies with a free joint)."""
    out = {}
    for b in range(model.nbody):
        name = model.body(b).name
        if name.startswith("box_") and model.body_jntnum[b] >= 1:
            out[name] = b
    return out


def set_state(model: mujoco.MjModel, data: mujoco.MjData, qpos) -> None:
    """Set ``data`` to the pose ``qpos`` for rendering (kinematics, cameras, lights, tendons)."""
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    mujoco.mj_camlight(model, data)
    mujoco.mj_tendon(model, data)


_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
MATCH_IOU = 0.5
"""A detection that contains no box's centre is the box whose image outline (clipped to the
frame) it overlaps with at least this IoU (a box partly out of the frame, or seen from so
near that its centre projects outside the detection of its visible part)."""


def box_geoms(model: mujoco.MjModel, boxes: dict[str, int]) -> dict[str, list[int]]:
    """Each box's geoms (shell and contents: the geoms of its body)."""
    return {
        name: [g for g in range(model.ngeom) if model.geom_bodyid[g] == b]
        for name, b in boxes.items()
    }


def box_outline(sensors: HipSensors, data: mujoco.MjData, geoms: list[int]) -> np.ndarray | None:
    """A box's pixel box ``x0, y0, x1, y1`` in the RGB frame: the projected corners of its
    geoms' bounding boxes, clipped to the frame; None if (partly) behind the camera or less
    than 2 px wide or high in the frame."""
    m = sensors.model
    w, h = sensors.rgb_size
    corners = []
    for g in geoms:
        c, hs = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
        R = data.geom_xmat[g].reshape(3, 3)
        corners.append((c + _SIGNS * hs) @ R.T + data.geom_xpos[g])
    pc = sensors.to_rgb_camera(data, np.concatenate(corners))
    if np.any(pc[:, 2] > -0.05):
        return None
    uv = sensors.project_rgb(pc)
    x0, y0 = np.clip(uv.min(0), 0, [w, h])
    x1, y1 = np.clip(uv.max(0), 0, [w, h])
    if x1 - x0 < 2 or y1 - y0 < 2:
        return None
    return np.array([x0, y0, x1, y1], dtype=np.float64)


def match_detections(
    sensors: HipSensors, data: mujoco.MjData, boxes: dict[str, int], detections: np.ndarray
) -> list[str | None]:
    """Which scene box each detection is: the box whose centre projects into it, nearest to
    its centre; where no centre does, the box whose clipped image outline it overlaps most,
    with IoU >= :data:`MATCH_IOU` (``None`` where neither holds).

    Args:
        sensors: the hip sensors the detections' RGB frame came from (camera and resolution).
        data: the state of that frame.
        boxes: the scene's boxes, body name -> body id (:func:`scene_boxes`).
        detections: ``(N, 4)`` pixel boxes ``x0, y0, x1, y1`` in the RGB frame.
    """
    names = list(boxes)
    if not names or not len(detections):
        return [None] * len(detections)
    pc = sensors.to_rgb_camera(data, np.array([data.xpos[boxes[n]] for n in names]))
    front = pc[:, 2] < 0
    uv = sensors.project_rgb(np.where(front[:, None], pc, [[0.0, 0.0, -1.0]]))
    out: list[str | None] = []
    outlines = None
    for b in detections:
        inside = (
            front
            & (uv[:, 0] >= b[0])
            & (uv[:, 0] <= b[2])
            & (uv[:, 1] >= b[1])
            & (uv[:, 1] <= b[3])
        )
        if not inside.any():
            if outlines is None:
                from exolift.perception.detector import iou  # (torch: only on this path)

                geoms = box_geoms(sensors.model, boxes)
                outlines = [box_outline(sensors, data, geoms[n]) for n in names]
            ious = [0.0 if o is None else iou(o, np.asarray(b, float)) for o in outlines]
            k = int(np.argmax(ious))
            out.append(names[k] if ious[k] >= MATCH_IOU else None)
            continue
        d = np.hypot(uv[:, 0] - (b[0] + b[2]) / 2, uv[:, 1] - (b[1] + b[3]) / 2)
        out.append(names[int(np.argmin(np.where(inside, d, np.inf)))])
    return out


@dataclass
class HipDetections:
    """Boxes seen in one hip RGB frame (pixels of ``HipView.rgb_size``)."""

    boxes: np.ndarray  # (N, 4) x0, y0, x1, y1
    scores: np.ndarray  # (N,)
    names: list  # scene box body matched to each (or None)
    distance_m: np.ndarray  # (N,)
    selected: int  # index of the box selected by the pick-up probability (-1: none)
    trigger: bool  # selected box nearer than the latch distance
    source: str  # "detector" or "truth"


class HipView:
    """The hip RGB (and ToF) frames of a state, with the boxes seen in them.

    Uses :class:`perception.sensors.HipSensors` (renderers opened once, closed by ``with``)
    and :func:`perception.selection.select`; ``detections="detector"`` runs the shipped
    detector (:func:`perception.models.load_models`) on the frame, ``"truth"`` projects the
    scene's boxes, ``"auto"`` tries the detector and falls back to truth.

    Raises:
        DetectorUnavailableError: ``detections="detector"`` and the detector cannot be loaded.
    """

    def __init__(
        self,
        model,
        *,
        detections: str = "auto",
        seed: int = 0,
        shadows: bool = False,
        rgb_size: tuple[int, int] | None = None,
    ):
        self.model = model
        self.boxes = scene_boxes(model)
        self.detector = None
        self.mode = detections
        if detections == "auto":
            if not (default_weights_dir() / DETECTOR_WEIGHTS).is_file():
                detections = self.mode = "truth"  # no trained weights: skip importing torch
        if detections in ("auto", "detector"):
            try:
                from exolift.perception.models import load_models

                self.detector, _ = load_models()
                self.mode = "detector"
            except Exception as exc:  # missing weights or torch: say so, fall back
                if detections == "detector":
                    raise DetectorUnavailableError(
                        f"the detector cannot be loaded ({exc})"
                    ) from exc
                self.mode = "truth"
        # the detector sees the pipeline's own resolution; otherwise any size (same field of view)
        size = {} if rgb_size is None or self.mode == "detector" else {"rgb_size": rgb_size}
        self.sensors = HipSensors(model, seed=seed, shadows=shadows, **size)
        self.rgb_size = self.sensors.rgb_size
        self._box_geoms = box_geoms(model, self.boxes)

    def __enter__(self) -> HipView:
        self.sensors.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.sensors.close()

    def rgb(self, data) -> np.ndarray:
        return self.sensors.render_rgb(data)

    def depth(self, data) -> np.ndarray:
        """The ToF frame (float32 m, 0 = no return)."""
        return self.sensors.tof.apply(self.sensors.render_depth_true(data), self.sensors.rng)

    def true_boxes(self, data) -> tuple[np.ndarray, list, np.ndarray]:
        """The scene's boxes in the RGB image: pixel boxes, body names, depth of the centre."""
        out, names, dist = [], [], []
        for name, geoms in self._box_geoms.items():
            outline = box_outline(self.sensors, data, geoms)
            if outline is None:  # (partly) behind the camera, or hardly in the frame
                continue
            out.append(outline.tolist())
            names.append(name)
            dist.append(
                float(-self.sensors.to_rgb_camera(data, data.xpos[self.boxes[name]][None])[0, 2])
            )
        return np.array(out, dtype=np.float64).reshape(-1, 4), names, np.array(dist)

    def match(self, data, boxes: np.ndarray) -> list:
        """Scene box of each detection (:func:`match_detections`)."""
        return match_detections(self.sensors, data, self.boxes, boxes)

    def detect(self, data, rgb: np.ndarray, depth: np.ndarray | None = None) -> HipDetections:
        """Boxes in ``rgb`` (this state's frame) and the selected one."""
        if self.mode == "detector":
            boxes, scores = self.detector(rgb)
            boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
            if depth is None:
                depth = self.depth(data)
            # the in-loop pipeline's depth: occluder-robust, size-consistent (NaN: rejected)
            from exolift.perception.selection import box_size_limits_m

            dist, cut = self.sensors.robust_box_depths_m(depth, boxes, box_size_limits_m())
            names = self.match(data, boxes)
        else:
            boxes, names, dist = self.true_boxes(data)
            scores = np.ones(len(boxes))
            cut = None
        sel = select(
            boxes,
            scores,
            dist,
            image_width=self.rgb_size[0],
            focal_px=self.sensors.rgb_focal_px,
            cut=cut,
        )
        return HipDetections(
            boxes,
            np.asarray(scores, dtype=np.float64),
            names,
            dist,
            sel.index,
            sel.trigger,
            self.mode,
        )
