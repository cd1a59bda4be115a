"""controllers/imu.py: the checks that mutation testing (docs/mutation.md) found missing.

The noise model of the module docstring, ``y = x + b + n``, term by term: the ideal IMU
(every term zero, nothing drawn, bit for bit), the fixed turn-on bias on every axis, the
seeded turn-on bias (mean, spread and independence per axis over many seeds), and the bias
random walk (it starts at the turn-on bias; its increments are i.i.d. with std
``walk * sqrt(T)`` across the noise blocks), and the validation of the config and the rate.
All seeded, so each statistic is the same number on every run.
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict

import numpy as np
import pytest

from exolift.controllers.imu import ImuConfig, ImuModel
from exolift.errors import InvalidInputError

FIELDS = [
    "gyro_noise_density",
    "gyro_bias_rad_s",
    "gyro_bias_std_rad_s",
    "gyro_bias_walk",
    "accel_noise_density",
    "accel_bias_m_s2",
    "accel_bias_std_m_s2",
    "accel_bias_walk",
]
VECTORS = ("gyro_bias_rad_s", "accel_bias_m_s2")


def names(message: str, *phrases: str) -> None:
    for p in phrases:
        assert re.search(rf"(?<!\w){re.escape(p)}(?!\w)", message), (p, message)


def config(**terms) -> ImuConfig:
    """Every term zero except those given."""
    base = {f: ((0.0, 0.0, 0.0) if f in VECTORS else 0.0) for f in FIELDS}
    return ImuConfig(**{**base, **terms})


# ------------------------------------------------------------------ the ideal IMU


def test_ideal_is_every_term_zero():
    d = asdict(ImuConfig.ideal())
    assert list(d) == FIELDS
    assert d == {f: ((0.0, 0.0, 0.0) if f in VECTORS else 0.0) for f in FIELDS}
    assert ImuConfig.ideal().is_ideal and config().is_ideal
    assert not ImuConfig().is_ideal and not config(gyro_bias_walk=1e-9).is_ideal


def test_ideal_imu_draws_nothing_and_returns_the_signals_bit_for_bit():
    """Module docstring: with every term zero the true signals come back unchanged (bit for
    bit, signed zeros included), and the generator is not touched (other seeded streams that
    share it stay the same)."""
    rng = np.random.default_rng(0)
    state = rng.bit_generator.state
    imu = ImuModel(ImuConfig.ideal(), rate_hz=100.0, rng=rng)
    for _ in range(600):  # more than one noise block
        g, a = imu.sample([-0.0, 1.5, -2.25], [0.1, -0.0, 9.81])
    assert rng.bit_generator.state == state
    assert g == [-0.0, 1.5, -2.25] and a == [0.1, -0.0, 9.81]
    assert math.copysign(1.0, g[0]) == -1.0 and math.copysign(1.0, a[1]) == -1.0


# ------------------------------------------------------------------ validation


@pytest.mark.parametrize("field", [f for f in FIELDS if f not in VECTORS])
def test_a_negative_noise_term_is_refused_naming_it(field):
    with pytest.raises(InvalidInputError) as e:
        config(**{field: -0.001})
    names(str(e.value), f"ImuConfig.{field}", "-0.001")
    assert getattr(config(**{field: 0.002}), field) == 0.002


@pytest.mark.parametrize("field", VECTORS)
@pytest.mark.parametrize("bad", [(0.1, 0.2), (0.1, 0.2, 0.3, 0.4), 0.1, "xyz"])
def test_a_bias_vector_must_be_three_numbers(field, bad):
    with pytest.raises(InvalidInputError) as e:
        config(**{field: bad})
    names(str(e.value), f"ImuConfig.{field}", repr(bad), "pass a 3-vector")


@pytest.mark.parametrize("field", VECTORS)
def test_a_bias_vector_element_is_checked_by_its_index(field):
    with pytest.raises(InvalidInputError) as e:
        config(**{field: (0.0, "a", 0.0)})
    names(str(e.value), f"ImuConfig.{field}[1]")
    assert getattr(config(**{field: [1, -2.5, 0]}), field) == (1.0, -2.5, 0.0)


@pytest.mark.parametrize("rate", [0.0, -100.0, math.inf, math.nan])
def test_imu_rate_must_be_positive_and_finite(rate):
    with pytest.raises(InvalidInputError) as e:
        ImuModel(ImuConfig(), rate_hz=rate, rng=np.random.default_rng(0))
    names(str(e.value), f"rate_hz={rate!r}", "positive")


def test_a_slow_imu_is_still_an_imu():
    imu = ImuModel(config(gyro_noise_density=0.01), rate_hz=0.5, rng=np.random.default_rng(1))
    s = np.array([imu.sample([0, 0, 0], [0, 0, 0])[0] for _ in range(4000)])
    assert s.std() == pytest.approx(0.01 * math.sqrt(0.5), rel=0.05)


# ------------------------------------------------------------------ the turn-on bias


def test_fixed_bias_adds_to_each_axis_of_both_sensors():
    cfg = config(gyro_bias_rad_s=(0.01, -0.02, 0.03), accel_bias_m_s2=(0.1, -0.2, 0.3))
    imu = ImuModel(cfg, rate_hz=200.0, rng=np.random.default_rng(2))
    for _ in range(3):
        g, a = imu.sample([1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
        assert g == pytest.approx([1.01, 1.98, 3.03], abs=1e-15)
        assert a == pytest.approx([4.1, 4.8, 6.3], abs=1e-15)


def test_seeded_turn_on_bias_is_the_fixed_bias_plus_an_independent_draw_per_axis():
    """b0 = fixed + N(0, std^2) per axis: over 3000 seeds, mean = fixed, std = std, the axes
    uncorrelated; it stays for the whole run (no walk, no white noise here)."""
    fixed_g, fixed_a = (0.01, -0.02, 0.03), (0.1, -0.2, 0.3)
    sg, sa = 5.0e-3, 0.03
    cfg = config(
        gyro_bias_rad_s=fixed_g,
        gyro_bias_std_rad_s=sg,
        accel_bias_m_s2=fixed_a,
        accel_bias_std_m_s2=sa,
    )
    gs, acs = [], []
    for seed in range(3000):
        imu = ImuModel(cfg, rate_hz=100.0, rng=np.random.default_rng(seed))
        g, a = imu.sample([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
        if seed < 5:
            assert imu.sample([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]) == (g, a)  # constant
        gs.append(g)
        acs.append(a)
    n = 3000
    for b, fixed, std in ((np.array(gs), fixed_g, sg), (np.array(acs), fixed_a, sa)):
        np.testing.assert_allclose(b.mean(axis=0), fixed, atol=4 * std / math.sqrt(n))
        np.testing.assert_allclose(b.std(axis=0), std, rtol=0.05)
        c = np.corrcoef(b.T)
        assert np.all(np.abs(c[np.triu_indices(3, 1)]) < 0.1)


# ------------------------------------------------------------------ the bias random walk


def test_bias_walk_starts_at_the_turn_on_bias_with_iid_increments_across_blocks():
    """y_k = x + b_k with b_0 the turn-on bias and b_{k+1} - b_k ~ N(0, walk^2 T), so with
    no white noise the first sample is x + b_0 exactly and the sample-to-sample increments
    are i.i.d. N(0, walk^2 T): never exactly zero, std walk sqrt(T), no lag-1 correlation,
    over several of the model's noise blocks."""
    rate, n = 200.0, 3000
    fixed_g, fixed_a = (0.01, -0.02, 0.03), (0.1, -0.2, 0.3)
    wg, wa = 0.05, 0.2
    cfg = config(
        gyro_bias_rad_s=fixed_g, gyro_bias_walk=wg, accel_bias_m_s2=fixed_a, accel_bias_walk=wa
    )
    imu = ImuModel(cfg, rate_hz=rate, rng=np.random.default_rng(9))
    x_g, x_a = [1.0, 2.0, 3.0], [4.0, 5.0, 6.0]
    s = np.array([sum(imu.sample(x_g, x_a), []) for _ in range(n)])
    assert list(s[0]) == [x + b for x, b in zip(x_g + x_a, fixed_g + fixed_a, strict=True)]
    d = np.diff(s, axis=0)
    assert np.all(d != 0.0)
    np.testing.assert_allclose(d[:, :3].std(axis=0), wg / math.sqrt(rate), rtol=0.05)
    np.testing.assert_allclose(d[:, 3:].std(axis=0), wa / math.sqrt(rate), rtol=0.05)
    for k in range(6):
        r = np.corrcoef(d[:-1, k], d[1:, k])[0, 1]
        assert abs(r) < 0.1, (k, r)
