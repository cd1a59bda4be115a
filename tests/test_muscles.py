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


def test_muscle_gains_over_frames_are_mujocos_own_actuator_forces(model):
    """The batched ``muscle_gains`` (kinematics per frame, the curves for all frames at once)
    against MuJoCo's forward actuation frame by frame: with every activation 0 the muscles'
    generalised force is the passive moment, and raising muscle ``i``'s activation to 1 adds
    its moment per unit activation (``qfrc_actuator``, independent of muscles.py)."""
    from exolift.experiments.biomechanics.muscles import SO_JOINTS, muscle_gains
    from exolift.sim.human import muscle_names

    names = muscle_names()
    acts = [model.actuator(n).id for n in names]
    dofs = [model.joint(j).dofadr[0] for j in SO_JOINTS]
    rng = np.random.default_rng(3)
    n = 3
    qpos = np.repeat(model.qpos0[None], n, axis=0)
    hinge = [model.jnt_qposadr[j] for j in range(model.njnt) if model.jnt_type[j] == 3]
    qpos[:, hinge] += rng.uniform(-0.3, 0.3, (n, len(hinge)))
    qvel = rng.normal(0.0, 0.5, (n, model.nv))
    gains, passive = muscle_gains(model, qpos, qvel, prefix="")
    assert gains.shape == (n, len(SO_JOINTS), len(names)) and passive.shape == (n, len(dofs))
    data = mujoco.MjData(model)
    for k in range(n):
        data.qpos[:], data.qvel[:] = qpos[k], qvel[k]
        data.ctrl[:] = 0.0
        data.act[:] = 0.0
        mujoco.mj_forward(model, data)
        base = data.qfrc_actuator[dofs].copy()
        np.testing.assert_allclose(passive[k], base, rtol=1e-10, atol=1e-9)
        for i, a in enumerate(acts):
            data.act[:] = 0.0
            data.act[model.actuator_actadr[a]] = 1.0
            mujoco.mj_forward(model, data)
            np.testing.assert_allclose(
                gains[k, :, i], data.qfrc_actuator[dofs] - base, rtol=1e-9, atol=1e-7
            )
    assert np.abs(gains).max() > 10.0  # (not trivially zero: Nm per unit activation)
