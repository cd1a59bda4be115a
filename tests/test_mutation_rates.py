"""controllers/rates.py: the checks that mutation testing (docs/mutation.md) found missing.

What is accepted (every rate that divides the physics rate, equal neighbouring rates, slow
rates below 1 Hz, the rounding of ``1 / dt``), what is refused (zero, negative, non-finite
rates and timesteps, a loop a hair faster than physics), and that each one-line error names
the key, the value and the fix, with the suggested rates computed independently here.
"""

from __future__ import annotations

import math
import re

import pytest

from exolift.controllers.rates import MIN_SEA_HZ, RateError, Rates


def names(message: str, *phrases: str) -> None:
    """``message`` names each phrase as written (case-sensitive, not glued to other word
    characters)."""
    for p in phrases:
        assert re.search(rf"(?<!\w){re.escape(p)}(?!\w)", message), (p, message)


def divisors_desc(n: int, at_least: float = 0.0) -> list[int]:
    """Independent: the integer divisors of ``n`` that are >= ``at_least``, largest first."""
    return [d for d in range(n, 0, -1) if n % d == 0 and d >= at_least]


def refused(rates: Rates, physics_dt: float | None = None) -> str:
    with pytest.raises(RateError) as e:
        rates.validate(physics_dt)
    msg = str(e.value)
    assert "\n" not in msg
    return msg


# ------------------------------------------------------------------ for_timestep


def test_for_timestep_sets_the_physics_rate_and_passes_the_other_rates_on():
    r = Rates.for_timestep(0.0005, sea_hz=2000.0, imu_hz=200.0, mid_hz=100.0)
    assert r.physics_hz == pytest.approx(2000.0, rel=1e-12)
    assert (r.sea_hz, r.imu_hz, r.mid_hz, r.perception_hz) == (2000.0, 200.0, 100.0, 10.0)
    assert r.every("sea_hz") == 1 and r.every("imu_hz") == 10 and r.every("mid_hz") == 20


@pytest.mark.parametrize("dt", [0.0, -0.001, math.inf, -math.inf, math.nan, "0.001", None])
def test_for_timestep_refuses_a_non_positive_or_non_finite_step_naming_the_fix(dt):
    with pytest.raises(RateError) as e:
        Rates.for_timestep(dt)
    names(str(e.value), "timestep", repr(dt), "set model.opt.timestep > 0")


def test_the_rounding_of_one_over_dt_is_tolerated_at_any_ratio():
    """1/1e-5 is 99999.99999999999 in floating point: a 1 Hz perception loop is 99999.999...
    physics steps, off an integer by 1.5e-11, which the tolerance (relative to the ratio) must
    accept; and slow loops below 1 Hz are rates too."""
    r = Rates.for_timestep(1e-5, sea_hz=1000.0, imu_hz=100.0, mid_hz=10.0, perception_hz=1.0)
    assert r.every("perception_hz") == 100000
    r = Rates(perception_hz=0.5).validate(0.001)
    assert r.every("perception_hz") == 2000


# ------------------------------------------------------------------ validate: each rate


@pytest.mark.parametrize("name", ["physics_hz", "sea_hz", "imu_hz", "mid_hz", "perception_hz"])
@pytest.mark.parametrize("bad", [0.0, -1.0, -1000.0, math.inf, math.nan])
def test_a_rate_must_be_a_positive_finite_number(name, bad):
    msg = refused(Rates(**{name: bad}))
    names(msg, f"{name}={bad!r}", "positive number of Hz")


def test_physics_rate_must_match_the_timestep_and_the_fix_names_the_right_rate():
    msg = refused(Rates(physics_hz=1000.0), 0.002)
    names(msg, "physics_hz=1000", "0.002", "set physics_hz=500")
    msg = refused(Rates(physics_hz=1000.0), 0.0005)
    names(msg, "set physics_hz=2000")
    Rates(physics_hz=1000.0).validate(0.001)


def test_a_loop_faster_than_physics_is_refused_even_within_the_ratio_tolerance():
    """sea_hz 5e-7 above physics: its ratio (0.9999995) is within the 1e-6 integer tolerance,
    but no loop can tick more often than the physics steps."""
    msg = refused(Rates(physics_hz=1000.0, sea_hz=1000.0005))
    names(msg, "sea_hz=1000", "physics_hz=1000")
    Rates(physics_hz=1000.0, sea_hz=1000.0).validate()  # equal is fine


@pytest.mark.parametrize(
    "physics_hz,kw,name",
    [
        (1000.0, dict(imu_hz=300.0), "imu_hz"),
        (1000.0, dict(mid_hz=30.0), "mid_hz"),
        (2000.0, dict(sea_hz=2000.0, perception_hz=3.0), "perception_hz"),
        (2520.0, dict(sea_hz=2520.0, imu_hz=100.0), "imu_hz"),  # 48 divisors
        (1009.0, dict(sea_hz=1009.0, imu_hz=100.0, mid_hz=1.0, perception_hz=1.0), "imu_hz"),
    ],
)
def test_a_non_divisor_rate_names_the_largest_divisors_of_the_physics_rate(physics_hz, kw, name):
    msg = refused(Rates(physics_hz=physics_hz, **kw))
    offered = ", ".join(str(d) for d in divisors_desc(int(physics_hz))[:8])
    names(msg, f"{name}={kw[name]:g} Hz", f"physics_hz={physics_hz:g}", f"pick one of {offered} Hz")


# ------------------------------------------------------------------ validate: between rates


def test_sea_loop_below_1_khz_offers_the_divisors_at_or_above_1_khz():
    assert MIN_SEA_HZ == 1000.0  # docs/controllers.md Rates: the SEA loop needs >= 1 kHz
    msg = refused(Rates(physics_hz=2000.0, sea_hz=500.0, imu_hz=100.0))
    names(msg, "sea_hz=500 Hz", "1000 Hz", "pick one of 2000, 1000 Hz")
    msg = refused(Rates(physics_hz=6000.0, sea_hz=600.0, imu_hz=100.0))
    offered = ", ".join(str(d) for d in divisors_desc(6000, 1000.0)[:8])
    assert offered == "6000, 3000, 2000, 1500, 1200, 1000"
    names(msg, f"pick one of {offered} Hz")
    # no divisor reaches 1 kHz: the fix is a faster physics step
    msg = refused(Rates(physics_hz=500.0, sea_hz=500.0, imu_hz=100.0))
    names(msg, "sea_hz=500 Hz", "none (use physics >= 1000 Hz)")


def test_equal_neighbouring_rates_are_allowed_faster_ones_refused_naming_the_fix():
    """docs: the law no faster than the SEA loop, perception no faster than the law."""
    Rates(sea_hz=1000.0, imu_hz=1000.0, mid_hz=1000.0, perception_hz=1000.0).validate(0.001)
    msg = refused(Rates(physics_hz=2000.0, sea_hz=1000.0, imu_hz=100.0, mid_hz=2000.0))
    names(msg, "mid_hz=2000 Hz", "sea_hz=1000 Hz", "set mid_hz <= sea_hz")
    msg = refused(Rates(mid_hz=100.0, perception_hz=200.0))
    names(msg, "perception_hz=200 Hz", "mid_hz=100 Hz", "set perception_hz <= mid_hz")


def test_as_dict_is_the_rates_as_floats():
    d = Rates(physics_hz=2000, sea_hz=1000, imu_hz=200, mid_hz=100, perception_hz=10).as_dict()
    assert d == {
        "physics_hz": 2000.0,
        "sea_hz": 1000.0,
        "imu_hz": 200.0,
        "mid_hz": 100.0,
        "perception_hz": 10.0,
    }
    assert all(type(v) is float for v in d.values())
