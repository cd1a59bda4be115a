"""The validation campaign's statistics, as in the paper.

* Pipeline performance (:func:`pipeline_metrics`): a classification counts only if it was in
  force before the lift started; accuracy, per-class precision and recall, the confusion
  matrix (true x predicted, with a ``none`` column for no or late decisions), per-subject
  accuracy.
* EMG reduction vs no exoskeleton (:func:`reductions_vs_noexo`):
  ``100 * (1 - x / x_no_exo)`` per subject, protocol, payload and muscle, for mean and peak.
* Linear mixed-effects models (:func:`fit_lmm`, statsmodels ``mixedlm``, REML): subject as
  random intercept; assistance type (reference ``static``), payload class (reference
  ``light``) and muscle as categorical fixed effects, for back EMG mean reduction and for the
  0-1 discomfort score (no muscle term). Shapiro-Wilk on the model's residuals. The effect size
  of a model coefficient is ``d = beta / sqrt(var_subject + var_residual)``: the coefficient over
  the model's total standard deviation (a model-based d; the paper does not say its variant).
* Post-hoc (:func:`posthoc_paired`): paired t-tests adaptive vs static per muscle and payload
  (pairs = subjects), Benjamini-Hochberg FDR over the family of tests (statsmodels
  ``multipletests(method="fdr_bh")``), Cohen's ``d_z = mean(diff) / sd(diff)`` (the paired d,
  sd with ddof 1) and also ``d_av = mean(diff) / ((sd_a + sd_b) / 2)``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats as sps

from exolift.experiments.analysis import AnalysisError
from exolift.experiments.analysis.optspace import write_json_atomic
from exolift.provenance import provenance
from exolift.vocabulary import PAYLOAD_CLASSES, PAYLOADS_KG, payload_class, payload_class_name

#: Payload classes, in class order (:data:`exolift.vocabulary.PAYLOAD_CLASSES`).
CLASSES: tuple[str, ...] = PAYLOAD_CLASSES

#: The paper's validation statistics (for the report's comparison).
PAPER_STATS = {
    "pipeline_accuracy_pct": 82.41,
    "precision_pct": {"light": 85.30, "medium": 76.30, "heavy": 86.10},
    "lmm_emg_adaptive_coef_pct": 8.15,
    "lmm_emg_adaptive_p": "< 0.001",
    "lmm_emg_cohen_d": 0.405,
    "lmm_emg_var_subject": 192.1,
    "lmm_dsc_adaptive_p": 0.454,
    "lmm_dsc_payload_p": 0.679,
    "shapiro_emg": {"W": 0.9915, "p": 0.0959},
    "shapiro_dsc": {"W": 0.9804, "p": 0.3213},
}


def payload_label(kg: float) -> str:
    """The payload class name of one of the paper's boxes (5, 10 or 15 kg)."""
    if not any(abs(float(kg) - k) < 1e-6 for k in PAYLOADS_KG):
        raise AnalysisError(f"payload {kg} kg is not one of the 5/10/15 kg boxes")
    return payload_class_name(payload_class(float(kg)))


def _need(df: pd.DataFrame, cols: Sequence[str], what: str) -> None:
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise AnalysisError(f"{what} lacks columns {', '.join(missing)}")


# --------------------------------------------------------------------------- the pipeline


def pipeline_metrics(decisions: pd.DataFrame, classes: Sequence[str] = CLASSES) -> dict:
    """Accuracy, precision, recall, confusion matrix and per-subject accuracy of the pipeline.

    ``decisions``: one row per lift, columns ``subject_id``, ``true_class``, ``predicted_class``
    (empty/None when no decision), and either ``decided_at_s`` with ``lift_onset_s`` or
    ``correct_before_onset``. A decision is on time if ``decided_at_s <= lift_onset_s``; a
    missing or late one counts as ``none``. Accuracy is ``correct_before_onset`` where given,
    else on-time and right.
    """
    _need(decisions, ["subject_id", "true_class", "predicted_class"], "decisions table")
    if len(decisions) == 0:
        raise AnalysisError("no pipeline decisions to evaluate")
    d = decisions.copy()
    # no class (an abstention, no decision): None, also where pandas holds it as NaN (its
    # string dtype turns None into NaN, which str() would make the class "nan")
    pred = pd.Series(
        [
            None if v is None or pd.isna(v) or str(v) in ("", "-1", "none") else str(v)
            for v in d["predicted_class"]
        ],
        index=d.index,
        dtype=object,
    )
    if {"decided_at_s", "lift_onset_s"} <= set(d.columns):
        on_time = (d["decided_at_s"].astype(float) <= d["lift_onset_s"].astype(float)).fillna(False)
    elif "correct_before_onset" in d.columns:
        on_time = d["correct_before_onset"].astype(bool) | (pred != d["true_class"].astype(str))
    else:
        on_time = pd.Series(True, index=d.index)
    eff = [p if (p is not None and ot) else "none" for p, ot in zip(pred, on_time, strict=True)]
    d["effective"] = eff
    d["true_class"] = d["true_class"].astype(str)
    bad = sorted(set(d["true_class"]) - set(classes))
    if bad:
        raise AnalysisError(f"true classes {bad} not among {list(classes)}")
    if "correct_before_onset" in d.columns:
        correct = d["correct_before_onset"].astype(bool)
    else:
        correct = d["effective"] == d["true_class"]
    d["correct"] = correct.to_numpy()
    cols = [*classes, "none"]
    cm = pd.crosstab(
        pd.Categorical(d["true_class"], categories=list(classes)),
        pd.Categorical(d["effective"], categories=cols),
        dropna=False,
    )
    cm = cm.reindex(index=list(classes), columns=cols, fill_value=0)
    precision, recall = {}, {}
    for c in classes:
        npred = int((d["effective"] == c).sum())
        ntrue = int((d["true_class"] == c).sum())
        tp = int(((d["effective"] == c) & (d["true_class"] == c)).sum())
        precision[c] = tp / npred if npred else None
        recall[c] = tp / ntrue if ntrue else None
    per_subject = d.groupby("subject_id")["correct"].mean()
    honest = _selection_metrics(d, pred)
    return {
        **honest,
        "n_decisions": int(len(d)),
        "accuracy": float(d["correct"].mean()),
        "precision": precision,
        "recall": recall,
        "confusion_matrix": {
            "rows_true": list(classes),
            "columns_predicted": cols,
            "counts": cm.to_numpy().astype(int).tolist(),
        },
        "per_subject_accuracy": {str(k): float(v) for k, v in per_subject.items()},
        "definition": "a lift counts as correct only if the right class was decided before "
        "the lift's onset; no or late decision = 'none'",
    }


#: decisions.parquet's columns of the camera's own decision in force at onset, and the
#: pipeline_metrics columns they stand for.
VISION_COLUMNS = {
    "vision_predicted_class": "predicted_class",
    "vision_decided_at_s": "decided_at_s",
    "vision_seen_box": "seen_box",
    "vision_abstained": "abstained",
    "vision_correct_before_onset": "correct_before_onset",
}


def vision_decisions(decisions: pd.DataFrame) -> pd.DataFrame | None:
    """The vision pipeline's own decisions (one row per lift) where the decision in force at
    onset may come from the insoles (``source`` ``reactive``: ``fused`` or ``reactive``
    perception), as :func:`pipeline_metrics` reads them; None where the table has no such
    rows (vision alone, oracle, confusion) or lacks the vision columns (older tables)."""
    if "source" not in decisions.columns or not (decisions["source"] == "reactive").any():
        return None
    if not set(VISION_COLUMNS) <= set(decisions.columns):
        return None
    keep = ("subject_id", "trial_id", "box_id", "true_class", "lift_onset_s", "translucent")
    out = decisions[[c for c in keep if c in decisions.columns]].copy()
    for src, dst in VISION_COLUMNS.items():
        out[dst] = decisions[src].to_numpy()
    out["source"] = "vision"
    return out


def _selection_metrics(d: pd.DataFrame, pred: pd.Series) -> dict:
    """Selection accuracy (decision taken on the lifted box), classification accuracy (of
    those with a class, right), their product and the abstentions, where the decisions table
    has ``seen_box`` (and ``box_id``) and ``abstained`` columns (issue 13); {} otherwise."""
    if not {"seen_box", "box_id"} <= set(d.columns):
        return {}
    on_box = (d["seen_box"].astype(str) == d["box_id"].astype(str)) & d["seen_box"].notna()
    abst = (
        d["abstained"].fillna(False).astype(bool)
        if "abstained" in d.columns
        else pd.Series(False, index=d.index)
    )
    classed = on_box & ~abst & pred.notna()
    sel = float(on_box.mean())
    cls = float((pred[classed] == d.loc[classed, "true_class"]).mean()) if classed.any() else None
    out = {
        "selection_accuracy": sel,
        "classification_accuracy": cls,
        "selection_x_classification": None if cls is None else sel * cls,
        "abstentions": int(abst.sum()),
    }
    if "translucent" in d.columns and "correct" in d.columns:
        # lifts of opaque boxes scored apart (issue 13): no class sent on the lifted box (an
        # abstention) or the right one; translucent lifts as the accuracy is
        shell = d["translucent"]
        opaque = (shell == False).to_numpy()  # noqa: E712 (None: unknown shell, in neither)
        clear = (shell == True).to_numpy()  # noqa: E712
        ok = (on_box & (abst | d["correct"].astype(bool))).to_numpy()
        out["opaque_lifts"] = int(opaque.sum())
        out["opaque_abstained_or_right"] = float(ok[opaque].mean()) if opaque.any() else None
        out["translucent_lifts"] = int(clear.sum())
        out["translucent_accuracy"] = (
            float(d["correct"].to_numpy()[clear].mean()) if clear.any() else None
        )
    return out


# ---------------------------------------------------------------------------- EMG reduction


def reductions_vs_noexo(emg: pd.DataFrame) -> pd.DataFrame:
    """Add ``reduction_mean_pct`` and ``reduction_peak_pct`` vs the matching no-exo rows.

    ``emg``: columns ``subject_id``, ``protocol``, ``condition`` (``no_exo`` among them),
    ``payload_kg``, ``muscle``, ``mean``, ``peak``. The reference is the mean of the subject's
    ``no_exo`` rows for the same protocol, payload and muscle. ``no_exo`` rows get 0.
    """
    keys = ["subject_id", "protocol", "payload_kg", "muscle"]
    _need(emg, [*keys, "condition", "mean", "peak"], "EMG table")
    ref = (
        emg[emg["condition"] == "no_exo"]
        .groupby(keys, as_index=False)[["mean", "peak"]]
        .mean()
        .rename(columns={"mean": "_ref_mean", "peak": "_ref_peak"})
    )
    out = emg.merge(ref, on=keys, how="left", validate="many_to_one")
    miss = out["_ref_mean"].isna()
    if miss.any():
        r = out[miss].iloc[0]
        raise AnalysisError(
            f"no no_exo reference for subject {r['subject_id']}, {r['protocol']}, "
            f"{r['payload_kg']:g} kg, {r['muscle']}"
        )
    for stat in ("mean", "peak"):
        refv = out[f"_ref_{stat}"].to_numpy(float)
        if (refv <= 0).any():
            raise AnalysisError(f"a no_exo {stat} EMG is <= 0: cannot form a reduction")
        out[f"reduction_{stat}_pct"] = 100.0 * (1.0 - out[stat].to_numpy(float) / refv)
    return out.drop(columns=["_ref_mean", "_ref_peak"])


def reduction_summary(results: pd.DataFrame, group: str = "back") -> pd.DataFrame:
    """Mean (and SE over subjects) back/leg EMG reduction per condition and payload.

    Per subject the group's muscles are averaged first, then the subjects.
    """
    _need(
        results,
        [
            "subject_id",
            "condition",
            "payload_kg",
            "muscle_group",
            "reduction_mean_pct",
            "reduction_peak_pct",
        ],
        "results table",
    )
    r = results[(results["muscle_group"] == group) & (results["condition"] != "no_exo")]
    per_subj = r.groupby(["condition", "payload_kg", "subject_id"], as_index=False)[
        ["reduction_mean_pct", "reduction_peak_pct"]
    ].mean()
    g = per_subj.groupby(["condition", "payload_kg"])
    out = g[["reduction_mean_pct", "reduction_peak_pct"]].mean()
    se = g[["reduction_mean_pct", "reduction_peak_pct"]].sem(ddof=1)
    out["se_mean_pct"] = se["reduction_mean_pct"]
    out["se_peak_pct"] = se["reduction_peak_pct"]
    out["n_subjects"] = g.size()
    return out.reset_index()


# ---------------------------------------------------------------------------- mixed models


def fit_lmm(
    df: pd.DataFrame,
    outcome: str,
    fixed: Sequence[str] = ("assistance_type", "payload_class", "muscle"),
    *,
    group: str = "subject_id",
    reference: Mapping[str, str] | None = None,
    effect: tuple[str, str] = ("assistance_type", "adaptive"),
) -> dict:
    """Linear mixed model ``outcome ~ C(f1) + C(f2) + ...`` with a random intercept per group.

    Returns the fixed-effect table (coef, SE, z, p, 95 % CI) keyed by statsmodels term names,
    the subject and residual variances, the ``effect`` term's coefficient, p, CI and
    ``d = coef / sqrt(var_subject + var_residual)``, Shapiro-Wilk of the residuals, and
    whether the fit converged.
    """
    import statsmodels.formula.api as smf
    from statsmodels.tools.sm_exceptions import ConvergenceWarning

    reference = dict({"assistance_type": "static", "payload_class": "light"}, **(reference or {}))
    _need(df, [outcome, group, *fixed], "mixed-model table")
    data = df[[outcome, group, *fixed]].dropna().copy()
    if data[group].nunique() < 2:
        raise AnalysisError("a mixed model needs at least 2 subjects")
    terms = []
    for f in fixed:
        data[f] = data[f].astype(str)
        levels = sorted(data[f].unique())
        if len(levels) < 2:
            continue  # a constant factor has no effect to estimate
        ref = reference.get(f, levels[0])
        if ref not in levels:
            raise AnalysisError(f"reference level {ref!r} of {f} not in the data {levels}")
        terms.append(f"C({f}, Treatment({ref!r}))")
    formula = f"{outcome} ~ " + (" + ".join(terms) if terms else "1")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConvergenceWarning)
        warnings.simplefilter("ignore", RuntimeWarning)
        model = smf.mixedlm(formula, data, groups=data[group])
        res = model.fit(reml=True)
    conv_warn = [str(w.message) for w in caught if issubclass(w.category, ConvergenceWarning)]
    fe = res.fe_params
    ci = res.conf_int().loc[fe.index]
    table = {
        name: {
            "coef": float(fe[name]),
            "se": float(res.bse_fe[name]),
            "z": float(fe[name] / res.bse_fe[name]) if res.bse_fe[name] > 0 else None,
            "p": float(res.pvalues[name]),
            "ci_low": float(ci.loc[name, 0]),
            "ci_high": float(ci.loc[name, 1]),
        }
        for name in fe.index
    }
    var_g = float(np.asarray(res.cov_re)[0, 0])
    var_e = float(res.scale)
    resid = np.asarray(res.resid, dtype=float)
    out = {
        "formula": formula,
        "groups": group,
        "n_obs": int(res.nobs),
        "n_groups": int(data[group].nunique()),
        "method": "REML",
        "fixed_effects": table,
        "var_subject": var_g,
        "var_residual": var_e,
        "converged": bool(res.converged) and not conv_warn,
        "warnings": conv_warn,
        "shapiro_residuals": shapiro(resid),
    }
    f, lvl = effect
    name = next((n for n in table if n.startswith(f"C({f},") and n.endswith(f"[T.{lvl}]")), None)
    if name is not None:
        e = table[name]
        total_sd = math.sqrt(var_g + var_e)
        out["effect"] = {
            "term": name,
            "coef": e["coef"],
            "p": e["p"],
            "ci_low": e["ci_low"],
            "ci_high": e["ci_high"],
            "cohen_d": e["coef"] / total_sd if total_sd > 0 else None,
            "cohen_d_definition": "coef / sqrt(var_subject + var_residual)",
        }
    return out


def shapiro(x: Sequence[float]) -> dict:
    """Shapiro-Wilk W and p (scipy); ``None`` for fewer than 3 values."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if len(x) < 3:
        return {"W": None, "p": None, "n": int(len(x))}
    w, p = sps.shapiro(x)
    return {"W": float(w), "p": float(p), "n": int(len(x))}


# ------------------------------------------------------------------------------- post-hoc


def cohens_dz(diff: Sequence[float]) -> float:
    """Paired Cohen's d_z: ``mean(diff) / sd(diff)`` (ddof 1)."""
    d = np.asarray(diff, dtype=float)
    if len(d) < 2:
        raise AnalysisError("Cohen's d_z needs at least 2 pairs")
    sd = d.std(ddof=1)
    return float(d.mean() / sd) if sd > 0 else float("nan")


def cohens_dav(x: Sequence[float], y: Sequence[float]) -> float:
    """Paired Cohen's d_av: ``mean(x - y) / ((sd_x + sd_y) / 2)`` (ddof 1)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x) != len(y) or len(x) < 2:
        raise AnalysisError("Cohen's d_av needs two equal-length samples of at least 2")
    s = 0.5 * (x.std(ddof=1) + y.std(ddof=1))
    return float((x - y).mean() / s) if s > 0 else float("nan")


def bh_adjust(p: Sequence[float], alpha: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Benjamini-Hochberg adjusted p-values and rejections (statsmodels ``fdr_bh``)."""
    from statsmodels.stats.multitest import multipletests

    p = np.asarray(p, dtype=float)
    if len(p) == 0:
        return np.zeros(0), np.zeros(0, dtype=bool)
    reject, padj, _, _ = multipletests(p, alpha=alpha, method="fdr_bh")
    return padj, reject


def posthoc_paired(
    df: pd.DataFrame,
    value: str,
    *,
    by: Sequence[str] = ("muscle", "payload_kg"),
    condition_col: str = "condition",
    a: str = "adaptive",
    b: str = "static",
    subject: str = "subject_id",
    alpha: float = 0.05,
) -> pd.DataFrame:
    """Paired t-tests ``a`` vs ``b`` per cell of ``by`` (pairs: subjects), BH over all cells.

    Rows are averaged per subject, cell and condition first (e.g. over lifting cycles).
    Returns ``by`` columns, ``n_pairs``, ``mean_a``, ``mean_b``, ``mean_diff``, ``t``, ``p``,
    ``p_bh``, ``significant``, ``d_z``, ``d_av``.
    """
    _need(df, [value, subject, condition_col, *by], "post-hoc table")
    d = df[df[condition_col].isin([a, b])]
    m = d.groupby([*by, subject, condition_col])[value].mean().unstack(condition_col)
    rows = []
    for cell, g in m.groupby(level=list(range(len(by)))):
        g = g.dropna(subset=[c for c in (a, b) if c in g.columns])
        if a not in g.columns or b not in g.columns or len(g) < 2:
            continue
        x, y = g[a].to_numpy(float), g[b].to_numpy(float)
        t, p = sps.ttest_rel(x, y)
        cell = cell if isinstance(cell, tuple) else (cell,)
        row = dict(zip(by, cell, strict=True))
        row.update(
            {
                "n_pairs": len(x),
                "mean_a": float(x.mean()),
                "mean_b": float(y.mean()),
                "mean_diff": float((x - y).mean()),
                "t": float(t),
                "p": float(p),
                "d_z": cohens_dz(x - y),
                "d_av": cohens_dav(x, y),
            }
        )
        rows.append(row)
    out = pd.DataFrame(
        rows, columns=[*by, "n_pairs", "mean_a", "mean_b", "mean_diff", "t", "p", "d_z", "d_av"]
    )
    padj, rej = bh_adjust(out["p"].to_numpy(float), alpha)
    out["p_bh"] = padj
    out["significant"] = rej
    return out


# -------------------------------------------------------------------------------- assembly


def lmm_table(results: pd.DataFrame, *, group: str = "back", stat: str = "mean") -> pd.DataFrame:
    """The EMG mixed-model table of a validation campaign: the assisted rows of ``group``
    (static, adaptive and any user controller's condition; ``no_exo`` is the reference every
    reduction is taken against).

    One row per subject, condition, payload and muscle (averaged over lifting cycles), with
    ``assistance_type`` (= condition), ``payload_class`` and ``reduction_<stat>_pct``.
    """
    col = f"reduction_{stat}_pct"
    _need(
        results,
        ["subject_id", "condition", "payload_kg", "muscle", "muscle_group", col],
        "results table",
    )
    r = results[(results["condition"] != "no_exo") & (results["muscle_group"] == group)]
    r = r.groupby(["subject_id", "condition", "payload_kg", "muscle"], as_index=False)[col].mean()
    r["assistance_type"] = r["condition"]
    r["payload_class"] = [payload_label(k) for k in r["payload_kg"]]
    return r


def validation_stats(
    results: pd.DataFrame,
    decisions: pd.DataFrame | None = None,
    questionnaire: pd.DataFrame | None = None,
    alpha: float = 0.05,
) -> dict:
    """Everything of ``stats.json`` from a validation campaign's tables.

    ``results``: results.parquet schema (``docs/analysis.md``). ``decisions``: the pipeline's
    decisions (see :func:`pipeline_metrics`). ``questionnaire``: ``subject_id``, ``condition``,
    ``payload_kg``, ``j_dsc`` (0-1).
    """
    out: dict = {"alpha": alpha}
    emg = lmm_table(results)
    if emg.empty:
        raise AnalysisError("no static/adaptive back-muscle rows for the EMG mixed model")
    out["lmm_emg"] = fit_lmm(emg, "reduction_mean_pct")
    ph = posthoc_paired(emg, "reduction_mean_pct", alpha=alpha)
    out["posthoc_emg"] = {
        "test": "paired t-test adaptive vs static per muscle and payload, Benjamini-Hochberg",
        "effect_size": "d_z = mean(diff)/sd(diff); d_av = mean(diff)/mean(sd_a, sd_b)",
        "tests": ph.to_dict("records"),
    }
    # user controllers (conditions named package.module:Factory): each against both of the
    # paper's policies, the same test and correction
    extra = sorted(set(emg["condition"]) - {"static", "adaptive"})
    if extra:
        out["posthoc_controllers"] = {
            c: {
                f"vs_{b}": posthoc_paired(emg, "reduction_mean_pct", a=c, b=b, alpha=alpha).to_dict(
                    "records"
                )
                for b in ("static", "adaptive")
            }
            for c in extra
        }
    if questionnaire is not None and len(questionnaire):
        q = questionnaire[questionnaire["condition"].isin(["static", "adaptive"])].copy()
        q["assistance_type"] = q["condition"]
        q["payload_class"] = [payload_label(k) for k in q["payload_kg"]]
        out["lmm_discomfort"] = fit_lmm(q, "j_dsc", fixed=("assistance_type", "payload_class"))
    if decisions is not None and len(decisions):
        out["pipeline"] = pipeline_metrics(decisions)
        vision = vision_decisions(decisions)
        if vision is not None:
            out["pipeline_vision"] = pipeline_metrics(vision)
    summ = reduction_summary(results)
    out["back_reduction"] = summ.to_dict("records")
    out["paper"] = PAPER_STATS
    return out


def write_stats_json(path: str | Path, stats: dict) -> Path:
    """``stats.json`` of a validation campaign (atomic)."""
    return write_json_atomic(path, {**stats, "versions": provenance()})
