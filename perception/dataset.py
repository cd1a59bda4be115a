"""Synthetic labelled images of boxes from the hip camera, with exact labels from segmentation.

Each *scene* is the exolift floor and lights with 1-4 catalogue boxes (random type, content
layout, position, yaw), random clutter (primitive shapes, some box-shaped) and sometimes a
table, one of the four floors. A mocap *camera rig* carries copies of the exoskeleton's hip
cameras (``exo/hip_rgb``, ``exo/hip_tof``: same fields of view, same 16 mm lens offset, same
15 deg down pitch), so :class:`perception.sensors.HipSensors` renders it exactly as in a trial.
Each *view* puts the rig at a hip height of 0.78-1.05 m (subjects of 1.5-2.05 m), 0.5-4 m from
a target box, with the box anywhere across the field of view, pelvis pitch from walking and
bending, and gait shake (roll, pitch and height jitter); lighting is randomised per view.

Labels: for every box body with >= ``min_pixels`` visible pixels, its exact bounding box from
the segmentation render (pixel edges, ``x0, y0, x1, y1``), the median ToF depth inside it, its
metric width and height (``d * w / f``), its type, layout, mass and payload class. Boxes nearer
than ``crop_max_depth_m`` and not cut by the image border also give a classifier *crop* taken
from a 2x higher-resolution render (the paper's camera has 12 MP; the pipeline crops the same
way when it latches).

Split: the train split uses only training box types and training layouts, the test split only
held-out types and held-out layouts (``Catalogue.split``), so no type or layout is shared.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
from dataclasses import asdict, dataclass
from pathlib import Path

import mujoco
import numpy as np

from exolift.errors import ExoliftError
from exolift.perception.crops import crop_square
from exolift.perception.sensors import DEFAULT_RGB_SIZE, HipSensors, ToFModel, median_depth_in_box
from exolift.sim.boxes import BoxPlacement, add_box, load_catalogue, payload_class
from exolift.sim.paths import asset_path
from exolift.sim.scene import FLOOR_STYLES

__all__ = [
    "DatasetConfig",
    "DatasetError",
    "crop_square",
    "generate",
    "load",
    "rig_spec",
    "render_split",
]

SPLITS = ("train", "test")


class DatasetError(ExoliftError):
    """Bad dataset settings or a dataset folder that cannot be read."""


@dataclass(frozen=True)
class DatasetConfig:
    """How many images and how they are drawn.

    Args:
        n_train: training views.
        n_test: held-out views.
        views_per_scene: views rendered from each random scene.
        rgb_size: RGB (width, height), px (the pipeline's resolution).
        crop_scale: the crop render is this many times ``rgb_size``.
        crop_size: classifier crops are resized to this square size, px.
        crop_max_depth_m: boxes nearer than this (median ToF depth) give crops.
        min_pixels: smallest visible box (segmentation pixels) that is labelled.
        shadow_prob: fraction of views rendered with shadows (the pipeline renders none).
        n_train_close, n_test_close: extra views ``close_range_m`` from a box (the distances at
            which the pipeline latches and classifies) that only add classifier crops.
        close_range_m: (min, max) camera-to-box distance of the close-range views, m.
        crop_jitter: extra crops per box with the box edges jittered (sd ``jitter_frac`` of the
            box side, as a detector's box errs), stored as ``crops_jitter`` (M, K, S, S, 3).
        jitter_frac: sd of the jitter of each box edge, fraction of the box's larger side.
        seed: master seed; the same seed gives the same dataset with any worker count.
    """

    n_train: int = 1800
    n_test: int = 600
    views_per_scene: int = 10
    rgb_size: tuple[int, int] = DEFAULT_RGB_SIZE
    crop_scale: int = 2
    crop_size: int = 128
    crop_max_depth_m: float = 2.5
    min_pixels: int = 25
    shadow_prob: float = 0.2
    n_train_close: int = 0
    n_test_close: int = 0
    close_range_m: tuple[float, float] = (1.2, 2.3)
    crop_jitter: int = 0
    jitter_frac: float = 0.06
    seed: int = 0

    def __post_init__(self) -> None:
        counts = (self.n_train, self.n_test, self.n_train_close, self.n_test_close)
        if min(counts) < 0 or sum(counts) == 0:
            raise DatasetError("view counts must be >= 0 and not all 0")
        lo, hi = self.close_range_m
        if not 0 < lo <= hi:
            raise DatasetError(f"close_range_m must be 0 < min <= max, got {self.close_range_m}")
        if self.views_per_scene < 1:
            raise DatasetError("views_per_scene must be >= 1")
        if self.crop_scale < 1 or self.crop_size < 16:
            raise DatasetError("crop_scale must be >= 1 and crop_size >= 16 px")


# ----------------------------------------------------------------------------------------
# scene + rig
# ----------------------------------------------------------------------------------------
_RIG_XYAXES = [0.0, -1.0, 0.0, 0.258819, 0.0, 0.965926]


def _exo_cameras() -> dict[str, tuple[np.ndarray, float, np.ndarray]]:
    spec = mujoco.MjSpec.from_file(str(asset_path("exo", "exo.xml")))
    out = {}
    for cam in spec.cameras:
        if cam.name in ("hip_rgb", "hip_tof"):
            out[cam.name] = (np.array(cam.pos), float(cam.fovy), np.array(cam.resolution))
    return out


def rig_spec(
    *,
    boxes: list[BoxPlacement],
    floor: str = "checker",
    clutter: list[dict] | None = None,
    table_xy: tuple[float, float] | None = None,
) -> mujoco.MjSpec:
    """A scene without the human: floor, lights, boxes, clutter, and the mocap camera rig.

    The rig body ``exo/camera_mount`` (mocap) carries ``exo/hip_rgb`` and ``exo/hip_tof`` as
    the exoskeleton does (its frame: x forward, z up).
    """
    catalogue = load_catalogue()
    spec = mujoco.MjSpec.from_file(str(asset_path("scene", "scene.xml")))
    spec.geom("floor").material = f"floor_{floor}"
    rig = spec.worldbody.add_body(name="exo/camera_mount", mocap=True, pos=[0, 0, 0.9])
    for name, (pos, fovy, res) in _exo_cameras().items():
        cam = rig.add_camera(name=f"exo/{name}", pos=list(pos), fovy=fovy, resolution=list(res))
        cam.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
        cam.alt.xyaxes = _RIG_XYAXES
    for placement in boxes:
        add_box(spec, placement=placement, catalogue=catalogue)
    for k, c in enumerate(clutter or []):
        spec.worldbody.add_geom(
            name=f"clutter{k}",
            type=c["type"],
            size=c["size"],
            pos=c["pos"],
            rgba=c["rgba"],
            euler=[0, 0, c["yaw"]],
            contype=0,
            conaffinity=0,
        )
    if table_xy is not None:
        body = spec.worldbody.add_body(name="table", pos=[table_xy[0], table_xy[1], 0.0])
        body.add_geom(
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.6, 0.35, 0.02],
            pos=[0, 0, 0.75],
            material="table",
            contype=0,
            conaffinity=0,
        )
        for x, y in ((0.55, 0.3), (-0.55, 0.3), (0.55, -0.3), (-0.55, -0.3)):
            body.add_geom(
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[0.025, 0.025, 0.375],
                pos=[x, y, 0.375],
                material="table",
                contype=0,
                conaffinity=0,
            )
    return spec


def _rig_quat(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Rig orientation: yaw about z, then pitch down (positive) about y, then roll about x."""
    q = np.zeros(4)
    qy, qp, qr = np.zeros(4), np.zeros(4), np.zeros(4)
    mujoco.mju_axisAngle2Quat(qy, np.array([0.0, 0.0, 1.0]), yaw)
    mujoco.mju_axisAngle2Quat(qp, np.array([0.0, 1.0, 0.0]), pitch)
    mujoco.mju_axisAngle2Quat(qr, np.array([1.0, 0.0, 0.0]), roll)
    tmp = np.zeros(4)
    mujoco.mju_mulQuat(tmp, qy, qp)
    mujoco.mju_mulQuat(q, tmp, qr)
    return q


def _sample_scene(rng: np.random.Generator, split: str, scene_index: int) -> dict:
    catalogue = load_catalogue()
    types, layouts = catalogue.split(held_out=split == "test")
    n_boxes = int(rng.integers(1, 5))
    boxes: list[BoxPlacement] = []
    xy: list[np.ndarray] = []
    while len(boxes) < n_boxes:
        p = rng.uniform(-2.5, 2.5, 2)
        if all(np.linalg.norm(p - q) > 0.9 for q in xy):
            xy.append(p)
            boxes.append(
                BoxPlacement(
                    name=f"s{scene_index}_{len(boxes)}",
                    type_id=str(rng.choice(types)),
                    layout_id=str(rng.choice(layouts)),
                    pos_xy=(float(p[0]), float(p[1])),
                    yaw_rad=float(rng.uniform(0, math.pi)),
                )
            )
    kinds = (
        mujoco.mjtGeom.mjGEOM_BOX,
        mujoco.mjtGeom.mjGEOM_CYLINDER,
        mujoco.mjtGeom.mjGEOM_SPHERE,
    )
    clutter = []
    for _ in range(int(rng.integers(0, 9))):
        p = rng.uniform(-5.0, 5.0, 2)
        if any(np.linalg.norm(p - q) < 0.6 for q in xy):
            continue
        kind = kinds[int(rng.integers(0, 3))]
        size = rng.uniform(0.04, 0.2, 3)
        z = size[0] if kind == mujoco.mjtGeom.mjGEOM_SPHERE else size[2]
        clutter.append(
            {
                "type": kind,
                "size": size.tolist(),
                "pos": [float(p[0]), float(p[1]), float(z)],
                "rgba": [*rng.uniform(0.1, 0.95, 3).tolist(), 1.0],
                "yaw": float(rng.uniform(0, 3.2)),
            }
        )
    table_xy = None
    if rng.random() < 0.3:
        p = rng.uniform(-4.0, 4.0, 2)
        if all(np.linalg.norm(p - q) > 1.2 for q in xy):
            table_xy = (float(p[0]), float(p[1]))
    return {
        "boxes": boxes,
        "floor": str(rng.choice(FLOOR_STYLES)),
        "clutter": clutter,
        "table_xy": table_xy,
    }


def _set_lighting(model: mujoco.MjModel, base: dict, rng: np.random.Generator) -> None:
    model.light_diffuse[:] = base["diffuse"] * rng.uniform(0.45, 1.3, (model.nlight, 1))
    el, az = rng.uniform(math.radians(35), math.radians(85)), rng.uniform(0, 2 * math.pi)
    model.light_dir[0] = [-math.cos(el) * math.cos(az), -math.cos(el) * math.sin(az), -math.sin(el)]
    model.vis.headlight.ambient[:] = rng.uniform(0.15, 0.5)
    model.vis.headlight.diffuse[:] = rng.uniform(0.15, 0.55)


def _render_scene(args: tuple) -> dict:
    """Render all views of one scene (runs in a worker process)."""
    cfg_dict, split, scene_index, n_views, seed_words, close = args
    cfg = DatasetConfig(
        **{
            **cfg_dict,
            "rgb_size": tuple(cfg_dict["rgb_size"]),
            "close_range_m": tuple(cfg_dict.get("close_range_m", (1.2, 2.3))),
        }
    )
    jit_rng = np.random.default_rng(np.random.SeedSequence([*seed_words, 7]))
    rng = np.random.default_rng(np.random.SeedSequence(seed_words))
    scene = _sample_scene(rng, split, scene_index)
    model = rig_spec(**scene).compile()
    data = mujoco.MjData(model)
    catalogue = load_catalogue()
    base = {"diffuse": model.light_diffuse.copy()}
    box_bodies = {
        mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"box_{b.name}"): b
        for b in scene["boxes"]
    }
    hi_size = (cfg.rgb_size[0] * cfg.crop_scale, cfg.rgb_size[1] * cfg.crop_scale)
    frames, depths, labels, crops, crop_meta, crops_jit = [], [], [], [], [], []
    with HipSensors(
        model,
        rgb_size=cfg.rgb_size,
        seed=int(rng.integers(2**31)),
        tof=ToFModel(),
        segmentation=True,
    ) as sensors:
        for v in range(n_views):
            target = scene["boxes"][int(rng.integers(len(scene["boxes"])))]
            near = close or rng.random() < 0.5
            if close:
                r = rng.uniform(*cfg.close_range_m)
            else:
                r = rng.uniform(0.5, 2.2) if near else rng.uniform(2.2, 4.0)
            phi = rng.uniform(0, 2 * math.pi)
            cam_xy = np.array(target.pos_xy) - r * np.array([math.cos(phi), math.sin(phi)])
            yaw = phi + math.radians(rng.uniform(-28, 28))
            pitch = math.radians(rng.uniform(-4, 12) + (rng.uniform(0, 30) if r < 1.3 else 0))
            roll = math.radians(rng.uniform(-4, 4))
            height = rng.uniform(0.78, 1.05)
            data.mocap_pos[0] = [cam_xy[0], cam_xy[1], height]
            data.mocap_quat[0] = _rig_quat(yaw, pitch, roll)
            mujoco.mj_forward(model, data)
            _set_lighting(model, base, rng)
            shadows = rng.random() < cfg.shadow_prob
            sensors.shadows = bool(shadows)
            if close:  # crops only: no detector frame, the ToF frame still gives d
                rgb, depth = None, sensors.tof.apply(sensors.render_depth_true(data), sensors.rng)
            else:
                rgb, depth = sensors.read(data)
            seg = sensors.segment(data)
            hi = None
            frame_labels = []
            for bid, placement in box_bodies.items():
                ys, xs = np.nonzero(seg == bid)
                if xs.size < cfg.min_pixels:
                    continue
                box = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], dtype=np.float64)
                d = median_depth_in_box(depth, sensors.rgb_box_to_tof(box))
                f = sensors.rgb_focal_px
                layout = catalogue.layout(placement.layout_id)
                truncated = bool(
                    box[0] <= 0
                    or box[1] <= 0
                    or box[2] >= cfg.rgb_size[0]
                    or box[3] >= cfg.rgb_size[1]
                )
                lab = {
                    "box_id": f"box_{placement.name}",
                    "bbox": box.tolist(),
                    "pixels": int(xs.size),
                    "truncated": truncated,
                    "depth_m": d,
                    "width_m": d * (box[2] - box[0]) / f if math.isfinite(d) else float("nan"),
                    "height_m": d * (box[3] - box[1]) / f if math.isfinite(d) else float("nan"),
                    "type_id": placement.type_id,
                    "layout_id": placement.layout_id,
                    "mass_kg": layout.payload_kg,
                    "payload_class": payload_class(layout.payload_kg),
                    "translucent": catalogue.box_type(placement.type_id).translucent,
                }
                frame_labels.append(lab)
                if (
                    math.isfinite(d)
                    and d <= cfg.crop_max_depth_m
                    and not truncated
                    and xs.size >= 150
                ):
                    if hi is None:
                        hi = sensors.render_rgb(data, hi_size)
                    crops.append(crop_square(hi, box * cfg.crop_scale, cfg.crop_size))
                    side = max(box[2] - box[0], box[3] - box[1])
                    jit = []
                    for _ in range(cfg.crop_jitter):
                        jb = box + jit_rng.normal(0.0, cfg.jitter_frac * side, 4)
                        jb = np.array([min(jb[0], jb[2] - 2), min(jb[1], jb[3] - 2), jb[2], jb[3]])
                        jit.append(crop_square(hi, jb * cfg.crop_scale, cfg.crop_size))
                    crops_jit.append(jit)
                    crop_meta.append(
                        {**lab, "frame": -1 if close else v, "scene": scene_index, "close": close}
                    )
            if close:
                continue
            frames.append(rgb)
            depths.append(np.rint(depth / sensors.tof.step_m).astype(np.uint8))
            labels.append(
                {
                    "scene": scene_index,
                    "view": v,
                    "floor": scene["floor"],
                    "shadows": bool(shadows),
                    "boxes": frame_labels,
                }
            )
    w, h = cfg.rgb_size
    return {
        "frames": np.stack(frames) if frames else np.zeros((0, h, w, 3), np.uint8),
        "depth_q": np.stack(depths) if depths else np.zeros((0, 180, 240), np.uint8),
        "labels": labels,
        "crops": np.stack(crops)
        if crops
        else np.zeros((0, cfg.crop_size, cfg.crop_size, 3), np.uint8),
        "crop_meta": crop_meta,
        "crops_jitter": np.array(crops_jit, np.uint8).reshape(
            len(crops), cfg.crop_jitter, cfg.crop_size, cfg.crop_size, 3
        ),
        "focal_px": sensors.rgb_focal_px,
        "views": n_views,
    }


# ----------------------------------------------------------------------------------------
# whole splits
# ----------------------------------------------------------------------------------------
_CLOSE_SCENE_OFFSET = 100000


def _jobs(cfg: DatasetConfig, split: str, n: int, close: bool = False) -> list[tuple]:
    root = np.random.SeedSequence([cfg.seed, SPLITS.index(split), int(close)])
    n_scenes = math.ceil(n / cfg.views_per_scene) if n else 0
    children = root.spawn(n_scenes)
    jobs = []
    for k, child in enumerate(children):
        views = min(cfg.views_per_scene, n - k * cfg.views_per_scene)
        cfg_dict = asdict(cfg)
        index = k + (_CLOSE_SCENE_OFFSET if close else 0)
        jobs.append((cfg_dict, split, index, views, child.generate_state(4).tolist(), close))
    return jobs


def job_views(part: dict) -> int:
    """Views rendered by one scene job (for progress bars)."""
    return part["views"]


def render_split(
    cfg: DatasetConfig,
    split: str,
    n: int,
    *,
    workers: int = 1,
    progress=None,
    close_views: bool = True,
) -> dict:
    """Render ``n`` views of one split; returns arrays and labels (see :func:`generate`)."""
    if split not in SPLITS:
        raise DatasetError(f"unknown split {split!r}; use one of {', '.join(SPLITS)}")
    jobs = _jobs(cfg, split, n)
    n_close = cfg.n_train_close if split == "train" else cfg.n_test_close
    if close_views:
        jobs += _jobs(cfg, split, n_close, close=True)
    if workers > 1 and len(jobs) > 1:
        ctx = mp.get_context("spawn")  # forking after a GL context was made hangs
        # fresh workers every 16 scenes: long-lived workers that made many GL contexts stalled
        with ctx.Pool(workers, maxtasksperchild=16) as pool:
            parts = []
            for part in pool.imap(_render_scene, jobs):
                parts.append(part)
                if progress:
                    # close-range jobs have no frames: count views, or the bar sits still
                    progress(job_views(part))
    else:
        parts = []
        for job in jobs:
            parts.append(_render_scene(job))
            if progress:
                progress(job_views(parts[-1]))
    if not parts:
        w, h = cfg.rgb_size
        c = cfg.crop_size
        return {
            "frames": np.zeros((0, h, w, 3), np.uint8),
            "depth_q": np.zeros((0, 180, 240), np.uint8),
            "labels": [],
            "crops": np.zeros((0, c, c, 3), np.uint8),
            "crops_jitter": np.zeros((0, cfg.crop_jitter, c, c, 3), np.uint8),
            "crop_meta": [],
            "focal_px": float("nan"),
        }
    offsets = np.cumsum([0] + [len(p["labels"]) for p in parts])
    crop_meta = []
    for off, p in zip(offsets, parts, strict=False):
        for m in p["crop_meta"]:
            crop_meta.append({**m, "frame": int(off + m["frame"]) if m["frame"] >= 0 else -1})
    return {
        "frames": np.concatenate([p["frames"] for p in parts]),
        "depth_q": np.concatenate([p["depth_q"] for p in parts]),
        "labels": [lab for p in parts for lab in p["labels"]],
        "crops": np.concatenate([p["crops"] for p in parts]),
        "crops_jitter": np.concatenate([p["crops_jitter"] for p in parts]),
        "crop_meta": crop_meta,
        "focal_px": parts[0]["focal_px"],
    }


def generate(cfg: DatasetConfig, out: Path, *, workers: int = 1, progress=None) -> dict:
    """Render both splits into ``out`` (a folder that must exist and be empty-ish).

    Writes per split ``<split>_frames.npz`` (``rgb`` uint8 (N, H, W, 3), ``depth_q`` uint8
    (N, 180, 240): ToF levels, metres = level * 4/255) and ``<split>_crops.npz`` (``crops``
    uint8 (M, S, S, 3)), ``<split>_labels.json`` (per frame, its boxes) and
    ``<split>_crops.json`` (per crop, its label), plus ``dataset.json`` (the config and counts).
    """
    out = Path(out)
    info = {"config": asdict(cfg), "splits": {}}
    for split, n in (("train", cfg.n_train), ("test", cfg.n_test)):
        res = render_split(cfg, split, n, workers=workers, progress=progress)
        np.savez_compressed(out / f"{split}_frames.npz", rgb=res["frames"], depth_q=res["depth_q"])
        np.savez_compressed(
            out / f"{split}_crops.npz", crops=res["crops"], crops_jitter=res["crops_jitter"]
        )
        (out / f"{split}_labels.json").write_text(json.dumps(res["labels"]))
        (out / f"{split}_crops.json").write_text(json.dumps(res["crop_meta"]))
        classes = [m["payload_class"] for m in res["crop_meta"]]
        info["splits"][split] = {
            "frames": len(res["labels"]),
            "boxes": sum(len(lab["boxes"]) for lab in res["labels"]),
            "crops": len(res["crop_meta"]),
            "crops_per_class": [classes.count(c) for c in range(3)],
            "crops_close_range": sum(bool(m.get("close")) for m in res["crop_meta"]),
            "types": sorted(
                {m["type_id"] for lab in res["labels"] for m in lab["boxes"]}
                | {m["type_id"] for m in res["crop_meta"]}
            ),
            "layouts": sorted(
                {m["layout_id"] for lab in res["labels"] for m in lab["boxes"]}
                | {m["layout_id"] for m in res["crop_meta"]}
            ),
            "focal_px": res["focal_px"],
        }
    (out / "dataset.json").write_text(json.dumps(info, indent=2))
    return info


def load(folder: Path, split: str) -> dict:
    """Read one split written by :func:`generate`.

    Returns:
        ``{"rgb", "depth_m", "labels", "crops", "crop_meta"}``.

    Raises:
        DatasetError: the folder lacks the split's files.
    """
    folder = Path(folder)
    f = folder / f"{split}_frames.npz"
    if not f.is_file():
        raise DatasetError(
            f"{f} not found; render the data first with `exolift perception dataset --out {folder}`"
        )
    frames = np.load(f)
    crops = np.load(folder / f"{split}_crops.npz")
    return {
        "rgb": frames["rgb"],
        "depth_m": frames["depth_q"].astype(np.float32) * ToFModel().step_m,
        "labels": json.loads((folder / f"{split}_labels.json").read_text()),
        "crops": crops["crops"],
        "crops_jitter": crops["crops_jitter"] if "crops_jitter" in crops.files else None,
        "crop_meta": json.loads((folder / f"{split}_crops.json").read_text()),
    }
