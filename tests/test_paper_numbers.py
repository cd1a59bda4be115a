"""The numbers the product runs with, each pinned to its documented source, and checked against
a closed form where one exists.

Sources: the paper (/work/shared/paper/, cited by line of its LaTeX), docs/controllers.md (the
tables "Mid-level law and its tuning", "SEA torque loop", "Safety", "Fault injection and
monitors"), and the comments next to the constants. Every test here is independent of the
physics: it builds the controller objects with their defaults and computes what they must do
by hand (numpy / scipy, not the code under test). Issue 17 part 7: each of these kills a
mutant that survived the whole suite (named in the test's docstring).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal as sig

from exolift.controllers import estimation, rates, safety
from exolift.controllers.cascade import ExoController
from exolift.controllers.imu import ImuConfig
from exolift.controllers.law import (
    MEDIUM_FRACTION_BASELINE,
    MEDIUM_FRACTION_VALIDATION,
    TARGET_LOW_NM,
    TARGET_STRONG_NM,
    TORQUE_RANGE_NM,
    LawParams,
    PaperLaw,
    PayloadGains,
    assistance_torque,
    calibrate_payload_gains,
    policy_for_condition,
    tune_k_theta,
    tune_k_v,
    velocity_gate,
)
from exolift.controllers.safety import FaultLog, SafetyLimits, TorqueLimiter, Watchdog
from exolift.controllers.sea import (
    CURRENT_LIMIT,
    POWER_LIMIT,
    MotorParams,
    SeaController,
    SeaGains,
    SeaParams,
)

PAPER = "paper (/work/shared/paper)"
DOCS = "docs/controllers.md"

# ------------------------------------------------------------------ defaults vs their sources

#: (object, field, documented value, source). One test each (the id names the source).
DEFAULTS = [
    # the mid-level law: docs/controllers.md "Mid-level law and its tuning", law.py docstring
    (LawParams(), "k_theta", 26.3, f"{DOCS} law table: 30 % of 137.8 Nm at 90 deg"),
    (LawParams(), "k_v", 5.5, f"{DOCS} law table: 30 % of k_theta pi/2 at 1.5 rad/s"),
    (LawParams(), "alpha_e", 4.0, f"{DOCS} law table: gate 1.8 % at rest"),
    (LawParams(), "omega_e", 0.5, f"{DOCS} law table: ellipse, rad/s"),
    (LawParams(), "a_e", 2.0, f"{DOCS} law table: ellipse, rad/s^2"),
    (LawParams(), "eps", 0.01, f"{DOCS} law table: smoothing below 0.1 rad/s"),
    # payload gains: docs "k_pyl light / medium / heavy (default all 1)" (cascade docstring)
    (PayloadGains(), "light", 1.0, "cascade.py ExoController docstring: default all 1"),
    (PayloadGains(), "medium", 1.0, "cascade.py ExoController docstring: default all 1"),
    (PayloadGains(), "heavy", 1.0, "cascade.py ExoController docstring: default all 1"),
    # the safety layer: paper l.150 (nominal 30 Nm), l.229 (10-30 Nm); docs "Safety"
    (SafetyLimits(), "max_torque_nm", 30.0, f"{PAPER} l.150/l.229: 30 Nm, the device's range"),
    (SafetyLimits(), "max_torque_rate_nm_s", 300.0, f"{DOCS} Safety: +-300 Nm/s"),
    (SafetyLimits(), "stale_timeout_s", 0.05, f"{DOCS} Safety: stamp older than 50 ms"),
    (SafetyLimits(), "ramp_down_s", 0.3, f"{DOCS} Safety: ramps to 0 over 0.3 s"),
    (SafetyLimits(), "ramp_up_s", 1.0, f"{DOCS} Safety: ramps back over 1 s"),
    (SafetyLimits(), "recover_after_s", 0.2, f"{DOCS} Safety: after 0.2 s of good data"),
    # the SEA loop: docs "SEA torque loop (1 kHz)"
    (SeaGains(), "kp", 6.0, f"{DOCS} SEA: kp = 6"),
    (SeaGains(), "ki", 20.0, f"{DOCS} SEA: ki = 20 /s"),
    (SeaGains(), "kd", 0.048, f"{DOCS} SEA: kd = 0.048 s"),
    (SeaGains(), "d_cutoff_hz", 80.0, f"{DOCS} SEA: derivative filtered at 80 Hz"),
    (SeaGains(), "d_setpoint_weight", 0.0, f"{DOCS} SEA: derivative on the measurement"),
    (SeaGains(), "feedforward", 1.0, f"{DOCS} SEA: feed-forward tau_ref, DC gain 1"),
    (SeaGains(), "dob_cutoff_hz", 25.0, f"{DOCS} SEA: DOB cut-off 25 Hz"),
    (SeaGains(), "dob_zeta", 0.7071, f"{DOCS} SEA: Q = wq^2/(s^2 + 1.414 wq s + wq^2)"),
    (SeaParams(), "stiffness_nm_rad", 300.0, f"{DOCS} SEA: K = 300 Nm/rad"),
    (SeaParams(), "damping_nms_rad", 0.3, f"{DOCS} SEA: b = 0.3 Nm s/rad"),
    # the motor: paper l.150 (120 W RMD-L-5015), docs "Motor: 3.6 Nm/A, 12 A, 120 W, 220 rad/s"
    (MotorParams(), "max_current_a", 12.0, f"{DOCS} SEA Motor: clipped to 12 A"),
    (MotorParams(), "rated_power_w", 120.0, f"{PAPER} l.150: a 120W servo motor"),
    (MotorParams(), "max_rotor_speed_rad_s", 220.0, f"{DOCS} SEA Motor: 220 rad/s at the rotor"),
    (MotorParams(), "gear_ratio", 36.0, f"{DOCS} SEA: rotor inertia x 36^2"),
    (MotorParams(), "kt_nm_a", 0.1, f"{DOCS} SEA Motor: Kt N = 3.6 Nm/A"),
    # rates: docs "Rates (defaults)"
    (rates.Rates(), "physics_hz", 1000.0, f"{DOCS} Rates: physics 1000 Hz"),
    (rates.Rates(), "sea_hz", 1000.0, f"{DOCS} Rates: SEA loop 1000 Hz"),
    (rates.Rates(), "imu_hz", 100.0, f"{DOCS} Rates: IMU + estimator 100 Hz"),
    (rates.Rates(), "mid_hz", 100.0, f"{DOCS} Rates: mid-level law 100 Hz"),
    (rates.Rates(), "perception_hz", 10.0, f"{PAPER} l.150: 100 ms, 10 fps"),
]

#: (module, constant, documented value, source).
CONSTANTS = [
    (estimation, "COMPLEMENTARY_ALPHA", 0.98, f"{PAPER} l.163: complementary filter alpha=0.98"),
    (estimation, "DERIVATIVE_TAU_S", 0.3, f"{PAPER} l.163: filtered derivative, 0.3 s"),
    (safety, "CONSISTENCY_RAD", 0.01, f"{DOCS} monitors: > 0.01 rad"),
    (safety, "STUCK_SEA_TICKS", 5, f"{DOCS} monitors: 5 identical ticks"),
    (safety, "STUCK_IMU_SAMPLES", 10, f"{DOCS} monitors: 10 identical samples"),
    (safety, "IMU_WINDOW_S", 1.0, f"{DOCS} monitors: over 1 s"),
    (safety, "IMU_RESIDUAL_RAD", 0.25, f"{DOCS} monitors: > 0.25 rad"),
    (safety, "GYRO_NOISE_SAMPLES", 8, f"{DOCS} monitors: over 8 samples"),
    (safety, "GYRO_NOISE_RAD_S", 0.3, f"{DOCS} monitors: > 0.3 rad/s"),
    (safety, "OVER_TORQUE_FACTOR", 1.1, f"{DOCS} monitors: > 1.1 x limit"),
    (safety, "RUNAWAY_ERROR_NM", 8.0, f"{DOCS} monitors: > 8 Nm from the reference"),
    (safety, "RUNAWAY_TIME_S", 0.05, f"{DOCS} monitors: for 50 ms"),
    (safety, "DERATE_RATIO", 0.4, f"{DOCS} monitors: DOB > 40 % of the motor torque"),
    (safety, "DERATE_TIME_S", 0.1, f"{DOCS} monitors: for 0.1 s"),
    (safety, "DERATE_MIN_NM", 5.0, "safety.py comment: DERATE_MIN_NM = 5.0"),
    (safety, "NO_CURRENT_TICKS", 5, "safety.py comment: NO_CURRENT_TICKS = 5"),
    (safety, "OVERRUN_FACTOR", 1.5, f"{DOCS} monitors: later than 1.5 periods"),
]


@pytest.mark.parametrize(
    "obj,name,value,source",
    DEFAULTS,
    ids=[f"{type(o).__name__}.{n}" for o, n, _, _ in DEFAULTS],
)
def test_default_is_its_documented_value(obj, name, value, source):
    assert getattr(obj, name) == value, f"{type(obj).__name__}.{name}: source {source}"


@pytest.mark.parametrize(
    "module,name,value,source",
    CONSTANTS,
    ids=[f"{m.__name__.rsplit('.', 1)[-1]}.{n}" for m, n, _, _ in CONSTANTS],
)
def test_constant_is_its_documented_value(module, name, value, source):
    assert getattr(module, name) == value, f"{name}: source {source}"


def test_calibration_targets_and_range_are_the_papers():
    """Paper l.229: low 10.80 +- 0.98 Nm, strong 24.00 +- 1.00 Nm, chosen within 10-30 Nm."""
    assert TARGET_LOW_NM == (10.80, 0.98)
    assert TARGET_STRONG_NM == (24.00, 1.00)
    assert TORQUE_RANGE_NM == (10.0, 30.0)


def test_medium_fractions_are_the_papers():
    """Paper l.229: baseline medium at 50 % of [low, strong]; l.146, l.230 and l.267:
    validation medium at 73 %. Kills: the validation medium level at 70 %."""
    assert MEDIUM_FRACTION_BASELINE == 0.5
    assert MEDIUM_FRACTION_VALIDATION == 0.73
    # the calibration's closed form with the validation fraction (targets fixed)
    cal = calibrate_payload_gains(
        20.0, 40.0, targets_nm=(10.0, 30.0), medium_fraction=MEDIUM_FRACTION_VALIDATION
    )
    k_lo, k_hi = 10.0 / 20.0, 30.0 / 40.0
    assert cal.gains.medium == pytest.approx(k_lo + 0.73 * (k_hi - k_lo), rel=1e-12)
    # the default fraction is the baseline's
    cal = calibrate_payload_gains(20.0, 40.0, targets_nm=(10.0, 30.0))
    assert cal.medium_fraction == 0.5
    assert cal.gains.medium == pytest.approx(0.5 * (k_lo + k_hi), rel=1e-12)


def test_trial_calibration_uses_the_protocols_medium_fraction(monkeypatch):
    """The product's wiring: experiments/trial/calibration.py's ``calibrate_subject`` puts the
    medium level at 50 % (baseline) / 73 % (validation) of the subject's range (the
    calibration lifts themselves are replaced by fixed peaks here, so this runs no physics)."""
    from exolift.experiments.trial import calibration
    from exolift.sim.anthropometry import Subject

    monkeypatch.setattr(calibration, "calibration_peaks", lambda *a, **k: (21.0, 33.0))
    subj = Subject(height_m=1.76, mass_kg=72.0, id="numbers")
    for protocol, frac in (("baseline", 0.5), ("validation", 0.73)):
        cal = calibration.calibrate_subject(subj, LawParams(), motion_seed=3, protocol=protocol)
        g = cal.gains
        assert g.light == pytest.approx(cal.target_low_nm / 21.0, rel=1e-12)
        assert g.heavy == pytest.approx(cal.target_strong_nm / 33.0, rel=1e-12)
        assert g.medium == pytest.approx(g.light + frac * (g.heavy - g.light), rel=1e-12), protocol


# ------------------------------------------------------------------ conditions -> levels

GAINS = PayloadGains(light=0.4, medium=0.55, heavy=0.8)


@pytest.mark.parametrize(
    "condition,expected",
    [
        # paper l.229: three baseline levels low / medium / strong; validation static = the
        # lowest (docs/controllers.md "Payload gain": validation static = light)
        ("low", [0.4, 0.4, 0.4, 0.4]),
        ("medium", [0.55, 0.55, 0.55, 0.55]),
        ("strong", [0.8, 0.8, 0.8, 0.8]),
        ("static", [0.4, 0.4, 0.4, 0.4]),
        # adaptive: the class's level, -1 (no class) -> light (docs "Payload gain")
        ("adaptive", [0.4, 0.4, 0.55, 0.8]),
    ],
)
def test_condition_selects_its_level(condition, expected):
    """Kills: the ``medium`` baseline condition using the light gain."""
    pol = policy_for_condition(condition, GAINS)
    assert [pol.gain(k) for k in (-1, 0, 1, 2)] == expected


# ------------------------------------------------------------------ the law in closed form


def _law_by_hand(theta, thd, thdd):
    """The paper's law (l.157-158) with the documented defaults written out as literals."""
    k_theta, k_v, alpha_e, omega_e, a_e, eps = 26.3, 5.5, 4.0, 0.5, 2.0, 0.01
    x = alpha_e * ((thd / omega_e) ** 2 + (thdd / a_e) ** 2 - 1.0)
    gate = 1.0 / (1.0 + np.exp(-x))
    return k_theta * theta - k_v * gate * thd * np.sqrt(thd**2 + eps)


@pytest.mark.parametrize(
    "theta,thd,thdd",
    [
        (1.0, 0.0, 0.0),  # at rest: gate 1.8 %
        (0.8, -0.55, 0.4),  # in the gate's transition (x = alpha_e * 0.25)
        (0.8, 0.55, -0.4),
        (1.2, -1.5, 0.0),  # lifting at the nominal peak speed: fully gated
        (0.3, 0.3, 1.5),  # the acceleration axis of the ellipse
        (0.5, -0.05, 0.0),  # inside the eps smoothing
    ],
)
def test_default_law_value_by_hand(theta, thd, thdd):
    """``tau_cmd`` of the product's default law at given (theta, thd, thdd) equals the paper's
    formula with the documented gains. Kills: ``alpha_e`` +20 % (and any other default)."""
    ref = float(_law_by_hand(theta, thd, thdd))
    assert assistance_torque(theta, thd, thdd, LawParams()) == pytest.approx(ref, rel=1e-12)
    assert PaperLaw().assistance_torque_nm(theta, thd, thdd) == pytest.approx(ref, rel=1e-12)


def test_gate_at_rest_and_at_twice_the_ellipse():
    """law.py docstring / docs: the gate is 1.8 % on at rest and > 98 % on at twice the
    ellipse (alpha_e = 4: sigmoid(-4) = 0.0180, sigmoid(12) = 0.99999)."""
    p = LawParams()
    rest = velocity_gate(0.0, 0.0, p)
    assert rest == pytest.approx(1.0 / (1.0 + math.exp(4.0)), rel=1e-12)
    assert round(100 * rest, 1) == 1.8
    assert velocity_gate(2 * p.omega_e, 0.0, p) > 0.98
    assert velocity_gate(0.0, 2 * p.a_e, p) > 0.98
    # on the ellipse the gate is exactly half
    assert velocity_gate(p.omega_e, 0.0, p) == 0.5
    assert velocity_gate(0.0, -p.a_e, p) == 0.5


def test_default_gains_are_the_tuning_rule_on_the_documented_body_numbers():
    """docs law table: k_theta pi/2 = 30 % of 35.4 kg x 9.81 x 0.397 m = 137.8 Nm -> 41.3 Nm;
    k_v: the velocity term at 1.5 rad/s = 30 % of k_theta pi/2."""
    assert 35.4 * 9.81 * 0.397 == pytest.approx(137.8, abs=0.1)  # inputs rounded
    assert tune_k_theta(35.4, 0.397) == pytest.approx(LawParams().k_theta, abs=0.05)
    assert LawParams().k_theta * math.pi / 2 == pytest.approx(41.3, abs=0.05)
    assert tune_k_v(LawParams().k_theta) == pytest.approx(LawParams().k_v, abs=0.005)


# ------------------------------------------------------------------ SEA loop closed forms


def test_sea_nominal_plant_and_pd_placement():
    """docs SEA: J = rotor inertia x 36^2 = 0.0518 kg m^2, P_n a 12.1 Hz pole pair with
    damping 0.04; kp and kd place K(1+kp)/(J s^2 + (b + K kd) s + K(1+kp)) at 32 Hz, 0.7."""
    s, g, m = SeaParams(), SeaGains(), MotorParams()
    # sea.py: rotor inertia (sim/exo.py, 4e-5 kg m^2) x N^2 plus the rotor body (1e-5)
    assert s.inertia_kg_m2 == pytest.approx(4.0e-5 * 36.0**2 + 1.0e-5, rel=1e-12)
    assert s.inertia_kg_m2 == pytest.approx(0.0518, abs=1e-4)
    K, J, b = s.stiffness_nm_rad, s.inertia_kg_m2, s.damping_nms_rad
    assert s.natural_hz == pytest.approx(12.1, abs=0.05)
    assert b / (2 * math.sqrt(K * J)) == pytest.approx(0.04, abs=0.005)
    wn = math.sqrt(K * (1 + g.kp) / J)
    assert wn / (2 * math.pi) == pytest.approx(32.0, abs=0.2)
    assert (b + K * g.kd) / (2 * math.sqrt(J * K * (1 + g.kp))) == pytest.approx(0.70, abs=0.01)
    assert m.torque_per_amp == pytest.approx(3.6, rel=1e-12)
    assert m.max_rotor_speed_rad_s / m.gear_ratio == pytest.approx(6.1, abs=0.05)  # docs: 6.1
    # docs/controllers.md: the class-value non-idealities are on by default (a real device
    # has them); MotorParams.ideal() turns them off
    assert not m.is_ideal and m == MotorParams.class_values()
    assert MotorParams.ideal().is_ideal


def _dob_filters(dt):
    """Independent bilinear discretisation (scipy) of Q(s) P_n^{-1}(s) and Q(s), defaults."""
    s, g = SeaParams(), SeaGains()
    K, J, b = s.stiffness_nm_rad, s.inertia_kg_m2, s.damping_nms_rad
    wq = 2 * math.pi * 25.0
    den = [1.0, 2 * 0.7071 * wq, wq * wq]
    qp = sig.cont2discrete(([wq * wq * J / K, wq * wq * b / K, wq * wq], den), dt, "bilinear")
    q = sig.cont2discrete(([wq * wq], den), dt, "bilinear")
    assert g.dob_cutoff_hz == 25.0 and g.dob_zeta == 0.7071
    return (np.ravel(qp[0]), qp[1]), (np.ravel(q[0]), q[1])


def test_dob_inverts_the_nominal_plant_on_a_known_step_and_sees_the_applied_current():
    """The DOB's estimate ``w_hat = Q P_n^{-1} tau_s - Q z^{-1} u`` with ``u`` the torque
    actually applied (after the 12 A limit): a reference far beyond the motor's reach
    saturates the current, the spring torque steps by 5 Nm. Checked tick by tick against
    scipy's discretisation, and at steady state against the closed form (P_n^{-1}(0) = 1,
    Q(0) = 1): w_hat -> 5 - 12 A x 3.6 Nm/A = -38.2 Nm.
    Kills: the disturbance observer fed the unlimited instead of the applied current."""
    dt = 0.001
    c = SeaController(dt_s=dt)
    c.reset()
    n = 400
    tau_s = np.where(np.arange(n) >= 20, 5.0, 0.0)
    w, applied = np.empty(n), np.empty(n)
    for k in range(n):
        c.step(100.0, float(tau_s[k]), 0.0)
        w[k], applied[k] = c.w_hat, c.current * c.motor.ktn
        assert c.flags & CURRENT_LIMIT
    assert np.all(applied == 12.0 * 3.6)
    (bp, ap), (bq, aq) = _dob_filters(dt)
    u_prev = np.concatenate([[0.0], applied[:-1]])  # z^{-1} u, from rest (u = tau_s0 = 0)
    w_ref = sig.lfilter(bp, ap, tau_s) - sig.lfilter(bq, aq, u_prev)
    np.testing.assert_allclose(w, w_ref, rtol=1e-9, atol=1e-9)
    assert w[-1] == pytest.approx(5.0 - 43.2, abs=1e-3)


def test_anti_windup_freezes_the_integrator_while_saturated_and_lets_it_unwind():
    """Conditional integration (sea.py docstring): while the output saturates the integrator
    only moves when that reduces the output (``e * u < 0``). PID only, so ``u`` is by hand.
    Kills: the PID anti-windup sign flipped."""
    dt = 0.001
    c = SeaController(dt_s=dt, dob=False)
    # unsaturated: integrates e dt exactly
    c.reset()
    for _ in range(10):
        c.step(2.0, 1.0, 0.0)
    assert c.flags == 0 and c.integral == pytest.approx(10 * 1.0 * dt, rel=1e-12)
    # saturated at +12 A with e > 0 (u = 100 + 6 * 100 > 43.2 Nm): the integrator stays put
    c.reset()
    for _ in range(200):
        c.step(100.0, 0.0, 0.0)
        assert c.flags & CURRENT_LIMIT and c.current == 12.0
    assert c.integral == 0.0
    # saturated at -12 A with e < 0: stays put too
    c.reset()
    for _ in range(200):
        c.step(-100.0, 0.0, 0.0)
    assert c.current == -12.0 and c.integral == 0.0
    # limited (power envelope: 120 W / (3.6 x 5 rad/s) = 6.67 A) with u > 0 but e < 0: the
    # integrator unwinds, by e dt per tick
    c.reset(41.0)  # at rest at 41 Nm: the derivative filter in steady state
    for k in range(1, 51):
        c.step(40.0, 41.0, 5.0)  # e = -1, u = 40 - 6 + 20 * integral > 0
        assert c.flags & POWER_LIMIT and c.current == pytest.approx(120.0 / 18.0)
        assert c.integral == pytest.approx(-k * dt, rel=1e-12)


# ------------------------------------------------------------------ safety closed forms


def test_default_watchdog_ramp_is_linear_over_its_documented_times():
    """Watchdog with the default limits at 1 kHz: bad data from t0 = 0.5 s to t1 = 1.0 s ->
    scale(t) = max(0, 1 - (t - t0 + dt) / 0.3) (the first bad tick already steps), then 0
    until 0.2 s of good data, then min(1, (t - t1 - 0.2) / 1.0 + ...) up over 1 s: the whole
    trace against the closed form. Kills: the watchdog's ramp-down time halved."""
    dt = 0.001
    wd = Watchdog(SafetyLimits(), FaultLog())
    t = np.arange(3000) * dt
    s = np.array([wd.update(tk, {"imu": "stale"} if 0.5 <= tk < 1.0 - 1e-9 else {}) for tk in t])
    i0, i1 = 500, 1000
    k = np.arange(3000)
    down = np.clip(1.0 - (k - i0 + 1) * dt / 0.3, 0.0, 1.0)
    # good again from tick i1; the ramp starts at the tick where 0.2 s have passed
    i_up = i1 + 200
    up = np.clip((k - i_up) * dt / 1.0, 0.0, 1.0)
    ref = np.where(k < i0, 1.0, np.where(k < i1, down, up))
    np.testing.assert_allclose(s, ref, atol=1e-9)
    assert s[i0 + 299] == pytest.approx(0.0, abs=1e-9) and s[i0 + 298] > 0.0  # 0.3 s, not less


def test_default_torque_limiter_clips_at_30_nm_with_a_300_nm_s_slope():
    """TorqueLimiter with the default limits at the SEA's 1 kHz: a step to +-50 Nm comes out
    as a ramp of slope exactly +-300 Nm/s (docs Safety) up to exactly +-30 Nm (paper l.150).
    Kills: the safety torque limit raised from 30 to 35 Nm."""
    dt = 0.001
    lim = TorqueLimiter(SafetyLimits(), FaultLog(), dt)
    out = np.array([lim(k * dt, 50.0 if k < 300 else -50.0) for k in range(600)])
    slope = np.diff(out) / dt
    np.testing.assert_allclose(slope[:99], 300.0, rtol=1e-9)  # 0 -> 30 Nm in 0.1 s
    assert out[0] == pytest.approx(0.3) and out[99] == pytest.approx(30.0, abs=1e-9)
    assert np.all(out[100:300] == 30.0)
    np.testing.assert_allclose(slope[299:499], -300.0, rtol=1e-9)  # 30 -> -30 in 0.2 s
    assert np.all(out[499:] == -30.0)


def test_the_cascade_runs_with_the_documented_defaults():
    """ExoController() (what the trial builds unless told otherwise) uses these defaults."""
    c = ExoController(physics_dt=0.001, imu_config=ImuConfig.ideal())
    assert c.params == LawParams() and c.limits == SafetyLimits()
    assert c.sea.gains == SeaGains() and c.sea.sea == SeaParams()
    assert c.sea.motor.p == MotorParams() and c.rates == rates.Rates()
    assert c.limiter.max_step == pytest.approx(0.3, rel=1e-12)  # 300 Nm/s x 1 ms
    p = c.parameters()
    assert p["safety"]["max_torque_nm"] == 30.0 and p["complementary_alpha"] == 0.98
    assert p["derivative_tau_s"] == 0.3 and p["payload_policy"]["fallback"] == "light"


# ------------------------------------------------------------------ calibration edges (mutmut)


def test_calibration_refuses_bad_inputs_naming_them_and_records_its_inputs():
    from exolift.errors import ExoliftError

    for p5, p15, bad in ((0.0, 30.0, "peak_5kg_nm"), (20.0, -1.0, "peak_15kg_nm")):
        with pytest.raises(ExoliftError, match=bad):
            calibrate_payload_gains(p5, p15, targets_nm=(10.0, 20.0))
    with pytest.raises(ExoliftError, match="peak_5kg_nm"):
        calibrate_payload_gains(float("nan"), 30.0, targets_nm=(10.0, 20.0))
    # a peak below 1 Nm is still a peak (a weak law): accepted
    assert calibrate_payload_gains(0.5, 0.8, targets_nm=(10.0, 20.0)).gains.light == 20.0
    # the medium fraction's closed interval [0, 1]
    for f in (0.0, 1.0):
        g = calibrate_payload_gains(20.0, 40.0, targets_nm=(10.0, 30.0), medium_fraction=f).gains
        assert g.medium == (g.light if f == 0.0 else g.heavy)
    for f in (-0.01, 1.01):
        with pytest.raises(ExoliftError, match="medium_fraction"):
            calibrate_payload_gains(20.0, 40.0, targets_nm=(10.0, 30.0), medium_fraction=f)
    with pytest.raises(ExoliftError, match="targets_nm or a seeded rng"):
        calibrate_payload_gains(20.0, 40.0)
    cal = calibrate_payload_gains(20.0, 40.0, targets_nm=(10.0, 30.0), medium_fraction=0.73)
    assert cal.as_dict() == {
        "gains": {"light": 0.5, "medium": pytest.approx(0.5 + 0.73 * 0.25), "heavy": 0.75},
        "target_low_nm": 10.0,
        "target_strong_nm": 30.0,
        "peak_5kg_nm": 20.0,
        "peak_15kg_nm": 40.0,
        "medium_fraction": 0.73,
    }


class _Fixed:
    """A stand-in generator whose normal() returns fixed draws (low, then strong)."""

    def __init__(self, *draws):
        self.draws = list(draws)

    def normal(self, mean, sd):
        return self.draws.pop(0)


def test_drawn_targets_are_clipped_to_the_devices_range_at_both_ends():
    from exolift.controllers.law import draw_targets

    assert draw_targets(_Fixed(5.0, 40.0)) == (10.0, 30.0)
    assert draw_targets(_Fixed(35.0, 2.0)) == (30.0, 10.0)
    assert draw_targets(_Fixed(11.0, 23.0)) == (11.0, 23.0)


def test_policy_parameters_for_summary():
    assert policy_for_condition("adaptive", GAINS).as_dict() == {
        "kind": "adaptive",
        "fallback": "light",
    }
    assert policy_for_condition("medium", GAINS).as_dict() == {"kind": "static", "level": "medium"}
    from exolift.errors import ExoliftError

    with pytest.raises(ExoliftError, match="no_exo"):
        policy_for_condition("no_exo", GAINS)
