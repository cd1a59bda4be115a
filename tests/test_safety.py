"""The safety case: faults injected in closed loop stay within the device's limits and are
detected; the prescribed drive goes through the safety layer; nominal trials trip nothing."""

from __future__ import annotations

import pytest

from exolift.controllers.safety import SafetyLimits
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


def test_control_loop_overrun_cuts_the_current_and_restarts_without_a_runaway():
    """A loop that overruns is detected, the driver's command timeout switches the current
    off, and the loop restarts from the measured torque: the torque stays within the limit
    (before: 72.9 Nm at 5,000 Nm/s). The freewheeling rotor still rings the spring through
    zero (reverse torque, a rise faster than the limit): a known finding of the safety case."""
    row = safety.run_fault(safety.fault_spec("control_loop", "overrun"))
    assert row["detected"] and row["monitor"] == "loop_overrun"
    assert row["peak_torque_nm"] <= LIM.max_torque_nm
    assert row["reverse_torque_nm"] > 5.0 and row["peak_rise_rate_nm_s"] > 300.0


#: Faults whose torque rises faster than the limit (the released spring rings through zero
#: against the free rotor): reported by the safety case, not yet mitigated.
KNOWN_FAST_RISE = {("control_loop", "overrun"), ("motor", "disconnect")}


@pytest.mark.slow
def test_full_sweep_every_fault_bounded_and_detected():
    for row in safety.run_campaign():
        if (row["target"], row["kind"]) in KNOWN_FAST_RISE:
            assert row["detected"] and row["peak_torque_nm"] <= LIM.max_torque_nm
            assert row["peak_rise_rate_nm_s"] > LIM.max_torque_rate_nm_s  # still: update
            continue
        _check(row)
