"""Eq. 3 scoring, answer validation, the answers CSV, the virtual response and preference model."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from exolift.errors import ExoliftError
from exolift.experiments.analysis import AnalysisError
from exolift.experiments.analysis import questionnaire as q

DOCS = Path(__file__).resolve().parents[1] / "docs"


def test_eq3_hand_calculation_with_reversed_items():
    answers = [5, 1, 4, 2, 3, 3, 1, 2, 5]
    # flipped: q2 1->5, q7 1->5, q8 2->4, q9 5->1
    # 2*5 + 2*5 + 1.5*4 + 2*2 + 3 + 3 + 5 + 4 + 1 = 46
    assert q.discomfort_score(answers) == pytest.approx(46.0)
    assert q.discomfort_score(answers, normalise=True) == pytest.approx((46 - 12.5) / 50)


def test_eq3_extremes_and_weights():
    worst = [5, 1, 5, 5, 5, 5, 1, 1, 1]  # every statement at its most uncomfortable
    best = [1, 5, 1, 1, 1, 1, 5, 5, 5]
    assert q.discomfort_score(worst) == pytest.approx(62.5)
    assert q.discomfort_score(best) == pytest.approx(12.5)
    assert q.discomfort_score(worst, normalise=True) == pytest.approx(1.0)
    assert q.discomfort_score(best, normalise=True) == pytest.approx(0.0)
    # one step on each item moves the score by that item's weight, sign flipped if reversed
    base = np.full(9, 3)
    for k in range(9):
        a = base.copy()
        a[k] = 4
        sign = -1 if (k + 1) in (2, 7, 8, 9) else 1
        assert q.discomfort_score(a) - q.discomfort_score(base) == pytest.approx(
            sign * [2, 2, 1.5, 2, 1, 1, 1, 1, 1][k]
        )


def test_vectorised_matches_single():
    rng = np.random.default_rng(0)
    a = rng.integers(1, 6, size=(20, 9))
    many = q.discomfort_score(a)
    assert many.shape == (20,)
    assert [q.discomfort_score(r) for r in a] == pytest.approx(list(many))


@pytest.mark.parametrize(
    "bad",
    [
        [1] * 8,
        [0, 1, 1, 1, 1, 1, 1, 1, 1],
        [1, 6, 1, 1, 1, 1, 1, 1, 1],
        [1, 2.5, 1, 1, 1, 1, 1, 1, 1],
        [np.nan] + [1] * 8,
    ],
)
def test_invalid_answers_raise_one_line(bad):
    with pytest.raises(q.QuestionnaireError) as e:
        q.discomfort_score(bad)
    assert isinstance(e.value, ExoliftError)
    assert "\n" not in str(e.value)


def test_read_documented_example_csv():
    df = q.read_answers_csv(DOCS / "questionnaire_example.csv")
    assert len(df) == 5
    assert set(df["source"]) == {"measured"}
    last = df.iloc[-1]
    assert last["condition"] == "adaptive"
    assert last["j_dsc_raw"] == pytest.approx(46.0)
    assert df["notes"].iloc[1] == "pressure at the thigh cuffs"


@pytest.mark.parametrize(
    "edit, msg",
    [
        (lambda t: t.replace("P01,baseline,low,5,1,", "P01,baseline,low,5,7,"), "q1"),
        (lambda t: t.replace("baseline,low", "baseline,lowish"), "condition"),
        (lambda t: t.replace(",q9,", ",qq,"), "header lacks q9"),
        (lambda t: t + "P01,baseline,low,5,1,4,1,2,1,1,3,4,3,\n", "second answer set"),
        (
            lambda t: t.replace("P02,validation,static,10", "P02,validation,static,ten"),
            "payload_kg",
        ),
    ],
)
def test_csv_errors_name_the_line(tmp_path, edit, msg):
    p = tmp_path / "a.csv"
    p.write_text(edit((DOCS / "questionnaire_example.csv").read_text()))
    with pytest.raises(q.QuestionnaireError, match=msg) as e:
        q.read_answers_csv(p)
    assert "\n" not in str(e.value)


def _measures(force=60.0, **kw):
    m = {
        "cuff_force_peak_n": force,
        "cuff_force_mean_n": force / 3,
        "frame_force_peak_n": 0.7 * force,
        "frame_force_mean_n": 0.25 * force,
        "pressure_peak_kpa": force / 6,
        "hip_misalignment_m": 0.01,
        "negative_power_fraction": 0.1,
        "motion_deviation_rad": 0.03,
        "emg_reduction_pct": 10.0,
    }
    m.update(kw)
    return m


def test_rater_is_seeded_and_subjects_differ():
    r1, r1b, r2 = q.VirtualRater(1), q.VirtualRater(1), q.VirtualRater(2)
    m = _measures()
    assert (r1.answer(m, "t1") == r1b.answer(m, "t1")).all()
    assert r1.sensitivities == r1b.sensitivities
    assert r1.sensitivities != r2.sensitivities
    a = r1.answer(m, "t1")
    assert a.dtype.kind == "i" and a.min() >= 1 and a.max() <= 5


def test_rater_discomfort_rises_with_force_and_falls_with_relief():
    raters = [q.VirtualRater(s, noise_sd=0.0) for s in range(10)]
    for r in raters:
        lo = q.discomfort_score(r.answer(_measures(20.0), "k"))
        hi = q.discomfort_score(r.answer(_measures(200.0), "k"))
        assert hi >= lo
    mean_lo = np.mean([q.discomfort_score(r.answer(_measures(20.0), "k")) for r in raters])
    mean_hi = np.mean([q.discomfort_score(r.answer(_measures(200.0), "k")) for r in raters])
    assert mean_hi > mean_lo + 5
    # noiseless latent agreement, item 3 ("work against"): linear in negative power fraction
    r = q.VirtualRater(3)
    a0 = r.agreement(_measures(negative_power_fraction=0.0))[2]
    a1 = r.agreement(_measures(negative_power_fraction=0.25))[2]
    f = r.sensitivities["negative_power_fraction"]
    assert a1 - a0 == pytest.approx(1.2 * f)
    with pytest.raises(AnalysisError, match="pressure_peak_kpa"):
        r.answer({k: v for k, v in _measures().items() if k != "pressure_peak_kpa"}, "k")


def test_preference_weighs_effort_against_discomfort():
    r = q.VirtualRater(5, choice_temperature=0.05)
    # strong: big relief, little extra discomfort -> strong; the reverse -> low
    assert r.prefer({"low": (2.0, 0.2), "strong": (30.0, 0.25)}, "a") == "strong"
    assert r.prefer({"low": (2.0, 0.2), "strong": (3.0, 0.8)}, "a") == "low"
    w = r.preference_weights
    u = r.utility(10.0, 0.3)
    assert u == pytest.approx(w["effort"] * 1.0 - w["discomfort"] * 3.0)


def test_choose_preferences_and_samples():
    raters = q.raters_for(["a", "b"], seed=0)
    rows = []
    for s in ("a", "b"):
        for kg in (5.0, 15.0):
            rows.append(
                {
                    "subject_id": s,
                    "condition": "low",
                    "payload_kg": kg,
                    "emg_reduction_pct": 1.0,
                    "j_dsc": 0.2,
                }
            )
            rows.append(
                {
                    "subject_id": s,
                    "condition": "strong",
                    "payload_kg": kg,
                    "emg_reduction_pct": 40.0 if kg == 15 else 1.0,
                    "j_dsc": 0.25 if kg == 15 else 0.9,
                }
            )
    prefs = q.choose_preferences(pd.DataFrame(rows), raters)
    assert len(prefs) == 4 and set(prefs["source"]) == {"model"}
    p = prefs.set_index(["subject_id", "payload_kg"])["preferred"]
    assert all(p[(s, 15.0)] == "strong" for s in "ab")
    assert all(p[(s, 5.0)] == "low" for s in "ab")
    smp = q.preference_samples(prefs)
    assert len(smp) == 8
    assert smp.groupby(["subject_id", "payload_kg"])["value"].sum().eq(1).all()
    chosen = smp[(smp.payload_kg == 15) & (smp.value == 1)]
    assert (chosen["assistance"] == 1.0).all()
