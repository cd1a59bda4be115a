"""Offscreen rendering of a scene's cameras (headless: set ``MUJOCO_GL=egl`` before importing)."""

from __future__ import annotations

from collections.abc import Iterable

import mujoco
import numpy as np

from exolift.errors import InvalidInputError


def render_cameras(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    cameras: Iterable[str],
    *,
    width: int = 640,
    height: int = 480,
) -> dict[str, np.ndarray]:
    """RGB images of the named cameras at the current state.

    Returns:
        ``{camera: uint8 array of shape (height, width, 3)}``.

    Raises:
        ValueError: a camera is not in the model, or the size exceeds the offscreen buffer.
    """
    names = list(cameras)
    known = [model.camera(i).name for i in range(model.ncam)]
    missing = [c for c in names if c not in known]
    if missing:
        raise InvalidInputError(
            f"unknown camera(s) {', '.join(missing)}; the model has {', '.join(known)}"
        )
    if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
        raise InvalidInputError(
            f"{width}x{height} exceeds the offscreen buffer "
            f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}; raise <visual><global "
            "offwidth/offheight> in assets/scene/scene.xml"
        )
    out = {}
    with mujoco.Renderer(model, height=height, width=width) as renderer:
        for cam in names:
            renderer.update_scene(data, camera=cam)
            out[cam] = renderer.render().copy()
    return out
