"""Tests that kill the surviving mutants of ``controllers/safety.py`` (docs/mutation.md).

Each asserts a documented threshold at its bound (docs/controllers.md "Fault injection and
monitors"; the constants of ``controllers/safety.py``), a closed form of a ramp or a window, or
an invariant of the fault log ("a fallback is one episode", "routine clipping is one record per
cause with counts", "a detection is logged once per episode with its latency"). No physics: the
limiter, watchdog, log and monitors are called directly. Boundary cases use binary-exact
numbers so that "at the bound" is exactly the bound.
"""

from __future__ import annotations

import math

import pytest

from exolift.controllers.safety import (
    CONSISTENCY_RAD,
    GRAVITY_MIN_M_S2,
    GYRO_NOISE_RAD_S,
    REACTIONS,
    FaultLog,
    Monitors,
    SafetyLimits,
    TorqueLimiter,
    Watchdog,
)
from exolift.errors import InvalidInputError

UPRIGHT = [0.0, 0.0, 9.81]


def _monitors(sea_dt: float = 0.001, imu_dt: float = 0.01) -> Monitors:
    return Monitors(SafetyLimits(), sea_dt=sea_dt, imu_dt=imu_dt)


# ------------------------------------------------------------------------------ SafetyLimits
@pytest.mark.parametrize("bad", [0.0, -1.0, math.inf, math.nan])
def test_limits_must_be_positive_and_finite_and_the_error_names_key_and_value(bad):
    with pytest.raises(InvalidInputError, match=r"SafetyLimits\.ramp_up_s=.* positive"):
        SafetyLimits(ramp_up_s=bad)


# ---------------------------------------------------------------------------------- FaultLog
def test_limit_hits_are_one_record_per_cause_with_episode_and_tick_counts():
    log = FaultLog()
    for t in (0.0, 0.001, 0.002):
        log.update(t, "limit", "torque_limit", True, 35.0)
    log.update(0.003, "limit", "torque_limit", False)
    rec = log.faults[0]
    assert rec == {
        "time_s": 0.0,
        "kind": "limit",
        "cause": "torque_limit",
        "value": 35.0,
        "end_time_s": 0.003,
        "ticks": 3,
        "episodes": 1,
    }
    log.update(0.5, "limit", "torque_limit", True, 40.0)  # a second episode: same record
    assert len(log.faults) == 1 and rec["episodes"] == 2 and rec["ticks"] == 4
    assert rec["end_time_s"] is None  # open again while it lasts
    assert rec["time_s"] == 0.0 and rec["value"] == 35.0  # the first hit
    log.update(0.6, "limit", "torque_limit", False)
    log.update(0.7, "limit", "torque_limit", True, 31.0)
    assert rec["episodes"] == 3 and rec["ticks"] == 5
    log.clear(0.8, "torque_limit")
    assert rec["end_time_s"] == 0.8 and log.detections() == []


def test_fallbacks_are_one_record_per_episode():
    log = FaultLog()
    log.active(0.0, "fallback", "stale:imu")
    log.active(0.01, "fallback", "stale:imu")
    log.clear(0.02, "stale:imu")
    log.clear(0.03, "stale:imu")  # nothing open: nothing happens
    log.clear(0.03, "never_seen")
    log.active(1.0, "fallback", "stale:imu", math.nan)
    assert log.faults == [
        {"time_s": 0.0, "kind": "fallback", "cause": "stale:imu", "value": None,
         "end_time_s": 0.02, "ticks": 2},
        {"time_s": 1.0, "kind": "fallback", "cause": "stale:imu", "value": None,
         "end_time_s": None, "ticks": 1},
    ]  # fmt: skip
    log.reset()
    assert log.faults == [] and log.detections() == []


def test_a_detection_is_logged_once_per_episode_with_its_monitor_reaction_and_latency():
    log = FaultLog()
    log.update(0.1, "limit", "torque_limit", True, 31.0)
    log.detect(1.2345678, "over_torque", REACTIONS["over_torque"], 34.0, fault_start_s=1.0)
    log.detect(1.2355678, "over_torque", REACTIONS["over_torque"], 36.0, fault_start_s=1.001)
    log.detect(2.0, "imu_bias", REACTIONS["imu_bias"], 0.3)  # no injected fault known
    det = log.detections()
    assert det == [
        {"time_s": 1.2345678, "kind": "detection", "cause": "detect:over_torque",
         "value": 34.0, "end_time_s": None, "ticks": 2, "monitor": "over_torque",
         "reaction": "cut+ramp_down", "latency_s": 0.234568},
        {"time_s": 2.0, "kind": "detection", "cause": "detect:imu_bias", "value": 0.3,
         "end_time_s": None, "ticks": 1, "monitor": "imu_bias", "reaction": "ramp_down",
         "latency_s": None},
    ]  # fmt: skip
    assert [f["kind"] for f in log.faults] == ["limit", "detection", "detection"]
    log.clear(1.3, "detect:over_torque")
    log.detect(1.5, "over_torque", "cut+ramp_down", 35.0, fault_start_s=1.25)  # new episode
    assert len(log.detections()) == 3 and log.detections()[-1]["latency_s"] == 0.25


# ---------------------------------------------------------------------------------- Watchdog
def test_watchdog_ramps_down_and_up_at_their_rates_and_recovers_after_the_good_time():
    # binary-exact times: ramp down 0.5 s, up 0.5 s, recover after 0.25 s
    lim = SafetyLimits(ramp_down_s=0.5, ramp_up_s=0.5, recover_after_s=0.25)
    log = FaultLog()
    wd = Watchdog(lim, log)
    assert wd.update(0.0, {"imu": "stale"}) == 1.0  # first tick: no time has elapsed yet
    assert wd.update(0.125, {"imu": "stale"}) == 0.75  # 1 - 0.125 / 0.5
    assert wd.update(0.25, {}) == 0.75  # good since 0.25
    assert wd.update(0.375, {}) == 0.75
    assert wd.update(0.5, {}) == 0.75 + 0.125 / 0.5  # good for exactly recover_after_s
    assert wd.update(0.625, {}) == 1.0
    assert log.faults == [
        {"time_s": 0.0, "kind": "fallback", "cause": "stale:imu", "value": None,
         "end_time_s": 0.25, "ticks": 2}
    ]  # fmt: skip


# ----------------------------------------------------------------------------- TorqueLimiter
def _limiter(**kw):
    # 1/1024 s and 256 Nm/s: a rate-limit step of exactly 0.25 Nm
    lim = SafetyLimits(max_torque_rate_nm_s=256.0, **kw)
    log = FaultLog()
    return TorqueLimiter(lim, log, 1.0 / 1024.0), log


def test_a_non_finite_reference_becomes_zero_within_the_rate_limit_and_is_logged():
    tl, log = _limiter()
    tl.reset(1.0)
    assert tl(0.5, math.nan) == 0.75  # towards 0 Nm at the rate limit
    assert tl(0.6, math.inf) == 0.5
    assert tl(0.7, 0.5) == 0.5
    assert log.faults[0] == {
        "time_s": 0.5, "kind": "fallback", "cause": "non_finite:torque_reference",
        "value": None, "end_time_s": 0.7, "ticks": 2,
    }  # fmt: skip
    assert [f["cause"] for f in log.faults] == [
        "non_finite:torque_reference",
        "torque_rate_limit",
    ]


def test_torque_limit_fires_beyond_the_limit_only_and_logs_the_value_both_ways():
    tl, log = _limiter()
    tl.reset(30.0)
    assert tl(0.0, 30.0) == 30.0  # at the limit: not beyond, no hit
    tl.reset(-30.0)
    assert tl(0.0, -30.0) == -30.0
    assert log.faults == []
    assert tl(0.1, -50.0) == -30.0
    rec = log.faults[0]
    assert rec["kind"] == "limit" and rec["cause"] == "torque_limit" and rec["value"] == -50.0
    assert rec["end_time_s"] is None
    assert tl(0.2, -30.0) == -30.0 and rec["end_time_s"] == 0.2
    assert tl(0.3, 1e3) == -29.75 and rec["episodes"] == 2  # clipped, then rate-limited


def test_rate_limit_fires_beyond_the_step_only_and_logs_the_rate():
    tl, log = _limiter()
    assert tl(0.0, 0.25) == 0.25 and tl(0.001, 0.0) == 0.0  # exactly one step: not beyond
    assert log.faults == []
    assert tl(0.002, 1.0) == 0.25
    rec = log.faults[0]
    assert rec == {
        "time_s": 0.002, "kind": "limit", "cause": "torque_rate_limit", "value": 1024.0,
        "end_time_s": None, "ticks": 1, "episodes": 1,
    }  # fmt: skip
    assert tl(0.003, -1.0) == 0.0  # -1.25 Nm step: -0.25
    assert rec["ticks"] == 2


# ---------------------------------------------------------------------------------- Monitors
def test_runaway_and_derate_timers_start_at_zero_and_fire_at_their_durations():
    # ticks of half the documented duration (binary-exact sums): fire on the 2nd tick
    m = Monitors(SafetyLimits(), sea_dt=0.05 / 2, imu_dt=0.01)
    assert m.torque_check(20.0, 0.0) == set()
    assert m.torque_check(20.0, 0.0) == {"torque_runaway"}  # 50 ms: reached
    m = Monitors(SafetyLimits(), sea_dt=0.1 / 2, imu_dt=0.01)
    assert m.actuator_check(0.0, 0.0, 10.0, -5.0) == set()
    assert m.actuator_check(0.0, 0.0, 10.0, -5.0) == {"actuator_derate"}  # 0.1 s: reached
    m = _monitors()  # 1 ms ticks from a fresh monitor: not on the first tick
    assert m.torque_check(20.0, 0.0) == set()
    assert m.actuator_check(0.0, 0.0, 10.0, -5.0) == set()


def test_no_current_counts_consecutive_ticks_from_just_above_half_an_ampere():
    m = _monitors()
    out = [m.actuator_check(0.51, 0.0, 0.0, 0.0) for _ in range(5)]
    assert out[:4] == [set()] * 4 and out[4] == {"motor_no_current"}
    m = _monitors()
    seq = [0.0] * 4 + [2.0] + [0.0] * 5  # sensed current: 4 bad, 1 good, then 5 bad
    out = [m.actuator_check(2.0, s, 0.0, 0.0) for s in seq]
    assert out[:9] == [set()] * 9 and out[9] == {"motor_no_current"}


def test_stuck_imu_needs_the_links_to_move_by_more_than_5_mrad():
    m = _monitors()  # the links held at a flexed angle: a still IMU is no fault
    assert all(m.imu_check([0.1, 0.0, 0.3], UPRIGHT, -0.3) == set() for _ in range(15))
    m = _monitors()
    assert all(m.imu_check([0.0, 0.0, 0.01 * k], UPRIGHT, -0.3) == set() for k in range(15))
    m = _monitors()  # moved by exactly 5 mrad (binary-exact 0.005 - 0): not more
    links = [0.0] + [0.005] * 14
    assert all(m.imu_check([0.1, 0.0, 0.3], UPRIGHT, q) == set() for q in links)
    m = _monitors()
    assert all(m.imu_check([0.0, 0.0, 0.01 * k], UPRIGHT, q) == set() for k, q in enumerate(links))


def test_gyro_noise_is_checked_on_every_sample_not_only_the_first_window():
    m = _monitors()
    a = 0.1
    out = [m.imu_check([0.0, 0.0, 0.0], UPRIGHT, None) for _ in range(30)]
    out += [m.imu_check([0.0, a if k % 2 else -a, 0.0], UPRIGHT, None) for k in range(12)]
    assert all(o == set() for o in out[:30])
    assert any(o == {"imu_gyro_noise"} for o in out[30:])


def test_gyro_noise_at_exactly_the_threshold_does_not_fire():
    m = _monitors()
    # +-0.125 rad/s: second differences of exactly 0.5 rad/s; RMS 0.5 > 0.3 fires
    out = [m.imu_check([0.0, 0.125 if k % 2 else -0.125, 0.0], UPRIGHT, None) for k in range(12)]
    assert out[9] == {"imu_gyro_noise"} and m.stats["gyro_second_difference_rad_s"] == 0.5
    # +-0.3/4 rad/s: an RMS second difference of exactly 0.3 rad/s, not beyond the threshold
    a = GYRO_NOISE_RAD_S / 4.0
    m = _monitors()
    out = [m.imu_check([0.0, a if k % 2 else -a, 0.0], UPRIGHT, None) for k in range(12)]
    assert m.stats["gyro_second_difference_rad_s"] == GYRO_NOISE_RAD_S == 0.3
    assert all(o == set() for o in out)


def _tilted(deg: float, g: float = 9.81):
    t = math.radians(deg)
    return [-g * math.sin(t), 0.0, g * math.cos(t)]


def test_gravity_check_fires_iff_the_thigh_pitch_leaves_its_reach_closed_form():
    # thigh pitch = accelerometer tilt + mean hip link angle, reachable within [-135, +45] deg:
    # outside iff cos(pitch + 45 deg) < 0 (the half-range is exactly 90 deg)
    for tilt in range(-175, 180, 10):
        for link in range(-150, 80, 10):
            pitch = math.radians(tilt + link + 45 + 0.5)  # off the boundary by 0.5 deg
            m = _monitors()
            a = _tilted(tilt)
            out = m.imu_check([0.0, 0.0, 0.0], a, math.radians(link + 0.5))
            assert (out == {"imu_gravity"}) == (math.cos(pitch) < 0), (tilt, link)


def test_gravity_check_at_its_bounds():
    m = _monitors()  # thigh pitch exactly +45 deg (binary-exact): within reach
    assert m.imu_check([0.0, 0.0, 0.0], UPRIGHT, math.radians(45.0)) == set()
    # sagittal specific force exactly 0.5 g: judged; the thigh pitched back 57 deg: fires
    m = _monitors()
    assert m.imu_check([0.0, 0.0, 0.0], [0.0, 0.0, GRAVITY_MIN_M_S2], 1.0) == {"imu_gravity"}
    # the magnitude is sqrt(a_x^2 + a_z^2): 5 m/s^2 (> 0.5 g) along a tilt of 53 deg, fires
    m = _monitors()
    assert m.imu_check([0.0, 0.0, 0.0], [-4.0, 3.0, 3.0], 0.0) == {"imu_gravity"}
    # 4 m/s^2 (< 0.5 g): no gravity vector to judge, skipped
    m = _monitors()
    assert m.imu_check([0.0, 0.0, 0.0], [-3.2, 0.0, 2.4], 0.0) == set()


def test_bias_window_is_exactly_one_second_and_the_residual_its_closed_form():
    m = _monitors()
    w = 0.2  # a constant gyro with the tilt held: residual w x 1 s
    for _ in range(150):
        assert m.imu_check([0.0, w, 0.0], UPRIGHT, None) == set()
    assert m.stats["imu_residual_rad"] == pytest.approx(w * 1.0, rel=1e-9)
    # 0.5 s samples: the 1 s window is 2 samples; 0.25 rad exactly is not beyond 0.25 rad
    m = _monitors(imu_dt=0.5)
    assert all(m.imu_check([0.0, 0.25, 0.0], UPRIGHT, None) == set() for _ in range(6))
    assert m.stats["imu_residual_rad"] == 0.25
    m = _monitors(imu_dt=0.5)
    out = [m.imu_check([0.0, 0.52, 0.0], UPRIGHT, None) for _ in range(4)]
    assert out[:2] == [set(), set()] and out[2] == {"imu_bias"}


def test_no_bias_while_the_trunk_really_rotates_through_upside_down():
    m = _monitors()
    w = 1.0  # rad/s, tilt following the gyro from 120 deg through 180 deg to -120 deg
    th0 = math.radians(120.0)
    for k in range(250):
        th = th0 + w * 0.01 * (k + 1)
        a = [-9.81 * math.sin(th), 0.0, 9.81 * math.cos(th)]
        assert "imu_bias" not in m.imu_check([0.0, w, 0.0], a, None), k
    assert m.stats["imu_residual_rad"] < 1e-9


def test_encoders_at_rest_are_not_stuck():
    m = _monitors()
    for _ in range(20):
        d, out = m.encoder_check(0.02, 0.021, enc_ok=True, red_ok=True)
        assert (d, out) == (0.02, set())
    assert m.distrust is None


def test_encoders_exactly_0_01_rad_apart_are_consistent():
    m = _monitors()
    assert m.encoder_check(CONSISTENCY_RAD, 0.0, enc_ok=True, red_ok=True) == (
        CONSISTENCY_RAD,
        set(),
    )
    assert m.distrust is None


def test_the_first_disagreement_without_history_keeps_motor_minus_link():
    m = _monitors()  # no trusted value yet: the reference is motor - link angle
    d, out = m.encoder_check(0.05, 0.02, enc_ok=True, red_ok=True)
    assert (d, out, m.distrust) == (0.02, {"encoder_consistency"}, "spring")


def test_the_disagreement_is_judged_against_the_last_trusted_spring_reading():
    m = _monitors()
    assert m.encoder_check(0.02, None, enc_ok=True, red_ok=False) == (0.02, set())
    d, out = m.encoder_check(0.021, 0.05, enc_ok=True, red_ok=True)
    assert (d, out, m.distrust) == (0.021, {"encoder_consistency"}, "motor")


def test_the_encoder_that_froze_for_two_ticks_is_blamed():
    m = _monitors()  # spring encoder the same for 2 ticks while motor - link moves: spring
    for d_red in (0.02, 0.025):
        m.encoder_check(0.02, d_red, enc_ok=True, red_ok=True)
    d, out = m.encoder_check(0.02, 0.035, enc_ok=True, red_ok=True)
    assert (d, out, m.distrust) == (0.035, {"encoder_consistency"}, "spring")
    m = _monitors()  # motor - link the same for 2 ticks while the spring encoder moves: motor
    for d_enc in (0.02, 0.021):
        m.encoder_check(d_enc, 0.02, enc_ok=True, red_ok=True)
    d, out = m.encoder_check(0.0335, 0.02, enc_ok=True, red_ok=True)
    assert (d, out, m.distrust) == (0.0335, {"encoder_consistency"}, "motor")


def test_a_tie_keeps_the_spring_encoder():
    m = _monitors()
    m.encoder_check(0.5, 0.5, enc_ok=True, red_ok=True)
    d, out = m.encoder_check(0.515625, 0.484375, enc_ok=True, red_ok=True)  # +-1/64 rad
    assert (d, m.distrust) == (0.515625, "motor")


def test_a_stuck_encoder_within_0_01_rad_is_named_alone_then_latched():
    m = _monitors()
    reds = [0.001, 0.002, 0.003, 0.004, 0.005, 0.01, 0.011]
    fired = [m.encoder_check(0.0, r, enc_ok=True, red_ok=True)[1] for r in reds]
    assert fired[:5] == [set()] * 5
    assert fired[5] == {"sea_encoder_stuck"}  # 0.01 rad apart exactly: not inconsistent
    assert fired[6] == {"sea_encoder_stuck", "encoder_consistency"}  # latched out
    assert m.distrust == "spring"


def test_an_encoder_latched_out_stays_out_while_the_other_is_unusable():
    """A stuck spring encoder, once latched out, is not trusted again when the redundant
    motor - link reading drops out for a tick (docs: the distrust is latched): there is no
    trusted deflection then, and afterwards the spring encoder is still out. The same holds
    the other way round for a motor encoder latched out while the spring encoder is invalid."""
    m = _monitors()
    for d_red in (0.02, 0.025):
        m.encoder_check(0.0, d_red, enc_ok=True, red_ok=True)
    d, _ = m.encoder_check(0.0, 0.035, enc_ok=True, red_ok=True)
    assert (d, m.distrust) == (0.035, "spring")
    assert m.encoder_check(0.0, None, enc_ok=True, red_ok=False) == (None, set())
    assert m.distrust == "spring"
    d, out = m.encoder_check(0.0, 0.04, enc_ok=True, red_ok=True)
    assert (d, m.distrust) == (0.04, "spring") and "encoder_consistency" in out
    m = _monitors()
    for d_enc in (0.02, 0.021):
        m.encoder_check(d_enc, 0.02, enc_ok=True, red_ok=True)
    d, _ = m.encoder_check(0.0335, 0.02, enc_ok=True, red_ok=True)
    assert (d, m.distrust) == (0.0335, "motor")
    assert m.encoder_check(None, 0.02, enc_ok=False, red_ok=True) == (None, set())
    assert m.distrust == "motor"
    # a motor reading that is simply missing (not finite) does not clear a motor latch either
    assert m.encoder_check(0.04, None, enc_ok=True, red_ok=True) == (0.04, set())
    assert m.distrust == "motor"


def _latched(which: str) -> Monitors:
    """Monitors with the spring (``"spring"``) or motor (``"motor"``) encoder latched out by a
    two-tick freeze while the other moves (as in the test above)."""
    m = _monitors()
    if which == "spring":
        for d_red in (0.02, 0.025):
            m.encoder_check(0.0, d_red, enc_ok=True, red_ok=True)
        m.encoder_check(0.0, 0.035, enc_ok=True, red_ok=True)
    else:
        for d_enc in (0.02, 0.021):
            m.encoder_check(d_enc, 0.02, enc_ok=True, red_ok=True)
        m.encoder_check(0.0335, 0.02, enc_ok=True, red_ok=True)
    assert m.distrust == which
    return m


def test_a_latched_spring_encoder_is_not_swapped_for_a_stale_motor_reading():
    """Spring encoder latched out and the motor - link reading present but stale: no trusted
    deflection, no ``motor_encoder_stale`` (the motor encoder is not blamed instead), the
    spring latch kept; with both readings usable again the motor - link reading is used."""
    m = _latched("spring")
    assert m.encoder_check(0.0, 0.04, enc_ok=True, red_ok=False) == (None, set())
    assert m.distrust == "spring"
    assert m.encoder_check(0.0, None, enc_ok=False, red_ok=False) == (None, set())
    assert m.distrust == "spring"
    d, out = m.encoder_check(0.0, 0.045, enc_ok=True, red_ok=True)
    assert (d, m.distrust) == (0.045, "spring") and out == {"encoder_consistency"}


def test_a_latched_motor_encoder_is_not_swapped_for_an_invalid_spring_reading():
    m = _latched("motor")
    for d_enc in (None, 0.07):  # missing or present but invalid: the spring encoder unusable
        assert m.encoder_check(d_enc, 0.02, enc_ok=False, red_ok=True) == (None, set())
        assert m.distrust == "motor"
    # the spring encoder usable again and the motor - link reading stale: the spring encoder
    assert m.encoder_check(0.04, 0.02, enc_ok=True, red_ok=False) == (0.04, {"motor_encoder_stale"})
    assert m.distrust == "motor"
    d, out = m.encoder_check(0.041, 0.02, enc_ok=True, red_ok=True)
    assert (d, m.distrust) == (0.041, "motor") and "encoder_consistency" in out


def test_without_a_latch_the_usable_encoder_is_trusted_and_an_invalid_spring_one_is_blamed():
    m = _monitors()
    assert m.encoder_check(0.07, 0.03, enc_ok=False, red_ok=True) == (0.03, set())
    assert m.distrust == "spring"
    m = _monitors()  # a missing motor reading blames nobody: the spring encoder is kept
    assert m.encoder_check(0.02, None, enc_ok=True, red_ok=True) == (0.02, set())
    assert m.distrust is None
    d, out = m.encoder_check(0.021, 0.05, enc_ok=True, red_ok=True)
    assert (d, out, m.distrust) == (0.021, {"encoder_consistency"}, "motor")
