"""The hip sensors: an RGB camera and a time-of-flight (ToF) depth camera, rendered offscreen.

Both are the exoskeleton's right-hip cameras (``exo/hip_rgb``, ``exo/hip_tof`` in the scene of
``sim/scene.py``). RGB is rendered at a reduced resolution (default 320x180, the camera's 16:9
aspect and its vertical field of view kept), as the paper's pipeline also downscales the 12 MP
image before detection. Depth is MuJoCo's metric depth along the view axis (FACTS.md), turned
into an Arducam-like ToF frame by :class:`ToFModel`: 240x180, range 0-4 m, seeded Gaussian noise
truncated below 2 cm, 8-bit quantisation over 0-4 m (4/255 m = 1.57 cm steps), and 0 where there
is no return (beyond range). Like a real ToF on a thin translucent plastic shell, and like
MuJoCo's depth buffer, translucent box shells read as solid: depth is that of the shell, not of
the contents behind it.

Renderers are opened once, reused for every frame, and closed by the ``with`` block.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from exolift.errors import ExoliftError

__all__ = [
    "DEFAULT_RGB_SIZE",
    "HipSensors",
    "SensorError",
    "TOF_SIZE",
    "ToFModel",
    "focal_px",
    "median_depth_in_box",
    "set_shadows",
]

DEFAULT_RGB_SIZE = (320, 180)
"""Default RGB resolution (width, height) of the pipeline, px."""

TOF_SIZE = (240, 180)
"""ToF resolution (width, height), px (Arducam ToF)."""

RGB_CAMERA = "exo/hip_rgb"
TOF_CAMERA = "exo/hip_tof"


class SensorError(ExoliftError):
    """A camera missing from the model or a resolution it cannot render."""


def focal_px(fovy_deg: float, height_px: int) -> float:
    """Pinhole focal length in pixels from the vertical field of view and image height."""
    return 0.5 * height_px / math.tan(math.radians(fovy_deg) / 2.0)


@dataclass(frozen=True)
class ToFModel:
    """An 8-bit ToF depth sensor model.

    Args:
        range_m: maximum range; farther surfaces (and the sky) give no return (0).
        noise_std_m: standard deviation of the additive Gaussian depth noise, m.
        noise_clip_m: the noise is truncated to +-this (the sensor's < 2 cm accuracy), m.
        bits: quantisation over [0, range_m]; 0 disables quantisation.
    """

    range_m: float = 4.0
    noise_std_m: float = 0.006
    noise_clip_m: float = 0.0199
    bits: int = 8

    def __post_init__(self) -> None:
        if not self.range_m > 0:
            raise SensorError(f"ToF range_m must be > 0, got {self.range_m}")
        if self.noise_std_m < 0 or self.noise_clip_m < 0:
            raise SensorError("ToF noise_std_m and noise_clip_m must be >= 0")
        if not 0 <= self.bits <= 16:
            raise SensorError(f"ToF bits must be 0 (off) to 16, got {self.bits}")

    @property
    def step_m(self) -> float:
        """Quantisation step, m (0 without quantisation)."""
        return self.range_m / (2**self.bits - 1) if self.bits else 0.0

    def apply(self, depth_m: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Turn rendered metric depth into a ToF frame.

        Args:
            depth_m: true depth along the view axis, any shape, m.
            rng: noise source (not drawn from when ``noise_std_m`` is 0).

        Returns:
            float32 depth of the same shape, m; 0 where there is no return.
        """
        d = np.asarray(depth_m, dtype=np.float64)
        no_return = ~(d <= self.range_m)
        if self.noise_std_m > 0:
            noise = rng.normal(0.0, self.noise_std_m, d.shape)
            d = d + np.clip(noise, -self.noise_clip_m, self.noise_clip_m)
        if self.bits:
            levels = 2**self.bits - 1
            q = np.clip(np.rint(d / self.range_m * levels), 0, levels)
            d = q * (self.range_m / levels)
        else:
            d = np.clip(d, 0.0, self.range_m)
        d[no_return] = 0.0
        return d.astype(np.float32)

    def apply_unit_noise(
        self, depth_m: np.ndarray, unit_noise: np.ndarray | None, work: np.ndarray | None = None
    ) -> np.ndarray:
        """:meth:`apply` with the noise given as standard normals, in preallocated buffers.

        Bitwise equal to ``apply(depth_m, rng)`` when ``unit_noise`` was drawn by
        ``rng.standard_normal(depth_m.shape)`` from the same generator state (``rng.normal``
        draws the same standard normals and scales them: ``0 + s * z``); ``unit_noise`` is
        overwritten (scaled and clipped), ``work`` (float64, the shape of ``depth_m``) is
        used as scratch. ``unit_noise`` may be None when ``noise_std_m`` is 0.

        Returns:
            float32 depth of the same shape, m; 0 where there is no return (a new array).
        """
        shape = np.shape(depth_m)
        if work is None or work.shape != shape or work.dtype != np.float64:
            work = np.empty(shape, dtype=np.float64)
        d = work
        np.copyto(d, depth_m, casting="unsafe")
        no_return = np.less_equal(d, self.range_m)
        np.logical_not(no_return, out=no_return)
        if self.noise_std_m > 0:
            if unit_noise is None or unit_noise.shape != shape:
                raise SensorError(
                    f"unit_noise must be standard normals of shape {shape}, got "
                    f"{None if unit_noise is None else unit_noise.shape}; draw them with "
                    "rng.standard_normal(depth_m.shape)"
                )
            z = unit_noise
            np.multiply(z, self.noise_std_m, out=z)
            np.clip(z, -self.noise_clip_m, self.noise_clip_m, out=z)
            np.add(d, z, out=d)
        if self.bits:
            levels = 2**self.bits - 1
            np.divide(d, self.range_m, out=d)
            np.multiply(d, levels, out=d)
            np.rint(d, out=d)
            np.clip(d, 0, levels, out=d)
            np.multiply(d, self.range_m / levels, out=d)
        else:
            np.clip(d, 0.0, self.range_m, out=d)
        d[no_return] = 0.0
        return d.astype(np.float32)


def set_shadows(renderer: mujoco.Renderer, shadows: bool) -> None:
    """Switch shadows and floor reflections of ``renderer``'s updated scene on or off."""
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(shadows)
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(shadows)


def _camera_id(model: mujoco.MjModel, name: str) -> int:
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if cam < 0:
        known = [model.camera(i).name for i in range(model.ncam)]
        raise SensorError(
            f"camera {name!r} not in the model (it has {', '.join(known) or 'none'}); "
            "build the scene with the exoskeleton (SceneConfig(exo=True))"
        )
    return cam


class HipSensors:
    """RGB + ToF frames from the hip cameras; use as a context manager.

    Args:
        model: the compiled scene.
        rgb_size: RGB (width, height), px; the camera's vertical field of view is kept.
        seed: seed of the ToF noise.
        tof: the ToF model.
        rgb_camera: RGB camera name.
        tof_camera: ToF camera name.
        segmentation: also open a segmentation renderer at ``rgb_size`` (:meth:`segment`).
        shadows: render RGB with shadows and floor reflections (about 3x slower on the CPU;
            off by default, as the pipeline's frame budget needs).
        hide_tendons: leave the muscle tendons out of the RGB and depth renders (a real
            camera sees the skin, not the model's tendon lines; the vision pipeline's default,
            issue 15). The segmentation render is unchanged.

    Example:
        >>> with HipSensors(model, seed=0) as sensors:  # doctest: +SKIP
        ...     rgb, depth_m = sensors.read(data)
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        *,
        rgb_size: tuple[int, int] = DEFAULT_RGB_SIZE,
        seed: int | None = 0,
        tof: ToFModel | None = None,
        rgb_camera: str = RGB_CAMERA,
        tof_camera: str = TOF_CAMERA,
        segmentation: bool = False,
        shadows: bool = False,
        hide_tendons: bool = False,
    ) -> None:
        self.shadows = shadows
        self.hide_tendons = bool(hide_tendons)
        self._option = mujoco.MjvOption()
        if self.hide_tendons:
            self._option.flags[mujoco.mjtVisFlag.mjVIS_TENDON] = 0
        self.model = model
        self.rgb_cam = _camera_id(model, rgb_camera)
        self.tof_cam = _camera_id(model, tof_camera)
        self.rgb_size = (int(rgb_size[0]), int(rgb_size[1]))
        self.tof = tof or ToFModel()
        self.rng = np.random.default_rng(seed)
        off = (model.vis.global_.offwidth, model.vis.global_.offheight)
        for w, h in (self.rgb_size, TOF_SIZE):
            if w < 8 or h < 8 or w > off[0] or h > off[1]:
                raise SensorError(
                    f"{w}x{h} is not renderable with the offscreen buffer {off[0]}x{off[1]}; "
                    "use a size between 8x8 and the buffer (raise <visual><global offwidth/"
                    "offheight> in assets/scene/scene.xml)"
                )
        self.rgb_fovy_deg = float(model.cam_fovy[self.rgb_cam])
        self.tof_fovy_deg = float(model.cam_fovy[self.tof_cam])
        self._segmentation = segmentation
        self._rgb: mujoco.Renderer | None = None
        self._depth: mujoco.Renderer | None = None
        self._seg: mujoco.Renderer | None = None
        self._hires: dict[tuple[int, int], mujoco.Renderer] = {}
        # ToF scratch (one frame's standard normals and the float64 work buffer), reused
        self._unit_noise = np.empty((TOF_SIZE[1], TOF_SIZE[0]), dtype=np.float64)
        self._tof_work = np.empty((TOF_SIZE[1], TOF_SIZE[0]), dtype=np.float64)
        self._noise_drawn = False

    # -- resources -------------------------------------------------------------------------
    def __enter__(self) -> HipSensors:
        w, h = self.rgb_size
        self._rgb = mujoco.Renderer(self.model, height=h, width=w)
        self._depth = mujoco.Renderer(self.model, height=TOF_SIZE[1], width=TOF_SIZE[0])
        self._depth.enable_depth_rendering()
        if self._segmentation:
            self._seg = mujoco.Renderer(self.model, height=h, width=w)
            self._seg.enable_segmentation_rendering()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Release the renderers (safe to call twice)."""
        for r in (self._rgb, self._depth, self._seg, *self._hires.values()):
            if r is not None:
                r.close()
        self._rgb = self._depth = self._seg = None
        self._hires = {}

    def _need(self, r: mujoco.Renderer | None) -> mujoco.Renderer:
        if r is None:
            raise SensorError("HipSensors is not open; use it in a `with HipSensors(...)` block")
        return r

    # -- geometry --------------------------------------------------------------------------
    @property
    def rgb_focal_px(self) -> float:
        """Focal length of the RGB image at ``rgb_size``, px."""
        return focal_px(self.rgb_fovy_deg, self.rgb_size[1])

    @property
    def tof_focal_px(self) -> float:
        """Focal length of the ToF image, px."""
        return focal_px(self.tof_fovy_deg, TOF_SIZE[1])

    def rgb_box_to_tof(self, box: np.ndarray) -> np.ndarray:
        """Map an RGB-image box ``(x0, y0, x1, y1)`` px to ToF pixels (same viewing angles).

        The 16 mm offset between the two lenses is neglected (< 1 ToF pixel beyond 0.6 m).
        """
        b = np.asarray(box, dtype=np.float64)
        w, h = self.rgb_size
        s = self.tof_focal_px / self.rgb_focal_px
        x = (b[[0, 2]] - w / 2) * s + TOF_SIZE[0] / 2
        y = (b[[1, 3]] - h / 2) * s + TOF_SIZE[1] / 2
        return np.array([x[0], y[0], x[1], y[1]])

    def box_depths_m(
        self, depth_m: np.ndarray | None, boxes: np.ndarray, only: np.ndarray | None = None
    ) -> np.ndarray:
        """Distance of each RGB-image box: the median valid ToF depth inside it (NaN if none).

        ``only``: ``(N,)`` booleans, the boxes whose depth is wanted (the others are NaN;
        ``depth_m`` may then be None when none is wanted).
        """
        out = np.full(len(boxes), np.nan)
        for i, b in enumerate(boxes):
            if only is None or only[i]:
                out[i] = median_depth_in_box(depth_m, self.rgb_box_to_tof(b))
        return out

    def robust_box_depths_m(
        self,
        depth_m: np.ndarray | None,
        boxes: np.ndarray,
        limits_m: tuple[float, float],
        only: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Occluder-robust distance of each RGB-image box and whether it is cut by the border.

        The median of the ToF depths inside the box that lie where a catalogue box of that
        image size could be (:func:`perception.selection.size_depth_range`,
        :func:`~perception.selection.robust_box_depth`): pixels of an arm or hand in front
        are nearer than that range and are left out. NaN: no size-consistent depth (the
        detection is rejected). Returns ``(depth_m (N,), cut (N,) bool)``. ``only``: as in
        :meth:`box_depths_m` (the cut flags are computed for all boxes).
        """
        from exolift.perception.selection import cut_by_border, robust_box_depth, size_depth_range

        n = len(boxes)
        dist = np.full(n, np.nan)
        cut = np.zeros(n, dtype=bool)
        f = self.rgb_focal_px
        for i, b in enumerate(boxes):
            cut[i] = bool(cut_by_border(b, self.rgb_size).any())
            if only is not None and not only[i]:
                continue
            rng_m = size_depth_range(b, self.rgb_size, f, limits_m)
            dist[i] = robust_box_depth(depth_m, self.rgb_box_to_tof(b), rng_m)[0]
        return dist, cut

    def to_rgb_camera(self, data: mujoco.MjData, points: np.ndarray) -> np.ndarray:
        """World points ``(N, 3)`` in the RGB camera's frame (x right, y up, looking along -z)."""
        cam = self.rgb_cam
        R = data.cam_xmat[cam].reshape(3, 3)
        return (points - data.cam_xpos[cam]) @ R

    def project_rgb(self, points_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points ``(N, 3)`` (in front: z < 0) to RGB pixels ``(N, 2)`` (u, v)."""
        w, h = self.rgb_size
        f = self.rgb_focal_px
        z = -points_cam[:, 2]
        return np.stack([w / 2 + f * points_cam[:, 0] / z, h / 2 - f * points_cam[:, 1] / z], 1)

    # -- frames ----------------------------------------------------------------------------
    def render_rgb(self, data: mujoco.MjData, size: tuple[int, int] | None = None) -> np.ndarray:
        """RGB uint8 ``(H, W, 3)`` at ``rgb_size`` (or another ``size``, renderer cached)."""
        if size is None or tuple(size) == self.rgb_size:
            r = self._need(self._rgb)
        else:
            self._need(self._rgb)
            size = (int(size[0]), int(size[1]))
            if size not in self._hires:
                self._hires[size] = mujoco.Renderer(self.model, height=size[1], width=size[0])
            r = self._hires[size]
        r.update_scene(data, camera=self.rgb_cam, scene_option=self._option)
        set_shadows(r, self.shadows)
        return r.render().copy()

    def render_depth_true(self, data: mujoco.MjData) -> np.ndarray:
        """Noise-free rendered depth of the ToF camera, float32 ``(180, 240)``, m."""
        r = self._need(self._depth)
        r.update_scene(data, camera=self.tof_cam, scene_option=self._option)
        return r.render().astype(np.float32)

    def draw_tof_noise(self) -> None:
        """Draw this frame's ToF noise (the draw :meth:`read` makes) without rendering depth.

        The noise generator advances exactly as in :meth:`read`, whether or not the frame's
        depth is then rendered (:meth:`tof_frame`), so that a frame whose depth is not needed
        leaves the next frames' noise as it was.
        """
        if self.tof.noise_std_m > 0:
            self.rng.standard_normal(out=self._unit_noise)
        self._noise_drawn = True

    def tof_frame(self, data: mujoco.MjData) -> np.ndarray:
        """The ToF frame of this state with the noise of :meth:`draw_tof_noise` (called first
        for this frame): equal to the depth of :meth:`read` for the same generator state."""
        if not self._noise_drawn:
            raise SensorError("call draw_tof_noise() for this frame before tof_frame()")
        self._noise_drawn = False
        return self.tof.apply_unit_noise(
            self.render_depth_true(data), self._unit_noise, self._tof_work
        )

    def read(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """One frame pair.

        Returns:
            ``(rgb, depth_m)``: uint8 ``(H, W, 3)`` at ``rgb_size`` and the ToF frame, float32
            ``(180, 240)`` in m (0 = no return).
        """
        rgb = self.render_rgb(data)
        depth = self.tof.apply(self.render_depth_true(data), self.rng)
        return rgb, depth

    def segment(self, data: mujoco.MjData) -> np.ndarray:
        """Body id per RGB pixel, int32 ``(H, W)``, -1 where no geom (needs ``segmentation``)."""
        r = self._need(self._seg)
        r.update_scene(data, camera=self.rgb_cam)
        seg = r.render()
        ids, types = seg[..., 0], seg[..., 1]
        body = np.full(ids.shape, -1, dtype=np.int32)
        geom = (types == int(mujoco.mjtObj.mjOBJ_GEOM)) & (ids >= 0)
        body[geom] = self.model.geom_bodyid[ids[geom]]
        return body


def valid_depths_in_box(depth_m: np.ndarray, tof_box: np.ndarray) -> np.ndarray:
    """The valid (non-zero) ToF depths inside a ToF-pixel box (clipped to the image, at least
    one pixel wide and high)."""
    h, w = depth_m.shape
    x0, y0, x1, y1 = tof_box
    x0, x1 = int(np.clip(np.floor(x0), 0, w - 1)), int(np.clip(np.ceil(x1), 1, w))
    y0, y1 = int(np.clip(np.floor(y0), 0, h - 1)), int(np.clip(np.ceil(y1), 1, h))
    patch = depth_m[y0 : max(y1, y0 + 1), x0 : max(x1, x0 + 1)]
    return patch[patch > 0]


def median_depth_in_box(depth_m: np.ndarray, tof_box: np.ndarray) -> float:
    """Median of the valid (non-zero) ToF depths inside a ToF-pixel box; NaN if none."""
    valid = valid_depths_in_box(depth_m, tof_box)
    return float(np.median(valid)) if valid.size else float("nan")
