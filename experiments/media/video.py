"""Headless trial videos: ``video.mp4`` of ``exolift trial --video`` (h264, imageio + ffmpeg).

What a frame shows (docs/video.md):

* the third-person ``tracking`` camera (follows the pelvis), rendered from the logged state
  (``result.qpos``) resampled to ``fps`` on simulated time;
* with the exoskeleton, the right-hip camera ``exo/hip_rgb`` as an inset (top right), with the
  boxes seen in it (the shipped detector's detections when its weights are installed, else the
  scene's boxes projected into the camera: "truth" mode), the box the paper's pick-up
  probability selects (yellow), and, while a perception decision is in force, that box in the
  colour of its predicted class with the predicted and true class;
* overlays: time and lift phase, the assistance torque commanded (``tau_adj_nm``) and delivered
  (``exo_hip_torque_nm``) as text, a bar and a strip chart of the last seconds, and the
  payload class in force (``payload_class_est``).

Rendering runs in a separate *spawned* process fed copies of what it needs (the compiled model
as MuJoCo's binary MJB bytes, the state at the frame times, the overlay series), after the
trial: it cannot change the simulation or its results, and GL contexts never live in the parent.
:func:`render_payload` and :class:`HipView` are shared with :mod:`.rerun_log`; the hip view
itself (its frames, detections, box matching) is :mod:`perception.hipview`.
"""

from __future__ import annotations

import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from exolift.errors import ExoliftError
from exolift.perception.selection import CONFIDENCE_THRESHOLD
from exolift.vocabulary import NO_CLASS, PAYLOAD_CLASSES, payload_class_name

if TYPE_CHECKING:
    from exolift.perception.hipview import HipDetections

__all__ = [
    "CLASS_NAMES",
    "DETECTION_MODES",
    "VideoError",
    "frame_indices",
    "render_payload",
    "write_video",
]

#: ``payload_class_est`` codes.
CLASS_NAMES = {k: payload_class_name(k) for k in (NO_CLASS, *range(len(PAYLOAD_CLASSES)))}
#: Colours (RGB) of the payload classes on the overlays.
CLASS_COLORS = {-1: (150, 150, 150), 0: (80, 200, 120), 1: (255, 170, 40), 2: (235, 70, 60)}
#: Colours (RGB) of the lift phases (sim.motion.PHASES codes).
PHASE_COLORS = {
    0: (120, 120, 120),
    1: (70, 130, 220),
    2: (150, 100, 220),
    3: (240, 180, 40),
    4: (230, 90, 60),
    5: (60, 190, 110),
}
#: Where the inset's boxes come from: the shipped detector, the scene's true boxes projected
#: into the camera, the detector when its weights load else truth ("auto"), or none.
DETECTION_MODES = ("auto", "detector", "truth", "none")
#: Columns copied to the renderer (overlays) when the run has them.
OVERLAY_COLUMNS = (
    "tau_adj_nm",
    "exo_hip_torque_nm",
    "payload_class_est",
    "lift_phase",
    "trunk_flexion_rad",
    "box_in_hands_kg",
)
RENDER_QUALITIES = ("fast", "full")
STRIP_S = 6.0  # seconds of history on the strip chart


class VideoError(ExoliftError):
    """Bad video settings or a run that cannot be rendered."""


# ---------------------------------------------------------------------------------------------
# The parent side: what the renderer is fed


def frame_indices(times_s: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Frame times at ``rate_hz`` over a logged trial and the nearest log tick of each.

    The trial lasts ``n_log / log_hz`` (each tick stands for one log period); the number of
    frames is ``round(duration * rate_hz)`` (at least 1), the k-th at ``t0 + k / rate_hz``.
    """
    t = np.asarray(times_s, dtype=np.float64)
    if t.size == 0:
        raise VideoError("the run has no logged samples to render")
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0 / rate_hz
    duration = t.size * dt
    n = max(1, int(round(duration * rate_hz)))
    ft = t[0] + np.arange(n) / rate_hz
    idx = np.clip(np.rint((ft - t[0]) / dt).astype(np.int64), 0, t.size - 1)
    return ft, idx


def _decisions(run: dict) -> list[dict]:
    perc = run["summary"].get("perception") or {}
    return [
        {
            "box": f"box_{d['box_id']}" if d.get("box_id") else None,
            "predicted_class": int(d["predicted_class"]),
            "true_class": int(d["true_class"]),
            "decided_at_s": float(d["decided_at_s"]),
        }
        for d in perc.get("decisions", [])
    ]


def trial_payload(run: dict, rate_hz: float) -> dict:
    """Copies of what a renderer needs from a run, at ``rate_hz`` on simulated time."""
    result = run["result"]
    ts = run["timeseries"]
    ft, idx = frame_indices(ts["time_s"], rate_hz)
    qpos = np.asarray(result.qpos)
    if qpos.shape[0] != len(ts["time_s"]):
        raise VideoError(
            f"the run's state has {qpos.shape[0]} samples but its time series {len(ts['time_s'])}"
        )
    series = {
        c: np.asarray(ts[c], dtype=np.float64)[idx].copy() for c in OVERLAY_COLUMNS if c in ts
    }
    s = run["summary"]
    spec = result.spec
    label = f"{s.get('protocol', '?')} / {s.get('condition', '?')}"
    if "payload_kg" in s:
        label += f" / {s['payload_kg']:g} kg"
    label += f"  seed {s.get('seed', 0)}"
    return {
        "model": model_bytes(result.model),
        "times_s": ft,
        "qpos": qpos[idx].copy(),
        "series": series,
        "decisions": _decisions(run),
        "label": label,
        "seed": int(getattr(spec, "seed", 0)),
        "exo": bool(getattr(spec, "exo", True)),
    }


def model_bytes(model) -> bytes:
    """The compiled model as MuJoCo's binary format (MJB): what the renderer loads, a plain
    data format (nothing in it is executed, unlike a pickle)."""
    import mujoco

    buf = np.zeros(mujoco.mj_sizeModel(model), dtype=np.uint8)
    mujoco.mj_saveModel(model, None, buf)
    return buf.tobytes()


def _spawned(fn, *args):
    """Run ``fn(*args)`` in a fresh spawned process (no GL state shared with the caller)."""
    with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()


def _check_size(size) -> tuple[int, int]:
    try:
        w, h = (int(size[0]), int(size[1]))
    except (TypeError, ValueError, IndexError) as exc:
        raise VideoError(f"video size must be (width, height) in pixels, got {size!r}") from exc
    if w < 64 or h < 48 or w > 1280 or h > 960 or w % 2 or h % 2:
        raise VideoError(
            f"video size {w}x{h} is not supported; use even sizes from 64x48 to 1280x960 "
            "(the scene's offscreen buffer)"
        )
    return w, h


def write_video(
    path: str | Path,
    run: dict,
    *,
    fps: float = 30,
    size: tuple[int, int] = (640, 480),
    inset: bool = True,
    detections: str = "auto",
    render_quality: str = "fast",
    encode_quality: float = 7.0,
) -> dict:
    """Render a trial to an h264 mp4 (in a spawned process; the run is only read).

    Args:
        path: the ``.mp4`` to write.
        run: what :func:`experiments.run_trial.run_trial` returned.
        fps: frame rate on simulated time (frames = duration x fps, rounded).
        size: ``(width, height)`` px, even, up to 1280x960.
        inset: show the hip camera inset (only scenes with the exoskeleton have one).
        detections: the inset's boxes: one of :data:`DETECTION_MODES`.
        render_quality: ``"fast"`` (default: no shadows or reflections, a coarser capsule
            tessellation) or ``"full"`` (the scene's
            own settings with shadows).
        encode_quality: imageio's ffmpeg quality, 0-10 (libx264, yuv420p).

    Returns:
        ``{"path", "frames", "fps", "size", "wall_s", "render_fps", "detections", "inset"}``.
    """
    if not (isinstance(fps, int | float) and math.isfinite(fps) and 1 <= fps <= 240):
        raise VideoError(f"video fps must lie in [1, 240], got {fps!r}")
    w, h = _check_size(size)
    if render_quality not in RENDER_QUALITIES:
        raise VideoError(
            f"unknown render quality {render_quality!r}; use {' or '.join(RENDER_QUALITIES)}"
        )
    if detections not in DETECTION_MODES:
        raise VideoError(
            f"unknown detections mode {detections!r}; use one of {', '.join(DETECTION_MODES)}"
        )
    payload = trial_payload(run, float(fps))
    payload.update(
        path=str(path),
        fps=float(fps),
        size=(w, h),
        inset=bool(inset),
        detections=detections,
        render_quality=render_quality,
        quality=float(encode_quality),
    )
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return _spawned(render_payload, payload)


# ---------------------------------------------------------------------------------------------
# The renderer side (runs in the spawned process)


def _load_model(payload: dict):
    """The renderer's own copy of the model (made cheaper to draw when ``render_quality`` is
    "fast": render-only settings, the copy never steps)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco  # (after MUJOCO_GL is set)

    model = mujoco.MjModel.from_binary_path("model.mjb", {"model.mjb": payload["model"]})
    if payload.get("render_quality", "fast") == "fast":
        # llvmpipe is vertex-bound on this scene: after the floor's render grid (coarse in
        # the scene itself, assets/scene/scene.xml) the capsules' tessellation dominates
        model.vis.quality.numslices = min(model.vis.quality.numslices, 12)
        model.vis.quality.numstacks = min(model.vis.quality.numstacks, 6)
    return model


def _shadows(payload: dict) -> bool:
    return payload.get("render_quality", "fast") == "full"


def decision_at(decisions: list[dict], t: float, class_in_force: int) -> dict | None:
    """The perception decision in force at ``t`` (the latest one taken, while a class is)."""
    if class_in_force < 0:
        return None
    past = [d for d in decisions if d["decided_at_s"] <= t + 1e-9]
    return past[-1] if past else None


def render_payload(payload: dict) -> dict:
    """Render and encode the video described by ``payload`` (see :func:`write_video`)."""
    t_start = time.perf_counter()
    model = _load_model(payload)
    import cv2
    import imageio.v2 as imageio
    import mujoco

    from exolift.perception.hipview import DetectorUnavailableError, HipView, set_state
    from exolift.perception.sensors import set_shadows

    w, h = payload["size"]
    fps = payload["fps"]
    times = payload["times_s"]
    series = payload["series"]
    n = len(times)
    has_hip = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "exo/hip_rgb") >= 0
    use_inset = payload["inset"] and has_hip
    data = mujoco.MjData(model)
    overlay = _Overlay(w, h, series, fps, payload["label"])
    det_every = max(1, int(round(fps / 10.0)))  # the pipeline's 10 Hz frame rate
    writer = imageio.get_writer(
        payload["path"],
        format="FFMPEG",
        mode="I",
        fps=fps,
        codec="libx264",
        quality=payload["quality"],
        pixelformat="yuv420p",
        macro_block_size=2,
        ffmpeg_log_level="error",
        output_params=["-preset", "veryfast"],
    )
    det: HipDetections | None = None
    mode = "none"
    t_render = 0.0
    import contextlib

    with contextlib.ExitStack() as stack:
        stack.callback(writer.close)
        main = stack.enter_context(mujoco.Renderer(model, height=h, width=w))
        hip = None
        if use_inset:
            try:
                view = HipView(
                    model,
                    detections="none" if payload["detections"] == "none" else payload["detections"],
                    seed=payload["seed"],
                    shadows=_shadows(payload),
                    rgb_size=_inset_size(w),
                )
            except DetectorUnavailableError as exc:
                raise VideoError(str(exc)) from exc.__cause__
            hip = stack.enter_context(view)
            mode = "none" if payload["detections"] == "none" else hip.mode
        t0 = time.perf_counter()
        inset_img = None
        for k in range(n):
            set_state(model, data, payload["qpos"][k])
            main.update_scene(data, camera="tracking")
            set_shadows(main, _shadows(payload))
            frame = main.render()
            if hip is None:
                inset_img = None
            elif k % det_every == 0 or inset_img is None:
                # the inset shows the hip camera as the pipeline gets it: a new frame at 10 Hz
                rgb = hip.rgb(data)
                if mode != "none":
                    det = hip.detect(data, rgb)
                cls = int(series.get("payload_class_est", np.full(n, -1))[k])
                dec = decision_at(payload["decisions"], float(times[k]), cls)
                inset_img = draw_inset(rgb, det if mode != "none" else None, dec)
            frame = overlay.draw(np.ascontiguousarray(frame), k, float(times[k]), inset_img)
            writer.append_data(frame)
        t_render = time.perf_counter() - t0
    del cv2
    return {
        "path": payload["path"],
        "frames": n,
        "fps": fps,
        "size": (w, h),
        "inset": bool(use_inset),
        "detections": mode,
        "render_s": t_render,
        "render_fps": n / t_render if t_render > 0 else float("inf"),
        "wall_s": time.perf_counter() - t_start,
    }


SELECTED_COLOR = (255, 230, 0)
SEEN_COLOR = (0, 200, 255)


def inset_annotations(
    det: HipDetections | None, decision: dict | None, *, threshold: float = CONFIDENCE_THRESHOLD
) -> list[tuple[tuple[int, int, int, int], tuple[int, int, int], int, str]]:
    """What the inset draws: ``(box, colour, thickness, label)`` per detection shown.

    Only detections at or above the pipeline's confidence ``threshold`` are shown (ground-truth
    boxes always); the decision in force is drawn once, on the selected detection when that
    is the decided box, else on the best-scoring detection of the decided box, with its class
    and the true class (or "abstained"); the selected box is labelled with its distance;
    every other box is a thin outline without a label, so labels never pile up.
    """
    if det is None:
        return []
    n = len(det.boxes)
    names = [det.names[i] if i < len(det.names) else None for i in range(n)]
    shown = [i for i in range(n) if det.source != "detector" or det.scores[i] >= threshold]
    dec_box = decision["box"] if decision else None
    decided = None
    if dec_box is not None:
        cands = [i for i in shown if names[i] == dec_box]
        if det.selected in cands:
            decided = det.selected
        elif cands:
            decided = max(cands, key=lambda i: det.scores[i])
    out = []
    for i in shown:
        box = tuple(int(round(v)) for v in det.boxes[i])
        if i == decided:
            if decision.get("abstained"):
                color, text = SELECTED_COLOR, "abstained"
            else:
                k = decision["predicted_class"]
                color = CLASS_COLORS[k]
                text = f"{CLASS_NAMES[k]} (true {CLASS_NAMES[decision['true_class']]})"
            out.append((box, color, 3, text))
        elif i == det.selected:
            text = f"selected {det.distance_m[i]:.1f} m" + (" TRIGGER" if det.trigger else "")
            out.append((box, SELECTED_COLOR, 2, text))
        else:
            out.append((box, SEEN_COLOR, 1, ""))
    return out


def draw_inset(rgb: np.ndarray, det: HipDetections | None, decision: dict | None) -> np.ndarray:
    """The hip frame with the boxes of :func:`inset_annotations` drawn on it."""
    import cv2

    img = np.ascontiguousarray(rgb).copy()
    font = cv2.FONT_HERSHEY_SIMPLEX
    for (x0, y0, x1, y1), color, thick, text in inset_annotations(det, decision):
        cv2.rectangle(img, (x0, y0), (x1, y1), color, thick)
        if text:
            ty = y0 - 4 if y0 > 14 else y1 + 12
            cv2.putText(img, text, (x0, ty), font, 0.38, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(img, text, (x0, ty), font, 0.38, color, 1, cv2.LINE_AA)
    return img


class _Overlay:
    """Text, torque bar, strip chart and the inset, drawn onto a rendered frame (RGB)."""

    def __init__(self, w: int, h: int, series: dict, fps: float, label: str) -> None:
        from exolift.sim.motion import PHASES

        self.w, self.h = w, h
        self.series = series
        self.fps = fps
        self.label = label
        self.phase_names = {v: k for k, v in PHASES.items()}
        n = len(next(iter(series.values()))) if series else 0
        nan = np.full(n, np.nan)
        self.tau_adj = series.get("tau_adj_nm", nan)
        self.tau_exo = series.get("exo_hip_torque_nm", nan)
        finite = np.concatenate(
            [
                self.tau_adj[np.isfinite(self.tau_adj)],
                self.tau_exo[np.isfinite(self.tau_exo)],
                [10.0],
            ]
        )
        self.tau_max = float(max(10.0, 5.0 * math.ceil(np.max(np.abs(finite)) / 5.0)))
        self.s = max(0.6, min(w / 640.0, h / 480.0))
        self.chart_h = int(80 * self.s)
        self.strip_n = max(2, int(STRIP_S * fps))

    def draw(self, frame: np.ndarray, k: int, t: float, inset: np.ndarray | None) -> np.ndarray:
        import cv2

        w, h, s = self.w, self.h, self.s
        font = cv2.FONT_HERSHEY_SIMPLEX
        # panels (darkened backgrounds)
        ch = self.chart_h
        y_chart = h - ch - int(6 * s)
        _shade(frame, 0, 0, int(300 * s), int(92 * s))
        _shade(frame, 0, y_chart, w, h)
        phase = int(self.series.get("lift_phase", np.zeros(k + 1))[k])
        cls = int(self.series.get("payload_class_est", np.full(k + 1, -1))[k])
        ta, te = self.tau_adj[k], self.tau_exo[k]
        fs = 0.5 * s
        lines = [
            (self.label, (230, 230, 230)),
            (
                f"t = {t:6.2f} s   phase: {self.phase_names.get(phase, '?')}",
                PHASE_COLORS.get(phase, (230, 230, 230)),
            ),
            (f"assist cmd {_fmt(ta)} Nm  delivered {_fmt(te)} Nm", (255, 255, 255)),
            (f"payload class: {CLASS_NAMES.get(cls, '?')}", CLASS_COLORS.get(cls, (200,) * 3)),
        ]
        for i, (text, color) in enumerate(lines):
            y = int((18 + 21 * i) * s)
            cv2.putText(frame, text, (int(8 * s), y), font, fs, color, 1, cv2.LINE_AA)
        # torque bar (delivered, with a tick at the commanded value)
        bx0, bx1 = w - int(34 * s), w - int(14 * s)
        by0, by1 = int(150 * s), y_chart - int(24 * s)
        if by1 - by0 > 20:
            _shade(frame, bx0 - int(6 * s), by0 - int(18 * s), bx1 + int(6 * s), by1 + int(18 * s))
            cv2.rectangle(frame, (bx0, by0), (bx1, by1), (200, 200, 200), 1)
            if np.isfinite(te):
                fy = by1 - int((by1 - by0) * min(1.0, max(0.0, te / self.tau_max)))
                cv2.rectangle(frame, (bx0 + 1, fy), (bx1 - 1, by1 - 1), (60, 200, 255), -1)
            if np.isfinite(ta):
                ay = by1 - int((by1 - by0) * min(1.0, max(0.0, ta / self.tau_max)))
                cv2.line(frame, (bx0 - 4, ay), (bx1 + 4, ay), (255, 255, 255), 2)
            cv2.putText(
                frame,
                f"{self.tau_max:g}",
                (bx0 - int(4 * s), by0 - int(5 * s)),
                font,
                0.35 * s,
                (220, 220, 220),
                1,
                cv2.LINE_AA,
            )
            cv2.putText(
                frame,
                "Nm",
                (bx0 - int(2 * s), by1 + int(13 * s)),
                font,
                0.35 * s,
                (220, 220, 220),
                1,
                cv2.LINE_AA,
            )
        # strip chart of the last seconds: phase band + torques
        x0c, x1c = int(40 * s), w - int(10 * s)
        y0c, y1c = y_chart + int(6 * s), h - int(14 * s)
        lo = max(0, k - self.strip_n + 1)
        xs = x1c - (k - np.arange(lo, k + 1)) * (x1c - x0c) / (self.strip_n - 1)
        if "lift_phase" in self.series:
            ph = self.series["lift_phase"][lo : k + 1].astype(int)
            for i in range(len(xs) - 1):
                c = PHASE_COLORS.get(int(ph[i]), (100, 100, 100))
                cv2.rectangle(frame, (int(xs[i]), y1c + 2), (int(xs[i + 1]) + 1, y1c + 6), c, -1)
        cv2.line(frame, (x0c, y1c), (x1c, y1c), (160, 160, 160), 1)
        cv2.putText(
            frame,
            f"{self.tau_max:g}",
            (int(6 * s), y0c + int(8 * s)),
            font,
            0.35 * s,
            (200, 200, 200),
            1,
            cv2.LINE_AA,
        )
        cv2.putText(
            frame, "0 Nm", (int(4 * s), y1c), font, 0.35 * s, (200, 200, 200), 1, cv2.LINE_AA
        )
        for arr, color in ((self.tau_adj, (255, 255, 255)), (self.tau_exo, (60, 200, 255))):
            v = arr[lo : k + 1]
            ok = np.isfinite(v)
            if ok.sum() < 2:
                continue
            ys = y1c - np.clip(v / self.tau_max, 0, 1) * (y1c - y0c)
            pts = np.stack([xs[ok], ys[ok]], 1).astype(np.int32)
            cv2.polylines(frame, [pts], False, color, 1, cv2.LINE_AA)
        cv2.putText(
            frame,
            "cmd",
            (x0c + 4, y0c + int(10 * s)),
            font,
            0.35 * s,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
        cv2.putText(
            frame,
            "delivered",
            (x0c + int(34 * s), y0c + int(10 * s)),
            font,
            0.35 * s,
            (60, 200, 255),
            1,
            cv2.LINE_AA,
        )
        # inset, top right
        if inset is not None:
            iw, ih = _inset_size(w)
            small = inset
            if inset.shape[:2] != (ih, iw):
                small = cv2.resize(inset, (iw, ih), interpolation=cv2.INTER_AREA)
            xi, yi = w - iw - int(8 * s), int(8 * s)
            frame[yi : yi + ih, xi : xi + iw] = small
            cv2.rectangle(frame, (xi - 1, yi - 1), (xi + iw, yi + ih), (230, 230, 230), 1)
            _shade(frame, xi, yi + ih + 1, xi + int(80 * s), yi + ih + int(16 * s))
            cv2.putText(
                frame,
                "hip camera",
                (xi + 3, yi + ih + int(12 * s)),
                font,
                0.38 * s,
                (255, 255, 255),
                1,
                cv2.LINE_AA,
            )
        return frame


def _inset_size(w: int) -> tuple[int, int]:
    """Inset (width, height) on a frame ``w`` wide: 36 % of it, the hip camera's 16:9."""
    iw = max(16, int(w * 0.36) // 2 * 2)
    return iw, max(9, int(round(iw * 9 / 16)))


def _fmt(v: float) -> str:
    return f"{v:5.1f}" if np.isfinite(v) else "  -- "


def _shade(frame: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> None:
    roi = frame[max(0, y0) : y1, max(0, x0) : x1]
    roi[:] = (roi.astype(np.uint16) * 2 // 5).astype(np.uint8)
