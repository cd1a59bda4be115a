"""The multi-rate SEA code (controllers/plant.py, ``Rates.multirate`` / ``ticks`` / the
sub-step checks of ``Rates.validate``, ``ExoController.step_substeps``): the checks that
mutation testing (docs/mutation.md) found missing.

* the plant over one sub-step against the closed-form solution of the held-input
  spring-mass-damper (deflection, its rate and its time integral), over many sub-steps against
  the rotor's momentum balance (the spring's impulse) and the conserved energy of the undamped
  case, the hip angle's linear extrapolation, the current clamp, its constructor's one-line
  errors (whole messages) and what it reads from a compiled model (the rotor's inertia against
  MuJoCo's own mass matrix);
* the sub-step rate rules and their one-line errors, compared whole;
* ``step_substeps`` on the SEA bench at 2 ms: what each SEA tick is given, the plant driven with
  each tick's current, and what is written to ``data.ctrl`` / ``qfrc_applied``, against an
  independent replay of the same ticks.

No trial, no more than a few dozen ``mj_step`` of the 5-body bench.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from exolift.controllers.cascade import ExoController
from exolift.controllers.plant import SeaPlant
from exolift.controllers.rates import RateError, Rates
from exolift.controllers.testbench import sea_bench
from exolift.errors import InvalidInputError
from exolift.sim.anthropometry import Subject
from exolift.sim.exo import (
    GEAR_RATIO,
    MAX_CURRENT_A,
    MOTOR_TORQUE_CONSTANT_NM_A,
    ROTOR_INERTIA_KG_M2,
    ExoConfig,
    exo_spec,
)

J = ROTOR_INERTIA_KG_M2 * GEAR_RATIO**2  # the reflected rotor inertia (sim/exo.py)
K = ExoConfig().sea_stiffness_nm_rad
B = ExoConfig().sea_damping_nms_rad
GEAR = MOTOR_TORQUE_CONSTANT_NM_A * GEAR_RATIO
GE0 = "must be a number >= 0"


def msg_of(exc_type, fn, *args, **kw) -> str:
    with pytest.raises(exc_type) as e:
        fn(*args, **kw)
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def held_input_step(e0, ed0, u, h, j=J, k=K, beta=B):
    """Independent closed form of ``j e'' + beta e' + k e = u`` (underdamped) from
    ``(e0, ed0)`` over ``h``: ``e(h)``, ``e'(h)`` and ``int_0^h e dt``."""
    s = beta / (2 * j)
    wd = math.sqrt(k / j - s * s)
    ess = u / k
    a = e0 - ess
    b = (ed0 + s * a) / wd
    x = math.exp(-s * h)
    c, sn = math.cos(wd * h), math.sin(wd * h)
    e1 = ess + x * (a * c + b * sn)
    ed1 = x * ((-s * a + wd * b) * c + (-s * b - wd * a) * sn)
    r2 = s * s + wd * wd
    int_cos = (x * (wd * sn - s * c) + s) / r2
    int_sin = (x * (-s * sn - wd * c) + wd) / r2
    return e1, ed1, ess * h + a * int_cos + b * int_sin


# ------------------------------------------------------------------ the plant: closed forms


@pytest.mark.parametrize("h", [0.001, 0.0005, 0.004])
def test_one_sub_step_is_the_exact_held_input_solution(h):
    """One sub-step with the hips moving (0.6 rad/s from -0.3 rad), a current, a passive torque
    and rotor damping c: the deflection and its rate are the closed form with
    ``beta = b + c`` and input ``Kt N i + tau_p - c v_h``; the spring's impulse is
    ``K int e + b (e1 - e0)``; the rotor is the deflection plus the hips extrapolated by h."""
    c, v, qh, i, tp = 0.03, 0.6, -0.3, 3.0, -0.25
    p = SeaPlant(J, K, B, h, rotor_damping_nms_rad=c, gear_nm_a=GEAR, max_current_a=12.0)
    e0, ed0 = 0.02, -0.4
    p.begin(qh, v)
    p.q, p.w = qh + e0, v + ed0
    p.substep(i, tp)
    u = i * GEAR + tp - c * v
    e1, ed1, ie = held_input_step(e0, ed0, u, h, beta=B + c)
    assert p.q == pytest.approx(qh + v * h + e1, abs=1e-13)
    assert p.w == pytest.approx(v + ed1, abs=1e-11)
    assert p.n == 1
    assert p.impulse == pytest.approx(K * ie + B * (e1 - e0), abs=1e-12)
    assert p.mean_torque() == pytest.approx((K * ie + B * (e1 - e0)) / h, rel=1e-9)
    assert p.deflection() == pytest.approx(e1, abs=1e-13)
    assert p.spring_torque() == pytest.approx(K * e1 + B * ed1, rel=1e-9)


def test_the_springs_impulse_is_the_rotors_momentum_balance():
    """Over 250 sub-steps, whatever the hips do: ``int tau_s = n h tau_in - J (w1 - w0) -
    c (q1 - q0)`` (the rotor's ``J q'' = tau_in - tau_s - c q'`` integrated), with ``tau_in``
    the clamped current's torque plus the passive torque, varying per sub-step."""
    c, h, v = 0.04, 0.001, -0.9
    p = SeaPlant(J, K, B, h, rotor_damping_nms_rad=c, gear_nm_a=GEAR, max_current_a=MAX_CURRENT_A)
    p.q, p.w = 0.1, 0.5
    p.begin(0.05, v)
    q0, w0 = p.q, p.w
    tin = 0.0
    for k in range(250):
        i = 20.0 * math.sin(0.05 * k)  # beyond the 12 A range half of the time, both signs
        tp = 0.3 * math.cos(0.11 * k)
        p.substep(i, tp)
        tin += (min(max(i, -MAX_CURRENT_A), MAX_CURRENT_A) * GEAR + tp) * h
    assert p.n == 250
    balance = tin - J * (p.w - w0) - c * (p.q - q0)
    assert p.impulse == pytest.approx(balance, abs=1e-9)
    assert p.mean_torque() == pytest.approx(balance / (250 * h), abs=1e-6)


def test_undamped_with_a_held_input_keeps_its_energy_in_the_moving_frame():
    """b = c = 0, the hips at a constant velocity, a constant input u: ``0.5 J e'^2 +
    0.5 K e^2 - u e`` is conserved (to rounding) over 2000 sub-steps of 1 ms."""
    p = SeaPlant(J, K, 0.0, 0.001, gear_nm_a=GEAR, max_current_a=MAX_CURRENT_A)
    v, i, tp = 0.8, 1.5, 0.2
    u = i * GEAR + tp
    p.begin(-1.0, v)
    p.q, p.w = -1.0 + 0.01, v

    def energy():
        e = p.deflection()
        return 0.5 * J * (p.w - v) ** 2 + 0.5 * K * e * e - u * e

    e0 = energy()
    for _ in range(2000):
        p.substep(i, tp)
    assert energy() == pytest.approx(e0, rel=1e-9, abs=1e-12)
    # and the deflection oscillates about u / K at sqrt(K / J)
    w0 = math.sqrt(K / J)
    t = 2000 * 0.001
    assert p.deflection() == pytest.approx(u / K + (0.01 - u / K) * math.cos(w0 * t), abs=1e-11)


def test_the_hips_are_extrapolated_linearly_and_begin_restarts_the_step():
    """A rotor riding on a relaxed spring (no input, c = 0) follows the hips exactly: after n
    sub-steps ``q = q_h + v n h``, ``w = v``; ``deflection`` and ``spring_torque`` are taken
    against the extrapolated angle; ``begin`` resets the sub-step count and the impulse."""
    h, qh, v = 0.001, 0.2, 1.3
    p = SeaPlant(J, K, B, h)
    p.begin(qh, v)
    p.q, p.w = qh, v
    for n in range(1, 4):
        p.substep(0.0)
        assert p.n == n
        assert p.q == pytest.approx(qh + v * n * h, abs=1e-15)
        assert p.w == pytest.approx(v, abs=1e-12)
        assert p.deflection() == pytest.approx(0.0, abs=1e-15)
    # displaced: both read against q_h + v n h and the relative velocity
    p.q, p.w = qh + v * 3 * h + 0.01, v + 0.2
    assert p.deflection() == pytest.approx(0.01, abs=1e-15)
    assert p.spring_torque() == pytest.approx(K * 0.01 + B * 0.2, rel=1e-12)
    assert p.mean_torque() == pytest.approx(0.0, abs=1e-12)  # (the sub-steps' mean: relaxed)
    p.begin(0.5, -0.2)
    assert (p.q_hip, p.v_hip, p.impulse, p.n) == (0.5, -0.2, 0.0, 0)
    # with no sub-step since begin, the mean torque is the spring's torque now
    p.q, p.w = 0.53, -0.1
    assert p.mean_torque() == pytest.approx(K * 0.03 + B * 0.1, rel=1e-12)


@pytest.mark.parametrize("i", [30.0, -30.0, 7.0, -7.0])
def test_the_current_is_clamped_to_the_actuators_range_both_ways(i):
    """As MuJoCo clamps ctrl to ctrlrange: 30 A acts as 12 A, -30 A as -12 A; inside the range
    the current acts as given (gear Kt N)."""
    a = SeaPlant(J, K, B, 0.001, gear_nm_a=GEAR, max_current_a=12.0)
    ref = SeaPlant(J, K, B, 0.001, gear_nm_a=GEAR)  # (no range)
    a.substep(i)
    ref.substep(min(max(i, -12.0), 12.0))
    assert (a.q, a.w, a.impulse) == (ref.q, ref.w, ref.impulse)
    e1, ed1, _ = held_input_step(0.0, 0.0, min(max(i, -12.0), 12.0) * GEAR, 0.001)
    assert a.q == pytest.approx(e1, abs=1e-14) and a.w == pytest.approx(ed1, abs=1e-11)


def test_a_new_plant_is_at_rest_with_its_documented_defaults():
    p = SeaPlant(J, K, B, 0.001)
    assert (p.J, p.K, p.b, p.h) == (J, K, B, 0.001)
    assert (p.c, p.gear, p.imax) == (0.0, 1.0, math.inf)
    assert (p.q, p.w, p.q_hip, p.v_hip, p.impulse, p.n, p.model) == (0, 0, 0, 0, 0, 0, None)
    assert p.natural_frequency_rad_s == pytest.approx(math.sqrt(K / J), rel=1e-15)
    # gear 1 Nm/A, no clamp: 100 A is 100 Nm held
    p.substep(100.0)
    e1, _, _ = held_input_step(0.0, 0.0, 100.0, 0.001)
    assert p.q == pytest.approx(e1, rel=1e-12)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("inertia_kg_m2", 0.0, "SeaPlant inertia_kg_m2=0.0 must be a positive number"),
        ("inertia_kg_m2", "0.05", "SeaPlant inertia_kg_m2='0.05' must be a positive number"),
        ("stiffness_nm_rad", -1.0, "SeaPlant stiffness_nm_rad=-1.0 must be a positive number"),
        ("stiffness_nm_rad", math.inf, "SeaPlant stiffness_nm_rad=inf must be a positive number"),
        ("dt_s", 0, "SeaPlant dt_s=0 must be a positive number"),
        ("dt_s", math.nan, "SeaPlant dt_s=nan must be a positive number"),
        ("damping_nms_rad", -0.1, "SeaPlant damping_nms_rad=-0.1 must be a number >= 0"),
        ("damping_nms_rad", None, "SeaPlant damping_nms_rad=None must be a number >= 0"),
        ("rotor_damping_nms_rad", math.nan, "SeaPlant rotor_damping_nms_rad=nan " + GE0),
        ("rotor_damping_nms_rad", -1e-9, "SeaPlant rotor_damping_nms_rad=-1e-09 " + GE0),
    ],
)
def test_bad_plant_parameters_are_refused_naming_key_and_value(key, value, message):
    args = dict(inertia_kg_m2=J, stiffness_nm_rad=K, damping_nms_rad=B, dt_s=1e-3)
    args[key] = value
    assert msg_of(InvalidInputError, SeaPlant, **args) == message


def test_small_positive_and_zero_damping_values_are_accepted():
    p = SeaPlant(1e-6, 1e-6, 0.0, 1e-6, rotor_damping_nms_rad=0.0)
    assert (p.J, p.K, p.b, p.h, p.c) == (1e-6, 1e-6, 0.0, 1e-6, 0.0)
    p = SeaPlant(2, 300, 1, 1)  # ints are numbers
    assert (p.J, p.K, p.b, p.h) == (2.0, 300.0, 1.0, 1.0)


# ------------------------------------------------------------------ the plant and MuJoCo


def test_the_rotor_inertia_is_mujocos_mass_matrix_entry_for_any_inertia_frame():
    """J = armature + the rotor body's inertia about the joint axis, with the body's inertia
    frame rotated and offset from the joint (parallel axis): MuJoCo's own M[dof, dof] (leaf
    body), computed by mj_forward from the same model fields."""
    m = sea_bench()
    jid = m.joint("motor").id
    dof = int(m.jnt_dofadr[jid])
    body = int(m.jnt_bodyid[jid])
    m.body_inertia[body] = (2e-5, 3e-5, 5e-5)
    q = np.array([0.9, 0.2, -0.3, 0.25])
    m.body_iquat[body] = q / np.linalg.norm(q)
    m.jnt_pos[jid] = (0.004, 0.003, -0.006)  # the joint off the body's origin too
    m.body_ipos[body] = np.asarray(m.jnt_pos[jid]) + (0.01, -0.02, 0.015)
    m.body_mass[body] = 0.3
    m.body_sameframe[body] = 0  # (compiled as coinciding frames: MuJoCo would skip ipos/iquat)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    p = SeaPlant.from_model(m, 0.001, prefix="")
    assert p.J == pytest.approx(full[dof, dof], rel=1e-12)
    assert p.J - J > 0.3 * 0.01**2  # (the offset counts)


def test_any_positive_spring_stiffness_is_a_spring_the_plant_takes():
    m = sea_bench()
    m.tendon_stiffness[m.tendon("sea").id] = 0.5  # soft, but a spring: not taken over yet
    assert SeaPlant.from_model(m, 0.001, prefix="").K == 0.5


def test_from_model_reads_damping_gear_and_range_and_binds_the_hips_and_rotor():
    m = sea_bench(motor_damping_nms=0.02)
    act = m.actuator("motor").id
    m.actuator_gear[act, 0] = 3.5
    m.actuator_ctrlrange[act] = (-5.0, 8.0)
    m.tendon_damping[m.tendon("sea").id] = 0.7
    p = SeaPlant.from_model(m, 0.0005, prefix="")
    assert (p.c, p.gear, p.imax, p.b, p.h, p.K) == (0.02, 3.5, 8.0, 0.7, 0.0005, K)
    assert p.model is m
    m.actuator_ctrlrange[act] = (-9.0, 3.0)
    assert SeaPlant.from_model(m, 0.001, prefix="").imax == 9.0
    m.actuator_ctrllimited[act] = 0
    assert SeaPlant.from_model(m, 0.001, prefix="").imax == math.inf
    # the bound addresses: the hips' mean angle and velocity, the rotor's state
    d = mujoco.MjData(m)
    for name, q, v in (("hip_l", -0.4, 0.3), ("hip_r", -0.6, 0.9), ("motor", 0.25, -1.5)):
        jn = m.joint(name)
        d.qpos[jn.qposadr[0]] = q
        d.qvel[jn.dofadr[0]] = v
    assert p.hips(d) == pytest.approx((-0.5, 0.6), abs=1e-15)
    p.reset_from(d)
    assert (p.q, p.w) == (0.25, -1.5)
    assert type(p.hips(d)[0]) is float and type(p.q) is float


def test_from_model_refuses_what_the_plant_does_not_model_in_one_line():
    m = sea_bench(motor_friction_nm=0.1)
    assert msg_of(InvalidInputError, SeaPlant.from_model, m, 0.001, prefix="") == (
        "joint motor has frictionloss or tendon sea a spring length: the plant models "
        "neither; set both to 0"
    )
    m = sea_bench()
    m.tendon_lengthspring[m.tendon("sea").id] = (0.1, 0.1)
    assert msg_of(InvalidInputError, SeaPlant.from_model, m, 0.001, prefix="") == (
        "joint motor has frictionloss or tendon sea a spring length: the plant models "
        "neither; set both to 0"
    )
    m = sea_bench()
    m.tendon_stiffness[m.tendon("sea").id] = -5.0
    assert msg_of(InvalidInputError, SeaPlant.from_model, m, 0.001, prefix="") == (
        "tendon sea has stiffness -5: the model's SEA was taken over already; build the plant "
        "from a fresh copy of the model"
    )


def test_from_model_defaults_to_the_exo_prefix_and_take_over_zeroes_only_the_spring():
    """The trial's model names the exoskeleton ``exo/...`` (the default prefix)."""
    parent = mujoco.MjSpec()
    parent.attach(
        exo_spec(Subject(1.76, 72.0, id="mean")), prefix="exo/", frame=parent.worldbody.add_frame()
    )
    other = parent.add_tendon(name="other", stiffness=[40.0], damping=[0.3])
    other.wrap_joint("exo/hip_l", 1.0)  # another spring in the model: take_over leaves it
    m = parent.compile()
    p = SeaPlant.from_model(m, 0.001)
    assert p.K == K and p.b == B and p.imax == MAX_CURRENT_A
    assert p.gear == pytest.approx(GEAR, rel=1e-12)
    ten = m.tendon("exo/sea").id
    arm = float(m.dof_armature[m.joint("exo/motor").dofadr[0]])
    p.take_over()
    assert (m.tendon_stiffness[ten], m.tendon_damping[ten]) == (0.0, 0.0)
    o = m.tendon("other").id
    assert (m.tendon_stiffness[o], m.tendon_damping[o]) == (40.0, 0.3)
    assert float(m.dof_armature[m.joint("exo/motor").dofadr[0]]) == arm  # (the dof stays)
    assert msg_of(InvalidInputError, SeaPlant.from_model, m, 0.001) == (
        "tendon exo/sea has stiffness 0: the model's SEA was taken over already; build the "
        "plant from a fresh copy of the model"
    )


# ------------------------------------------------------------------ rates


def test_multirate_sets_the_sub_steps_from_the_sea_rate_and_the_step():
    r = Rates.multirate(0.002, sea_hz=2000.0)
    assert (r.physics_hz, r.sea_hz, r.sea_substeps) == (500.0, 2000.0, 4)
    assert (r.ticks("sea_hz"), r.ticks("imu_hz"), r.ticks("mid_hz")) == (1, 20, 20)
    assert r.ticks("perception_hz") == 200
    r = Rates.multirate(0.004, imu_hz=50.0, mid_hz=50.0)
    assert (r.physics_hz, r.sea_hz, r.sea_substeps, r.imu_hz) == (250.0, 1000.0, 4, 50.0)
    assert r.ticks("imu_hz") == 20 and r.every("imu_hz") == 5
    # faster physics: no sub-steps, the SEA loop divides the physics rate
    r = Rates.multirate(0.0005)
    assert (r.physics_hz, r.sea_substeps) == (2000.0, 1)
    ticks = (r.ticks("sea_hz"), r.ticks("imu_hz"))
    assert ticks == (r.every("sea_hz"), r.every("imu_hz")) == (2, 20)


@pytest.mark.parametrize("dt", [0, -0.002, math.nan, math.inf, "0.002", None])
def test_multirate_refuses_a_bad_step_as_for_timestep_does(dt):
    assert msg_of(RateError, Rates.multirate, dt) == (
        f"physics timestep {dt!r} s is not a positive number; set model.opt.timestep > 0"
    )


def test_multirate_names_the_sea_rate_that_does_not_fit_the_step():
    # 2.5 ms: 2.5 SEA ticks per step round to 2; 1000 Hz is not 2 x 400 Hz
    assert msg_of(RateError, Rates.multirate, 0.0025, imu_hz=50.0, mid_hz=50.0) == (
        "sea_hz=1000 Hz is not sea_substeps=2 x physics_hz=400 Hz; "
        "set sea_hz=800 or change the physics timestep"
    )


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        (dict(sea_hz=1500.0), "set sea_substeps=3"),
        (dict(sea_hz=1000.0, sea_substeps=3), "set sea_substeps=2"),
        (dict(sea_hz=1250.0), "set sea_hz=1000 or change the physics timestep"),
        (dict(sea_hz=500.0), "set sea_hz=1000 or change the physics timestep"),
        (dict(sea_hz=1000.0 * (1 + 3e-6)), "set sea_hz=1000 or change the physics timestep"),
    ],
)
def test_a_sea_rate_that_is_not_substeps_times_physics_names_the_fix(kw, message):
    kw = {"physics_hz": 500.0, "sea_substeps": 2, **kw}
    r = Rates(**kw)
    n, sea = kw["sea_substeps"], kw["sea_hz"]
    assert msg_of(RateError, r.validate) == (
        f"sea_hz={sea:g} Hz is not sea_substeps={n} x physics_hz=500 Hz; {message}"
    )


def test_the_sub_step_hint_tolerates_rounding_relative_to_the_ratio():
    """The hint "set sea_substeps=N" is given when the SEA rate is N physics rates within a
    relative 1e-6 of N (the tolerance scales with the ratio, as the match's does): 2000.0015
    Hz on 1 kHz physics is 2 x 1.00000075, within it; 2000.003 Hz (1.5e-6) is not."""
    r = Rates(physics_hz=1000.0, sea_hz=2000.0015, sea_substeps=3)
    assert msg_of(RateError, r.validate) == (
        "sea_hz=2000 Hz is not sea_substeps=3 x physics_hz=1000 Hz; set sea_substeps=2"
    )
    r = Rates(physics_hz=1000.0, sea_hz=2000.003, sea_substeps=3)
    assert msg_of(RateError, r.validate).endswith("set sea_hz=3000 or change the physics timestep")
    # without sub-steps: the offer of sub-steps follows the same tolerance
    r = Rates(physics_hz=1000.0, sea_hz=2000.0015)
    assert msg_of(RateError, r.validate).endswith(", or sub-step the SEA loop (sea_substeps=2)")
    r = Rates(physics_hz=1000.0, sea_hz=2000.003)
    assert msg_of(RateError, r.validate).endswith("or change the physics timestep")


def test_the_sub_step_match_tolerates_rounding():
    r = Rates(physics_hz=500.0, sea_hz=1000.0 * (1 + 5e-7), sea_substeps=2).validate()
    assert r.sea_substeps == 2
    r = Rates(physics_hz=500.0, sea_hz=2000.0 * (1 - 5e-7), sea_substeps=4).validate()
    assert r.sea_substeps == 4


@pytest.mark.parametrize("n", [0, -2, 1.5, 2.0, True, "2", None])
def test_sea_substeps_must_be_a_whole_number_of_at_least_one(n):
    assert msg_of(RateError, Rates(physics_hz=500.0, sea_substeps=n).validate) == (
        f"sea_substeps={n!r} must be a whole number >= 1 (SEA ticks per physics step)"
    )


def test_sub_stepped_the_slow_loops_must_still_divide_the_physics_rate():
    assert msg_of(RateError, Rates.multirate, 0.003) == (
        "imu_hz=100 Hz is not an integer divisor of physics_hz=333.333 Hz; pick one of "
        f"{_divisors(333)} Hz or change the physics timestep"
    )
    r = Rates(physics_hz=500.0, sea_hz=1000.0, perception_hz=3.0, sea_substeps=2)
    assert msg_of(RateError, r.validate).startswith(
        "perception_hz=3 Hz is not an integer divisor of physics_hz=500 Hz; pick one of "
    )
    # the SEA loop itself is checked by the sub-step rule, not as a divisor
    assert Rates(physics_hz=500.0, sea_hz=1000.0, sea_substeps=2).validate().sea_substeps == 2
    # sub-stepped, the SEA loop still needs 1 kHz
    r = Rates(physics_hz=250.0, sea_hz=500.0, imu_hz=50.0, mid_hz=50.0, sea_substeps=2)
    assert msg_of(RateError, r.validate).startswith(
        "sea_hz=500 Hz is below the 1000 Hz the SEA loop needs; pick one of "
    )


def _divisors(n: int) -> str:
    """Independent: the first 8 integer divisors of ``n``, largest first."""
    return ", ".join(f"{d}" for d in [d for d in range(n, 0, -1) if n % d == 0][:8])


@pytest.mark.parametrize(
    ("physics_hz", "kw", "sub"),
    [
        (500.0, dict(sea_hz=1000.0), ", or sub-step the SEA loop (sea_substeps=2)"),
        (
            250.0,
            dict(sea_hz=1000.0, imu_hz=50.0, mid_hz=50.0),
            ", or sub-step the SEA loop (sea_substeps=4)",
        ),
        (500.0, dict(sea_hz=1250.0), ""),  # 2.5 SEA ticks a step: nothing to offer
        (1000.0, dict(sea_hz=1500.0), ""),  # 1.5
    ],
)
def test_without_sub_steps_a_faster_sea_loop_is_offered_sub_steps_when_they_fit(
    physics_hz, kw, sub
):
    r = Rates(physics_hz=physics_hz, **kw)
    n = int(physics_hz)
    assert msg_of(RateError, r.validate) == (
        f"sea_hz={kw['sea_hz']:g} Hz is not an integer divisor of physics_hz={n} Hz; "
        f"pick one of {_divisors(n)} Hz or change the physics timestep{sub}"
    )


def test_only_the_sea_loop_is_offered_sub_steps():
    """An IMU twice as fast as the physics is not a sub-stepped loop."""
    r = Rates(physics_hz=500.0, sea_hz=500.0, imu_hz=1000.0, mid_hz=100.0)
    assert msg_of(RateError, r.validate) == (
        f"imu_hz=1000 Hz is not an integer divisor of physics_hz=500 Hz; pick one of "
        f"{_divisors(500)} Hz or change the physics timestep"
    )


def test_as_dict_leaves_out_the_count_and_checks_the_raw_values():
    r = Rates(physics_hz=1000, sea_hz=1000, imu_hz=100, mid_hz=100, perception_hz=10)
    d = r.as_dict()
    assert d == {
        "physics_hz": 1000.0,
        "sea_hz": 1000.0,
        "imu_hz": 100.0,
        "mid_hz": 100.0,
        "perception_hz": 10.0,
    }
    assert all(type(v) is float for v in d.values())
    raw = r.as_dict(checked=False)
    assert raw == d and all(type(v) is int for v in raw.values())
    # validate checks the values as given: a numeric string is not a rate
    assert msg_of(RateError, Rates(imu_hz="100").validate) == (
        "rate imu_hz='100' must be a positive number of Hz"
    )


# ------------------------------------------------------------------ step_substeps


def _bench(ablations=(), hip_v=(0.3, 0.5)):
    m = sea_bench(timestep=0.002, hip_kp=2000.0, hip_kv=40.0)
    m.opt.gravity[:] = (0.0, 0.0, -9.81)
    d = mujoco.MjData(m)
    for name in ("hip_l", "hip_r", "motor"):
        d.qpos[m.joint(name).qposadr[0]] = -1.2
    for name, v in zip(("hip_l", "hip_r"), hip_v, strict=True):
        d.qvel[m.joint(name).dofadr[0]] = v
    d.qvel[m.joint("motor").dofadr[0]] = 0.4
    d.ctrl[[m.actuator(f"hip_servo_{s}").id for s in ("l", "r")]] = -1.2
    mujoco.mj_forward(m, d)
    ctl = ExoController(physics_dt=0.002, rates=Rates.multirate(0.002), seed=0, ablations=ablations)
    plant = SeaPlant.from_model(m, ctl.sea.dt, prefix="")
    plant.take_over()
    plant.reset_from(d)
    return m, d, ctl, plant


FIRST = (
    "theta",
    "thd",
    "thdd",
    "tau_cmd",
    "k_pyl",
    "tau_adj",
    "tau_spring",
    "motor_current",
    "dob_estimate",
    "tau_ref",
    "scale",
)


def _replay(m, d, ctl, plant, steps, *, keep_first=False, gain=None, no_enc=False):
    """Run ``steps`` physics steps through ``step_substeps``, recording every SEA tick's
    arguments and the controller's drive after it; check each step against an independent
    replay of the plant (a copy of its state, driven with the recorded drives)."""
    calls = []
    orig = ctl._step

    def rec(*args):
        out = orig(*args)
        calls.append(
            dict(
                args=args,
                out=out,
                act=ctl._plant_i * ctl.motor_gain,
                passive=ctl._passive_nm,
                first=tuple(getattr(ctl, k) for k in FIRST),
            )
        )
        return out

    ctl._step = rec
    if no_enc:
        ctl.bind(m)
        ctl._enc = None  # (a model without the redundant encoders)
    g = int(m.sensor_adr[m.sensor("imu_gyro").id])
    a = int(m.sensor_adr[m.sensor("imu_accel").id])
    am, al, ar = (m.actuator(n).id for n in ("motor", "ideal_hip_l", "ideal_hip_r"))
    mdof = int(m.joint("motor").dofadr[0])
    hq = [m.joint(n).qposadr[0] for n in ("hip_l", "hip_r")]
    hv = [m.joint(n).dofadr[0] for n in ("hip_l", "hip_r")]
    h = 0.001
    tick = 0
    for step in range(steps):
        if gain is not None:
            ctl.motor_gain = gain
        qh = 0.5 * (d.qpos[hq[0]] + d.qpos[hq[1]])
        vh = 0.5 * (d.qvel[hv[0]] + d.qvel[hv[1]])
        mirror = SeaPlant(
            plant.J,
            plant.K,
            plant.b,
            h,
            rotor_damping_nms_rad=plant.c,
            gear_nm_a=plant.gear,
            max_current_a=plant.imax,
        )
        mirror.q, mirror.w = plant.q, plant.w
        mirror.begin(qh, vh)
        gyro, accel = d.sensordata[g : g + 3].tolist(), d.sensordata[a : a + 3].tolist()
        t0 = d.time
        d.ctrl[am] = 3.0
        d.qfrc_applied[mdof] = 7.0
        n0 = len(calls)
        if keep_first:
            out = ctl.step_substeps(m, d, plant, keep_first=True)
        else:  # (the default)
            out = ctl.step_substeps(m, d, plant)
        new = calls[n0:]
        assert len(new) == 2, step
        held = 0.0
        for j, c in enumerate(new):
            t, gy, ac, defl, vel, s1, s2, qm, ql = c["args"]
            assert t == t0 + j * h
            if tick % 10 == 0:
                assert (list(gy), list(ac)) == (gyro, accel), (step, j)
            else:
                assert tuple(gy) == tuple(ac) == (0.0, 0.0, 0.0), (step, j)
            ql_want = qh + vh * (j * h)
            assert defl == pytest.approx(mirror.q - ql_want, abs=1e-14)
            assert vel == pytest.approx(mirror.w, abs=1e-12)
            assert (s1, s2) == (None, None)
            if no_enc:
                assert (qm, ql) == (None, None)
            else:
                assert qm == pytest.approx(mirror.q, abs=1e-14)
                assert ql == pytest.approx(ql_want, abs=1e-14)
            if ctl._ideal:
                held += c["act"]
                mirror.substep(0.0, 0.0)
            else:
                mirror.substep(c["act"], c["passive"])
            tick += 1
        assert out == new[-1]["out"]
        assert plant.q == pytest.approx(mirror.q, abs=1e-13)
        assert plant.w == pytest.approx(mirror.w, abs=1e-11)
        tau = mirror.mean_torque() + held / 2
        assert d.ctrl[al] == pytest.approx(0.5 * tau, rel=1e-12, abs=1e-12)
        assert d.ctrl[ar] == d.ctrl[al]
        assert (d.ctrl[am], d.qfrc_applied[mdof]) == (0.0, 0.0)
        if keep_first:
            assert ctl.first_tick == new[0]["first"]
            assert ctl.first_tick != new[1]["first"]
        else:
            assert ctl.first_tick is None
        mujoco.mj_step(m, d)
    return calls


def test_step_substeps_ticks_the_cascade_on_the_plant_and_drives_the_hips_with_its_impulse():
    m, d, ctl, plant = _bench()
    ctl.override_tau_adj(12.0)
    calls = _replay(m, d, ctl, plant, 12, keep_first=True)
    # it did drive the rotor: currents flowed and the hips got a spring torque
    assert max(abs(c["act"]) for c in calls) > 0.5
    assert abs(d.ctrl[m.actuator("ideal_hip_l").id]) > 0.05


def test_step_substeps_scales_the_current_by_the_motor_gain_without_encoders():
    m, d, ctl, plant = _bench()
    ctl.override_tau_adj(12.0)
    calls = _replay(m, d, ctl, plant, 6, gain=0.6, no_enc=True)
    assert any(c["act"] != 0.0 for c in calls)


def test_step_substeps_with_the_sea_ablation_adds_the_ideal_torque_and_frees_the_rotor():
    m, d, ctl, plant = _bench(ablations=("sea",))
    ctl.override_tau_adj(10.0)
    calls = _replay(m, d, ctl, plant, 6)
    assert max(abs(c["act"]) for c in calls) > 1.0  # the ideal torque (Nm)
