"""The vectorised muscle curves equal MuJoCo's own, over their whole domain."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from exolift.experiments.biomechanics.muscles import muscle_bias, muscle_gain
from exolift.sim.anthropometry import Subject
from exolift.sim.human import human_mjcf


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_string(human_mjcf(Subject(1.76, 72.0)))


def test_muscle_curves_match_mujoco(model):
    acts = [a for a in range(model.nu) if model.actuator_dyntype[a] == mujoco.mjtDyn.mjDYN_MUSCLE]
    rng = np.random.default_rng(0)
    for a in acts:
        lr = model.actuator_lengthrange[a]
        span = lr[1] - lr[0]
        n = 400
        # lengths from well below to well above the operating range, shortening and lengthening
        length = rng.uniform(lr[0] - 0.6 * span, lr[1] + 0.8 * span, n)
        vel = rng.uniform(-3.0, 3.0, n) * span
        prm = np.tile(model.actuator_gainprm[a, :9], (n, 1))
        bprm = np.tile(model.actuator_biasprm[a, :9], (n, 1))
        lrs = np.tile(lr, (n, 1))
        acc0 = np.full(n, model.actuator_acc0[a])
        g = muscle_gain(length, vel, lrs, acc0, prm)
        b = muscle_bias(length, lrs, acc0, bprm)
        for i in range(n):
            gi = mujoco.mju_muscleGain(length[i], vel[i], lr, model.actuator_acc0[a], prm[i])
            bi = mujoco.mju_muscleBias(length[i], lr, model.actuator_acc0[a], bprm[i])
            assert g[i] == pytest.approx(gi, rel=1e-12, abs=1e-9)
            assert b[i] == pytest.approx(bi, rel=1e-12, abs=1e-9)
    # the curves are not trivially zero: full activation at optimal length gives -F0
    assert np.min(g) < -100.0 and np.min(b) < -100.0
