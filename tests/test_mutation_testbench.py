"""controllers/testbench.py (the SEA bench): the checks that mutation testing (docs/mutation.md)
found missing.

Fast: the bench's model is checked field by field against what ``sea_bench`` documents, the rig
against a recording stand-in controller and against the closed forms of the known plant under a
constant current (a rotor of inertia ``J`` on the spring ``k`` in series with the two stiff hip
servos: the static balance ``tau_s = kt N i + d`` of the motor joint, the output angle
``tau_s (1/k + 1/(2 kp))`` and the ringing at ``sqrt(k_eff / J)``), the sine fit against an
independent least-squares fit of a synthetic record, and the bandwidth sweep against an
interpolation written out here. The closed-loop bands of the torque loop itself are
tests/test_controllers_sea.py's.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from exolift.controllers import testbench as TB
from exolift.controllers.testbench import (
    SeaRig,
    bandwidth_hz,
    half_sine,
    lifting_hip_angle,
    sea_bench,
    sine_gain,
)
from exolift.sim import exo as X
from exolift.sim.anthropometry import Subject
from exolift.sim.exo import ExoConfig

HELD = ("trunk_hinge", "abduction_l", "abduction_r", "back_slide", "cuff_slide_l", "cuff_slide_r")
#: Output torque per ampere: torque constant x reduction (sim/exo.py, the RMD-L-5015 class).
KT_N = X.MOTOR_TORQUE_CONSTANT_NM_A * X.GEAR_RATIO


@pytest.fixture(scope="module")
def bench():
    return sea_bench()


class Recorder:
    """A stand-in controller: a fixed current; records each call's arguments and the data's
    state at that moment; ``w_hat`` changes with every call."""

    def __init__(self, rig: SeaRig, current_a: float = 0.0) -> None:
        self.rig, self.current_a = rig, current_a
        self.calls, self.state = [], []
        self.w_hat = 0.0
        self.resets = 0

    def reset(self) -> None:
        self.resets += 1

    def step(self, *args):
        d = self.rig.data
        self.calls.append(args)
        self.state.append(
            (
                d.time,
                float(d.ctrl[self.rig.a_motor]),
                d.ctrl[self.rig.a_hips].copy(),
                d.qfrc_applied.copy(),
                float(d.ten_length[self.rig.model.tendon("sea").id]),
                float(d.qvel[self.rig.motor_dof]),
                float(d.qpos[self.rig.motor_qpos]),
            )
        )
        self.w_hat = 0.5 * len(self.calls)
        return self.current_a + 0.001 * len(self.calls)


# -- the model -------------------------------------------------------------------------------


def test_bench_model_is_the_documented_one(bench):
    m = bench
    assert np.array_equal(m.opt.gravity, [0.0, 0.0, 0.0])
    assert m.opt.timestep == 0.001
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    names = [m.joint(j).name for j in range(m.njnt)]
    assert "belt_free" not in names
    assert mujoco.mjtJoint.mjJNT_FREE not in set(m.jnt_type)
    # each held joint by a joint equality of its own, solref (0.005 s, damping ratio 1)
    assert m.neq == len(HELD)
    for name in HELD:
        e = m.equality(f"hold_{name}")
        assert m.eq_type[e.id] == mujoco.mjtEq.mjEQ_JOINT
        assert m.eq_objtype[e.id] == mujoco.mjtObj.mjOBJ_JOINT
        assert m.eq_obj1id[e.id] == m.joint(name).id and m.eq_obj2id[e.id] == -1
        assert np.array_equal(m.eq_solref[e.id], [0.005, 1.0])
    motor = m.joint("motor").dofadr[0]
    assert m.dof_frictionloss[motor] == 0.0 and m.dof_damping[motor] == 0.0
    # the hip servos: force = kp (ctrl - q) - kv qdot on hip_l / hip_r, ctrl within +-3 rad
    for side in ("l", "r"):
        a = m.actuator(f"hip_servo_{side}").id
        assert m.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
        assert m.actuator_trnid[a, 0] == m.joint(f"hip_{side}").id
        assert m.actuator_gaintype[a] == mujoco.mjtGain.mjGAIN_FIXED
        assert m.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_AFFINE
        assert m.actuator_gainprm[a, 0] == 5000.0
        assert np.array_equal(m.actuator_biasprm[a, :3], [0.0, -5000.0, -60.0])
        assert np.array_equal(m.actuator_ctrlrange[a], [-3.0, 3.0])
        assert m.actuator_ctrllimited[a]


def test_bench_arguments_reach_the_model(bench):
    m = sea_bench(
        motor_friction_nm=1.5, motor_damping_nms=0.5, hip_kp=800.0, hip_kv=7.0, timestep=0.002
    )
    motor = m.joint("motor").dofadr[0]
    assert m.dof_frictionloss[motor] == 1.5 and m.dof_damping[motor] == 0.5
    assert m.opt.timestep == 0.002
    for side in ("l", "r"):
        a = m.actuator(f"hip_servo_{side}").id
        assert m.actuator_gainprm[a, 0] == 800.0
        assert np.array_equal(m.actuator_biasprm[a, :3], [0.0, -800.0, -7.0])
    # the exoskeleton's config: the spring stiffness and damping of the tendon
    stiff = sea_bench(config=ExoConfig(sea_stiffness_nm_rad=450.0, sea_damping_nms_rad=0.7))
    t = stiff.tendon("sea").id
    assert np.ravel(stiff.tendon_stiffness)[t] == 450.0 and stiff.tendon_damping[t] == 0.7
    # the default subject is the mean one (1.76 m); another height moves the fitted frames
    mean = sea_bench(subject=Subject(1.76, 72.0, id="mean"))
    assert np.array_equal(bench.body_pos, mean.body_pos)
    assert not np.allclose(sea_bench(subject=Subject(1.60, 60.0)).body_pos, bench.body_pos)


# -- the motion and torque profiles ----------------------------------------------------------


def test_lifting_hip_angle_closed_form():
    assert lifting_hip_angle(-0.5) == -1.2 and lifting_hip_angle(0.0) == -1.2
    assert lifting_hip_angle(0.85) == pytest.approx(-0.6, abs=1e-15)  # half way up
    assert lifting_hip_angle(0.425) == pytest.approx(-0.6 * (1 + math.cos(math.pi / 4)), rel=1e-15)
    # standing from the end of the period on: exactly 0, not the formula's round-off there
    assert lifting_hip_angle(1.7) == 0.0 and lifting_hip_angle(9.0) == 0.0
    assert lifting_hip_angle(0.0, amplitude_rad=0.4) == -0.4
    assert lifting_hip_angle(0.5, period_s=1.0, amplitude_rad=0.4) == pytest.approx(-0.2)
    assert lifting_hip_angle(1.0, period_s=1.0, amplitude_rad=0.4) == 0.0
    ts = np.linspace(0.0, 1.7, 101)
    assert np.all(np.diff([lifting_hip_angle(t) for t in ts]) > 0)  # straight up, monotone


def test_half_sine_closed_form():
    assert half_sine(-1e-9) == 0.0 and half_sine(1.7 + 1e-9) == 0.0 and half_sine(0.0) == 0.0
    assert half_sine(0.85) == 25.0
    assert half_sine(0.425) == pytest.approx(25.0 * math.sin(math.pi / 4), rel=1e-15)
    # the interval is closed: at t = period the formula's value, 25 sin(pi)
    assert half_sine(1.7) == 25.0 * math.sin(math.pi)
    assert half_sine(0.5, peak_nm=10.0, period_s=1.0) == 10.0
    assert half_sine(1.5, peak_nm=10.0, period_s=1.0) == 0.0


# -- the rig ---------------------------------------------------------------------------------


def test_rig_reads_the_models_indices(bench):
    rig = SeaRig(bench)
    m = bench
    assert rig.a_motor == m.actuator("motor").id
    assert rig.a_hips == [m.actuator("hip_servo_l").id, m.actuator("hip_servo_r").id]
    assert rig.s_defl == m.sensor_adr[m.sensor("sea_deflection").id]
    assert rig.s_vel == m.sensor_adr[m.sensor("motor_velocity").id]
    assert rig.k == X.ExoConfig().sea_stiffness_nm_rad == 300.0
    assert rig.motor_dof == m.joint("motor").dofadr[0]
    assert rig.motor_qpos == m.joint("motor").qposadr[0]


def test_rig_run_passes_the_plants_signals_and_logs_them(bench):
    rig = SeaRig(bench)
    hip0 = 0.2
    rig.reset(hip0)
    d, m = rig.data, bench
    assert d.time == 0.0
    for name in ("hip_l", "hip_r", "motor"):
        assert d.qpos[m.joint(name).qposadr[0]] == hip0
    assert np.array_equal(d.ctrl[rig.a_hips], [hip0, hip0])
    # mj_forward ran: the spring's length is that of the reset pose (0: motor = mean hip)
    assert d.ten_length[m.tendon("sea").id] == pytest.approx(0.0, abs=1e-15)
    c = Recorder(rig, current_a=0.5)
    out = rig.run(
        c,
        lambda t: 1.0 + t,
        duration_s=0.05,
        hip=lambda t: hip0 + 0.1 * t,
        disturbance=lambda t: 0.3,
    )
    n = 50
    assert out.shape == (n, 5) and len(c.calls) == n
    for k, (args, st) in enumerate(zip(c.calls, c.state, strict=True)):
        t, i_prev, hips, qfrc, ten, qvel, qpos = st
        assert len(args) == 4
        r, tau_s, w, q = args
        assert t == pytest.approx(k * 0.001, abs=1e-12)
        assert r == 1.0 + t
        # the sensors are those of the last mj_forward (mj_step's, at the previous tick's
        # state): the deflection of that state, k x deflection with springlength 0, and the
        # motor speed of that state (0 at rest after reset)
        assert tau_s == 300.0 * ten
        assert w == (0.0 if k == 0 else c.state[k - 1][5])
        assert q == qpos - hip0  # the gear output's angle from the rest pose
        assert np.array_equal(hips, [hip0 + 0.1 * t] * 2)
        expect = np.zeros(m.nv)
        expect[rig.motor_dof] = 0.3  # the disturbance on the motor joint only
        assert np.array_equal(qfrc, expect)
        # the previous tick's current is what the motor had during that tick
        assert i_prev == (0.0 if k == 0 else 0.5 + 0.001 * k)
        assert np.array_equal(out[k], [t, r, tau_s, 0.5 + 0.001 * (k + 1), 0.5 * (k + 1)])
    assert c.calls[0][3] == 0.0


def test_a_fresh_rig_measures_the_output_angle_from_zero(bench):
    rig = SeaRig(bench)  # no reset: the data at qpos0, the rest pose at 0
    c = Recorder(rig)
    rig.run(c, lambda t: 0.0, duration_s=0.003)
    assert bench.qpos0[rig.motor_qpos] == 0.0 and c.calls[0][3] == 0.0
    assert [a[3] for a in c.calls] == [s[6] for s in c.state]


@pytest.mark.parametrize(
    ("current_a", "dist_nm", "hip"), [(1.0, 0.0, 0.0), (1.0, 0.7, 0.0), (-2.0, 0.0, 0.3)]
)
def test_constant_current_settles_to_the_static_balance(bench, current_a, dist_nm, hip):
    """The motor joint at rest: spring torque = motor torque + disturbance; the output angle
    carries the spring's and the two hip servos' compliance in series."""
    rig = SeaRig(bench)
    rig.reset(hip)

    class Const:
        w_hat = 0.0

        def step(self, r, tau_s, w, q):
            self.last = (tau_s, w, q)
            return current_a

    c = Const()
    out = rig.run(
        c, lambda t: 0.0, duration_s=3.0, hip=lambda t: hip, disturbance=lambda t: dist_nm
    )
    tau = KT_N * current_a + dist_nm
    assert out[-1, 2] == pytest.approx(tau, rel=1e-4)  # 3 s = 8.7 decay times
    tau_s, w, q = c.last
    assert abs(w) < 1e-3  # rad/s, at rest (the first swing peaks near tau / k * omega ~ 1)
    # q = tau (1/k + 1/(2 kp)): each hip servo takes half the spring's pull
    assert q == pytest.approx(tau * (1 / 300.0 + 1 / (2 * 5000.0)), rel=1e-3)


def test_current_step_rings_at_the_known_plants_frequency(bench):
    """Free response of the rotor on the spring: ``omega = sqrt(k_eff / J)``, ``J`` the reflected
    rotor inertia ``J_rotor N^2`` (sim/exo.py), ``k_eff`` the spring in series with the hips."""
    rig = SeaRig(bench)
    rig.reset()

    class Const:
        w_hat = 0.0

        def step(self, *a):
            return 1.0

    out = rig.run(Const(), lambda t: 0.0, duration_s=1.0)
    t, y = out[:, 0], out[:, 2] - KT_N
    s = np.flatnonzero(np.diff(np.sign(y)) != 0)
    tc = t[s] - y[s] * (t[s + 1] - t[s]) / (y[s + 1] - y[s])
    omega = math.pi / np.mean(np.diff(tc))
    J = X.ROTOR_INERTIA_KG_M2 * X.GEAR_RATIO**2
    k_eff = 1.0 / (1.0 / 300.0 + 1.0 / (2 * 5000.0))
    assert omega == pytest.approx(math.sqrt(k_eff / J), rel=0.015)
    assert 0 < y.max() < KT_N  # damped: the first peak stays below twice the final torque


# -- the sine fit ----------------------------------------------------------------------------


class FakeRig:
    """Returns a synthetic record of ``offset + G amp sin(w t + phi)`` (and a transient before
    the fit's window); records how it was driven."""

    def __init__(self, gain, phase, *, dt=0.001, noise=0.0, spike_at_window_start=0.0):
        self.gain, self.phase, self.dt = gain, phase, dt
        self.noise, self.spike = noise, spike_at_window_start
        self.log = []

    def reset(self, hip0: float = 0.0) -> None:
        self.log.append("reset")

    def run(self, controller, reference, *, duration_s, hip=None, disturbance=None):
        self.log.append(("run", controller.resets, duration_s, hip, disturbance))
        self.reference, self.duration = reference, duration_s
        f, periods = self.freq, self.periods
        t0 = duration_s - periods / f
        k0 = int(math.ceil(t0 / self.dt))
        t = np.concatenate([np.arange(k0) * self.dt, [t0], t0 + self.dt * np.arange(1, 4000)])
        t = t[t < duration_s]
        w = 2 * math.pi * f
        r = np.array([reference(x) for x in t])
        mean = r[t >= t0].mean()
        y = mean + self.gain * self.amp * np.sin(w * t + self.phase)
        y[t < t0] = 123.0  # a transient the fit must leave out
        y += self.noise * np.random.default_rng(0).standard_normal(len(t))
        y[t == t0] += self.spike
        self.t, self.y = t, y
        return np.column_stack([t, r, y, np.zeros_like(t), np.zeros_like(t)])


def test_sine_fit_defaults_and_closed_form():
    rig = FakeRig(0.8, -0.6)
    rig.freq, rig.periods, rig.amp = 5.0, 6, 2.0
    c = Recorder(rig)
    g, ph = sine_gain(rig, c, 5.0)
    assert g == pytest.approx(0.8, rel=1e-9) and ph == pytest.approx(-0.6, abs=1e-9)
    # reset (rig and controller) before the run; 0.3 s to settle, then 6 periods
    assert rig.log[0] == "reset" and rig.log[1][:3] == ("run", 1, 0.3 + 6 / 5.0)
    assert rig.log[1][3:] == (None, None)  # hips held, no disturbance
    w = 2 * math.pi * 5.0
    for x in (0.0, 0.01, 0.37):
        assert rig.reference(x) == 5.0 + 2.0 * math.sin(w * x)


def test_sine_fit_arguments():
    rig = FakeRig(1.1, 0.4)
    rig.freq, rig.periods, rig.amp = 20.0, 3, 0.5
    g, ph = sine_gain(rig, Recorder(rig), 20.0, offset_nm=1.0, amp_nm=0.5, periods=3, settle_s=0.1)
    assert g == pytest.approx(1.1, rel=1e-9) and ph == pytest.approx(0.4, abs=1e-9)
    assert rig.duration == 0.1 + 3 / 20.0
    assert rig.reference(0.01) == 1.0 + 0.5 * math.sin(2 * math.pi * 20.0 * 0.01)


def test_sine_fit_window_is_the_last_periods_including_its_first_sample():
    rig = FakeRig(0.9, 0.2, dt=0.01, noise=0.05, spike_at_window_start=1.0)
    rig.freq, rig.periods, rig.amp = 5.0, 6, 2.0
    g, ph = sine_gain(rig, Recorder(rig), 5.0)
    # independent fit: the normal equations over t >= t_end - 6 periods
    t0 = rig.duration - 6 / 5.0
    m = rig.t >= t0
    w = 2 * math.pi * 5.0
    A = np.column_stack([np.sin(w * rig.t[m]), np.cos(w * rig.t[m]), np.ones(m.sum())])
    s, c, _ = np.linalg.solve(A.T @ A, A.T @ rig.y[m])
    assert g == pytest.approx(math.hypot(s, c) / 2.0, rel=1e-9)
    assert ph == pytest.approx(math.atan2(c, s), abs=1e-9)


# -- the bandwidth sweep ---------------------------------------------------------------------


def _patched(monkeypatch, gain):
    seen = []

    def fake(rig, controller, f):
        seen.append(f)
        return gain(f), -0.01 * f

    monkeypatch.setattr(TB, "sine_gain", fake)
    return seen


def _interp(rows):
    lim = 1 / math.sqrt(2)
    for (f0, g0, _), (f1, g1, _) in zip(rows, rows[1:], strict=False):
        if g0 >= lim > g1:
            x = (g0 - lim) / (g0 - g1)
            return f0 * (f1 / f0) ** x
    return float("nan")


def test_bandwidth_of_a_first_order_lag(monkeypatch):
    fc = 40.0
    seen = _patched(monkeypatch, lambda f: 1 / math.sqrt(1 + (f / fc) ** 2))
    bw, rows = bandwidth_hz(None, None)
    freqs = np.geomspace(1.0, 150.0, 16)  # the documented default sweep
    assert seen == pytest.approx(list(freqs), rel=1e-15) and len(seen) == 16
    assert [r[0] for r in rows] == seen
    assert [r[2] for r in rows] == [-0.01 * f for f in seen]
    assert bw == pytest.approx(_interp(rows), rel=1e-12)
    assert bw == pytest.approx(fc, rel=0.05)  # a first-order lag's -3 dB point is its corner
    seen = _patched(monkeypatch, lambda f: 1 / math.sqrt(1 + (f / fc) ** 2))
    bw2, rows2 = bandwidth_hz(None, None, f_lo=10.0, f_hi=80.0, n=5)
    assert seen == pytest.approx(list(np.geomspace(10.0, 80.0, 5)), rel=1e-15)
    assert bw2 == pytest.approx(_interp(rows2), rel=1e-12)


def test_bandwidth_is_nan_when_the_gain_never_falls_below_3_db(monkeypatch):
    _patched(monkeypatch, lambda f: 1.0)
    bw, rows = bandwidth_hz(None, None)
    assert math.isnan(bw) and len(rows) == 16
    # a plateau exactly at -3 dB does not fall below it
    lim = 1 / math.sqrt(2)
    _patched(monkeypatch, lambda f: 1.0 if f < 20.0 else lim)
    bw, _ = bandwidth_hz(None, None)
    assert math.isnan(bw)


def test_bandwidth_at_a_sweep_point_exactly_at_3_db_is_that_point(monkeypatch):
    freqs = np.geomspace(1.0, 150.0, 16)
    lim = 1 / math.sqrt(2)
    f_at = float(freqs[9])
    _patched(monkeypatch, lambda f: 1.0 if f < f_at else (lim if f == f_at else 0.3))
    bw, _ = bandwidth_hz(None, None)
    assert bw == pytest.approx(f_at, rel=1e-14)
    # the first crossing counts, not a later one after a recovery
    _patched(monkeypatch, lambda f: 0.5 if 5.0 < f < 10.0 else (1.0 if f < 60.0 else 0.1))
    bw, rows = bandwidth_hz(None, None)
    assert 3.0 < bw < 10.0 and bw == pytest.approx(_interp(rows), rel=1e-12)
