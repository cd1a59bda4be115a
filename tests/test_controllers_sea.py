"""The SEA torque loop in closed loop against MuJoCo (controllers/testbench.py's bench), and the
whole cascade on the full scene."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from exolift.controllers.cascade import ExoController
from exolift.controllers.imu import ImuConfig
from exolift.controllers.sea import MotorParams, SeaController
from exolift.controllers.testbench import (
    SeaRig,
    bandwidth_hz,
    half_sine,
    lifting_hip_angle,
    sea_bench,
    sine_gain,
)

DT = 0.001
#: The loop's design figures (issue 17) are measured on the ideal actuator; the class-value
#: non-idealities (the default) are tests/test_actuator.py's.
IDEAL = MotorParams.ideal()


@pytest.fixture(scope="module")
def rig():
    return SeaRig(sea_bench())


@pytest.fixture(scope="module")
def rig_friction():
    # unmodelled by the nominal model: 1.5 Nm Coulomb friction and 0.5 Nm s/rad damping
    return SeaRig(sea_bench(motor_friction_nm=1.5, motor_damping_nms=0.5))


def _step_metrics(out, t0, amp):
    t, y = out[:, 0], out[:, 2]
    m = t >= t0
    tt, yy = t[m] - t0, y[m]
    rise = tt[np.argmax(yy >= 0.9 * amp)] - tt[np.argmax(yy >= 0.1 * amp)]
    return rise, (yy.max() - amp) / amp, abs(yy[tt > 0.2].mean() - amp)


@pytest.mark.parametrize("dob", [True, False])
def test_spring_torque_step_response(rig, dob):
    c = SeaController(dt_s=DT, dob=dob, motor=IDEAL)
    rig.reset()
    c.reset()
    out = rig.run(c, lambda t: 2.0 if t >= 0.05 else 0.0, duration_s=0.4)
    rise, overshoot, ss = _step_metrics(out, 0.05, 2.0)
    assert 0.003 <= rise <= 0.012  # s
    assert overshoot < 0.10
    assert ss < 0.03  # Nm (the integrator's slow tail, ~1 %)
    # bands at the measured values (issue 17): rise 7 ms (7 ticks of 1 ms, with and without
    # DOB), overshoot 4.69 % (DOB) / 4.72 % (PID only), steady-state error 0.0196 Nm (both);
    # kp +10 % takes the overshoot to 9.3 %
    assert rise == pytest.approx(0.007, abs=0.5 * DT)
    assert overshoot == pytest.approx(0.0470, rel=0.03)
    assert ss == pytest.approx(0.0196, rel=0.03)
    # the PID law by hand at the first tick after the step (state at rest, tau_s = 0)
    g = c.gains
    c.reset()
    i = c.step(2.0, 0.0, 0.0)
    assert i == pytest.approx((g.feedforward + g.kp) * 2.0 / 3.6, rel=1e-9)


def test_closed_loop_bandwidth_and_low_frequency_tracking(rig):
    c = SeaController(dt_s=DT, motor=IDEAL)
    g1, ph1 = sine_gain(rig, c, 1.0)
    assert g1 == pytest.approx(1.0, abs=0.03) and abs(ph1) < math.radians(3)
    bw, rows = bandwidth_hz(rig, c, f_lo=5.0, f_hi=120.0, n=9)
    assert 30.0 < bw < 100.0
    assert max(r[1] for r in rows) < 1.15  # no resonance peak above +1.2 dB
    # bands at the measured values (issue 17): at 1 Hz gain 1.0170, phase -2.21 deg; -3 dB
    # bandwidth 64.9 Hz on this 9-point sweep (docs: 65.6 Hz on 16 points); peak gain
    # 1.011 (at 54 Hz)
    assert g1 == pytest.approx(1.0170, abs=0.002)
    assert math.degrees(ph1) == pytest.approx(-2.21, abs=0.07)
    assert bw == pytest.approx(64.9, rel=0.02)
    assert max(r[1] for r in rows) == pytest.approx(1.011, abs=0.01)


def _lift(rig, dob):
    c = SeaController(dt_s=DT, dob=dob, motor=IDEAL)
    rig.reset(lifting_hip_angle(0.0))
    c.reset()
    out = rig.run(c, half_sine, duration_s=2.0, hip=lifting_hip_angle)
    assert np.isfinite(out).all() and np.abs(out[:, 3]).max() <= 12.0
    return float(np.sqrt(np.mean((out[:, 1] - out[:, 2]) ** 2))), c


def test_lifting_profile_tracking_with_and_without_dob(rig_friction):
    rmse_dob, c = _lift(rig_friction, True)
    rmse_pid, _ = _lift(rig_friction, False)
    assert rmse_dob < 0.2  # Nm, of a 25 Nm peak
    assert rmse_dob < 0.85 * rmse_pid
    # the DOB's estimate saw the friction (1.5 Nm) while the hips moved
    assert abs(c.w_hat) < 5.0
    # bands at the measured values (issue 17; docs/controllers.md: 0.16 / 0.21 Nm): RMSE
    # 0.1596 Nm with DOB, 0.2139 Nm PID only (ratio 0.746); w_hat at the end 0.454 Nm
    assert rmse_dob == pytest.approx(0.1596, rel=0.03)
    assert rmse_pid == pytest.approx(0.2139, rel=0.03)
    assert rmse_dob / rmse_pid == pytest.approx(0.746, rel=0.03)
    assert c.w_hat == pytest.approx(0.454, rel=0.05)


def test_dob_rejects_an_unmodelled_step_disturbance_markedly_better(rig):
    res = {}
    for dob in (False, True):
        c = SeaController(dt_s=DT, dob=dob, motor=IDEAL)
        rig.reset()
        c.reset()
        out = rig.run(
            c, lambda t: 10.0, duration_s=0.6, disturbance=lambda t: 3.0 if t >= 0.2 else 0.0
        )
        m = out[:, 0] >= 0.2
        e = out[m, 1] - out[m, 2]
        res[dob] = float(np.sqrt(np.mean(e**2)))
        if dob:  # the estimate converges to the disturbance (input units, Nm; sign: w = +3)
            assert out[-1, 4] == pytest.approx(3.0, abs=0.15)
            assert out[-1, 4] == pytest.approx(3.0, abs=0.003)  # measured 2.999999
    assert res[True] < 0.35 * res[False]
    # bands at the measured values (issue 17; docs: 0.077 / 0.32 Nm): RMSE 0.0769 Nm with
    # DOB, 0.3167 Nm PID only, ratio 0.243
    assert res[True] == pytest.approx(0.0769, rel=0.03)
    assert res[False] == pytest.approx(0.3167, rel=0.03)
    assert res[True] / res[False] == pytest.approx(0.243, rel=0.03)


def test_cascade_drives_the_full_scene(mean_subject):
    from exolift.sim.scene import SceneConfig, build_model

    model, _ = build_model(mean_subject, SceneConfig(boxes=()))
    data = mujoco.MjData(model)
    for abl in ((), ("sea",)):
        mujoco.mj_resetData(model, data)
        c = ExoController(
            physics_dt=model.opt.timestep, imu_config=ImuConfig(), ablations=abl, seed=1
        )
        for _ in range(300):
            c.step_mujoco(model, data)
            mujoco.mj_step(model, data)
        log = c.log_arrays()
        assert len(log["time_s"]) == 300 and all(
            np.isfinite(v).all() for k, v in log.items() if k != "tau_spring_nm"
        )
        if abl:
            assert data.ctrl[model.actuator("exo/ideal_hip_l").id] == pytest.approx(0.5 * c.output)
            assert data.ctrl[model.actuator("exo/motor").id] == 0.0
        else:
            # the winding takes the commanded current less the current sensor's noise (class
            # value 0.02 A, 1 sigma); the rotor's friction and cogging act on its dof
            ctrl = data.ctrl[model.actuator("exo/motor").id]
            assert ctrl == c._plant_i and abs(ctrl - c.motor_current) < 6 * 0.02
            dof = model.joint("exo/motor").dofadr[0]
            assert data.qfrc_applied[dof] == c._passive_nm != 0.0
            # measured spring torque is K * the MuJoCo deflection sensor
            assert log["tau_spring_nm"][-1] == pytest.approx(
                300.0 * data.sensordata[model.sensor_adr[model.sensor("exo/sea_deflection").id]],
                abs=1.0,
            )
