"""controllers/sea.py: the checks that mutation testing (docs/mutation.md) found missing.

No closed-loop trial: each test checks one function of the actuator model or the torque loop
against a closed form written out here (friction, cogging mean, quantisation, the limits and
their flags), scipy (the bilinear transform, the direct-form filter and its steady state) or an
independent recursion (the PID + DOB tick in direct form I), and the one-line errors of
:class:`MotorParams`.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, signal

from exolift.controllers import sea as S
from exolift.controllers.sea import (
    CURRENT_LIMIT,
    LIMIT_NAMES,
    NON_FINITE,
    NON_IDEAL_FIELDS,
    POWER_LIMIT,
    SPEED_LIMIT,
    Biquad,
    MotorModel,
    MotorParams,
    SeaController,
    SeaGains,
    SeaParams,
    bilinear_biquad,
    quantise,
)
from exolift.errors import ExoliftError
from exolift.sim import exo as X

DT = 0.001
IDEAL = MotorParams.ideal()


# ------------------------------------------------------------------ MotorParams


def test_defaults_are_the_class_values_of_sim_exo():
    p = MotorParams()
    assert p == MotorParams.class_values()
    expected = {
        "kt_nm_a": X.MOTOR_TORQUE_CONSTANT_NM_A,
        "gear_ratio": X.GEAR_RATIO,
        "max_current_a": X.MAX_CURRENT_A,
        "max_rotor_speed_rad_s": X.MAX_MOTOR_SPEED_RAD_S,
        "rated_power_w": X.RATED_POWER_W,
        "coulomb_friction_nm": X.MOTOR_COULOMB_FRICTION_NM,
        "viscous_friction_nms_rad": X.MOTOR_VISCOUS_FRICTION_NMS_RAD,
        "gear_coulomb_friction_nm": X.GEAR_COULOMB_FRICTION_NM,
        "gear_load_friction": X.GEAR_LOAD_FRICTION,
        "cogging_nm": X.MOTOR_COGGING_NM,
        "cogging_periods_per_rev": X.MOTOR_COGGING_PERIODS_PER_REV,
        "motor_encoder_counts": X.MOTOR_ENCODER_COUNTS,
        "sea_encoder_counts": X.SEA_ENCODER_COUNTS,
        "current_noise_a": X.CURRENT_NOISE_A,
        "noise_seed": 0,
        "backlash_rad": 0.0,
    }
    assert p.as_dict() == expected
    # every non-ideality is on at the class values (0 would switch it off)
    assert all(getattr(p, k) for k in NON_IDEAL_FIELDS if k != "backlash_rad")
    assert not p.is_ideal


def test_class_values_ideal_and_without_take_overrides():
    c = MotorParams.class_values(cogging_nm=0.001, kt_nm_a=0.2)
    assert c.cogging_nm == 0.001 and c.kt_nm_a == 0.2 and c.current_noise_a == X.CURRENT_NOISE_A
    i = MotorParams.ideal()
    assert all(getattr(i, k) == 0 for k in NON_IDEAL_FIELDS) and i.is_ideal
    # the limits are kept
    assert (i.kt_nm_a, i.gear_ratio, i.max_current_a, i.rated_power_w) == (0.1, 36.0, 12.0, 120.0)
    i2 = MotorParams.ideal(current_noise_a=0.5, max_current_a=5.0)
    assert i2.current_noise_a == 0.5 and i2.max_current_a == 5.0 and i2.cogging_nm == 0
    assert not i2.is_ideal
    w = MotorParams().without("cogging_nm", "current_noise_a")
    assert w.cogging_nm == 0 and w.current_noise_a == 0
    assert w.coulomb_friction_nm == X.MOTOR_COULOMB_FRICTION_NM
    assert w.sea_encoder_counts == X.SEA_ENCODER_COUNTS
    # is_ideal is false as soon as any one non-ideality is on
    for k in NON_IDEAL_FIELDS:
        if k == "backlash_rad":
            continue
        assert not MotorParams.ideal(**{k: 0.5 if k == "gear_load_friction" else 1}).is_ideal, k


def test_derived_output_quantities_closed_form():
    p = MotorParams()
    assert p.torque_per_amp == pytest.approx(0.1 * 36.0, rel=1e-15)
    assert p.coulomb_out_nm == pytest.approx(36.0 * 0.010 + 0.25, rel=1e-15)
    assert p.viscous_out_nms_rad == pytest.approx(36.0**2 * 2.3e-5, rel=1e-15)
    q = MotorParams(gear_ratio=10.0, coulomb_friction_nm=0.1, gear_coulomb_friction_nm=0.5)
    assert q.coulomb_out_nm == pytest.approx(1.5, rel=1e-15)
    assert MotorParams(gear_ratio=10.0, viscous_friction_nms_rad=1e-3).viscous_out_nms_rad == (
        pytest.approx(0.1, rel=1e-12)
    )


@pytest.mark.parametrize("name", [n for n in NON_IDEAL_FIELDS])
@pytest.mark.parametrize("bad", [-0.5, float("nan"), float("inf")])
def test_each_non_ideality_refuses_negative_and_non_finite_naming_key_and_value(name, bad):
    with pytest.raises(ExoliftError) as e:
        MotorParams(**{name: bad})
    msg = str(e.value)
    assert f"MotorParams.{name}={bad!r}" in msg and "must be finite and >= 0 (0: off)" in msg
    assert "\n" not in msg


def _message(**kw) -> str:
    with pytest.raises(ExoliftError) as e:
        MotorParams(**kw)
    return str(e.value)


def test_backlash_load_friction_and_cogging_periods_checks():
    assert _message(backlash_rad=1e-3) == (
        "MotorParams.backlash_rad is not modelled (the plant has no rotor degree of "
        "freedom apart from the gear output); leave it 0"
    )
    assert _message(gear_load_friction=1.0) == (
        "MotorParams.gear_load_friction=1.0 must be < 1 "
        "(a fraction of the transmitted torque; 1/efficiency - 1)"
    )
    assert MotorParams(gear_load_friction=0.999).gear_load_friction == 0.999
    assert _message(cogging_periods_per_rev=0) == (
        "MotorParams.cogging_periods_per_rev must be >= 1 with cogging"
    )
    assert MotorParams(cogging_periods_per_rev=1).cogging_periods_per_rev == 1
    # without cogging the period count is not used and not checked
    assert MotorParams(cogging_nm=0.0, cogging_periods_per_rev=0).cogging_periods_per_rev == 0


# ------------------------------------------------------------------ quantise, MotorModel set-up


def test_quantise_rounds_half_up_to_the_step():
    assert quantise(0.37, 0.0) == 0.37 and quantise(0.37, -1.0) == 0.37
    assert quantise(0.5, 1.0) == 1.0 and quantise(-0.5, 1.0) == 0.0  # half up
    assert quantise(1.49, 1.0) == 1.0 and quantise(-1.51, 1.0) == -2.0
    assert quantise(0.62, 0.25) == 0.5 and quantise(0.63, 0.25) == 0.75
    assert quantise(7.0, 2.0) == 8.0  # 3.5 steps: half up


def test_motor_model_derived_constants():
    m = MotorModel(MotorParams(), dt_s=DT)
    j = X.ROTOR_INERTIA_KG_M2 * 36.0**2
    assert m.slope_max == pytest.approx(0.5 * j / DT, rel=1e-12)
    assert MotorModel(MotorParams(), dt_s=0.004).slope_max == pytest.approx(0.5 * j / 0.004)
    assert m.ktn == pytest.approx(3.6) and m.imax == 12.0 and m.pmax == 120.0
    assert m.wmax_out == pytest.approx(220.0 / 36.0, rel=1e-15)
    assert m.tc_out == pytest.approx(0.61) and m.b_out == pytest.approx(1296 * 2.3e-5)
    assert m.mu_load == X.GEAR_LOAD_FRICTION
    assert m.cog_out == pytest.approx(36 * 0.004) and m.cog_n_out == 36 * 84
    assert m.motor_step_out == pytest.approx(2 * math.pi / (4096 * 36), rel=1e-15)
    assert m.defl_step == pytest.approx(2 * math.pi / 16384, rel=1e-15)
    assert not m.ideal and MotorModel(IDEAL).ideal
    z = MotorModel(MotorParams(motor_encoder_counts=0, sea_encoder_counts=0))
    assert z.motor_step_out == 0.0 and z.defl_step == 0.0
    assert MotorModel().p == MotorParams()
    assert MotorModel(MotorParams()).slope_max == pytest.approx(0.5 * j / 0.001, rel=1e-12)
    assert S.FRICTION_ZERO_SPEED_RAD_S == 0.05 and S.FRICTION_MAX_SLOPE_FRACTION == 0.5


# ------------------------------------------------------------------ friction


def friction_closed_form(omega, load, tc, mu, b, w0_min, slope_max):
    """Independent: -(T sgn_w0(omega) + b omega), T = tc + mu |load| (load ignored if not
    finite), sgn linear within +-w0, w0 = max(w0_min, T / slope_max)."""
    t = tc + (mu * abs(load) if np.isfinite(load) else 0.0)
    w0 = max(w0_min, t / slope_max)
    sgn = np.clip(omega / w0, -1.0, 1.0)
    return -(t * sgn + b * omega)


@pytest.mark.parametrize("dt", [0.001, 0.01])
@pytest.mark.parametrize("omega", [-3.0, -0.05, -0.02, 0.0, 0.01, 0.03, 0.05, 0.2, 2.5])
@pytest.mark.parametrize("load", [0.0, 12.0, -30.0, float("nan")])
def test_friction_torque_closed_form(dt, omega, load):
    p = MotorParams()
    m = MotorModel(p, dt_s=dt)
    got = m.friction_torque(omega, load)
    want = friction_closed_form(
        omega, load, 0.61, X.GEAR_LOAD_FRICTION, 1296 * 2.3e-5, 0.05, 0.5 * 0.05184 / dt
    )
    assert got == pytest.approx(want, rel=1e-12, abs=1e-15)


def test_friction_linear_band_and_its_widening():
    m = MotorModel(MotorParams(gear_load_friction=0.0, viscous_friction_nms_rad=0.0), dt_s=DT)
    # half the band: half the Coulomb torque, opposing the motion
    assert m.friction_torque(0.025) == pytest.approx(-0.5 * 0.61, rel=1e-12)
    assert m.friction_torque(-0.025) == pytest.approx(0.5 * 0.61, rel=1e-12)
    assert m.friction_torque(0.05) == pytest.approx(-0.61) == m.friction_torque(10.0)
    assert m.friction_torque(0.0, 20.0) == 0.0
    # large friction (slow loop): the band widens to T / slope_max, slope exactly slope_max
    m2 = MotorModel(MotorParams(gear_load_friction=0.0, viscous_friction_nms_rad=0.0), dt_s=0.02)
    assert 0.61 / m2.slope_max > 0.05
    assert m2.friction_torque(0.01) == pytest.approx(-m2.slope_max * 0.01, rel=1e-12)
    # the load-dependent part adds mu |load| to the Coulomb level
    m3 = MotorModel(MotorParams(viscous_friction_nms_rad=0.0), dt_s=DT)
    mu = X.GEAR_LOAD_FRICTION
    assert m3.friction_torque(5.0, -20.0) == pytest.approx(-(0.61 + mu * 20.0), rel=1e-12)
    assert m3.friction_torque(-5.0, 20.0) == pytest.approx(0.61 + mu * 20.0, rel=1e-12)
    assert m3.friction_torque(5.0) == pytest.approx(-0.61, rel=1e-12)  # default load 0
    assert m3.friction_torque(5.0, float("inf")) == pytest.approx(-0.61, rel=1e-12)
    # no load friction: the load is not used
    assert m.friction_torque(5.0, 1e9) == pytest.approx(-0.61, rel=1e-12)


# ------------------------------------------------------------------ cogging, encoders


def test_cogging_torque_is_the_mean_over_the_tick():
    m = MotorModel(MotorParams(), dt_s=DT)
    a, n = 36 * 0.004, 36 * 84
    for ang in (0.0, 1e-4, 0.3, -2.0):
        assert m.cogging_torque(ang) == pytest.approx(a * math.sin(n * ang), abs=1e-12)
        for delta in (1e-5, -3e-4, 2e-3):
            want = integrate.quad(
                lambda t, ang=ang: a * math.sin(n * t), ang, ang + delta, epsabs=1e-16
            )[0]
            assert m.cogging_torque(ang, delta) == pytest.approx(want / delta, abs=1e-9)
    # a full ripple period travelled averages to zero
    assert m.cogging_torque(0.123, 2 * math.pi / n) == pytest.approx(0.0, abs=1e-12)
    # tiny steps (|n delta| < 1e-6): the midpoint value
    d = 1e-10
    assert m.cogging_torque(0.2, d) == pytest.approx(a * math.sin(n * (0.2 + 0.5 * d)), rel=1e-9)
    for bad in (float("nan"), float("inf")):
        assert m.cogging_torque(bad, 1e-3) == 0.0 and m.cogging_torque(0.1, bad) == 0.0
    assert MotorModel(MotorParams(cogging_nm=0.0)).cogging_torque(0.3, 1e-3) == 0.0


def test_sense_spring_torque_quantises_the_deflection():
    m = MotorModel(MotorParams(), dt_s=DT)
    step = 2 * math.pi / 16384
    for tau in (0.0, 0.05, 1.234, -7.77, 25.0):
        want = 300.0 * step * math.floor(tau / 300.0 / step + 0.5)
        assert m.sense_spring_torque(tau, 300.0) == pytest.approx(want, rel=1e-12, abs=1e-15)
    assert m.sense_spring_torque(1.234, 300.0) != 1.234
    assert m.sense_spring_torque(1.234, 150.0) == pytest.approx(
        150.0 * step * math.floor(1.234 / 150.0 / step + 0.5)
    )
    assert math.isnan(m.sense_spring_torque(float("nan"), 300.0))
    assert m.sense_spring_torque(float("inf"), 300.0) == float("inf")
    z = MotorModel(MotorParams(sea_encoder_counts=0))
    assert z.sense_spring_torque(1.234, 300.0) == 1.234


def test_advance_differences_encoder_counts_and_integrates_the_held_speed():
    m = MotorModel(MotorParams(), dt_s=DT)
    q = 2 * math.pi / (4096 * 36)
    assert m.advance(0.5, DT, 10.3 * q) == pytest.approx(10 * q / DT, rel=1e-12)
    assert m.angle_out == 10.3 * q
    assert m.advance(0.5, DT, 12.6 * q) == pytest.approx(3 * q / DT, rel=1e-12)
    assert m.advance(0.5, 0.002, 12.6 * q) == 0.0
    # no angle given: the previous speed held over the tick
    a0 = m.angle_out
    m.advance(2.0, DT)
    assert m.angle_out == pytest.approx(a0 + 0.5 * DT, rel=1e-12)
    m.advance(0.0, DT)
    assert m.angle_out == pytest.approx(a0 + 0.5 * DT + 2.0 * DT, rel=1e-12)
    # a non-finite speed is reported as is and is not integrated
    assert math.isnan(m.advance(float("nan"), DT, m.angle_out))
    a1 = m.angle_out
    assert m.advance(1.0, DT) == 0.0  # nothing held: no motion, no counts
    assert m.angle_out == a1
    # a non-finite or overflowing angle: nan, angle kept, held speed dropped
    m.advance(3.0, DT, a1)
    for bad in (float("inf"), 1e308):
        assert math.isnan(m.advance(1.0, DT, bad))
        assert m.angle_out == a1
    m.advance(1.0, DT)
    assert m.angle_out == a1
    # without the encoder: the true speed, but the angle is still tracked
    z = MotorModel(MotorParams(motor_encoder_counts=0))
    assert z.advance(0.7, DT, 1e308) == 0.7 and z.angle_out == 1e308
    assert z.advance(0.7, DT, 0.25) == 0.7 and z.angle_out == 0.25


# ------------------------------------------------------------------ apply, reset


def test_apply_adds_friction_and_cogging_with_last_ticks_noise():
    p = MotorParams(noise_seed=7)
    m = MotorModel(p, dt_s=DT)
    ref = MotorModel(p.without("current_noise_a"), dt_s=DT)
    rng = np.random.default_rng(7)
    n1, n2 = rng.normal(0.0, 0.02), rng.normal(0.0, 0.02)
    m.angle_out = ref.angle_out = 0.01
    omega, delta, load = 0.3, 2e-4, 10.0
    passive = (ref.cogging_torque(0.01, delta) + ref.friction_torque(omega, load)) / 3.6
    assert passive != 0.0
    assert m.apply(1.0, omega, delta, load) == pytest.approx(1.0 + passive, rel=1e-12)
    assert m.passive_a == pytest.approx(passive, rel=1e-12)
    assert m.apply(1.0, omega, delta, load) == pytest.approx(1.0 - n1 + passive, rel=1e-12)
    assert m.apply(2.0, omega, delta, load) == pytest.approx(2.0 - n2 + passive, rel=1e-12)
    # default: no travel in the tick, no gear load
    d = MotorModel(p.without("current_noise_a"), dt_s=DT)
    d.angle_out = 0.01
    assert d.apply(1.0, omega) == pytest.approx(
        1.0 + (ref.cogging_torque(0.01) + ref.friction_torque(omega)) / 3.6, rel=1e-12
    )
    # a non-finite speed: no friction, cogging only
    q = MotorModel(p.without("current_noise_a"), dt_s=DT)
    q.angle_out = 0.01
    assert q.apply(1.0, float("nan"), delta) == pytest.approx(
        1.0 + q.cogging_torque(0.01, delta) / 3.6, rel=1e-12
    )
    # within +-max current
    assert q.apply(50.0, 0.0) == 12.0 and q.apply(-50.0, 0.0) == -12.0
    # the ideal actuator: the command itself
    i = MotorModel(IDEAL)
    assert i.apply(50.0, 3.0, 1e-3, 10.0) == 50.0 and i.passive_a == 0.0


def test_reset_restarts_the_noise_and_the_encoder():
    m = MotorModel(MotorParams(noise_seed=3), dt_s=DT)
    seq = [m.apply(0.0, 0.0) for _ in range(4)]
    m.advance(1.0, DT, 0.2)
    m.reset()
    assert (m.angle_out, m._counts_prev, m._noise_prev, m._omega_prev, m.passive_a) == (0,) * 5
    assert [m.apply(0.0, 0.0) for _ in range(4)] == seq
    # the rng argument overrides the seed; an int is re-seeded at each reset
    a = MotorModel(MotorParams(noise_seed=3), rng=5)
    b = MotorModel(MotorParams(noise_seed=5))
    sa = [a.apply(0.0, 0.0) for _ in range(3)]
    assert sa == [b.apply(0.0, 0.0) for _ in range(3)] and sa != seq[:3]
    a.reset()
    assert [a.apply(0.0, 0.0) for _ in range(3)] == sa
    # a Generator is used as given (not re-seeded)
    g = np.random.default_rng(11)
    c = MotorModel(MotorParams(), rng=g)
    assert c.rng is g
    c.reset()
    assert c.rng is g


# ------------------------------------------------------------------ limits


def test_limit_flags_and_values():
    m = MotorModel(IDEAL)
    assert (CURRENT_LIMIT, POWER_LIMIT, SPEED_LIMIT, NON_FINITE) == (1, 2, 4, 8)
    assert LIMIT_NAMES == {
        1: "current_limit",
        2: "power_limit",
        4: "speed_limit",
        8: "non_finite_current",
    }
    for i, w in ((float("nan"), 0.0), (1.0, float("inf")), (float("-inf"), 1.0)):
        assert m.limit(i, w) == (0.0, NON_FINITE)
    assert m.limit(5.0, 0.0) == (5.0, 0)
    assert m.limit(12.0, 0.0) == (12.0, 0) and m.limit(-12.0, 0.0) == (-12.0, 0)
    assert m.limit(13.0, 0.0) == (12.0, CURRENT_LIMIT)
    assert m.limit(-13.0, 0.0) == (-12.0, CURRENT_LIMIT)
    # power envelope |i| <= P / (Kt N |w|), motoring and braking alike
    w = 4.0
    ilim = 120.0 / (3.6 * w)
    assert m.limit(10.0, w) == (pytest.approx(ilim), POWER_LIMIT)
    assert m.limit(-10.0, w) == (pytest.approx(-ilim), POWER_LIMIT)
    assert m.limit(10.0, -w) == (pytest.approx(ilim), POWER_LIMIT)
    assert m.limit(-20.0, w) == (pytest.approx(-ilim), CURRENT_LIMIT | POWER_LIMIT)
    assert m.limit(ilim, w) == (ilim, 0)
    assert m.limit(-ilim, -w) == (-ilim, 0)
    assert m.limit(8.0, 1.0) == (8.0, 0)
    # a small power envelope limits at slow speeds too
    low = MotorModel(MotorParams.ideal(rated_power_w=1.0))
    assert low.limit(1.0, 0.5) == (pytest.approx(1.0 / (3.6 * 0.5)), POWER_LIMIT)
    assert low.limit(1.0, 0.0) == (1.0, 0)
    # speed: no current that accelerates beyond the limit (from the limit itself on)
    wmax = m.wmax_out
    assert m.limit(0.5, wmax) == (0.0, SPEED_LIMIT)
    assert m.limit(-0.5, -2 * wmax) == (0.0, SPEED_LIMIT)
    assert m.limit(20.0, wmax) == (0.0, CURRENT_LIMIT | SPEED_LIMIT)
    assert m.limit(0.0, 2 * wmax) == (0.0, 0)
    # braking at overspeed is allowed, within the power envelope
    ib = 120.0 / (3.6 * 2 * wmax)
    assert m.limit(-5.0, 2 * wmax) == (pytest.approx(-ib), POWER_LIMIT)
    assert m.limit(-0.1, 2 * wmax) == (-0.1, 0)
    just_below = math.nextafter(wmax, 0.0)
    assert m.limit(0.5, just_below) == (0.5, 0)


# ------------------------------------------------------------------ biquads

CASES = [
    ((0.3, 2.0, 5.0), (1.0, 4.0, 9.0), 0.001),
    ((1.5, -0.7, 2.0), (0.2, 1.3, 40.0), 0.01),
    ((0.0, 1.0, 0.0), (0.0, 1.0 / 500.0, 1.0), 0.001),
    ((0.0, 0.0, 7.0), (1.0, 30.0, 200.0), 0.002),
]


@pytest.mark.parametrize(("num", "den", "dt"), CASES)
def test_bilinear_biquad_is_scipy_bilinear(num, den, dt):
    b, a = bilinear_biquad(num, den, dt)
    # scipy (3-term polynomials, leading zeros kept) and numpy polynomial algebra
    bz, az = signal.bilinear(list(num), list(den), fs=1.0 / dt)
    if len(bz) == len(az) == 3:  # scipy trims a first-order result to 2 terms
        np.testing.assert_allclose(b, bz / az[0], rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(a, az[1:] / az[0], rtol=1e-10, atol=1e-13)
    bz, az = _poly_tustin(num, den, dt)
    np.testing.assert_allclose(b, bz / az[0], rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(a, az[1:] / az[0], rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize(("num", "den", "dt"), CASES[:2])
def test_biquad_filters_like_lfilter_and_resets_to_steady_state(num, den, dt):
    b, a = bilinear_biquad(num, den, dt)
    f = Biquad(b, a)
    assert (f.s1, f.s2) == (0.0, 0.0)
    x = np.random.default_rng(0).normal(size=200)
    want = signal.lfilter(b, [1.0, *a], x)
    np.testing.assert_allclose([f(v) for v in x], want, rtol=1e-6, atol=1e-9)
    # reset(x0): the states of a constant input x0 (scipy's lfilter_zi), output g x0 for ever
    x0 = 1.7
    f.reset(x0)
    zi = signal.lfilter_zi(b, [1.0, *a]) * x0
    np.testing.assert_allclose([f.s1, f.s2], zi, rtol=1e-10, atol=1e-12)
    g = sum(b) / (1.0 + sum(a))
    for _ in range(5):
        assert f(x0) == pytest.approx(g * x0, rel=1e-10)
    y = signal.lfilter(b, [1.0, *a], x[:50], zi=zi)[0]
    f.reset(x0)
    np.testing.assert_allclose([f(v) for v in x[:50]], y, rtol=1e-6, atol=1e-9)
    f.reset()
    assert (f.s1, f.s2) == (0.0, 0.0)


# ------------------------------------------------------------------ SeaParams, SeaGains


def test_sea_nominal_and_gain_defaults():
    s = SeaParams()
    assert s.stiffness_nm_rad == 300.0 and s.damping_nms_rad == 0.3
    assert s.inertia_kg_m2 == pytest.approx(4.0e-5 * 36.0**2 + 1.0e-5, rel=1e-15)
    assert s.natural_hz == pytest.approx(math.sqrt(300.0 / 0.05185) / (2 * math.pi), rel=1e-12)
    assert SeaParams(stiffness_nm_rad=400.0, inertia_kg_m2=0.1).natural_hz == pytest.approx(
        math.sqrt(4000.0) / (2 * math.pi)
    )
    assert s.as_dict() == {
        "stiffness_nm_rad": 300.0,
        "inertia_kg_m2": s.inertia_kg_m2,
        "damping_nms_rad": 0.3,
    }
    # docs/controllers.md: kp 6, ki 20 /s, kd 0.048 s, D at 80 Hz on the measurement,
    # feed-forward P_n(0) = 1, DOB Q cut-off 25 Hz, zeta 0.707
    assert SeaGains().as_dict() == {
        "kp": 6.0,
        "ki": 20.0,
        "kd": 0.048,
        "d_cutoff_hz": 80.0,
        "d_setpoint_weight": 0.0,
        "feedforward": 1.0,
        "dob_cutoff_hz": 25.0,
        "dob_zeta": 0.7071,
    }


# ------------------------------------------------------------------ SeaController


def _coeffs(f):
    return np.array([f.b0, f.b1, f.b2, f.a1, f.a2])


def _tustin_norm(num, den, dt):
    bz, az = _poly_tustin(num, den, dt)
    return bz / az[0], az / az[0]


def test_controller_filters_are_the_documented_blocks():
    g = SeaGains(d_cutoff_hz=60.0, dob_cutoff_hz=20.0, dob_zeta=0.5)
    sp = SeaParams(stiffness_nm_rad=250.0, inertia_kg_m2=0.06, damping_nms_rad=0.4)
    c = SeaController(dt_s=0.002, sea=sp, gains=g)
    wd, wq = 2 * math.pi * 60.0, 2 * math.pi * 20.0
    bd, ad = _tustin_norm([0.0, 1.0, 0.0], [0.0, 1.0 / wd, 1.0], 0.002)
    np.testing.assert_allclose(_coeffs(c._d_filter), [*bd, *ad[1:]], rtol=1e-10, atol=1e-12)
    qden = [1.0, 2 * 0.5 * wq, wq * wq]
    # Q(s) P_n^{-1}(s) = wq^2 (J s^2 + b s + K) / K / (s^2 + 2 zeta wq s + wq^2)
    bp, ap = _tustin_norm([wq * wq * 0.06 / 250.0, wq * wq * 0.4 / 250.0, wq * wq], qden, 0.002)
    np.testing.assert_allclose(_coeffs(c._q_pinv), [*bp, *ap[1:]], rtol=1e-10, atol=1e-12)
    bq, aq = _tustin_norm([0.0, 0.0, wq * wq], qden, 0.002)
    np.testing.assert_allclose(_coeffs(c._q_u), [*bq, *aq[1:]], rtol=1e-10, atol=1e-12)
    assert c.dt == 0.002 and c.sea is sp and c.gains is g and c.dob is True
    # default: the ideal actuator on its own, the class values when given
    assert SeaController(dt_s=DT).motor.p == MotorParams.ideal()
    assert SeaController(dt_s=DT, motor=MotorParams()).motor.p == MotorParams()
    assert SeaController(dt_s=DT).sea == SeaParams() and SeaController(dt_s=DT).gains == SeaGains()
    assert SeaController(dt_s=DT, dob=0).dob is False
    # the actuator runs at the loop's period and takes the loop's noise seed
    j = X.ROTOR_INERTIA_KG_M2 * 36.0**2
    assert SeaController(dt_s=0.002, motor=MotorParams()).motor.slope_max == pytest.approx(
        0.5 * j / 0.002, rel=1e-12
    )
    a = SeaController(dt_s=DT, motor=MotorParams(), rng=5).motor
    b = MotorModel(MotorParams(), rng=5)
    assert [a.apply(0.0, 0.0) for _ in range(3)] == [b.apply(0.0, 0.0) for _ in range(3)]


class Df1:
    """Independent: a second-order section in direct form I, started at rest at input x0."""

    def __init__(self, b, a, x0):
        self.b, self.a = b, a
        y0 = sum(b) / sum(a) * x0
        self.x, self.y = [x0, x0], [y0, y0]

    def __call__(self, v):
        b, a = self.b, self.a
        y = (
            b[0] * v + b[1] * self.x[0] + b[2] * self.x[1] - a[1] * self.y[0] - a[2] * self.y[1]
        ) / a[0]
        self.x, self.y = [v, self.x[0]], [y, self.y[0]]
        return y


def _poly_tustin(num, den, dt):
    """Independent: substitute s = c (z - 1)/(z + 1) in (n2 s^2 + n1 s + n0)/(d2 s^2 + ...) and
    multiply by (z + 1)^2 by numpy polynomial arithmetic (coefficients in z^-1)."""
    c = 2.0 / dt
    zm1, zp1 = np.array([1.0, -1.0]), np.array([1.0, 1.0])

    def p(q):
        return (
            q[0] * c * c * np.polymul(zm1, zm1)
            + q[1] * c * np.polymul(zm1, zp1)
            + q[2] * np.polymul(zp1, zp1)
        )

    return p(num), p(den)


@pytest.mark.parametrize("dob", [True, False])
def test_pid_dob_tick_matches_an_independent_recursion(dob):
    dt = 0.001
    g = SeaGains(kp=4.0, ki=30.0, kd=0.02, d_setpoint_weight=0.3, feedforward=0.8)
    sp = SeaParams()
    c = SeaController(dt_s=dt, sea=sp, gains=g, dob=dob)
    tau0 = 1.5
    c.reset(tau0)
    assert c.u_prev == tau0 and c.integral == 0.0 and c.w_hat == 0.0
    assert (c.current, c.flags, c.applied) == (0.0, 0, 0.0)
    K, J, b = sp.stiffness_nm_rad, sp.inertia_kg_m2, sp.damping_nms_rad
    wd, wq = 2 * math.pi * g.d_cutoff_hz, 2 * math.pi * g.dob_cutoff_hz
    qden = (1.0, 2 * g.dob_zeta * wq, wq * wq)
    D = Df1(*_poly_tustin((0.0, 1.0, 0.0), (0.0, 1.0 / wd, 1.0), dt), (0.3 - 1.0) * tau0)
    Qp = Df1(*_poly_tustin((wq * wq * J / K, wq * wq * b / K, wq * wq), qden, dt), tau0)
    Qu = Df1(*_poly_tustin((0.0, 0.0, wq * wq), qden, dt), tau0)
    rng = np.random.default_rng(4)
    refs = tau0 + np.cumsum(rng.normal(0.0, 0.3, 300))
    meas = refs + rng.normal(0.0, 0.5, 300)
    integral, u_prev = 0.0, tau0
    for r, t in zip(refs, meas, strict=True):
        e = r - t
        u = 0.8 * r + 4.0 * e + 30.0 * integral + 0.02 * D(0.3 * r - t)
        w = Qp(t) - Qu(u_prev) if dob else 0.0
        u -= w
        integral += e * dt
        u_prev = u
        got = c.step(r, t, 0.0)
        assert c.flags == 0
        assert got == pytest.approx(u / 3.6, rel=1e-9, abs=1e-10)
        assert c.current == got == c.applied
        assert c.w_hat == pytest.approx(w, rel=1e-9, abs=1e-10)
        assert c.integral == pytest.approx(integral, rel=1e-12, abs=1e-15)
        assert c.u_prev == pytest.approx(u, rel=1e-9, abs=1e-10)


def test_integrator_freezes_while_saturated_unless_the_error_unwinds_it():
    g = SeaGains(kd=0.0)
    c = SeaController(dt_s=DT, gains=g, dob=False)
    c.step(100.0, 0.0, 0.0)  # far beyond the current limit, e u > 0: frozen
    assert c.flags == CURRENT_LIMIT and c.current == 12.0 and c.integral == 0.0
    assert c.u_prev == pytest.approx(12.0 * 3.6)
    # power limited with the error of the other sign than the command: integrates
    c.reset()
    c.step(-10.0, -10.5, 20.0)  # e = 0.5, u = -10 + 3 = -7 Nm, cut to -P/(Kt N w)
    assert c.flags == POWER_LIMIT and c.current == pytest.approx(-120.0 / (3.6 * 20.0))
    assert c.integral == pytest.approx(0.5 * DT, rel=1e-12)
    c.reset()
    c.step(-10.0, -9.5, 20.0)  # e = -0.5, u = -13 Nm: same sign, frozen
    assert c.flags == POWER_LIMIT and c.integral == 0.0
    c.reset()
    c.step(50.0, 49.99, 0.0)  # e = 0.01, u = 50.06 Nm > 43.2: e u = 0.5 > 0, frozen
    assert c.flags == CURRENT_LIMIT and c.integral == 0.0
    c.reset()
    c.step(2.0, 0.5, 0.0)  # no limit: integrates
    assert c.flags == 0 and c.integral == pytest.approx(1.5 * DT, rel=1e-12)


def test_the_dob_sees_the_applied_not_the_unlimited_command():
    c = SeaController(dt_s=DT)
    ref = SeaController(dt_s=DT)
    c.step(100.0, 0.0, 0.0)
    ref.step(100.0, 0.0, 0.0)
    assert c.flags == CURRENT_LIMIT and c.u_prev == pytest.approx(12.0 * 3.6, rel=1e-12)
    w_applied = ref._q_pinv(0.0) - ref._q_u(12.0 * 3.6)
    c.step(0.0, 0.0, 0.0)
    assert c.w_hat == pytest.approx(w_applied, rel=1e-12)


def test_a_non_finite_input_restarts_the_loop_but_not_the_actuator():
    c = SeaController(dt_s=DT, motor=MotorParams(current_noise_a=0.0))
    c.step(3.0, 1.0, 0.2, angle_out=0.01)
    c.step(3.0, 1.2, 0.2, angle_out=0.0102)
    angle = c.motor.angle_out
    assert c.integral != 0.0 and c.motor.passive_a != 0.0
    assert c.step(float("nan"), 1.3, 0.2, angle_out=0.0104) == 0.0
    assert (c.current, c.flags, c.integral, c.applied, c.w_hat) == (0.0, NON_FINITE, 0.0, 0.0, 0.0)
    assert c.motor.passive_a == 0.0 and c.motor.angle_out == 0.0104 != angle
    ts = c.motor.sense_spring_torque(1.3, 300.0)
    assert c.u_prev == ts and c._q_u.s1 != 0.0
    # the loop restarted at rest at the measured torque: a tick at tau_ref = tau_s = ts
    fresh = SeaController(dt_s=DT, motor=MotorParams.ideal())
    fresh.reset(ts)
    assert c.step(ts, ts, 0.0, angle_out=0.0104) == pytest.approx(
        fresh.step(ts, ts, 0.0) + c.motor.passive_a, rel=1e-9, abs=1e-12
    )
    # a non-finite spring torque: restarted at 0
    assert c.step(1.0, float("inf"), 0.0) == 0.0 and c.u_prev == 0.0 and c.flags == NON_FINITE


def test_step_wires_the_encoders_and_the_actuator():
    p = MotorParams(current_noise_a=0.0)
    g = SeaGains(ki=0.0, kd=0.0)
    c = SeaController(dt_s=DT, gains=g, dob=False, motor=p)
    twin = MotorModel(p, dt_s=DT)
    tau_ref, tau_s, omega, angle = 4.0, 1.2345, 0.4, 0.0023
    ts = twin.sense_spring_torque(tau_s, 300.0)
    assert ts != tau_s
    w_meas = twin.advance(omega, DT, angle)
    i = (tau_ref + 6.0 * (tau_ref - ts)) / 3.6
    i_lim, fl = twin.limit(i, w_meas)
    assert fl == 0 and i_lim == i and w_meas != 0.0
    want = twin.apply(i_lim, omega, omega * DT, tau_s)
    assert c.step(tau_ref, tau_s, omega, angle_out=angle) == pytest.approx(want, rel=1e-12)
    assert c.current == pytest.approx(i, rel=1e-12) and c.motor.angle_out == angle
    # an explicit gear load replaces the spring torque in the load-dependent friction
    c2 = SeaController(dt_s=DT, gains=g, dob=False, motor=p)
    twin2 = MotorModel(p, dt_s=DT)
    twin2.advance(omega, DT, angle)
    want2 = twin2.apply(i, omega, omega * DT, 20.0)
    assert want2 != want
    assert c2.step(tau_ref, tau_s, omega, angle_out=angle, load_nm=20.0) == pytest.approx(
        want2, rel=1e-12
    )
    # the limits see the encoder's speed: a count step over the speed limit cuts the current
    c3 = SeaController(dt_s=DT, gains=g, dob=False, motor=p)
    c3.step(1.0, 0.0, 0.0, angle_out=0.0)
    c3.step(1.0, 0.0, 0.0, angle_out=0.01)  # 10 rad/s by the encoder, 0 true
    assert c3.flags & SPEED_LIMIT and c3.current == 0.0


def test_reset_keeps_or_restarts_the_actuator():
    c = SeaController(dt_s=DT, motor=MotorParams())
    c.step(1.0, 0.5, 0.3, angle_out=0.02)
    c.reset(actuator=False)
    assert c.motor.angle_out == 0.02 and c.integral == 0.0 and c.flags == 0
    c.reset()
    assert c.motor.angle_out == 0.0 and c.motor._counts_prev == 0.0
    # the derivative filter starts at rest at its input (c - 1) tau_s0: output 0 for a held
    # tau_ref = tau_s = tau_s0 with a set-point weight
    g = SeaGains(d_setpoint_weight=0.5, ki=0.0)
    d = SeaController(dt_s=DT, gains=g, dob=True)
    d.reset(2.0)
    assert d.step(2.0, 2.0, 0.0) == pytest.approx(2.0 / 3.6, rel=1e-12)
    assert d.w_hat == pytest.approx(0.0, abs=1e-12)


def test_open_loop_is_the_limited_feed_forward():
    c = SeaController(dt_s=DT)
    c.step(3.0, 1.0, 0.0)
    assert c.open_loop(7.2, 0.0) == pytest.approx(2.0) and c.current == pytest.approx(2.0)
    assert c.integral == 0.0 and c.u_prev == 0.0 and c.flags == 0
    assert c.open_loop(100.0, 0.0) == 12.0 and c.flags == CURRENT_LIMIT
    # the ideal actuator has no encoder: the true speed, no rotor state moved
    c.open_loop(1.0, 2.0)
    c.open_loop(1.0, 2.0)
    assert c.motor.angle_out == 0.0 and c.motor._omega_prev == 0.0
    assert c.open_loop(40.0, 4.0) == pytest.approx(120.0 / (3.6 * 4.0))
    assert c.flags == POWER_LIMIT
    # with the actuator's non-idealities: measured speed from the encoder, friction at load_nm
    p = MotorParams(current_noise_a=0.0)
    n = SeaController(dt_s=DT, motor=p)
    twin = MotorModel(p, dt_s=DT)
    n.motor.angle_out = twin.angle_out = 0.5
    n.motor._omega_prev = twin._omega_prev = 1.0
    w_meas = twin.advance(1.0, DT)
    i, fl = twin.limit(7.2 / 3.6, w_meas)
    want = twin.apply(i, 1.0, 1.0 * DT, 15.0)
    assert n.open_loop(7.2, 1.0, 15.0) == pytest.approx(want, rel=1e-12)
    assert n.applied == pytest.approx(want, rel=1e-12) and n.current == i
    assert n.motor.angle_out == pytest.approx(0.5 + DT)
    # default gear load 0
    n2 = SeaController(dt_s=DT, motor=p)
    twin2 = MotorModel(p, dt_s=DT)
    i2, _ = twin2.limit(2.0, twin2.advance(1.0, DT))
    assert n2.open_loop(7.2, 1.0) == pytest.approx(twin2.apply(i2, 1.0, DT, 0.0), rel=1e-12)


def test_parameters_name_every_gain_and_both_models():
    c = SeaController(dt_s=DT, dob=False, motor=MotorParams())
    p = c.parameters()
    assert p == {
        **{f"sea_{k}": v for k, v in SeaGains().as_dict().items()},
        "sea_dob": False,
        "sea_nominal": SeaParams().as_dict(),
        "motor": MotorParams().as_dict(),
    }
    assert p["sea_kp"] == 6.0 and p["motor"]["cogging_nm"] == X.MOTOR_COGGING_NM


@pytest.mark.parametrize(
    "name", ["kt_nm_a", "gear_ratio", "max_current_a", "max_rotor_speed_rad_s", "rated_power_w"]
)
@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), True, "3"])
def test_a_motor_rating_must_be_a_finite_positive_number(name, bad):
    """Ratings a division or a clamp uses (kt and gear divide, max_current clamps: -1 A would
    reverse every command) are refused when built, one line naming the field and the value."""
    import dataclasses

    from exolift.errors import ExoliftError

    with pytest.raises(ExoliftError) as e:
        dataclasses.replace(MotorParams(), **{name: bad})
    msg = str(e.value)
    assert "\n" not in msg and f"MotorParams.{name}={bad!r}" in msg and "> 0" in msg


RATINGS = ("kt_nm_a", "gear_ratio", "max_current_a", "max_rotor_speed_rad_s", "rated_power_w")


@pytest.mark.parametrize("name", RATINGS)
@pytest.mark.parametrize("bad", [0, -0.0, -2.5, float("nan"), float("-inf"), False, None, "3"])
def test_a_bad_motor_rating_is_refused_with_the_whole_message(name, bad):
    assert _message(**{name: bad}) == (
        f"MotorParams.{name}={bad!r} must be a finite number > 0 (a motor's rating; "
        "sim/exo.py has the class values)"
    )


@pytest.mark.parametrize("name", RATINGS)
def test_any_finite_positive_rating_is_kept_int_float_or_numpy(name):
    # no lower bound but 0 (a rating below 1 is a rating) and ints and numpy floats are numbers
    for v in (5e-324, 0.5, 1, 3, np.float64(2.5), 1e300):
        assert getattr(MotorParams(**{name: v}), name) == v
