"""The exoskeleton: D-SEA closed forms, couplings, sensors, cameras and mass."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from exolift.sim.anthropometry import Subject
from exolift.sim.exo import ExoConfig, exo_spec
from exolift.sim.scene import SceneConfig, build_model

K = 300.0  # Nm/rad, the default D-SEA stiffness


def _bench_exo(subject: Subject, *, hold: tuple[str, ...], config: ExoConfig | None = None):
    """The exoskeleton alone on a test bench: belt fixed to the world, no gravity, and the named
    joints held at zero by joint equality constraints (their constraint forces are the torques
    needed to hold them)."""
    spec = exo_spec(subject, config)
    spec.delete(spec.joint("belt_free"))
    spec.option.gravity = [0.0, 0.0, 0.0]
    spec.option.timestep = 0.001
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    for name in hold:
        eq = spec.add_equality()
        eq.type = mujoco.mjtEq.mjEQ_JOINT
        eq.name = f"hold_{name}"
        eq.objtype = mujoco.mjtObj.mjOBJ_JOINT
        eq.name1 = name
        eq.solref = [0.005, 1.0]
    model = spec.compile()
    return model, mujoco.MjData(model)


def _hold_torque(model, data, name: str) -> float:
    """Generalised constraint force on joint ``name`` (Nm): its hold's torque when held."""
    return float(data.qfrc_constraint[model.joint(name).dofadr[0]])


@pytest.mark.parametrize("torque", [5.0, 15.0, -10.0, 30.0])
def test_held_motor_torque_gives_deflection_torque_over_stiffness(mean_subject, torque):
    model, data = _bench_exo(mean_subject, hold=("hip_l", "hip_r", "abduction_l", "abduction_r"))
    gear = model.actuator("motor").gear[0]
    data.ctrl[model.actuator("motor").id] = torque / gear
    for _ in range(3000):
        mujoco.mj_step(model, data)
    deflection = data.sensor("sea_deflection").data[0]
    assert deflection == pytest.approx(torque / K, rel=2e-3)
    # The spring pushes each hip with half the torque; the holds must balance it.
    hold_l = _hold_torque(model, data, "hip_l")
    hold_r = _hold_torque(model, data, "hip_r")
    assert hold_l == pytest.approx(-torque / 2, rel=5e-3)
    assert hold_r == pytest.approx(hold_l, rel=1e-6)
    # settled: the lightly damped spring-rotor mode has died down
    assert abs(data.qvel[model.joint("motor").dofadr[0]]) < 2e-3


def test_spring_torque_closed_form(mean_subject):
    model, data = _bench_exo(mean_subject, hold=())
    q = {"motor": 0.2, "hip_l": 0.3, "hip_r": -0.1}
    for name, value in q.items():
        data.qpos[model.joint(name).qposadr[0]] = value
    mujoco.mj_forward(model, data)
    deflection = q["motor"] - 0.5 * (q["hip_l"] + q["hip_r"])
    assert data.sensor("sea_deflection").data[0] == pytest.approx(deflection, abs=1e-12)
    spring = -K * deflection  # tendon force
    passive = data.qfrc_spring if hasattr(data, "qfrc_spring") else data.qfrc_passive
    assert passive[model.joint("motor").dofadr[0]] == pytest.approx(spring, rel=1e-9)
    for side in ("l", "r"):
        assert passive[model.joint(f"hip_{side}").dofadr[0]] == pytest.approx(
            -0.5 * spring, rel=1e-9
        )


def test_opposite_thigh_swing_meets_no_spring(mean_subject):
    model, data = _bench_exo(mean_subject, hold=("motor",))
    # Equal and opposite torques swing the thighs apart, as in walking.
    data.ctrl[model.actuator("ideal_hip_l").id] = 0.05
    data.ctrl[model.actuator("ideal_hip_r").id] = -0.05
    max_deflection = 0.0
    for _ in range(300):
        mujoco.mj_step(model, data)
        max_deflection = max(max_deflection, abs(data.sensor("sea_deflection").data[0]))
    swing = data.sensor("hip_angle_l").data[0] - data.sensor("hip_angle_r").data[0]
    assert abs(swing) > 0.15, "the thighs must have swung"
    assert abs(_hold_torque(model, data, "motor")) < 1e-3
    # The same torque in the same direction on both thighs does load the spring.
    model, data = _bench_exo(mean_subject, hold=("motor",))
    data.ctrl[model.actuator("ideal_hip_l").id] = 0.05
    data.ctrl[model.actuator("ideal_hip_r").id] = 0.05
    for _ in range(3000):
        mujoco.mj_step(model, data)
    same = data.sensor("sea_deflection").data[0]
    # closed form: the spring holds the summed hip torque, deflection = -(0.05 + 0.05) / K
    assert same == pytest.approx(-0.1 / K, rel=0.03)
    # opposite swing: deflection below 1 % of that (solver tolerance and the soft hold only)
    assert max_deflection < 0.01 * abs(same)


def test_motor_reflected_inertia_is_rotor_times_gear_squared(mean_subject):
    from exolift.sim.exo import GEAR_RATIO, MOTOR_TORQUE_CONSTANT_NM_A, ROTOR_INERTIA_KG_M2

    model, _ = _bench_exo(mean_subject, hold=())
    assert model.dof_armature[model.joint("motor").dofadr[0]] == pytest.approx(
        ROTOR_INERTIA_KG_M2 * GEAR_RATIO**2, rel=1e-3
    )
    assert model.actuator("motor").gear[0] == pytest.approx(MOTOR_TORQUE_CONSTANT_NM_A * GEAR_RATIO)
    # 30 Nm nominal assistance is reachable within the current limit
    from exolift.sim.exo import MAX_CURRENT_A, NOMINAL_ASSIST_TORQUE_NM

    assert model.actuator("motor").ctrlrange[1] == MAX_CURRENT_A
    assert MAX_CURRENT_A * model.actuator("motor").gear[0] > NOMINAL_ASSIST_TORQUE_NM


def test_exo_mass_is_documented(mean_subject):
    model, _ = build_model(mean_subject, SceneConfig(boxes=()))
    assert model.body_subtreemass[model.body("exo/belt").id] == pytest.approx(4.75, abs=1e-9)


def test_couplings_start_without_violation(mean_subject):
    model, _ = build_model(mean_subject, SceneConfig(boxes=()))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    for human, exo in [
        ("human/pelvis_belt", "exo/belt_anchor"),
        ("human/thorax_pad", "exo/chest_anchor"),
        ("human/thigh_l_cuff", "exo/cuff_anchor_l"),
        ("human/thigh_r_cuff", "exo/cuff_anchor_r"),
    ]:
        assert np.linalg.norm(data.site(human).xpos - data.site(exo).xpos) < 1e-8, human


@pytest.fixture(scope="module")
def worn_on_fixed_human(mean_subject):
    """The exoskeleton worn by a human held still (root welded, joints locked), settled 1.5 s."""
    _, spec = build_model(mean_subject, SceneConfig(boxes=()))
    spec.delete(spec.joint("human/root"))
    for j in list(spec.joints):
        if j.name.startswith("human/"):
            j.range = [-1e-3, 1e-3]
    model = spec.compile()
    data = mujoco.MjData(model)
    for _ in range(1500):
        mujoco.mj_step(model, data)
    return model, data


def test_interaction_forces_carry_the_device_weight(worn_on_fixed_human):
    """The couplings are the only constraints on the device's free root (it touches nothing): in
    equilibrium their forces add up to its weight."""
    model, data = worn_on_fixed_human
    belt_dof = model.joint("exo/belt_free").dofadr[0]
    weight = model.body_subtreemass[model.body("exo/belt").id] * 9.81
    assert data.qfrc_constraint[belt_dof + 2] == pytest.approx(weight, rel=0.02)
    assert np.abs(data.qvel[belt_dof : belt_dof + 3]).max() < 1e-3
    # the belt weld carries most of it, and no coupling is violated by more than a few mm
    for human, exo in [
        ("human/pelvis_belt", "exo/belt_anchor"),
        ("human/thorax_pad", "exo/chest_anchor"),
    ]:
        assert np.linalg.norm(data.site(human).xpos - data.site(exo).xpos) < 5e-3


def test_misalignment_moves_the_hip_axis_only(mean_subject):
    offset = (0.03, -0.02)
    model, _ = build_model(
        mean_subject, SceneConfig(boxes=(), exo_config=ExoConfig(misalignment_m=offset))
    )
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    axis = data.xanchor[model.joint("exo/hip_l").id]
    hip = data.xpos[model.body("human/thigh_l").id]
    assert axis[0] - hip[0] == pytest.approx(offset[0], abs=1e-9)
    assert axis[2] - hip[2] == pytest.approx(offset[1], abs=1e-9)
    assert (
        np.linalg.norm(data.site("human/thigh_l_cuff").xpos - data.site("exo/cuff_anchor_l").xpos)
        < 1e-9
    )
    with pytest.raises(ValueError, match="misalignment"):
        ExoConfig(misalignment_m=(0.2, 0.0))


def test_imu_and_cameras(worn_on_fixed_human):
    model, data = worn_on_fixed_human
    # Held still, the accelerometer reads g (up) and the gyro nothing.
    acc = data.sensor("exo/imu_accel").data
    assert np.linalg.norm(acc) == pytest.approx(9.81, rel=2e-3)
    assert acc[2] > 9.7
    np.testing.assert_allclose(data.sensor("exo/imu_gyro").data, 0.0, atol=1e-3)
    tof = model.camera("exo/hip_tof")
    rgb = model.camera("exo/hip_rgb")
    assert tuple(model.cam_resolution[tof.id]) == (240, 180)
    assert rgb.fovy[0] == pytest.approx(41.0) and tof.fovy[0] == pytest.approx(45.6)
    # The cameras sit at the right hip and look forward and down.
    pos = data.cam_xpos[tof.id]
    assert pos[1] < -0.15 and 0.7 < pos[2] < 1.1
    view = -data.cam_xmat[tof.id].reshape(3, 3)[:, 2]
    assert view[0] > 0.9 and view[2] < -0.2
