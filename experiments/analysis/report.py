"""A campaign folder's analysis files, ``report.md`` and ``figures/*.png``.

:func:`analyse_campaign` writes ``optimization.json`` (baseline rows present) and
``stats.json`` (validation rows present) from the folder's tables; :func:`write_report` reads
them with ``results.parquet`` and writes the report and its figures. The folder's tables and
their columns are documented in ``docs/analysis.md`` (:data:`RESULTS_COLUMNS`).

Every number is set beside the paper's; a verdict says whether they agree by a stated rule
(the paper's value inside the virtual cohort's 95 % confidence interval, or the same
significance decision). Nothing is tuned to agree.

Figures are drawn with matplotlib (:mod:`experiments.analysis.figures`): PNG at 300 dpi
and SVG beside each.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats as sps

from exolift.experiments.analysis import AnalysisError, figures, optspace, questionnaire, stats
from exolift.io import atomic_dir, atomic_path, write_text_atomic
from exolift.provenance import provenance

#: results.parquet: one row per trial, muscle and payload (baseline: the trial's payload;
#: validation: the lifting cycles of the box of that payload). Name -> meaning.
RESULTS_COLUMNS: dict[str, str] = {
    "trial_id": "str, the trial folder's name under trials/",
    "subject_id": "str, the virtual subject",
    "protocol": "str, baseline | validation",
    "condition": "str, no_exo | low | medium | strong (baseline); no_exo | static | adaptive",
    "assistance": "float, normalised assistance in [-1, 1] (low -1, strong +1; NaN for no_exo "
    "and adaptive)",
    "payload_kg": "float, 5 | 10 | 15",
    "muscle": "str, esl_l, esl_r, esi_l, esi_r, bf_l, bf_r, rf_l, rf_r (and any others)",
    "muscle_group": "str, back | leg",
    "mean": "float, mean processed EMG over the lifting cycles, fraction of MVC",
    "peak": "float, peak processed EMG, fraction of MVC",
    "reduction_mean_pct": "float, 100 * (1 - mean / mean of the subject's no_exo trial at the "
    "same protocol, payload and muscle); 0 for no_exo",
    "reduction_peak_pct": "float, the same for peak",
}
#: Optional trial-level columns (repeated on each of a trial's rows).
TRIAL_COLUMNS: tuple[str, ...] = (
    "n_cycles",
    "l5s1_moment_peak_nm",
    "exo_hip_torque_peak_nm",
    "sea_tracking_rmse_nm",
    *[m for m in questionnaire.MEASURES if m != "emg_reduction_pct"],
)

#: The paper's headline numbers (FACTS.md).
PAPER_BASELINE_STRONG_BACK = {5.0: (6.32, 16.92), 10.0: (9.62, 15.00), 15.0: (6.13, 9.14)}
PAPER_BASELINE_STRONG_LEG_PEAK_5KG = -15.00
PAPER_VALIDATION_BACK = {  # payload -> condition -> (mean, peak)
    5.0: {"static": (4.90, 8.35), "adaptive": (11.07, 19.22)},
    10.0: {"static": (9.13, 9.62), "adaptive": (18.89, 23.05)},
    15.0: {"static": (12.15, 9.99), "adaptive": (20.68, 19.05)},
}

CONDITION_ORDER = ("low", "medium", "strong", "static", "adaptive")


def validate_results(df: pd.DataFrame) -> None:
    """Raise :class:`AnalysisError` unless ``df`` has the results.parquet columns and values."""
    missing = [c for c in RESULTS_COLUMNS if c not in df.columns]
    if missing:
        raise AnalysisError(f"results table lacks columns {', '.join(missing)}")
    if df.empty:
        raise AnalysisError("results table has no rows")
    bad = sorted(set(df["protocol"]) - {"baseline", "validation"})
    if bad:
        raise AnalysisError(f"results: unknown protocol {bad}")
    bad = sorted(c for c in set(df["condition"]) - {"no_exo", *CONDITION_ORDER} if ":" not in c)
    if bad:
        raise AnalysisError(f"results: unknown condition {bad}")
    bad = sorted(set(df["muscle_group"]) - {"back", "leg"})
    if bad:
        raise AnalysisError(f"results: unknown muscle_group {bad}")
    for c in ("payload_kg", "mean", "peak", "reduction_mean_pct", "reduction_peak_pct"):
        if not np.isfinite(df[c].to_numpy(float)).all():
            raise AnalysisError(f"results: column {c} has NaN or inf")


def _why(exc: BaseException) -> str:
    text = " ".join(str(exc).split())[:200]
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _read_parquet(path: Path) -> pd.DataFrame:
    """``path`` as a table, or a one-line :class:`AnalysisError` naming it."""
    try:
        return pd.read_parquet(path)
    except Exception as exc:  # noqa: BLE001 - pyarrow raises several kinds on a corrupt file
        raise AnalysisError(
            f"{path} is not a readable parquet file ({_why(exc)}); remove it or rebuild it "
            "with exolift report DIR --rebuild"
        ) from None


def _read_results(path: Path) -> pd.DataFrame:
    """``results.parquet``, read and checked (:func:`validate_results`), errors naming it."""
    results = _read_parquet(path)
    try:
        validate_results(results)
    except AnalysisError as exc:
        raise AnalysisError(
            f"{path}: {exc}; rebuild it with exolift report DIR --rebuild"
        ) from None
    return results


def _read_optional(path: Path) -> pd.DataFrame | None:
    return _read_parquet(path) if path.exists() else None


def _read_json(path: Path) -> dict | None:
    if not path.exists():
        return None
    try:
        obj = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise AnalysisError(
            f"{path} is not valid JSON ({_why(exc)}); remove it and rerun exolift report DIR"
        ) from None
    if not isinstance(obj, dict):
        raise AnalysisError(
            f"{path} holds {type(obj).__name__}, not a JSON object; remove it and rerun "
            "exolift report DIR"
        )
    return obj


def _write_parquet_atomic(path: Path, df: pd.DataFrame) -> Path:
    with atomic_path(path) as tmp:
        df.to_parquet(tmp, index=False)
    return path


# ---------------------------------------------------------------------------- analysis


def trial_measures(results: pd.DataFrame) -> pd.DataFrame:
    """One row per trial and payload with the response model's measures.

    ``emg_reduction_pct`` is the back muscles' mean reduction of that trial and payload.
    """
    need = [m for m in questionnaire.MEASURES if m != "emg_reduction_pct"]
    missing = [c for c in need if c not in results.columns]
    if missing:
        raise AnalysisError(
            f"results table lacks the response model's measures {', '.join(missing)}"
        )
    keys = ["subject_id", "trial_id", "protocol", "condition", "payload_kg"]
    r = results[results["condition"] != "no_exo"]
    m = r.groupby(keys, as_index=False)[need].first()
    red = (
        r[r["muscle_group"] == "back"]
        .groupby(keys, as_index=False)["reduction_mean_pct"]
        .mean()
        .rename(columns={"reduction_mean_pct": "emg_reduction_pct"})
    )
    out = m.merge(red, on=keys, how="left")
    out["emg_reduction_pct"] = out["emg_reduction_pct"].fillna(0.0)
    a = r.groupby(keys, as_index=False)["assistance"].first()
    return out.merge(a, on=keys, how="left")


def virtual_responses(results: pd.DataFrame, seed: int = 0):
    """Model questionnaire answers and preferences for every subject of ``results``.

    Returns ``(questionnaire_table, preferences_table)``; both marked ``source = "model"``.
    Preferences need baseline low and strong trials at 5 and 15 kg; without them the second
    table is empty.
    """
    tm = trial_measures(results)
    raters = questionnaire.raters_for(sorted(tm["subject_id"].astype(str).unique()), seed)
    tm["subject_id"] = tm["subject_id"].astype(str)
    q = questionnaire.rate_trials(tm, raters)
    q = q.merge(
        tm[["trial_id", "payload_kg", "assistance", "emg_reduction_pct"]],
        on=["trial_id", "payload_kg"],
        how="left",
    )
    base = q[(q["protocol"] == "baseline") & q["condition"].isin(["low", "strong"])]
    prefs = pd.DataFrame(columns=["subject_id", "payload_kg", "preferred", "source"])
    if len(base):
        try:
            prefs = questionnaire.choose_preferences(base, raters)
        except AnalysisError:
            pass
    return q, prefs


def analyse_campaign(
    campaign_dir: str | Path,
    *,
    seed: int = 0,
    virtual: bool = True,
    restarts: int = 2,
    bootstrap: int = optspace.BOOTSTRAP_RESAMPLES,
) -> list[Path]:
    """Write ``optimization.json`` and/or ``stats.json`` from the folder's tables.

    Reads ``results.parquet`` and, where present, ``questionnaire.parquet``,
    ``preferences.parquet`` and ``decisions.parquet``. With ``virtual=True`` and no
    questionnaire or preference table, the response model makes them from the trial measures
    and they are written (``source = "model"``). ``bootstrap``: resamples over subjects for
    the optima's intervals (:func:`optspace.analyse`).
    """
    d = Path(campaign_dir)
    res_path = d / "results.parquet"
    if not res_path.exists():
        raise AnalysisError(f"{d}: no results.parquet")
    results = _read_results(res_path)
    q = _read_optional(d / "questionnaire.parquet")
    prefs = _read_optional(d / "preferences.parquet")
    written = []
    if virtual and (q is None or prefs is None):
        vq, vp = virtual_responses(results, seed)
        if q is None:
            q = vq
            written.append(_write_parquet_atomic(d / "questionnaire.parquet", q))
        if prefs is None and len(vp):
            prefs = vp
            written.append(_write_parquet_atomic(d / "preferences.parquet", prefs))
    base = results[results["protocol"] == "baseline"]
    if len(base):
        if q is None or prefs is None or len(prefs) == 0:
            raise AnalysisError(
                "the optimisation space needs questionnaire and preference "
                "tables (or virtual=True with the trial measures)"
            )
        qb = q[q["protocol"] == "baseline"]
        samples = optspace.samples_from_tables(base, qb, questionnaire.preference_samples(prefs))
        extra = [m for m in optspace.EMG_METRICS if m in set(samples["metric"])]
        result = optspace.analyse(
            samples, restarts=restarts, seed=seed, extra_metrics=extra, bootstrap=bootstrap
        )
        out = result.to_dict()
        out["sources"] = {
            "emg": "simulation (EMG proxy)",
            "discomfort": _source(q),
            "preference": _source(prefs),
        }
        written.append(optspace.write_json_atomic(d / "optimization.json", out))
    val = results[results["protocol"] == "validation"]
    if len(val):
        dec = _read_optional(d / "decisions.parquet")
        qv = q[q["protocol"] == "validation"] if q is not None else None
        st = stats.validation_stats(val, dec, qv)
        st["sources"] = {"emg": "simulation (EMG proxy)", "discomfort": _source(qv)}
        written.append(stats.write_stats_json(d / "stats.json", st))
    return written


def _source(df: pd.DataFrame | None) -> str:
    if df is None or "source" not in df.columns or df.empty:
        return "unknown"
    return ", ".join(sorted(set(df["source"].astype(str))))


# ---------------------------------------------------------------------------- the report


def _ci(values: np.ndarray) -> tuple[float, float, float, int]:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    n = len(v)
    if n == 0:
        return float("nan"), float("nan"), float("nan"), 0
    m = float(v.mean())
    if n < 2:
        return m, float("nan"), float("nan"), n
    h = float(sps.t.ppf(0.975, n - 1) * v.std(ddof=1) / math.sqrt(n))
    return m, m - h, m + h, n


def _rate_row(
    quantity: str, rate: float, n: int, paper: float | None, why: str = "its boxes were translucent"
) -> dict:
    """A headline row of a proportion of ``n`` with its Wilson interval, compared with the
    paper's proportion where it has one (else "-" and not compared, for the reason ``why``)."""
    lo, hi = wilson(int(round(rate * n)), n)
    return {
        "quantity": quantity,
        "virtual": _f(100 * rate),
        "ci": f"[{_f(100 * lo)}, {_f(100 * hi)}]",
        "n": n,
        "paper": "-" if paper is None else _f(100 * paper),
        "verdict": f"not in the paper ({why}); not compared"
        if paper is None
        else _verdict_ci(paper, lo, hi),
    }


def wilson(k: int, n: int) -> tuple[float, float]:
    """Wilson 95 % interval of a proportion."""
    if n == 0:
        return float("nan"), float("nan")
    z = 1.959963984540054
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return c - h, c + h


def _verdict_ci(paper: float, lo: float, hi: float) -> str:
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return "no CI"
    return (
        "agrees (paper inside 95 % CI)"
        if lo <= paper <= hi
        else "**disagrees** (paper outside 95 % CI)"
    )


def _f(v, nd=2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:.{nd}f}"


def _per_subject(
    results: pd.DataFrame, protocol: str, condition: str, kg: float, group: str, stat: str
) -> np.ndarray:
    r = results[
        (results["protocol"] == protocol)
        & (results["condition"] == condition)
        & np.isclose(results["payload_kg"].astype(float), kg)
        & (results["muscle_group"] == group)
    ]
    return r.groupby("subject_id")[f"reduction_{stat}_pct"].mean().to_numpy(float)


def headline_rows(results: pd.DataFrame, opt: dict | None, st: dict | None) -> list[dict]:
    """The comparison table: quantity, virtual, 95 % CI, paper, verdict."""
    rows = []

    def ci_row(name, vals, paper):
        m, lo, hi, n = _ci(vals)
        if n == 0:
            return
        rows.append(
            {
                "quantity": name,
                "virtual": _f(m),
                "ci": f"[{_f(lo)}, {_f(hi)}]",
                "n": n,
                "paper": _f(paper),
                "verdict": _verdict_ci(paper, lo, hi),
            }
        )

    for kg, (pm, pp) in PAPER_BASELINE_STRONG_BACK.items():
        for stat, pv in (("mean", pm), ("peak", pp)):
            ci_row(
                f"baseline strong, back {stat} reduction %, {kg:g} kg",
                _per_subject(results, "baseline", "strong", kg, "back", stat),
                pv,
            )
    ci_row(
        "baseline strong, leg peak reduction %, 5 kg",
        _per_subject(results, "baseline", "strong", 5.0, "leg", "peak"),
        PAPER_BASELINE_STRONG_LEG_PEAK_5KG,
    )
    for kg, conds in PAPER_VALIDATION_BACK.items():
        for cond, (pm, pp) in conds.items():
            for stat, pv in (("mean", pm), ("peak", pp)):
                ci_row(
                    f"validation {cond}, back {stat} reduction %, {kg:g} kg",
                    _per_subject(results, "validation", cond, kg, "back", stat),
                    pv,
                )
    if st and "lmm_emg" in st and "effect" in st["lmm_emg"]:
        e = st["lmm_emg"]["effect"]
        rows.append(
            {
                "quantity": "LMM adaptive - static, back EMG mean reduction (pp)",
                "virtual": _f(e["coef"]),
                "ci": f"[{_f(e['ci_low'])}, {_f(e['ci_high'])}]",
                "n": st["lmm_emg"]["n_obs"],
                "paper": "8.15",
                "verdict": _verdict_ci(8.15, e["ci_low"], e["ci_high"]),
            }
        )
        sig = e["p"] < 0.05
        rows.append(
            {
                "quantity": "LMM adaptive effect p",
                "virtual": f"{e['p']:.2g}",
                "ci": "",
                "n": st["lmm_emg"]["n_obs"],
                "paper": "< 0.001",
                "verdict": "agrees (significant in both)"
                if sig
                else "**disagrees** (not significant here)",
            }
        )
        rows.append(
            {
                "quantity": "LMM Cohen's d (coef / total SD)",
                "virtual": _f(e["cohen_d"], 3),
                "ci": "",
                "n": st["lmm_emg"]["n_obs"],
                "paper": "0.405",
                "verdict": f"differs by {_f(e['cohen_d'] - 0.405, 3)} (no CI)",
            }
        )
    if st and "lmm_discomfort" in st and "effect" in st["lmm_discomfort"]:
        e = st["lmm_discomfort"]["effect"]
        rows.append(
            {
                "quantity": "LMM discomfort adaptive effect p",
                "virtual": f"{e['p']:.2g}",
                "ci": "",
                "n": st["lmm_discomfort"]["n_obs"],
                "paper": "0.454",
                "verdict": "agrees (not significant in both)"
                if e["p"] >= 0.05
                else "**disagrees** (significant here)",
            }
        )
    if opt and opt.get("exponential_fit"):
        fit = opt["exponential_fit"]
        boot = (opt.get("bootstrap") or {}).get("exponential_fit") or {}
        for k, nd in (("a", 3), ("b", 3), ("c", 3), ("rmse", 3), ("r2", 3)):
            ci = boot.get(k)
            diff = f"differs by {_f(fit[k] - optspace.PAPER[k], 3)}"
            rows.append(
                {
                    "quantity": f"exponential fit {k}",
                    "virtual": _f(fit[k], nd),
                    "ci": _ci_text(ci["ci_low"], ci["ci_high"], nd) if ci else "",
                    "n": fit["n_points"],
                    "paper": _f(optspace.PAPER[k], 3),
                    "verdict": f"{diff}; "
                    + _verdict_ci(optspace.PAPER[k], ci["ci_low"], ci["ci_high"])
                    + " (bootstrap over subjects)"
                    if ci
                    else f"{diff} (no CI)",
                }
            )
    if opt and opt.get("medium_assistance_pct") is not None:
        v = opt["medium_assistance_pct"]
        mci = ((opt.get("bootstrap") or {}).get("exponential_fit") or {}).get(
            "medium_assistance_pct"
        )
        rows.append(
            {
                "quantity": "implied medium assistance, % of [low, strong]",
                "virtual": _f(v, 1),
                "ci": _ci_text(mci["ci_low"], mci["ci_high"], 1) if mci else "",
                "n": "",
                "paper": "73 (73.2 from a, b, c)",
                "verdict": f"differs by {_f(v - 73.2, 1)} pp; "
                + _verdict_ci(73.2, mci["ci_low"], mci["ci_high"])
                + " (bootstrap over subjects)"
                if mci
                else f"differs by {_f(v - 73.2, 1)} pp (no CI)",
            }
        )
    if st and "pipeline" in st:
        # the paper's accuracy is its camera pipeline's: with fused (or reactive) perception
        # the decision in force at onset is mostly the insoles', so the paper's numbers are
        # compared with the camera's own decisions, and the fused accuracy is shown apart
        fused = "pipeline_vision" in st
        p = st["pipeline_vision"] if fused else st["pipeline"]
        if fused:
            f = st["pipeline"]
            nf = f["n_decisions"]
            lo, hi = wilson(int(round(f["accuracy"] * nf)), nf)
            rows.append(
                {
                    "quantity": "fused accuracy % (vision, then the insoles)",
                    "virtual": _f(100 * f["accuracy"]),
                    "ci": f"[{_f(100 * lo)}, {_f(100 * hi)}]",
                    "n": nf,
                    "paper": "-",
                    "verdict": "not in the paper (its future work); not compared",
                }
            )
        n = p["n_decisions"]
        k = int(round(p["accuracy"] * n))
        lo, hi = wilson(k, n)
        rows.append(
            {
                "quantity": "vision pipeline accuracy % (its own decisions)"
                if fused
                else "pipeline accuracy %",
                "virtual": _f(100 * p["accuracy"]),
                "ci": f"[{_f(100 * lo)}, {_f(100 * hi)}]",
                "n": n,
                "paper": "82.41",
                "verdict": _verdict_ci(0.8241, lo, hi),
            }
        )
        if p.get("opaque_lifts"):
            # opaque shells hide the contents: there the pipeline should abstain (no class
            # sent) or be right, never guess wrong (issue 13); not a quantity of the paper
            who = "vision " if fused else ""
            rows.append(
                _rate_row(
                    f"{who}opaque boxes: abstained or right %",
                    p["opaque_abstained_or_right"],
                    p["opaque_lifts"],
                    None,
                )
            )
            if p.get("translucent_lifts"):  # the paper's own kind of box, the opaque ones apart
                rows.append(
                    _rate_row(
                        f"{who}translucent boxes: accuracy %",
                        p["translucent_accuracy"],
                        p["translucent_lifts"],
                        0.8241,
                    )
                )
        cm = np.asarray(p["confusion_matrix"]["counts"])
        for j, c in enumerate(p["confusion_matrix"]["rows_true"]):
            npred = int(cm[:, j].sum())
            prec = p["precision"].get(c)
            if prec is None:
                continue
            lo, hi = wilson(int(round(prec * npred)), npred)
            pv = stats.PAPER_STATS["precision_pct"][c]
            rows.append(
                {
                    "quantity": f"{'vision ' if fused else ''}pipeline precision % ({c})",
                    "virtual": _f(100 * prec),
                    "ci": f"[{_f(100 * lo)}, {_f(100 * hi)}]",
                    "n": npred,
                    "paper": _f(pv),
                    "verdict": _verdict_ci(pv / 100, lo, hi),
                }
            )
    return rows


def _md_table(rows: list[dict], cols: list[tuple[str, str]]) -> str:
    out = ["| " + " | ".join(h for _, h in cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for r in rows:
        out.append("| " + " | ".join(str(r.get(k, "")) for k, _ in cols) + " |")
    return "\n".join(out)


def _pm_se(mean: float, se: float) -> str:
    """``mean ± SE``; a single subject has no SE and says so instead of printing ``nan``."""
    if se is None or not math.isfinite(se):
        return f"{mean:.2f} (n = 1, no interval)"
    return f"{mean:.2f} ± {se:.2f}"


def _ci_text(lo, hi, nd: int = 2) -> str:
    if lo is None or hi is None or not (math.isfinite(lo) and math.isfinite(hi)):
        return "n/a"
    return f"[{lo:.{nd}f}, {hi:.{nd}f}]"


def _pct_text(v) -> str:
    if v is None or not math.isfinite(v):
        return "n/a"
    return f"{100 * v:.0f} %"


def _axis_name(parameter: str) -> str:
    return {
        "length_scale_assistance": "assistance length scale",
        "length_scale_payload": "payload length scale",
        "noise_level": "noise level",
        "signal_variance": "signal variance",
    }.get(parameter, parameter)


def optimisation_diagnostics(opt: dict) -> list[str]:
    """Markdown lines: the surfaces' hyperparameters and predictive checks, every
    hyperparameter on a bound (named) and every optimum on the boundary of the assistance
    range. Empty for an ``optimization.json`` written before these keys existed."""
    surfaces = opt.get("surfaces") or {}
    if not surfaces or "at_bound" not in next(iter(surfaces.values())):
        return []
    checks = opt.get("predictive_checks") or {}
    rows = []
    for m, st in surfaces.items():
        c = checks.get(m, {})
        rows.append(
            {
                "m": f"`{m}`",
                "n": st["n_samples"],
                "la": f"{st['length_scale_assistance']:.3g} "
                f"[{st['length_scale_bounds_assistance'][0]:.3g}, "
                f"{st['length_scale_bounds_assistance'][1]:.3g}]",
                "lp": f"{st['length_scale_payload']:.3g} "
                f"[{st['length_scale_bounds_payload'][0]:.3g}, "
                f"{st['length_scale_bounds_payload'][1]:.3g}]",
                "nf": f"{100 * st['noise_fraction']:.0f} %",
                "rmse": f"{c['rmse']:.3g} ({c['rmse_null']:.3g})" if "rmse" in c else "n/a",
                "z": _f(c.get("standardised_residual_sd"), 2) if "rmse" in c else "n/a",
                "cov": _pct_text(c.get("coverage_95")) if "rmse" in c else "n/a",
                "b": ", ".join(f"{_axis_name(k)} {v}" for k, v in st["at_bound"].items()) or "none",
            }
        )
    lines = [
        "### Surfaces and their checks",
        "",
        f"Length scales bounded by the design: {opt.get('length_scale_bounds_rule', '')}. "
        "Leave-one-subject-out: each subject predicted from the others' refitted surface; "
        "RMSE beside that of the others' mean (in brackets: a surface that does not beat it "
        "explains nothing), the s.d. of the standardised residuals (1 when the predictive "
        "s.d. is right) and the share inside the 95 % predictive interval (95 % when right).",
        "",
        _md_table(
            rows,
            [
                ("m", "metric"),
                ("n", "n"),
                ("la", "l_A [bounds]"),
                ("lp", "l_P [bounds]"),
                ("nf", "noise share"),
                ("rmse", "LOSO RMSE (others' mean)"),
                ("z", "z s.d."),
                ("cov", "95 % coverage"),
                ("b", "on a bound"),
            ],
        ),
        "",
    ]
    skipped = {m: c["skipped"] for m, c in checks.items() if "skipped" in c}
    if skipped:
        lines += [
            "Predictive checks not made: "
            + "; ".join(f"`{m}`: {why}" for m, why in skipped.items())
            + ".",
            "",
        ]
    flags = opt.get("flags") or {}
    on = flags.get("hyperparameters_on_bounds") or []
    if on:
        lines += ["**Fitted hyperparameters on a bound** (the fit is constrained there):", ""]
        lines += [
            f"* `{f['metric']}`: {_axis_name(f['parameter'])} {f['value']:.3g} at its "
            f"{f['bound']} bound {f['limit']:.3g}: {f['meaning']}."
            for f in on
        ]
        tot = {opt.get("emg_metric"), "j_dsc", "j_prf"}
        in_tot = sorted({f["metric"] for f in on if f["metric"] in tot})
        if in_tot:
            lines += [
                "",
                f"Surfaces of J_tot among them ({', '.join(f'`{m}`' for m in in_tot)}): its "
                "optima inherit these constraints.",
            ]
        flat = sorted(
            {f["metric"] for f in on if f["metric"] in tot and f["parameter"] == "signal_variance"}
        )
        if flat:
            lines[-1] += (
                f" {', '.join(f'`{m}`' for m in flat)} flat: the min-max scaling of J_tot "
                "still stretches what is left of it to [0, 1]."
            )
        lines += [""]
    else:
        lines += ["No fitted length scale, noise level or signal variance sits on a bound.", ""]
    b = flags.get("boundary_optima") or {}
    if b.get("n"):
        kg = b["payload_kg"]
        edges = sorted(
            {"strong (A = +1)" if a > 0 else "low (A = -1)" for a in b["assistance_opt"]}
        )
        lines += [
            f"**Optimum on the boundary of the assistance range** in {b['n']} of "
            f"{b['n_slices']} payload slices ({min(kg):.2f}-{max(kg):.2f} kg; edge: "
            f"{', '.join(edges)}): J_tot still rises at the edge, so the optimum there is "
            "the range's limit, not a zero of dJ_tot/dA, and these slices are left out of the "
            "exponential fit.",
            "",
        ]
    elif b:
        lines += ["No optimum sits on the boundary of the assistance range.", ""]
    boot = opt.get("bootstrap") or {}
    if boot.get("skipped"):
        lines += [f"Bootstrap intervals not made: {boot['skipped']}.", ""]
    elif boot:
        lines += [
            f"Bootstrap: {boot['n_resamples']} resamples of {boot.get('n_subjects')} "
            f"subjects (seed {boot['seed']}; {boot.get('n_failed', 0)} could not be fitted), "
            f"{boot['interval']} intervals; the exponential fit was made in "
            f"{boot.get('exponential_fit', {}).get('n_fitted', 0)} of them.",
            "",
        ]
    return lines


def _kind_label(r: dict) -> str:
    """An optimum's kind as the record says: ``interior``, or the edge it lies on."""
    if r["kind"] == "interior":
        return "interior"
    edge = "strong" if r["assistance_opt"] > 0 else "low"
    return f"{r['kind']} (A = {r['assistance_opt']:+.0f}, {edge} edge)"


def condition_order(results: pd.DataFrame) -> tuple[str, ...]:
    """The paper's conditions, then the user controllers' (``package.module:Factory``) in the
    order of their names."""
    extra = sorted(c for c in set(results["condition"]) if ":" in str(c))
    return (*CONDITION_ORDER, *extra)


def controller_rows(d: Path, results: pd.DataFrame) -> list[dict]:
    """One row per user controller of a campaign: its name, level and parameters, from the
    ``summary.json`` of one of its trials."""
    rows = []
    for cond in (c for c in condition_order(results) if ":" in c):
        tid = results.loc[results["condition"] == cond, "trial_id"].iloc[0]
        summary = _read_json(d / "trials" / str(tid) / "summary.json") or {}
        ctl = summary.get("controller", {})
        params = ctl.get("parameters", {k: v for k, v in ctl.items() if k not in ("name", "level")})
        rows.append(
            {
                "name": f"`{cond}`",
                "level": str(ctl.get("level", "?")),
                "params": ", ".join(f"{k} = {v}" for k, v in params.items()) or "-",
            }
        )
    return rows


def _reduction_table(results: pd.DataFrame, protocol: str) -> str:
    r = results[results["protocol"] == protocol]
    rows = []
    for grp in ("back", "leg"):
        if not (r["muscle_group"] == grp).any():
            continue
        s = stats.reduction_summary(r, grp)
        s["order"] = s["condition"].map({c: i for i, c in enumerate(condition_order(r))})
        for rec in s.sort_values(["order", "payload_kg"]).to_dict("records"):
            rows.append(
                {
                    "group": grp,
                    "condition": rec["condition"],
                    "payload": f"{rec['payload_kg']:g} kg",
                    "mean": _pm_se(rec["reduction_mean_pct"], rec["se_mean_pct"]),
                    "peak": _pm_se(rec["reduction_peak_pct"], rec["se_peak_pct"]),
                    "n": rec["n_subjects"],
                }
            )
    return _md_table(
        rows,
        [
            ("group", "muscles"),
            ("condition", "condition"),
            ("payload", "payload"),
            ("mean", "mean reduction % (± SE)"),
            ("peak", "peak reduction % (± SE)"),
            ("n", "subjects"),
        ],
    )


def write_report(campaign_dir: str | Path) -> list[Path]:
    """``report.md`` and ``figures/*.png`` of a campaign folder; returns the paths written.

    Needs ``results.parquet``; uses ``optimization.json`` and ``stats.json`` where present
    (see :func:`analyse_campaign`). The figures folder is replaced as a whole, the report via a
    temporary file and a rename.
    """
    d = Path(campaign_dir)
    res_path = d / "results.parquet"
    if not res_path.exists():
        raise AnalysisError(f"{d}: no results.parquet (run the campaign first)")
    results = _read_results(res_path)
    opt = _read_json(d / "optimization.json")
    st = _read_json(d / "stats.json")

    figs: list[str] = []  # the PNGs, embedded in report.md
    files: list[str] = []  # every file written (PNG and SVG)

    def keep(drawn: figures.Drawn | None) -> None:
        if drawn is not None:
            figs.append(drawn.png.name)
            files.extend(p.name for p in drawn.paths)

    # the report regenerates its own figures folder (refused if exolift did not write it)
    with atomic_dir(d / "figures", overwrite=True, kind="campaign figures") as tmp:
        if opt and opt.get("grid"):
            keep(fig_surfaces(opt, tmp / "optimization_surfaces.png", _opt_samples(d, results)))
            keep(fig_gradient(opt, tmp / "gradient_fit.png"))
        if st and "pipeline" in st:
            keep(fig_confusion(st["pipeline"], tmp / "confusion_matrix.png"))
        for proto in ("baseline", "validation"):
            if (results["protocol"] == proto).any():
                for stat in ("mean", "peak"):
                    keep(fig_boxplots(results, proto, stat, tmp / f"emg_{proto}_{stat}.png"))
    md = render_markdown(d, results, opt, st, figs)
    report = write_text_atomic(d / "report.md", md)
    return [report, *[d / "figures" / f for f in files]]


def render_markdown(
    d: Path, results: pd.DataFrame, opt: dict | None, st: dict | None, figs: list[str]
) -> str:
    n_subj = results["subject_id"].nunique()
    protos = sorted(set(results["protocol"]))
    prov = provenance()
    src = []
    if opt:
        src.append(f"optimisation discomfort/preference: {opt.get('sources', {})}")
    if st:
        src.append(f"validation discomfort: {st.get('sources', {}).get('discomfort', 'n/a')}")
    lines = [
        f"# Campaign report: {d.name}",
        "",
        f"{n_subj} virtual subjects; protocols: {', '.join(protos)}.",
        "",
        "These are **simulated** subjects. EMG is the simulation's EMG proxy (static "
        "optimisation of muscle activations, processed like surface EMG). Where the sources say "
        "`model`, questionnaire answers and preferences come from the virtual response model "
        "(`experiments/analysis/questionnaire.py`), not from people. " + "; ".join(src),
        "",
        f"Produced by exolift {prov['exolift']}"
        + (f" (git {prov['git']['commit'][:12]})" if prov.get("git") else "")
        + f" with mujoco {prov['mujoco']}, numpy {prov['numpy']}, scipy {prov['scipy']}, "
        f"statsmodels {prov['statsmodels']}, scikit-learn {prov['scikit-learn']}.",
        "",
        "## Headline numbers beside the paper",
        "",
        "Rule: a mean agrees when the paper's value lies inside the virtual cohort's 95 % CI "
        "(t interval over subjects; Wilson for proportions); a test agrees when both reach the "
        "same decision at p < 0.05. Nothing here was tuned to agree.",
        "",
        _md_table(
            headline_rows(results, opt, st),
            [
                ("quantity", "quantity"),
                ("virtual", "virtual"),
                ("ci", "95 % CI"),
                ("n", "n"),
                ("paper", "paper"),
                ("verdict", "verdict"),
            ],
        ),
        "",
    ]
    for proto in protos:
        lines += [
            f"## EMG reduction vs no exoskeleton: {proto}",
            "",
            "Per subject the group's muscles are averaged, then the subjects.",
            "",
            _reduction_table(results, proto),
            "",
        ]
    if opt:
        slices = opt.get("optimal_assistance", [])
        n_inner = sum(r["kind"] == "interior" for r in slices)
        lines += [
            "## Optimisation space",
            "",
            f"J_EMG in J_tot: `{opt.get('emg_metric')}`. "
            f"{opt.get('total', {}).get('normalisation', '')}. "
            f"Of {len(slices)} payload slices, {n_inner} have an `interior` optimum (a zero of "
            f"dJ_tot/dA inside [-1, 1]) and {len(slices) - n_inner} a `boundary` one (J_tot "
            "maximal at an edge, no interior zero; not used in the fit).",
            "",
        ]
        lines += optimisation_diagnostics(opt)
        optrows = [
            {
                "p": f"{r['payload_kg']:.2f}",
                "a": f"{r['assistance_opt']:.3f}",
                "pct": f"{r['assistance_pct']:.1f}",
                "ci": _ci_text(r.get("ci_low"), r.get("ci_high"), 3),
                "bf": _pct_text(r.get("bootstrap_boundary_fraction")),
                "kind": _kind_label(r),
            }
            for r in opt.get("optimal_assistance", [])
            if abs(r["payload_kg"] - round(r["payload_kg"])) < 1e-6
        ]
        lines += [
            "Every whole kilogram shown; all slices are in `optimization.json`. The interval is "
            "the bootstrap's over subjects (resampled, surfaces refitted); the next column is "
            "the share of resamples whose optimum is at the boundary.",
            "",
            _md_table(
                optrows,
                [
                    ("p", "payload kg"),
                    ("a", "A_opt"),
                    ("pct", "% of [low, strong]"),
                    ("ci", "A_opt 95 % CI"),
                    ("bf", "at boundary in resamples"),
                    ("kind", "kind"),
                ],
            ),
            "",
        ]
        if opt.get("fit_error"):
            lines += [f"Exponential fit: not made ({opt['fit_error']}).", ""]
    ctl_rows = controller_rows(d, results) if "trial_id" in results.columns else []
    if ctl_rows:
        lines += [
            "## User controllers",
            "",
            "Conditions named after a controller loaded with `--controller` (the safety layer "
            "sat between each and the motor, as for the paper's):",
            "",
            _md_table(
                ctl_rows, [("name", "controller"), ("level", "level"), ("params", "parameters")]
            ),
            "",
        ]
    if st:
        lines += ["## Validation statistics", ""]
        for key, title in (
            ("lmm_emg", "Back EMG mean reduction"),
            ("lmm_discomfort", "Discomfort (0-1)"),
        ):
            if key not in st:
                continue
            m = st[key]
            lines += [
                f"### Mixed model: {title}",
                "",
                f"`{m['formula']}`, random intercept per "
                f"subject, REML; {m['n_obs']} observations, {m['n_groups']} subjects; "
                f"var(subject) = {m['var_subject']:.2f}, var(residual) = "
                f"{m['var_residual']:.2f}; converged: {m['converged']}; Shapiro-Wilk of "
                f"residuals W = {_f(m['shapiro_residuals']['W'], 4)}, p = "
                f"{_f(m['shapiro_residuals']['p'], 4)}.",
                "",
            ]
            fe = [
                {
                    "t": k,
                    "c": _f(v["coef"], 3),
                    "ci": f"[{_f(v['ci_low'])}, {_f(v['ci_high'])}]",
                    "p": f"{v['p']:.3g}",
                }
                for k, v in m["fixed_effects"].items()
            ]
            lines += [
                _md_table(fe, [("t", "term"), ("c", "coef"), ("ci", "95 % CI"), ("p", "p")]),
                "",
            ]
        if "posthoc_emg" in st:
            ph = [
                {
                    "m": r["muscle"],
                    "p": f"{r['payload_kg']:g} kg",
                    "n": r["n_pairs"],
                    "d": _f(r["mean_diff"]),
                    "pv": f"{r['p']:.3g}",
                    "q": f"{r['p_bh']:.3g}",
                    "s": "yes" if r["significant"] else "no",
                    "dz": _f(r["d_z"], 3),
                }
                for r in st["posthoc_emg"]["tests"]
            ]
            lines += [
                "### Post-hoc paired t-tests (adaptive - static), Benjamini-Hochberg",
                "",
                _md_table(
                    ph,
                    [
                        ("m", "muscle"),
                        ("p", "payload"),
                        ("n", "pairs"),
                        ("d", "mean diff (pp)"),
                        ("pv", "p"),
                        ("q", "p (BH)"),
                        ("s", "significant"),
                        ("dz", "d_z"),
                    ],
                ),
                "",
            ]
    if figs:
        lines += ["## Figures", ""] + [f"![{f}](figures/{f})" for f in figs] + [""]
    return "\n".join(lines)


# ------------------------------------------------------------------------------- figures


def _paper_emg(protocol: str, stat: str) -> dict[tuple[str, str, float], float]:
    """The paper's EMG reductions (%) by (condition, muscle group, payload kg)."""
    k = 0 if stat == "mean" else 1
    if protocol == "baseline":
        out = {("strong", "back", kg): v[k] for kg, v in PAPER_BASELINE_STRONG_BACK.items()}
        if stat == "peak":
            out[("strong", "leg", 5.0)] = PAPER_BASELINE_STRONG_LEG_PEAK_5KG
        return out
    return {
        (cond, "back", kg): v[k]
        for kg, conds in PAPER_VALIDATION_BACK.items()
        for cond, v in conds.items()
    }


def _opt_samples(d: Path, results: pd.DataFrame) -> pd.DataFrame | None:
    """The samples the optimisation surfaces were fitted to, rebuilt from the folder's tables."""
    try:
        q = _read_optional(d / "questionnaire.parquet")
        prefs = _read_optional(d / "preferences.parquet")
        qb = q[q["protocol"] == "baseline"] if q is not None and "protocol" in q else q
        prf = questionnaire.preference_samples(prefs) if prefs is not None and len(prefs) else None
        return optspace.samples_from_tables(results[results["protocol"] == "baseline"], qb, prf)
    except (AnalysisError, KeyError):
        return None


def fig_surfaces(opt: dict, path: Path, samples: pd.DataFrame | None = None) -> figures.Drawn:
    return figures.surfaces(opt, path, samples=samples)


def fig_gradient(opt: dict, path: Path) -> figures.Drawn:
    return figures.gradient_fit(opt, path)


def fig_confusion(pipe: dict, path: Path) -> figures.Drawn:
    return figures.confusion_matrix(pipe, path)


def fig_boxplots(
    results: pd.DataFrame, protocol: str, stat: str, path: Path
) -> figures.Drawn | None:
    return figures.emg_reduction(
        results,
        protocol,
        stat,
        path,
        paper=_paper_emg(protocol, stat),
        condition_order=condition_order(results),
    )
