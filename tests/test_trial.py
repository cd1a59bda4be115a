"""Closed-loop trials: moments against hand calculations and independent inverse dynamics,
payload scaling, static optimisation over a trial, contract outputs, determinism, divergence."""

from __future__ import annotations

import json
from dataclasses import replace

import mujoco
import numpy as np
import pandas as pd
import pytest

from exolift.errors import DivergenceError
from exolift.experiments.trial.drives import ExoDrive, PrescribedHipTorque
from exolift.experiments.trial.engine import Trial
from exolift.experiments.trial.options import PAPER_MUSCLES, TrialOptions
from exolift.experiments.trial.outputs import write_trial
from exolift.experiments.trial.run import run_trial
from exolift.experiments.trial.spec import TrialError, TrialSpec
from exolift.sim.anthropometry import Subject
from exolift.sim.human import human_mjcf
from exolift.sim.motion import MotionParams

G = 9.81
SUBJECT = Subject(height_m=1.76, mass_kg=72.0)
SHORT = MotionParams(cycles=2, duration_s=12.0)
UPPER_BODY = (
    "lumbar",
    "thorax",
    "head",
    "upper_arm_l",
    "forearm_l",
    "hand_l",
    "upper_arm_r",
    "forearm_r",
    "hand_r",
)
CONTRACT_COLUMNS = (
    "time_s",
    "trunk_flexion_rad",
    "theta_est_rad",
    "dtheta_est_rad_s",
    "ddtheta_est_rad_s2",
    "tau_cmd_nm",
    "k_pyl",
    "tau_adj_nm",
    "tau_spring_nm",
    "motor_current_a",
    "dob_estimate_nm",
    "exo_hip_torque_nm",
    "l5s1_moment_nm",
    "hip_moment_l_nm",
    "hip_moment_r_nm",
    "box_in_hands_kg",
    "payload_class_est",
    "lift_phase",
)


# ---------------------------------------------------------------------------------------------
# A static hold against a hand calculation


@pytest.fixture(scope="module")
def hold():
    spec = TrialSpec(
        protocol="hold",
        condition="no_exo",
        payload_kg=10.0,
        subject=SUBJECT,
        hold_depth=0.6,
        motion=MotionParams(duration_s=1.2, variation=0.0),
    )
    trial = Trial(spec)
    result = trial.run()
    return trial, result


def test_static_hold_l5s1_moment_equals_hand_calculation(hold):
    """Held still, the L5/S1 extension moment is the weight of everything above it times its
    horizontal lever about the joint, plus the box's (segment masses from de Leva's table)."""
    trial, result = hold
    m = trial.model
    seg = SUBJECT.segments()
    mass = {
        "lumbar": seg["middle_trunk"].mass_kg,
        "thorax": seg["upper_trunk"].mass_kg,
        "head": seg["head"].mass_kg,
        **{f"{p}_{s}": seg[p].mass_kg for p in ("upper_arm", "forearm", "hand") for s in "lr"},
    }
    # the final logged state, re-evaluated (the hold is static by then)
    d2 = mujoco.MjData(m)
    d2.qpos[:] = result.qpos[-1]
    mujoco.mj_kinematics(m, d2)
    joint_x = d2.xanchor[m.joint("human/l5s1_flexion").id][0]
    moment = sum(mass[b] * G * (d2.xipos[m.body("human/" + b).id][0] - joint_x) for b in UPPER_BODY)
    box = m.body("box_b0").id
    box_mass = float(m.body_subtreemass[box])
    assert box_mass == pytest.approx(10.0, abs=1e-9)
    moment += box_mass * G * (d2.xipos[box][0] - joint_x)
    assert result.log["l5s1_moment_nm"][-1] == pytest.approx(moment, rel=0.01)
    # the hands carry the box's weight
    assert result.log["hand_load_n"][-1] == pytest.approx(box_mass * G, rel=0.01)


def test_static_hold_is_tracked_and_carried_by_the_ground(hold):
    _, result = hold
    assert result.tracking_rmse_rad < 1e-3
    # standing still on both feet: the ground carries the subject, the residual is ~0
    assert result.residual["force_peak_n"] < 1e-6 * SUBJECT.mass_kg * G


# ---------------------------------------------------------------------------------------------
# The exoskeleton's share: human + exoskeleton = total required, by independent inverse dynamics


@pytest.fixture(scope="module")
def exo_trial():
    spec = TrialSpec(
        protocol="baseline",
        condition="low",
        payload_kg=5.0,
        subject=SUBJECT,
        motion=MotionParams(cycles=1, duration_s=8.0),
    )
    trial = Trial(spec, PrescribedHipTorque(25.0))
    trial.start()
    return trial


def test_human_plus_exo_moment_equals_total_required(exo_trial):
    """At every logged tick, the human's own joint torque plus the exoskeleton's torque on the
    joint (its coupling forces) equals the torque a human-only model needs for the same motion
    under the same contact and grasp loads (MuJoCo inverse dynamics on a separate model)."""
    trial = exo_trial
    m, d = trial.model, trial.data
    hm = mujoco.MjModel.from_xml_string(human_mjcf(SUBJECT))
    hm.opt.timestep = m.opt.timestep
    hm.opt.integrator = m.opt.integrator
    hm.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_INVDISCRETE
    hd = mujoco.MjData(hm)
    # scene addresses in the human-only model's own order (matched by joint name)
    qadr = np.zeros(hm.nq, dtype=int)
    vadr = np.zeros(hm.nv, dtype=int)
    for j in range(hm.njnt):
        sj = m.joint("human/" + hm.joint(j).name)
        nq, nv = (7, 6) if hm.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE else (1, 1)
        qadr[hm.jnt_qposadr[j] : hm.jnt_qposadr[j] + nq] = np.arange(nq) + sj.qposadr[0]
        vadr[hm.jnt_dofadr[j] : hm.jnt_dofadr[j] + nv] = np.arange(nv) + sj.dofadr[0]
    names = ("l5s1_flexion", "hip_flexion_l", "hip_flexion_r", "knee_flexion_l")
    h_dof = [hm.joint(n).dofadr[0] for n in names]
    s_dof = [m.joint("human/" + n).dofadr[0] for n in names]
    exo_eqs = trial.coupling_eq
    other_eqs = [i for i in range(m.neq) if i not in exo_eqs]
    checked = 0
    worst = 0.0
    exo_seen = 0.0
    while not trial.done and trial.time_s < 6.0:
        li = trial._li
        trial.step()
        if trial._li == li:
            continue
        # the scene's forces of the state at the logged tick
        nefc = d.nefc
        jac = d.efc_J[: nefc * m.nv].reshape(nefc, m.nv)
        f = d.efc_force[:nefc]
        is_exo = (d.efc_type[:nefc] == mujoco.mjtConstraint.mjCNSTR_EQUALITY) & np.isin(
            d.efc_id[:nefc], exo_eqs
        )
        external = jac[~is_exo].T @ f[~is_exo]  # contacts, grasps, limits
        exo = jac[is_exo].T @ f[is_exo]
        hd.qpos[:] = trial._qpos_log[li][qadr]
        hd.qvel[:] = trial._qvel_log[li][vadr]
        hd.qacc[:] = trial._qacc_log[li][vadr]
        mujoco.mj_inverse(hm, hd)
        # what the joint needs beyond the contact and grasp loads (and the pelvis residual)
        loads = external[vadr] + d.qfrc_applied[vadr]
        for hv, sv in zip(h_dof, s_dof, strict=True):
            total = hd.qfrc_inverse[hv] - loads[hv]
            human = d.qfrc_actuator[sv]
            worst = max(worst, abs(human + exo[sv] - total))
            exo_seen = max(exo_seen, abs(exo[sv]))
        checked += 1
    assert other_eqs, "the scene has grasp welds"
    assert checked > 500
    assert exo_seen > 5.0  # the exoskeleton really takes a share
    assert worst < 0.01  # Nm, against moments of up to ~200 Nm


# ---------------------------------------------------------------------------------------------
# Baseline lifts: peak L5/S1 moment and payload


@pytest.fixture(scope="module")
def lifts():
    out = {}
    for payload in (5.0, 15.0):
        spec = TrialSpec(
            protocol="baseline",
            condition="no_exo",
            payload_kg=payload,
            subject=SUBJECT,
            motion=SHORT,
            seed=0,
        )
        out[payload] = run_trial(spec, TrialOptions())
    return out


def _lever_at_peak(run) -> tuple[float, float]:
    """Horizontal distance from L5/S1 to the box's centre of mass at the peak moment (m), and
    the box's vertical acceleration then (m/s^2)."""
    res = run["result"]
    m = res.model
    i = int(np.argmax(run["timeseries"]["l5s1_moment_nm"]))
    d = mujoco.MjData(m)
    d.qpos[:] = res.qpos[i]
    mujoco.mj_kinematics(m, d)
    box = m.body("box_b0").id
    lever = d.xipos[box][0] - d.xanchor[m.joint("human/l5s1_flexion").id][0]
    az = res.qacc[i][m.jnt_dofadr[m.body_jntadr[box]] + 2]
    return float(lever), float(az)


def test_peak_l5s1_rises_with_payload_by_box_weight_times_lever(lifts):
    p5 = lifts[5.0]["summary"]["metrics"]["l5s1_moment_peak_nm"]
    p15 = lifts[15.0]["summary"]["metrics"]["l5s1_moment_peak_nm"]
    m5 = lifts[5.0]["summary"]["box"]["mass_kg"]
    m15 = lifts[15.0]["summary"]["box"]["mass_kg"]
    (l5, a5), (l15, a15) = _lever_at_peak(lifts[5.0]), _lever_at_peak(lifts[15.0])
    # the box's weight (and the force that accelerates it upwards at the lift's start) times
    # its horizontal lever about L5/S1
    expected = m15 * (G + a15) * l15 - m5 * (G + a5) * l5
    assert 0.25 < l5 < 0.7 and 0.25 < l15 < 0.7
    assert p15 - p5 == pytest.approx(expected, rel=0.25)
    # published peak L5/S1 extension moments of 5-15 kg stoop lifts: ~150-300 Nm
    assert 150.0 < p5 < p15 < 300.0


def test_static_optimisation_over_a_trial(lifts):
    run = lifts[15.0]
    sol = run["muscles"]
    assert np.all(sol.activations >= 0.0) and np.all(sol.activations <= 1.0)
    # muscle forces times moment arms, plus reserves, reproduce the net moments
    err = np.abs(sol.muscle_moments_nm + sol.reserves_nm - sol.moments_nm)
    assert err.max() < 1e-6
    assert sol.converged_fraction == 1.0
    # the back extensors do the lifting: active when the L5/S1 moment peaks
    i = int(np.argmax(run["timeseries"]["l5s1_moment_nm"]))
    for name in ("esl_l", "esl_r", "esi_l", "esi_r"):
        assert run["timeseries"][f"act_{name}"][i] > 0.5
    # the abdominals (flexors) are silent while the back extends
    assert run["timeseries"]["act_ra_l"][i] < 0.05


def test_heavier_box_more_back_activity(lifts):
    e5 = lifts[5.0]["summary"]["metrics"]["emg"]
    e15 = lifts[15.0]["summary"]["metrics"]["emg"]
    for name in ("esl_l", "esi_r"):
        assert e15[name]["mean"] > e5[name]["mean"]


def test_trial_outputs_follow_the_contract(lifts, tmp_path):
    run = lifts[5.0]
    files = write_trial(tmp_path / "t", run)
    assert {f.name for f in files} == {"summary.json", "timeseries.parquet"}
    df = pd.read_parquet(tmp_path / "t" / "timeseries.parquet")
    for col in CONTRACT_COLUMNS:
        assert col in df.columns, col
    for name in PAPER_MUSCLES:
        assert f"act_{name}" in df.columns
    assert np.allclose(np.diff(df["time_s"]), 1.0 / 200.0)
    s = json.loads((tmp_path / "t" / "summary.json").read_text())
    for key in (
        "protocol",
        "condition",
        "payload_kg",
        "seed",
        "subject",
        "controller",
        "metrics",
        "faults",
        "realtime_factor",
        "versions",
    ):
        assert key in s, key
    for name in PAPER_MUSCLES:
        assert set(s["metrics"]["emg"][name]) == {"mean", "peak"}
    assert s["metrics"]["l5s1_moment_peak_nm"] == pytest.approx(df["l5s1_moment_nm"].max())
    assert s["subject"]["height_m"] == 1.76


# ---------------------------------------------------------------------------------------------
# Determinism and divergence


def test_same_seed_same_numbers_other_seed_other_noise():
    spec = TrialSpec(
        protocol="baseline",
        condition="medium",
        payload_kg=10.0,
        subject=SUBJECT,
        seed=3,
        motion=MotionParams(cycles=1, duration_s=8.0),
    )
    a = run_trial(spec, TrialOptions())
    b = run_trial(spec, TrialOptions())
    for col in ("l5s1_moment_nm", "tau_spring_nm", "theta_est_rad", "act_esl_l", "emg_esl_l"):
        assert np.array_equal(a["timeseries"][col], b["timeseries"][col]), col
    assert a["summary"]["metrics"]["emg"] == b["summary"]["metrics"]["emg"]
    # another trial seed: the same subject moves the same way, the sensor and EMG noise differ
    c = run_trial(replace(spec, seed=4), TrialOptions())
    assert np.array_equal(c["result"].reference.coords, a["result"].reference.coords)
    assert not np.array_equal(c["timeseries"]["theta_est_rad"], a["timeseries"]["theta_est_rad"])
    assert c["summary"]["metrics"]["emg"] != a["summary"]["metrics"]["emg"]
    # another subject seed: another way of moving
    other = Trial(replace(spec, subject_seed=12345))
    assert not np.array_equal(other.reference.coords, a["result"].reference.coords)


class _Kick(ExoDrive):
    """Applies an absurd hip torque from t = 0.2 s: the simulation must be stopped."""

    def bind(self, model, data, trial):
        super().bind(model, data, trial)
        self.hips = [model.joint(f"exo/hip_{s}").dofadr[0] for s in "lr"]

    def control(self, t):
        if t > 0.2:
            self.data.qfrc_applied[self.hips] = 1e7


def test_divergence_stops_with_time_and_cause():
    spec = TrialSpec(
        protocol="baseline",
        condition="low",
        payload_kg=5.0,
        subject=SUBJECT,
        motion=MotionParams(cycles=1, duration_s=8.0),
    )
    with pytest.raises(DivergenceError, match=r"t=0\.2\d* s: .*(blow-up|non-finite|fell|lost)"):
        Trial(spec, _Kick()).run()


def test_cli_writes_nothing_when_a_trial_diverges(tmp_path, monkeypatch, capsys):
    from exolift.experiments import cli
    from exolift.experiments.trial import run as rt

    def boom(*a, **k):
        raise DivergenceError("t=1.234 s: energy blow-up")

    monkeypatch.setattr(rt, "run_trial", boom)
    out = tmp_path / "trial"
    code = cli.main(["trial", "--protocol", "baseline", "--condition", "no_exo", "--out", str(out)])
    assert code == 2
    assert not out.exists()
    assert "t=1.234 s" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"protocol": "lifting"}, "unknown protocol"),
        ({"condition": "max"}, "unknown condition"),
        ({"payload_kg": 7.0}, "--payload-kg"),
        ({"log_hz": 300.0}, "integer divisor"),
    ],
)
def test_bad_trial_settings_are_one_line_errors(kw, match):
    with pytest.raises(TrialError, match=match) as err:
        TrialSpec(**kw)
    assert "\n" not in str(err.value)
