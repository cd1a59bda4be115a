"""controllers/estimation.py: the checks that mutation testing (docs/mutation.md) found missing.

The complementary filter's admissible ``alpha`` ([0, 1), paper l.163: 0.98) and its default
period (the 100 Hz IMU: time constant 0.49 s), a start from a given tilt, and the trunk
estimator's bumpless start of the filtered derivative, each against a recursion written out
here (not the code under test).
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from exolift.controllers.estimation import (
    COMPLEMENTARY_ALPHA,
    DERIVATIVE_TAU_S,
    ComplementaryFilter,
    FilteredDerivative,
    TrunkEstimator,
    filtered_derivative_coeffs,
)
from exolift.errors import InvalidInputError


def names(message: str, *phrases: str) -> None:
    for p in phrases:
        assert re.search(rf"(?<!\w){re.escape(p)}(?!\w)", message), (p, message)


def test_default_filter_runs_at_the_100_hz_imu_rate():
    """estimation.py docstring: time constant alpha T / (1 - alpha) = 0.49 s at 100 Hz."""
    cf = ComplementaryFilter()
    assert cf.alpha == COMPLEMENTARY_ALPHA == 0.98 and cf.dt_s == 0.01
    assert cf.time_constant_s == pytest.approx(0.98 * 0.01 / 0.02, rel=1e-12)
    assert round(cf.time_constant_s, 2) == 0.49
    f = FilteredDerivative()
    assert (f.tau_s, f.dt_s) == (DERIVATIVE_TAU_S, 0.01)


def test_alpha_zero_is_the_accelerometer_alone():
    cf = ComplementaryFilter(0.0, 0.01)
    cf.reset(0.5)
    for rate, acc in ((3.0, 0.1), (-2.0, -0.4), (0.0, 0.25)):
        assert cf.update(rate, acc) == acc


@pytest.mark.parametrize("alpha", [1.0, 1.5, -0.01, math.nan])
def test_alpha_outside_zero_one_is_refused_naming_it(alpha):
    """alpha = 1 would integrate the gyro alone (drift, infinite time constant)."""
    with pytest.raises(InvalidInputError) as e:
        ComplementaryFilter(alpha, 0.01)
    names(str(e.value), f"alpha={alpha!r}", "[0, 1)")


def test_reset_to_a_tilt_starts_the_recursion_there():
    dt, a = 0.01, 0.98
    cf = ComplementaryFilter(a, dt)
    cf.reset(0.3)
    assert cf.theta == 0.3
    th = 0.3
    for rate, acc in ((0.0, 0.3), (0.5, 0.2), (-1.0, 0.6)):
        th = a * (th + dt * rate) + (1 - a) * acc  # by hand
        assert cf.update(rate, acc) == pytest.approx(th, rel=1e-15)
    # reset(None): the first sample is taken as is
    cf.reset()
    assert cf.update(5.0, -0.2) == -0.2


def test_trunk_estimator_derivative_starts_bumpless_and_then_filters():
    """The first sample sets the derivative filter at rest at the current rate (no kick from
    a step 0 -> thd), and every later sample goes through H(z) = b0 (1 - z^-1)/(1 + a1 z^-1)."""
    dt = 0.01
    (b0, _), (_, a1) = filtered_derivative_coeffs(DERIVATIVE_TAU_S, dt)
    t = np.arange(200) * dt
    thd = 0.8 + 0.5 * np.sin(2 * np.pi * 0.7 * t)  # already rotating at the first sample
    est = TrunkEstimator(dt)
    out = np.array([est.update([0.0, w, 0.0], [0.0, 0.0, 9.81])[2] for w in thd])
    ref = np.empty_like(thd)
    x1, y1 = thd[0], 0.0
    for k, x in enumerate(thd):
        ref[k] = y1 = b0 * (x - x1) - a1 * y1
        x1 = x
    assert out[0] == 0.0
    np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-12)
    assert np.max(np.abs(out)) > 1.0  # it does follow the changing rate
    # reset: bumpless again at the new first sample
    est.reset()
    assert est.update([0.0, -2.0, 0.0], [0.0, 0.0, 9.81]) == (0.0, -2.0, 0.0)
    assert est.update([0.0, -2.0, 0.0], [0.0, 0.0, 9.81])[2] == 0.0


@pytest.mark.parametrize("tau,dt", [(0.3, 0.01), (0.1, 0.002), (0.05, 0.001)])
def test_derivative_coefficients_are_scipys_bilinear_transform(tau, dt):
    import scipy.signal as sig

    bz, az, _ = sig.cont2discrete(([1.0, 0.0], [tau, 1.0]), dt, method="bilinear")
    b, a = filtered_derivative_coeffs(tau, dt)
    np.testing.assert_allclose(b, np.ravel(bz), rtol=1e-12)
    np.testing.assert_allclose(a, az, rtol=1e-12)


@pytest.mark.parametrize("tau,dt", [(0.0, 0.01), (-0.3, 0.01), (0.3, 0.0), (0.3, -0.01), (0, 0)])
def test_derivative_refuses_a_non_positive_time_constant_or_period(tau, dt):
    with pytest.raises(InvalidInputError) as e:
        filtered_derivative_coeffs(tau, dt)
    names(str(e.value), "tau_s and dt_s must be positive")
    with pytest.raises(InvalidInputError):
        FilteredDerivative(tau, dt)


def test_trunk_estimator_uses_its_own_period_alpha_and_time_constant():
    """theta and thdd at a non-default rate, alpha and tau against the recursions by hand
    (module docstring), from a first sample that starts both filters."""
    dt, alpha, tau = 0.002, 0.9, 0.1
    (b0, _), (_, a1) = filtered_derivative_coeffs(tau, dt)
    assert b0 == pytest.approx(2.0 / (2 * tau + dt)) and a1 == pytest.approx(
        (dt - 2 * tau) / (2 * tau + dt)
    )
    est = TrunkEstimator(dt, alpha=alpha, tau_s=tau)
    rng = np.random.default_rng(4)
    gyro = rng.normal(0.0, 1.0, 300)
    tilt = rng.normal(0.3, 0.2, 300)
    th, x1, y1 = None, gyro[0], 0.0
    for w, t in zip(gyro, tilt, strict=True):
        accel = [-9.81 * math.sin(t), 0.0, 9.81 * math.cos(t)]
        got = est.update([0.0, w, 0.0], accel)
        th = t if th is None else alpha * (th + dt * w) + (1 - alpha) * t
        y1 = b0 * (w - x1) - a1 * y1
        x1 = w
        assert got == pytest.approx((th, w, y1), rel=1e-9, abs=1e-12)
        assert (est.theta, est.thd, est.thdd) == got


def test_estimates_read_zero_before_the_first_sample():
    """Fresh or reset, before any IMU sample: upright and still (0, 0, 0)."""
    est = TrunkEstimator(0.01)
    assert (est.theta, est.thd, est.thdd) == (0.0, 0.0, 0.0)
    est.update([0.0, 1.0, 0.0], [-5.0, 0.0, 8.0])
    est.update([0.0, 2.0, 0.0], [-5.0, 0.0, 8.0])
    est.reset()
    assert (est.theta, est.thd, est.thdd) == (0.0, 0.0, 0.0)
    cf = ComplementaryFilter()
    cf.update(0.0, 0.7)
    cf.reset()
    assert cf.theta == 0.0
