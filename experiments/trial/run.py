"""``exolift trial``: one trial from settings to ``summary.json`` and ``timeseries.parquet``.

Pipeline: build the scene and the subject's reference motion -> calibrate the payload gains
(calibration lifts at 5 and 15 kg) -> run the closed loop (:mod:`.engine`) with the drive
of the condition (no exoskeleton, the controller cascade, or a prescribed ideal hip torque) and
the perception source -> static optimisation over the logged frames -> the EMG proxy -> metrics
-> files, written atomically (a trial that diverges or fails writes nothing).
"""

from __future__ import annotations

import time
from dataclasses import asdict

import numpy as np

from exolift.controllers.cascade import ExoController
from exolift.experiments.biomechanics.muscles import emg_proxy, solve_trial
from exolift.experiments.trial.drives import (
    ControllerDrive,
    make_drive,
)
from exolift.experiments.trial.engine import Trial, TrialResult
from exolift.experiments.trial.options import TrialOptions
from exolift.experiments.trial.recorder import KINEMATICS_COLUMNS
from exolift.experiments.trial.schema import SCHEMA_VERSION, check_summary, check_timeseries
from exolift.experiments.trial.spec import TrialSpec
from exolift.provenance import provenance
from exolift.sim.human import muscle_names


def run_trial(spec: TrialSpec, opts: TrialOptions | None = None, *, progress=None) -> dict:
    """Run a trial; returns a dict with ``summary``, ``timeseries`` (columns) and ``result``."""
    opts = opts or TrialOptions()
    wall0 = time.perf_counter()
    ctl, calib = make_drive(spec, opts)
    trial = Trial(spec, None)
    perception = None
    if isinstance(ctl, ExoController):
        if spec.condition == "adaptive":
            perception = _perception(trial.model, opts, spec.seed)
        drive = ControllerDrive(ctl, perception)
    elif ctl is not None:
        drive = ctl
    else:
        drive = None
    if drive is not None:
        trial.drive = drive
    if perception is not None:
        with perception:
            result = trial.run(progress=progress)
    else:
        result = trial.run(progress=progress)
    run = analyse(result, opts, calib=calib, perception=perception, wall0=wall0)
    check_summary(run["summary"])
    check_timeseries(run["timeseries"])
    return run


def _perception(model, opts: TrialOptions, seed: int):
    from exolift.perception import pipeline as pp

    kw = dict(
        latency_s=opts.perception_latency_s,
        jitter_s=opts.perception_jitter_s,
        dropout_prob=opts.perception_dropout,
        seed=int(np.random.default_rng([seed, 5]).integers(2**31)),
    )
    if opts.perception == "oracle":
        return pp.OraclePerception(model, **kw)
    if opts.perception == "confusion":
        return pp.ConfusionPerception(model, opts.confusion_matrix, **kw)
    return pp.VisionPipeline(model, **kw)


def analyse(result: TrialResult, opts: TrialOptions, *, calib, perception, wall0: float) -> dict:
    spec = result.spec
    log = dict(result.log)
    n = len(log["time_s"])
    names = muscle_names()
    sol = solve_trial(result.model, result.qpos, result.qvel, result.joint_torques)
    cycles = [(c.start_s, c.end_s) for c in result.reference.cycles]
    emg_cycles = cycles if spec.protocol == "validation" else None
    emg_summary, envelope = emg_proxy(
        sol.activations, spec.log_hz, names, seed=spec.seed, cycles=emg_cycles
    )
    ts: dict[str, np.ndarray] = {}
    ts["time_s"] = log["time_s"]
    ts["trunk_flexion_rad"] = log["trunk_flexion_rad"]
    nan = np.full(n, np.nan)
    for col in ControllerDrive.columns:
        ts[col] = log.get(col, nan.copy())
    if "tau_adj_nm" in log and "tau_cmd_nm" not in log:  # prescribed drive
        ts["tau_adj_nm"] = log["tau_adj_nm"]
    ts["exo_hip_torque_nm"] = log["exo_hip_torque_nm"]
    for k in (
        "l5s1_moment_nm",
        "hip_moment_l_nm",
        "hip_moment_r_nm",
        "knee_moment_l_nm",
        "knee_moment_r_nm",
    ):
        ts[k] = log[k]
    for k in ("exo_l5s1_moment_nm", "exo_hip_moment_l_nm", "exo_hip_moment_r_nm"):
        ts[k] = log[k]
    for k in ("belt_force_n", "chest_force_n", "cuff_force_l_n", "cuff_force_r_n"):
        ts[k] = log[k]
    ts["box_in_hands_kg"] = log["box_in_hands_kg"]
    ts["hand_load_n"] = log["hand_load_n"]
    ts["payload_class_est"] = log["payload_class_est"].astype(np.int8)
    ts["lift_phase"] = log["lift_phase"].astype(np.int8)
    ts["tracking_error_rad"] = log["tracking_error_rad"]
    ts["residual_force_n"] = log["residual_force_n"]
    ts["residual_moment_nm"] = log["residual_moment_nm"]
    ts.update({k: log[k] for k in KINEMATICS_COLUMNS})  # joint coordinates, pelvis, GRF, box
    for i, name in enumerate(names):
        ts[f"act_{name}"] = sol.activations[:, i]
    for i, name in enumerate(names):
        ts[f"emg_{name}"] = envelope[:, i]
    res_rms = np.sqrt(np.mean(sol.reserves_nm**2, axis=0))
    from exolift.experiments.biomechanics.muscles import SO_JOINTS

    sea_rmse = None
    if "tau_ref_nm" in log and "sea" not in opts.ablations:
        err = log["tau_spring_nm"] - log["tau_ref_nm"]
        sea_rmse = float(np.sqrt(np.nanmean(err**2)))
    metrics = {
        "emg": emg_summary,
        "emg_window": "lifting cycles" if emg_cycles else "whole trial",
        "l5s1_moment_peak_nm": float(np.max(log["l5s1_moment_nm"])),
        "l5s1_moment_mean_nm": float(np.mean(log["l5s1_moment_nm"])),
        "hip_moment_peak_nm": float(np.max(log["hip_moment_l_nm"] + log["hip_moment_r_nm"])),
        "exo_hip_torque_peak_nm": float(np.max(log["exo_hip_torque_nm"])),
        "exo_l5s1_moment_peak_nm": float(np.max(log["exo_l5s1_moment_nm"])),
        "sea_tracking_rmse_nm": sea_rmse,
        "tracking_rmse_rad": result.tracking_rmse_rad,
        "residual": result.residual,
        "reserves_rms_nm": {j: float(r) for j, r in zip(SO_JOINTS, res_rms, strict=True)},
        "static_opt_converged_fraction": sol.converged_fraction,
        "static_opt_moment_error_max_nm": float(
            np.max(np.abs(sol.muscle_moments_nm + sol.reserves_nm - sol.moments_nm))
        ),
        "reserve_saturated_fraction": float(np.mean(log["reserve_saturated"])),
        "hand_load_peak_n": float(np.max(log["hand_load_n"])),
        "lift_cycles": [
            {
                "box": c.box,
                "start_s": round(c.start_s, 4),
                "onset_s": round(c.onset_s, 4),
                "end_s": round(c.end_s, 4),
            }
            for c in result.reference.cycles
        ],
    }
    drive = result.drive
    controller = drive.parameters() if drive is not None else {}
    if calib is not None:
        controller["calibration"] = {
            "target_low_nm": calib.target_low_nm,
            "target_strong_nm": calib.target_strong_nm,
            "peak_5kg_nm": calib.peak_5kg_nm,
            "peak_15kg_nm": calib.peak_15kg_nm,
            "medium_fraction": calib.medium_fraction,
            "method": "law on the true trunk tilt of the subject's own 5 and 15 kg lifts",
        }
    summary = {
        "schema_version": SCHEMA_VERSION,
        "protocol": spec.protocol,
        "condition": spec.condition,
        "seed": spec.seed,
        "subject": {
            "id": spec.subject.id,
            "height_m": spec.subject.height_m,
            "mass_kg": spec.subject.mass_kg,
            "sex": spec.subject.sex,
        },
        "motion": asdict(spec.motion),
        "controller": controller,
        "metrics": metrics,
        "faults": (drive.faults() if drive is not None else []),
        "grasps": result.grasp_log,
        "realtime_factor": result.realtime_factor,
        "wall_s": {"physics": result.wall_s, "total": time.perf_counter() - wall0},
        "rates_hz": {"physics": 1.0 / spec.physics_dt_s, "log": spec.log_hz},
        "versions": provenance(),
    }
    if spec.protocol == "baseline":
        summary["payload_kg"] = spec.payload_kg
        summary["box"] = result.boxes[0]
    else:
        summary["boxes"] = result.boxes
    if perception is not None:
        summary["perception"] = perception_summary(perception, result, opts)
    _check_finite(summary, ts)
    return {"summary": summary, "timeseries": ts, "result": result, "muscles": sol}


def perception_summary(perception, result: TrialResult, opts: TrialOptions) -> dict:
    """Decisions with the lift they preceded; a decision counts only if right before onset."""
    decisions = []
    cycles = list(result.reference.cycles)
    for dec in perception.decisions:
        box = (dec.get("box_id") or "").removeprefix("box_")
        t = dec["decided_at_s"]
        onset = next((c.onset_s for c in cycles if c.box == box and c.end_s >= t), None)
        correct = bool(
            onset is not None and t <= onset and dec["predicted_class"] == dec["true_class"]
        )
        decisions.append(
            {
                "box_id": box,
                "true_class": int(dec["true_class"]),
                "predicted_class": int(dec["predicted_class"]),
                "decided_at_s": round(float(t), 4),
                "lift_onset_s": None if onset is None else round(onset, 4),
                "correct_before_onset": correct,
            }
        )
    n_lifts = len(cycles)
    n_correct = sum(d["correct_before_onset"] for d in decisions)
    return {
        "mode": opts.perception,
        "latency_s": opts.perception_latency_s,
        "decisions": decisions,
        "lifts": n_lifts,
        "accuracy": n_correct / n_lifts if n_lifts else None,
        "frames_processed": int(perception.frames_processed),
    }


def _check_finite(summary: dict, ts: dict) -> None:
    for key in ("l5s1_moment_nm", "hip_moment_l_nm", "trunk_flexion_rad"):
        if not np.all(np.isfinite(ts[key])):
            from exolift.errors import DivergenceError

            raise DivergenceError(f"non-finite {key} in the trial's results; nothing written")
