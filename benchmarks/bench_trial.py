"""Closed-loop trial speed: real-time factor, and closed-loop steps/s against raw mj_step.

Both figures come from one run on one model: the 30 s baseline stoop trial (mean subject,
10 kg, medium assistance with the full controller cascade) is run; then raw ``mj_step`` is
timed on the same compiled model from the same mid-trial state (controls held). The ratio is
closed-loop physics steps per second over raw ones. The trial's physics model has no muscles
(they never act in the trial; static optimisation evaluates them afterwards): the raw rate of
the same scene with them (``raw_mj_step_with_muscles_per_s``) is reported beside it.

:func:`human_rate` times the loop with the human's computed torque at 1 kHz against 250 Hz and
against raw ``mj_step``, interleaved in one process (``human_rate`` in the JSON);
:func:`multirate_rate` the 1 ms loop against the multi-rate SEA at 2 ms (``multirate``).
"""

from __future__ import annotations

import time
from pathlib import Path

import mujoco
import numpy as np

from exolift.benchmarks.common import own_cache


def _raw_rate(model, physics, snapshot, trial_data, steps: int) -> float:
    """Raw ``mj_step`` rate of ``model`` (the muscled twin of ``physics``) from ``snapshot``
    (a state of ``physics``; controls mapped by actuator name, muscles idle)."""
    qpos, qvel, _, ctrl, qfrc_applied, t = snapshot
    d = mujoco.MjData(model)
    d.qpos[:], d.qvel[:], d.qfrc_applied[:], d.time = qpos, qvel, qfrc_applied, t
    for a in range(physics.nu):
        d.ctrl[model.actuator(physics.actuator(a).name).id] = ctrl[a]
    d.eq_active[:] = trial_data.eq_active
    mujoco.mj_forward(model, d)
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, d)
    return steps / (time.perf_counter() - t0)


def human_rate(*, pairs: int = 3, duration_s: float = 8.0, chunk: int = 100) -> dict:
    """The closed loop with the human's computed torque at 1 kHz against 250 Hz, and against
    raw ``mj_step`` of the same model, interleaved: the two trials (the 30 s trial's settings,
    one lift cycle) and raw steps from the 1 kHz trial's mid-trial state advance together in
    chunks of ``chunk`` physics steps, so that a load change on the machine hits all three
    alike; ``pairs`` such runs, medians of the per-run ratios."""
    from dataclasses import replace

    from exolift.experiments.trial.drives import ControllerDrive, make_drive
    from exolift.experiments.trial.engine import Trial
    from exolift.experiments.trial.options import TrialOptions
    from exolift.experiments.trial.spec import TrialSpec
    from exolift.sim.motion import MotionParams

    fast = TrialSpec(
        protocol="baseline",
        condition="medium",
        payload_kg=10.0,
        motion=MotionParams(cycles=1, duration_s=duration_s),
        human_control_hz=1000.0,
    )
    specs = {"1khz": fast, "250hz": replace(fast, human_control_hz=250.0)}
    trials = {}
    for key, spec in specs.items():
        ctl, _ = make_drive(spec, TrialOptions())
        trials[key] = Trial(spec, ControllerDrive(ctl))
    lead = trials["1khz"]
    lead.start()
    sink = lead.sink_m
    m = lead.model
    snapshot = mujoco.MjData(m)
    while not lead.done:
        lead.step()
        if lead.k == lead.n_steps // 2:
            mujoco.mj_copyData(snapshot, m, lead.data)
    raw = mujoco.MjData(m)
    per_step = {"1khz": [], "250hz": [], "raw": []}
    for _ in range(pairs):
        for trial in trials.values():
            trial.start(sink_m=sink)
        raw_s, raw_n = 0.0, 0
        while not lead.done:
            for trial in trials.values():
                for _ in range(chunk):
                    if trial.done:
                        break
                    trial.step()
            mujoco.mj_copyData(raw, m, snapshot)
            t0 = time.perf_counter()
            for _ in range(chunk):
                mujoco.mj_step(m, raw)
            raw_s += time.perf_counter() - t0
            raw_n += chunk
        for key, trial in trials.items():
            per_step[key].append(trial._wall / trial.k)
        per_step["raw"].append(raw_s / raw_n)
    f, s, r = (np.array(per_step[k]) for k in ("1khz", "250hz", "raw"))
    return {
        "duration_s": duration_s,
        "pairs": pairs,
        "chunk_steps": chunk,
        "loop_us_per_step_1khz": float(np.median(f) * 1e6),
        "loop_us_per_step_250hz": float(np.median(s) * 1e6),
        "raw_us_per_step": float(np.median(r) * 1e6),
        "cost_1khz_over_250hz": float(np.median(f / s)),
        "cost_1khz_over_250hz_runs": [float(x) for x in f / s],
        "closed_loop_1khz_over_raw": float(np.median(r / f)),
        "closed_loop_250hz_over_raw": float(np.median(r / s)),
    }


def multirate_rate(*, pairs: int = 3, duration_s: float = 8.0, chunk_s: float = 0.1) -> dict:
    """The closed loop at a 1 ms physics step (the reference) against the multi-rate SEA at 2 ms
    (the rotor and spring on the plant at 1 kHz, controllers/plant.py), interleaved: the two
    trials (the 30 s trial's settings, one lift cycle; the human's update every physics step,
    both logged at 250 Hz, a divisor of both rates) advance together in chunks of ``chunk_s``
    simulated seconds; ``pairs`` such runs, medians. Loop figures count physics steps and
    simulated time per wall second; the tracking figures (the human's joint-angle RMSE, the
    SEA's torque RMSE over every 1 kHz tick) are those of the runs (deterministic)."""
    from exolift.experiments.trial.drives import ControllerDrive, make_drive
    from exolift.experiments.trial.engine import Trial
    from exolift.experiments.trial.options import TrialOptions
    from exolift.experiments.trial.spec import TrialSpec
    from exolift.sim.motion import MotionParams

    specs = {
        key: TrialSpec(
            protocol="baseline",
            condition="medium",
            payload_kg=10.0,
            motion=MotionParams(cycles=1, duration_s=duration_s),
            physics_dt_s=dt,
            log_hz=250.0,
            human_control_hz=1.0 / dt,
        )
        for key, dt in (("1ms", 0.001), ("2ms_multirate", 0.002))
    }
    trials = {}
    for key, spec in specs.items():
        ctl, _ = make_drive(spec, TrialOptions())
        trials[key] = Trial(spec, ControllerDrive(ctl))
    sinks = {}
    wall = {key: [] for key in trials}
    for _ in range(pairs):
        for key, trial in trials.items():
            trial.start(sink_m=sinks.get(key))
            sinks[key] = trial.sink_m
        while not all(t.done for t in trials.values()):
            for trial in trials.values():
                for _ in range(int(round(chunk_s / trial.spec.physics_dt_s))):
                    if trial.done:
                        break
                    trial.step()
        for key, trial in trials.items():
            wall[key].append(trial._wall)
    out = {"duration_s": duration_s, "pairs": pairs, "chunk_s": chunk_s}
    sim_per_s = {}
    for key, trial in trials.items():
        w = float(np.median(wall[key]))
        log = trial.drive.ctl.log_arrays()
        err = log["tau_spring_nm"] - log["tau_ref_nm"]
        sim_per_s[key] = trial.k * trial.spec.physics_dt_s / w
        out[key] = {
            "physics_dt_s": trial.spec.physics_dt_s,
            "loop_steps_per_s": trial.k / w,
            "realtime_factor_loop": sim_per_s[key],
            "loop_us_per_sim_ms": w / (trial.k * trial.spec.physics_dt_s) * 1e3,
            "human_tracking_rmse_rad": float(trial.recorder.tracking_rmse()),
            "sea_tracking_rmse_nm": float(np.sqrt(np.nanmean(err**2))),
        }
    runs = np.array(wall["1ms"]) / np.array(wall["2ms_multirate"])
    out["speedup_2ms_multirate_over_1ms"] = float(np.median(runs))
    out["speedup_runs"] = [float(x) for x in runs]
    return out


def run(*, duration_s: float = 30.0, raw_steps: int = 3000, rate_pairs: int = 3) -> dict:
    import tempfile

    from exolift.experiments.trial import scenario
    from exolift.experiments.trial.calibration import calibration_peaks
    from exolift.experiments.trial.drives import ControllerDrive, make_drive
    from exolift.experiments.trial.engine import Trial
    from exolift.experiments.trial.options import TrialOptions
    from exolift.experiments.trial.run import analyse
    from exolift.experiments.trial.spec import TrialSpec
    from exolift.sim.motion import MotionParams

    cycles = 7 if duration_s >= 30.0 else max(1, int((duration_s - 4.5) / 3.43))
    spec = TrialSpec(
        protocol="baseline",
        condition="medium",
        payload_kg=10.0,
        motion=MotionParams(cycles=cycles, duration_s=duration_s),
    )
    opts = TrialOptions()
    with tempfile.TemporaryDirectory(prefix="exolift-bench-") as tmp, own_cache(Path(tmp) / "c"):
        # the set-up cold (the calibration lifts run: a subject's first trial) whatever the
        # user's cache holds, then warm (read back from the on-disk cache, exolift.cache)
        calibration_peaks.cache_clear()
        t0 = time.perf_counter()
        ctl, calib = make_drive(spec, opts)
        trial = Trial(spec, ControllerDrive(ctl))
        trial.start()
        setup_s = time.perf_counter() - t0
        # as in a new process: the compiled scene and reference motion not memoised either
        calibration_peaks.cache_clear()
        scenario._MODELS.clear()
        scenario._REFERENCES.clear()
        tw = time.perf_counter()
        ctl_w, _ = make_drive(spec, opts)
        Trial(spec, ControllerDrive(ctl_w)).start()
        setup_warm_s = time.perf_counter() - tw
    snapshot = None
    t1 = time.perf_counter()
    while not trial.done:
        trial.step()
        if snapshot is None and trial.time_s >= 0.5 * duration_s:
            snapshot = (
                trial.data.qpos.copy(),
                trial.data.qvel.copy(),
                trial.data.act.copy(),
                trial.data.ctrl.copy(),
                trial.data.qfrc_applied.copy(),
                trial.data.time,
            )
    loop_s = time.perf_counter() - t1
    result = trial.finish()
    t2 = time.perf_counter()
    analyse(result, opts, calib=calib, perception=None, wall0=t0)
    post_s = time.perf_counter() - t2

    m = trial.model
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:], d.act[:], d.ctrl[:], d.qfrc_applied[:], d.time = snapshot
    # the same active grasp and couplings as in the trial at that time
    d.eq_active[:] = trial.data.eq_active
    mujoco.mj_forward(m, d)
    t3 = time.perf_counter()
    for _ in range(raw_steps):
        mujoco.mj_step(m, d)
    raw_s = time.perf_counter() - t3
    # the same scene with the muscles (what the physics model was before they were taken
    # out of it: 34 muscle actuators on wrapping spatial tendons), from the same state
    raw_muscles = _raw_rate(trial.scene.muscle_model, trial.model, snapshot, trial.data, raw_steps)
    steps = result.steps
    closed = steps / loop_s
    raw = raw_steps / raw_s
    return {
        "sim_duration_s": duration_s,
        "physics_dt_s": spec.physics_dt_s,
        "closed_loop_steps_per_s": closed,
        "raw_mj_step_per_s": raw,
        "closed_loop_over_raw": closed / raw,
        "raw_mj_step_with_muscles_per_s": raw_muscles,
        "raw_muscle_free_over_with_muscles": raw / raw_muscles,
        "closed_loop_over_raw_with_muscles": closed / raw_muscles,
        "realtime_factor_physics": steps * spec.physics_dt_s / loop_s,
        "realtime_factor_total": steps * spec.physics_dt_s / (setup_s + loop_s + post_s),
        "realtime_factor_total_warm": steps * spec.physics_dt_s / (setup_warm_s + loop_s + post_s),
        "setup_s": setup_s,
        "setup_warm_s": setup_warm_s,
        "loop_s": loop_s,
        "analysis_s": post_s,
        "frames": int(len(result.log["time_s"])),
        "static_opt_frames_per_s": float(len(result.log["time_s"]) / max(post_s, 1e-9)),
        "finite": bool(np.isfinite(d.qpos).all()),
        "human_rate": human_rate(pairs=rate_pairs) if rate_pairs else None,
        "multirate": multirate_rate(pairs=rate_pairs) if rate_pairs else None,
        "validation_vision": validation_run() if rate_pairs else None,
    }


def validation_run(*, perception: str = "vision") -> dict:
    """A whole validation trial with vision (the mean subject, adaptive assistance): its
    real-time factor, imports excepted (set-up, loop and analysis, the calibration cache
    cold), and the pipeline's own wall time per frame as it runs in the trial (median over
    all frames taken, and by kind: skipped by the frustum test, rendered and detected,
    rendered and classified; ``perception.pipeline.VisionPipeline.frame_wall_s``)."""
    import tempfile

    from exolift.experiments.trial.calibration import calibration_peaks
    from exolift.experiments.trial.options import TrialOptions
    from exolift.experiments.trial.run import analyse, prepare_trial
    from exolift.experiments.trial.spec import TrialSpec

    spec = TrialSpec(protocol="validation", condition="adaptive")
    opts = TrialOptions(perception=perception)
    with tempfile.TemporaryDirectory(prefix="exolift-bench-") as tmp, own_cache(Path(tmp) / "c"):
        calibration_peaks.cache_clear()
        t0 = time.perf_counter()
        trial, vision, calib = prepare_trial(spec, opts)
        t1 = time.perf_counter()
        with vision:
            result = trial.run()
        t2 = time.perf_counter()
        run = analyse(result, opts, calib=calib, perception=vision, wall0=t0)
        t3 = time.perf_counter()
    sim_s = float(result.log["time_s"][-1])
    pipe = getattr(vision, "vision", vision)  # (fused: the vision pipeline inside)
    wall = np.asarray(pipe.frame_wall_s) * 1e3
    kinds = np.asarray(pipe.frame_kinds)
    out = {
        "perception": perception,
        "sim_duration_s": sim_s,
        "setup_s": t1 - t0,
        "loop_s": t2 - t1,
        "analysis_s": t3 - t2,
        "realtime_factor_total": sim_s / (t3 - t0),
        "realtime_factor_loop": sim_s / (t2 - t1),
        "perception_s": float(wall.sum() / 1e3),
        "perception_share_of_loop": float(wall.sum() / 1e3 / (t2 - t1)),
        "frames": int(wall.size),
        "frame_ms_median": float(np.median(wall)),
        "frame_ms_mean": float(wall.mean()),
        "lifts_right_before_onset": run["summary"]["perception"]["accuracy"],
    }
    for kind in ("skipped", "rendered", "classified"):
        sel = wall[kinds == kind]
        out[f"frames_{kind}"] = int(sel.size)
        out[f"frame_{kind}_ms_median"] = float(np.median(sel)) if sel.size else None
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
