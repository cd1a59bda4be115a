"""The controller cascade in closed-loop trials: levels, calibration targets, SEA tracking,
estimates and sign convention, ablations, adaptive assistance with an oracle class."""

from __future__ import annotations

import numpy as np
import pytest

from exolift.experiments.trial.options import TrialOptions
from exolift.experiments.trial.run import run_trial
from exolift.experiments.trial.spec import TrialSpec
from exolift.sim.anthropometry import Subject
from exolift.sim.motion import PHASES, MotionParams

SUBJECT = Subject(height_m=1.76, mass_kg=72.0)
ONE = MotionParams(cycles=1, duration_s=8.0)


def _run(condition="medium", payload=10.0, protocol="baseline", motion=ONE, **opts):
    spec = TrialSpec(
        protocol=protocol,
        condition=condition,
        payload_kg=payload,
        subject=SUBJECT,
        seed=1,
        motion=motion,
    )
    return run_trial(spec, TrialOptions(**opts))


@pytest.fixture(scope="module")
def levels():
    return {c: _run(c, 10.0) for c in ("low", "strong")}


def test_levels_order_and_calibration_targets(levels):
    low, strong = levels["low"], levels["strong"]
    pl = low["summary"]["metrics"]["exo_hip_torque_peak_nm"]
    ps = strong["summary"]["metrics"]["exo_hip_torque_peak_nm"]
    assert 0.0 < pl < ps
    cal = strong["summary"]["controller"]["calibration"]
    k = strong["summary"]["controller"]["k_pyl"]
    assert k["light"] < k["medium"] < k["heavy"]
    # medium sits at 50 % of [low, strong] in the baseline protocol
    assert k["medium"] == pytest.approx(0.5 * (k["light"] + k["heavy"]), rel=1e-9)
    # the calibration scales the law's peak on the subject's own lifts to the drawn targets
    assert k["light"] == pytest.approx(cal["target_low_nm"] / cal["peak_5kg_nm"], rel=1e-9)
    assert 10.0 <= cal["target_low_nm"] <= 30.0 and 10.0 <= cal["target_strong_nm"] <= 30.0


def test_delivered_torque_follows_the_command(levels):
    for run in levels.values():
        ts = run["timeseries"]
        rmse = run["summary"]["metrics"]["sea_tracking_rmse_nm"]
        assert rmse < 1.0
        # the spring torque the SEA measures is the torque the device applies at the hips
        err = ts["tau_spring_nm"] - ts["exo_hip_torque_nm"]
        assert np.sqrt(np.mean(err**2)) < 0.5
        assert np.all(np.abs(ts["motor_current_a"]) <= 12.0 + 1e-9)
        assert np.all(np.abs(ts["tau_adj_nm"]) <= 30.0 + 1e-9)


def test_estimates_track_the_trunk_and_follow_the_paper_sign_convention(levels):
    ts = levels["strong"]["timeseries"]
    # the IMU rides on the exoskeleton's back frame, which pivots at the device's hip axis and
    # follows the thorax through the chest pad: its tilt follows the trunk's closely, a little
    # smaller at deep flexion (the frame's lever is not the thorax's)
    th, true = ts["theta_est_rad"][200:], ts["trunk_flexion_rad"][200:]
    assert np.corrcoef(th, true)[0, 1] > 0.98
    assert 0.8 < th.max() / true.max() < 1.05
    lowering = ts["lift_phase"] == PHASES["lower"]
    lifting = ts["lift_phase"] == PHASES["lift"]
    assert ts["dtheta_est_rad_s"][lowering].mean() > 0.2  # thd > 0 while lowering
    assert ts["dtheta_est_rad_s"][lifting].mean() < -0.2  # thd < 0 while lifting
    # the velocity term lowers the assistance going down and raises it coming up: at equal
    # trunk angles, tau_cmd is larger while lifting than while lowering
    th = ts["theta_est_rad"]
    band = (th > 0.8) & (th < 1.2)
    assert ts["tau_cmd_nm"][band & lifting].mean() > ts["tau_cmd_nm"][band & lowering].mean()


def test_exoskeleton_unloads_the_back(levels):
    none = _run("no_exo", 10.0)
    strong = levels["strong"]
    assert (
        strong["summary"]["metrics"]["l5s1_moment_peak_nm"]
        < none["summary"]["metrics"]["l5s1_moment_peak_nm"]
    )
    e0 = none["summary"]["metrics"]["emg"]["esl_l"]["mean"]
    e1 = strong["summary"]["metrics"]["emg"]["esl_l"]["mean"]
    assert e1 < e0


def test_sea_ablation_uses_the_ideal_source():
    run = _run("strong", 10.0, ablations=("sea",))
    ts = run["timeseries"]
    assert np.all(ts["motor_current_a"] == 0.0)
    assert run["summary"]["controller"]["ablations"] == ["sea"]
    assert run["summary"]["controller"]["output"] == "ideal_hip_torque_nm"
    # the ideal source delivers the command exactly (after the safety limits)
    assert run["summary"]["metrics"]["exo_hip_torque_peak_nm"] > 5.0


def test_velocity_and_gain_ablations_change_the_law():
    base = _run("strong", 10.0)
    abl = _run("strong", 10.0, ablations=("velocity_term", "payload_gain"))
    assert abl["summary"]["controller"]["ablations"] == ["velocity_term", "payload_gain"]
    assert np.all(abl["timeseries"]["k_pyl"] == 1.0)
    assert not np.allclose(abl["timeseries"]["tau_cmd_nm"], base["timeseries"]["tau_cmd_nm"])


def test_adaptive_with_oracle_sets_the_class_before_each_lift():
    run = _run(
        "adaptive", protocol="validation", motion=MotionParams(rounds=1), perception="oracle"
    )
    p = run["summary"]["perception"]
    assert p["lifts"] == 3 and len(p["decisions"]) == 3
    assert p["accuracy"] == 1.0
    gains = run["summary"]["controller"]["k_pyl"]
    ts = run["timeseries"]
    for dec in p["decisions"]:
        assert dec["correct_before_onset"]
        i = int(np.searchsorted(ts["time_s"], dec["lift_onset_s"]))
        level = ("light", "medium", "heavy")[dec["true_class"]]
        assert ts["k_pyl"][i] == pytest.approx(gains[level])
        assert ts["payload_class_est"][i] == dec["true_class"]


def test_strong_assistance_unloads_hips_and_back_by_the_delivered_torque(levels):
    """Same subject, same motion: what the human's own hip and L5/S1 extensors no longer
    produce is what the exoskeleton delivers to those joints (less what carrying its own
    4.75 kg costs), over the lift."""
    none = _run("no_exo", 10.0)
    ts0, ts1 = none["timeseries"], levels["strong"]["timeseries"]
    lift = ts1["lift_phase"] == PHASES["lift"]
    hips0 = ts0["hip_moment_l_nm"] + ts0["hip_moment_r_nm"]
    hips1 = ts1["hip_moment_l_nm"] + ts1["hip_moment_r_nm"]
    exo_hips = ts1["exo_hip_moment_l_nm"] + ts1["exo_hip_moment_r_nm"]
    drop = (hips0 - hips1)[lift].mean()
    assert exo_hips[lift].mean() > 5.0
    assert drop == pytest.approx(exo_hips[lift].mean(), rel=0.35)
    # the device's hip torque reaches the human's hips nearly whole
    assert exo_hips[lift].mean() == pytest.approx(ts1["exo_hip_torque_nm"][lift].mean(), rel=0.35)
    drop_l5 = (ts0["l5s1_moment_nm"] - ts1["l5s1_moment_nm"])[lift].mean()
    assert drop_l5 > 0.0
    assert drop_l5 == pytest.approx(ts1["exo_l5s1_moment_nm"][lift].mean(), rel=0.5)
