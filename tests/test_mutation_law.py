"""controllers/law.py: the checks that mutation testing (docs/mutation.md) found missing.

Each test asserts something the product relies on: the validation rules of the gains and the
payload levels (what is refused, what is accepted, and that the one-line error names the key,
the value and the fix), the payload policies' table, and the upper-body gravity numbers the
tuning rule uses, checked against an independent calculation on a small asymmetric model.
Fast (no physics beyond one ``mj_forward`` of a 5-body model).
"""

from __future__ import annotations

import math
import re

import mujoco
import numpy as np
import pytest

from exolift.controllers import law
from exolift.controllers.law import (
    LEVELS,
    AdaptivePolicy,
    LawParams,
    PayloadGains,
    StaticPolicy,
    calibrate_payload_gains,
    policy_for_condition,
    upper_body_gravity,
)
from exolift.errors import ExoliftError, InvalidInputError


def names(message: str, *phrases: str) -> None:
    """``message`` names each phrase as written (case-sensitive, not glued to other word
    characters): what a user reads to find the key, the value and the fix."""
    for p in phrases:
        assert re.search(rf"(?<!\w){re.escape(p)}(?!\w)", message), (p, message)


# ------------------------------------------------------------------ the gains' rules


def test_gain_rule_checks_its_bounds_and_names_key_and_value():
    """``_gain(**bounds)`` is what every LawParams field is checked with: it returns the value
    as a float inside the bounds, and refuses one outside naming the key and the value."""
    check = law._gain(ge=0.0, le=10.0, why="Nm/rad")
    assert check("k_theta", 3) == 3.0 and isinstance(check("k_theta", 3), float)
    assert check("k_theta", 0.0) == 0.0 and check("k_theta", 10.0) == 10.0
    for bad in (-0.5, 10.5):
        with pytest.raises(InvalidInputError) as e:
            check("k_theta", bad)
        names(str(e.value), "k_theta", repr(bad), "Nm/rad")
    with pytest.raises(InvalidInputError) as e:
        check("k_theta", "3")
    names(str(e.value), "k_theta")


@pytest.mark.parametrize(
    "field,bad",
    [
        ("k_theta", -1.0),
        ("k_v", -0.1),
        ("alpha_e", 1001.0),
        ("omega_e", 0.0),
        ("a_e", 0.0),
        ("eps", 0.0),
        ("eps", 11.0),
    ],
)
def test_law_params_refuse_out_of_range_gains_naming_them(field, bad):
    with pytest.raises(InvalidInputError) as e:
        LawParams(**{field: bad})
    names(str(e.value), field, repr(bad))


# ------------------------------------------------------------------ payload gains and levels


@pytest.mark.parametrize("bad", [-0.1, math.inf, -math.inf, math.nan])
@pytest.mark.parametrize("field", LEVELS)
def test_payload_gains_refuse_negative_or_non_finite_naming_them(field, bad):
    with pytest.raises(InvalidInputError) as e:
        PayloadGains(**{field: bad})
    names(str(e.value), field, repr(bad), "k_pyl")


def test_payload_gain_zero_is_allowed():
    """k_pyl = 0 is a valid level (no assistance at that class): the rule is ``>= 0``."""
    g = PayloadGains(light=0.0, medium=0.0, heavy=0.0)
    assert [g.level(n) for n in LEVELS] == [0.0, 0.0, 0.0]
    assert StaticPolicy(g, "light").gain(2) == 0.0


def test_unknown_payload_level_is_refused_listing_the_levels():
    g = PayloadGains(0.4, 0.55, 0.8)
    for bad in ("strong", "Light", ""):
        with pytest.raises(ExoliftError) as e:
            g.level(bad)
        names(str(e.value), repr(bad), "light, medium, heavy")
    with pytest.raises(ExoliftError) as e:
        AdaptivePolicy(g, fallback="none")
    names(str(e.value), "'none'", "light, medium, heavy")


def test_adaptive_policy_uses_the_class_table_whatever_the_fallback():
    """Every decided class (0, 1, 2) takes its own level, also with a fallback other than
    light; only undecided classes (-1, anything else) take the fallback (docs "Payload gain")."""
    g = PayloadGains(0.4, 0.55, 0.8)
    for fallback, k_fb in (("light", 0.4), ("medium", 0.55), ("heavy", 0.8)):
        pol = AdaptivePolicy(g, fallback=fallback)
        assert [pol.gain(k) for k in (0, 1, 2)] == [0.4, 0.55, 0.8], fallback
        assert [pol.gain(k) for k in (-1, 3, -2)] == [k_fb] * 3, fallback


def test_unknown_condition_lists_the_conditions():
    with pytest.raises(ExoliftError) as e:
        policy_for_condition("no_exo", PayloadGains())
    names(str(e.value), "'no_exo'", "low, medium, strong, static, adaptive")


# ------------------------------------------------------------------ calibration's messages


@pytest.mark.parametrize(
    "p5,p15,key,value",
    [
        (0.0, 30.0, "peak_5kg_nm", 0.0),
        (-2.0, 30.0, "peak_5kg_nm", -2.0),
        (math.inf, 30.0, "peak_5kg_nm", math.inf),
        (20.0, 0.0, "peak_15kg_nm", 0.0),
        (20.0, math.nan, "peak_15kg_nm", math.nan),
    ],
)
def test_calibration_error_names_the_peak_its_value_and_the_fix(p5, p15, key, value):
    with pytest.raises(ExoliftError) as e:
        calibrate_payload_gains(p5, p15, targets_nm=(10.0, 20.0))
    names(str(e.value), f"{key}={value!r}", "rerun the calibration lift")


def test_calibration_without_targets_names_both_ways_to_give_them():
    with pytest.raises(ExoliftError) as e:
        calibrate_payload_gains(20.0, 40.0)
    names(str(e.value), "calibration", "targets_nm", "rng")
    # either one is enough
    assert calibrate_payload_gains(20.0, 40.0, targets_nm=(10.0, 30.0)).gains.light == 0.5
    assert calibrate_payload_gains(20.0, 40.0, rng=np.random.default_rng(0)).gains.light > 0


# ------------------------------------------------------------------ upper-body gravity

# lumbar subtree: lumbar (20 kg) + thorax (10 kg) + head (5 kg) = 35 kg; the hips at
# different heights (one leg stepped up), so "above the hip centres" is the mean of both.
_MJCF = """
<mujoco>
  <worldbody>
    <body name="human/pelvis" pos="0 0 1.0">
      <geom type="sphere" size="0.05" mass="10"/>
      <body name="human/lumbar" pos="0 0 0.1">
        <geom type="sphere" size="0.05" pos="0.02 0 0.1" mass="20"/>
        <body name="human/thorax" pos="0 0 0.3">
          <geom type="sphere" size="0.05" pos="0 0 0.1" mass="10"/>
          <body name="human/head" pos="0 0 0.3">
            <geom type="sphere" size="0.05" mass="5"/>
          </body>
        </body>
      </body>
      <body name="human/thigh_l" pos="0 0.1 -0.05">
        <geom type="sphere" size="0.05" mass="8"/>
      </body>
      <body name="human/thigh_r" pos="0 -0.1 -0.25">
        <geom type="sphere" size="0.05" mass="8"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def test_upper_body_gravity_is_the_subtree_mass_and_com_above_the_mean_hip_height():
    model = mujoco.MjModel.from_xml_string(_MJCF)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    m, r = upper_body_gravity(model, data)
    # by hand: world heights of the three centres of mass and of the two hip bodies
    z_lumbar, z_thorax, z_head = 1.0 + 0.1 + 0.1, 1.0 + 0.1 + 0.3 + 0.1, 1.0 + 0.1 + 0.3 + 0.3
    z_com = (20 * z_lumbar + 10 * z_thorax + 5 * z_head) / 35.0
    z_hips = 0.5 * ((1.0 - 0.05) + (1.0 - 0.25))
    assert m == pytest.approx(35.0, rel=1e-12)
    assert r == pytest.approx(z_com - z_hips, rel=1e-12)
    # the same numbers under another prefix / body name
    m2, r2 = upper_body_gravity(model, data, body="thorax")
    assert m2 == pytest.approx(15.0, rel=1e-12)
    assert r2 == pytest.approx((10 * z_thorax + 5 * z_head) / 15.0 - z_hips, rel=1e-12)
