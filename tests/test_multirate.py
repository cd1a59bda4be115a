"""The multi-rate SEA (issue 15, item 2): physics at 2 ms, the rotor and spring integrated by
an exact 1-DOF plant (controllers/plant.py) and the cascade sub-stepped at 1 kHz.

* the plant against closed forms (free oscillation at sqrt(K/J), energy, the damped step
  response with the hips moving, the spring's impulse) and as the limit of MuJoCo's own rotor and
  tendon (the difference shrinks with MuJoCo's step, first order: it is MuJoCo's integration
  error, not a model mismatch);
* the rate and spec checks (2 ms allowed, 3 ms and bad combinations refused in one line);
* the cascade on the SEA bench at 1 ms (MuJoCo's rotor) and 2 ms (the plant), nominal and with
  a loop overrun (Safe Stop 1) and a motor derate: the same tracking and the same fault episodes;
* (slow) the golden trial's spec at 1 ms and 2 ms multi-rate: delivered torque, SEA tracking,
  L5/S1 moment and EMG means within the tolerances stated at the test.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from exolift.controllers.cascade import ExoController
from exolift.controllers.faults import FaultInjector, FaultSpec
from exolift.controllers.plant import SeaPlant
from exolift.controllers.rates import RateError, Rates
from exolift.controllers.testbench import half_sine, lifting_hip_angle, sea_bench
from exolift.errors import ExoliftError, InvalidInputError
from exolift.experiments.trial.spec import TrialInputError, TrialSpec
from exolift.sim.exo import (
    GEAR_RATIO,
    MAX_CURRENT_A,
    MOTOR_TORQUE_CONSTANT_NM_A,
    ROTOR_INERTIA_KG_M2,
    ExoConfig,
)

J_REFLECTED = ROTOR_INERTIA_KG_M2 * GEAR_RATIO**2  # 0.0518 kg m^2 at the output
K = ExoConfig().sea_stiffness_nm_rad
B = ExoConfig().sea_damping_nms_rad


# ------------------------------------------------------------------ the plant: closed forms


def test_free_oscillation_is_at_sqrt_k_over_j_and_keeps_its_energy():
    """Undamped, hips held, no input: e(t) = e0 cos(w0 t), w0 = sqrt(K / J) (76.1 rad/s,
    12.1 Hz); 0.5 K e^2 + 0.5 J e'^2 constant; the spring's impulse over [0, T] is
    K e0 sin(w0 T) / w0. The exact discretisation has no step error (only rounding)."""
    p = SeaPlant(J_REFLECTED, K, 0.0, 0.001)
    w0 = math.sqrt(K / J_REFLECTED)
    assert p.natural_frequency_rad_s == pytest.approx(w0, rel=1e-15)
    assert w0 / (2 * math.pi) == pytest.approx(12.1, abs=0.05)  # docs/controllers.md
    e0 = 0.05
    p.q, p.w = e0, 0.0
    p.begin(0.0, 0.0)
    energy0 = 0.5 * K * e0**2
    n = 1234
    for _ in range(n):
        p.substep(0.0)
    t = n * 0.001
    assert p.q == pytest.approx(e0 * math.cos(w0 * t), abs=1e-12)
    assert p.w == pytest.approx(-e0 * w0 * math.sin(w0 * t), abs=1e-10)
    assert 0.5 * K * p.q**2 + 0.5 * J_REFLECTED * p.w**2 == pytest.approx(energy0, rel=1e-10)
    assert p.mean_torque() * t == pytest.approx(K * e0 * math.sin(w0 * t) / w0, abs=1e-10)


def test_damped_step_with_the_hips_moving_matches_the_closed_form():
    """A constant current and friction torque, the hips moving at a constant 0.7 rad/s, spring
    and rotor damping: ``J e'' + (b + c) e' + K e = u - c v``, u = Kt N i + tau_p. Underdamped
    solution e = e_ss + exp(-s t)(A cos(wd t) + B sin(wd t)); the rotor q = e + q_h0 + v t.
    A current beyond the actuator's range is clamped as MuJoCo clamps ctrl."""
    c, v, qh0, i, tp = 0.05, 0.7, -0.4, 20.0, -0.3
    gear = MOTOR_TORQUE_CONSTANT_NM_A * GEAR_RATIO
    p = SeaPlant(
        J_REFLECTED,
        K,
        B,
        0.001,
        rotor_damping_nms_rad=c,
        gear_nm_a=gear,
        max_current_a=MAX_CURRENT_A,
    )
    u = MAX_CURRENT_A * gear + tp - c * v  # (20 A clamped to 12 A)
    e0, ed0 = 0.01, 0.3  # initial deflection and its rate
    p.q, p.w = qh0 + e0, v + ed0
    p.begin(qh0, v)
    n = 300
    for _ in range(n):
        p.substep(i, tp)
    t = n * 0.001
    s = (B + c) / (2 * J_REFLECTED)
    wd = math.sqrt(K / J_REFLECTED - s**2)
    e_ss = u / K
    a_ = e0 - e_ss
    b_ = (ed0 + s * a_) / wd
    e = e_ss + math.exp(-s * t) * (a_ * math.cos(wd * t) + b_ * math.sin(wd * t))
    assert p.q == pytest.approx(e + qh0 + v * t, abs=1e-12)
    assert p.deflection() == pytest.approx(e, abs=1e-12)


def test_bad_plant_parameters_are_refused_in_one_line():
    for kw in (dict(inertia_kg_m2=0.0), dict(stiffness_nm_rad=-1.0), dict(dt_s=math.nan)):
        args = dict(inertia_kg_m2=J_REFLECTED, stiffness_nm_rad=K, damping_nms_rad=B, dt_s=1e-3)
        args.update(kw)
        with pytest.raises(InvalidInputError) as e:
            SeaPlant(**args)
        (key,) = kw
        assert key in str(e.value) and "\n" not in str(e.value)


# ------------------------------------------------------------------ the plant and MuJoCo


def test_the_plant_takes_sim_exo_constants_from_the_model_and_the_spring_out_of_it():
    """One source of truth: what sim/exo.py wrote into the MJCF (armature J N^2, the rotor
    body's 1e-5 kg m^2 about its axis from assets/exo/exo.xml, the tendon's K and b, the gear
    Kt N and the 12 A range); take_over leaves the spring to the plant only."""
    m = sea_bench()
    p = SeaPlant.from_model(m, 0.001, prefix="")
    assert p.J == pytest.approx(J_REFLECTED + 1e-5, rel=1e-12)
    assert (p.K, p.b, p.c) == (K, B, 0.0)
    assert p.gear == pytest.approx(MOTOR_TORQUE_CONSTANT_NM_A * GEAR_RATIO)
    assert p.imax == MAX_CURRENT_A
    p.take_over()
    ten = m.tendon("sea").id
    assert m.tendon_stiffness[ten] == 0.0 and m.tendon_damping[ten] == 0.0
    with pytest.raises(InvalidInputError, match="taken over"):
        SeaPlant.from_model(m, 0.001, prefix="")


def _mujoco_vs_plant(h: float, duration_s: float = 1.0) -> float:
    """Max |spring torque| difference between MuJoCo's rotor and tendon (step h) and the plant
    (sub-step h) under the same current and the same (recorded) hip motion."""
    m = sea_bench(timestep=h)
    d = mujoco.MjData(m)
    plant = SeaPlant.from_model(m, h, prefix="")
    am = m.actuator("motor").id
    hips = [m.actuator(f"hip_servo_{s}").id for s in ("l", "r")]
    for name in ("hip_l", "hip_r", "motor"):
        d.qpos[m.joint(name).qposadr[0]] = -1.2
    mujoco.mj_forward(m, d)
    ten = m.tendon("sea").id
    n = int(round(duration_s / h))
    rec = np.zeros((n, 4))
    for k in range(n):
        t = d.time
        d.ctrl[hips] = lifting_hip_angle(t - 0.2)
        d.ctrl[am] = 2.0 + 3.0 * math.sin(2 * math.pi * 3.0 * t)
        mujoco.mj_forward(m, d)
        qh, vh = plant.hips(d)
        rec[k] = (qh, vh, K * d.ten_length[ten] + B * d.ten_velocity[ten], d.ctrl[am])
        mujoco.mj_step(m, d)
    plant.q, plant.w = -1.2, 0.0
    err = 0.0
    for k in range(n):
        plant.begin(rec[k, 0], rec[k, 1])
        err = max(err, abs(plant.spring_torque() - rec[k, 2]))
        plant.substep(rec[k, 3])
    return err


def test_the_plant_is_the_limit_of_mujocos_rotor_and_spring():
    """Open loop (a 2 + 3 sin(6 pi t) A current, the hips lifting 1.2 rad on their servos), the
    difference between MuJoCo and the exact plant is MuJoCo's own first-order integration error
    of the lightly damped (zeta 0.04) rotor: it shrinks ~10x for a 10x smaller step (a wrong J,
    K, b or gear would leave a floor). Measured: 0.18 Nm at 1 ms, 0.017 Nm at 0.1 ms (over 1 s;
    a 30 Nm range)."""
    coarse, fine = _mujoco_vs_plant(1e-3), _mujoco_vs_plant(1e-4)
    assert coarse < 0.5
    assert fine < 0.05
    assert coarse / fine > 8.0  # first order: 10 expected


# ------------------------------------------------------------------ rates and spec


def test_rates_allow_the_sub_stepped_sea_loop_and_refuse_what_cannot_work():
    r = Rates.multirate(0.002)
    assert (r.physics_hz, r.sea_hz, r.sea_substeps) == (500.0, 1000.0, 2)
    # controller ticks between loop ticks: the IMU and the law every 10 SEA ticks (5 steps)
    assert (r.ticks("sea_hz"), r.ticks("imu_hz"), r.ticks("mid_hz")) == (1, 10, 10)
    assert r.as_dict() == Rates(physics_hz=500.0).as_dict()  # (a count, not a rate)
    assert Rates.multirate(0.001) == Rates.for_timestep(0.001)  # 1 ms: unchanged
    cases = [
        # 3 ms: the 100 Hz IMU falls between physics steps
        (lambda: Rates.multirate(0.003), ("imu_hz=100 Hz", "physics_hz=333.333")),
        # without sub-steps, the message offers them
        (lambda: Rates.for_timestep(0.002), ("sea_hz=1000 Hz", "sea_substeps=2")),
        (
            lambda: Rates(physics_hz=500.0, sea_hz=1500.0, sea_substeps=2).validate(),
            ("sea_hz=1500 Hz", "sea_substeps=2", "set sea_substeps=3"),
        ),
        (
            lambda: Rates(physics_hz=500.0, sea_hz=1000.0, sea_substeps=1.5).validate(),
            ("sea_substeps=1.5", "whole number"),
        ),
        (lambda: Rates(sea_substeps=0).validate(), ("sea_substeps=0",)),
    ]
    for make, phrases in cases:
        with pytest.raises(RateError) as e:
            make()
        msg = str(e.value)
        assert "\n" not in msg
        for ph in phrases:
            assert ph in msg, (ph, msg)


def test_step_mujoco_refuses_a_sub_stepped_controller():
    m = sea_bench(timestep=0.002)
    ctl = ExoController(physics_dt=0.002, rates=Rates.multirate(0.002))
    with pytest.raises(ExoliftError, match="step_substeps"):
        ctl.step_mujoco(m, mujoco.MjData(m))


def test_the_trial_spec_takes_2_ms_and_names_the_fix_otherwise():
    s = TrialSpec(physics_dt_s=0.002, log_hz=250.0, human_control_hz=500.0)
    assert s.physics_dt_s == 0.002
    for kw, phrases in (
        (dict(physics_dt_s=0.003), ("physics_dt_s",)),
        (dict(physics_dt_s=0.0015), ("physics_dt_s", "0.002")),
        (dict(physics_dt_s=0.002, human_control_hz=500.0), ("log_hz = 200", "100 or 250")),
        (dict(physics_dt_s=0.002, log_hz=250.0), ("human_control_hz = 1000",)),
    ):
        with pytest.raises(TrialInputError) as e:
            TrialSpec(**kw)
        msg = str(e.value)
        assert "\n" not in msg
        for ph in phrases:
            assert ph in msg, (ph, msg)


# ------------------------------------------------------------------ the cascade on the bench


def _bench_run(dt: float, faults=(), duration_s: float = 2.0):
    """The cascade on the SEA bench (gravity on, so the IMU reads upright), the torque
    reference overridden with the lifting half sine while the hips extend 1.2 rad."""
    m = sea_bench(timestep=dt, hip_kp=2000.0, hip_kv=40.0)  # (servos stable at 2 ms too)
    m.opt.gravity[:] = (0.0, 0.0, -9.81)
    d = mujoco.MjData(m)
    hips = [m.actuator(f"hip_servo_{s}").id for s in ("l", "r")]
    for name in ("hip_l", "hip_r", "motor"):
        d.qpos[m.joint(name).qposadr[0]] = -1.2
    d.ctrl[hips] = -1.2
    mujoco.mj_forward(m, d)
    inj = FaultInjector(list(faults), np.random.default_rng(0)) if faults else None
    ctl = ExoController(physics_dt=dt, rates=Rates.multirate(dt), seed=0, faults=inj)
    ctl.bind(m)
    plant = None
    if ctl.rates.sea_substeps > 1:
        plant = SeaPlant.from_model(m, ctl.sea.dt, prefix="")
        plant.take_over()
        plant.reset_from(d)
    for _ in range(int(round(duration_s / dt))):
        t = d.time
        d.ctrl[hips] = lifting_hip_angle(t - 0.2)
        ctl.override_tau_adj(half_sine(t - 0.2, peak_nm=25.0))
        if plant is None:
            ctl.step_mujoco(m, d)
        else:
            ctl.step_substeps(m, d, plant)
        mujoco.mj_step(m, d)
    return ctl.log_arrays(), ctl.faults


def _common(a: dict, b: dict, col: str) -> tuple[np.ndarray, np.ndarray]:
    ta = np.round(a["time_s"] * 1e3).astype(int)
    tb = np.round(b["time_s"] * 1e3).astype(int)
    _, ia, ib = np.intersect1d(ta, tb, return_indices=True)
    return a[col][ia], b[col][ib]


@pytest.mark.parametrize(
    "faults",
    [
        (),
        (FaultSpec("control_loop", "overrun", 1.0, 0.01),),
        (FaultSpec("motor", "derate", 0.9, 0.5, 0.3),),
    ],
    ids=["nominal", "overrun", "derate"],
)
def test_the_sub_stepped_cascade_on_the_bench_matches_1_ms(faults):
    """Same reference, hips and faults at 1 ms (MuJoCo's rotor) and at 2 ms (the plant, two
    SEA ticks per step). Nominal, measured: spring torque differs by 0.036 Nm RMS (0.12 Nm
    max), the tracking RMSE 0.1555 vs 0.1553 Nm: tolerances 0.1 Nm RMS (under the spring
    encoder's 0.115 Nm quantum), 0.3 Nm max, 0.01 Nm on the RMSE. With faults the monitors and
    Safe Stop 1 run on the ticks: the same episodes in the same order, the first within 2 ms
    (the time stamps of the two step sizes round apart by one tick)."""
    a, fa = _bench_run(0.001, faults)
    b, fb = _bench_run(0.002, faults)
    assert a["time_s"].size == b["time_s"].size or faults  # (an overrun skips the held ticks)
    assert [f["cause"] for f in fa] == [f["cause"] for f in fb]
    if faults:
        assert fa and abs(fa[0]["time_s"] - fb[0]["time_s"]) <= 0.002 + 1e-9
        return
    assert not fa
    x, y = _common(a, b, "tau_spring_nm")
    assert np.sqrt(np.mean((x - y) ** 2)) < 0.1 and np.max(np.abs(x - y)) < 0.3
    ra = np.sqrt(np.mean((a["tau_spring_nm"] - a["tau_ref_nm"]) ** 2))
    rb = np.sqrt(np.mean((b["tau_spring_nm"] - b["tau_ref_nm"]) ** 2))
    assert abs(ra - rb) < 0.01


# ------------------------------------------------------------------ the closed-loop trial


def _trial(dt: float) -> dict:
    from exolift.experiments.trial.options import TrialOptions
    from exolift.experiments.trial.run import run_trial
    from exolift.sim.anthropometry import Subject
    from exolift.sim.motion import MotionParams

    spec = TrialSpec(
        protocol="baseline",
        condition="strong",
        payload_kg=10.0,
        subject=Subject(height_m=1.76, mass_kg=72.0, id="golden"),
        seed=7,
        motion=MotionParams(cycles=1, duration_s=8.0),
        physics_dt_s=dt,
        log_hz=250.0,  # (200 Hz is not a divisor of the 500 Hz physics; both runs log at 250)
        human_control_hz=min(1000.0, 1.0 / dt),  # every physics step in both
    )
    return run_trial(spec, TrialOptions())


@pytest.mark.slow
def test_the_2_ms_multirate_trial_matches_the_1_ms_reference():
    """The golden trial's spec (mean subject, strong, 10 kg, one 8 s lift, seed 7). Measured
    (1 ms vs 2 ms): delivered spring torque 0.027 Nm RMS apart (0.11 Nm max, of a 28 Nm range),
    the hips' exoskeleton torque 0.031 Nm RMS; SEA tracking RMSE 0.1479 vs 0.1478 Nm; L5/S1
    peak 205.25 vs 205.15 Nm; EMG mean of esl_l 0.20972 vs 0.20977.

    Tolerances: the delivered torque within 0.1 Nm RMS (the spring encoder's 0.115 Nm quantum)
    and 0.5 Nm max (a 1 ms shift of a 300 Nm/s ramp, the limiter's rate, is 0.3 Nm); the SEA
    RMSE within 0.01 Nm (7 % of it); the L5/S1 peak within 1 Nm (0.5 %, the figure the
    campaigns report to 0.1 Nm moves by less than the 6-subject CI by far); each muscle's EMG
    mean within 1 % of it (the baseline campaign's reductions are 6-9 %)."""
    ref, mr = _trial(0.001), _trial(0.002)
    ts_a, ts_b = ref["timeseries"], mr["timeseries"]
    for col, rms_tol, max_tol in (("tau_spring_nm", 0.1, 0.5), ("exo_hip_torque_nm", 0.1, 0.5)):
        d = np.asarray(ts_a[col]) - np.asarray(ts_b[col])
        assert np.sqrt(np.nanmean(d**2)) < rms_tol, col
        assert np.nanmax(np.abs(d)) < max_tol, col
    ma, mb = ref["summary"]["metrics"], mr["summary"]["metrics"]
    assert abs(ma["sea_tracking_rmse_nm"] - mb["sea_tracking_rmse_nm"]) < 0.01
    assert abs(ma["l5s1_moment_peak_nm"] - mb["l5s1_moment_peak_nm"]) < 1.0
    for muscle, e in ma["emg"].items():
        assert mb["emg"][muscle]["mean"] == pytest.approx(e["mean"], rel=0.01), muscle
    # the rotor and spring were the plant's: MuJoCo's tendon carries no spring in the 2 ms run
    model = mr["result"].drive.model
    assert model.tendon_stiffness[model.tendon("exo/sea").id] == 0.0
    assert mr["summary"]["controller"]["rates_hz"]["physics_hz"] == 500.0
