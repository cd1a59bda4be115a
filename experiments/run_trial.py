"""``exolift trial``: one trial from settings to ``summary.json`` and ``timeseries.parquet``.

Pipeline: build the scene and the subject's reference motion -> calibrate the payload gains
(calibration lifts at 5 and 15 kg) -> run the closed loop (experiments/trial.py) with the drive
of the condition (no exoskeleton, the controller cascade, or a prescribed ideal hip torque) and
the perception source -> static optimisation over the logged frames -> the EMG proxy -> metrics
-> files, written atomically (a trial that diverges or fails writes nothing).
"""

from __future__ import annotations

import json
import math
import platform
import time
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import mujoco
import numpy as np

from exolift.controllers.cascade import CONTRACT_COLUMNS, ExoController
from exolift.controllers.imu import ImuConfig
from exolift.controllers.law import (
    MEDIUM_FRACTION_BASELINE,
    MEDIUM_FRACTION_VALIDATION,
    LawParams,
    PayloadGains,
    assistance_torque,
    calibrate_payload_gains,
    policy_for_condition,
)
from exolift.experiments.io import atomic_dir
from exolift.experiments.muscles import emg_proxy, solve_trial
from exolift.experiments.trial import (
    ExoDrive,
    PrescribedHipTorque,
    Trial,
    TrialError,
    TrialResult,
    TrialSpec,
)
from exolift.sim.anthropometry import Subject
from exolift.sim.boxes import load_catalogue
from exolift.sim.human import muscle_names
from exolift.sim.motion import MotionParams, baseline_reference

#: Muscles the paper measured (the contract's minimum).
PAPER_MUSCLES = ("esl_l", "esl_r", "esi_l", "esi_r", "bf_l", "bf_r", "rf_l", "rf_r")
PERCEPTION_MODES = ("oracle", "vision", "confusion")
ABLATIONS = ("dob", "velocity_term", "payload_gain", "sea")
#: The paper's offline confusion matrix is not published; this one reproduces its reported
#: per-class precision roughly (rows: true light/medium/heavy) for ``--perception confusion``.
DEFAULT_CONFUSION = ((0.85, 0.12, 0.03), (0.12, 0.76, 0.12), (0.03, 0.11, 0.86))


@dataclass
class TrialOptions:
    """Everything about a trial beyond the protocol, condition, payload, subject and seed.

    Loaded from ``--config FILE.toml`` sections ``[motion]``, ``[law]``, ``[imu]``,
    ``[perception]`` and ``[trial]`` (keys as the fields below and of MotionParams/LawParams).
    """

    perception: str = "oracle"
    perception_latency_s: float = 0.1
    perception_jitter_s: float = 0.0
    perception_dropout: float = 0.0
    confusion_matrix: tuple = DEFAULT_CONFUSION
    ablations: tuple[str, ...] = ()
    drive: str = "controller"  # or "prescribed": ideal hip torque, peak_nm * sin(trunk flexion)
    prescribed_peak_nm: float = 20.0
    motion: MotionParams = field(default_factory=MotionParams)
    law: LawParams = field(default_factory=LawParams)
    imu_noise: bool = True
    physics_dt_s: float = 0.001
    log_hz: float = 200.0
    video: bool = False
    rerun: bool = False
    held_out_boxes: bool = False  # validation: boxes of the held-out types and layouts
    video_fps: float = 30.0
    video_size: tuple[int, int] = (640, 480)

    def __post_init__(self) -> None:
        if self.perception not in PERCEPTION_MODES:
            raise TrialError(
                f"unknown perception {self.perception!r}; use one of {', '.join(PERCEPTION_MODES)}"
            )
        bad = [a for a in self.ablations if a not in ABLATIONS]
        if bad:
            raise TrialError(f"unknown ablation {bad[0]!r}; use any of {', '.join(ABLATIONS)}")
        if self.drive not in ("controller", "prescribed"):
            raise TrialError(f"unknown drive {self.drive!r}; use controller or prescribed")


def load_config(path: str | Path, base: TrialOptions | None = None) -> TrialOptions:
    """Options from a TOML file (unknown sections or keys are errors that name them)."""
    path = Path(path)
    if not path.is_file():
        raise TrialError(f"config file {path} does not exist; pass an existing --config FILE.toml")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise TrialError(f"config file {path} is not valid TOML ({exc}); fix its syntax") from exc
    opts = base or TrialOptions()
    known = {f.name for f in fields(TrialOptions)}
    changes: dict = {}
    for section, table in raw.items():
        if section == "motion":
            changes["motion"] = _replace_checked(opts.motion, table, "motion", path)
        elif section == "law":
            changes["law"] = _replace_checked(opts.law, table, "law", path)
        elif section in ("trial", "perception", "imu"):
            for k, v in table.items():
                key = (
                    k if section == "trial" else f"{section}_{k}" if section == "perception" else k
                )
                if section == "perception" and k == "mode":
                    key = "perception"
                if section == "imu" and k == "noise":
                    key = "imu_noise"
                if key not in known:
                    raise TrialError(f"{path}: unknown key {k!r} in [{section}]")
                changes[key] = tuple(v) if isinstance(v, list) else v
        else:
            raise TrialError(
                f"{path}: unknown section [{section}]; use motion, law, imu, perception or trial"
            )
    return replace(opts, **changes)


def _replace_checked(obj, table: dict, section: str, path: Path):
    names = {f.name for f in fields(obj)}
    for k in table:
        if k not in names:
            raise TrialError(
                f"{path}: unknown key {k!r} in [{section}]; known: {', '.join(sorted(names))}"
            )
    return replace(obj, **table)


# ---------------------------------------------------------------------------------------------
# The controller drive


class ControllerDrive(ExoDrive):
    """The controller cascade driving the SEA (or the ideal source with ``--ablate sea``),
    fed the payload class by a perception source (adaptive) or by none (static levels)."""

    columns = CONTRACT_COLUMNS

    def __init__(self, controller: ExoController, perception=None) -> None:
        self.ctl = controller
        self.perception = perception
        self._class = -1
        self._after_release = False

    def bind(self, model, data, trial) -> None:
        super().bind(model, data, trial)
        self.ctl.reset()
        self.ctl.bind(model)

    def control(self, t: float) -> None:
        if self.perception is not None:
            target = self.trial.reference.target_at(t)
            # the box is put down: the latch ends, and stays off until the subject heads for
            # the next box (it must not latch on the box it just put down)
            if self.trial.just_released:
                self._after_release = True
            elif target is not None:
                self._after_release = False
            k = self.perception.update(
                t,
                self.data,
                target_box=None if target is None else f"box_{target}",
                box_released=self._after_release,
            )
            if k != self._class:
                self._class = k
                self.ctl.set_payload_class(k)
        self.ctl.step_mujoco(self.model, self.data)

    def payload_class_est(self) -> int:
        return self._class

    def log(self) -> dict[str, float]:
        c = self.ctl
        return {
            "theta_est_rad": c.theta,
            "dtheta_est_rad_s": c.thd,
            "ddtheta_est_rad_s2": c.thdd,
            "tau_cmd_nm": c.tau_cmd,
            "k_pyl": c.k_pyl,
            "tau_adj_nm": c.tau_adj,
            "tau_spring_nm": c.tau_spring,
            "motor_current_a": c.motor_current,
            "dob_estimate_nm": c.dob_estimate,
            "tau_ref_nm": c.tau_ref,
        }

    def parameters(self) -> dict:
        return self.ctl.parameters()

    def faults(self) -> list[dict]:
        return list(self.ctl.faults)


# ---------------------------------------------------------------------------------------------
# Calibration


def calibration_peaks(subject: Subject, law: LawParams, *, seed: int) -> tuple[float, float]:
    """Peak ``tau_cmd`` (k_pyl = 1) of the subject's calibration lifts at 5 and 15 kg.

    The calibration lifts are the subject's own baseline lifts (one cycle each, its motion
    seed) with the law evaluated on the true trunk tilt and its derivatives: the controller
    output a perfect IMU would give. The payload changes the motion through the balance.
    """
    cat = load_catalogue()
    types, _ = cat.split(held_out=False)
    peaks = []
    for payload in (5.0, 15.0):
        layout = cat.layout(cat.layouts_for(payload, held_out=False)[0])
        ref, _ = baseline_reference(
            subject,
            box_type=cat.box_type(types[0]),
            box_mass_kg=layout.payload_kg,
            params=MotionParams(cycles=1, duration_s=8.0),
            rng=np.random.default_rng([seed, 1]),
        )
        t = ref.times
        c, cd, cdd = ref._spline(t), ref._d1(t), ref._d2(t)
        theta, thd, thdd = c[:, 4] + c[:, 5], cd[:, 4] + cd[:, 5], cdd[:, 4] + cdd[:, 5]
        tau = [assistance_torque(a, b, g, law) for a, b, g in zip(theta, thd, thdd, strict=True)]
        peaks.append(float(np.max(tau)))
    return peaks[0], peaks[1]


# ---------------------------------------------------------------------------------------------
# Running and writing


def make_drive(spec: TrialSpec, opts: TrialOptions):
    """The drive and the calibration record for a condition."""
    if not spec.exo:
        return None, None
    if opts.drive == "prescribed":
        return PrescribedHipTorque(opts.prescribed_peak_nm), None
    # a subject is calibrated once: its targets and lifts depend on the subject, not the trial
    rng = np.random.default_rng([spec.motion_seed, 3])
    peak5, peak15 = calibration_peaks(spec.subject, opts.law, seed=spec.motion_seed)
    frac = MEDIUM_FRACTION_BASELINE if spec.protocol == "baseline" else MEDIUM_FRACTION_VALIDATION
    calib = calibrate_payload_gains(peak5, peak15, rng=rng, medium_fraction=frac)
    gains: PayloadGains = calib.gains
    policy = policy_for_condition(spec.condition, gains)
    imu = ImuConfig() if opts.imu_noise else ImuConfig.ideal()
    ctl = ExoController(
        opts.law,
        physics_dt=spec.physics_dt_s,
        ablations=opts.ablations,
        imu_config=imu,
        seed=int(np.random.default_rng([spec.seed, 4]).integers(2**31)),
        payload_gains=gains,
        policy=policy,
    )
    return ctl, calib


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
    return analyse(result, opts, calib=calib, perception=perception, wall0=wall0)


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
    for i, name in enumerate(names):
        ts[f"act_{name}"] = sol.activations[:, i]
    for i, name in enumerate(names):
        ts[f"emg_{name}"] = envelope[:, i]
    res_rms = np.sqrt(np.mean(sol.reserves_nm**2, axis=0))
    from exolift.experiments.muscles import SO_JOINTS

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
        "versions": versions(),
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


def versions() -> dict:
    import importlib.metadata as md

    out = {
        "python": platform.python_version(),
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
    }
    try:
        out["exolift"] = md.version("exolift")
    except md.PackageNotFoundError:  # pragma: no cover
        out["exolift"] = "dev"
    return out


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating | float):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    return x


def write_trial(out: str | Path, run: dict, *, extra_files=None) -> list[Path]:
    """Write ``summary.json`` and ``timeseries.parquet`` (and extras) atomically into ``out``."""
    import pandas as pd

    with atomic_dir(out) as tmp:
        (tmp / "summary.json").write_text(json.dumps(_jsonable(run["summary"]), indent=2))
        pd.DataFrame(run["timeseries"]).to_parquet(tmp / "timeseries.parquet", index=False)
        if extra_files is not None:
            extra_files(tmp, run)
        names = sorted(p.name for p in tmp.iterdir())
    return [Path(out) / n for n in names]
