"""A campaign folder from synthetic tables through analyse_campaign and write_report."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from exolift.experiments.analysis import AnalysisError, report
from exolift.experiments.analysis.synthetic import synthetic_decisions, synthetic_results


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    d = tmp_path_factory.mktemp("campaign")
    synthetic_results(6, seed=1).to_parquet(d / "results.parquet")
    synthetic_decisions(6, seed=1).to_parquet(d / "decisions.parquet")
    written = report.analyse_campaign(d, restarts=0, bootstrap=40)
    return d, written


def test_analyse_writes_json_and_model_tables(campaign):
    d, written = campaign
    names = {p.name for p in written}
    assert {
        "optimization.json",
        "stats.json",
        "questionnaire.parquet",
        "preferences.parquet",
    } <= names
    q = pd.read_parquet(d / "questionnaire.parquet")
    assert set(q["source"]) == {"model"}
    assert q["j_dsc"].between(0, 1).all()
    opt = json.loads((d / "optimization.json").read_text())
    assert opt["sources"]["discomfort"] == "model"
    assert opt["emg_metric"] == "j_emg_mean_all"
    assert opt["paper"]["b"] == 1.1
    # the well-posed space: design-bounded length scales, checks and intervals recorded
    st = opt["surfaces"]["j_emg_mean_all"]
    assert st["length_scale_bounds_assistance"] == [1.0, 10.0]  # levels 1.0 apart
    assert st["at_bound"] == {} or set(st["at_bound"]) <= {
        "length_scale_assistance",
        "length_scale_payload",
        "noise_level",
        "signal_variance",
    }
    assert opt["predictive_checks"]["j_emg_mean_all"]["n_folds"] == 6
    assert opt["bootstrap"]["n_resamples"] == 40 and opt["bootstrap"]["n_subjects"] == 6
    assert all("ci_low" in r for r in opt["optimal_assistance"])
    st = json.loads((d / "stats.json").read_text())
    # planted adaptive gain 8 pp in the synthetic validation back EMG
    e = st["lmm_emg"]["effect"]
    assert e["ci_low"] < 8.0 < e["ci_high"]
    assert st["pipeline"]["n_decisions"] == 6 * 9


def test_report_and_figures(campaign):
    d, _ = campaign
    paths = report.write_report(d)
    assert paths[0] == d / "report.md"
    md = paths[0].read_text()
    for s in (
        "Headline numbers beside the paper",
        "16.92",
        "8.15",
        "82.41",
        "0.405",
        "simulated",
        "model",
        "### Surfaces and their checks",
        "LOSO RMSE",
        "A_opt 95 % CI",
    ):
        assert s in md, s
    # the synthetic J_EMG rises linearly with assistance (synthetic.py: 8 + 5 A + 2 P): the
    # report must say where the optimum is at the strong edge
    opt = json.loads((d / "optimization.json").read_text())
    if opt["flags"]["boundary_optima"]["n"]:
        assert "**Optimum on the boundary of the assistance range**" in md
    else:
        assert "No optimum sits on the boundary" in md
    pngs = [p for p in paths if p.suffix == ".png"]
    assert {p.name for p in pngs} >= {
        "optimization_surfaces.png",
        "gradient_fit.png",
        "confusion_matrix.png",
        "emg_baseline_mean.png",
        "emg_validation_peak.png",
    }
    for p in pngs:
        with Image.open(p) as im:
            assert im.format == "PNG" and im.size[0] > 200
            assert np.asarray(im).std() > 5  # not blank
    assert not list(d.glob(".report.md.*")) and not list(d.glob(".figures.tmp-*"))


def test_headline_verdict_rule():
    # paper strong 5 kg back mean 6.32: inside [5, 7] agrees, outside [7, 9] disagrees
    assert report._verdict_ci(6.32, 5, 7).startswith("agrees")
    assert "disagrees" in report._verdict_ci(6.32, 7, 9)
    lo, hi = report.wilson(82, 100)
    assert lo < 0.82 < hi and hi - lo == pytest.approx(0.152, abs=0.01)


def test_failed_report_leaves_previous_files(tmp_path):
    synthetic_results(3, protocols=("validation",)).to_parquet(tmp_path / "results.parquet")
    report.write_report(tmp_path)
    before = (tmp_path / "report.md").read_text()
    figs = sorted(p.name for p in (tmp_path / "figures").iterdir())
    bad = pd.read_parquet(tmp_path / "results.parquet").drop(columns=["muscle_group"])
    bad.to_parquet(tmp_path / "results.parquet")
    with pytest.raises(AnalysisError, match="muscle_group"):
        report.write_report(tmp_path)
    assert (tmp_path / "report.md").read_text() == before
    assert sorted(p.name for p in (tmp_path / "figures").iterdir()) == figs


def test_missing_results_is_one_line_error(tmp_path):
    with pytest.raises(AnalysisError, match="no results.parquet"):
        report.write_report(tmp_path)


def test_crash_while_drawing_keeps_previous_figures(tmp_path, monkeypatch):
    synthetic_results(3, protocols=("validation",)).to_parquet(tmp_path / "results.parquet")
    report.write_report(tmp_path)
    before = (tmp_path / "report.md").read_text()
    figs = sorted(p.name for p in (tmp_path / "figures").iterdir())

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(report, "fig_boxplots", boom)
    with pytest.raises(RuntimeError):
        report.write_report(tmp_path)
    assert (tmp_path / "report.md").read_text() == before
    assert sorted(p.name for p in (tmp_path / "figures").iterdir()) == figs
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_with_the_insoles_the_paper_is_compared_with_the_camera_only():
    """stats.json with ``pipeline_vision`` (fused perception): the paper's 82.41 % is
    compared with the camera's own accuracy; the fused accuracy gets a row with no paper
    value and no verdict against it."""

    def metrics(acc, n):
        cm = [[n // 3, 0, 0, 0], [0, n // 3, 0, 0], [0, 0, n // 3, 0]]
        return {
            "n_decisions": n,
            "accuracy": acc,
            "precision": {"light": 1.0, "medium": 1.0, "heavy": 1.0},
            "confusion_matrix": {"rows_true": ["light", "medium", "heavy"], "counts": cm},
        }

    st = {"pipeline": metrics(1.0, 45), "pipeline_vision": metrics(20 / 45, 45)}
    results = synthetic_results(2, seed=1)
    rows = {r["quantity"]: r for r in report.headline_rows(results, None, st)}
    fused = rows["fused accuracy % (vision, then the insoles)"]
    assert fused["virtual"] == "100.00" and fused["paper"] == "-"
    assert "not compared" in fused["verdict"]
    vis = rows["vision pipeline accuracy % (its own decisions)"]
    assert vis["virtual"] == "44.44" and vis["paper"] == "82.41"
    assert "disagrees" in vis["verdict"]
    assert "pipeline accuracy %" not in rows  # no row compares the fused accuracy with it
    # without the insoles: the one row, as before
    rows = {
        r["quantity"] for r in report.headline_rows(results, None, {"pipeline": st["pipeline"]})
    }
    assert "pipeline accuracy %" in rows and not any(r.startswith("fused") for r in rows)


def test_opaque_and_translucent_lifts_get_their_own_rows():
    """With opaque lifts the camera's abstained-or-right share on them is reported with no
    paper value, and its accuracy on the translucent lifts (the paper's kind) against 82.41 %;
    without opaque lifts neither row appears."""
    cm = [[6, 0, 0, 0], [0, 6, 0, 0], [0, 0, 0, 6]]
    p = {
        "n_decisions": 18,
        "accuracy": 12 / 18,
        "precision": {"light": 1.0, "medium": 1.0, "heavy": None},
        "confusion_matrix": {"rows_true": ["light", "medium", "heavy"], "counts": cm},
        "opaque_lifts": 6,
        "opaque_abstained_or_right": 5 / 6,
        "translucent_lifts": 12,
        "translucent_accuracy": 11 / 12,
    }
    results = synthetic_results(2, seed=1)
    rows = {r["quantity"]: r for r in report.headline_rows(results, None, {"pipeline": p})}
    op = rows["opaque boxes: abstained or right %"]
    assert op["virtual"] == "83.33" and op["n"] == 6 and op["paper"] == "-"
    tr = rows["translucent boxes: accuracy %"]
    assert tr["virtual"] == "91.67" and tr["n"] == 12 and tr["paper"] == "82.41"
    lo, hi = report.wilson(11, 12)
    assert tr["ci"] == f"[{100 * lo:.2f}, {100 * hi:.2f}]"
    del p["opaque_lifts"]
    rows = {r["quantity"] for r in report.headline_rows(results, None, {"pipeline": p})}
    assert not any("opaque" in r or "translucent" in r for r in rows)
