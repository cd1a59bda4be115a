"""The actuator's non-idealities (controllers/sea.py: MotorParams, MotorModel): friction, cogging,
encoder quantisation, current noise; the ideal case unchanged exactly; the DOB rejects them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from exolift.controllers.sea import (
    FRICTION_ZERO_SPEED_RAD_S,
    NON_IDEAL_FIELDS,
    MotorModel,
    MotorParams,
    SeaController,
    quantise,
)
from exolift.controllers.testbench import SeaRig, half_sine, lifting_hip_angle, sea_bench
from exolift.errors import ExoliftError

CLASS = MotorParams.class_values()
N = CLASS.gear_ratio


def test_defaults_are_the_class_values_and_ideal_switches_them_off():
    assert MotorParams() == CLASS and not CLASS.is_ideal
    assert MotorParams.ideal().is_ideal
    # the loop alone (the bench's design figures) drives the ideal actuator unless given one;
    # the device's cascade gives it the class values
    from exolift.controllers.cascade import ExoController

    assert SeaController(dt_s=0.001).motor.ideal
    assert ExoController(physics_dt=0.001).sea.motor.p == CLASS
    assert all(getattr(CLASS, k) > 0 for k in NON_IDEAL_FIELDS if k != "backlash_rad")
    assert CLASS.backlash_rad == 0.0
    with pytest.raises(ExoliftError, match="backlash"):
        MotorParams(backlash_rad=0.01)
    with pytest.raises(ExoliftError, match="coulomb_friction_nm"):
        MotorParams(coulomb_friction_nm=-1.0)


@pytest.mark.parametrize("omega", [0.3, 1.0, 4.0, -0.3, -2.5])
def test_friction_opposes_motion_with_the_reflected_magnitude(omega):
    p = MotorParams.ideal(
        coulomb_friction_nm=0.01, viscous_friction_nms_rad=2e-5, gear_coulomb_friction_nm=0.2
    )
    m = MotorModel(p)
    tau = m.friction_torque(omega)
    # closed form at the output: Tc_out = N Tc_m + Tc_gear, b_out = N^2 b_m
    expected = -(N * 0.01 + 0.2) * math.copysign(1.0, omega) - N**2 * 2e-5 * omega
    assert tau == pytest.approx(expected, rel=1e-12)
    assert tau * omega < 0
    # through the actuator: the plant gets the commanded current plus friction / (Kt N)
    assert m.apply(2.0, omega) == pytest.approx(2.0 + expected / (0.1 * N), rel=1e-12)
    # below the zero-speed band the Coulomb part is linear (no chatter), zero at rest
    assert m.friction_torque(0.0) == 0.0
    small = 0.5 * FRICTION_ZERO_SPEED_RAD_S
    assert m.friction_torque(small) == pytest.approx(
        -(N * 0.01 + 0.2) * 0.5 - N**2 * 2e-5 * small, rel=1e-12
    )


def test_gear_load_friction_gives_the_gearheads_efficiency_at_the_rated_torque():
    from exolift.sim.exo import GEAR_EFFICIENCY, NOMINAL_ASSIST_TORQUE_NM

    p = MotorParams.ideal(
        gear_coulomb_friction_nm=CLASS.gear_coulomb_friction_nm,
        gear_load_friction=CLASS.gear_load_friction,
    )
    m = MotorModel(p)
    tau_r = NOMINAL_ASSIST_TORQUE_NM
    loss = -m.friction_torque(2.0, tau_r)  # driving at 2 rad/s: the loss opposes the motion
    # the gear delivers tau_r of tau_r + loss: the catalogue's maximum efficiency
    assert tau_r / (tau_r + loss) == pytest.approx(GEAR_EFFICIENCY, rel=1e-12)
    # Coulomb with a load-proportional part, the same whatever the load's sign, at rest 0
    assert m.friction_torque(-2.0, -tau_r) == pytest.approx(loss, rel=1e-12)
    assert m.friction_torque(2.0, 0.0) == pytest.approx(-CLASS.gear_coulomb_friction_nm)
    assert m.friction_torque(0.0, tau_r) == 0.0
    # where the friction is large the linear band widens so the slope stays stable at 1 kHz
    from exolift.controllers.sea import FRICTION_MAX_SLOPE_FRACTION
    from exolift.sim.exo import ROTOR_INERTIA_KG_M2

    slope = -m.friction_torque(1e-4, tau_r) / 1e-4
    j_out = ROTOR_INERTIA_KG_M2 * N**2
    assert slope == pytest.approx(FRICTION_MAX_SLOPE_FRACTION * j_out / 0.001, rel=1e-9)
    with pytest.raises(ExoliftError, match="gear_load_friction"):
        MotorParams(gear_load_friction=1.0)


def test_cogging_is_periodic_with_its_set_amplitude():
    m = MotorModel(MotorParams.ideal(cogging_nm=0.004, cogging_periods_per_rev=84))
    period = 2 * math.pi / (84 * N)  # at the gear output
    x = np.linspace(0.0, 3 * period, 3001)
    tau = np.array([m.cogging_torque(a) for a in x])
    assert tau.max() == pytest.approx(N * 0.004, rel=1e-4)
    assert tau.min() == pytest.approx(-N * 0.004, rel=1e-4)
    for a in (0.0123, 0.5, 1.7):
        assert m.cogging_torque(a + period) == pytest.approx(m.cogging_torque(a), abs=1e-12)
        assert m.cogging_torque(a + 0.5 * period) == pytest.approx(-m.cogging_torque(a), abs=1e-12)
    # mean over a tick: a whole period averages out, a short step is the instantaneous value
    assert m.cogging_torque(0.3, period) == pytest.approx(0.0, abs=1e-12)
    assert m.cogging_torque(0.3, 1e-9) == pytest.approx(m.cogging_torque(0.3), abs=1e-6)
    assert MotorModel(MotorParams.ideal()).cogging_torque(0.3) == 0.0


@pytest.mark.parametrize("counts", [4096, 16384, 1000])
def test_quantisation_step_is_two_pi_over_counts(counts):
    step = 2 * math.pi / counts
    k = 300.0
    m = MotorModel(MotorParams.ideal(sea_encoder_counts=counts))
    assert m.defl_step == step
    xs = np.linspace(-0.05, 0.05, 20001)
    levels = np.unique([m.sense_spring_torque(k * x, k) / k for x in xs])
    assert np.diff(levels) == pytest.approx(step, rel=1e-9)
    assert max(abs(m.sense_spring_torque(k * x, k) / k - x) for x in xs) <= 0.5 * step + 1e-15
    assert quantise(0.7 * step, step) == step and quantise(0.3 * step, step) == 0.0
    # the motor encoder: counts per rotor revolution, N times finer at the output; its speed is
    # counts differenced per tick
    mm = MotorModel(MotorParams.ideal(motor_encoder_counts=counts))
    assert mm.motor_step_out == pytest.approx(step / N, rel=1e-12)
    dt = 0.001
    speeds = {
        round(mm.advance(0.0, dt, angle_out=a * mm.motor_step_out * 0.37), 9) for a in range(50)
    }
    assert all(
        abs(w / (mm.motor_step_out / dt) - round(w / (mm.motor_step_out / dt))) < 1e-6
        for w in speeds
    )


def test_current_noise_is_seeded_and_has_its_sigma():
    p = MotorParams.ideal(current_noise_a=0.02)
    runs = []
    for seed in (3, 3, 4):
        m = MotorModel(p, rng=seed)
        runs.append(np.array([m.apply(1.0, 0.0) for _ in range(20000)]))
    assert np.array_equal(runs[0], runs[1]) and not np.array_equal(runs[0], runs[2])
    assert runs[0][0] == 1.0  # the current loop follows the previous tick's measurement
    assert np.std(runs[0] - 1.0) == pytest.approx(0.02, rel=0.03)
    m = MotorModel(p, rng=3)
    a = [m.apply(1.0, 0.0) for _ in range(10)]
    m.reset()
    assert [m.apply(1.0, 0.0) for _ in range(10)] == a  # a reset restarts the stream


def _trace(c):
    c.reset()
    out = []
    for k in range(3000):
        ref = 0.02 * (k % 1500) - (0.5 if k % 700 < 20 else 0.0)
        ref = ref * 2.0 if 2000 <= k < 2200 else ref  # up to 60 Nm: the current limit
        tau_s = 0.9 * ref + 0.001 * ((k * 37) % 101 - 50)
        omega = ((k * 13) % 211 - 105) / 15.0  # up to 7 rad/s: the speed and power limits
        i = c.step(ref, tau_s, omega)
        out.append((i, c.w_hat, c.flags))
    return out


@pytest.mark.parametrize(
    "dob, sums",
    [
        # recorded with controllers/sea.py before the non-idealities were added
        (
            True,
            (23400.59377649467, -41512.18251048027, 5456, 5.050505050505051, -5.655189190124155),
        ),
        (False, (20547.45464630528, 0.0, 4312, 5.050505050505051, 0.0)),
    ],
)
def test_zero_settings_reproduce_the_ideal_model_exactly(dob, sums):
    for motor in (None, MotorParams.ideal(), CLASS.without(*NON_IDEAL_FIELDS)):
        o = _trace(SeaController(dt_s=0.001, dob=dob, motor=motor))
        got = (
            sum(x[0] for x in o),
            sum(x[1] for x in o),
            sum(x[2] for x in o),
            o[1234][0],
            o[2999][1],
        )
        assert got == sums  # bitwise
    c = SeaController(dt_s=0.001, dob=dob, motor=MotorParams.ideal())
    c.step(3.0, 1.0, 0.5)
    assert c.applied == c.current


def test_each_non_ideality_changes_the_loop():
    base = _trace(SeaController(dt_s=0.001, motor=MotorParams.ideal()))
    for name in NON_IDEAL_FIELDS:
        if name == "backlash_rad":
            continue
        on = MotorParams.ideal(**{name: getattr(CLASS, name)})
        assert _trace(SeaController(dt_s=0.001, motor=on)) != base, name


@pytest.fixture(scope="module")
def rig_friction():
    return SeaRig(sea_bench(motor_friction_nm=1.5, motor_damping_nms=0.5))


def _lift_rmse(rig, dob, motor):
    c = SeaController(dt_s=0.001, dob=dob, motor=motor)
    rig.reset(lifting_hip_angle(0.0))
    c.reset()
    out = rig.run(c, half_sine, duration_s=2.0, hip=lifting_hip_angle)
    assert np.isfinite(out).all() and np.abs(out[:, 3]).max() <= 12.0
    return float(np.sqrt(np.mean((out[:, 1] - out[:, 2]) ** 2)))


def test_dob_reduces_lifting_tracking_rmse_clearly_with_the_non_idealities(rig_friction):
    # measured: 0.160 Nm with the DOB, 0.241 Nm without (ratio 0.66)
    rmse_dob = _lift_rmse(rig_friction, True, CLASS)
    rmse_pid = _lift_rmse(rig_friction, False, CLASS)
    assert rmse_dob < 0.75 * rmse_pid
    assert rmse_dob < 0.2


def test_dob_rejects_a_step_disturbance_with_the_non_idealities():
    rig = SeaRig(sea_bench())
    res = {}
    for dob in (False, True):
        c = SeaController(dt_s=0.001, dob=dob, motor=CLASS)
        rig.reset()
        c.reset()
        out = rig.run(
            c, lambda t: 10.0, duration_s=0.6, disturbance=lambda t: 3.0 if t >= 0.2 else 0.0
        )
        m = out[:, 0] >= 0.2
        res[dob] = float(np.sqrt(np.mean((out[m, 1] - out[m, 2]) ** 2)))
    # measured: 0.080 Nm with the DOB, 0.319 Nm without
    assert res[True] < 0.35 * res[False]


def test_the_motor_model_survives_absurd_speeds_without_raising():
    """Speeds near the float limit (a broken encoder) overflow the integrated rotor angle: the
    encoder then reports no speed (NaN, which the cascade's sensor checks refuse) and cogging
    adds no ripple, instead of raising in floor() or cos()."""
    import math

    from exolift.controllers.cascade import ExoController

    c = ExoController(physics_dt=0.001, log=False)
    for v in [5.9e307] * 30 + [1.0] * 5 + [float("inf")] * 3 + [-1e308] * 30:
        out = c.step(
            0.001 * c._tick,
            {
                "imu_gyro": [0, 0, 0],
                "imu_accel": [0, 0, 9.81],
                "sea_deflection": 0.01,
                "motor_velocity": v,
            },
        )
        assert math.isfinite(out) and abs(out) <= c.sea.motor.imax
    m = c.sea.motor
    assert m.cogging_torque(float("inf"), 1.0) == 0.0
    assert math.isnan(m.advance(0.0, 0.001, float("inf")))
