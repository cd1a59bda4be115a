"""Lifting-cycle segmentation from the motion (trunk flexion and the load in the hands).

Works on any recording with a trunk flexion angle and a box-in-hands signal (simulated, or a
lab's motion capture with a force-instrumented box):

* a cycle *starts* when the trunk flexes past ``threshold_rad`` on the way down to a box;
* the lift's *onset* is the first instant the box is in the hands and the trunk extends faster
  than ``onset_speed_rad_s`` (the box leaves the floor);
* the cycle *ends* when the trunk, still holding the box, is back above ``threshold_rad``.

Descents that do not end with the box in the hands (putting a box down) are not lifting cycles.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from exolift.errors import InvalidInputError


@dataclass(frozen=True)
class Segment:
    start_s: float
    onset_s: float
    end_s: float


def segment_lifts(
    time_s: np.ndarray,
    trunk_flexion_rad: np.ndarray,
    box_in_hands_kg: np.ndarray,
    *,
    threshold_rad: float = 0.35,
    onset_speed_rad_s: float = 0.1,
    min_box_kg: float = 0.5,
) -> list[Segment]:
    """Lifting cycles in a recording; see the module docstring for the definitions."""
    t = np.asarray(time_s, dtype=float)
    th = np.asarray(trunk_flexion_rad, dtype=float)
    held = np.asarray(box_in_hands_kg, dtype=float) >= min_box_kg
    if not (t.shape == th.shape == held.shape) or t.ndim != 1 or t.size < 3:
        raise InvalidInputError(
            "time, trunk flexion and box-in-hands must be 1-D arrays of one length >= 3"
        )
    thd = np.gradient(th, t)
    bent = th > threshold_rad
    out = []
    k = 0
    n = t.size
    while k < n:
        # next descent past the threshold
        while k < n and not (bent[k] and (k == 0 or not bent[k - 1])):
            k += 1
        if k >= n:
            break
        start = k
        # the bent interval
        while k < n and bent[k]:
            k += 1
        end = min(k, n - 1)
        window = slice(start, end + 1)
        hold = held[window]
        if not hold.any() or not held[end]:
            continue  # a put-down (or no box): not a lifting cycle
        onset = None
        for i in range(start, end + 1):
            if held[i] and thd[i] < -onset_speed_rad_s:
                onset = i
                break
        if onset is None:
            continue
        out.append(Segment(float(t[start]), float(t[onset]), float(t[end])))
    return out
