"""Synthetic campaign tables with planted effects, for tests and for trying the report.

Not a simulation and not a model of people: back EMG reduction is planted as
``8 + 5 A + 2 P + u_subject`` in the baseline (A, P normalised) and ``6 + 2 P + u_subject
(+ adaptive_gain)`` in the validation, plus noise; measures grow linearly with assistance.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from exolift.experiments.analysis.stats import reductions_vs_noexo
from exolift.vocabulary import CONDITIONS_BY_PROTOCOL, PAYLOAD_CLASSES, PAYLOADS_KG

MUSCLES = ("esl_l", "esl_r", "esi_l", "esi_r", "bf_l", "bf_r", "rf_l", "rf_r")


def group(m: str) -> str:
    return "back" if m.startswith("es") else "leg"


def synthetic_results(
    n_subjects: int = 6,
    seed: int = 0,
    adaptive_gain: float = 8.0,
    protocols=("baseline", "validation"),
) -> pd.DataFrame:
    """A results.parquet-shaped table; back reduction rises with assistance and payload."""
    rng = np.random.default_rng(seed)
    rows = []
    levels = {"low": -1.0, "medium": 0.0, "strong": 1.0}
    for s in range(n_subjects):
        sid = f"s{s:02d}"
        u = rng.normal(0, 4)
        base_act = {m: 0.1 + 0.05 * rng.random() for m in MUSCLES}
        for proto in protocols:
            conds = CONDITIONS_BY_PROTOCOL[proto]
            for cond in conds:
                kgs = PAYLOADS_KG
                for kg in kgs if proto == "baseline" else [None]:
                    tid = f"{proto}-{sid}-{cond}" + (f"-{kg:g}" if kg else "")
                    for kg2 in [kg] if kg else list(kgs):
                        p = (kg2 - 10) / 5
                        if cond == "no_exo":
                            a, red_back = np.nan, 0.0
                        elif proto == "baseline":
                            a = levels[cond]
                            red_back = 8 + 5 * a + 2 * p + u
                        else:
                            a = -1.0 if cond == "static" else np.nan
                            red_back = 6 + 2 * p + u + (adaptive_gain if cond == "adaptive" else 0)
                        force = 0 if cond == "no_exo" else 60 + 30 * (0 if np.isnan(a) else a)
                        for m in MUSCLES:
                            red = (
                                red_back
                                if group(m) == "back"
                                else (red_back / 2 - 5 * max(a, 0) if not np.isnan(a) else 1)
                            )
                            if cond != "no_exo":
                                red = red + rng.normal(0, 3)
                            mean0 = base_act[m] * (1 + 0.05 * kg2)
                            mean = mean0 * (1 - red / 100)
                            rows.append(
                                {
                                    "trial_id": tid,
                                    "subject_id": sid,
                                    "protocol": proto,
                                    "condition": cond,
                                    "assistance": a,
                                    "payload_kg": kg2,
                                    "muscle": m,
                                    "muscle_group": group(m),
                                    "mean": mean,
                                    "peak": 3 * mean,
                                    "cuff_force_peak_n": force,
                                    "cuff_force_mean_n": force / 3,
                                    "frame_force_peak_n": force * 0.7,
                                    "frame_force_mean_n": force * 0.25,
                                    "pressure_peak_kpa": force / 6,
                                    "hip_misalignment_m": 0.01,
                                    "negative_power_fraction": 0.1,
                                    "motion_deviation_rad": 0.03,
                                }
                            )
    return reductions_vs_noexo(pd.DataFrame(rows))


def synthetic_decisions(n_subjects: int = 6, seed: int = 0, p_correct: float = 0.8):
    rng = np.random.default_rng(seed)
    cls = PAYLOAD_CLASSES
    rows = []
    for s in range(n_subjects):
        for r in range(3):
            for c in cls:
                ok = rng.random() < p_correct
                pred = c if ok else cls[(cls.index(c) + rng.integers(1, 3)) % 3]
                rows.append(
                    {
                        "subject_id": f"s{s:02d}",
                        "trial_id": f"validation-s{s:02d}",
                        "box_id": f"{c}{r}",
                        "true_class": c,
                        "predicted_class": pred,
                        "decided_at_s": 1.0,
                        "lift_onset_s": 2.0,
                        "correct_before_onset": pred == c,
                    }
                )
    return pd.DataFrame(rows)
