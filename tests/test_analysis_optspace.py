"""GP surfaces, the derivative-zero optimum, the exponential fit and optimization.json."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from exolift.experiments.analysis import AnalysisError
from exolift.experiments.analysis import optspace as o

DOCS = Path(__file__).resolve().parents[1] / "docs"
A_TRUE, B_TRUE, C_TRUE = 0.72, 1.1, -1.2


def g_true(p):
    """The optimum A*(P) of the paper's curve P = a exp(b A) + c."""
    return np.log((np.asarray(p) - C_TRUE) / A_TRUE) / B_TRUE


def test_paper_parameters_imply_a_0464_and_73_percent():
    a0 = o.implied_assistance(0.720, 1.100, -1.200)
    assert a0 == pytest.approx(math.log(1.2 / 0.72) / 1.1)
    assert round(a0, 3) == 0.464
    assert round(o.implied_medium_pct(0.720, 1.100, -1.200), 1) == 73.2
    with pytest.raises(AnalysisError, match="never reaches"):
        o.implied_assistance(0.72, 1.1, 0.5)  # exp > 0 can never reach payload 0


def test_normalisations():
    assert o.normalise_payload(5.0) == -1 and o.normalise_payload(15.0) == 1
    assert o.payload_kg(0.0) == 10.0
    assert o.normalise_assistance(10.8, 10.8, 24.0) == -1
    assert o.normalise_assistance(24.0, 10.8, 24.0) == 1
    assert o.assistance_pct(0.464) == pytest.approx(73.2)


def test_total_objective_closed_form_optimum():
    # J_emg = -(A-0.3)^2 (range on the grid [-1.69, 0]), J_dsc = A (range [-1, 1]), J_prf = P:
    # dJ_tot/dA = 0.6 * -2(A-0.3)/1.69 - 0.2/2 = 0  ->  A = 0.3 - 0.1*1.69/1.2
    emg = o.FunctionSurface(lambda a, p: -((a - 0.3) ** 2), lambda a, p: -2 * (a - 0.3))
    dsc = o.FunctionSurface(lambda a, p: a)
    prf = o.FunctionSurface(lambda a, p: p)
    tot = o.TotalObjective(emg, dsc, prf)
    assert tot.ranges["emg"] == pytest.approx((-1.69, 0.0))
    opt = o.optimal_assistance(tot, [-0.5, 0.0, 0.7])
    assert (opt["kind"] == "interior").all()
    assert opt["assistance_opt"].to_numpy() == pytest.approx(0.3 - 0.1 * 1.69 / 1.2, abs=1e-8)
    assert np.abs(opt["dj_da"]).max() < 1e-8


def test_boundary_optimum_is_marked():
    mono = o.FunctionSurface(lambda a, p: a)  # always better with more assistance
    flat = o.FunctionSurface(lambda a, p: 0 * a)
    opt = o.optimal_assistance(o.TotalObjective(mono, flat, flat), [0.0])
    assert opt["kind"].iloc[0] == "boundary"
    assert opt["assistance_opt"].iloc[0] == 1.0


def test_exponential_fit_exact_points():
    a = np.linspace(-0.8, 0.95, 15)
    fit = o.fit_exponential(a, A_TRUE * np.exp(B_TRUE * a) + C_TRUE)
    assert (fit.a, fit.b, fit.c) == pytest.approx((A_TRUE, B_TRUE, C_TRUE), rel=1e-6)
    assert fit.rmse < 1e-8 and fit.r2 == pytest.approx(1.0)
    # R^2 and RMSE by hand on a perturbed set
    y = A_TRUE * np.exp(B_TRUE * a) + C_TRUE + 0.05 * np.sin(7 * a)
    f = o.fit_exponential(a, y)
    res = y - f.payload(a)
    assert f.rmse == pytest.approx(np.sqrt(np.mean(res**2)))
    assert f.r2 == pytest.approx(1 - np.sum(res**2) / np.sum((y - y.mean()) ** 2))
    with pytest.raises(AnalysisError, match="at least 4"):
        o.fit_exponential(a[:3], y[:3])


def _known_samples(noise=0.05, seed=1):
    rng = np.random.default_rng(seed)
    g = np.linspace(-1, 1, 9)
    aa, pp = (x.ravel() for x in np.meshgrid(g, g, indexing="ij"))
    surf = {
        "j_emg_mean_all": 10 - 8 * (aa - g_true(pp)) ** 2,
        "j_dsc": 0.5 + 0.2 * pp,  # no assistance dependence: the optimum stays g_true
        "j_prf": 0.5 * pp,
    }
    return pd.DataFrame(
        [
            {"metric": m, "assistance": a, "payload": p, "value": v + noise * rng.standard_normal()}
            for m, vals in surf.items()
            for a, p, v in zip(aa, pp, vals, strict=True)
        ]
    )


def test_gp_recovers_known_optimum_and_exponential(tmp_path):
    res = o.analyse(_known_samples(), payloads=np.linspace(-0.9, 0.9, 19), restarts=1)
    opt = res.optima
    assert (opt["kind"] == "interior").all()
    err = np.abs(opt["assistance_opt"] - g_true(opt["payload"]))
    assert err.max() < 0.04, err.max()
    assert res.fit.a == pytest.approx(A_TRUE, rel=0.06)
    assert res.fit.b == pytest.approx(B_TRUE, rel=0.06)
    assert res.fit.c == pytest.approx(C_TRUE, rel=0.03)
    assert res.medium_assistance == pytest.approx(0.464, abs=0.02)
    # the GP settings came from the marginal likelihood: noise near the planted 0.05^2
    st = res.surfaces["j_emg_mean_all"].settings()
    assert st["noise_level"] * st["y_std"] ** 2 == pytest.approx(0.05**2, rel=1.0)
    path = o.write_optimization_json(tmp_path / "optimization.json", res)
    doc = json.loads(path.read_text())
    assert doc["paper"]["a"] == 0.72
    assert doc["comparison"]["medium_assistance_pct"]["paper"] == 73.0
    assert doc["medium_assistance_pct"] == pytest.approx(o.assistance_pct(res.medium_assistance))
    assert len(doc["optimal_assistance"]) == 19
    assert np.asarray(doc["grid"]["j_tot"]).shape == (41, 41)
    assert not list(tmp_path.glob(".optimization.json.*"))  # no temporary left


def test_gp_input_checks():
    with pytest.raises(AnalysisError, match="normalised"):
        o.fit_surface([0, 2, 0.5], [0, 0, 0], [1, 2, 3])
    with pytest.raises(AnalysisError, match="at least 3"):
        o.fit_surface([0, 1], [0, 0], [1, 2])


def test_documented_samples_csv_runs_through_the_same_functions(tmp_path):
    s = o.read_samples_csv(DOCS / "optspace_samples_example.csv")
    assert set(s["metric"]) == {"j_emg_mean_all", "j_dsc", "j_prf"}
    assert set(s["assistance"]) == {-1.0, 0.0, 1.0}
    assert s["payload"].min() == -1 and s["payload"].max() == 1
    res = o.analyse(s, restarts=0)
    assert len(res.optima) == 41
    bad = tmp_path / "bad.csv"
    bad.write_text("metric,assistance,payload_kg,value\nj_emg_mean_all,huge,5,1\n")
    with pytest.raises(AnalysisError, match="bad.csv:2"):
        o.read_samples_csv(bad)
    bad.write_text("metric,assistance,payload_kg,value\nj_emg_mean_all,0.5,25,1\n")
    with pytest.raises(AnalysisError, match="outside 5-15"):
        o.read_samples_csv(bad)
