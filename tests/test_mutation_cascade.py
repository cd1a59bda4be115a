"""controllers/cascade.py: the checks that mutation testing (docs/mutation.md) found missing.

No closed-loop trial: :class:`ExoController` is driven tick by tick through ``step`` (and
``step_mujoco`` on the SEA bench model of ``controllers/testbench.py``, one ``mj_forward``)
with synthetic sensor readings. Each test checks a closed form written out here (the law's
output times ``k_pyl``, the Safe Stop 1 ramp of ``SS1_TORQUE_RATE_FRACTION`` x 300 Nm/s, the
split of the loop's current into winding current and passive torque), a documented number (the
sensor plausibility ranges, the command timeout, the loop rates), the logged columns, the whole
of ``parameters()``, a fault's detection and reaction, or a one-line error compared whole.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from exolift.controllers import cascade as C
from exolift.controllers.cascade import (
    ACCEL_RANGE_M_S2,
    COMMAND_TIMEOUT_S,
    DEFLECTION_RANGE_RAD,
    GYRO_RANGE_RAD_S,
    LOG_COLUMNS,
    SPEED_RANGE_RAD_S,
    ExoController,
)
from exolift.controllers.estimation import COMPLEMENTARY_ALPHA, DERIVATIVE_TAU_S
from exolift.controllers.faults import FaultInjector, FaultSpec
from exolift.controllers.imu import ImuConfig
from exolift.controllers.interface import ControllerError, Observation
from exolift.controllers.law import LawParams, PayloadGains, assistance_torque
from exolift.controllers.rates import Rates
from exolift.controllers.safety import REACTIONS, SS1_TORQUE_RATE_FRACTION, SafetyLimits
from exolift.controllers.sea import MotorParams, SeaGains, SeaParams
from exolift.errors import ExoliftError

IDEAL_IMU = ImuConfig.ideal()
IDEAL_MOTOR = MotorParams.ideal()
G = 9.81
KTN = 3.6  # Nm/A at the output: the class-value motor's Kt x N (sim/exo.py)
IMAX = 12.0  # A (sim/exo.py MAX_CURRENT_A)


def _ctl(**kw) -> ExoController:
    """The cascade with an ideal IMU and (unless given) the ideal actuator, 1 kHz physics."""
    kw.setdefault("physics_dt", 0.001)
    kw.setdefault("imu_config", IDEAL_IMU)
    kw.setdefault("motor", IDEAL_MOTOR)
    return ExoController(**kw)


def _sensors(theta=0.5, thd=0.0, defl=0.0, vel=0.0, **extra) -> dict:
    """Readings of a trunk at flexion ``theta`` (rad) turning at ``thd`` (rad/s): the gyro's
    pitch rate on y, gravity in the back plate's frame (x forward, z up)."""
    s = {
        "imu_gyro": [0.0, thd, 0.0],
        "imu_accel": [-G * math.sin(theta), 0.0, G * math.cos(theta)],
        "sea_deflection": defl,
        "motor_velocity": vel,
    }
    s.update(extra)
    return s


def _run(c: ExoController, n: int, t0: float = 0.0, dt: float = 0.001, **sensors) -> list:
    return [c.step(t0 + k * dt, _sensors(**sensors)) for k in range(n)]


def _causes(c: ExoController) -> list[str]:
    return [f["cause"] for f in c.faults]


def _message(exc_info) -> str:
    return str(exc_info.value)


# ------------------------------------------------------------------------------ construction
def test_parameters_are_every_setting_in_force_whole():
    gains = SeaGains(kp=5.0, ki=10.0, kd=0.04, d_cutoff_hz=70.0, d_setpoint_weight=0.5,
                     feedforward=0.9, dob_cutoff_hz=20.0, dob_zeta=0.8)  # fmt: skip
    sea = SeaParams(stiffness_nm_rad=250.0, inertia_kg_m2=0.05, damping_nms_rad=0.2)
    lim = SafetyLimits(max_torque_nm=25.0, max_torque_rate_nm_s=200.0)
    law = LawParams(k_theta=20.0, k_v=4.0)
    c = ExoController(
        law,
        physics_dt=0.0005,
        rates=Rates(physics_hz=2000.0, sea_hz=1000.0, imu_hz=200.0, mid_hz=100.0),
        ablations=("dob", "velocity_term", "dob"),
        imu_config=IDEAL_IMU,
        payload_gains=PayloadGains(0.5, 0.6, 0.7),
        policy="static",
        static_level="medium",
        sea_gains=gains,
        sea_params=sea,
        motor=IDEAL_MOTOR,
        limits=lim,
    )
    assert c.parameters() == {
        "k_theta": 20.0, "k_v": 4.0, "alpha_e": 4.0, "omega_e": 0.5, "a_e": 2.0, "eps": 0.01,
        "k_pyl": {"light": 0.5, "medium": 0.6, "heavy": 0.7},
        "payload_policy": {"kind": "static", "level": "medium"},
        "pid": {"kp": 5.0, "ki_1_s": 10.0, "kd_s": 0.04, "d_cutoff_hz": 70.0,
                "d_setpoint_weight": 0.5, "feedforward": 0.9},
        "dob": {"enabled": False, "q_cutoff_hz": 20.0, "q_zeta": 0.8,
                "nominal": {"stiffness_nm_rad": 250.0, "inertia_kg_m2": 0.05,
                            "damping_nms_rad": 0.2}},
        "motor": IDEAL_MOTOR.as_dict(),
        "complementary_alpha": COMPLEMENTARY_ALPHA,
        "derivative_tau_s": DERIVATIVE_TAU_S,
        "rates_hz": {"physics_hz": 2000.0, "sea_hz": 1000.0, "imu_hz": 200.0,
                     "mid_hz": 100.0, "perception_hz": 10.0},
        "imu": IDEAL_IMU.as_dict(),
        "safety": {"max_torque_nm": 25.0, "max_torque_rate_nm_s": 200.0,
                   "stale_timeout_s": 0.05, "ramp_down_s": 0.3, "ramp_up_s": 1.0,
                   "recover_after_s": 0.2},
        "ablations": ["dob", "velocity_term"],  # duplicates dropped, order kept
        "output": "motor_current_a",
    }  # fmt: skip
    assert (COMPLEMENTARY_ALPHA, DERIVATIVE_TAU_S) == (0.98, 0.3)  # estimation.py's values
    # the settings are the ones the parts run with
    assert c.sea.dob is False and c.sea.dt == 0.001 and c.sea.sea is sea and c.sea.gains is gains
    assert c.sea.motor.p == IDEAL_MOTOR and c.limiter.dt == 0.001
    assert c.limiter.max_step == pytest.approx(0.2)  # 200 Nm/s x 1 ms
    assert (c._imu_every, c._mid_every, c._sea_every) == (10, 20, 2)
    assert c.monitors.sea_dt == 0.001 and c.monitors.imu_dt == 0.005
    assert c.estimator.cf.dt_s == 0.005 and c.imu.rate_hz == 200.0
    assert c._k_spring == 250.0 and c.law.velocity_term is False
    assert c._ss1_rate_a == pytest.approx(SS1_TORQUE_RATE_FRACTION * 200.0 / KTN)


def test_default_parameters_are_the_class_values_and_the_adaptive_policy():
    c = ExoController(physics_dt=0.001)
    p = c.parameters()
    assert p["motor"] == MotorParams().as_dict() and p["imu"] == ImuConfig().as_dict()
    assert p["payload_policy"] == {"kind": "adaptive", "fallback": "light"}
    assert p["dob"]["enabled"] is True and p["ablations"] == []
    assert p["rates_hz"] == Rates().as_dict() and p["safety"] == SafetyLimits().as_dict()
    assert {k: p[k] for k in LawParams().as_dict()} == LawParams().as_dict()
    assert c.law.velocity_term is True and c.sea.motor.ideal is False
    # the default rates at 1/physics_dt: the SEA loop every tick, IMU and law every 10th
    assert (c._imu_every, c._mid_every, c._sea_every) == (10, 10, 1)
    assert c._ss1_rate_a == pytest.approx(0.5 * 300.0 / KTN)  # 41.67 A/s
    est = c.estimator
    assert est.cf.dt_s == 0.01 and est.deriv.dt_s == 0.01 and c.injector is None
    assert (est.cf.alpha, est.deriv.tau_s) == (COMPLEMENTARY_ALPHA, DERIVATIVE_TAU_S)
    assert ExoController(physics_dt=0.001, sea_params=SeaParams(400.0))._k_spring == 400.0


def test_sea_ablation_reports_the_ideal_hip_torque_as_output():
    c = _ctl(ablations=("sea",))
    assert c.output_kind == "ideal_hip_torque_nm"
    assert c.parameters()["output"] == "ideal_hip_torque_nm"
    assert _ctl().output_kind == "motor_current_a"


def test_an_unknown_ablation_is_refused_naming_it_and_the_choices():
    with pytest.raises(ExoliftError) as e:
        ExoController(physics_dt=0.001, ablations=("dob", "nope"))
    assert _message(e) == (
        "unknown ablation 'nope'; choose from dob, velocity_term, payload_gain, sea"
    )


def test_a_policy_that_is_neither_a_name_nor_has_gain_is_refused():
    with pytest.raises(ExoliftError) as e:
        ExoController(physics_dt=0.001, policy="sometimes")
    assert _message(e) == (
        "policy 'sometimes' must be 'adaptive', 'static' or an object with gain(k)"
    )

    class Gainless:
        gain = 1.0  # not callable

    with pytest.raises(ExoliftError, match=r"^policy <.*Gainless.*> must be 'adaptive'"):
        ExoController(physics_dt=0.001, policy=Gainless())


class _Law:
    def __init__(self):
        self.resets = 0

    def assistance_torque_nm(self, theta_rad, dtheta_rad_s, ddtheta_rad_s2):
        return 10.0 * theta_rad + dtheta_rad_s + 100.0 * ddtheta_rad_s2

    def parameters(self):
        return {"gain": 10.0}

    def reset(self):
        self.resets += 1


class _Policy:
    def gain(self, payload_class):
        return 0.25 * (payload_class + 2)


class _Loop:
    def __init__(self, value=1.0):
        self.value = value
        self.calls = []
        self.resets = []

    def motor_current_a(self, tau_ref_nm, tau_spring_nm, motor_speed_rad_s):
        self.calls.append((tau_ref_nm, tau_spring_nm, motor_speed_rad_s))
        return self.value

    def reset(self, tau0_nm=0.0):
        self.resets.append(tau0_nm)

    def parameters(self):
        return {"loop_gain": 2.0}


class _Cascade:
    def __init__(self, value=5.0):
        self.value = value
        self.seen = []
        self.resets = 0

    def torque_reference_nm(self, obs):
        self.seen.append({k: getattr(obs, k) for k in Observation.__slots__})
        return self.value

    def reset(self):
        self.resets += 1


@pytest.mark.parametrize(
    ("kw", "expected"),
    [
        ({"law": object()}, "law=object is not a AssistanceLaw: it needs assistance_torque_nm() "
         "(controllers/interface.py)"),
        ({"torque_loop": _Law()}, "torque_loop=_Law is not a TorqueLoop: it needs "
         "motor_current_a() (controllers/interface.py)"),
        ({"cascade": _Loop()}, "cascade=_Loop is not a CascadeController: it needs "
         "torque_reference_nm() (controllers/interface.py)"),
        ({"user_policy": _Law()}, "user_policy=_Law is not a PayloadPolicy: it needs gain() "
         "(controllers/interface.py)"),
        ({"law": _Law(), "ablations": ("velocity_term",)}, "the velocity_term ablation applies "
         "to the paper's law, not a user law; drop it"),
        ({"torque_loop": _Loop(), "ablations": ("dob",)}, "the dob and sea ablations replace "
         "the SEA loop, which a user torque loop already does; drop them"),
    ],
)  # fmt: skip
def test_a_user_controller_at_the_wrong_level_is_refused_in_one_line(kw, expected):
    with pytest.raises(ControllerError) as e:
        _ctl(**kw)
    assert _message(e) == expected


def test_user_ablations_for_parts_they_do_not_replace_are_accepted():
    assert _ctl(law=_Law(), ablations=("dob",)).ablations == ("dob",)
    assert _ctl(torque_loop=_Loop(), ablations=("velocity_term",)).law.velocity_term is False


def test_parameters_of_a_user_law_replace_the_papers_law_keys():
    c = _ctl(law=_Law())
    p = c.parameters()
    assert "k_theta" not in p and "alpha_e" not in p
    assert (p["name"], p["level"], p["gain"]) == ("_Law", "law", 10.0)
    assert "pid" in p and "dob" in p and "payload_policy" in p
    assert _ctl(law=_Law(), name="lab.laws:Mine").parameters()["name"] == "lab.laws:Mine"


def test_parameters_of_a_user_torque_loop_drop_pid_and_dob_keep_the_law():
    p = _ctl(torque_loop=_Loop()).parameters()
    assert "pid" not in p and "dob" not in p
    assert (p["name"], p["level"], p["loop_gain"]) == ("_Loop", "torque_loop", 2.0)
    assert p["k_theta"] == 26.3 and p["payload_policy"] == {"kind": "adaptive", "fallback": "light"}


def test_parameters_of_a_user_policy_drop_the_payload_policy():
    p = _ctl(user_policy=_Policy()).parameters()
    assert "payload_policy" not in p
    assert (p["name"], p["level"]) == ("_Policy", "policy")
    assert p["k_theta"] == 26.3 and "pid" in p


def test_parameters_of_a_user_cascade_drop_the_law_keep_the_loop():
    p = _ctl(cascade=_Cascade()).parameters()
    assert "k_theta" not in p and "eps" not in p
    assert (p["name"], p["level"]) == ("_Cascade", "cascade")
    assert "pid" in p and "payload_policy" in p


def test_parameters_of_a_law_and_a_loop_together_name_the_last_level():
    p = _ctl(law=_Law(), torque_loop=_Loop()).parameters()
    assert (p["name"], p["level"], p["loop_gain"]) == ("_Loop", "torque_loop", 2.0)
    assert "gain" not in p and "k_theta" not in p and "pid" not in p


def test_a_policy_object_without_as_dict_is_named_by_its_type():
    c = _ctl(policy=_Policy())
    assert c.parameters()["payload_policy"] == {"kind": "_Policy"}
    assert c.k_pyl == 0.25  # gain(-1) at reset


def test_a_user_policy_sets_k_pyl_from_the_class():
    c = _ctl(user_policy=_Policy(), policy="static")
    assert c.policy is c.user_policy and c.k_pyl == 0.25
    c.set_payload_class(2)
    _run(c, 1)
    assert c.k_pyl == 1.0 and c.tau_adj == pytest.approx(c.tau_cmd)


@pytest.mark.parametrize("k", [3, -2, 1.5, "1"])
def test_a_payload_class_outside_the_four_is_refused_naming_it(k):
    c = _ctl()
    with pytest.raises(ExoliftError) as e:
        c.set_payload_class(k)
    assert _message(e) == f"payload class {k!r} must be -1 (none), 0 light, 1 medium or 2 heavy"
    assert c.payload_class == -1


def test_payload_class_is_stored_as_an_int():
    c = _ctl()
    c.set_payload_class(2.0)
    assert c.payload_class == 2 and type(c.payload_class) is int


# ------------------------------------------------------------------------------ the loop
def _law(theta, thd=0.0, thdd=0.0, p=None):
    return assistance_torque(theta, thd, thdd, p or LawParams())


def test_each_loop_runs_on_its_own_ticks_and_the_output_is_held_in_between():
    # physics 2 kHz: the SEA loop every 2nd tick, IMU and law every 5th (odd ticks included)
    rates = Rates(physics_hz=2000.0, sea_hz=1000.0, imu_hz=400.0, mid_hz=400.0,
                  perception_hz=10.0)  # fmt: skip
    c = _ctl(physics_dt=0.0005, rates=rates)
    dt = 0.0005
    thetas = [0.1 * (k // 5 + 1) for k in range(12)]  # a new posture each IMU period
    seen = []
    for k in range(12):
        out = c.step(k * dt, _sensors(thetas[k]))
        seen.append((c.theta, c.tau_cmd, c.tau_ref, out))
    # the IMU sample and the law at ticks 0, 5, 10 (5 is not a SEA tick: no new reference);
    # the complementary filter at rest: theta <- a theta + (1 - a) theta_acc
    a = COMPLEMENTARY_ALPHA
    th1 = a * 0.1 + (1 - a) * 0.2
    th2 = a * th1 + (1 - a) * 0.3
    assert [s[0] for s in seen] == pytest.approx([0.1] * 5 + [th1] * 5 + [th2] * 2, rel=1e-12)
    assert seen[5][1] == pytest.approx(_law(th1))
    assert seen[5][1] != seen[4][1] and seen[4][1] == seen[0][1]
    # the log and the reference move on SEA ticks only
    log = c.log_arrays()
    assert log["time_s"] == pytest.approx([k * dt for k in range(0, 12, 2)])
    assert len(log["time_s"]) == 6
    for k in (1, 3, 5, 7, 9, 11):  # an odd tick holds the previous tick's output
        assert seen[k][3] == seen[k - 1][3] and seen[k][2] == seen[k - 1][2]
    # the tau_adj of tick 5 reaches the reference at tick 6, within the rate limit
    assert log["tau_adj_nm"][3] == pytest.approx(seen[5][1])
    assert log["tau_ref_nm"][3] == pytest.approx(log["tau_ref_nm"][2] + 0.3)  # 300 Nm/s x 1 ms


def test_a_physics_tick_that_is_no_loops_tick_changes_nothing():
    rates = Rates(physics_hz=2000.0, sea_hz=1000.0, imu_hz=100.0, mid_hz=100.0)
    c = _ctl(physics_dt=0.0005, rates=rates)
    c.step(0.0, _sensors(0.5))
    before = (c.theta, c.tau_cmd, c.tau_ref, c.output, len(c._rows), repr(c.faults))
    # tick 1: garbage that every loop would notice, but no loop runs
    assert c.step(0.0005, {"imu_gyro": [math.nan] * 3}) == c.output
    assert (c.theta, c.tau_cmd, c.tau_ref, c.output, len(c._rows), repr(c.faults)) == before
    assert c._tick == 2 and c.scale == 1.0


def test_the_log_is_one_row_per_sea_tick_of_the_values_in_force():
    c = _ctl(payload_gains=PayloadGains(0.5, 0.6, 0.7), sea_params=SeaParams(300.0))
    for k in range(3):
        c.step(k * 0.001, _sensors(0.4, thd=0.2, defl=0.01 * (k + 1)))
    log = c.log_arrays()
    assert list(log) == list(LOG_COLUMNS)
    assert all(v.dtype == np.float64 and v.shape == (3,) for v in log.values())
    row = {k: v[-1] for k, v in log.items()}
    assert row["time_s"] == 0.002
    assert row["theta_est_rad"] == c.theta == pytest.approx(0.4)
    assert row["dtheta_est_rad_s"] == c.thd == 0.2 and row["ddtheta_est_rad_s2"] == c.thdd
    assert row["tau_cmd_nm"] == pytest.approx(_law(0.4, 0.2, 0.0))
    assert row["k_pyl"] == 0.5 and row["tau_adj_nm"] == pytest.approx(0.5 * row["tau_cmd_nm"])
    assert row["tau_spring_nm"] == pytest.approx(300.0 * 0.03)
    assert row["motor_current_a"] == c.motor_current == c.output
    assert row["dob_estimate_nm"] == c.dob_estimate == c.sea.w_hat
    assert row["tau_ref_nm"] == c.tau_ref == pytest.approx(0.9)  # 3 ticks up the rate limit
    assert row["assist_scale"] == 1.0
    # the log is a copy: changing it changes nothing kept
    log["time_s"][0] = 99.0
    assert c.log_arrays()["time_s"][0] == 0.0


def test_an_empty_log_has_every_column_and_no_rows():
    c = _ctl()
    assert {k: v.shape for k, v in c.log_arrays().items()} == {k: (0,) for k in LOG_COLUMNS}
    c = _ctl(log=False)
    _run(c, 5)
    assert c.keep_log is False and c.log_arrays()["time_s"].shape == (0,)


@pytest.mark.parametrize(("k", "gain"), [(-1, 0.5), (0, 0.5), (1, 0.6), (2, 0.7)])
def test_the_adaptive_policy_gives_the_reported_class_its_level(k, gain):
    c = _ctl(payload_gains=PayloadGains(0.5, 0.6, 0.7))
    c.set_payload_class(k)
    _run(c, 1, theta=0.6)
    assert c.k_pyl == gain and c.tau_adj == pytest.approx(gain * _law(0.6))


def test_the_fallback_and_static_levels_are_the_ones_named():
    gains = PayloadGains(0.5, 0.6, 0.7)
    c = _ctl(payload_gains=gains, fallback_level="heavy")
    assert c.k_pyl == 0.7  # no class yet
    c = _ctl(payload_gains=gains, policy="static", static_level="medium", fallback_level="heavy")
    c.set_payload_class(2)
    _run(c, 1)
    assert c.k_pyl == 0.6 and c.parameters()["payload_policy"]["level"] == "medium"


def test_the_payload_gain_ablation_fixes_k_pyl_at_one():
    c = _ctl(payload_gains=PayloadGains(0.5, 0.6, 0.7), ablations=("payload_gain",))
    assert c.k_pyl == 1.0
    c.set_payload_class(2)
    _run(c, 1, theta=0.6)
    assert c.k_pyl == 1.0 and c.tau_adj == pytest.approx(_law(0.6))


def test_the_law_gets_the_estimates_and_its_output_times_k_pyl_is_tau_adj():
    law = _Law()
    c = _ctl(law=law, payload_gains=PayloadGains(0.5, 0.5, 0.5))
    assert law.resets == 1  # reset() at construction resets the user's law
    _run(c, 1, theta=0.3, thd=0.7)
    assert c.tau_cmd == pytest.approx(10.0 * 0.3 + 0.7 + 100.0 * c.thdd)
    assert c.tau_adj == pytest.approx(0.5 * c.tau_cmd)
    c.reset()
    assert law.resets == 2 and c.tau_cmd == 0.0


def test_the_velocity_term_ablation_keeps_k_theta_theta():
    c = _ctl(ablations=("velocity_term",))
    _run(c, 1, theta=0.5, thd=-1.5)
    assert c.tau_cmd == pytest.approx(26.3 * 0.5)
    full = _ctl()
    _run(full, 1, theta=0.5, thd=-1.5)
    assert full.tau_cmd == pytest.approx(_law(0.5, -1.5, 0.0)) and full.tau_cmd != c.tau_cmd


def test_override_tau_adj_replaces_the_laws_output_until_restored():
    c = _ctl()
    _run(c, 1, theta=0.5)
    law = c.tau_adj
    assert law == pytest.approx(_law(0.5))
    c.override_tau_adj(2)
    assert c.tau_adj_override == 2.0 and type(c.tau_adj_override) is float and c.tau_adj == 2.0
    _run(c, 15, t0=0.001, theta=0.5)  # a mid tick at 0.01 s: the override holds
    assert c.tau_adj == 2.0 and c.tau_ref == pytest.approx(2.0)
    assert c.tau_cmd == pytest.approx(law)  # the law still runs and is logged
    c.reset()
    assert c.tau_adj == 2.0  # kept by reset
    c.override_tau_adj(None)
    assert c.tau_adj_override is None and c.tau_adj == 0.0  # the law's, as reset left it
    _run(c, 1, theta=0.5)
    assert c.tau_adj == pytest.approx(law)
    c.override_tau_adj(3.0)
    c.override_tau_adj(None)
    assert c.tau_adj == pytest.approx(law)  # back to the law's output at once


def test_reset_restores_the_initial_state_and_replays_the_noise():
    c = ExoController(physics_dt=0.001, seed=7)  # the class-value IMU and motor: noisy
    first = _run(c, 30, theta=0.05, defl=0.004)
    log1 = c.log_arrays()
    c.set_payload_class(1)
    c.reset()
    assert c.payload_class == -1 and c._tick == 0 and c.faults == []
    assert (c.theta, c.thd, c.thdd, c.tau_cmd, c.tau_adj, c.tau_ref) == (0.0,) * 6
    assert (c.output, c.motor_current, c.dob_estimate, c.tau_spring, c.scale) == (
        0.0, 0.0, 0.0, 0.0, 1.0)  # fmt: skip
    assert c.k_pyl == 1.0 and c.log_arrays()["time_s"].shape == (0,)
    assert c.motor_gain == 1.0 and c._imu_bad is None and c._cut is False
    assert _run(c, 30, theta=0.05, defl=0.004) == first  # same seed, same numbers
    for k, v in c.log_arrays().items():
        np.testing.assert_array_equal(v, log1[k])
    g = np.random.default_rng(7)
    c = ExoController(physics_dt=0.001, seed=g)
    _run(c, 30, theta=0.05, defl=0.004)
    a = c.log_arrays()["theta_est_rad"]
    c.reset()
    _run(c, 30, theta=0.05, defl=0.004)
    b = c.log_arrays()["theta_est_rad"]
    assert not np.array_equal(a, b)  # a Generator is not rewound: the noise goes on
    assert np.ptp(log1["theta_est_rad"]) > 0 and np.ptp(log1["motor_current_a"]) > 0


# ------------------------------------------------------------------------------ helpers
def test_finite_reads_a_number_or_its_first_element_else_zero():
    assert C._finite(-3.5) == -3.5 and C._finite([2.5, 7.0]) == 2.5
    assert C._finite(np.array([4.0, 1.0])) == 4.0 and C._finite((1.25,)) == 1.25
    for bad in (None, "x", [], [None], math.nan, -math.inf, [math.inf, 1.0]):
        assert C._finite(bad) == 0.0
    assert type(C._finite(np.float32(1.5))) is float


def test_link_is_the_mean_of_the_two_hip_angles_or_none():
    assert C._link(1.0, 3.0) == 2.0
    assert C._link([1.0, 9.0], (3.0, 9.0)) == 2.0  # the first element of each
    assert C._link(np.array([-1.0]), 0.5) == -0.25
    assert C._link(None, 1.0) is None and C._link(1.0, None) is None
    assert type(C._link(np.float32(1.0), 2)) is float


def test_imu_problem_names_the_first_problem_of_each_kind():
    c = _ctl(limits=SafetyLimits(stale_timeout_s=0.0625))
    ok = [0.0, 0.0, G]
    p = c._imu_problem
    assert p(1.0, ok, ok, None) is None
    assert p(1.0, None, ok, None) == "missing" and p(1.0, ok, None, None) == "missing"
    assert p(1.0, [0.0, 0.0], ok, None) == "missing" and p(1.0, ok, [0.0, 0.0], None) == "missing"
    for axis in range(3):
        v = [0.0, 0.0, 0.0]
        v[axis] = math.nan
        assert p(1.0, v, ok, None) == "non_finite"
        assert p(1.0, ok, v, None) == "non_finite"
        v[axis] = math.nextafter(GYRO_RANGE_RAD_S, math.inf)
        assert p(1.0, v, ok, None) == "out_of_range"
        v[axis] = -GYRO_RANGE_RAD_S  # at the full scale: still a reading
        assert p(1.0, v, ok, None) is None
        w = [0.0, 0.0, 0.0]
        w[axis] = -math.nextafter(ACCEL_RANGE_M_S2, math.inf)
        assert p(1.0, ok, w, None) == "out_of_range"
        w[axis] = ACCEL_RANGE_M_S2
        assert p(1.0, ok, w, None) is None
        w[axis] = "x"  # not a number at all
        assert p(1.0, ok, w, None) == "non_finite"
        assert p(1.0, w, ok, None) == "non_finite"
    # the first problem found: the gyro before the accelerometer, in axis order
    assert p(1.0, [40.0, math.nan, 0.0], ok, None) == "out_of_range"
    assert p(1.0, [math.nan, 40.0, 0.0], [200.0, 0.0, 0.0], None) == "non_finite"
    assert p(1.0, ok, [200.0, math.nan, 0.0], None) == "out_of_range"
    # (the documented full scales: +-2000 deg/s and +-16 g)
    assert GYRO_RANGE_RAD_S == pytest.approx(math.radians(2000.0), abs=0.01)
    assert ACCEL_RANGE_M_S2 == pytest.approx(16 * G, abs=0.1)
    # stale: older than stale_timeout_s (0.0625 s, binary-exact: at the bound it is fresh)
    assert p(1.0, ok, ok, 0.9375) is None
    assert p(1.0, ok, ok, math.nextafter(0.9375, 0.0)) == "stale"
    assert p(1.0, ok, ok, math.nan) == "stale"
    assert p(1.0, ok, ok, 1.5) is None  # a stamp from the future is not stale


def test_monitor_logs_each_detection_once_per_episode_with_its_reaction():
    c = _ctl()
    scope = set(REACTIONS)
    c._monitor(0.5, {"over_torque", "mine"}, scope)
    c._monitor(0.75, {"over_torque", "mine"}, scope)
    det = {f["monitor"]: f for f in c.fault_log.detections()}
    assert det["over_torque"]["reaction"] == "cut+ramp_down" and det["mine"]["reaction"] == (
        "ramp_down")  # fmt: skip
    assert det["over_torque"]["ticks"] == 2 and det["over_torque"]["time_s"] == 0.5
    assert det["over_torque"]["latency_s"] is None  # no injected fault
    c._monitor(1.0, set(), scope)  # quiet: the monitors of the scope end, "mine" is outside it
    assert det["over_torque"]["end_time_s"] == 1.0 and det["mine"]["end_time_s"] is None
    assert c._active == {"mine"}
    c._monitor(1.25, set(), {"mine"})
    assert det["mine"]["end_time_s"] == 1.25 and c._active == set()
    c._monitor(1.5, {"over_torque"}, scope)  # a new episode: a new record
    assert [f["time_s"] for f in c.fault_log.detections()] == [0.5, 0.5, 1.5]


def test_a_detection_reports_its_latency_from_the_injected_faults_start():
    inj = FaultInjector([FaultSpec("imu_gyro", "offset", 0.5, 1.0, 0.1)])
    c = _ctl(faults=inj)
    assert c.injector is inj
    assert c._fault_start(0.25) is None and c._fault_start(0.75) == 0.5
    c._monitor(0.75, {"imu_bias"}, set(REACTIONS))
    assert c.fault_log.detections()[0]["latency_s"] == 0.25
    assert _ctl(faults=FaultInjector([])).injector is None  # an empty injector is none


def test_the_sensor_dict_keys_reach_their_checks():
    # stale stamps: the IMU's and the SEA encoder's, each its own fallback
    c = _ctl()
    c.step(0.2, _sensors(0.3, imu_stamp_s=0.1))
    assert c._imu_bad == "stale" and "stale:imu" in _causes(c)
    c = _ctl()
    c.step(0.2, _sensors(0.3, sea_stamp_s=0.1))
    assert _causes(c)[:2] == ["detect:sea_sensor", "stale:sea"]
    assert math.isnan(c.tau_spring)
    # the redundant encoders: motor angle minus the links' mean carries the deflection
    c = _ctl()
    s = _sensors(0.3, defl=None, motor_angle=-0.29, hip_angle_l=-0.31, hip_angle_r=-0.29)
    del s["sea_deflection"]
    c.step(0.0, s)
    assert c.tau_spring == pytest.approx(300.0 * 0.01) and "missing:sea" in _causes(c)
    c = _ctl()
    c.step(0.0, _sensors(0.3, defl=0.02, motor_angle=-0.28, hip_angle_l=-0.3, hip_angle_r=-0.3))
    assert c.tau_spring == pytest.approx(6.0) and c.monitors.distrust is None
    assert c.monitors._d_trust == 0.02


def test_a_sea_reading_as_a_sequence_is_its_first_element():
    c = _ctl()
    c.step(0.0, {**_sensors(0.3), "sea_deflection": [0.01, 0.4], "motor_velocity": [0.5, 99.0]})
    assert c.tau_spring == pytest.approx(3.0) and c.faults[0]["cause"] != "out_of_range:sea"
    assert not any(":sea" in k for k in _causes(c))


@pytest.mark.parametrize(
    ("defl", "vel", "what"),
    [
        (None, 0.0, "missing"),
        (0.0, None, "missing"),
        (math.nan, 0.0, "non_finite"),
        (0.0, math.inf, "non_finite"),
        ("x", 0.0, "non_finite"),
        ([], 0.0, "non_finite"),
        (math.nextafter(DEFLECTION_RANGE_RAD, 1.0), 0.0, "out_of_range"),
        (-math.nextafter(DEFLECTION_RANGE_RAD, 1.0), 0.0, "out_of_range"),
        (0.0, math.nextafter(SPEED_RANGE_RAD_S, 99.0), "out_of_range"),
        (0.0, -math.nextafter(SPEED_RANGE_RAD_S, 99.0), "out_of_range"),
        (DEFLECTION_RANGE_RAD, SPEED_RANGE_RAD_S, None),
        (-DEFLECTION_RANGE_RAD, -SPEED_RANGE_RAD_S, None),
    ],
)
def test_sea_readings_are_judged_at_their_documented_ranges(defl, vel, what):
    c = _ctl(motor=MotorParams())  # (the ranges, not the actuator, are under test)
    s = _sensors(0.3)
    s["sea_deflection"], s["motor_velocity"] = defl, vel
    c.step(0.0, s)
    sea = [k for k in _causes(c) if k.endswith(":sea")]
    assert sea == ([] if what is None else [f"{what}:sea"])
    assert ("detect:sea_sensor" in _causes(c)) is (what is not None)
    if what is not None:
        assert math.isnan(c.tau_spring)  # no spring torque to trust: open loop
    else:
        assert c.tau_spring == pytest.approx(300.0 * defl)
    assert DEFLECTION_RANGE_RAD * 300.0 == 150.0  # documented: 150 Nm, 5x the nominal


def test_the_sea_stamp_is_stale_beyond_the_timeout_only():
    lim = SafetyLimits(stale_timeout_s=0.0625)
    c = _ctl(limits=lim)
    c.step(1.0, _sensors(0.3, sea_stamp_s=0.9375))
    assert not any(k.endswith(":sea") for k in _causes(c))
    c = _ctl(limits=lim)
    c.step(1.0, _sensors(0.3, sea_stamp_s=math.nextafter(0.9375, 0.0)))
    assert "stale:sea" in _causes(c)


# ------------------------------------------------------------------------------ Safe Stop 1
SS1_A_S = SS1_TORQUE_RATE_FRACTION * 300.0 / KTN  # 41.67 A/s: half of 300 Nm/s, in amperes


def _at_current(c: ExoController, i: float, t: float = 0.0) -> None:
    c._i_drive, c._t_drive = i, t
    c.sea.w_hat = 5.0


@pytest.mark.parametrize("i0", [1.0, -1.0])
def test_ss1_ramps_the_current_towards_zero_at_half_the_torque_rate_limit(i0):
    c = _ctl()
    _at_current(c, i0)
    a = c._ss1(0.003, 0.0)
    expect = i0 - math.copysign(SS1_A_S * 0.003, i0)
    assert a == pytest.approx(expect, rel=1e-12) and abs(a) < abs(i0)
    assert c.sea.current == c._i_drive == a and c._t_drive == 0.003
    assert c.sea.flags == 0 and c.sea.w_hat == 0.0 and c.sea.applied == a
    b = c._ss1(0.004, [0.0])  # one more millisecond
    assert b == pytest.approx(expect - math.copysign(SS1_A_S * 0.001, i0), rel=1e-12)
    assert SS1_A_S == pytest.approx(41.6667, rel=1e-5)


def test_ss1_stops_at_zero_and_stays_there():
    c = _ctl()
    _at_current(c, 0.1)
    assert c._ss1(0.003, 0.0) == 0.0  # less than one step (0.125 A) left: 0, not -0.025
    assert c._ss1(0.004, 0.0) == 0.0 and c._i_drive == 0.0
    _at_current(c, -0.1)
    assert c._ss1(0.003, 0.0) == 0.0
    _at_current(c, math.nan)
    assert c._ss1(0.001, 0.0) == 0.0 and c.sea.flags == 0


def test_ss1_at_a_repeated_time_stamp_advances_nothing():
    c = _ctl()
    _at_current(c, 2.0, t=0.5)
    assert c._ss1(0.5, 0.0) == 2.0
    assert c._ss1(0.25, 0.0) == 2.0 and c._t_drive == 0.25  # backwards in time: no step


def test_ss1_current_stays_within_the_motors_power_and_speed_limits():
    c = _ctl()
    _at_current(c, 10.0)
    a = c._ss1(0.001, [5.0, 99.0])  # 5 rad/s: the 120 W envelope allows 120 / (3.6 x 5) A
    assert a == pytest.approx(120.0 / (KTN * 5.0)) and c.sea.flags == 2  # POWER_LIMIT
    _at_current(c, 1.0)
    assert c._ss1(0.001, 7.0) == 0.0 and c.sea.flags == 4  # beyond the 6.1 rad/s speed limit
    _at_current(c, 1.0)
    assert c._ss1(0.001, math.nan) == pytest.approx(1.0 - SS1_A_S * 0.001)  # unknown: 0 rad/s


def test_ss1_with_the_class_value_motor_moves_the_rotor_and_applies_its_friction():
    from exolift.controllers.sea import MotorModel

    c = _ctl(motor=MotorParams())
    twin = MotorModel(MotorParams(), None, 0.001)
    c._load = twin_load = 6.0
    _at_current(c, 3.0)
    i = 3.0
    for k, w in enumerate((0.5, 0.5, 0.25)):
        t = 0.002 * (k + 1)
        a = c._ss1(t, w)
        i -= SS1_A_S * 0.002
        twin.advance(w, 0.002)
        i_lim, _ = twin.limit(i, w)
        assert a == twin.apply(i_lim, w, w * 0.002, twin_load)
        assert c.sea.motor.angle_out == twin.angle_out
    assert c.sea.motor.angle_out == pytest.approx(0.002 * 0.5 * 2)
    n = c.sea.motor.angle_out
    c._ss1(0.006, 0.5)  # no time passed: the rotor does not move
    assert c.sea.motor.angle_out == n


def _full(theta=0.0, defl=0.0, vel=0.0) -> dict:
    """Readings with both redundant encoders (the hip links at -theta: a thigh upright).
    Upright by default: the law asks 0 Nm, so a spring held at 0 Nm is no torque runaway."""
    return _sensors(theta, defl=defl, vel=vel, motor_angle=-theta + defl, hip_angle_l=-theta,
                    hip_angle_r=-theta)  # fmt: skip


def test_over_torque_cuts_with_a_safe_stop_one_then_restarts_from_the_spring():
    loop = _Loop(value=12.0)
    c = _ctl(torque_loop=loop)
    assert loop.resets == [0.0]
    t = 0.0
    for _ in range(50):
        c.step(t, _full(defl=0.0))
        t += 0.001
    assert c.motor_current == 12.0 and not c._cut
    currents = []
    t_cut = t
    for _ in range(20):  # 36 Nm > 1.1 x 30 Nm: over-torque
        c.step(t, _full(defl=0.12))
        currents.append(c.motor_current)
        t += 0.001
    det = next(f for f in c.fault_log.detections() if f["monitor"] == "over_torque")
    assert det["time_s"] == t_cut and det["reaction"] == "cut+ramp_down"
    assert currents == pytest.approx([12.0 - SS1_A_S * 0.001 * (k + 1) for k in range(20)])
    assert len(loop.calls) == 50  # the user's loop is not asked while cut
    assert math.isnan(c.log_arrays()["tau_spring_nm"][-1]) is False
    assert c.tau_spring == pytest.approx(36.0)
    t_last = t - 0.001
    # quiet again at 3 Nm: the cut holds for recover_after_s after the last detection and
    # until the stop has reached 0 A (12 A at 41.67 A/s: 0.288 s)
    for _ in range(1000):  # (bounded: a broken cut must fail, not hang)
        c.step(t, _full(defl=0.01))
        if not c._cut:
            break
        assert c.motor_current == pytest.approx(max(0.0, currents[-1] - SS1_A_S * (t - t_last)))
        t += 0.001
    # the first tick with 0 A on the drive after the stop's 0.288 s ends the cut
    assert t == pytest.approx(t_cut + 12.0 / SS1_A_S, abs=1.5e-3) and t >= t_last + 0.2
    # the restart: the loop and the limiter start from the measured 3 Nm
    assert loop.resets[-1] == pytest.approx(3.0) and len(loop.resets) == 2
    assert c.limiter.tau == c.tau_ref
    assert abs(c.tau_ref - 3.0) <= 0.3 + 1e-12  # one rate-limited step from the spring's
    assert c.motor_current == 12.0 and c._restart is False


def test_a_cut_holds_for_recover_after_s_after_its_last_detection():
    dt = 2.0**-10  # binary-exact tick times: "at the bound" is the bound
    loop = _Loop(value=0.0)
    c = _ctl(torque_loop=loop, limits=SafetyLimits(recover_after_s=0.25))
    k = 0
    for _ in range(10):
        c.step(k * dt, _full(defl=0.0))
        k += 1
    for _ in range(3):
        c.step(k * dt, _full(defl=0.12))
        k += 1
    t_last = (k - 1) * dt
    assert c._cut and c._cut_until == t_last + 0.25
    calls = len(loop.calls)
    while k * dt < t_last + 0.25:  # (256 ticks)
        c.step(k * dt, _full(defl=0.0))
        assert c._cut and c.motor_current == 0.0
        k += 1
    assert len(loop.calls) == calls  # not asked while cut
    c.step(k * dt, _full(defl=0.0))  # t = last detection + 0.25 s: the cut ends
    assert not c._cut and len(loop.calls) == calls + 1 and loop.resets[-1] == 0.0


def test_the_cut_monitors_are_the_ones_whose_reaction_cuts():
    assert {m for m, r in REACTIONS.items() if r.startswith("cut")} == C.CUT_MONITORS
    latched = {"imu_gyro_noise", "imu_gyro_stuck", "imu_accel_stuck", "imu_gravity"}
    assert latched == C.LATCHED_IMU_MONITORS and "imu_bias" not in C.LATCHED_IMU_MONITORS


def test_a_derate_does_not_cut_but_ramps_the_assistance_down():
    c = _ctl()
    c._monitor(0.0, {"actuator_derate"}, set(REACTIONS))
    assert REACTIONS["actuator_derate"] == "ramp_down"
    assert "actuator_derate" not in C.CUT_MONITORS


# ------------------------------------------------------------------------------ loop overrun
def _overrun(value=0.01, start=0.1, **kw):
    inj = FaultInjector([FaultSpec("control_loop", "overrun", start, 0.0005, value)])
    return _ctl(faults=inj, **kw)


def test_an_overrun_holds_the_current_then_the_driver_stops_it_after_the_command_timeout():
    loop = _Loop(value=6.0)
    c = _overrun(torque_loop=loop)
    ts = [k * 0.001 for k in range(131)]
    outs = [c.step(t, _full()) for t in ts]
    assert outs[100] == 6.0 and c._hold_from == 0.1 and c._hold_until == pytest.approx(0.11)
    assert outs[101] == 6.0  # within the 2 ms command timeout: the last command is held
    assert COMMAND_TIMEOUT_S == 0.002
    # from 0.102 s on: the driver's Safe Stop 1 from the held 6 A, 2 ms since the last command
    for k in range(102, 110):
        assert outs[k] == pytest.approx(6.0 - SS1_A_S * (k - 100) * 0.001), k
    assert len(loop.calls) == 101  # the loop did not run while it overran
    # on resumption the late tick is detected (a cut), the stop goes on to 0
    assert "detect:loop_overrun" in _causes(c)
    assert outs[110] < outs[109] and all(o >= 0.0 for o in outs[110:])


def test_an_overrun_with_the_ideal_torque_source_switches_it_off_after_the_timeout():
    c = _overrun(ablations=("sea",))
    outs = [c.step(k * 0.001, _full(theta=0.3)) for k in range(106)]
    assert outs[100] == outs[101] == pytest.approx(c.tau_ref) and outs[100] > 0.0
    assert outs[102:106] == [0.0] * 4 and c._plant_i == 0.0


def test_an_overrun_off_a_sea_tick_does_not_start_a_hold():
    rates = Rates(physics_hz=2000.0, sea_hz=1000.0, imu_hz=400.0, mid_hz=400.0)
    inj = FaultInjector([FaultSpec("control_loop", "overrun", 0.0025, 0.0004, 0.01)])
    c = _ctl(physics_dt=0.0005, rates=rates, faults=inj)
    for k in range(7):  # tick 5 (t = 2.5 ms) is an IMU tick, not a SEA tick
        c.step(k * 0.0005, _full())
    assert c._hold_until == -1.0


# ------------------------------------------------------------------------------ user levels
def test_a_user_cascade_sees_this_ticks_observation_and_its_output_is_tau_adj():
    casc = _Cascade(value=5.0)
    c = _ctl(cascade=casc)
    assert casc.resets == 1
    contexts = []

    def context(t, obs):
        contexts.append(t)
        obs.phase = 3

    c.context = context
    c.set_payload_class(1)
    c.step(0.0, _sensors(0.4, thd=0.25, defl=0.01, vel=0.5))
    c.step(0.001, _sensors(0.4, thd=0.25, defl=0.02, vel=0.75))
    o = casc.seen[-1]
    assert o["time_s"] == 0.001 and contexts == [0.0, 0.001] and o["phase"] == 3
    assert o["imu_gyro_rad_s"] == pytest.approx([0.0, 0.25, 0.0])
    assert o["imu_accel_m_s2"] == pytest.approx([-G * math.sin(0.4), 0.0, G * math.cos(0.4)])
    assert o["tau_spring_nm"] == pytest.approx(6.0) and o["motor_speed_rad_s"] == 0.75
    assert (o["theta_rad"], o["dtheta_rad_s"], o["ddtheta_rad_s2"]) == (c.theta, c.thd, c.thdd)
    assert o["theta_rad"] == pytest.approx(0.4)
    assert o["tau_cmd_nm"] == c.tau_cmd == pytest.approx(_law(0.4, 0.25, c.thdd))
    assert o["tau_ref_nm"] == pytest.approx(0.3)  # the previous tick's limited reference
    assert o["payload_class"] == 1
    assert c.tau_adj == 5.0 and c.tau_ref == pytest.approx(0.6)  # rate-limited toward 5 Nm
    c.reset()
    assert casc.resets == 2 and c.obs is not None and c.obs.time_s == 0.0


def test_a_user_cascade_without_a_trusted_spring_sees_nan():
    casc = _Cascade()
    c = _ctl(cascade=casc)
    s = _sensors(0.4)
    s["sea_deflection"] = None
    c.step(0.0, s)
    assert math.isnan(casc.seen[-1]["tau_spring_nm"]) and casc.seen[-1]["motor_speed_rad_s"] == 0
    s = _sensors(0.4)
    del s["motor_velocity"]
    c.step(0.001, s)
    assert math.isnan(casc.seen[-1]["motor_speed_rad_s"])


def test_a_user_cascade_yields_to_the_override():
    casc = _Cascade(value=5.0)
    c = _ctl(cascade=casc)
    c.override_tau_adj(-2.0)
    c.step(0.0, _sensors(0.4))
    assert c.tau_adj == -2.0 and casc.seen == []  # not asked while overridden
    assert c.tau_ref == pytest.approx(-0.3)


@pytest.mark.parametrize("bad", ["five", None, [1.0, 2.0]])
def test_a_user_cascade_returning_no_number_falls_back_to_zero_torque(bad):
    c = _ctl(cascade=_Cascade(value=bad))
    c.step(0.0, _sensors(0.4))
    assert math.isnan(c.tau_adj) and c.tau_ref == 0.0
    assert "non_finite:torque_reference" in _causes(c)


def test_a_user_torque_loop_gets_reference_spring_torque_and_speed():
    loop = _Loop(value=2.0)
    c = _ctl(torque_loop=loop)
    c.override_tau_adj(0.25)
    out = c.step(0.0, _sensors(0.4, defl=0.01, vel=0.5))
    assert loop.calls == [(0.25, pytest.approx(3.0), 0.5)]
    assert out == 2.0 and c.sea.current == 2.0 and c.sea.applied == 2.0
    assert c.sea.u_prev == pytest.approx(2.0 * KTN) and c.sea.w_hat == 0.0
    assert c.dob_estimate == 0.0 and c.tau_spring == pytest.approx(3.0)
    assert c.sea.flags == 0 and c._plant_i == 2.0


def test_a_user_torque_loop_sees_the_class_value_encoders():
    from exolift.controllers.sea import MotorModel

    loop = _Loop(value=2.0)
    c = ExoController(physics_dt=0.001, imu_config=IDEAL_IMU, torque_loop=loop)
    twin = MotorModel(MotorParams(), None, 0.001)
    for k, (d, v) in enumerate(((0.01, 0.5), (0.0101, 0.52), (0.0102, 0.53))):
        c.step(k * 0.001, _sensors(0.0, defl=d, vel=v))
        w = twin.advance(v, 0.001, None)
        assert loop.calls[-1][1] == twin.sense_spring_torque(300.0 * d, 300.0)
        assert loop.calls[-1][2] == w
        i, _ = twin.limit(2.0, w)
        assert c.sea.applied == twin.apply(i, v, v * 0.001, 300.0 * d)
    assert loop.calls[0][1] != 3.0  # quantised: 2 pi / 16384 steps of the deflection


def test_a_user_torque_loop_asking_too_much_is_clipped_and_logged():
    c = _ctl(torque_loop=_Loop(value=1e6))
    assert c.step(0.0, _sensors(0.0)) == IMAX
    assert c.sea.flags == 1 and "current_limit" in _causes(c)


@pytest.mark.parametrize("bad", ["amps", None, math.nan])
def test_a_user_torque_loop_returning_no_number_gets_no_current(bad):
    c = _ctl(torque_loop=_Loop(value=bad))
    assert c.step(0.0, _sensors(0.0)) == 0.0
    assert c.sea.flags == 8 and c.sea.applied == 0.0 and c.sea.motor.passive_a == 0.0
    assert c._plant_i == 0.0
    assert "non_finite_current" in _causes(c)


def test_a_non_finite_current_clears_the_motors_passive_torque_too():
    c = ExoController(physics_dt=0.001, imu_config=IDEAL_IMU, torque_loop=_Loop(value=1.0))
    c.step(0.0, _sensors(0.0, vel=0.5))
    assert c.sea.motor.passive_a != 0.0  # friction of the moving rotor
    c.torque_loop.value = "x"
    c.step(0.001, _sensors(0.0, vel=0.5))
    assert c.sea.motor.passive_a == 0.0 and c._passive_nm == 0.0 and c.output == 0.0


# ------------------------------------------------------------------------------ MuJoCo
def _tiny(prefix: str = "exo/", encoders: bool = True, imu_first: bool = False):
    """A 3-body model with the cascade's sensors and actuators (no physics is run: the tests
    write ``sensordata`` themselves). The rotor's dof is 1, the motor's actuator id 2 and the
    IMU's sensors last (``imu_first``: first, the accelerometer's followed by the others), so
    that an address mixed up shows."""
    import mujoco

    p = prefix
    enc = (
        f'<jointpos name="{p}motor_angle" joint="{p}motor"/>'
        f'<jointpos name="{p}hip_angle_l" joint="hl"/><jointpos name="{p}hip_angle_r" joint="hr"/>'
        if encoders
        else ""
    )
    imu = f'<gyro name="{p}imu_gyro" site="imu"/><accelerometer name="{p}imu_accel" site="imu"/>'
    xml = f"""<mujoco><worldbody>
      <body name="thigh_l"><joint name="hl" axis="0 1 0"/><geom size="0.05" mass="1"/></body>
      <body name="rotor" pos="0.5 0 0"><joint name="{p}motor" axis="0 1 0"/>
        <geom size="0.05" mass="1"/><site name="imu"/></body>
      <body name="thigh_r" pos="1 0 0"><joint name="hr" axis="0 1 0"/>
        <geom size="0.05" mass="1"/></body>
    </worldbody>
    <actuator><motor name="{p}ideal_hip_l" joint="hl"/><motor name="{p}ideal_hip_r" joint="hr"/>
      <motor name="{p}motor" joint="{p}motor"/></actuator>
    <sensor>{imu if imu_first else ""}<jointvel name="{p}motor_velocity" joint="{p}motor"/>
      <jointpos name="{p}sea_deflection" joint="hr"/>{enc}{"" if imu_first else imu}
    </sensor></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    return m, mujoco.MjData(m)


def _write(m, d, prefix: str, s: dict) -> None:
    for name, v in s.items():
        try:
            sid = m.sensor(prefix + name).id
        except KeyError:
            continue
        adr, dim = m.sensor_adr[sid], m.sensor_dim[sid]
        d.sensordata[adr : adr + dim] = v


@pytest.mark.parametrize(("prefix", "encoders"), [("exo/", True), ("", False), ("", True)])
def test_step_mujoco_reads_the_sensors_as_step_does(prefix, encoders):
    m, d = _tiny(prefix, encoders)
    a = ExoController(physics_dt=0.001, imu_config=IDEAL_IMU)  # the class-value motor
    b = ExoController(physics_dt=0.001, imu_config=IDEAL_IMU)
    for k in range(25):
        theta = 0.2 + 0.01 * k
        # the spring encoder off motor - link angle by 0.03 rad on ticks 12-14: inconsistent
        s = _sensors(theta, thd=0.1, defl=0.001 * k + (0.03 if 12 <= k < 15 else 0.0),
                     vel=0.05 * k)  # fmt: skip
        if encoders:
            s.update(motor_angle=-theta + 0.001 * k, hip_angle_l=-theta - 0.02,
                     hip_angle_r=-theta + 0.02)  # fmt: skip
        _write(m, d, prefix, s)
        d.time = k * 0.001
        assert a.step_mujoco(m, d) == b.step(d.time, s)
        assert d.ctrl[2] == a._plant_i and d.ctrl[0] == d.ctrl[1] == 0.0
        assert d.qfrc_applied[1] == a._passive_nm and d.qfrc_applied[0] == 0.0
    for key, v in a.log_arrays().items():
        np.testing.assert_array_equal(v, b.log_arrays()[key], err_msg=key)
    assert a.faults == b.faults
    assert ("detect:encoder_consistency" in _causes(a)) is encoders
    assert a._motor_dof == 1 and (a._enc is not None) is encoders
    assert a._passive_nm != 0.0 and a._plant_i != a.output  # the class-value motor's friction


def test_step_mujoco_reads_the_imu_on_imu_ticks_only():
    m, d = _tiny()
    a = _ctl()
    b = _ctl()
    for k in range(12):
        s = _sensors(0.3 if k % 10 == 0 else 0.9)  # other readings between IMU samples
        _write(m, d, "exo/", s)
        d.time = k * 0.001
        a.step_mujoco(m, d)
        b.step(d.time, s)
    assert a.theta == b.theta == pytest.approx(0.3)


def test_step_mujoco_with_the_sea_ablation_drives_both_hips_half_each():
    m, d = _tiny()
    c = _ctl(ablations=("sea",))
    for k in range(5):
        _write(m, d, "exo/", _sensors(0.5))
        d.time = k * 0.001
        out = c.step_mujoco(m, d)
    assert out == pytest.approx(1.5) and d.ctrl[0] == d.ctrl[1] == 0.5 * out
    assert d.ctrl[2] == 0.0 and d.qfrc_applied[1] == 0.0


def test_step_mujoco_with_a_derated_motor_commands_the_delivered_fraction():
    m, d = _tiny()
    inj = FaultInjector([FaultSpec("motor", "derate", 0.0, 1.0, 0.25)])
    c = _ctl(faults=inj, torque_loop=_Loop(value=4.0))
    _write(m, d, "exo/", _full())
    c.step_mujoco(m, d)
    assert c.motor_gain == 0.25 and d.ctrl[2] == 1.0 and c.output == 4.0
    assert c._i_sense == 4.0  # what the current sensor reads (the winding takes it)


def test_a_disconnected_motor_reads_no_current():
    c = _ctl(faults=FaultInjector([FaultSpec("motor", "disconnect", 0.0, 1.0)]),
             torque_loop=_Loop(value=4.0))  # fmt: skip
    c.step(0.0, _full())
    assert c.motor_gain == 0.0 and c._i_sense == 0.0 and c.output == 4.0


def test_step_mujoco_binds_again_for_another_model():
    m1, d1 = _tiny("exo/")
    m2, d2 = _tiny("")
    c = _ctl()
    c.step_mujoco(m1, d1)
    assert c._bound[0] is m1
    c.step_mujoco(m2, d2)
    assert c._bound[0] is m2
    c.bind(m1, prefix="exo/")
    assert c._bound[1:] == (
        m1.sensor_adr[m1.sensor("exo/imu_gyro").id],
        m1.sensor_adr[m1.sensor("exo/imu_accel").id],
        m1.sensor_adr[m1.sensor("exo/sea_deflection").id],
        m1.sensor_adr[m1.sensor("exo/motor_velocity").id],
        2, 0, 1,
    )  # fmt: skip
    assert c._enc == tuple(
        int(m1.sensor_adr[m1.sensor("exo/" + n).id])
        for n in ("motor_angle", "hip_angle_l", "hip_angle_r")
    )
    assert C._has(m1, "sensor", "exo/imu_gyro") and not C._has(m1, "sensor", "imu_gyro")


# ------------------------------------------------------------------------------ injected faults
T = 2.0**-10  # binary-exact tick period for the timing tests (the cascade counts ticks)


def _inject(*specs, **kw) -> ExoController:
    return _ctl(faults=FaultInjector([FaultSpec(*s) for s in specs]), **kw)


def test_an_injected_gyro_offset_reaches_the_estimator_while_in_force_only():
    c = _inject(("imu_gyro", "offset", 0.05, 0.05, 0.5))
    thd = {}
    for k in range(120):
        t = k * 0.001
        c.step(t, _full(theta=0.1))
        if k % 10 == 0:
            thd[k] = c.thd
    assert thd[40] == 0.0 and thd[50] == thd[90] == 0.5 and thd[100] == 0.0
    assert c.injector.records()[0]["first_applied_s"] == 0.05


def test_an_injected_accelerometer_sign_flip_is_found_by_gravity_and_latches_the_imu_out():
    c = _inject(("imu_accel", "sign_flip", 0.05, 0.005))  # one IMU sample: t = 0.05 s
    for k in range(300):
        c.step(k * 0.001, _full(theta=0.2))
        if k == 49:
            tau_before = c.tau_cmd
    det = next(f for f in c.fault_log.detections() if f["monitor"] == "imu_gravity")
    assert det["time_s"] == 0.05 and det["latency_s"] == 0.0
    assert c._imu_latched and c._imu_bad == "implausible"
    # a latched IMU is logged by its monitor, not as a sensor problem
    assert "implausible:imu" in _causes(c) and "detect:imu_sensor" not in _causes(c)
    assert c.tau_cmd == tau_before  # the law's output held from before the fault
    assert c._imu_hold_until == pytest.approx(0.299 + 0.2)
    assert c.scale < 1.0 and c.tau_ref < tau_before


def test_an_imu_dropout_holds_the_last_sample_and_goes_stale_after_the_timeout():
    lim = SafetyLimits(stale_timeout_s=64 * T)
    c = _inject(("imu_gyro", "dropout", 100 * T, 200 * T), limits=lim)
    for k in range(320):
        c.step(k * T, _full(theta=0.1, vel=0.0))
        if k == 299:
            assert c._imu_stamp == 90 * T  # held through the dropout
    stale = next(f for f in c.faults if f["cause"] == "stale:imu")
    # the last fresh sample at tick 90; IMU ticks every 10: 160 - 90 = 70 > 64, 150 - 90 = 60
    assert stale["time_s"] == 160 * T and stale["end_time_s"] == 300 * T
    assert c._imu_stamp == 310 * T  # fresh again after the dropout


def test_an_imu_stamp_given_with_an_injector_is_the_one_judged():
    c = _inject(("sea_encoder", "offset", 5.0, 1.0, 0.0))
    c.step(0.2, _full(theta=0.1) | {"imu_stamp_s": 0.1, "sea_stamp_s": 0.1})
    assert {"stale:imu", "stale:sea"} <= set(_causes(c))


def test_a_stuck_gyro_is_found_against_the_moving_hip_links():
    c = _inject(("imu_gyro", "stuck", 0.0, 1.0))
    for k in range(200):
        theta = 0.2 + 0.001 * k
        c.step(k * 0.001, _sensors(theta, thd=0.1, motor_angle=-theta, hip_angle_l=-theta,
                                   hip_angle_r=-theta))  # fmt: skip
    assert "detect:imu_gyro_stuck" in _causes(c) and c._imu_latched


def test_an_injected_spring_encoder_offset_shifts_the_measured_torque():
    c = _inject(("sea_encoder", "offset", 0.002, 0.002, 0.004))
    spring = []
    for k in range(5):
        c.step(k * 0.001, _sensors(0.0, defl=0.01))
        spring.append(c.tau_spring)
    assert spring == pytest.approx([3.0, 3.0, 4.2, 4.2, 3.0])


def test_a_spring_encoder_dropout_holds_the_reading_and_goes_stale():
    lim = SafetyLimits(stale_timeout_s=4 * T)
    c = _inject(("sea_encoder", "dropout", 10 * T, 20 * T), limits=lim)
    spring = []
    for k in range(40):
        c.step(k * T, _sensors(0.0, defl=0.001 * k))
        spring.append(c.tau_spring)
    # held at tick 9's reading; stale once 4 T old: tick 14 (5 T after the last fresh one)
    assert spring[10:14] == pytest.approx([300.0 * 0.009] * 4)
    assert all(math.isnan(s) for s in spring[14:30])
    stale = next(f for f in c.faults if f["cause"] == "stale:sea")
    assert stale["time_s"] == 14 * T and stale["end_time_s"] == 30 * T
    assert spring[30] == pytest.approx(300.0 * 0.03)


def test_an_injected_motor_encoder_offset_breaks_the_encoders_consistency():
    loop = _Loop(value=0.0)
    c = _inject(("motor_encoder", "offset", 0.003, 1.0, 0.02), torque_loop=loop)
    for k in range(6):
        c.step(k * 0.001, _full(defl=0.001, vel=0.25))
    assert [w for _, _, w in loop.calls] == pytest.approx([0.25] * 3 + [0.27] * 3)
    det = next(f for f in c.fault_log.detections() if f["monitor"] == "encoder_consistency")
    assert det["time_s"] == 0.003 and det["reaction"] == "redundant+ramp_down"


def test_a_motor_encoder_dropout_goes_stale_and_the_spring_encoder_carries_on():
    lim = SafetyLimits(stale_timeout_s=4 * T)
    loop = _Loop(value=0.0)
    c = _inject(("motor_encoder", "dropout", 10 * T, 20 * T), torque_loop=loop, limits=lim)
    for k in range(40):
        c.step(k * T, _full(defl=0.001, vel=0.001 * k))
    det = next(f for f in c.fault_log.detections() if f["monitor"] == "motor_encoder_stale")
    assert det["time_s"] == 14 * T  # the last fresh reading at tick 9: 5 T > 4 T old
    assert c.monitors.distrust == "motor"
    assert [w for _, _, w in loop.calls][10:14] == pytest.approx([0.009] * 4)  # held
    assert c.tau_spring == pytest.approx(0.3)


def test_a_bad_imu_sample_holds_the_laws_output_for_recover_after_s():
    c = _ctl(limits=SafetyLimits(recover_after_s=201 * T))
    cmd = {}
    for k in range(300):
        s = _sensors(0.1 + 0.001 * k)
        if k == 50:
            s["imu_gyro"] = [math.nan] * 3
        c.step(k * T, s)
        cmd[k] = c.tau_cmd
    assert cmd[40] != cmd[30]  # the law follows the posture ...
    # ... held from the bad sample on: the IMU counts as bad until its next sample (tick 60),
    # so the hold ends 201 T after tick 59: at tick 260, a mid-level tick, exactly
    assert len({cmd[k] for k in range(40, 260)}) == 1
    assert cmd[260] != cmd[259]


def test_a_motor_encoder_fault_needs_both_of_its_readings():
    loop = _Loop(value=0.0)
    c = _inject(("motor_encoder", "offset", 0.0, 1.0, 0.02), torque_loop=loop)
    c.step(0.0, _sensors(0.0, defl=0.001, vel=0.25))  # no motor angle: nothing to corrupt
    assert loop.calls[-1][2] == 0.25 and c._motor_stamp != 0.0  # (no fresh motor reading)
    c.step(0.001, _full(defl=0.001, vel=0.25))
    assert loop.calls[-1][2] == pytest.approx(0.27) and c._motor_stamp == 0.001


def test_a_bad_imu_sample_is_a_sensor_detection_and_a_fallback():
    c = _ctl()
    s = _sensors(0.1)
    s["imu_accel"] = [math.nan] * 3
    c.step(0.0, s)
    assert _causes(c)[:2] == ["detect:imu_sensor", "non_finite:imu"]
    assert c.fault_log.detections()[0]["reaction"] == "ramp_down"
    assert "detected:monitor" not in _causes(c)  # a sensor's own problem: not a monitor's


def test_a_monitor_other_than_the_sensors_brings_the_watchdog_down():
    c = _ctl(torque_loop=_Loop(value=0.0))
    c.step(0.0, _full(defl=0.12))
    assert "detect:over_torque" in _causes(c) and "detected:monitor" in _causes(c)
    ep = next(f for f in c.faults if f["cause"] == "detected:monitor")
    c.step(0.001, _full(defl=0.0))
    c.step(0.002, _full(defl=0.0))
    assert ep["end_time_s"] == 0.001  # the watchdog's fallback ends with the detection


def test_the_watchdog_ramps_from_the_first_bad_tick_by_the_time_since_the_last():
    c = _ctl(limits=SafetyLimits(ramp_down_s=0.25))
    for k in range(10):
        c.step(k * T, _sensors(0.0))
    assert c.scale == 1.0 and c.watchdog._t_last == 9 * T  # kept while all is well
    s = _sensors(0.0)
    s["sea_deflection"] = math.nan
    c.step(12 * T, s)  # 3 T since the last good tick
    assert c.scale == 1.0 - 3 * T / 0.25
    c.step(13 * T, _sensors(0.0))  # good again: the scale stays down until recovered
    assert c.scale == 1.0 - 3 * T / 0.25


def test_a_nan_motor_angle_is_no_redundant_reading_and_no_stale_encoder():
    c = _ctl()
    s = _full(defl=0.01)
    s["motor_angle"] = math.nan
    c.step(0.0, s)
    assert c.tau_spring == pytest.approx(3.0) and c.fault_log.detections() == []
    assert c.monitors.distrust is None


def test_switching_to_the_redundant_encoder_restarts_the_loop_from_its_reading():
    loop = _Loop(value=0.0)
    c = _ctl(torque_loop=loop)
    c.step(0.0, _full(defl=0.01))
    s = _full(defl=0.02)
    s["sea_deflection"] = None  # the spring encoder is gone: motor - link angle carries on
    c.step(0.001, s)
    assert c.monitors.distrust == "spring" and c._distrust == "spring"
    assert loop.resets == [0.0, pytest.approx(6.0)] and c.tau_spring == pytest.approx(6.0)
    c.step(0.002, s)
    assert len(loop.resets) == 2  # once per switch


def test_the_torque_monitors_need_both_encoders_and_a_real_actuator():
    c = _ctl(torque_loop=_Loop(value=0.0))
    c.step(0.0, _sensors(0.0, defl=0.12))  # the spring encoder alone: not judged
    assert c.fault_log.detections() == [] and c.tau_spring == pytest.approx(36.0)
    c = _ctl(ablations=("sea",))
    c.step(0.0, _full(defl=0.12))  # the ideal torque source has no spring to judge
    assert c.fault_log.detections() == []


def test_a_disconnected_motor_is_found_after_five_ticks_and_cut():
    c = _inject(("motor", "disconnect", 0.0, 1.0), torque_loop=_Loop(value=4.0))
    for k in range(6):
        c.step(k * 0.001, _full())
        if k == 3:
            assert c.fault_log.detections() == []
    det = c.fault_log.detections()[0]
    # the current sensor reads 0 from the tick after the first command: ticks 1-5
    assert det["monitor"] == "motor_no_current" and det["time_s"] == 0.005
    assert c._cut and c._cut_until == pytest.approx(0.205)


def test_the_ideal_torque_source_delivers_the_limited_reference():
    c = _ctl(ablations=("sea",))
    for k in range(4):
        out = c.step(k * 0.001, _sensors(0.5, defl=0.05, vel=1.0))
    assert out == c.tau_ref == pytest.approx(1.2) and c.tau_spring == c.tau_ref
    assert c._plant_i == out and c.motor_current == 0.0 and c.dob_estimate == 0.0
    assert c._passive_nm == 0.0 and c.log_arrays()["motor_current_a"].tolist() == [0.0] * 4


def test_without_a_trusted_spring_the_motor_runs_open_loop_on_the_reference():
    c = _ctl()
    c.override_tau_adj(1.8)
    for k in range(6):
        s = _sensors(0.0, vel=0.5)
        s["sea_deflection"] = None
        out = c.step(k * 0.001, s)
    # (the watchdog ramps the reference down meanwhile: a sensor is bad)
    assert c.tau_ref == pytest.approx(c.scale * 1.8) and 0.9 < c.scale < 1.0
    assert out == pytest.approx(c.tau_ref / KTN) and c.sea.integral == 0.0
    assert math.isnan(c.tau_spring) and math.isnan(c.log_arrays()["tau_spring_nm"][-1])
    s["motor_velocity"] = math.nan  # no speed either: open loop at 0 rad/s
    c.step(0.006, s)
    assert c.output == pytest.approx(c.tau_ref / KTN) and c.output > 0.0


def test_the_gear_friction_load_is_the_springs_true_torque_not_the_faulty_reading():
    from exolift.controllers.sea import SeaController

    # (small torques: the current stays off its limit, where the friction would be clipped)
    c = _inject(("sea_encoder", "offset", 0.0, 1.0, 0.0005), motor=MotorParams())
    twin = SeaController(dt_s=0.001, motor=MotorParams())
    c.override_tau_adj(0.0)
    for k in range(5):
        c.step(k * 0.001, _sensors(0.0, defl=0.0005, vel=0.4))
        a = twin.step(0.0, 300.0 * 0.001, 0.4, None, 300.0 * 0.0005)
        assert c.sea.applied == a and c.tau_spring == pytest.approx(0.3)
        assert abs(c.sea.current) < 0.5 * IMAX
    assert c._load == pytest.approx(0.15)


def test_a_motor_limit_is_logged_while_it_lasts():
    loop = _Loop(value=1e6)
    c = _ctl(torque_loop=loop)
    c.step(0.0, _sensors(0.0))
    c.step(0.001, _sensors(0.0))
    loop.value = 1.0
    c.step(0.002, _sensors(0.0))
    rec = next(f for f in c.faults if f["cause"] == "current_limit")
    assert rec["ticks"] == 2 and rec["end_time_s"] == 0.002 and rec["value"] == IMAX
    assert rec["kind"] == "limit" and rec["episodes"] == 1 and rec["time_s"] == 0.0
    assert c._prev_flags == 0


def test_the_plant_gets_the_loops_current_less_the_rotors_passive_torque():
    c = ExoController(physics_dt=0.001, imu_config=IDEAL_IMU, torque_loop=_Loop(value=3.0))
    c.step(0.0, _sensors(0.0, defl=0.01, vel=0.5))
    motor = c.sea.motor
    assert motor.passive_a != 0.0
    assert c._plant_i == min(max(c.sea.applied - motor.passive_a, -IMAX), IMAX)
    assert c._passive_nm == motor.passive_a * KTN and c.output == c.motor_current == 3.0
    c.torque_loop.value = -50.0
    c.step(0.001, _sensors(0.0, defl=0.01, vel=-0.5))
    assert c.output == -IMAX
    # the winding's current: the command less the sensor's noise (0.02 A), within the limit
    assert -IMAX <= c._plant_i < -IMAX + 0.1


# ------------------------------------------------------------------------------ second pass
def test_a_mid_level_tick_that_is_no_sea_or_imu_tick_still_runs_the_policy():
    rates = Rates(physics_hz=2000.0, sea_hz=1000.0, imu_hz=100.0, mid_hz=400.0)
    c = _ctl(physics_dt=0.0005, rates=rates, payload_gains=PayloadGains(0.5, 0.6, 0.7))
    for k in range(4):
        c.step(k * 0.0005, _sensors(0.5))
    c.set_payload_class(2)
    c.step(4 * 0.0005, _sensors(0.5))
    assert c.k_pyl == 0.5
    c.step(5 * 0.0005, _sensors(0.5))  # tick 5: the law's tick only (SEA every 2, IMU every 20)
    assert c.k_pyl == 0.7 and c.tau_adj == pytest.approx(0.7 * c.tau_cmd)
    assert len(c.log_arrays()["time_s"]) == 3  # ticks 0, 2, 4


def test_the_hold_ends_exactly_at_its_overrun():
    loop = _Loop(value=0.0)
    c = _inject(("control_loop", "overrun", 100 * T, 0.5 * T, 16 * T), torque_loop=loop)
    for k in range(117):
        c.step(k * T, _full())
        if k == 115:
            assert len(loop.calls) == 101  # ticks 0-100 ran (100 started the hold), 101-115 held
    # tick 116 runs again: it finds the late tick (and cuts)
    assert c._hold_until == 116 * T
    assert next(f for f in c.faults if f["cause"] == "detect:loop_overrun")["time_s"] == 116 * T


def test_the_command_times_out_at_exactly_two_milliseconds():
    c = _inject(("control_loop", "overrun", 0.001, 0.0005, 0.01), torque_loop=_Loop(value=6.0))
    outs = [c.step(k * 0.001, _full()) for k in range(4)]
    assert 0.003 - 0.001 == COMMAND_TIMEOUT_S  # (the times below are exact for the bound)
    assert outs[:3] == [6.0, 6.0, 6.0]
    assert outs[3] == pytest.approx(6.0 - SS1_A_S * 0.002)  # t - hold start = 2 ms: the stop


def test_the_safe_stop_respects_the_power_limit_at_the_measured_speed():
    # 6 rad/s at the output: 120 W allows 120 / (3.6 x 6) = 5.56 A, below the 6 A held
    c = _ctl(torque_loop=_Loop(value=6.0))
    c.step(0.0, _full(vel=0.0))
    assert c.motor_current == 6.0
    c.step(0.001, _full(defl=0.12, vel=6.0))
    assert c._cut and c.motor_current == pytest.approx(120.0 / (KTN * 6.0))
    c = _inject(("control_loop", "overrun", 0.001, 0.0005, 0.01), torque_loop=_Loop(value=6.0))
    for k in range(3):
        c.step(k * 0.001, _full())
    c.step(0.003, _full(vel=6.0))  # the command timed out: the driver's stop, at 6 rad/s
    assert c.motor_current == pytest.approx(120.0 / (KTN * 6.0))


def test_the_imu_monitors_run_without_an_injector():
    c = _ctl()
    s = _full(theta=0.2)
    s["imu_accel"] = [-a for a in s["imu_accel"]]  # gravity turned over: 180 deg off the links
    c.step(0.0, s)
    assert c.fault_log.detections()[0]["monitor"] == "imu_gravity" and c._imu_latched


def test_a_motor_angle_without_the_links_is_no_redundant_reading():
    c = _ctl()
    c.step(0.0, _sensors(0.0, defl=0.01, motor_angle=0.5))
    assert c.tau_spring == pytest.approx(3.0) and c.monitors._q_prev is None
    c.step(0.001, _sensors(0.0, defl=0.01, hip_angle_l=0.5, hip_angle_r=0.5))
    assert c.monitors._q_prev is None


def test_a_stale_spring_reading_does_not_count_towards_stuck():
    # tick 0 stale (then fresh and frozen at 0.01 rad while motor - link moves): the frozen
    # count starts at tick 1, so "stuck" (5 identical readings after the first) fires at tick 6
    c = _ctl()
    for k in range(8):
        d_red = 0.01 + 0.0005 * k
        s = _sensors(0.0, defl=0.01, motor_angle=d_red, hip_angle_l=0.0, hip_angle_r=0.0)
        if k == 0:
            s["sea_stamp_s"] = -1.0
        c.step(k * 0.001, s)
    det = next(f for f in c.fault_log.detections() if f["monitor"] == "sea_encoder_stuck")
    assert det["time_s"] == 0.006


def test_a_cut_without_a_trusted_spring_logs_no_spring_torque():
    c = _ctl(torque_loop=_Loop(value=1.0))
    c.step(0.0, _full(defl=0.12))
    assert c._cut
    s = _sensors(0.0)
    s["sea_deflection"] = None
    c.step(0.001, s)
    assert c._cut and math.isnan(c.tau_spring)


def test_a_non_finite_current_from_a_user_loop_reaches_the_plant_as_zero():
    c = _ctl(torque_loop=_Loop(value=math.nan))
    c.step(0.0, _sensors(0.0))
    assert c._plant_i == 0.0 and c.output == 0.0


def test_user_parameters_may_not_take_exolifts_names_and_the_error_names_the_controller():
    class Loud(_Law):
        def parameters(self):
            return {"k_pyl": 1.0}

    c = _ctl(law=Loud(), name="lab.laws:Loud")
    with pytest.raises(ControllerError) as e:
        c.parameters()
    assert _message(e) == ("controller lab.laws:Loud: parameter name(s) k_pyl are exolift's own "
                           "in summary.json; rename them")  # fmt: skip

    class LawNamed(_Loop):
        def parameters(self):
            return {"k_theta": 3.0}

    with pytest.raises(ControllerError) as e:  # a torque loop runs under the paper's law
        _ctl(torque_loop=LawNamed()).parameters()
    assert _message(e) == ("controller LawNamed: parameter name(s) k_theta are exolift's own "
                           "in summary.json; rename them")  # fmt: skip
    assert _ctl(law=_Law()).parameters()["gain"] == 10.0


def test_defaults_of_the_constructor():
    a = ExoController(physics_dt=0.001)
    b = ExoController(physics_dt=0.001, seed=0)
    assert _run(a, 20, theta=0.1) == _run(b, 20, theta=0.1)
    np.testing.assert_array_equal(a.log_arrays()["theta_est_rad"], b.log_arrays()["theta_est_rad"])
    c = _ctl(policy="static", payload_gains=PayloadGains(0.5, 0.6, 0.7))
    assert c.k_pyl == 0.5 and c.parameters()["payload_policy"]["level"] == "light"
    assert c.physics_dt == 0.001 and type(c.physics_dt) is float
    assert _ctl(physics_dt=1 / 1000).physics_dt == 0.001


def test_rates_for_another_timestep_are_refused():
    from exolift.controllers.rates import RateError

    with pytest.raises(RateError) as e:
        _ctl(physics_dt=0.001, rates=Rates(physics_hz=2000.0))
    assert _message(e) == ("physics_hz=2000 does not match the model timestep 0.001 s; "
                           "set physics_hz=1000")  # fmt: skip


def test_the_papers_law_runs_with_the_gains_given():
    c = _ctl(params=LawParams(k_theta=20.0))
    _run(c, 1, theta=0.5)
    assert c.tau_cmd == pytest.approx(_law(0.5, p=LawParams(k_theta=20.0)))
    assert c.tau_cmd == pytest.approx(10.0)


def test_over_torque_at_the_first_tick_commands_no_current():
    c = _ctl(torque_loop=_Loop(value=5.0))
    assert c.step(0.0, _full(defl=0.12)) == 0.0 and c._cut
    assert c.step(0.001, _full(defl=0.12)) == 0.0


def test_the_derate_monitor_judges_the_motor_torque_in_nm():
    # the paper's loop on a spring that follows the reference a tick late: the DOB's estimate
    # against the motor's torque (i x 3.6 Nm/A); beyond 40 % for 0.1 s it is a derate
    c = _ctl()
    for k in range(200):
        c.step(k * 0.001, _full(theta=0.5, defl=c.tau_ref / 300.0))
    assert c.monitors.stats["dob_ratio"] > 0.4
    assert "detect:actuator_derate" in _causes(c)


def test_a_sea_sensor_problem_alone_is_no_monitors_detection():
    c = _ctl()
    s = _full()
    s["sea_deflection"] = math.nan
    c.step(0.0, s)
    assert "detect:sea_sensor" in _causes(c) and "detected:monitor" not in _causes(c)


def test_a_cut_of_one_tick_still_restarts_the_loop():
    loop = _Loop(value=0.0)
    c = _ctl(torque_loop=loop, limits=SafetyLimits(recover_after_s=1e-4))
    c.step(0.0, _full(defl=0.0))
    c.step(0.001, _full(defl=0.12))
    assert c._cut
    c.step(0.002, _full(defl=0.01))
    assert not c._cut and loop.resets == [0.0, pytest.approx(3.0)]


def test_open_loop_drives_the_motor_model_at_the_measured_speed_and_load():
    from exolift.controllers.sea import SeaController

    c = _inject(("sea_encoder", "dropout", 0.001, 1.0), motor=MotorParams(),
                limits=SafetyLimits(stale_timeout_s=1e-6))  # fmt: skip
    twin = SeaController(dt_s=0.001, motor=MotorParams())
    c.override_tau_adj(0.0)
    for k, v in enumerate((0.4, 0.4, math.nan)):
        c.step(k * 0.001, _sensors(0.0, defl=0.0005, vel=v))
        if k == 0:  # tick 0: the first reading is fresh, the closed loop runs
            assert c.sea.applied == twin.step(0.0, 0.15, 0.4, None, 0.15)
            continue
        assert math.isnan(c.tau_spring)
        a = twin.open_loop(c.tau_ref, 0.4 if k == 1 else 0.0, 0.15)
        assert c.sea.applied == a


def test_a_cascade_sees_zero_imu_readings_before_the_first_good_sample():
    casc = _Cascade()
    c = _ctl(cascade=casc)
    s = _sensors(0.1)
    s["imu_gyro"] = [math.nan] * 3
    c.step(0.0, s)
    assert casc.seen[-1]["imu_gyro_rad_s"] == (0.0, 0.0, 0.0)
    assert casc.seen[-1]["imu_accel_m_s2"] == (0.0, 0.0, 0.0)
    c.step(0.001, _sensors(0.1))
    c.reset()
    c.step(0.0, s)
    assert casc.seen[-1]["imu_gyro_rad_s"] == (0.0, 0.0, 0.0)


def test_a_spring_encoder_that_never_delivers_is_stale():
    """A dropout in force from the first tick: no sample ever arrived, so there is nothing to
    hold and the reading is stale at once (a bug found by this file: the time stamp started
    at None, which the stale check skips, and the live reading was passed on)."""
    c = _inject(("sea_encoder", "dropout", 0.0, 1.0))
    for k in range(60):
        c.step(k * 0.001, _sensors(0.0, defl=0.01))
    assert "stale:sea" in _causes(c)


def test_an_imu_that_never_delivers_is_stale():
    c = _inject(("imu_gyro", "dropout", 0.0, 1.0))
    for k in range(60):
        c.step(k * 0.001, _sensors(0.0, defl=0.01))
    assert "stale:imu" in _causes(c)


# ------------------------------------------------------------------------------ third pass
def test_step_mujoco_refuses_a_sub_stepped_sea_loop_naming_step_substeps():
    m, d = _tiny()
    c = _ctl(physics_dt=0.002, rates=Rates.multirate(0.002))  # 2 SEA ticks per physics step
    assert c._substeps == 2
    with pytest.raises(ExoliftError) as e:
        c.step_mujoco(m, d)
    assert _message(e) == (
        "sea_substeps=2: the SEA loop is sub-stepped; call step_substeps(model, data, plant) "
        "(controllers/plant.py), not step_mujoco"
    )
    assert c._tick == 0 and c.log_arrays()["time_s"].shape == (0,)  # nothing ran


def _two_prefixes():
    """The cascade's sensors and actuators twice, ``exo/``-prefixed and bare (a model where
    guessing the prefix picks ``exo/``); no encoders. No physics is run."""
    import mujoco

    bodies, acts, sens = [], [], []
    for n, p in enumerate(("exo/", "")):
        x = 3.0 * n
        bodies.append(
            f'<body name="{p}thigh_l" pos="{x} 0 0"><joint name="{p}hl" axis="0 1 0"/>'
            f'<geom size="0.05" mass="1"/></body>'
            f'<body name="{p}rotor" pos="{x + 1} 0 0"><joint name="{p}motor" axis="0 1 0"/>'
            f'<geom size="0.05" mass="1"/><site name="{p}imu"/></body>'
            f'<body name="{p}thigh_r" pos="{x + 2} 0 0"><joint name="{p}hr" axis="0 1 0"/>'
            f'<geom size="0.05" mass="1"/></body>'
        )
        acts.append(
            f'<motor name="{p}ideal_hip_l" joint="{p}hl"/><motor name="{p}ideal_hip_r" '
            f'joint="{p}hr"/><motor name="{p}motor" joint="{p}motor"/>'
        )
        sens.append(
            f'<jointvel name="{p}motor_velocity" joint="{p}motor"/>'
            f'<jointpos name="{p}sea_deflection" joint="{p}hr"/>'
            f'<gyro name="{p}imu_gyro" site="{p}imu"/>'
            f'<accelerometer name="{p}imu_accel" site="{p}imu"/>'
        )
    xml = (
        f"<mujoco><worldbody>{''.join(bodies)}</worldbody><actuator>{''.join(acts)}"
        f"</actuator><sensor>{''.join(sens)}</sensor></mujoco>"
    )
    m = mujoco.MjModel.from_xml_string(xml)
    return m, mujoco.MjData(m)


def test_step_mujoco_keeps_a_prefix_bound_explicitly():
    m, d = _two_prefixes()
    c = _ctl()
    c.bind(m, prefix="")  # the bare sensors, though the guess would be exo/
    for k in range(3):
        _write(m, d, "exo/", _sensors(0.2, defl=0.0))
        _write(m, d, "", _sensors(0.6, defl=0.01))
        d.time = k * 0.001
        c.step_mujoco(m, d)
    assert c.theta == pytest.approx(0.6) and c.tau_spring == pytest.approx(3.0)
    bare, exo = m.actuator("motor").id, m.actuator("exo/motor").id
    assert d.ctrl[bare] == c._plant_i != 0.0 and d.ctrl[exo] == 0.0
    assert c._bound[3] == m.sensor_adr[m.sensor("sea_deflection").id]


@pytest.mark.parametrize("imu_first", [False, True])
@pytest.mark.parametrize("target", ["imu_gyro", "imu_accel"])
def test_step_mujoco_hands_the_injector_three_imu_axes(target, imu_first):
    # a noise fault draws one normal per axis of the reading: an axis too many (read from the
    # next sensor's address) would shift the draws of every later sample
    m, d = _tiny(encoders=False, imu_first=imu_first)
    a = _inject((target, "noise", 0.0, 1.0, 0.05))
    b = _inject((target, "noise", 0.0, 1.0, 0.05))
    for k in range(25):
        s = _sensors(0.3, thd=0.1, defl=0.001 * k, vel=0.01 * k)
        _write(m, d, "exo/", s)
        d.time = k * 0.001
        assert a.step_mujoco(m, d) == b.step(d.time, s)
    for key, v in a.log_arrays().items():
        np.testing.assert_array_equal(v, b.log_arrays()[key], err_msg=key)
    assert a.injector.rng.bit_generator.state == b.injector.rng.bit_generator.state
    assert a.theta != pytest.approx(0.3, abs=1e-9)  # the noise acted


def test_an_imu_dropout_from_the_first_tick_with_fresh_stamps_runs():
    # no sample to hold yet: the live reading passes, with the (fresh) stamp given; a sample
    # that is not fresh is not judged by the IMU monitors, and nothing is detected
    c = _inject(("imu_gyro", "dropout", 0.0, 1.0))
    for k in range(3):
        c.step(k * 0.001, _full(theta=0.2) | {"imu_stamp_s": k * 0.001})
    assert c.theta == pytest.approx(0.2) and c._imu_bad is None and c._imu_mon == set()
    assert c.fault_log.detections() == [] and c.scale == 1.0
    assert [f["cause"] for f in c.faults] == ["torque_rate_limit"]  # (the law's 5 Nm step)


def test_the_log_is_floats_whatever_real_number_type_a_user_law_returns():
    from fractions import Fraction

    class RationalLaw(_Law):
        def assistance_torque_nm(self, theta_rad, dtheta_rad_s, ddtheta_rad_s2):
            return Fraction(3, 2)

    c = _ctl(law=RationalLaw())
    _run(c, 2)
    log = c.log_arrays()
    assert all(v.dtype == np.float64 for v in log.values())
    assert log["tau_cmd_nm"].tolist() == [1.5, 1.5] and log["tau_adj_nm"].tolist() == [1.5, 1.5]


def test_a_cut_at_the_first_tick_after_a_reset_does_not_depend_on_the_clock():
    # the class-value motor (friction, cogging) at 0.5 rad/s, over-torque from the first tick
    # on: the Safe Stop's first tick has no earlier command to count time from, so a run that
    # starts at 0.5 s must see what one that starts at 0 s sees (a bug found by mutation
    # testing: reset started the driver clock at t = 0, not "never")
    runs = []
    for t0 in (0.0, 0.5):
        c = ExoController(physics_dt=0.001, imu_config=IDEAL_IMU, seed=3)
        runs.append([])
        for k in range(4):
            out = c.step(t0 + k * 0.001, _full(theta=0.2, defl=0.12, vel=0.5))
            runs[-1].append((out, c._plant_i, c._passive_nm))
        assert c._cut
    np.testing.assert_allclose(np.array(runs[1]), np.array(runs[0]), rtol=1e-9, atol=1e-12)
