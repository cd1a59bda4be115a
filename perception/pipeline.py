"""The in-loop perception pipeline: what the adaptive controller is told about the payload.

Call ``update(t_s, data, target_box=..., box_released=...)`` at every control tick; it returns
the payload class in force (-1 none, 0 light, 1 medium, 2 heavy). Three sources share the
timing model of :class:`_Perception`:

* :class:`VisionPipeline`: renders the hip RGB + ToF frames at ``rate_hz`` of simulated time,
  detects boxes, selects the one about to be picked up (:mod:`perception.selection`), and when
  it is nearer than 2 m latches (the pipeline blocks, no more frames), crops the box from a 2x
  resolution render and classifies it.
* :class:`OraclePerception`: the true class of ``target_box``, decided on the first frame at
  which the target is nearer than 2 m to the hip camera (along its view axis).
* :class:`ConfusionPerception`: as the oracle, but the class is drawn from the row of a 3x3
  confusion matrix for the true class (to isolate perception from control).

Timing: frames are taken at ``t0 + k / rate_hz`` (t0 = the first update; a frame is processed
at the first tick at or after its time). A frame is lost with probability ``dropout_prob``
(radio interference; a lost frame cannot trigger). A decision taken at frame time t_f reaches
the controller at ``t_f + max(0, latency_s + N(0, jitter_s))``: :meth:`update` returns the new
class from the first tick at or after that time. Release: a tick with ``box_released=True``
(the box was put down) ends the latch and sets the class back to -1; the pipeline re-arms after
a frame in which no box is nearer than the trigger distance, so the box just put down is not
taken again at once. Jitter and dropouts are drawn from a generator seeded with ``seed``.
"""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np

from exolift.errors import ExoliftError
from exolift.perception.crops import crop_square
from exolift.perception.hipview import match_detections, scene_boxes
from exolift.perception.models import default_weights_dir, load_models
from exolift.perception.selection import CONFIDENCE_THRESHOLD, LATCH_DISTANCE_M, select
from exolift.perception.sensors import DEFAULT_RGB_SIZE, RGB_CAMERA, HipSensors, ToFModel
from exolift.sim.boxes import payload_class

__all__ = [
    "ConfusionPerception",
    "OraclePerception",
    "PerceptionError",
    "VisionPipeline",
    "default_weights_dir",
    "scene_boxes",
]

_EPS_T = 1e-9


class PerceptionError(ExoliftError):
    """Bad pipeline settings, missing weights, or a call outside the ``with`` block."""


#: Frame health: a camera / ToF that delivered no frame for this long is stale; a link whose
#: last message is this old is lost; a ToF depth jump beyond this per frame is noise.
STALE_FRAMES_S = 0.25
LINK_TIMEOUT_S = 0.25
TOF_JUMP_M = 0.5


class _Perception:
    """Rate, latency, jitter, dropouts, latching and the decision log (shared by all modes)."""

    #: faults injected (controllers.faults.FaultInjector) on ``camera``, ``tof`` and
    #: ``perception_link``; None (the default) leaves the pipeline exactly as without faults
    injector = None

    def __init__(
        self,
        model: mujoco.MjModel,
        *,
        rate_hz: float = 10.0,
        latency_s: float = 0.1,
        jitter_s: float = 0.0,
        dropout_prob: float = 0.0,
        seed: int | None = 0,
        latch_distance_m: float = LATCH_DISTANCE_M,
    ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise PerceptionError(f"rate_hz must be > 0, got {rate_hz}")
        if not (math.isfinite(latency_s) and latency_s >= 0):
            raise PerceptionError(f"latency_s must be >= 0, got {latency_s}")
        if not (math.isfinite(jitter_s) and jitter_s >= 0):
            raise PerceptionError(f"jitter_s must be >= 0, got {jitter_s}")
        if not 0.0 <= dropout_prob < 1.0:
            raise PerceptionError(f"dropout_prob must lie in [0, 1), got {dropout_prob}")
        self.model = model
        self.rate_hz = float(rate_hz)
        self.latency_s = float(latency_s)
        self.jitter_s = float(jitter_s)
        self.dropout_prob = float(dropout_prob)
        self.latch_distance_m = float(latch_distance_m)
        self.rng = np.random.default_rng(seed)
        self.boxes = scene_boxes(model)
        self.true_classes = {
            name: payload_class(float(model.body_subtreemass[b])) for name, b in self.boxes.items()
        }
        self.decisions: list[dict] = []
        self.frames_processed = 0
        self.frames_dropped = 0
        self.last_frame: dict | None = None
        self._t0: float | None = None
        self._k = 0
        self._latched = False
        self._armed = True
        self._pending: dict | None = None
        self._class = -1
        self._open = False

    # context management (subclasses open their resources)
    def __enter__(self):
        self._open = True
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._open = False

    @property
    def payload_class_in_force(self) -> int:
        """The class the controller currently uses (-1: none)."""
        return self._class

    @property
    def latched(self) -> bool:
        return self._latched

    def update(
        self, t_s: float, data: mujoco.MjData, *, target_box: str | None, box_released: bool
    ) -> int:
        """Advance to simulated time ``t_s`` (one control tick).

        Args:
            t_s: simulated time, s (non-decreasing between calls).
            data: the current state (used to render the frames).
            target_box: body name (``box_<name>``) of the box the person is going to lift, if
                known (records, oracle and confusion modes); ``None`` otherwise.
            box_released: the box has been put down: end the latch.

        Returns:
            The payload class in force: -1 none, 0 light, 1 medium, 2 heavy.
        """
        if not self._open:
            name = type(self).__name__
            raise PerceptionError(f"{name} is not open; use it in a `with {name}(...)` block")
        if target_box is not None and target_box not in self.boxes:
            known = ", ".join(self.boxes) or "none"
            raise PerceptionError(f"unknown target box {target_box!r}; the scene has {known}")
        if box_released and (self._latched or self._pending is not None or self._class >= 0):
            self._latched = False
            self._pending = None
            self._class = -1
            self._armed = False
        if self._t0 is None:
            self._t0 = float(t_s)
            self._init_health(t_s)
        if self._pending is not None and t_s + _EPS_T >= self._pending["decided_at_s"]:
            self._class = int(self._pending["predicted_class"])
            self.decisions.append(self._pending)
            self._pending = None
        next_frame = self._t0 + self._k / self.rate_hz
        if t_s + _EPS_T >= next_frame:
            # the frame slots that passed since the last tick: take one frame now
            self._k = int(math.floor((t_s - self._t0) * self.rate_hz + _EPS_T)) + 1
            ok = True if self.injector is None else self._frame_health(t_s, data)
            if ok and not self._latched:
                self._frame(t_s, data, target_box)
        # a zero-latency decision arrives on the tick it was taken
        if self._pending is not None and t_s + _EPS_T >= self._pending["decided_at_s"]:
            self._class = int(self._pending["predicted_class"])
            self.decisions.append(self._pending)
            self._pending = None
        if self.injector is not None:
            return self._link(t_s)
        return self._class

    # -- faults and their monitors (only with an injector) ----------------------------------
    def _init_health(self, t_s: float) -> None:
        self.camera_stamp_s = self.tof_stamp_s = self.link_stamp_s = float(t_s)
        self.problems: set[str] = set()
        self._tof_prev: tuple | None = None
        self._sent: list[tuple[float, int]] = []
        self._delivered = -1

    def _frame_health(self, t_s: float, data) -> bool:
        """Check the camera and ToF frames of this slot; False: the frame is unusable."""
        inj = self.injector
        cam = inj.active("camera", t_s)
        tof = inj.active("tof", t_s)
        probs = set()
        if cam is None or cam.kind != "dropout":
            self.camera_stamp_s = t_s
        if cam is not None and cam.kind == "blackout":
            probs.add("camera_blank")  # a frame with no contrast at all
        if tof is None or tof.kind != "dropout":
            self.tof_stamp_s = t_s
        if tof is not None and tof.kind == "blackout":
            probs.add("tof_invalid")  # every pixel without a return
        if self.boxes:
            depths = {b: self._camera_depth(data, b) for b in self.boxes}
            near = min(depths, key=depths.get)
            d = depths[near]
            if tof is not None and tof.kind == "noise":
                d += float(inj.rng.normal(0.0, abs(tof.value)))
            prev, self._tof_prev = self._tof_prev, (near, d)
            if prev is not None and prev[0] == near and abs(d - prev[1]) > TOF_JUMP_M:
                probs.add("tof_noise")
        if t_s - self.camera_stamp_s > STALE_FRAMES_S:
            probs.add("camera_stale")
        if t_s - self.tof_stamp_s > STALE_FRAMES_S:
            probs.add("tof_stale")
        self.problems = probs
        return not probs and (cam is None and tof is None)

    def _link(self, t_s: float) -> int:
        """The class as the controller receives it over the (possibly faulty) link."""
        f = self.injector.active("perception_link", t_s)
        self._sent.append((t_s, self._class))
        if f is None:
            self._sent = self._sent[-1:]
            self.link_stamp_s, self._delivered = t_s, self._class
        elif f.kind == "latency_spike":
            late = t_s - (f.value if f.value > 0 else 0.5)
            arrived = [m for m in self._sent if m[0] <= late + _EPS_T]
            if arrived:
                self.link_stamp_s, self._delivered = arrived[-1]
        return self._delivered

    def health(self, t_s: float) -> set[str]:
        """The perception monitors that fire at ``t_s`` (empty without an injector)."""
        if self.injector is None or self._t0 is None:
            return set()
        out = set(self.problems)
        if t_s - self.link_stamp_s > LINK_TIMEOUT_S:
            out.add("perception_link_loss")
        return out

    def _frame(self, t_s: float, data: mujoco.MjData, target_box: str | None) -> None:
        if self.dropout_prob and self.rng.random() < self.dropout_prob:
            self.frames_dropped += 1
            return
        self.frames_processed += 1
        result = self._process(t_s, data, target_box)
        if result is None:
            self._armed = True
            return
        if not self._armed:
            return
        seen_box, predicted, extra = result
        delay = self.latency_s + (self.rng.normal(0.0, self.jitter_s) if self.jitter_s else 0.0)
        box_id = target_box if target_box is not None else seen_box
        self._latched = True
        self._pending = {
            "box_id": box_id,
            "true_class": self.true_classes.get(box_id, -1) if box_id else -1,
            "predicted_class": int(predicted),
            "decided_at_s": float(t_s + max(0.0, delay)),
            "frame_t_s": float(t_s),
            "seen_box": seen_box,
            "target_box": target_box,
            "selection_correct": None if target_box is None else seen_box == target_box,
            **extra,
        }

    def _process(self, t_s, data, target_box):  # pragma: no cover - abstract
        """Return ``None`` (no trigger) or ``(seen_box, predicted_class, extra)``."""
        raise NotImplementedError

    # truth helpers
    def _camera_depth(self, data: mujoco.MjData, box: str) -> float:
        cam = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, RGB_CAMERA)
        if cam < 0:
            raise PerceptionError(
                f"camera {RGB_CAMERA!r} missing; build the scene with the exoskeleton"
            )
        rel = data.xpos[self.boxes[box]] - data.cam_xpos[cam]
        return float(-(data.cam_xmat[cam].reshape(3, 3).T @ rel)[2])


class OraclePerception(_Perception):
    """The true class of ``target_box``, with the same rate, trigger, latency and dropouts."""

    def _process(self, t_s, data, target_box):
        if target_box is None:
            return None
        if self._camera_depth(data, target_box) >= self.latch_distance_m:
            return None
        return target_box, self.true_classes[target_box], {"mode": "oracle"}


class ConfusionPerception(_Perception):
    """As the oracle, but the class is drawn from ``matrix[true_class]`` (rows sum to 1)."""

    def __init__(self, model: mujoco.MjModel, matrix, *, seed: int | None = 0, **kw) -> None:
        super().__init__(model, seed=seed, **kw)
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (3, 3) or (m < 0).any() or not np.allclose(m.sum(1), 1.0, atol=1e-6):
            raise PerceptionError(
                "the confusion matrix must be 3x3, non-negative, each row (true class) summing to 1"
            )
        self.matrix = m / m.sum(1, keepdims=True)

    def _process(self, t_s, data, target_box):
        if target_box is None:
            return None
        if self._camera_depth(data, target_box) >= self.latch_distance_m:
            return None
        true = self.true_classes[target_box]
        return target_box, int(self.rng.choice(3, p=self.matrix[true])), {"mode": "confusion"}


class VisionPipeline(_Perception):
    """Rendered hip camera + ToF -> detector -> selection -> latch -> crop -> classifier.

    Args:
        model: the trial's compiled scene (with the exoskeleton's hip cameras).
        rate_hz, latency_s, jitter_s, dropout_prob, seed: the timing model (module docstring).
        weights: folder of trained weights (default: the shipped ``assets/perception``).
        rgb_size: RGB resolution for detection, px.
        head: payload classifier head, ``"cnn"`` (default: the better one on the validation
            split in metrics.json) or ``"attention"`` (the paper's better one).
        threshold: detector confidence threshold.
        tof: the ToF model (noise seeded from ``seed``).

    Attributes:
        last_frame: after each processed frame, ``{"t_s", "rgb", "depth_m", "boxes", "scores",
            "selected", "trigger", "predicted_class", "probabilities"}`` for a video overlay.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        *,
        rate_hz: float = 10.0,
        latency_s: float = 0.1,
        jitter_s: float = 0.0,
        dropout_prob: float = 0.0,
        seed: int | None = 0,
        weights: str | Path | None = None,
        rgb_size: tuple[int, int] = DEFAULT_RGB_SIZE,
        head: str = "cnn",
        threshold: float = CONFIDENCE_THRESHOLD,
        tof: ToFModel | None = None,
        crop_scale: int = 2,
    ) -> None:
        super().__init__(
            model,
            rate_hz=rate_hz,
            latency_s=latency_s,
            jitter_s=jitter_s,
            dropout_prob=dropout_prob,
            seed=seed,
        )
        self.detector, self.classifier = load_models(weights, head=head)
        self.head = head
        self.threshold = float(threshold)
        self.crop_scale = int(crop_scale)
        self.sensors = HipSensors(
            model, rgb_size=rgb_size, seed=None if seed is None else int(seed) + 1, tof=tof
        )

    def __enter__(self) -> VisionPipeline:
        self.sensors.__enter__()
        return super().__enter__()

    def close(self) -> None:
        self.sensors.close()
        super().close()

    def _process(self, t_s, data, target_box):
        from exolift.perception.classifier import geom_features

        rgb, depth = self.sensors.read(data)
        boxes, scores = self.detector(rgb)
        dist = self.sensors.box_depths_m(depth, boxes)
        f = self.sensors.rgb_focal_px
        sel = select(
            boxes,
            scores,
            dist,
            image_width=rgb.shape[1],
            focal_px=f,
            threshold=self.threshold,
            latch_distance_m=self.latch_distance_m,
        )
        self.last_frame = {
            "t_s": float(t_s),
            "rgb": rgb,
            "depth_m": depth,
            "boxes": boxes,
            "scores": scores,
            "selected": sel.index,
            "trigger": sel.trigger,
            "predicted_class": -1,
            "probabilities": None,
        }
        if not sel.trigger or not self._armed:
            return None if not sel.trigger else (None, -1, {})
        box = boxes[sel.index]
        d = float(dist[sel.index])
        w, h = self.sensors.rgb_size
        hi = self.sensors.render_rgb(data, (w * self.crop_scale, h * self.crop_scale))
        crop = crop_square(hi, box * self.crop_scale, 128)
        geom = geom_features([d * (box[2] - box[0]) / f], [d * (box[3] - box[1]) / f], [d])
        prob = self.classifier.predict(crop[None], geom)[0]
        pred = int(np.argmax(prob))
        self.last_frame.update(predicted_class=pred, probabilities=prob, crop=crop)
        seen = self._match(data, box)
        return (
            seen,
            pred,
            {
                "mode": "vision",
                "distance_m": d,
                "probabilities": prob.tolist(),
                "score": float(scores[sel.index]),
            },
        )

    def _match(self, data: mujoco.MjData, box: np.ndarray) -> str | None:
        """The scene box whose centre projects into the detection (nearest to its centre)."""
        return match_detections(self.sensors, data, self.boxes, np.asarray(box)[None])[0]
