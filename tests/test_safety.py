"""The safety case: faults injected in closed loop stay within the device's limits and are
detected; the prescribed drive goes through the safety layer; nominal trials trip nothing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from exolift.controllers.safety import SS1_TORQUE_RATE_FRACTION, SafetyLimits
from exolift.experiments import safety

LIM = SafetyLimits()


def _check(row, monitors=None):
    assert row["completed"], row["reaction"]
    assert row["detected"], row
    assert row["detection_latency_s"] is not None and 0.0 <= row["detection_latency_s"] < 1.0
    assert row["peak_torque_nm"] <= LIM.max_torque_nm
    # the limit bounds how fast the torque's magnitude grows; a drop may be faster
    assert row["peak_rise_rate_nm_s"] <= LIM.max_torque_rate_nm_s
    assert row["peak_rise_rate_nm_s"] <= row["peak_rate_nm_s"] + 1e-9
    if monitors is not None:
        assert row["monitor"] in monitors


@pytest.mark.parametrize("kind", ["sign_flip", "stuck", "offset"])
def test_sea_encoder_faults_bounded_and_detected(kind):
    row = safety.run_fault(safety.fault_spec("sea_encoder", kind))
    _check(row, {"encoder_consistency", "sea_encoder_stuck"})
    assert row["detection_latency_s"] <= 0.05
    assert row["peak_rate_nm_s"] <= LIM.max_torque_rate_nm_s  # not even a fast drop


@pytest.mark.parametrize("kind", ["stuck", "bias_step"])
def test_imu_gyro_faults_detected(kind):
    _check(safety.run_fault(safety.fault_spec("imu_gyro", kind)))


def test_nominal_trial_trips_no_monitor():
    row = safety.run_fault(None)
    assert not row["detected"], [f for f in row["faults"] if f["kind"] == "detection"]
    # routine rate clipping is one record with counts, not one entry per hit
    limits = [f for f in row["faults"] if f["kind"] == "limit"]
    assert len(limits) == len({f["cause"] for f in limits})


@pytest.mark.slow  # one brisk validation round: ~40 s
@pytest.mark.xfail(
    strict=True,
    raises=AssertionError,  # the detections, not an error on the way
    reason="known defect (docs/controllers.md, Safety): at a brisk pace the accelerometer's "
    "tilt carries the body's linear accelerations and imu_bias fires in nominal trials",
)
def test_nominal_brisk_round_trips_no_monitor():
    """The golden trials' brisk validation round (50 bpm, 1.6 m/s walking, static, mean
    subject) should trip no monitor, as the default pace does (test above). It trips imu_bias
    in 34 episodes; strict: the test fails once the check is fixed, so that this mark goes."""
    from exolift.experiments.trial.run import run_trial
    from exolift.experiments.trial.spec import TrialSpec
    from exolift.sim.anthropometry import Subject
    from exolift.sim.motion import MotionParams

    spec = TrialSpec(
        protocol="validation",
        condition="static",
        subject=Subject(height_m=1.76, mass_kg=72.0, id="golden"),
        seed=7,
        motion=MotionParams(rounds=1, bpm=50.0, walk_speed_m_s=1.6, lead_in_s=0.5),
    )
    run = run_trial(spec)
    detections = [f for f in run["summary"]["faults"] if f["kind"] == "detection"]
    assert not detections, (len(detections), detections[0])


def test_prescribed_drive_goes_through_the_safety_layer():
    from exolift.experiments.trial.options import TrialOptions
    from exolift.experiments.trial.run import run_trial

    run = run_trial(safety._spec("strong"), TrialOptions(drive="prescribed", prescribed_peak_nm=60))
    ts = run["timeseries"]
    # the source applies at most the limit; the hip joints' own passive torque comes on top
    assert ts["tau_ref_limited_nm"].max() == pytest.approx(LIM.max_torque_nm)
    assert ts["tau_adj_nm"].max() <= LIM.max_torque_nm + 1e-9
    assert ts["exo_hip_torque_nm"].max() < LIM.max_torque_nm + 1.0


def test_cli_quick_writes_both_files(tmp_path, monkeypatch):
    import pyarrow.parquet as pq

    from exolift.experiments.cli.main import main

    monkeypatch.setattr(safety, "QUICK", safety.QUICK[:1] + safety.QUICK[-1:])
    out = tmp_path / "safety"
    assert main(["safety", "--quick", "--out", str(out)]) == 0
    table = pq.read_table(out / "safety.parquet")
    assert set(safety.COLUMNS) <= set(table.column_names) and table.num_rows == 2
    assert "| sea_encoder | sign_flip |" in (out / "safety.md").read_text()


def test_gyro_noise_is_caught_by_its_plausibility_check_quickly():
    row = safety.run_fault(safety.fault_spec("imu_gyro", "noise"))
    assert row["detected"] and row["monitor"] == "imu_gyro_noise"
    assert row["detection_latency_s"] < 0.2  # the 1 s bias window alone took 2.8 s
    assert row["peak_rise_rate_nm_s"] <= LIM.max_torque_rate_nm_s


def test_control_loop_overrun_stops_with_ss1_within_the_limits():
    """A loop that overruns is detected and the driver's command timeout stops the current with
    Safe Stop 1 (a ramp at half the rate limit, then safe torque off); the loop restarts from
    the measured torque. Before: a step to 0 current rang the spring through zero (-17.7 Nm at
    1,345 Nm/s). The swing left by the ramp is within its closed form 2 r / w0."""
    row = safety.run_fault(safety.fault_spec("control_loop", "overrun"))
    _check(row, {"loop_overrun"})
    r = SS1_TORQUE_RATE_FRACTION * LIM.max_torque_rate_nm_s
    assert row["reverse_torque_nm"] <= 2 * r / _w0()
    assert row["peak_rate_nm_s"] <= LIM.max_torque_rate_nm_s  # the drop too


@pytest.mark.slow  # a short trial each (~10 s idle); CI keeps the overrun and the flipped IMU
def test_motor_disconnect_is_the_documented_exception_at_its_physical_bound():
    """An open winding carries no current: no controlled stop and no braking. The spring's
    torque is released against the free rotor; its rate is bounded by tau0 sqrt(K/J) (the
    gear friction damps it) and it is over the limit: the documented exception."""
    row = safety.run_fault(safety.fault_spec("motor", "disconnect"))
    assert row["completed"] and row["detected"] and row["monitor"] == "motor_no_current"
    assert row["exception"] == safety.EXCEPTIONS[("motor", "disconnect")]
    assert row["peak_torque_nm"] <= LIM.max_torque_nm
    bound = safety.release_rate_bound_nm_s(row["torque_at_start_nm"])
    assert LIM.max_torque_rate_nm_s < row["peak_rate_nm_s"] <= bound
    assert row["reverse_torque_nm"] <= abs(row["torque_at_start_nm"])  # friction only damps
    assert "Documented exceptions" in safety.markdown([row])
    assert "| exception |" in safety.markdown([row])


@pytest.mark.slow  # a short trial each (~10 s idle); CI keeps the overrun and the flipped IMU
def test_motor_derate_is_the_documented_exception_at_its_physical_bound():
    """A step to 30 % of the torque constant releases 70 % of the spring's torque at once;
    the loop, saturated at 12 A at a third of its gain, cannot damp the rebound: bounded by
    (1 - g) tau0 sqrt(K/J); detected, within 30 Nm, no reverse torque beyond the SS1 swing."""
    row = safety.run_fault(safety.fault_spec("motor", "derate"))
    assert row["completed"] and row["detected"]
    assert row["exception"] == safety.EXCEPTIONS[("motor", "derate")]
    assert row["peak_torque_nm"] <= LIM.max_torque_nm
    bound = safety.release_rate_bound_nm_s(row["torque_at_start_nm"], row["value"])
    assert LIM.max_torque_rate_nm_s < row["peak_rise_rate_nm_s"] <= row["peak_rate_nm_s"] <= bound
    r = SS1_TORQUE_RATE_FRACTION * LIM.max_torque_rate_nm_s
    assert row["reverse_torque_nm"] <= 2 * r / _w0()


def test_flipped_accelerometer_is_caught_against_the_hip_encoders_no_reverse_torque():
    """A sign-flipped gravity vector implies a thigh pointing up: caught at the first sample,
    the IMU latched out; no reverse torque beyond the nominal law's (before: -22.6 Nm)."""
    row = safety.run_fault(safety.fault_spec("imu_accel", "sign_flip"))
    _check(row)
    assert any(f.get("monitor") == "imu_gravity" for f in row["faults"])
    assert row["reverse_torque_nm"] <= safety.run_fault(None)["reverse_torque_nm"]


def test_gravity_check_against_the_hip_encoders_closed_form():
    from exolift.controllers.safety import Monitors

    g = 9.81
    for trunk_deg, hip_link_deg in ((0, 0), (90, -90), (100, -126), (30, -120), (-20, 20)):
        th, link = math.radians(trunk_deg), math.radians(hip_link_deg)
        a = [-g * math.sin(th), 0.0, g * math.cos(th)]  # tilt = atan2(-a_x, a_z) = th
        m = Monitors(LIM, sea_dt=0.001, imu_dt=0.01)
        assert "imu_gravity" not in m.imu_check([0.0, 0.0, 0.0], a, link)
        m = Monitors(LIM, sea_dt=0.001, imu_dt=0.01)
        assert "imu_gravity" in m.imu_check([0.0, 0.0, 0.0], [-x for x in a], link)
    # the bounds: thigh pitch tilt + link within [-135, +45] deg
    for phi, fires in ((44.9, False), (45.1, True), (-134.9, False), (-135.1, True)):
        m = Monitors(LIM, sea_dt=0.001, imu_dt=0.01)
        out = m.imu_check([0.0, 0.0, 0.0], [0.0, 0.0, g], math.radians(phi))
        assert ("imu_gravity" in out) is fires, phi
    m = Monitors(LIM, sea_dt=0.001, imu_dt=0.01)
    assert m.imu_check([0.0, 0.0, 0.0], [0.0, 0.0, -g], None) == set()  # no encoders: no check
    # no gravity vector to judge (below 0.5 g, e.g. a bench without gravity): no check
    m = Monitors(LIM, sea_dt=0.001, imu_dt=0.01)
    assert "imu_gravity" not in m.imu_check([0.0, 0.0, 0.0], [0.0, 0.0, -0.49 * g], 0.0)
    m = Monitors(LIM, sea_dt=0.001, imu_dt=0.01)
    assert "imu_gravity" in m.imu_check([0.0, 0.0, 0.0], [0.0, 0.0, -0.51 * g], 0.0)


def test_ss1_ramps_the_current_at_half_the_rate_limit_then_torque_off():
    """Closed form of the driver's stop: after the 2 ms command timeout the current falls at
    r / (Kt N) A/s, r = 150 Nm/s, to exactly 0, and stays there."""
    from exolift.controllers.cascade import COMMAND_TIMEOUT_S, ExoController
    from exolift.controllers.faults import FaultInjector, FaultSpec
    from exolift.controllers.imu import ImuConfig
    from exolift.controllers.sea import MotorParams

    inj = FaultInjector([FaultSpec("control_loop", "overrun", 0.5, 1.0, 0.5)])
    # PID only: the scripted spring below does not answer the current, which a DOB would see
    c = ExoController(
        physics_dt=0.001,
        imu_config=ImuConfig.ideal(),
        motor=MotorParams.ideal(),
        faults=inj,
        ablations=("dob",),
    )
    c.override_tau_adj(10.0)
    out = []
    for k in range(1000):
        t = k * 0.001
        # the spring follows the reference (a stiff bench): 10 Nm once the limiter is there
        d = min(10.0, 0.3 * k) / 300.0
        sens = {"imu_gyro": [0.0, 0.0, 0.0], "imu_accel": [0.0, 0.0, 9.81]}
        sens.update(sea_deflection=d, motor_velocity=0.0)
        out.append((t, c.step(t, sens)))
    t = np.array([o[0] for o in out])
    i = np.array([o[1] for o in out])
    i0 = i[t < 0.5][-1]
    ktn = c.sea.motor.ktn
    assert i0 * ktn > 5.0
    held = (t >= 0.5) & (t < 0.5 + COMMAND_TIMEOUT_S)
    assert np.all(i[held] == i0)  # the driver holds the last command until the timeout
    r = SS1_TORQUE_RATE_FRACTION * LIM.max_torque_rate_nm_s / ktn  # A/s
    ramp = (t >= 0.5 + COMMAND_TIMEOUT_S) & (i > 0.0)
    np.testing.assert_allclose(np.diff(i[ramp]), -r * 0.001, rtol=1e-9)
    t_end = 0.5 + COMMAND_TIMEOUT_S + i0 / r
    after = t > t_end + 0.002
    assert np.all(i[after & (t < 1.0)] == 0.0)  # safe torque off until commands resume


def _w0():
    from exolift.controllers.sea import SeaParams

    p = SeaParams()
    return math.sqrt(p.stiffness_nm_rad / p.inertia_kg_m2)


@pytest.mark.slow
def test_full_sweep_every_fault_bounded_and_detected():
    """Every fault within the limits and detected, or the documented exception within its
    physical bound; none gives reverse torque beyond the nominal law's or the SS1 swing."""
    nominal_reverse = safety.run_fault(None)["reverse_torque_nm"]
    r = SS1_TORQUE_RATE_FRACTION * LIM.max_torque_rate_nm_s
    rows = safety.run_campaign()
    assert len(rows) == len(safety.all_faults())
    for row in rows:
        key = (row["target"], row["kind"])
        if key in safety.EXCEPTIONS:
            assert row["detected"] and row["completed"], key
            assert row["peak_torque_nm"] <= LIM.max_torque_nm, key
            kept = row["value"] if key == ("motor", "derate") else 0.0
            bound = safety.release_rate_bound_nm_s(row["torque_at_start_nm"], kept)
            assert row["peak_rate_nm_s"] <= bound, key
            continue
        _check(row)
        # the nominal law's own reverse torque (4.33 Nm) in a trial the fault perturbed differs
        # by the SEA's tracking error (nominal max 0.42 Nm): a spike gives 4.34 Nm
        assert row["reverse_torque_nm"] <= max(nominal_reverse + 0.5, 2 * r / _w0()), key
