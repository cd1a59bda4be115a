"""The reference's scripted events: boxes set out, grasped (welds on) and released (off).

:class:`EventScript` plays the events of a :class:`~exolift.sim.motion.Reference` in time
order on a :class:`~exolift.experiments.trial.scenario.Scenario`, keeps which box is held and
the grasp log (``summary.json``'s ``grasps``).
"""

from __future__ import annotations

import mujoco
import numpy as np

from exolift.errors import DivergenceError
from exolift.experiments.trial.scenario import Scenario, rot_quat
from exolift.sim.motion import PlaceEvent

#: Farthest the hands' grips may be from the box's handles at a grasp (m).
MAX_GRASP_MISS_M = 0.15


class EventScript:
    """The events of a run, the box held (``held``) and the grasp log (``grasp_log``)."""

    def __init__(self, scene: Scenario) -> None:
        self.scene = scene
        self.events = sorted(scene.reference.events, key=lambda e: e.time_s)
        self.i = 0
        self.held: str | None = None
        self.grasp_log: list[dict] = []

    def play_due(self, t: float) -> bool:
        """Apply the events due by time ``t`` (stamped ``t``); True if a box was released."""
        released = False
        events = self.events
        while self.i < len(events) and events[self.i].time_s <= t + 1e-12:
            ev = events[self.i]
            self.i += 1
            released = self.apply(ev, t) or released
        return released

    def apply(self, ev, t: float) -> bool:
        """Apply one event at time ``t``; True if it released a box."""
        s = self.scene
        m, d = s.model, s.data
        if isinstance(ev, PlaceEvent):
            if self.held == ev.box:
                raise DivergenceError(f"t={t:.3f} s: box {ev.box} set out while held")
            a, v = s.box_qadr[ev.box], s.box_vadr[ev.box]
            h = m.body_pos[s.box_body[ev.box]][2]
            d.qpos[a : a + 3] = [ev.xy[0], ev.xy[1], d.qpos[a + 2] if h == 0 else h]
            d.qpos[a + 3 : a + 7] = rot_quat(ev.yaw)
            d.qvel[v : v + 6] = 0.0
            return False
        if ev.kind == "grasp":
            mujoco.mj_kinematics(m, d)
            grips = [d.site_xpos[g] for g in s.grip]
            handles = [d.site_xpos[h] for h in s.handles[ev.box]]
            mid_g = 0.5 * (grips[0] + grips[1])
            mid_h = 0.5 * (handles[0] + handles[1])
            miss = float(np.linalg.norm(mid_g - mid_h))
            self.grasp_log.append(
                {
                    "time_s": round(t, 4),
                    "event": "grasp",
                    "box": ev.box,
                    "hands_to_handles_m": round(miss, 4),
                }
            )
            if miss > MAX_GRASP_MISS_M:
                raise DivergenceError(
                    f"t={t:.3f} s: the hands are {miss:.2f} m from box {ev.box}'s handles at the "
                    "grasp; the subject lost the motion"
                )
            for side in (0, 1):
                eq = s.grasp_eq[(ev.box, "lr"[side])]
                s.set_weld(eq, ev.box, side)
                d.eq_active[eq] = 1
            self.held = ev.box
            return False
        if ev.kind == "release":
            for side in "lr":
                d.eq_active[s.grasp_eq[(ev.box, side)]] = 0
            self.grasp_log.append({"time_s": round(t, 4), "event": "release", "box": ev.box})
            self.held = None
            return True
        return False
