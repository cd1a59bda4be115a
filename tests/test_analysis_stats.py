"""Pipeline metrics, EMG reductions, mixed models, post-hoc tests, BH, Cohen's d."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from exolift.experiments.analysis import AnalysisError
from exolift.experiments.analysis import stats as st
from exolift.experiments.analysis.synthetic import synthetic_decisions, synthetic_results


def test_bh_against_hand_calculation():
    # sorted p: 0.005, 0.01, 0.03, 0.04 -> p*m/rank: 0.02, 0.02, 0.04, 0.04
    padj, rej = st.bh_adjust([0.01, 0.04, 0.03, 0.005])
    assert padj == pytest.approx([0.02, 0.04, 0.04, 0.02])
    assert rej.tolist() == [True, True, True, True]
    # step-up monotonicity: raw 0.004, 0.04, 0.028, 0.5 -> running min from the top
    padj, rej = st.bh_adjust([0.001, 0.02, 0.021, 0.5])
    assert padj == pytest.approx([0.004, 0.028, 0.028, 0.5])
    assert rej.tolist() == [True, True, True, False]


def test_cohens_d_closed_forms():
    x, y = np.array([1.0, 2, 3, 4]), np.array([0.0, 0, 1, 1])
    # diff 1,2,2,3: mean 2, sd sqrt(2/3)
    assert st.cohens_dz(x - y) == pytest.approx(2 / np.sqrt(2 / 3))
    sx, sy = np.sqrt(5 / 3), np.sqrt(1 / 3)
    assert st.cohens_dav(x, y) == pytest.approx(2 / ((sx + sy) / 2))


def _planted(effect=8.0, seed=3, n=12, sd_subject=12.0, sd_resid=14.0):
    rng = np.random.default_rng(seed)
    rows = []
    for s in range(n):
        u = rng.normal(0, sd_subject)
        for c in ("static", "adaptive"):
            for kg, pe in ((5.0, 0.0), (10.0, 3.0), (15.0, 6.0)):
                for m, me in (("esl_l", 0), ("esl_r", 0), ("esi_l", 4), ("esi_r", 4)):
                    rows.append(
                        {
                            "subject_id": f"s{s}",
                            "condition": c,
                            "assistance_type": c,
                            "payload_kg": kg,
                            "payload_class": st.payload_label(kg),
                            "muscle": m,
                            "y": 5
                            + u
                            + (effect if c == "adaptive" else 0)
                            + pe
                            + me
                            + rng.normal(0, sd_resid),
                        }
                    )
    return pd.DataFrame(rows)


def test_mixed_model_recovers_planted_effect():
    r = st.fit_lmm(_planted(), "y")
    e = r["effect"]
    assert e["ci_low"] < 8.0 < e["ci_high"]
    assert abs(e["coef"] - 8.0) < 2 * r["fixed_effects"][e["term"]]["se"]
    assert e["p"] < 0.001
    heavy = r["fixed_effects"]["C(payload_class, Treatment('light'))[T.heavy]"]
    assert heavy["ci_low"] < 6.0 < heavy["ci_high"]
    # variance components near the planted 144 and 196
    assert 50 < r["var_subject"] < 400 and 140 < r["var_residual"] < 260
    assert e["cohen_d"] == pytest.approx(e["coef"] / np.sqrt(r["var_subject"] + r["var_residual"]))
    assert r["converged"] and r["shapiro_residuals"]["p"] > 0.01
    null = st.fit_lmm(_planted(effect=0.0, seed=4), "y")["effect"]
    assert null["ci_low"] < 0.0 < null["ci_high"]


def test_posthoc_matches_scipy_and_bh():
    df = _planted()
    ph = st.posthoc_paired(df, "y")
    assert len(ph) == 12
    cell = df[(df.muscle == "esl_l") & (df.payload_kg == 10.0)]
    a = cell[cell.condition == "adaptive"].sort_values("subject_id")["y"].to_numpy()
    b = cell[cell.condition == "static"].sort_values("subject_id")["y"].to_numpy()
    d = a - b
    t = d.mean() / (d.std(ddof=1) / np.sqrt(len(d)))
    row = ph[(ph.muscle == "esl_l") & (ph.payload_kg == 10.0)].iloc[0]
    assert row["t"] == pytest.approx(t)
    assert row["p"] == pytest.approx(2 * sps.t.sf(abs(t), len(d) - 1))
    assert row["d_z"] == pytest.approx(d.mean() / d.std(ddof=1))
    assert ph["p_bh"].to_numpy() == pytest.approx(st.bh_adjust(ph["p"].to_numpy())[0])
    assert (ph["p_bh"] >= ph["p"] - 1e-15).all()


def test_pipeline_metrics_hand_example():
    dec = pd.DataFrame(
        [
            # subject a: 3 right on time, 1 wrong
            ("a", "light", "light", 1.0, 2.0),
            ("a", "medium", "medium", 1.0, 2.0),
            ("a", "heavy", "heavy", 1.0, 2.0),
            ("a", "heavy", "medium", 1.0, 2.0),
            # subject b: 1 right but late, 1 no decision, 1 right, 1 wrong
            ("b", "light", "light", 3.0, 2.0),
            ("b", "medium", None, np.nan, 2.0),
            ("b", "medium", "medium", 0.5, 2.0),
            ("b", "light", "heavy", 1.0, 2.0),
        ],
        columns=["subject_id", "true_class", "predicted_class", "decided_at_s", "lift_onset_s"],
    )
    m = st.pipeline_metrics(dec)
    assert m["accuracy"] == pytest.approx(4 / 8)
    assert m["per_subject_accuracy"] == pytest.approx({"a": 0.75, "b": 0.25})
    # predicted (on time): light 1 (right), medium 3 (2 right), heavy 2 (1 right)
    assert m["precision"] == pytest.approx({"light": 1.0, "medium": 2 / 3, "heavy": 0.5})
    assert m["recall"] == pytest.approx({"light": 1 / 3, "medium": 2 / 3, "heavy": 1 / 2})
    cm = np.asarray(m["confusion_matrix"]["counts"])
    assert m["confusion_matrix"]["columns_predicted"] == ["light", "medium", "heavy", "none"]
    assert cm.tolist() == [[1, 0, 1, 1], [0, 2, 0, 1], [0, 1, 1, 0]]
    assert cm.sum() == 8


def test_reductions_vs_noexo_closed_form():
    df = pd.DataFrame(
        [
            ("s", "baseline", "no_exo", 5.0, "esl_l", 0.20, 0.50),
            ("s", "baseline", "strong", 5.0, "esl_l", 0.15, 0.40),
            ("s", "baseline", "no_exo", 15.0, "esl_l", 0.40, 1.00),
            ("s", "baseline", "strong", 15.0, "esl_l", 0.44, 0.90),
        ],
        columns=["subject_id", "protocol", "condition", "payload_kg", "muscle", "mean", "peak"],
    )
    r = st.reductions_vs_noexo(df)
    assert r["reduction_mean_pct"].tolist() == pytest.approx([0, 25, 0, -10])
    assert r["reduction_peak_pct"].tolist() == pytest.approx([0, 20, 0, 10])
    with pytest.raises(AnalysisError, match="no no_exo reference"):
        st.reductions_vs_noexo(df[df.payload_kg == 5.0].assign(payload_kg=[5.0, 10.0]))


def test_validation_stats_written(tmp_path):
    res = synthetic_results(6, protocols=("validation",))
    qn = pd.DataFrame(
        [
            {"subject_id": s, "condition": c, "payload_kg": kg, "j_dsc": 0.3 + 0.01 * i}
            for i, (s, c, kg) in enumerate(
                (s, c, kg)
                for s in res.subject_id.unique()
                for c in ("static", "adaptive")
                for kg in (5.0, 10.0, 15.0)
            )
        ]
    )
    out = st.validation_stats(res, synthetic_decisions(6), qn)
    assert out["lmm_emg"]["effect"]["ci_low"] < 8.0 < out["lmm_emg"]["effect"]["ci_high"]
    assert "lmm_discomfort" in out and "pipeline" in out
    p = st.write_stats_json(tmp_path / "stats.json", out)
    doc = json.loads(p.read_text())
    assert doc["paper"]["lmm_emg_cohen_d"] == 0.405
    assert len(doc["posthoc_emg"]["tests"]) == 12
