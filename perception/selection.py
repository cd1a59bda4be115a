"""Which detected box the person is about to pick up: the paper's pick-up probability.

For each detection i above the confidence threshold (0.65):
``alpha_i = 10 * exp(-0.1 * |theta_i|) * exp(-0.5 * d_i)``, with theta_i the horizontal angle
of the box centre from the image centre in degrees, ``atan((x_i - W/2) / f)``, and d_i the
median ToF depth inside the box in metres; then a softmax over the alpha_i, and the most
likely box is chosen. When the chosen box is nearer than 2 m the lift is imminent (trigger).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CONFIDENCE_THRESHOLD", "LATCH_DISTANCE_M", "Selection", "pick_up_scores", "select"]

CONFIDENCE_THRESHOLD = 0.65
"""Detections below this confidence are ignored (the paper's codebase)."""

LATCH_DISTANCE_M = 2.0
"""A selected box nearer than this triggers the classification (lift imminent)."""


@dataclass(frozen=True)
class Selection:
    """The outcome of :func:`select`.

    Attributes:
        index: index of the chosen detection in the input arrays (-1: none).
        theta_deg: angle of each kept detection's centre from the image centre, deg.
        distance_m: d_i of each kept detection, m.
        alpha: the pick-up scores alpha_i.
        prob: their softmax.
        kept: indices (into the input) of the detections that passed the threshold.
        trigger: the chosen box is nearer than ``LATCH_DISTANCE_M``.
    """

    index: int
    theta_deg: np.ndarray
    distance_m: np.ndarray
    alpha: np.ndarray
    prob: np.ndarray
    kept: np.ndarray
    trigger: bool


def pick_up_scores(theta_deg: np.ndarray, distance_m: np.ndarray) -> np.ndarray:
    """``alpha_i = 10 exp(-0.1 |theta_i|) exp(-0.5 d_i)`` (theta in degrees, d in metres)."""
    theta = np.asarray(theta_deg, dtype=np.float64)
    d = np.asarray(distance_m, dtype=np.float64)
    return 10.0 * np.exp(-0.1 * np.abs(theta)) * np.exp(-0.5 * d)


def _softmax(x: np.ndarray) -> np.ndarray:
    if x.size == 0:
        return x
    e = np.exp(x - x.max())
    return e / e.sum()


def select(
    boxes: np.ndarray,
    scores: np.ndarray,
    distance_m: np.ndarray,
    *,
    image_width: int,
    focal_px: float,
    threshold: float = CONFIDENCE_THRESHOLD,
    latch_distance_m: float = LATCH_DISTANCE_M,
) -> Selection:
    """Choose the box to be picked up.

    Args:
        boxes: ``(N, 4)`` detections ``x0, y0, x1, y1`` in image pixels.
        scores: ``(N,)`` detector confidences.
        distance_m: ``(N,)`` median ToF depth in each box (NaN or <= 0: no depth; such a
            detection is skipped, as it has no valid range).
        image_width: W, px.
        focal_px: the image's focal length f, px.
        threshold: confidence threshold.
        latch_distance_m: trigger distance.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    dist = np.asarray(distance_m, dtype=np.float64).reshape(-1)
    ok = (scores >= threshold) & np.isfinite(dist) & (dist > 0)
    kept = np.nonzero(ok)[0]
    cx = 0.5 * (boxes[kept, 0] + boxes[kept, 2])
    theta = np.degrees(np.arctan((cx - image_width / 2.0) / focal_px))
    d = dist[kept]
    alpha = pick_up_scores(theta, d)
    prob = _softmax(alpha)
    if kept.size == 0:
        return Selection(-1, theta, d, alpha, prob, kept, False)
    best = int(np.argmax(prob))
    return Selection(
        index=int(kept[best]),
        theta_deg=theta,
        distance_m=d,
        alpha=alpha,
        prob=prob,
        kept=kept,
        trigger=bool(d[best] < latch_distance_m),
    )
