"""Golden closed-loop trials: full 200 Hz traces of every condition and of a limits scenario.

Regenerate every golden file (after a change of the controller's or the physics' behaviour made
on purpose; then review and commit the diff of tests/golden/):

    .venv/bin/python -m tests.golden_trial --write

``--write CASE ...`` regenerates only the cases named; without ``--write`` it compares a fresh
run with the stored files and prints what differs (the same check as tests/test_golden.py).

The cases (:data:`CASES`): the mean subject (1.76 m, 72 kg), seed 7, 10 kg,

* ``baseline_low`` / ``baseline_medium`` / ``baseline_strong``: the baseline protocol, one
  stoop lift in 8 s, at each assistance level;
* ``validation_static`` / ``validation_adaptive``: one round of the validation protocol (the
  three boxes, 5 / 10 / 15 kg, walked to, lifted, carried back), the oracle perception, so the
  adaptive trial runs the light, medium and heavy levels; a brisk motion (50 bpm, 1.6 m/s,
  0.5 s lead-in) keeps it short;
* ``limits``: baseline, strong, with a stiffer law (k_theta 45 Nm/rad, k_v 12 Nm s^2/rad^2)
  and ``k_pyl = 1`` (the ``payload_gain`` ablation), so the command exceeds the 30 Nm torque
  limit and the 300 Nm/s rate limit, and the motor derated to 30 % for 1 s from 3 s into the
  lift: the PID hits the 12 A current limit, the monitors fire and the watchdog ramps down.

Each file ``tests/golden/<case>.npz`` holds every series of :data:`SERIES` at the trial's
200 Hz (float64, compressed) and the summary metrics of :data:`METRICS` (``metrics``, JSON).
tests/test_golden.py compares a fresh run with 1e-4 relative tolerance plus 1e-4 of each
series' range, and names the series and the first time where they differ.

The tolerance does not absorb a change of rounding. Measured when the human's drive moved to
compiled kernels (issue 15; its dot products sum in another order, 2e-11 relative at most per
tick): a 1e-15 relative change of the tracking gain ``kp`` alone moves ``motor_current_a`` by
up to 1.3 A and ``tau_spring_nm`` by 0.1 Nm from ~5.7 s into ``baseline_low``, as large as
the kernels' change did. The likely amplifiers are the plant's discrete parts: the encoders'
quantisation (a last-bit difference flips a count), Coulomb friction's sign and the
watchdog's ramp timing (``validation_static``'s ramp starts one tick earlier, 5.4 Nm of
``tau_cmd_nm`` at that tick). The law's own series (``tau_cmd_nm``, the estimates) move only
where such an event shifts. So the files hold one machine's arithmetic: regenerate them
after a change of rounding too (and say so in the commit).
"""

from __future__ import annotations

import argparse
import functools
import io
import json
import sys
from pathlib import Path

import numpy as np

GOLDEN_DIR = Path(__file__).with_name("golden")
#: Relative tolerance, and tolerance as a fraction of a series' range (max - min).
REL_TOL = 1e-4
RANGE_TOL = 1e-4

#: The recorded 200 Hz series compared in full: the controller's columns (the estimates with
#: the derivative estimate, the law's command, k_pyl, the torque reference after the safety
#: layer, the watchdog scale, the SEA loop's signals) and the physics they drive.
SERIES = (
    "time_s",
    "theta_est_rad",
    "dtheta_est_rad_s",
    "ddtheta_est_rad_s2",
    "tau_cmd_nm",
    "k_pyl",
    "tau_adj_nm",
    "tau_ref_limited_nm",
    "watchdog_scale",
    "tau_spring_nm",
    "motor_current_a",
    "dob_estimate_nm",
    "payload_class_est",
    "exo_hip_torque_nm",
    "l5s1_moment_nm",
    "hip_moment_l_nm",
    "trunk_flexion_rad",
    "act_esl_l",
    "act_bf_r",
    "emg_esl_l",
)
#: Summary metrics stored beside the traces.
METRICS = (
    "l5s1_moment_peak_nm",
    "exo_hip_torque_peak_nm",
    "sea_tracking_rmse_nm",
)


def _cases() -> dict:
    from exolift.controllers.faults import FaultSpec
    from exolift.controllers.law import LawParams
    from exolift.sim.motion import MotionParams

    one_lift = MotionParams(cycles=1, duration_s=8.0)
    one_round = MotionParams(rounds=1, bpm=50.0, walk_speed_m_s=1.6, lead_in_s=0.5)
    limits = {
        "law": LawParams(k_theta=45.0, k_v=12.0),
        "ablations": ("payload_gain",),
        "faults": (FaultSpec("motor", "derate", 3.0, 1.0, 0.3),),
    }
    return {
        "baseline_low": ("baseline", "low", one_lift, {}),
        "baseline_medium": ("baseline", "medium", one_lift, {}),
        "baseline_strong": ("baseline", "strong", one_lift, {}),
        "validation_static": ("validation", "static", one_round, {"perception": "oracle"}),
        "validation_adaptive": ("validation", "adaptive", one_round, {"perception": "oracle"}),
        "limits": ("baseline", "strong", one_lift, limits),
    }


CASES = (
    "baseline_low",
    "baseline_medium",
    "baseline_strong",
    "validation_static",
    "validation_adaptive",
    "limits",
)


def path(case: str) -> Path:
    return GOLDEN_DIR / f"{case}.npz"


@functools.lru_cache(maxsize=len(CASES))
def run_case(case: str) -> dict:
    """The case's trial (memoised: tests/test_limits_closed_loop.py reuses the ``limits``
    run): ``{"timeseries", "summary"}`` as :func:`run_trial` returns them."""
    from exolift.experiments.trial.options import TrialOptions
    from exolift.experiments.trial.run import run_trial
    from exolift.experiments.trial.spec import TrialSpec
    from exolift.sim.anthropometry import Subject

    protocol, condition, motion, opts = _cases()[case]
    spec = TrialSpec(
        protocol=protocol,
        condition=condition,
        payload_kg=10.0,
        subject=Subject(height_m=1.76, mass_kg=72.0, id="golden"),
        seed=7,
        motion=motion,
    )
    return run_trial(spec, TrialOptions(**opts))


def record(case: str) -> dict:
    """What is stored for ``case``: ``{"series": {name: float64 array}, "metrics": {...}}``."""
    run = run_case(case)
    ts, summary = run["timeseries"], run["summary"]
    m = summary["metrics"]
    metrics = {k: float(m[k]) for k in METRICS}
    metrics["emg_esl_l_mean"] = float(m["emg"]["esl_l"]["mean"])
    metrics["emg_esl_l_peak"] = float(m["emg"]["esl_l"]["peak"])
    for level, k in summary["controller"]["k_pyl"].items():
        metrics[f"k_pyl_{level}"] = float(k)
    series = {k: np.asarray(ts[k], dtype=np.float64) for k in SERIES}
    return {"series": series, "metrics": metrics}


def write(case: str) -> Path:
    rec = record(case)
    GOLDEN_DIR.mkdir(exist_ok=True)
    buf = io.BytesIO()
    np.savez_compressed(buf, metrics=np.array(json.dumps(rec["metrics"])), **rec["series"])
    p = path(case)
    tmp = p.with_suffix(".tmp")
    tmp.write_bytes(buf.getvalue())
    tmp.replace(p)
    return p


def load(case: str) -> dict:
    p = path(case)
    if not p.is_file():
        raise FileNotFoundError(
            f"golden file {p} is missing; regenerate it: .venv/bin/python -m tests.golden_trial "
            "--write"
        )
    with np.load(p) as z:
        metrics = json.loads(str(z["metrics"]))
        series = {k: z[k] for k in z.files if k != "metrics"}
    return {"series": series, "metrics": metrics}


def tolerance(stored: np.ndarray) -> np.ndarray:
    """Per-sample tolerance: REL_TOL x |value| + RANGE_TOL x the series' range (max - min; its
    largest magnitude for a constant series, 1e-12 for an all-zero one)."""
    finite = stored[np.isfinite(stored)]
    span = float(finite.max() - finite.min()) if finite.size else 0.0
    if span == 0.0:
        span = float(np.abs(finite).max()) if finite.size else 0.0
    return REL_TOL * np.abs(stored) + RANGE_TOL * span + 1e-12


def differences(case: str, fresh: dict, stored: dict) -> list[str]:
    """One line per series or metric that differs (empty: the run matches its golden file)."""
    out = []
    fs, ss = fresh["series"], stored["series"]
    t = ss.get("time_s")
    for name in sorted(set(fs) ^ set(ss)):
        where = "the golden file" if name in ss else "the fresh run"
        out.append(f"{case}: series {name} is only in {where}")
    for name in [k for k in SERIES if k in fs and k in ss]:
        a, b = np.asarray(fs[name], float), np.asarray(ss[name], float)
        if a.shape != b.shape:
            out.append(f"{case}: {name} has {a.size} samples, the golden file {b.size}")
            continue
        err = np.abs(a - b)
        same_nan = np.isnan(a) & np.isnan(b)
        bad = ~same_nan & ~(err <= tolerance(b))
        if bad.any():
            i = int(np.argmax(bad))
            when = f"t = {t[i]:.3f} s" if t is not None and t.shape == b.shape else f"sample {i}"
            worst = int(np.nanargmax(np.where(bad, err, -1.0)))
            out.append(
                f"{case}: {name} differs first at {when} (fresh {a[i]:.9g}, golden {b[i]:.9g}); "
                f"{int(bad.sum())} of {b.size} samples out of tolerance, the worst "
                f"{err[worst]:.3g} at {t[worst] if t is not None else worst:.3f} s"
            )
    for key, value in stored["metrics"].items():
        got = fresh["metrics"].get(key)
        if got is None or not abs(got - value) <= REL_TOL * abs(value) + 1e-9:
            out.append(f"{case}: metric {key} = {got!r}, golden {value!r}")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--write", action="store_true", help="regenerate the golden files")
    p.add_argument("cases", nargs="*", metavar="CASE", help=f"of {', '.join(CASES)} (default all)")
    args = p.parse_args(argv)
    cases = args.cases or list(CASES)
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        p.error(f"unknown case {unknown[0]!r}; choose from {', '.join(CASES)}")
    bad = []
    for case in cases:
        if args.write:
            print(f"wrote {write(case)}")
        else:
            diff = differences(case, record(case), load(case))
            bad += diff
            print(f"{case}: {'differs' if diff else 'matches'}")
    for line in bad:
        print(line)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
