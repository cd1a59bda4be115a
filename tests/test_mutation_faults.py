"""controllers/faults.py: the checks that mutation testing (docs/mutation.md) found missing.

Each kind's effect on a reading in closed form (``offset``/``bias_step`` add ``value``,
``sign_flip`` negates, ``stuck`` holds the reading at the start, ``dropout`` holds the last
reading as not fresh, ``spike`` acts on the first sample only, ``noise`` is the seeded
``N(0, value^2)`` draws computed independently here), the motor gain of ``derate`` and
``disconnect``, the loop ``overrun``, ``latency_spike`` passing readings through, the exact
window ``[start, start + duration)``, :meth:`FaultInjector.records`, and the door checks of
:func:`parse_faults` with their one-line errors (fault, key, value, fix), compared whole.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from exolift.controllers.faults import (
    APPLICABLE,
    KEYS,
    KINDS,
    TARGETS,
    VALUE_RANGES,
    FaultInjector,
    FaultSpec,
    parse_faults,
)
from exolift.errors import InvalidInputError


def inj(*faults: FaultSpec, rng=None) -> FaultInjector:
    return FaultInjector(faults, rng=rng)


# --- FaultSpec: the window [start, start + duration) ------------------------------------


def test_spec_window_is_closed_at_start_and_open_at_end():
    f = FaultSpec("sea_encoder", "offset", 2.0, 0.5, 0.1)
    assert f.end_s == 2.5
    assert not f.active(1.999999)
    assert f.active(2.0) and f.active(2.25) and f.active(2.4999999)
    assert not f.active(2.5) and not f.active(3.0)
    assert f.as_dict() == {
        "target": "sea_encoder",
        "kind": "offset",
        "start_s": 2.0,
        "duration_s": 0.5,
        "value": 0.1,
    }
    assert FaultSpec("motor", "disconnect", 0.0, 1.0).value == 0.0


# --- sensor kinds, closed form ----------------------------------------------------------


def test_no_fault_passes_the_reading_through_fresh():
    i = inj()
    assert not i and not i.has("imu_gyro")
    assert i.sensor("imu_gyro", 0.0, 1.5) == (1.5, True)
    assert i.active("imu_gyro", 0.0) is None


@pytest.mark.parametrize("kind", ["offset", "bias_step"])
def test_offset_and_bias_step_add_value_on_every_axis_only_in_the_window(kind):
    i = inj(FaultSpec("imu_accel", kind, 1.0, 1.0, 0.25))
    assert i and i.has("imu_accel") and i.has("camera", "imu_accel") and not i.has("imu_gyro")
    assert i.sensor("imu_accel", 0.5, [1.0, -2.0, 3.0]) == ([1.0, -2.0, 3.0], True)
    assert i.sensor("imu_accel", 1.0, [1.0, -2.0, 3.0]) == ([1.25, -1.75, 3.25], True)
    assert i.sensor("imu_accel", 1.5, [0.0, 0.0, 0.0]) == ([0.25, 0.25, 0.25], True)
    assert i.sensor("imu_accel", 2.0, [1.0, 1.0, 1.0]) == ([1.0, 1.0, 1.0], True)
    # a scalar reading too
    j = inj(FaultSpec("sea_encoder", kind, 0.0, 1.0, -0.5))
    assert j.sensor("sea_encoder", 0.0, 2.0) == (1.5, True)


def test_sign_flip_negates_scalar_and_vector():
    i = inj(FaultSpec("sea_encoder", "sign_flip", 1.0, 1.0))
    assert i.sensor("sea_encoder", 0.9, 0.3) == (0.3, True)
    assert i.sensor("sea_encoder", 1.0, 0.3) == (-0.3, True)
    j = inj(FaultSpec("imu_gyro", "sign_flip", 0.0, 1.0))
    assert j.sensor("imu_gyro", 0.5, [1.0, -2.0, 0.5]) == ([-1.0, 2.0, -0.5], True)


def test_stuck_holds_the_last_reading_before_the_start_and_releases_after():
    i = inj(
        FaultSpec("motor_encoder", "stuck", 1.0, 1.0), FaultSpec("motor_encoder", "stuck", 3.0, 1.0)
    )
    assert i.sensor("motor_encoder", 0.9, 5.0) == (5.0, True)
    assert i.sensor("motor_encoder", 1.0, 6.0) == (5.0, True)
    assert i.sensor("motor_encoder", 1.5, 7.0) == (5.0, True)
    assert i.sensor("motor_encoder", 2.0, 8.0) == (8.0, True)  # released: live again
    assert i.sensor("motor_encoder", 2.9, 9.0) == (9.0, True)
    # the second episode holds the reading before its own start, not the first one's
    assert i.sensor("motor_encoder", 3.0, 10.0) == (9.0, True)
    assert i.sensor("motor_encoder", 3.5, 11.0) == (9.0, True)


def test_stuck_and_dropout_with_no_earlier_reading_use_the_first_one():
    i = inj(FaultSpec("sea_encoder", "stuck", 0.0, 1.0))
    assert i.sensor("sea_encoder", 0.0, 4.0) == (4.0, True)
    assert i.sensor("sea_encoder", 0.5, 6.0) == (4.0, True)
    j = inj(FaultSpec("sea_encoder", "dropout", 0.0, 1.0))
    assert j.sensor("sea_encoder", 0.0, 4.0) == (4.0, False)


def test_dropout_holds_the_last_sample_as_not_fresh():
    i = inj(FaultSpec("imu_gyro", "dropout", 1.0, 0.5))
    assert i.sensor("imu_gyro", 0.5, [1.0, 2.0, 3.0]) == ([1.0, 2.0, 3.0], True)
    assert i.sensor("imu_gyro", 1.0, [4.0, 5.0, 6.0]) == ([1.0, 2.0, 3.0], False)
    assert i.sensor("imu_gyro", 1.4, [7.0, 8.0, 9.0]) == ([1.0, 2.0, 3.0], False)
    assert i.sensor("imu_gyro", 1.5, [7.0, 8.0, 9.0]) == ([7.0, 8.0, 9.0], True)


def test_a_stuck_after_a_faulted_reading_holds_the_faulted_value():
    """The held value is the last *delivered* reading (``_last`` records ``y``)."""
    i = inj(
        FaultSpec("sea_encoder", "offset", 0.0, 1.0, 1.0),
        FaultSpec("sea_encoder", "stuck", 1.0, 1.0),
    )
    assert i.sensor("sea_encoder", 0.5, 2.0) == (3.0, True)
    assert i.sensor("sea_encoder", 1.0, 5.0) == (3.0, True)


def test_spike_adds_value_on_the_first_sample_of_the_fault_only():
    i = inj(FaultSpec("imu_accel", "spike", 1.0, 1.0, 10.0))
    assert i.sensor("imu_accel", 0.5, [1.0, 1.0, 1.0]) == ([1.0, 1.0, 1.0], True)
    assert i.sensor("imu_accel", 1.2, [1.0, 2.0, 3.0]) == ([11.0, 12.0, 13.0], True)
    assert i.sensor("imu_accel", 1.3, [1.0, 2.0, 3.0]) == ([1.0, 2.0, 3.0], True)
    j = inj(
        FaultSpec("sea_encoder", "spike", 0.0, 1.0, -2.0),
        FaultSpec("sea_encoder", "spike", 2.0, 1.0, 3.0),
    )
    assert j.sensor("sea_encoder", 0.0, 1.0) == (-1.0, True)
    assert j.sensor("sea_encoder", 0.1, 1.0) == (1.0, True)
    assert j.sensor("sea_encoder", 2.0, 1.0) == (4.0, True)  # each fault spikes once
    assert j.sensor("sea_encoder", 2.1, 1.0) == (1.0, True)


def test_noise_is_the_seeded_normal_draw_with_sd_abs_value():
    sd = 0.2
    i = inj(FaultSpec("imu_gyro", "noise", 0.0, 1.0, -sd), rng=np.random.default_rng(7))
    ref = np.random.default_rng(7)
    for k in range(5):
        y, fresh = i.sensor("imu_gyro", 0.1 * k, [1.0, 2.0, 3.0])
        e = ref.normal(0.0, sd, 3)
        assert fresh and isinstance(y, list) and len(y) == 3
        assert y == [1.0 + float(e[0]), 2.0 + float(e[1]), 3.0 + float(e[2])]
    j = inj(FaultSpec("tof", "noise", 0.0, 1.0, 0.05), rng=np.random.default_rng(3))
    ref = np.random.default_rng(3)
    y, fresh = j.sensor("tof", 0.0, 1.0)
    assert fresh and isinstance(y, float) and y == 1.0 + float(ref.normal(0.0, 0.05))
    # statistics over many samples: mean 0, SD value (4 standard errors)
    n = 4000
    k = inj(FaultSpec("sea_encoder", "noise", 0.0, 1e9, 0.3), rng=np.random.default_rng(11))
    e = np.array([k.sensor("sea_encoder", float(s), 0.0)[0] for s in range(n)])
    assert abs(e.mean()) < 4 * 0.3 / math.sqrt(n)
    assert abs(e.std() - 0.3) < 4 * 0.3 / math.sqrt(2 * n)


def test_noise_default_rng_is_seed_zero():
    i = inj(FaultSpec("sea_encoder", "noise", 0.0, 1.0, 1.0))
    ref = np.random.default_rng(0)
    assert i.sensor("sea_encoder", 0.0, 0.0) == (float(ref.normal(0.0, 1.0)), True)


@pytest.mark.parametrize(
    ("target", "kind"), [("perception_link", "latency_spike"), ("camera", "blackout")]
)
def test_kinds_acted_on_elsewhere_pass_the_reading_through(target, kind):
    i = inj(FaultSpec(target, kind, 0.0, 1.0, 0.5))
    assert i.sensor(target, 0.5, 2.0) == (2.0, True)
    assert i.active(target, 0.5).kind == kind
    assert i.active(target, 1.0) is None


# --- motor and control loop -------------------------------------------------------------


def test_motor_gain_derate_disconnect_and_none():
    i = inj(
        FaultSpec("motor", "derate", 1.0, 1.0, 0.3), FaultSpec("motor", "disconnect", 3.0, 1.0, 0.7)
    )
    assert i.motor_gain(0.99) == 1.0
    assert i.motor_gain(1.0) == 0.3 and i.motor_gain(1.99) == 0.3
    assert i.motor_gain(2.0) == 1.0
    assert i.motor_gain(3.0) == 0.0 and i.motor_gain(3.5) == 0.0
    assert i.motor_gain(4.0) == 1.0
    assert inj(FaultSpec("motor", "derate", 0.0, 1.0, -0.5)).motor_gain(0.5) == 0.0
    assert inj(FaultSpec("motor", "derate", 0.0, 1.0, 1.5)).motor_gain(0.5) == 1.5


def test_overrun_value_or_default_20_ms():
    i = inj(FaultSpec("control_loop", "overrun", 1.0, 1.0, 0.05))
    assert i.overrun_s(0.5) == 0.0 and i.overrun_s(2.0) == 0.0
    assert i.overrun_s(1.0) == 0.05
    assert inj(FaultSpec("control_loop", "overrun", 0.0, 1.0, 0.0)).overrun_s(0.0) == 0.02
    assert inj(FaultSpec("control_loop", "overrun", 0.0, 1.0, -1.0)).overrun_s(0.0) == 0.02


# --- active / started / records ---------------------------------------------------------


def test_active_returns_the_first_in_force_and_records_first_application():
    a = FaultSpec("sea_encoder", "offset", 1.0, 2.0, 1.0)
    b = FaultSpec("sea_encoder", "sign_flip", 2.0, 2.0)
    i = inj(a, b)
    assert i.by_target == {"sea_encoder": (a, b)}
    assert i.active("sea_encoder", 0.5) is None and i.applied == {}
    assert i.active("sea_encoder", 2.5) is a
    assert i.active("sea_encoder", 3.5) is b
    assert i.active("sea_encoder", 1.2) is a  # first application kept
    assert i.applied == {id(a): 2.5, id(b): 3.5}
    assert isinstance(i.applied[id(a)], float)
    assert i.active("motor", 2.0) is None


def test_started_is_the_latest_start_at_or_before_t():
    i = inj(
        FaultSpec("motor", "derate", 1.0, 0.1, 0.5),
        FaultSpec("camera", "blackout", 2.0, 0.1),
        FaultSpec("sea_encoder", "offset", 3.0, 0.1, 1.0),
    )
    assert i.started(0.999) is None
    assert i.started(1.0) == 1.0  # at the start itself
    assert i.started(1.0 - 1e-13) == 1.0  # within the 1e-12 s rounding allowance
    assert i.started(2.5) == 2.0 and i.started(10.0) == 3.0  # the latest, long ended too
    assert i.started(10.0, ("motor",)) == 1.0
    assert i.started(10.0, ("motor", "camera")) == 2.0
    assert i.started(0.5, ("motor",)) is None
    assert i.started(10.0, ("imu_gyro",)) is None
    # "at or before": a start equal to t + 1e-12 as a double, and a start equal to a t so
    # large that adding 1e-12 rounds back to t, both count as started
    assert inj(FaultSpec("motor", "derate", 1e-12, 1.0, 0.5)).started(0.0) == 1e-12
    assert 1e5 + 1e-12 == 1e5
    assert inj(FaultSpec("motor", "derate", 1e5, 1.0, 0.5)).started(1e5) == 1e5


def test_records_are_the_summary_fault_entries():
    a = FaultSpec("motor", "derate", 1.0, 2.0, 0.3)
    b = FaultSpec("control_loop", "overrun", 5.0, 0.5)
    i = inj(a, b)
    i.motor_gain(1.5)
    assert i.records() == [
        {
            "time_s": 1.0,
            "kind": "injected",
            "cause": "motor:derate",
            "target": "motor",
            "fault": "derate",
            "value": 0.3,
            "end_time_s": 3.0,
            "first_applied_s": 1.5,
        },
        {
            "time_s": 5.0,
            "kind": "injected",
            "cause": "control_loop:overrun",
            "target": "control_loop",
            "fault": "overrun",
            "value": 0.0,
            "end_time_s": 5.5,
            "first_applied_s": None,
        },
    ]


# --- the door: parse_faults -------------------------------------------------------------


def test_every_applicable_pair_parses_to_its_spec():
    # an int value becomes a float; -2 where any number is meaningful, 0 where the kind bounds
    # its value (VALUE_RANGES: derate, noise, overrun)
    def val(k):
        return 0 if k in VALUE_RANGES else -2

    tables = [
        {"target": t, "kind": k, "start_s": 1, "duration_s": 0.5, "value": val(k)}
        for t in TARGETS
        for k in APPLICABLE[t]
    ]
    specs = parse_faults(tables)
    assert [(s.target, s.kind) for s in specs] == [(t, k) for t in TARGETS for k in APPLICABLE[t]]
    assert all(type(s.start_s) is float and s.start_s == 1.0 for s in specs)
    assert all(
        s.duration_s == 0.5 and s.value == float(val(s.kind)) and type(s.value) is float
        for s in specs
    )
    assert set(APPLICABLE) == set(TARGETS)
    assert {k for ks in APPLICABLE.values() for k in ks} == set(KINDS)
    assert parse_faults([]) == ()
    assert parse_faults(()) == ()
    (s,) = parse_faults(
        [{"target": "motor", "kind": "disconnect", "start_s": 0, "duration_s": 1e-9}]
    )
    assert s == FaultSpec("motor", "disconnect", 0.0, 1e-9, 0.0)


def refused(tables, source="config") -> str:
    with pytest.raises(InvalidInputError) as e:
        parse_faults(tables, source=source)
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def ok(**kw) -> dict:
    t = {"target": "sea_encoder", "kind": "offset", "start_s": 1.0, "duration_s": 1.0}
    t.update(kw)
    return t


def test_the_default_source_is_config():
    with pytest.raises(InvalidInputError) as e:
        parse_faults([ok(kind="melt")])
    assert str(e.value).startswith("config: faults[0]: unknown kind 'melt'")
    with pytest.raises(InvalidInputError) as e:
        parse_faults({})
    assert str(e.value).startswith("config: faults must be")


def test_not_an_array_of_tables():
    assert refused({"target": "motor"}) == (
        "config: faults must be an array of tables ([[faults]]), got dict"
    )
    assert refused(5, source="run.toml") == (
        "run.toml: faults must be an array of tables ([[faults]]), got int"
    )
    keys = ", ".join(KEYS)
    assert keys == "target, kind, start_s, duration_s, value"
    assert refused([ok(), "x"]) == f"config: faults[1] must be a table with keys {keys}"


def test_unknown_and_missing_keys():
    assert refused([ok(when=1.0)]) == (
        "config: faults[0]: unknown key 'when'; "
        "the keys are target, kind, start_s, duration_s, value"
    )
    for k in ("target", "kind", "start_s", "duration_s"):
        t = ok()
        del t[k]
        assert refused([ok(), t], source="c.toml") == f"c.toml: faults[1]: missing key {k!r}"
    t = ok(target="motor", kind="derate")
    del t["duration_s"]
    del t["start_s"]
    assert refused([t]) == "config: faults[0]: missing key 'start_s'"


def test_unknown_target_kind_and_kind_not_applicable():
    assert refused([ok(target="gps")]) == (
        "config: faults[0]: unknown target 'gps'; use one of " + ", ".join(TARGETS)
    )
    assert refused([ok(kind="melt")]) == (
        "config: faults[0]: unknown kind 'melt'; use one of " + ", ".join(KINDS)
    )
    assert refused([ok(target="motor", kind="sign_flip")]) == (
        "config: faults[0]: kind 'sign_flip' makes no sense for target 'motor'; "
        "use one of derate, disconnect"
    )
    assert refused([ok(target="control_loop", kind="dropout")]) == (
        "config: faults[0]: kind 'dropout' makes no sense for target 'control_loop'; "
        "use one of overrun"
    )


@pytest.mark.parametrize(
    ("key", "value", "why"),
    [
        ("start_s", "1", "must be a number"),
        ("start_s", True, "must be a number"),
        ("start_s", None, "must be a number"),
        ("start_s", math.nan, "must be finite"),
        ("start_s", math.inf, "must be finite"),
        ("start_s", -0.001, "must be >= 0"),
        ("duration_s", 0.0, "must be > 0"),
        ("duration_s", 0, "must be > 0"),
        ("duration_s", -1.0, "must be > 0"),
        ("duration_s", False, "must be a number"),
        ("value", -math.inf, "must be finite"),
        ("value", "0.3", "must be a number"),
    ],
)
def test_bad_numbers_name_fault_key_value_and_bound(key, value, why):
    assert refused([ok(), ok(**{key: value})]) == f"config: faults[1]: {key} = {value!r} {why}"


def test_edge_numbers_are_accepted():
    (s,) = parse_faults([ok(start_s=0, duration_s=1e-12, value=-1e300)])
    assert (s.start_s, s.duration_s, s.value) == (0.0, 1e-12, -1e300)
    (s,) = parse_faults([ok(start_s=0.0, value=np.float64(0.25))])
    assert s.value == 0.25


@pytest.mark.parametrize(
    "kind, target, value, ok",
    [
        ("derate", "motor", 0.3, True),
        ("derate", "motor", 0.0, True),
        ("derate", "motor", 1.0, True),
        ("derate", "motor", 1.5, False),  # more torque than commanded is no derating
        ("derate", "motor", -0.5, False),
        ("noise", "sea_encoder", 0.05, True),
        ("noise", "sea_encoder", -0.05, False),  # a standard deviation
        ("overrun", "control_loop", 0.0, True),
        ("overrun", "control_loop", -1.0, False),
        ("offset", "sea_encoder", -0.05, True),  # a signed offset is any number
    ],
)
def test_a_value_outside_its_kinds_meaning_is_refused_at_the_door(kind, target, value, ok):
    table = {"target": target, "kind": kind, "start_s": 1.0, "duration_s": 1.0, "value": value}
    if ok:
        assert parse_faults([table])[0].value == value
        return
    with pytest.raises(InvalidInputError) as e:
        parse_faults([table])
    msg = str(e.value)
    assert "\n" not in msg and "faults[0]" in msg and f"value = {value!r}" in msg
    assert kind in msg and "give" in msg


# --- the value ranges (VALUE_RANGES, added after the first mutation run) ----------------------


def test_value_ranges_are_the_documented_bounds_and_fixes():
    assert VALUE_RANGES == {
        "derate": (
            0.0,
            1.0,
            "the fraction of the commanded torque the motor still delivers, 0 to 1",
        ),
        "noise": (0.0, math.inf, "the noise's standard deviation, >= 0"),
        "overrun": (0.0, math.inf, "the overrun in s, >= 0 (0: the default 20 ms)"),
    }


@pytest.mark.parametrize(
    "target, kind, value, fix",
    [
        (
            "motor",
            "derate",
            1.5,
            "the fraction of the commanded torque the motor still delivers, 0 to 1",
        ),
        (
            "motor",
            "derate",
            -0.5,
            "the fraction of the commanded torque the motor still delivers, 0 to 1",
        ),
        ("sea_encoder", "noise", -0.05, "the noise's standard deviation, >= 0"),
        ("tof", "noise", -1, "the noise's standard deviation, >= 0"),
        ("control_loop", "overrun", -1, "the overrun in s, >= 0 (0: the default 20 ms)"),
    ],
)
def test_an_out_of_range_value_is_refused_whole_message(target, kind, value, fix):
    table = {"target": target, "kind": kind, "start_s": 1.0, "duration_s": 1.0, "value": value}
    assert refused([ok(), table], source="run.toml") == (
        f"run.toml: faults[1]: value = {value!r} is out of range for {kind!r}: give {fix}"
    )


def test_value_ranges_are_closed_and_only_for_their_kinds():
    def parsed(target, kind, value):
        t = {"target": target, "kind": kind, "start_s": 0.0, "duration_s": 1.0, "value": value}
        return parse_faults([t])[0].value

    # both ends belong to the range; just outside either end does not
    assert parsed("motor", "derate", 0.0) == 0.0 and parsed("motor", "derate", 1.0) == 1.0
    assert parsed("motor", "derate", 0.5) == 0.5
    for v in (math.nextafter(1.0, 2.0), math.nextafter(0.0, -1.0)):
        msg = refused(
            [{"target": "motor", "kind": "derate", "start_s": 0, "duration_s": 1, "value": v}]
        )
        assert msg.startswith(f"config: faults[0]: value = {v!r} is out of range for 'derate'")
    # no upper end for a standard deviation or an overrun; nothing below 0
    assert parsed("sea_encoder", "noise", 0.0) == 0.0
    assert parsed("sea_encoder", "noise", 1e300) == 1e300
    assert parsed("control_loop", "overrun", 0.0) == 0.0
    assert parsed("control_loop", "overrun", 1e300) == 1e300
    for target, kind in (("imu_gyro", "noise"), ("control_loop", "overrun")):
        v = math.nextafter(0.0, -1.0)
        msg = refused([{"target": target, "kind": kind, "start_s": 0, "duration_s": 1, "value": v}])
        assert msg.startswith(f"config: faults[0]: value = {v!r} is out of range for {kind!r}")
    # a kind without a range takes any finite number, a derate without a value is 0
    assert parsed("sea_encoder", "offset", -1e300) == -1e300
    assert parsed("motor", "disconnect", -3.0) == -3.0
    (s,) = parse_faults([{"target": "motor", "kind": "derate", "start_s": 0, "duration_s": 1}])
    assert s.value == 0.0
