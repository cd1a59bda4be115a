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
from exolift.validate import shown
from exolift.vocabulary import CONDITIONS, PAYLOAD_CLASSES, PAYLOADS_KG, PROTOCOLS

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
    from exolift.sim.boxes import load_catalogue

    shell = load_catalogue().translucent_of(summary.get("boxes", []))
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
        # the camera's own decision in force at onset: the decision itself in vision mode;
        # with fused (or reactive) perception the insoles' class replaces it at lift-off, so
        # the vision pipeline (the paper's measured quantity) is scored on its own too
        vis = [x for x in on_time if x.get("source") == "vision"]
        v = vis[-1] if vis else None
        v_class = None
        if v is not None and 0 <= int(v["predicted_class"]) < 3:
            v_class = PAYLOAD_CLASSES[int(v["predicted_class"])]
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
                "seen_box": None if d is None else d.get("seen_box"),
                "abstained": bool(d is not None and d.get("abstained", False)),
                "abstain_reason": None if d is None else d.get("abstain_reason"),
                "translucent": shell.get(box),
                "source": None if d is None else d.get("source"),
                "vision_predicted_class": v_class,
                "vision_decided_at_s": None if v is None else float(v["decided_at_s"]),
                "vision_seen_box": None if v is None else v.get("seen_box"),
                "vision_abstained": bool(v is not None and v.get("abstained", False)),
                "vision_abstain_reason": None if v is None else v.get("abstain_reason"),
                "vision_correct_before_onset": bool(
                    v is not None
                    and v.get("seen_box") == box
                    and not v.get("abstained", False)
                    and v_class is not None
                    and v_class == true
                ),
            }
        )
    return rows


class TrialFolderError(CampaignError):
    """A finished-looking trial folder whose files do not hold what a trial writes."""


def _finite(where: str, value, *, none_ok: bool = False) -> None:
    if value is None and none_ok:
        return
    if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
        raise TrialFolderError(f"{where} is {shown(value)}, not a finite number")


def check_summary(summary, path: Path | str) -> dict:
    """``summary`` (a trial's ``summary.json``) if it holds what :func:`trial_rows` and
    :func:`decision_rows` read; else a one-line :class:`TrialFolderError` naming ``path`` and
    what is wrong."""
    try:
        _check_summary(summary)
    except TrialFolderError as exc:
        raise TrialFolderError(
            f"{path}: {exc}; redo the trial (exolift campaign --resume)"
        ) from None
    return summary


def _controller_condition(s: dict) -> bool:
    """A condition named after a user controller (``package.module:Factory``): the trial's
    summary names the same controller."""
    ctl = s.get("controller")
    return (
        isinstance(s["condition"], str)
        and ":" in s["condition"]
        and isinstance(ctl, dict)
        and ctl.get("name") == s["condition"]
    )


def _check_summary(s) -> None:
    if not isinstance(s, dict):
        raise TrialFolderError(f"holds {type(s).__name__}, not a JSON object")
    for key in ("protocol", "condition", "subject", "metrics"):
        if key not in s:
            raise TrialFolderError(f"lacks {key!r}")
    if s["protocol"] not in PROTOCOLS:
        raise TrialFolderError(f"protocol {shown(s['protocol'])} is not baseline or validation")
    if s["condition"] not in CONDITIONS and not _controller_condition(s):
        raise TrialFolderError(f"condition {shown(s['condition'])} is not a known condition")
    subj = s["subject"]
    if not isinstance(subj, dict) or not isinstance(subj.get("id"), str):
        raise TrialFolderError("subject.id is missing")
    _finite("subject.height_m", subj.get("height_m"))
    m = s["metrics"]
    if not isinstance(m, dict):
        raise TrialFolderError("metrics is not an object")
    emg = m.get("emg")
    if not isinstance(emg, dict) or not emg:
        raise TrialFolderError("metrics.emg is missing or empty")
    for muscle, v in emg.items():
        if not isinstance(v, dict):
            raise TrialFolderError(f"metrics.emg.{muscle} is not an object")
        for stat in ("mean", "peak"):
            _finite(f"metrics.emg.{muscle}.{stat}", v.get(stat))
    for key in ("l5s1_moment_peak_nm", "exo_hip_torque_peak_nm", "sea_tracking_rmse_nm"):
        _finite(f"metrics.{key}", m.get(key), none_ok=True)
    cycles = m.get("lift_cycles", [])
    if not isinstance(cycles, list):
        raise TrialFolderError("metrics.lift_cycles is not a list")
    for i, c in enumerate(cycles):
        if not isinstance(c, dict) or not isinstance(c.get("box"), str):
            raise TrialFolderError(f"metrics.lift_cycles[{i}] lacks its box")
        for key in ("start_s", "onset_s", "end_s"):
            _finite(f"metrics.lift_cycles[{i}].{key}", c.get(key))
    if s["protocol"] == "baseline":
        if s.get("payload_kg") not in PAYLOADS_KG or isinstance(s.get("payload_kg"), bool):
            raise TrialFolderError(f"payload_kg {shown(s.get('payload_kg'))} is not 5, 10 or 15")
    else:
        boxes = s.get("boxes")
        if not isinstance(boxes, list) or not boxes:
            raise TrialFolderError("boxes is missing or empty")
        for i, b in enumerate(boxes):
            if not isinstance(b, dict) or not isinstance(b.get("id"), str):
                raise TrialFolderError(f"boxes[{i}] lacks its id")
            _finite(f"boxes[{i}].mass_kg", b.get("mass_kg"))
            if "class" in b and b["class"] not in range(len(PAYLOAD_CLASSES)):
                raise TrialFolderError(f"boxes[{i}].class {shown(b['class'])} is not 0, 1 or 2")
    per = s.get("perception")
    if per:
        if not isinstance(per, dict) or not isinstance(per.get("decisions", []), list):
            raise TrialFolderError("perception.decisions is not a list")
        for i, d in enumerate(per.get("decisions", [])):
            where = f"perception.decisions[{i}]"
            if not isinstance(d, dict) or not isinstance(d.get("box_id"), str):
                raise TrialFolderError(f"{where} lacks its box_id")
            _finite(f"{where}.decided_at_s", d.get("decided_at_s"))
            _finite(f"{where}.lift_onset_s", d.get("lift_onset_s"), none_ok=True)
            for key in ("predicted_class", "true_class"):
                v = d.get(key)
                if isinstance(v, bool) or not isinstance(v, int):
                    raise TrialFolderError(f"{where}.{key} is {shown(v)}, not a class index")


#: Columns of timeseries.parquet that the results read (the rest is optional).
TIMESERIES_NEEDED = ("time_s", "trunk_flexion_rad", "exo_hip_torque_nm")


def read_summary(folder: Path) -> dict:
    """A trial folder's ``summary.json``, checked (:func:`check_summary`)."""
    path = folder / "summary.json"
    try:
        summary = json.loads(path.read_text())
    except FileNotFoundError:
        raise TrialFolderError(
            f"{path} is missing; redo the trial (exolift campaign --resume)"
        ) from None
    except (OSError, ValueError) as exc:
        raise TrialFolderError(
            f"{path} is not readable JSON ({one_line(exc)}); redo the trial "
            "(exolift campaign --resume)"
        ) from None
    return check_summary(summary, path)


def read_timeseries(folder: Path):
    """A trial folder's ``timeseries.parquet`` (None if absent), checked for the columns the
    results read and a finite, increasing time."""
    import pandas as pd

    path = folder / "timeseries.parquet"
    if not path.exists():
        return None
    try:
        ts = pd.read_parquet(path)
    except Exception as exc:  # noqa: BLE001 - pyarrow raises several kinds on a corrupt file
        raise TrialFolderError(
            f"{path} is not a readable parquet file ({one_line(exc)}); redo the trial "
            "(exolift campaign --resume)"
        ) from None
    missing = [c for c in TIMESERIES_NEEDED if c not in ts.columns]
    if missing:
        raise TrialFolderError(f"{path} lacks columns {', '.join(missing)}; redo the trial")
    t = ts["time_s"].to_numpy(float)
    if len(t) == 0 or not np.isfinite(t).all() or (np.diff(t) < 0).any():
        raise TrialFolderError(f"{path}: time_s is empty, not finite or decreasing; redo the trial")
    return ts


def trial_problem(folder: Path) -> str | None:
    """Why ``folder`` does not hold a usable finished trial (None: it does)."""
    try:
        read_summary(folder)
        read_timeseries(folder)
    except TrialFolderError as exc:
        return str(exc)
    return None


def missing_trials(out: str | Path) -> tuple[list[str], int]:
    """(ids of the planned trials whose folder is not finished, number planned) of a campaign
    folder; ``([], 0)`` without ``campaign.json`` (nothing is known to be planned)."""
    from exolift.experiments.campaign.design import CampaignDesign, plan

    out = Path(out)
    if not (out / "campaign.json").exists():
        return [], 0
    meta = load_campaign(out)
    if not isinstance(meta, dict) or not isinstance(meta.get("design"), dict):
        raise CampaignError(f"{out / 'campaign.json'} has no design; is it a campaign folder?")
    try:
        design = CampaignDesign.from_dict(meta["design"])
    except (ExoliftError, TypeError) as exc:
        raise CampaignError(f"{out / 'campaign.json'}: bad design ({exc})") from None
    ids = [t.trial_id for t in plan(design)]
    missing = [tid for tid in ids if not trial_complete(out / "trials" / tid)]
    return missing, len(ids)


def _done_trials(out: Path) -> list[tuple[str, str, Path]]:
    """(trial_id, subject_id, folder) of every complete trial, sorted by id."""
    trials = out / "trials"
    try:
        meta = load_campaign(out).get("trials", {})
    except (CampaignError, AttributeError):
        meta = {}
    found = []
    if trials.is_dir():
        for p in sorted(trials.iterdir()):
            if p.name.startswith(".") or not trial_complete(p):
                continue
            entry = meta.get(p.name) if isinstance(meta, dict) else None
            sid = entry.get("subject_id") if isinstance(entry, dict) else None
            if sid is None:
                sid = read_summary(p)["subject"]["id"]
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
        summary = read_summary(folder)
        ts = read_timeseries(folder)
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
