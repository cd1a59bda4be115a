"""A campaign's tables (``results.parquet``, ``decisions.parquet``) and the analysis on top."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from exolift.errors import ExoliftError
from exolift.experiments.campaign.design import ASSISTANCE, CampaignError
from exolift.experiments.campaign.state import (
    load_campaign,
    one_line,
    trial_complete,
    write_json_atomic,
)
from exolift.vocabulary import PAYLOAD_CLASSES

#: The paper's muscles and their groups (results.parquet keeps these).
MUSCLE_GROUPS = {
    "esl_l": "back",
    "esl_r": "back",
    "esi_l": "back",
    "esi_r": "back",
    "bf_l": "leg",
    "bf_r": "leg",
    "rf_l": "leg",
    "rf_r": "leg",
}


#: Assumed lever arms (fraction of stature) and contact areas for the interaction estimates.
CUFF_LEVER_PER_HEIGHT = 0.125  # thigh cuff below the hip axis, ~0.22 m at 1.76 m


FRAME_LEVER_PER_HEIGHT = 0.20  # chest pad above the hip axis, ~0.35 m at 1.76 m


CUFF_AREA_M2 = 0.012  # one thigh cuff, 12 x 10 cm


PAD_AREA_M2 = 0.015  # chest pad, 15 x 10 cm


def _window_mask(t: np.ndarray, cycles: list[dict]) -> np.ndarray:
    m = np.zeros(len(t), bool)
    for c in cycles:
        m |= (t >= c["start_s"]) & (t < c["end_s"])
    return m


def interaction_measures(ts, summary: dict, mask: np.ndarray) -> dict[str, float]:
    """The response model's measures over ``mask`` (the lifting cycles).

    Strap forces are the trial's logged coupling-constraint forces (``cuff_force_l/r_n``,
    ``chest_force_n``; older trial folders without them fall back to |hip torque| / lever);
    pressure = force / contact area,
    interaction power = hip torque x (-trunk flexion rate) (negative while the human flexes
    against the assistance), misalignment 0 (the default exoskeleton fit), motion deviation =
    RMS tracking error. All over ``mask`` (the lifting cycles).
    """
    h = float(summary["subject"]["height_m"])
    t = ts["time_s"].to_numpy(float)
    if not mask.any():
        mask = np.ones(len(t), bool)
    tau = ts["exo_hip_torque_nm"].to_numpy(float)
    tau = np.where(np.isfinite(tau), tau, 0.0)
    th = ts["trunk_flexion_rad"].to_numpy(float)
    dth = np.gradient(th, t) if len(t) > 1 else np.zeros_like(th)
    if "cuff_force_l_n" in ts and "chest_force_n" in ts:
        cuff = np.maximum(
            ts["cuff_force_l_n"].to_numpy(float), ts["cuff_force_r_n"].to_numpy(float)
        )
        frame = ts["chest_force_n"].to_numpy(float)
    else:
        cuff = np.abs(tau) / (CUFF_LEVER_PER_HEIGHT * h)
        frame = np.abs(tau) / (FRAME_LEVER_PER_HEIGHT * h)
    power = tau * (-dth)
    pw = power[mask]
    tot = float(np.sum(np.abs(pw)))
    neg = float(np.sum(np.abs(pw[pw < 0])))
    err = ts["tracking_error_rad"].to_numpy(float)[mask] if "tracking_error_rad" in ts else None
    return {
        "cuff_force_peak_n": float(cuff[mask].max()),
        "cuff_force_mean_n": float(cuff[mask].mean()),
        "frame_force_peak_n": float(frame[mask].max()),
        "frame_force_mean_n": float(frame[mask].mean()),
        "pressure_peak_kpa": float(
            max(cuff[mask].max() / CUFF_AREA_M2, frame[mask].max() / PAD_AREA_M2) / 1000.0
        ),
        "hip_misalignment_m": 0.0,
        "negative_power_fraction": neg / tot if tot > 0 else 0.0,
        "motion_deviation_rad": float(np.sqrt(np.mean(err**2))) if err is not None else 0.0,
    }


def _nan(v) -> float:
    return float("nan") if v is None else float(v)


def trial_rows(trial_id: str, summary: dict, ts, subject_id: str) -> list[dict]:
    """results.parquet rows of one trial (before the reductions)."""
    m = summary["metrics"]
    proto, cond = summary["protocol"], summary["condition"]
    cycles = m.get("lift_cycles", [])
    common = {
        "trial_id": trial_id,
        "subject_id": subject_id,
        "protocol": proto,
        "condition": cond,
        "assistance": ASSISTANCE.get(cond, float("nan")),
        "l5s1_moment_peak_nm": _nan(m.get("l5s1_moment_peak_nm")),
        "exo_hip_torque_peak_nm": _nan(m.get("exo_hip_torque_peak_nm")),
        "sea_tracking_rmse_nm": _nan(m.get("sea_tracking_rmse_nm")),
    }
    rows = []
    t = ts["time_s"].to_numpy(float) if ts is not None else None
    if proto == "baseline":
        groups = [(float(summary["payload_kg"]), cycles)]
    else:
        mass = {b["id"]: float(b["mass_kg"]) for b in summary["boxes"]}
        groups = [
            (kg, [c for c in cycles if mass.get(c["box"]) == kg])
            for kg in sorted(set(mass.values()))
        ]
    for kg, cyc in groups:
        mask = _window_mask(t, cyc) if t is not None else None
        meas = interaction_measures(ts, summary, mask) if ts is not None else {}
        for muscle, group in MUSCLE_GROUPS.items():
            if muscle not in m["emg"]:
                continue
            col = f"emg_{muscle}"
            if proto == "validation" and ts is not None and col in ts and mask.any():
                x = ts[col].to_numpy(float)[mask]
                mean, peak, src = float(x.mean()), float(x.max()), "lifting cycles of the box"
            else:
                mean, peak = float(m["emg"][muscle]["mean"]), float(m["emg"][muscle]["peak"])
                src = m.get("emg_window", "trial")
            rows.append(
                {
                    **common,
                    "payload_kg": kg,
                    "muscle": muscle,
                    "muscle_group": group,
                    "mean": mean,
                    "peak": peak,
                    "n_cycles": len(cyc),
                    "emg_window": src,
                    **meas,
                }
            )
    return rows


def decision_rows(trial_id: str, summary: dict, subject_id: str) -> list[dict]:
    """decisions.parquet rows: one per lift of an adaptive trial with perception."""
    per = summary.get("perception")
    if not per:
        return []
    cls = {
        b["id"]: PAYLOAD_CLASSES[int(b["class"])] for b in summary.get("boxes", []) if "class" in b
    }
    decs = per.get("decisions", [])
    rows = []
    for c in summary["metrics"].get("lift_cycles", []):
        box = c["box"]
        mine = [
            d
            for d in decs
            if d["box_id"] == box
            and d.get("lift_onset_s") is not None
            and abs(d["lift_onset_s"] - c["onset_s"]) < 1e-3
        ]
        on_time = [d for d in mine if d["decided_at_s"] <= c["onset_s"]]
        d = (on_time or mine or [None])[-1]
        true = cls.get(box) or (PAYLOAD_CLASSES[d["true_class"]] if d else None)
        rows.append(
            {
                "subject_id": subject_id,
                "trial_id": trial_id,
                "box_id": box,
                "true_class": true,
                "predicted_class": None
                if d is None
                else PAYLOAD_CLASSES[int(d["predicted_class"])]
                if 0 <= int(d["predicted_class"]) < 3
                else None,
                "decided_at_s": None if d is None else float(d["decided_at_s"]),
                "lift_onset_s": float(c["onset_s"]),
                "correct_before_onset": bool(d is not None and d["correct_before_onset"]),
            }
        )
    return rows


def _done_trials(out: Path) -> list[tuple[str, str, Path]]:
    """(trial_id, subject_id, folder) of every complete trial, sorted by id."""
    trials = out / "trials"
    try:
        meta = load_campaign(out).get("trials", {})
    except CampaignError:
        meta = {}
    found = []
    if trials.is_dir():
        for p in sorted(trials.iterdir()):
            if p.name.startswith(".") or not trial_complete(p):
                continue
            sid = meta.get(p.name, {}).get("subject_id")
            if sid is None:
                sid = json.loads((p / "summary.json").read_text())["subject"]["id"]
            found.append((p.name, str(sid), p))
    return found


def build_results(out: str | Path) -> list[Path]:
    """Write ``results.parquet`` (and ``decisions.parquet`` where decisions exist) from the
    complete trial folders; rows without a no_exo reference are dropped (reported)."""
    import pandas as pd

    from exolift.experiments.analysis import stats
    from exolift.experiments.analysis.report import _write_parquet_atomic

    out = Path(out)
    rows, decs = [], []
    for tid, sid, folder in _done_trials(out):
        summary = json.loads((folder / "summary.json").read_text())
        tsp = folder / "timeseries.parquet"
        ts = pd.read_parquet(tsp) if tsp.exists() else None
        rows += trial_rows(tid, summary, ts, sid)
        decs += decision_rows(tid, summary, sid)
    if not rows:
        raise CampaignError(f"{out}: no finished trials to build results.parquet from")
    df = pd.DataFrame(rows)
    keys = ["subject_id", "protocol", "payload_kg"]
    ref = df[df["condition"] == "no_exo"][keys].drop_duplicates()
    have = df.merge(ref.assign(_ref=True), on=keys, how="left")["_ref"].fillna(False).to_numpy(bool)
    dropped = sorted(set(df.loc[~have, "trial_id"]))
    df = df[have].reset_index(drop=True)
    if df.empty:
        raise CampaignError(f"{out}: no trial has a finished no_exo reference; nothing to compare")
    df = stats.reductions_vs_noexo(df)
    lead = [
        "trial_id",
        "subject_id",
        "protocol",
        "condition",
        "assistance",
        "payload_kg",
        "muscle",
        "muscle_group",
        "mean",
        "peak",
        "reduction_mean_pct",
        "reduction_peak_pct",
    ]
    df = df[lead + [c for c in df.columns if c not in lead]]
    df = df.sort_values(["trial_id", "payload_kg", "muscle"], kind="stable").reset_index(drop=True)
    written = [_write_parquet_atomic(out / "results.parquet", df)]
    if decs:
        written.append(_write_parquet_atomic(out / "decisions.parquet", pd.DataFrame(decs)))
    if dropped:
        write_json_atomic(
            out / "results_notes.json",
            {"dropped_without_no_exo_reference": dropped},
        )
    else:
        (out / "results_notes.json").unlink(missing_ok=True)
    return written


def build_and_analyse(
    out: str | Path, *, seed: int | None = None, rebuild: bool = True
) -> list[Path]:
    """results.parquet (rebuilt, or only if missing with ``rebuild=False``), then
    ``analyse_campaign`` and ``write_report``."""
    from exolift.experiments.analysis.report import analyse_campaign, write_report

    out = Path(out)
    if seed is None:
        try:
            seed = int(load_campaign(out).get("design", {}).get("seed", 0))
        except CampaignError:
            seed = 0
    written = []
    if rebuild or not (out / "results.parquet").exists():
        written += build_results(out)
    for name in ("questionnaire.parquet", "preferences.parquet"):
        p = out / name
        # tables the response model made for a previous results table are stale now
        if rebuild and p.exists() and _is_model_table(p):
            p.unlink()
    try:
        written += analyse_campaign(out, seed=seed, virtual=True)
        written += write_report(out)
    except ExoliftError:
        raise
    except Exception as exc:  # noqa: BLE001 - a numerical failure deep in a fit: one line
        raise CampaignError(f"the analysis of {out} failed: {one_line(exc)}") from exc
    return written


def _is_model_table(path: Path) -> bool:
    import pandas as pd

    try:
        df = pd.read_parquet(path, columns=["source"])
    except Exception:  # noqa: BLE001 - no source column: not ours, keep it
        return False
    return len(df) == 0 or set(df["source"].astype(str)) == {"model"}
