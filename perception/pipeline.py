"""The in-loop perception pipeline: what the adaptive controller is told about the payload.

Call ``update(t_s, data, target_box=..., box_released=...)`` at every control tick; it returns
the payload class in force (-1 none, 0 light, 1 medium, 2 heavy). Three sources share the
timing model of :class:`_Perception`:

* :class:`VisionPipeline`: renders the hip RGB + ToF frames at ``rate_hz`` of simulated time,
  detects boxes, selects the one about to be picked up (:mod:`perception.selection`), follows
  it, averages its calibrated class probabilities from 2.5 m on, and latches on a sustained
  approach nearer than 2 m (not cut by the border); the decision is the averaged class or an
  abstention. It then keeps watching for a change of box until 1.5 m (``selection="paper"``:
  the paper's one-frame rule, the pipeline blocks after the latch).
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
import time
from pathlib import Path

import mujoco
import numpy as np

from exolift.errors import ExoliftError
from exolift.perception.crops import crop_square
from exolift.perception.hipview import match_detections, scene_boxes
from exolift.perception.models import DETECTOR_WEIGHTS, default_weights_dir, load_models
from exolift.perception.selection import CONFIDENCE_THRESHOLD, LATCH_DISTANCE_M, select
from exolift.perception.sensors import DEFAULT_RGB_SIZE, RGB_CAMERA, HipSensors, ToFModel
from exolift.sim.boxes import payload_class

__all__ = [
    "CLASSIFIER_HEADS",
    "DEFAULT_HEAD",
    "SPEEDUPS",
    "DETECTOR_HEADS",
    "ConfusionPerception",
    "OraclePerception",
    "PerceptionError",
    "VisionPipeline",
    "default_weights_dir",
    "scene_boxes",
]

_EPS_T = 1e-9

#: returned by ``_process``: a trigger, but no new decision (neither re-arm nor decide)
HOLD = ("hold",)

COUNTING_HEAD = "counting"
#: Payload classifier heads of :class:`VisionPipeline`: the paper's two (``classifier_<head>.pt``,
#: temperature from ``calibration.json``) and the item-density counting model
#: (:mod:`perception.counting`, ``counting_density.pt``; its class probabilities come from
#: N(mass, sd), sd fitted on the validation residuals (``counting.json``), already calibrated:
#: temperature 1).
CLASSIFIER_HEADS = ("cnn", "attention", COUNTING_HEAD)
#: The default head: the counting model. In closed-loop validation trials (vision, three
#: rounds, the default scene's boxes) on subjects and seeds not used in development (cohort
#: seed 23 subjects 4 and 8, cohort seed 29 subject 2; trial seeds 31-33) it was right (the
#: lifted box, the right class before onset) in 26 of 27 lifts, the cnn head in 13 of 27
#: (docs/perception.md, "Choosing the heads in the loop"); the paper's two heads stay as
#: baselines.
DEFAULT_HEAD = COUNTING_HEAD
#: Detector heads of :class:`VisionPipeline` -> weights file: the shipped one and the one
#: retrained on domain-randomised frames (docs/perception.md, "Detector head retrained ...").
DETECTOR_HEADS = {"shipped": DETECTOR_WEIGHTS, "dr": "detector_head_dr.pt"}

#: The per-frame savings of :class:`VisionPipeline` (issue 15 item 5), all on by default; each
#: leaves every decision (class, time, box) as without it (``tests/test_perception_speed.py``
#: runs both paths on recorded trial states and random poses):
#:
#: * ``hide_tendons``: the muscle tendons (model lines no camera sees) are not drawn in the hip
#:   renders;
#: * ``frustum_skip``: a frame whose RGB camera frustum contains no box's bounding sphere is
#:   neither rendered nor detected (it holds no box pixel; the detector is taken to find
#:   nothing there, checked on the recorded states and random poses);
#: * ``lazy_depth``: the ToF frame is rendered only when a detection reaches the confidence
#:   threshold (the only ones whose depth the selection uses), its noise drawn every frame
#:   as before, so that the noise of later frames is unchanged; depths only for those;
#: * ``compiled_detector``: the detector traced and frozen (batch norms folded,
#:   :class:`perception.detector.CompiledDetector`).
SPEEDUPS = ("hide_tendons", "frustum_skip", "lazy_depth", "compiled_detector")

#: Margin added to the boxes' bounding spheres in the frustum test, m (rounding of the
#: rasteriser; the spheres already enclose every geom of a box and its contents).
FRUSTUM_MARGIN_M = 0.01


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
    #: keep taking frames after a latch (the vision pipeline watches for a change of box)
    watch_after_latch = False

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
        #: wall-clock seconds of each processed frame (render, detect, select, classify and
        #: decide; not deterministic, so kept out of the summary: ``exolift bench`` reads it)
        self.frame_wall_s: list[float] = []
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
            self._on_release()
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
            if ok and (not self._latched or self.watch_after_latch):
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
        wall0 = time.perf_counter()
        result = self._process(t_s, data, target_box)
        self.frame_wall_s.append(time.perf_counter() - wall0)
        if result is None:
            self._armed = True
            return
        if not self._armed or result is HOLD:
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
            "abstained": False,
            **extra,
        }

    def _on_release(self) -> None:
        """The box was put down (subclasses forget what they tracked)."""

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


#: The vision pipeline's follow-the-target rules (issue 13); ``selection="paper"`` turns them off.
CLASSIFY_FROM_M = 2.5
"""Class probabilities are averaged over the frames from this distance to the latch."""
APPROACH_FRAMES = 3
"""Latch only on a sustained approach: the tracked box's depth fell over the last 3 frames
(0.3 s at 10 Hz) ..."""
APPROACH_MIN_M = 0.05
"""... by at least 5 cm in all (three 1.57 cm ToF steps; walking covers ~0.3 m in 0.3 s) and
by no more than ``APPROACH_STEP_NOISE_M`` upwards in any one frame."""
APPROACH_STEP_NOISE_M = 0.03
FINAL_DEPTH_M = 1.5
"""Once the latched box is nearer than this, the decision is final (no re-decision until the
box is put down): the subject is at it. Another box selected after the latch may still be
decided on (at any depth, once it is latched itself: nearer than 2 m, uncut, on a sustained
approach). The rule used to look at whichever box was selected, so a target the detector
found late (tracked from 1.76 m on) was under 1.5 m before its approach counted as sustained,
and the decision on the neighbour latched while the target was missed stood: 6 of 54 lifts
of a validation campaign (docs/perception.md)."""
TRACK_IOU = 0.2
"""A detection continues the track when its IoU with the track's last box is at least this."""
TRACK_MISSES = 3
"""Frames without the tracked box before the track is dropped."""
REFIND_BEARING_DEG = 15.0
"""A track started after the latch is the latched box found again (no re-decision) when its
heading in the world differs from the latched box's last one by at most this, and its depth
fits (``REFIND_SPEED_M_S``). Between what separates boxes and what one box drifts: the
validation row's boxes stand 0.8 m apart, so from the 2 m latch range a neighbour lies ~22
deg off (~33 deg in the recorded trial of tests/test_perception_speed.py); the latched box
itself, lost at 1.68 m and found again at 1.25 m 0.5 s later in that trial (its detection
then covering the box's near part), had moved 9.2 deg. The heading is the camera's yaw plus
the detection centre's bearing in the image: the yaw stands in for the one a gyro on the
camera integrates (a MEMS gyro drifts degrees per minute; a re-find bridges under a second)."""
REFIND_SPEED_M_S = 2.0
"""... depth at most ``REFIND_DEPTH_TOL_M`` beyond the latched box's last one and at most this
speed (above brisk walking, ~1.5 m/s) times the time since, plus the tolerance, nearer."""
REFIND_DEPTH_TOL_M = 0.15


def _iou(a, b) -> float:
    x0, y0 = max(a[0], b[0]), max(a[1], b[1])
    x1, y1 = min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    ua = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / ua if ua > 0 else 0.0


def sustained_approach(
    depths,
    frames: int = APPROACH_FRAMES,
    min_drop_m: float = APPROACH_MIN_M,
    step_noise_m: float = APPROACH_STEP_NOISE_M,
) -> bool:
    """Did the depth fall over the last ``frames`` frames (by >= ``min_drop_m`` in all, and
    never rising by more than ``step_noise_m`` from one frame to the next)?"""
    if len(depths) < frames + 1:
        return False
    d = np.asarray(depths[-(frames + 1) :], dtype=np.float64)
    return bool(d[0] - d[-1] >= min_drop_m and np.all(np.diff(d) <= step_noise_m))


class VisionPipeline(_Perception):
    """Rendered hip camera + ToF -> detector -> selection -> latch -> crop -> classifier.

    Per frame: detect; each detection's depth is the occluder-robust, size-consistent median
    (:meth:`HipSensors.robust_box_depths_m`; no size-consistent depth: rejected); select
    (:func:`perception.selection.select`, boxes cut by the border do not trigger); follow the
    selected box from frame to frame (IoU track). From ``CLASSIFY_FROM_M`` (2.5 m) on, every
    frame of the tracked, uncut box is classified (calibrated probabilities, temperature from
    ``calibration.json``) and the probabilities are averaged. The latch needs the tracked box
    nearer than 2 m, not cut, on a sustained approach (:func:`sustained_approach`). The
    decision is the averaged class, or an **abstention** (``predicted_class`` -1, no class
    sent, the controller keeps its fallback) when its probability is below
    ``abstain_threshold``, or when the box's shell is opaque: the opacity gate
    (:class:`perception.opacity.OpacityGate`) gives each classified frame a P(opaque), and a
    mean over the track's frames at or above its threshold abstains (an opaque shell shows
    nothing of the contents: any class would be a guess; ``abstain_reason`` says which rule
    abstained). After the latch the pipeline keeps watching: if another box is then
    latched (the selection changed) before the latched one was nearer than ``FINAL_DEPTH_M``,
    it decides again on that box. A track that starts at the latched box's heading and at a
    depth one could have walked to (``REFIND_BEARING_DEG``) is that box found again, after
    the detector lost it: it stays latched, no new decision.

    Args:
        model: the trial's compiled scene (with the exoskeleton's hip cameras).
        rate_hz, latency_s, jitter_s, dropout_prob, seed: the timing model (module docstring).
        weights: folder of trained weights (default: the shipped ``assets/perception``).
        rgb_size: RGB resolution for detection, px.
        head: payload classifier head, ``"counting"`` (:data:`DEFAULT_HEAD`: the item-density
            model, :class:`perception.counting.CountingModel`: same crop and geometry, its
            probabilities already calibrated, temperature 1; the abstain rule is unchanged),
            ``"cnn"`` (the better paper head on the validation split in metrics.json) or
            ``"attention"`` (the paper's better one).
        detector: detector head, ``"shipped"`` (default, ``detector_head.pt``) or ``"dr"``
            (retrained on domain-randomised frames, ``detector_head_dr.pt``).
        threshold: detector confidence threshold.
        tof: the ToF model (noise seeded from ``seed``).
        selection: ``"robust"`` (default, the rules above) or ``"paper"`` (the paper's: median
            depth, latch on the first frame nearer than 2 m, one frame classified,
            uncalibrated, no abstention, no re-decision; the pipeline before issue 13).
        abstain_threshold: top calibrated probability below which the decision abstains
            (``robust`` only; 0 never abstains).
        temperature: softmax temperature (default: the fitted one in ``calibration.json``, 1
            where none fits the classifier file; not accepted with ``head="counting"``).
        speedups: the per-frame savings in use (:data:`SPEEDUPS`; default all, ``()`` the
            pipeline as before issue 15; the decisions are the same).
        opacity_gate: abstain on boxes the gate calls opaque (``robust`` only; default on;
            the weights folder must hold ``opacity_gate.pt``).

    Attributes:
        last_frame: after each processed frame, ``{"t_s", "rgb", "depth_m", "boxes", "scores",
            "selected", "trigger", "predicted_class", "probabilities", "skipped"}`` for a
            video overlay; ``rgb`` is None on a frame skipped by ``frustum_skip``
            (``skipped`` True), ``depth_m`` None where ``lazy_depth`` rendered no depth.
        frames_skipped: frames not rendered by ``frustum_skip``; frames_depth: frames whose
            ToF frame was rendered.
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
        head: str = DEFAULT_HEAD,
        detector: str = "shipped",
        threshold: float = CONFIDENCE_THRESHOLD,
        tof: ToFModel | None = None,
        crop_scale: int = 2,
        selection: str = "robust",
        abstain_threshold: float | None = None,
        temperature: float | None = None,
        speedups: tuple[str, ...] | None = None,
        opacity_gate: bool = True,
    ) -> None:
        speedups = SPEEDUPS if speedups is None else tuple(speedups)
        unknown = [x for x in speedups if x not in SPEEDUPS]
        if unknown:
            raise PerceptionError(
                f"speedups = {unknown[0]!r} is not a speed-up of the pipeline; use any of "
                f"{', '.join(SPEEDUPS)} (or () for none)"
            )
        super().__init__(
            model,
            rate_hz=rate_hz,
            latency_s=latency_s,
            jitter_s=jitter_s,
            dropout_prob=dropout_prob,
            seed=seed,
        )
        from exolift.perception.calibration import ABSTAIN_THRESHOLD, load_temperature

        if selection not in ("robust", "paper"):
            raise PerceptionError(f"selection must be 'robust' or 'paper', got {selection!r}")
        if head not in CLASSIFIER_HEADS:
            raise PerceptionError(
                f"head = {head!r} is not a classifier head; use one of "
                f"{', '.join(CLASSIFIER_HEADS)}"
            )
        if detector not in DETECTOR_HEADS:
            raise PerceptionError(
                f"detector = {detector!r} is not a detector head; use one of "
                f"{', '.join(DETECTOR_HEADS)}"
            )
        counting = head == COUNTING_HEAD
        if counting and temperature is not None:
            raise PerceptionError(
                f"temperature = {temperature!r} does not apply to head 'counting' (its "
                "probabilities are calibrated already); leave temperature unset"
            )
        folder = Path(weights) if weights is not None else default_weights_dir()
        self.counter = None
        self._mass_kg = math.nan
        if counting or detector != "shipped":
            self.detector = _load_detector(folder, DETECTOR_HEADS[detector])
            if counting:
                from exolift.perception.counting import CountingModel

                self.counter, self.classifier = CountingModel(folder), None
            else:
                self.classifier = _load_classifier(folder, head)
        else:  # a paper head with the shipped detector: exactly as before the head choice
            self.detector, self.classifier = load_models(folder, head=head)
        self.head = head
        self.detector_head = detector
        self.selection = selection
        self.robust = selection == "robust"
        self.watch_after_latch = self.robust
        if counting:
            temperature, self.calibrated = 1.0, True
        elif temperature is None:
            temperature, self.calibrated = load_temperature(folder, head)
        else:
            self.calibrated = True
        if not (math.isfinite(temperature) and temperature > 0):
            raise PerceptionError(f"temperature must be > 0, got {temperature}")
        self.temperature = float(temperature) if self.robust else 1.0
        thr = ABSTAIN_THRESHOLD if abstain_threshold is None else float(abstain_threshold)
        if not 0.0 <= thr <= 1.0:
            raise PerceptionError(f"abstain_threshold must lie in [0, 1], got {thr}")
        self.abstain_threshold = thr if self.robust else 0.0
        self.gate = None
        if opacity_gate and self.robust:
            from exolift.perception.opacity import OPACITY_WEIGHTS, OpacityGate

            if not (folder / OPACITY_WEIGHTS).is_file():
                raise PerceptionError(
                    f"opacity_gate: {folder} has no {OPACITY_WEIGHTS}; copy the shipped one "
                    "into it (assets/perception) or set [perception] opacity_gate = false"
                )
            shared = self.counter.backbone if self.counter is not None else None
            self.gate = OpacityGate(folder, backbone=shared)
        self._p_opaque = math.nan
        self.threshold = float(threshold)
        self.crop_scale = int(crop_scale)
        self.speedups = frozenset(speedups)
        self.frames_skipped = 0
        self.frames_depth = 0
        #: new tracks taken as the latched box found again (``REFIND_BEARING_DEG``)
        self.refinds = 0
        #: per processed frame, aligned with ``frame_wall_s``: "skipped" (frustum test only),
        #: "rendered" (RGB + detection, depth if a detection reached the threshold) or
        #: "classified" (also the crop's 2x render and the classifier)
        self.frame_kinds: list[str] = []
        self._compiled: tuple | None = None
        self.sensors = HipSensors(
            model,
            rgb_size=rgb_size,
            seed=None if seed is None else int(seed) + 1,
            tof=tof,
            hide_tendons="hide_tendons" in self.speedups,
        )
        self._frustum_setup()
        from exolift.perception.selection import box_size_limits_m

        self.size_limits_m = box_size_limits_m()
        self._on_release()

    def __enter__(self) -> VisionPipeline:
        self.sensors.__enter__()
        return super().__enter__()

    def close(self) -> None:
        self.sensors.close()
        super().close()

    def _on_release(self) -> None:
        self._track: dict | None = None
        self._latched_track: dict | None = None
        self._final = False

    def _classify(self, data, box, d):
        """Calibrated class probabilities of one box in this state (a 2x render's crop)."""
        import torch

        from exolift.perception.classifier import crops_to_input, geom_features

        self.frame_kinds[-1] = "classified"  # (called from _process, after its frame's entry)
        f = self.sensors.rgb_focal_px
        w, h = self.sensors.rgb_size
        hi = self.sensors.render_rgb(data, (w * self.crop_scale, h * self.crop_scale))
        crop = crop_square(hi, box * self.crop_scale, 128)
        geom = geom_features([d * (box[2] - box[0]) / f], [d * (box[3] - box[1]) / f], [d])
        if self.counter is not None:
            if self.gate is None:
                mass, prob = self.counter.predict(crop[None], geom)
            else:  # the gate reads the backbone taps the counting model made
                mass, prob, taps = self.counter.predict(crop[None], geom, features=True)
                self._p_opaque = float(self.gate.from_features(*taps)[0])
            self._mass_kg = float(mass[0])
            return np.asarray(prob[0], dtype=np.float64), crop
        with torch.no_grad():  # (PayloadClassifier.forward, keeping the backbone's taps)
            taps = self.classifier.backbone(crops_to_input(crop[None]))
            logits = self.classifier.head(taps["head"], geom)[0].numpy()
        if self.gate is not None:  # on the taps the classifier's backbone made (float16, as
            # crop_features gives them to the counting model and gave them to the gate's fit)
            self._p_opaque = float(
                self.gate.from_features(taps["s8"].half(), taps["s16"].half())[0]
            )
        z = logits.astype(np.float64) / self.temperature
        p = np.exp(z - z.max())
        return p / p.sum(), crop

    def _heading(self, data: mujoco.MjData, box: np.ndarray) -> float:
        """World heading (rad, about z) of the ray through the detection's centre."""
        w, h = self.sensors.rgb_size
        f = self.sensors.rgb_focal_px
        ray = np.array(
            [((box[0] + box[2]) / 2 - w / 2) / f, (h / 2 - (box[1] + box[3]) / 2) / f, -1.0]
        )
        world = data.cam_xmat[self.sensors.rgb_cam].reshape(3, 3) @ ray
        return math.atan2(world[1], world[0])

    def _refound(self, lt: dict, tr: dict) -> bool:
        """Is the new track ``tr`` the latched box ``lt`` found again (heading and depth)?"""
        gap = tr["t0"] - lt["t_last"]
        d, d_lt = tr["depths"][-1], lt["depths"][-1]
        turn = abs((tr["heading"] - lt["heading"] + math.pi) % (2 * math.pi) - math.pi)
        return bool(
            math.degrees(turn) <= REFIND_BEARING_DEG
            and d <= d_lt + REFIND_DEPTH_TOL_M
            and d >= d_lt - REFIND_SPEED_M_S * gap - REFIND_DEPTH_TOL_M
        )

    def _follow(self, t_s, data, boxes, sel, dist, cut) -> dict | None:
        """Continue (or start) the track of the selected detection; the track or None."""
        tr = self._track
        if sel.index < 0:
            if tr is not None:
                tr["misses"] += 1
                if tr["misses"] > TRACK_MISSES:
                    self._track = None
            return None
        box = boxes[sel.index]
        if tr is None or _iou(tr["box"], box) < TRACK_IOU:
            tr = self._track = {
                "box": box,
                "depths": [],
                "probs": [],
                "masses": [],
                "opaque": [],
                "misses": 0,
                "t0": t_s,
            }
        tr["box"] = box
        tr["misses"] = 0
        tr["depths"].append(float(dist[sel.index]))
        tr["heading"] = self._heading(data, box)
        tr["t_last"] = t_s
        return tr

    # -- the per-frame savings (SPEEDUPS) ------------------------------------------------------
    def _frustum_setup(self) -> None:
        """The boxes' geoms (every geom of a box body's subtree) and the RGB frustum's slopes."""
        m = self.model
        roots = set(self.boxes.values())
        geoms = [g for g in range(m.ngeom) if int(m.body_rootid[m.geom_bodyid[g]]) in roots]
        self._box_geoms = np.array(geoms, dtype=np.intp)
        self._box_radius = m.geom_rbound[self._box_geoms] + FRUSTUM_MARGIN_M
        cam = self.sensors.rgb_cam
        w, h = self.sensors.rgb_size
        self._frustum = None
        # a camera given by sensor size and focal length (not fovy) is not modelled: no skip
        if not np.any(m.cam_sensorsize[cam]):
            ty = math.tan(math.radians(float(m.cam_fovy[cam])) / 2.0)
            tx = ty * w / h
            ext = float(m.stat.extent)
            near, far = float(m.vis.map.znear) * ext, float(m.vis.map.zfar) * ext
            kx, ky = 1.0 / math.hypot(1.0, tx), 1.0 / math.hypot(1.0, ty)
            self._frustum = (tx, ty, near, far, kx, ky)

    def boxes_in_view(self, data: mujoco.MjData) -> bool:
        """Does any box's bounding sphere meet the RGB camera's view frustum (conservative:
        True whenever a box can have a pixel in the frame; True without a modelled frustum or
        without boxes, where nothing can be skipped)?"""
        if self._frustum is None or not self._box_geoms.size:
            return True
        tx, ty, near, far, kx, ky = self._frustum
        cam = self.sensors.rgb_cam
        pc = (data.geom_xpos[self._box_geoms] - data.cam_xpos[cam]) @ data.cam_xmat[cam].reshape(
            3, 3
        )
        r = self._box_radius
        depth = -pc[:, 2]
        inside = (
            (depth + r >= near)
            & (depth - r <= far)
            & ((np.abs(pc[:, 0]) - tx * depth) * kx <= r)
            & ((np.abs(pc[:, 1]) - ty * depth) * ky <= r)
        )
        return bool(inside.any())

    def _detect(self, rgb: np.ndarray):
        """The detector's boxes and scores (the compiled one with ``compiled_detector``)."""
        det = self.detector
        if "compiled_detector" in self.speedups:
            from exolift.perception.detector import CompiledDetector, Detector

            if isinstance(det, Detector):
                if self._compiled is None or self._compiled[0] is not det:
                    self._compiled = (det, CompiledDetector(det))
                det = self._compiled[1]
        return det(rgb)

    def sense(self, data: mujoco.MjData):
        """One frame: ``(rgb, depth, boxes, scores, dist, cut)``; rgb None when skipped,
        depth None when not rendered, dist NaN where no depth was computed (below the
        confidence threshold, or rejected), cut None with ``selection="paper"``."""
        sp = self.speedups
        if "frustum_skip" in sp and not self.boxes_in_view(data):
            self.frames_skipped += 1
            rgb, boxes, scores = None, np.zeros((0, 4)), np.zeros(0)
        else:
            rgb = self.sensors.render_rgb(data)
            boxes, scores = self._detect(rgb)
            boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        only = None
        if "lazy_depth" in sp:
            self.sensors.draw_tof_noise()
            only = np.asarray(scores, dtype=np.float64).reshape(-1) >= self.threshold
            depth = self.sensors.tof_frame(data) if only.any() else None
        else:
            depth = self.sensors.tof.apply(self.sensors.render_depth_true(data), self.sensors.rng)
        if depth is not None:
            self.frames_depth += 1
        if self.robust:
            dist, cut = self.sensors.robust_box_depths_m(depth, boxes, self.size_limits_m, only)
        else:
            dist, cut = self.sensors.box_depths_m(depth, boxes, only), None
        return rgb, depth, boxes, scores, dist, cut

    def _process(self, t_s, data, target_box):
        rgb, depth, boxes, scores, dist, cut = self.sense(data)
        self.frame_kinds.append("skipped" if rgb is None else "rendered")
        sel = select(
            boxes,
            scores,
            dist,
            image_width=self.sensors.rgb_size[0],
            focal_px=self.sensors.rgb_focal_px,
            threshold=self.threshold,
            latch_distance_m=self.latch_distance_m,
            cut=cut,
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
            "skipped": rgb is None,
        }
        if not self.robust:
            return self._process_paper(t_s, data, boxes, scores, dist, sel)
        if self._final:
            return HOLD
        tr = self._follow(t_s, data, boxes, sel, dist, cut)
        lt = self._latched_track
        if tr is not None and lt is not None and tr is not lt and len(tr["depths"]) == 1:
            if self._refound(lt, tr):  # the latched box again, after the track lost it
                self._latched_track = lt = tr
                self.refinds += 1
        if tr is not None and tr is lt and tr["depths"][-1] < FINAL_DEPTH_M:
            self._final = True  # at the latched box: no re-decision until it is put down
            return HOLD
        if tr is None:
            return None if lt is None else HOLD
        d = tr["depths"][-1]
        if tr is lt:
            return HOLD
        crop = None
        if d <= CLASSIFY_FROM_M and not sel.cut:
            prob, crop = self._classify(data, boxes[sel.index], d)
            tr["probs"].append(prob)
            if self.counter is not None:
                tr["masses"].append(self._mass_kg)
            if self.gate is not None:
                tr["opaque"].append(self._p_opaque)
        trigger = sel.trigger and sustained_approach(tr["depths"])
        if not trigger:
            # near but not (yet) a latch: hold the re-arm until a frame with nothing near
            return HOLD if (lt is not None or sel.trigger) else None
        if not tr["probs"] or not self._armed:
            return HOLD
        mean = np.mean(tr["probs"], axis=0)
        pred = int(np.argmax(mean))
        p_opaque = float(np.mean(tr["opaque"])) if tr["opaque"] else None
        opaque = p_opaque is not None and p_opaque >= self.gate.threshold
        unsure = bool(mean[pred] < self.abstain_threshold)
        abstained = bool(opaque or unsure)
        reason = "opaque" if opaque else "low_confidence" if unsure else None
        self.last_frame.update(
            predicted_class=-1 if abstained else pred, probabilities=mean, crop=crop
        )
        redecision = lt is not None
        self._latched_track = tr
        seen = self._match(data, boxes[sel.index])
        return (
            seen,
            -1 if abstained else pred,
            {
                "mode": "vision",
                "distance_m": d,
                "probabilities": mean.tolist(),
                "frames_averaged": len(tr["probs"]),
                "score": float(scores[sel.index]),
                "abstained": abstained,
                "abstain_reason": reason,
                "abstain_threshold": self.abstain_threshold,
                "p_opaque": p_opaque,
                "opacity_threshold": None if self.gate is None else self.gate.threshold,
                "temperature": self.temperature,
                "calibrated": self.calibrated,
                "redecision": redecision,
                **self._heads_record(tr["masses"]),
            },
        )

    def _process_paper(self, t_s, data, boxes, scores, dist, sel):
        """The paper's rule: latch on the first frame whose selected box is nearer than 2 m."""
        if not sel.trigger or not self._armed:
            return None if not sel.trigger else HOLD
        box = boxes[sel.index]
        d = float(dist[sel.index])
        prob, crop = self._classify(data, box, d)
        pred = int(np.argmax(prob))
        self.last_frame.update(predicted_class=pred, probabilities=prob, crop=crop)
        seen = self._match(data, box)
        return (
            seen,
            pred,
            {
                "mode": "vision",
                "selection": "paper",
                "distance_m": d,
                "probabilities": prob.tolist(),
                "score": float(scores[sel.index]),
                **self._heads_record([self._mass_kg] if self.counter is not None else []),
            },
        )

    def _heads_record(self, masses) -> dict:
        """The heads in use, and the counting model's mean mass estimate, for the decision."""
        out = {"head": self.head, "detector": self.detector_head}
        if masses:
            out["mass_kg"] = float(np.mean(masses))
        return out

    def _match(self, data: mujoco.MjData, box: np.ndarray) -> str | None:
        """The scene box whose centre projects into the detection (nearest to its centre);
        used for scoring only (it reads the scene's truth)."""
        return match_detections(self.sensors, data, self.boxes, np.asarray(box)[None])[0]


def _load_detector(folder: Path, filename: str):
    """The detector with the head in ``folder/filename`` (checksum-verified, as
    :func:`perception.models.load_models` loads the shipped one)."""
    from exolift.perception.backbones import load_backbone
    from exolift.perception.detector import Detector, DetectorHead
    from exolift.perception.models import _state

    det_head = DetectorHead()
    det_head.load_state_dict(_state(Path(folder) / filename))
    return Detector(load_backbone("efficientnet_lite0", upto="s16"), det_head)


def _load_classifier(folder: Path, head: str):
    """The payload classifier ``classifier_<head>.pt`` (as :func:`load_models` builds it)."""
    from exolift.perception.backbones import load_backbone
    from exolift.perception.classifier import PayloadClassifier, make_head
    from exolift.perception.models import _state

    cls_head = make_head(head)
    cls_head.load_state_dict(_state(Path(folder) / f"classifier_{head}.pt"))
    return PayloadClassifier(load_backbone("efficientnet_lite0", upto="head"), cls_head).eval()
