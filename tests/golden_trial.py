"""The golden closed-loop trial: a few seconds of stoop lifting by the mean subject with strong
assistance and a fixed seed. Its key outputs are stored in tests/golden/baseline_strong.json;
tests/test_golden.py compares a fresh run against them, so any change of the controller's (or
the physics') behaviour fails until the golden file is refreshed on purpose:

    .venv/bin/python -m tests.golden_trial --write

(then review the diff of tests/golden/baseline_strong.json and commit it with the change).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

GOLDEN = Path(__file__).with_name("golden") / "baseline_strong.json"
#: Times (s) at which the time series are sampled for the golden file.
SAMPLE_TIMES = (0.5, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 5.0, 6.0, 7.0)
SERIES = (
    "theta_est_rad",
    "dtheta_est_rad_s",
    "tau_cmd_nm",
    "k_pyl",
    "tau_adj_nm",
    "tau_spring_nm",
    "motor_current_a",
    "dob_estimate_nm",
    "exo_hip_torque_nm",
    "l5s1_moment_nm",
    "hip_moment_l_nm",
    "act_esl_l",
    "act_bf_r",
)


def golden_run() -> dict:
    from exolift.experiments.trial.options import TrialOptions
    from exolift.experiments.trial.run import run_trial
    from exolift.experiments.trial.spec import TrialSpec
    from exolift.sim.anthropometry import Subject
    from exolift.sim.motion import MotionParams

    spec = TrialSpec(
        protocol="baseline",
        condition="strong",
        payload_kg=10.0,
        subject=Subject(height_m=1.76, mass_kg=72.0, id="golden"),
        seed=7,
        motion=MotionParams(cycles=1, duration_s=8.0),
    )
    run = run_trial(spec, TrialOptions())
    ts, m = run["timeseries"], run["summary"]["metrics"]
    idx = [int(np.searchsorted(ts["time_s"], t)) for t in SAMPLE_TIMES]
    return {
        "metrics": {
            "l5s1_moment_peak_nm": m["l5s1_moment_peak_nm"],
            "exo_hip_torque_peak_nm": m["exo_hip_torque_peak_nm"],
            "sea_tracking_rmse_nm": m["sea_tracking_rmse_nm"],
            "emg_esl_l_mean": m["emg"]["esl_l"]["mean"],
            "emg_esl_l_peak": m["emg"]["esl_l"]["peak"],
            "emg_bf_r_mean": m["emg"]["bf_r"]["mean"],
            "k_pyl_heavy": run["summary"]["controller"]["k_pyl"]["heavy"],
        },
        "samples": {k: [float(ts[k][i]) for i in idx] for k in SERIES},
        "times_s": list(SAMPLE_TIMES),
    }


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--write", action="store_true", help="refresh the golden file")
    args = p.parse_args()
    out = golden_run()
    if args.write:
        GOLDEN.parent.mkdir(exist_ok=True)
        GOLDEN.write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {GOLDEN}")
    else:
        print(json.dumps(out, indent=2))
