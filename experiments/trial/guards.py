"""Divergence guards: stop a trial whose simulation has gone wrong, naming the time and cause.

:class:`Guards` checks MuJoCo's instability warnings, a non-finite state, an energy blow-up (a
human dof moving too fast), a body through the floor, a fall (the head too low) and lost
tracking, and raises :class:`exolift.errors.DivergenceError` with ``t=<time> s: <cause>``.
"""

from __future__ import annotations

import mujoco
import numpy as np

from exolift.errors import DivergenceError
from exolift.experiments.trial.scenario import Scenario

#: Fastest plausible human dof ((rad or m)/s); beyond it the energy has blown up.
MAX_HUMAN_SPEED = 60.0
#: Lowest body point allowed (m; the feet sink a little into the soft floor).
MIN_BODY_Z_M = -0.05
#: Lowest head height, as a fraction of the subject's height, before the subject counts as fallen.
MIN_HEAD_FRACTION = 0.35
#: Largest joint-angle error against the reference (rad) before tracking counts as lost.
MAX_TRACKING_ERROR_RAD = 0.6

BAD_WARNINGS = (
    (int(mujoco.mjtWarning.mjWARN_BADQACC), "non-finite or huge acceleration"),
    (int(mujoco.mjtWarning.mjWARN_BADQVEL), "non-finite or huge velocity"),
    (int(mujoco.mjtWarning.mjWARN_BADQPOS), "non-finite or huge position"),
)


class Guards:
    """The divergence checks of a :class:`Scenario`'s subject."""

    def __init__(self, scene: Scenario) -> None:
        self.scene = scene
        self.min_head_z = MIN_HEAD_FRACTION * scene.spec.subject.height_m

    def check(self, t: float) -> None:
        """Raise :class:`DivergenceError` (at time ``t``) if the simulation diverged."""
        s = self.scene
        d = s.data
        for w, what in BAD_WARNINGS:
            if d.warning[w].number > 0:
                raise DivergenceError(
                    f"t={t:.3f} s: MuJoCo found a {what} (the simulation blew up and was reset)"
                )
        if not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            raise DivergenceError(f"t={t:.3f} s: the state became non-finite (NaN or inf)")
        vmax = float(np.max(np.abs(d.qvel[s.human_v])))
        if vmax > MAX_HUMAN_SPEED:
            raise DivergenceError(
                f"t={t:.3f} s: energy blow-up, a human joint or the pelvis moves at {vmax:.0f} "
                "(rad or m)/s"
            )
        zmin = float(np.min(d.xpos[s.human_bodies, 2]))
        if zmin < MIN_BODY_Z_M:
            raise DivergenceError(
                f"t={t:.3f} s: the subject fell through the floor (z={zmin:.2f} m)"
            )
        if d.xpos[s.head, 2] < self.min_head_z:
            raise DivergenceError(
                f"t={t:.3f} s: the subject fell (head at {d.xpos[s.head, 2]:.2f} m)"
            )
        err = np.max(np.abs(s.reference_error()))
        if err > MAX_TRACKING_ERROR_RAD:
            raise DivergenceError(f"t={t:.3f} s: tracking lost (joint error {err:.2f} rad)")
