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
from exolift.experiments.trial.calibration import PROBE_K_PYL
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


def run_trial(
    spec: TrialSpec, opts: TrialOptions | None = None, *, progress=None, observers=()
) -> dict:
    """Run a trial; returns a dict with ``summary``, ``timeseries`` (columns) and ``result``.

    ``observers``: objects with :class:`Trial`'s hooks, added to the trial (not to the
    calibration lifts)."""
    opts = opts or TrialOptions()
    wall0 = time.perf_counter()
    trial, perception, calib = prepare_trial(spec, opts, observers=observers)
    if perception is not None:
        with perception:
            result = trial.run(progress=progress)
    else:
        result = trial.run(progress=progress)
    run = analyse(result, opts, calib=calib, perception=perception, wall0=wall0)
    check_summary(run["summary"])
    check_timeseries(run["timeseries"])
    return run


def prepare_trial(spec: TrialSpec, opts: TrialOptions, *, observers=()):
    """The trial of :func:`run_trial` with its drive, before it runs: ``(trial, perception,
    calib)``; ``perception`` (None unless an adaptive trial with the controller) is to be
    opened around ``trial.run()``."""
    ctl, calib = make_drive(spec, opts)
    trial = Trial(spec, None, observers=observers)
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
    return trial, perception, calib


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
    heads = dict(
        head=opts.perception_head,
        detector=opts.perception_detector,
        opacity_gate=opts.perception_opacity_gate,
    )
    if opts.perception in ("reactive", "fused"):
        from exolift.perception.fusion import FusedPerception

        vision = pp.VisionPipeline(model, **kw, **heads) if opts.perception == "fused" else None
        return FusedPerception(
            model, vision, seed=int(np.random.default_rng([seed, 7]).integers(2**31))
        )
    return pp.VisionPipeline(model, **kw, **heads)


def analyse(result: TrialResult, opts: TrialOptions, *, calib, perception, wall0: float) -> dict:
    spec = result.spec
    log = dict(result.log)
    n = len(log["time_s"])
    names = muscle_names()
    sol = solve_trial(result.model, result.qpos, result.qvel, result.joint_torques)
    cycles = [(c.start_s, c.end_s) for c in result.reference.cycles]
    emg_cycles = cycles if spec.protocol == "validation" else None
    # one MVC and EMG carrier per subject and muscle (paired normalisation across conditions)
    emg_summary, envelope = emg_proxy(
        sol.activations,
        spec.log_hz,
        names,
        seed=spec.seed,
        cycles=emg_cycles,
        subject_seed=spec.motion_seed,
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
        "exo_hip_torque_peak_per_lift_nm": _per_lift_peaks(
            log["time_s"], log["exo_hip_torque_nm"], result.reference.cycles
        ),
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
            "method": (
                "peak hip torque delivered in closed loop per unit k_pyl (measured at the probe "
                f"k_pyl = {PROBE_K_PYL:g}) in the subject's own 5 and 15 kg calibration lifts"
            ),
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


def _per_lift_peaks(t: np.ndarray, torque: np.ndarray, cycles) -> list[float]:
    """The peak delivered hip torque (Nm) of each lifting cycle, from its descent to its end."""
    out = []
    for c in cycles:
        inside = (t >= c.start_s) & (t <= c.end_s)
        out.append(float(np.max(torque[inside])) if inside.any() else float("nan"))
    return out


#: How soon after lift-off the right level must be in force (issue 13: the reactive estimate
#: confirms or corrects the level within the first ~200 ms of the lift).
LEVEL_DEADLINE_S = 0.2


def _strip(name):
    return None if name is None else str(name).removeprefix("box_")


def perception_summary(perception, result: TrialResult, opts: TrialOptions) -> dict:
    """Decisions with the lift they preceded, scored honestly (issue 13).

    Each decision belongs to the lift of its ``box_id`` (the box then lifted) that ends after
    it. Per lift, the decision **in force at onset** is its latest one decided at or before the
    onset; only it can be ``correct_before_onset``, and only when it was taken on that box
    (``seen_box == box_id``), did not abstain, and its class is right. Reported separately:
    selection accuracy (lifts whose decision in force was taken on the lifted box),
    classification accuracy (of those, with a class, the class right), their product, the
    abstentions, and the fraction of lifts where the right level was in force from
    ``LEVEL_DEADLINE_S`` after lift-off (the box in the hands) to the lift's end.
    """
    from exolift.vocabulary import payload_class as class_of

    cycles = list(result.reference.cycles)
    decisions = []
    owner = []  # index of the lift each decision belongs to (None: none)
    for dec in perception.decisions:
        box = _strip(dec.get("box_id")) or ""
        t = float(dec["decided_at_s"])
        i = next((k for k, c in enumerate(cycles) if c.box == box and c.end_s >= t), None)
        onset = None if i is None else cycles[i].onset_s
        entry = {
            "box_id": box,
            "seen_box": _strip(dec.get("seen_box")),
            "abstained": bool(dec.get("abstained", False)),
            "source": dec.get("source", dec.get("mode", opts.perception)),
            "true_class": int(dec["true_class"]),
            "predicted_class": int(dec["predicted_class"]),
            "decided_at_s": round(t, 4),
            "lift_onset_s": None if onset is None else round(onset, 4),
            "in_force_at_onset": False,
            "correct_before_onset": False,
        }
        for key in (
            "distance_m",
            "frames_averaged",
            "redecision",
            "agreement",
            "vision_class",
            "mass_kg",
            "abstain_reason",
            "p_opaque",
        ):
            if key in dec:
                entry[key] = dec[key]
        if "probabilities" in dec:
            entry["probabilities"] = [round(float(p), 4) for p in dec["probabilities"]]
        if "payload_mass_reactive_kg" in dec:
            entry["payload_mass_reactive_kg"] = round(float(dec["payload_mass_reactive_kg"]), 3)
            entry["reactive_class"] = int(dec["reactive_class"])
            entry["fused_class"] = int(dec["fused_class"])
            entry["lift_off_s"] = round(float(dec["lift_off_s"]), 4)
        decisions.append(entry)
        owner.append(i)
    in_force: dict[int, int] = {}
    for j, (d, i) in enumerate(zip(decisions, owner, strict=True)):
        if i is not None and d["decided_at_s"] <= cycles[i].onset_s + 1e-9:
            in_force[i] = j  # decisions come in time order: the latest on-time one wins
    for j in in_force.values():
        d = decisions[j]
        d["in_force_at_onset"] = True
        d["correct_before_onset"] = bool(
            d["seen_box"] == d["box_id"]
            and not d["abstained"]
            and d["predicted_class"] == d["true_class"]
        )
    n_lifts = len(cycles)
    final = [decisions[j] for j in in_force.values()]
    n_correct = sum(d["correct_before_onset"] for d in final)
    on_box = [d for d in final if d["seen_box"] == d["box_id"]]
    classed = [d for d in on_box if not d["abstained"]]
    sel_acc = len(on_box) / n_lifts if n_lifts else None
    cls_acc = (
        sum(d["predicted_class"] == d["true_class"] for d in classed) / len(classed)
        if classed
        else None
    )
    levels = _levels_after_lift_off(result, cycles, class_of)
    from exolift.sim.boxes import load_catalogue

    shell = load_catalogue().translucent_of(getattr(result, "boxes", None) or ())
    by_lift = {i: decisions[j] for i, j in in_force.items()}

    def shell_score(translucent: bool) -> tuple[int, float | None]:
        lifts = [i for i, c in enumerate(cycles) if shell.get(c.box) is translucent]
        ok = 0
        for i in lifts:
            d = by_lift.get(i)
            if d is None:
                continue
            if translucent:
                ok += d["correct_before_onset"]
            else:  # no class sent on the lifted box, or the right one
                ok += d["seen_box"] == d["box_id"] and (d["abstained"] or d["correct_before_onset"])
        return len(lifts), (ok / len(lifts) if lifts else None)

    n_translucent, translucent_acc = shell_score(True)
    n_opaque, opaque_ok = shell_score(False)
    held = [lv["right_from_deadline"] for lv in levels if lv["lift_off_s"] is not None]
    return {
        "mode": opts.perception,
        "latency_s": opts.perception_latency_s,
        "head": opts.perception_head,
        "detector": opts.perception_detector,
        "decisions": decisions,
        "lifts": n_lifts,
        "accuracy": n_correct / n_lifts if n_lifts else None,
        "selection_accuracy": sel_acc,
        "classification_accuracy": cls_acc,
        "selection_x_classification": None
        if sel_acc is None or cls_acc is None
        else sel_acc * cls_acc,
        "decisions_on_lifted_box": sum(d["seen_box"] == d["box_id"] for d in decisions),
        "n_decisions": len(decisions),
        "abstentions": sum(d["abstained"] for d in decisions),
        "abstained_at_onset": sum(d["abstained"] for d in final),
        "lifts_without_decision": n_lifts - len(final),
        "translucent_lifts": n_translucent,
        "translucent_accuracy": translucent_acc,
        "opaque_lifts": n_opaque,
        "opaque_abstained_or_right": opaque_ok,
        "right_level_by_deadline_fraction": sum(held) / len(held) if held else None,
        "level_deadline_s": LEVEL_DEADLINE_S,
        "lift_levels": levels,
        "frames_processed": int(perception.frames_processed),
    }


def _levels_after_lift_off(result: TrialResult, cycles, class_of) -> list[dict]:
    """Per lift: lift-off (first logged tick with the box in the hands), its true class, and
    whether the class in force was right from ``LEVEL_DEADLINE_S`` after it to the lift's end."""
    log = result.log
    t = np.asarray(log["time_s"])
    held = np.asarray(log["box_in_hands_kg"])
    est = np.asarray(log["payload_class_est"])
    out = []
    for c in cycles:
        win = np.nonzero((t >= c.start_s) & (t <= c.end_s) & (held > 0))[0]
        if not win.size:
            out.append({"box": c.box, "lift_off_s": None, "right_from_deadline": None})
            continue
        i0 = int(win[0])
        true = class_of(float(held[i0]))
        after = (t >= t[i0] + LEVEL_DEADLINE_S - 1e-9) & (t <= c.end_s)
        wrong = np.nonzero(after & (est != true))[0]
        lift = np.nonzero((t >= t[i0]) & (t <= c.end_s))[0]
        bad = lift[est[lift] != true]
        if not bad.size:
            since = float(t[i0])
        elif bad[-1] < lift[-1]:
            since = float(t[bad[-1] + 1])
        else:
            since = None  # wrong at the lift's end
        out.append(
            {
                "box": c.box,
                "lift_off_s": round(float(t[i0]), 4),
                "true_class": int(true),
                "right_from_deadline": bool(after.any() and not wrong.size),
                "right_level_from_s": None if since is None else round(since, 4),
            }
        )
    return out


def _check_finite(summary: dict, ts: dict) -> None:
    for key in ("l5s1_moment_nm", "hip_moment_l_nm", "trunk_flexion_rad"):
        if not np.all(np.isfinite(ts[key])):
            from exolift.errors import DivergenceError

            raise DivergenceError(f"non-finite {key} in the trial's results; nothing written")
