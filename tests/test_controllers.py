"""Controller cascade: IMU, estimator, law, payload gains, rates, safety, motor model."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import scipy.signal as sig
from hypothesis import given, settings
from hypothesis import strategies as st

from exolift.controllers.cascade import ABLATIONS, LOG_COLUMNS, ExoController
from exolift.controllers.estimation import ComplementaryFilter, FilteredDerivative, TrunkEstimator
from exolift.controllers.imu import ImuConfig, ImuModel, tilt_from_accel
from exolift.controllers.law import (
    AdaptivePolicy,
    LawParams,
    PayloadGains,
    StaticPolicy,
    assistance_torque,
    calibrate_payload_gains,
    draw_targets,
    sigmoid,
    tune_k_theta,
    tune_k_v,
    upper_body_gravity,
)
from exolift.controllers.rates import RateError, Rates
from exolift.controllers.safety import FaultLog, SafetyLimits, TorqueLimiter, Watchdog
from exolift.controllers.sea import MotorModel, MotorParams
from exolift.errors import ExoliftError
from exolift.sim.exo import exo_spec

# ---------------------------------------------------------------- IMU axis and sign, in MuJoCo


@pytest.fixture(scope="module")
def tilt_bench(mean_subject):
    spec = exo_spec(mean_subject)
    spec.delete(spec.joint("belt_free"))
    model = spec.compile()
    return model, mujoco.MjData(model)


@pytest.mark.parametrize("theta", [-0.3, 0.0, 0.5, 1.2])
def test_imu_axis_and_sign_from_mujoco(tilt_bench, theta):
    model, data = tilt_bench
    mujoco.mj_resetData(model, data)
    j = model.joint("trunk_hinge")
    data.qpos[j.qposadr[0]] = theta  # flexion +
    data.qvel[j.dofadr[0]] = 0.7  # bending further forward = lowering
    data.qacc[:] = 0.0  # no angular acceleration: mj_inverse evaluates the sensors at qacc
    mujoco.mj_inverse(model, data)
    gyro = data.sensor("imu_gyro").data
    accel = data.sensor("imu_accel").data
    est = TrunkEstimator(0.01)
    th, thd, _ = est.update(gyro, accel)
    assert thd == pytest.approx(0.7, abs=1e-9)  # thd > 0 while lowering (paper's convention)
    # at t=0 the joint velocity adds centripetal acceleration; compare with gravity + it
    r = np.linalg.norm(data.site("imu").xpos - data.xanchor[j.id])
    centripetal = 0.7**2 * r
    assert abs(th - theta) < math.atan(centripetal / 9.81) + 1e-6
    data.qvel[:] = 0
    mujoco.mj_inverse(model, data)
    th0 = tilt_from_accel(data.sensor("imu_accel").data[0], data.sensor("imu_accel").data[2])
    assert th0 == pytest.approx(theta, abs=1e-9)


# ---------------------------------------------------------------- IMU noise model


def test_ideal_imu_returns_true_signals_exactly():
    imu = ImuModel(ImuConfig.ideal(), rate_hz=100, rng=np.random.default_rng(0))
    rng = np.random.default_rng(1)
    for _ in range(50):
        g, a = rng.normal(size=3), rng.normal(size=3) * 9
        gm, am = imu.sample(g, a)
        assert gm == g.tolist() and am == a.tolist()


def test_imu_white_noise_bias_and_drift_statistics():
    rate = 200.0
    # white noise only: per-sample std = density * sqrt(rate)
    cfg = ImuConfig(0.01, (0, 0, 0), 0, 0, 0.02, (0, 0, 0), 0, 0)
    imu = ImuModel(cfg, rate_hz=rate, rng=np.random.default_rng(2))
    s = np.array([sum(imu.sample([0, 0, 0], [0, 0, 0]), []) for _ in range(20000)])
    assert s[:, :3].std(axis=0) == pytest.approx([0.01 * math.sqrt(rate)] * 3, rel=0.03)
    assert s[:, 3:].std(axis=0) == pytest.approx([0.02 * math.sqrt(rate)] * 3, rel=0.03)
    # fixed bias only
    cfg = ImuConfig(0, (0.01, -0.02, 0.03), 0, 0, 0, (0.1, 0, 0), 0, 0)
    imu = ImuModel(cfg, rate_hz=rate, rng=np.random.default_rng(2))
    g, a = imu.sample([1.0, 2.0, 3.0], [0.0, 0.0, 9.81])
    assert g == pytest.approx([1.01, 1.98, 3.03], abs=1e-15) and a[0] == pytest.approx(0.1)
    # random walk only: variance of the bias after n samples = walk^2 * n / rate
    walk, n, runs = 0.05, 400, 300
    ends = []
    for seed in range(runs):
        imu = ImuModel(
            ImuConfig(0, (0, 0, 0), 0, walk, 0, (0, 0, 0), 0, 0),
            rate_hz=rate,
            rng=np.random.default_rng(seed),
        )
        for _ in range(n):
            g, _ = imu.sample([0, 0, 0], [0, 0, 0])
        ends.append(g[1])
    assert np.var(ends) == pytest.approx(walk**2 * (n - 1) / rate, rel=0.2)


def test_imu_is_seeded():
    a = ImuModel(ImuConfig(), rate_hz=100, rng=np.random.default_rng(7))
    b = ImuModel(ImuConfig(), rate_hz=100, rng=np.random.default_rng(7))
    c = ImuModel(ImuConfig(), rate_hz=100, rng=np.random.default_rng(8))
    xa = [a.sample([0, 0, 0], [0, 0, 9.8]) for _ in range(10)]
    assert xa == [b.sample([0, 0, 0], [0, 0, 9.8]) for _ in range(10)]
    assert xa != [c.sample([0, 0, 0], [0, 0, 9.8]) for _ in range(10)]


# ---------------------------------------------------------------- estimator


@pytest.mark.parametrize("dt", [0.01, 0.002])
def test_filtered_derivative_matches_scipy_bilinear(dt):
    tau = 0.3
    # independent discretisation: scipy's bilinear transform of s / (tau s + 1)
    bz, az, _ = sig.cont2discrete(([1.0, 0.0], [tau, 1.0]), dt, method="bilinear")
    t = np.arange(0, 3, dt)
    x = np.sin(2 * np.pi * 0.8 * t) + 0.3 * t**2
    f = FilteredDerivative(tau, dt)
    f.reset(0.0)
    y = np.array([f.update(v) for v in x])
    y_ref = sig.lfilter(np.ravel(bz), az, x)
    np.testing.assert_allclose(y, y_ref, atol=1e-10)


def test_filtered_derivative_time_constant_and_corner():
    tau, dt = 0.3, 0.01
    f = FilteredDerivative(tau, dt)
    # ramp input of slope 1: output approaches 1 as 1 - exp(-t/tau)
    t = np.arange(1, 300) * dt
    y = np.array([f.update(v) for v in t])
    k63 = np.argmax(y >= 1 - math.exp(-1))
    assert t[k63] - dt == pytest.approx(tau, abs=1.5 * dt)
    assert y[-1] == pytest.approx(1.0, abs=1e-3)
    # sine at the corner 1/(2 pi tau): gain (1/tau)/sqrt(2), phase +45 deg
    w = 1 / tau
    f.reset(0.0)
    t = np.arange(0, 40, dt)
    y = np.array([f.update(math.sin(w * v)) for v in t])
    m = t > 20
    A = np.column_stack([np.sin(w * t[m]), np.cos(w * t[m])])
    (s, c), *_ = np.linalg.lstsq(A, y[m], rcond=None)
    assert math.hypot(s, c) == pytest.approx(1 / tau / math.sqrt(2), rel=2e-3)
    assert math.degrees(math.atan2(c, s)) == pytest.approx(45.0, abs=0.5)


def test_complementary_filter_recursion_and_convergence_under_noise_and_bias():
    dt, alpha = 0.01, 0.98
    cf = ComplementaryFilter(alpha, dt)
    cf.reset(0.0)
    # one step by hand
    assert cf.update(0.5, 0.2) == pytest.approx(alpha * (0 + dt * 0.5) + (1 - alpha) * 0.2)
    # trunk at a constant tilt, IMU with gyro bias and noise: converges to the tilt within
    # tau_c * bias plus noise
    theta_true = 0.8
    bias = 0.01
    imu = ImuModel(
        ImuConfig(2e-4, (0, bias, 0), 0, 0, 2e-3, (0, 0, 0), 0, 0),
        rate_hz=1 / dt,
        rng=np.random.default_rng(3),
    )
    est = TrunkEstimator(dt)
    g_true = [0.0, 0.0, 0.0]
    a_true = [-9.81 * math.sin(theta_true), 0.0, 9.81 * math.cos(theta_true)]
    est.update(*imu.sample(g_true, [0, 0, 9.81]))  # starts upright (theta 0)
    out = [est.update(*imu.sample(g_true, a_true))[0] for _ in range(1000)]
    tau_c = alpha * dt / (1 - alpha)
    assert np.mean(out[-200:]) == pytest.approx(theta_true + tau_c * bias, abs=2e-3)
    assert abs(out[-1] - theta_true) < 0.01


# ---------------------------------------------------------------- the law


def _law_reference(theta, thd, thdd, k_theta, k_v, alpha_e, omega_e, a_e, eps):
    """Independent implementation (numpy, the paper's formula)."""
    x = alpha_e * ((thd / omega_e) ** 2 + (thdd / a_e) ** 2 - 1)
    sigma = 0.5 * (1 + np.tanh(x / 2))
    return k_theta * theta - k_v * sigma * thd * np.sqrt(thd**2 + eps)


def test_law_value_by_hand():
    p = LawParams(k_theta=20.0, k_v=4.0, alpha_e=2.0, omega_e=0.5, a_e=2.0, eps=0.01)
    # theta=1, thd=-1 (lifting), thdd=0: x = 2*(4 + 0 - 1) = 6
    tau = assistance_torque(1.0, -1.0, 0.0, p)
    assert tau == pytest.approx(20.0 + 4.0 / (1 + math.exp(-6)) * 1.0 * math.sqrt(1.01), rel=1e-12)


@settings(max_examples=300, deadline=None)
@given(
    st.floats(-1.0, 2.5),
    st.floats(-5, 5),
    st.floats(-30, 30),
    st.floats(0, 60),
    st.floats(0, 20),
    st.floats(0, 20),
    st.floats(0.05, 5),
    st.floats(0.1, 20),
    st.floats(1e-6, 1),
)
def test_law_against_independent_implementation(theta, thd, thdd, kt, kv, ae, we, aa, eps):
    p = LawParams(kt, kv, ae, we, aa, eps)
    ref = _law_reference(theta, thd, thdd, kt, kv, ae, we, aa, eps)
    assert assistance_torque(theta, thd, thdd, p) == pytest.approx(ref, rel=1e-9, abs=1e-9)
    assert assistance_torque(theta, thd, thdd, p, velocity_term=False) == pytest.approx(
        kt * theta, rel=1e-12
    )


def test_sigmoid_limits_and_symmetry():
    assert sigmoid(0.0) == 0.5
    assert sigmoid(800.0) == 1.0 and sigmoid(-800.0) == 0.0  # no overflow
    for x in (0.3, 2.0, 7.0):
        assert sigmoid(x) + sigmoid(-x) == pytest.approx(1.0, abs=1e-15)


def test_law_gate_quasi_static_negligible_lifting_raises_lowering_lowers():
    p = LawParams()
    theta = 1.0
    static = assistance_torque(theta, 0.02, 0.05, p)
    assert abs(static - p.k_theta * theta) < 1e-3 * p.k_theta * theta
    assert assistance_torque(theta, -1.5, 0.0, p) > p.k_theta * theta + 5  # lifting: more
    assert assistance_torque(theta, 1.5, 0.0, p) < p.k_theta * theta - 5  # lowering: less


def test_default_gains_follow_the_tuning_rule(mean_subject):
    from exolift.sim.scene import SceneConfig, build_model

    model, _ = build_model(mean_subject, SceneConfig(boxes=()))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    m, r = upper_body_gravity(model, data)
    k_theta = tune_k_theta(m, r)
    assert LawParams().k_theta == pytest.approx(k_theta, rel=0.01)
    # k_theta * 90 deg is 30 % of m g r
    assert LawParams().k_theta * math.pi / 2 == pytest.approx(0.3 * m * 9.81 * r, rel=0.01)
    assert LawParams().k_v == pytest.approx(tune_k_v(LawParams().k_theta), rel=0.01)


# ---------------------------------------------------------------- payload gains


def test_calibration_closed_form():
    cal = calibrate_payload_gains(30.0, 40.0, targets_nm=(12.0, 24.0), medium_fraction=0.73)
    assert cal.gains.light == pytest.approx(0.4)
    assert cal.gains.heavy == pytest.approx(0.6)
    assert cal.gains.medium == pytest.approx(0.4 + 0.73 * 0.2)
    base = calibrate_payload_gains(30.0, 40.0, targets_nm=(12.0, 24.0))
    assert base.gains.medium == pytest.approx(0.5)


def test_calibration_targets_drawn_from_the_papers_distributions():
    rng = np.random.default_rng(11)
    draws = np.array([draw_targets(rng) for _ in range(20000)])
    assert draws[:, 1].mean() == pytest.approx(24.0, abs=0.03)
    assert draws[:, 1].std() == pytest.approx(1.0, rel=0.05)
    assert draws[:, 0].min() >= 10.0  # clipped to the device's range
    assert np.median(draws[:, 0]) == pytest.approx(10.8, abs=0.04)
    a = calibrate_payload_gains(20, 30, rng=np.random.default_rng(5))
    b = calibrate_payload_gains(20, 30, rng=np.random.default_rng(5))
    assert a == b
    with pytest.raises(ExoliftError):
        calibrate_payload_gains(0.0, 30.0, targets_nm=(10, 20))


def test_policies():
    g = PayloadGains(0.4, 0.55, 0.8)
    ad = AdaptivePolicy(g)
    assert [ad.gain(k) for k in (0, 1, 2, -1)] == [0.4, 0.55, 0.8, 0.4]
    assert AdaptivePolicy(g, fallback="medium").gain(-1) == 0.55
    st_ = StaticPolicy(g, "heavy")
    assert {st_.gain(k) for k in (-1, 0, 1, 2)} == {0.8}


# ---------------------------------------------------------------- rates


def test_rates_validation():
    r = Rates.for_timestep(0.001)
    assert (r.every("sea_hz"), r.every("mid_hz"), r.every("imu_hz")) == (1, 10, 10)
    Rates(physics_hz=2000, sea_hz=2000, imu_hz=400, mid_hz=200, perception_hz=10).validate(0.0005)
    bad = [
        dict(sea_hz=1500),  # not a divisor
        dict(sea_hz=500),  # too slow
        dict(mid_hz=300),  # not a divisor
        dict(imu_hz=-1),
        dict(perception_hz=200, mid_hz=100),
    ]
    for kw in bad:
        with pytest.raises(RateError) as e:
            Rates(**kw).validate(0.001)
        assert "\n" not in str(e.value)
    with pytest.raises(ExoliftError, match="physics_hz"):
        Rates(physics_hz=1000).validate(0.002)
    with pytest.raises(ExoliftError, match="1000"):
        ExoController(physics_dt=0.002)  # 500 Hz physics cannot host a 1 kHz SEA loop


# ---------------------------------------------------------------- motor model and safety


@settings(max_examples=300, deadline=None)
@given(
    st.floats(allow_nan=True, allow_infinity=True), st.floats(allow_nan=True, allow_infinity=True)
)
def test_motor_limits_power_envelope(i_cmd, omega):
    m = MotorModel()
    i, flags = m.limit(i_cmd, omega)
    assert math.isfinite(i) and abs(i) <= 12.0
    if math.isfinite(omega):
        assert abs(3.6 * i * omega) <= 120.0 * (1 + 1e-12)
        if abs(omega) >= 220 / 36:
            assert i * omega <= 0


def test_power_envelope_value():
    m = MotorModel(MotorParams())
    i, flags = m.limit(10.0, 4.0)  # 36 Nm * 4 rad/s = 144 W > 120 W
    assert i == pytest.approx(120.0 / (3.6 * 4.0)) and flags
    assert m.limit(10.0, 1.0) == (10.0, 0)
    assert m.limit(20.0, 0.0)[0] == 12.0


def test_torque_and_rate_limits_logged():
    log = FaultLog()
    lim = TorqueLimiter(SafetyLimits(max_torque_nm=30, max_torque_rate_nm_s=300), log, 0.001)
    out = [lim(k * 0.001, 50.0) for k in range(200)]
    assert out[0] == pytest.approx(0.3) and out[99] == pytest.approx(30.0)
    assert max(out) == 30.0
    causes = {f["cause"]: f for f in log.faults}
    assert causes["torque_rate_limit"]["time_s"] == 0.0
    assert causes["torque_rate_limit"]["end_time_s"] == pytest.approx(0.1, abs=1.5e-3)
    assert causes["torque_limit"]["value"] == 50.0 and causes["torque_limit"]["end_time_s"] is None


def test_watchdog_ramp_timing():
    lim = SafetyLimits(ramp_down_s=0.3, ramp_up_s=1.0, recover_after_s=0.2)
    log = FaultLog()
    wd = Watchdog(lim, log)
    dt = 0.001
    scales = []
    for k in range(3000):
        t = k * dt
        bad = {"imu": "non_finite"} if 0.5 <= t < 1.0 else {}
        scales.append(wd.update(t, bad))
    s = np.array(scales)
    t = np.arange(3000) * dt
    assert s[t < 0.5].min() == 1.0
    # linear ramp down over 0.3 s from 0.5 s
    assert s[int(0.65 / dt)] == pytest.approx(0.5, abs=5e-3)
    assert s[int(0.81 / dt)] == 0.0
    # zero until 0.2 s after recovery, then up over 1 s
    assert s[int(1.19 / dt)] == 0.0
    assert s[int(1.7 / dt)] == pytest.approx(0.5, abs=5e-3)
    assert s[int(2.25 / dt)] == 1.0
    (ep,) = log.faults
    assert (
        ep["cause"] == "non_finite:imu"
        and ep["time_s"] == 0.5
        and ep["end_time_s"] == pytest.approx(1.0)
    )


# ---------------------------------------------------------------- the cascade


def _sensors(theta=0.5, thd=0.0, defl=0.0, vel=0.0):
    return {
        "imu_gyro": [0.0, thd, 0.0],
        "imu_accel": [-9.81 * math.sin(theta), 0.0, 9.81 * math.cos(theta)],
        "sea_deflection": defl,
        "motor_velocity": vel,
    }


def test_cascade_rates_log_columns_and_parameters():
    c = ExoController(
        physics_dt=0.001, imu_config=ImuConfig.ideal(), payload_gains=PayloadGains(0.5, 0.6, 0.7)
    )
    for k in range(105):
        c.step(k * 0.001, _sensors(0.5))
    log = c.log_arrays()
    assert set(LOG_COLUMNS) <= set(log) and len(log["time_s"]) == 105  # one row per SEA tick
    assert log["theta_est_rad"][-1] == pytest.approx(0.5, abs=1e-12)
    assert log["tau_cmd_nm"][-1] == pytest.approx(LawParams().k_theta * 0.5, rel=1e-9)
    assert log["k_pyl"][-1] == 0.5  # adaptive, no class yet -> light
    c.set_payload_class(2)
    for k in range(105, 120):
        c.step(k * 0.001, _sensors(0.5))
    log = c.log_arrays()
    # the mid-level law runs every 10th tick: k_pyl changes at tick 110
    assert log["k_pyl"][109] == 0.5 and log["k_pyl"][110] == 0.7
    p = c.parameters()
    for key in (
        "k_theta",
        "k_v",
        "alpha_e",
        "omega_e",
        "a_e",
        "eps",
        "k_pyl",
        "pid",
        "dob",
        "rates_hz",
        "ablations",
    ):
        assert key in p
    assert p["k_pyl"] == {"light": 0.5, "medium": 0.6, "heavy": 0.7}
    with pytest.raises(ExoliftError):
        c.set_payload_class(3)
    with pytest.raises(ExoliftError):
        ExoController(physics_dt=0.001, ablations=("nope",))


def test_cascade_ablations():
    kw = dict(
        physics_dt=0.001, imu_config=ImuConfig.ideal(), payload_gains=PayloadGains(0.5, 0.5, 0.5)
    )
    s = _sensors(0.5, thd=-1.5)
    outs = {}
    for abl in ((), ("velocity_term",), ("payload_gain",), ("sea",), ("dob",)):
        c = ExoController(ablations=abl, **kw)
        c.step(0.0, s)
        outs[abl] = c
    full = outs[()]
    assert outs[("velocity_term",)].tau_cmd == pytest.approx(LawParams().k_theta * 0.5)
    assert full.tau_cmd > outs[("velocity_term",)].tau_cmd
    assert outs[("payload_gain",)].k_pyl == 1.0 and full.k_pyl == 0.5
    ideal = outs[("sea",)]
    assert ideal.output_kind == "ideal_hip_torque_nm" and ideal.motor_current == 0.0
    assert ideal.output == pytest.approx(ideal.tau_ref)
    assert outs[("dob",)].sea.dob is False and full.sea.dob is True
    assert set(ABLATIONS) == {"dob", "velocity_term", "payload_gain", "sea"}


def test_cascade_watchdog_on_missing_stale_nonfinite():
    lim = SafetyLimits(ramp_down_s=0.3, recover_after_s=0.2, ramp_up_s=1.0)
    c = ExoController(physics_dt=0.001, imu_config=ImuConfig.ideal(), limits=lim)
    dt = 0.001
    ref = []
    for k in range(1500):
        t = k * dt
        s = _sensors(0.8)
        if 0.5 <= t < 0.7:
            s["imu_gyro"] = [float("nan")] * 3
        elif 0.7 <= t < 0.8:
            del s["imu_accel"]
        elif 0.8 <= t < 0.9:
            s["imu_stamp_s"] = 0.79  # frozen samples
        c.step(t, s)
        ref.append(c.tau_ref)
    ref = np.array(ref)
    full = LawParams().k_theta * 0.8
    assert ref[499] == pytest.approx(full, rel=1e-6)
    assert ref[int(0.65 / dt)] == pytest.approx(full * 0.5, rel=0.02)  # ramp down over 0.3 s
    assert abs(ref[int(0.95 / dt)]) < 1e-9
    causes = [f["cause"] for f in c.faults]
    assert {"non_finite:imu", "missing:imu", "stale:imu"} <= set(causes)
    stale = next(f for f in c.faults if f["cause"] == "stale:imu")
    assert stale["time_s"] == pytest.approx(0.84, abs=1.1e-2)  # 50 ms after the last sample
    assert ref[-1] > 0.0  # back up after recovery


#: Any sensor values, NaN and infinities included: (gyro, accel, deflection, motor speed) ticks.
_SENSOR_SEQ = st.lists(
    st.tuples(
        st.floats(allow_nan=True, allow_infinity=True),
        st.floats(allow_nan=True, allow_infinity=True),
        st.floats(allow_nan=True, allow_infinity=True),
        st.floats(allow_nan=True, allow_infinity=True),
    ),
    min_size=1,
    max_size=40,
)


def _drive(c, seq):
    """Step the cascade ``c`` through ``seq``'s sensor ticks at 1 kHz: ``(output, speed)``."""
    for k, (g, a, d, v) in enumerate(seq):
        out = c.step(
            k * 0.001,
            {
                "imu_gyro": [g, g, g],
                "imu_accel": [a, 0.0, a],
                "sea_deflection": d,
                "motor_velocity": v,
            },
        )
        yield out, v


@settings(max_examples=200, deadline=None)
@given(_SENSOR_SEQ, st.sampled_from([(), ("sea",), ("dob",)]))
def test_cascade_output_finite_and_within_limits_whatever_the_inputs(seq, abl):
    # the ideal actuator: the power envelope is checked against the true speed here; with the
    # class-value motor the driver limits power on its encoder's speed, a tick behind
    # (test_cascade_with_the_class_value_motor_stays_finite_and_within_current)
    c = ExoController(physics_dt=0.001, ablations=abl, log=False, motor=MotorParams.ideal())
    for out, v in _drive(c, seq * 3):
        assert math.isfinite(out)
        if abl == ("sea",):
            assert abs(out) <= 30.0
        else:
            assert abs(out) <= 12.0
            if math.isfinite(v):
                assert abs(out * 3.6 * v) <= 120.0 * (1 + 1e-9)
        assert abs(c.tau_ref) <= 30.0


@settings(max_examples=40, deadline=None)
@given(seq=_SENSOR_SEQ, abl=st.sampled_from([(), ("dob",), ("velocity_term",)]))
def test_cascade_with_the_class_value_motor_stays_finite_and_within_current(seq, abl):
    """The default (class-value) motor under any sensor values: finite, within its current
    limit, the torque reference within the device's limit (friction and cogging of absurd
    speeds and angles must not raise)."""
    c = ExoController(physics_dt=0.001, ablations=abl, log=False)
    for out, _ in _drive(c, seq * 3):
        assert math.isfinite(out) and abs(out) <= 12.0
        assert abs(c.tau_ref) <= 30.0


def test_a_safe_stop_survives_ticks_at_the_same_time_stamp():
    """The driver's Safe Stop 1 ramps by the time since its last tick; ticks repeated at one
    time stamp (a frozen simulation, `exolift bench` stepping the cascade on one state) advance
    nothing and must not divide by zero. On the SEA bench a 0.2 rad motor angle winds the
    spring to 300 Nm/rad x 0.2 rad = 60 Nm: over-torque, a cut, and the stop."""
    import mujoco

    from exolift.controllers.imu import ImuConfig
    from exolift.controllers.testbench import sea_bench

    m = sea_bench()
    d = mujoco.MjData(m)
    d.qpos[m.jnt_qposadr[m.joint("motor").id]] = 0.2
    mujoco.mj_forward(m, d)
    c = ExoController(physics_dt=m.opt.timestep, imu_config=ImuConfig.ideal())
    c.bind(m)
    outs = [c.step_mujoco(m, d) for _ in range(100)]  # data.time never moves
    assert all(math.isfinite(o) and abs(o) <= c.sea.motor.imax for o in outs)
    assert any(f["cause"] == "detect:over_torque" for f in c.faults)
