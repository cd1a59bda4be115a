"""Campaign orchestration: plan, seeds, trial folders, resume, results.parquet, backends, CLI.

Most tests inject :func:`fake_trial` (a few milliseconds, deterministic from the spec's seed)
so they are about the orchestration; one runs a real short trial through a worker, and the
real tiny end-to-end campaign and the real-Ray test are ``slow``.
"""

from __future__ import annotations

import json
import shutil
import sys
import types
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from exolift.errors import DivergenceError
from exolift.experiments import campaign as cp
from exolift.experiments.campaign import runner, tables
from exolift.experiments.campaign.backends import InProcessBackend, LocalBackend
from exolift.experiments.cli import main

TINY = dict(duration_s=8.0, cycles=1)
MUSCLES = ("esl_l", "esl_r", "esi_l", "esi_r", "bf_l", "bf_r", "rf_l", "rf_r")
LEVEL_A = {"low": -1.0, "medium": 0.0, "strong": 1.0, "static": -1.0, "adaptive": 0.5}


# ---------------------------------------------------------------------------- a fake trial


def fake_trial(spec, opts):
    """A run dict shaped like run_trial's, deterministic from the spec (no simulation)."""
    rng = np.random.default_rng(spec.seed)
    subj = np.random.default_rng([int(spec.subject.id[1:]), 99])
    hz, dur = 50.0, 6.0
    t = np.arange(int(dur * hz)) / hz
    user = getattr(opts, "controller", None)
    # a user controller (on its base condition): a planted reduction between static's and
    # adaptive's, so the analysis has an effect to find
    a = 0.0 if user else LEVEL_A.get(spec.condition)
    exo = a is not None
    tau = (15 + 8 * a) * np.clip(np.sin(np.pi * t / 3), 0, None) if exo else np.zeros_like(t)
    ts = {
        "time_s": t,
        "trunk_flexion_rad": 0.8 * np.sin(np.pi * t / 3) ** 2,
        "exo_hip_torque_nm": tau,
        "tracking_error_rad": 0.01 * rng.standard_normal(len(t)),
    }
    if spec.protocol == "baseline":
        kgs = [spec.payload_kg]
        boxes = [
            {"id": "b0", "mass_kg": spec.payload_kg, "class": [5, 10, 15].index(spec.payload_kg)}
        ]
        cycles = [{"box": "b0", "start_s": 1.0, "onset_s": 2.0, "end_s": 5.0}]
    else:
        kgs = [5.0, 10.0, 15.0]
        boxes = [{"id": f"b{i}", "mass_kg": kg, "class": i} for i, kg in enumerate(kgs)]
        cycles = [
            {"box": f"b{i}", "start_s": 2.0 * i, "onset_s": 2.0 * i + 1.0, "end_s": 2.0 * i + 2.0}
            for i in range(3)
        ]
    emg = {}
    for j, m in enumerate(MUSCLES):
        base = 0.05 + 0.05 * subj.random() + 0.01 * j
        red = (
            0.0 if not exo else (8 + 5 * a + rng.normal(0, 2)) * (1 if m.startswith("es") else 0.3)
        )
        env = np.zeros_like(t)
        for c, kg in zip(cycles, kgs, strict=True):
            w = (t >= c["start_s"]) & (t < c["end_s"])
            env[w] = base * (1 + 0.04 * kg) * (1 - red / 100) * (1.5 + np.sin(3 * t[w]))
        ts[f"emg_{m}"] = env
        w = tables._window_mask(t, cycles)
        emg[m] = {"mean": float(env[w].mean()), "peak": float(env[w].max())}
    summary = {
        "protocol": spec.protocol,
        "condition": spec.condition,
        "seed": spec.seed,
        "subject": {"id": spec.subject.id, "height_m": spec.subject.height_m},
        "metrics": {
            "emg": emg,
            "emg_window": "lifting cycles" if spec.protocol == "validation" else "whole trial",
            "l5s1_moment_peak_nm": 150.0 + rng.normal(0, 5),
            "exo_hip_torque_peak_nm": float(tau.max()),
            "sea_tracking_rmse_nm": 0.3 if exo else None,
            "lift_cycles": cycles,
        },
    }
    if spec.protocol == "baseline":
        summary["payload_kg"] = spec.payload_kg
        summary["box"] = boxes[0]
    else:
        summary["boxes"] = boxes
    if user:
        summary["controller"] = {"name": user, "level": "law", **opts.controller_kwargs}
    if spec.condition == "adaptive":
        summary["perception"] = {
            "decisions": [
                {
                    "box_id": c["box"],
                    "true_class": i,
                    "predicted_class": i if (i + spec.seed) % 4 else (i + 1) % 3,
                    "decided_at_s": c["onset_s"] - 0.5,
                    "lift_onset_s": c["onset_s"],
                    "correct_before_onset": bool((i + spec.seed) % 4),
                }
                for i, c in enumerate(cycles)
            ]
        }
    return {"summary": summary, "timeseries": ts}


def failing_trial(spec, opts):
    if spec.condition == "medium":
        raise DivergenceError("t=3.210 s: tracking lost (joint error 0.68 rad)\nsecond line")
    return fake_trial(spec, opts)


def _run(out, design, backend=None, **kw):
    kw.setdefault("trial_fn", fake_trial)
    kw.setdefault("analyse", False)
    return cp.run_campaign(out, design, backend or InProcessBackend(), progress=False, **kw)


def _results(out) -> pd.DataFrame:
    return pd.read_parquet(Path(out) / "results.parquet")


# ---------------------------------------------------------------------------- the plan


def test_design_counts_and_fractional_conditions():
    full = cp.plan(cp.CampaignDesign("baseline", "full", subjects=2))
    frac = cp.plan(cp.CampaignDesign("baseline", "fractional", subjects=2))
    val = cp.plan(cp.CampaignDesign("validation", subjects=2))
    assert len(full) == 24 and len(frac) == 16 and len(val) == 6
    per = {(t.condition, t.payload_kg) for t in frac if t.subject == 0}
    assert per == {
        ("no_exo", 5.0),
        ("no_exo", 10.0),
        ("no_exo", 15.0),
        ("low", 5.0),
        ("low", 15.0),
        ("strong", 5.0),
        ("strong", 15.0),
        ("medium", 10.0),
    }
    assert {t.condition for t in val} == {"no_exo", "static", "adaptive"}
    assert len({t.trial_id for t in full}) == 24


def test_the_vision_heads_reach_the_trials_and_old_designs_stay_as_they_were():
    """--perception-head / --perception-detector: stored in the design and passed to every
    trial's options; left unset, the design dict is the one written before the choice (a
    campaign started then resumes) and the trials get TrialOptions' defaults."""
    from exolift.experiments.trial.options import TrialOptions

    d = cp.CampaignDesign("validation", subjects=1, perception="vision")
    assert "perception_head" not in d.to_dict() and "perception_detector" not in d.to_dict()
    task = cp.plan(d)[0].to_dict()
    _, opts = runner.task_spec(task, d.to_dict())
    base = TrialOptions()
    assert (opts.perception_head, opts.perception_detector) == (
        base.perception_head,
        base.perception_detector,
    )
    dr = cp.CampaignDesign(
        "validation",
        subjects=1,
        perception="vision",
        perception_head="cnn",
        perception_detector="dr",
        held_out_boxes=True,
    )
    assert cp.CampaignDesign.from_dict(dr.to_dict()) == dr
    spec, opts = runner.task_spec(task, dr.to_dict())
    assert (opts.perception_head, opts.perception_detector) == ("cnn", "dr")
    assert spec.held_out_boxes
    with pytest.raises(cp.CampaignError, match="--perception-detector 'yolo'"):
        cp.CampaignDesign("validation", perception_detector="yolo")


def test_trial_ids_and_seeds_are_deterministic():
    d = cp.CampaignDesign("baseline", "full", subjects=3, seed=7)
    a, b = cp.plan(d), cp.plan(d)
    assert a == b
    assert a[0].trial_id == "baseline-s00-no_exo-5kg"
    assert len({t.seed for t in a}) == len(a)
    # a subject's trials do not depend on the cohort size or the design
    small = {t.trial_id: t.seed for t in cp.plan(cp.CampaignDesign("baseline", subjects=1, seed=7))}
    frac = {
        t.trial_id: t.seed
        for t in cp.plan(cp.CampaignDesign("baseline", "fractional", subjects=1, seed=7))
    }
    big = {t.trial_id: t.seed for t in a}
    assert all(big[k] == v for k, v in small.items())
    assert all(big[k] == v for k, v in frac.items())
    other = {t.trial_id: t.seed for t in cp.plan(cp.CampaignDesign("baseline", subjects=3, seed=8))}
    assert all(other[k] != big[k] for k in big)
    assert cp.trial_seed(7, "baseline", 2, "strong", 15.0) == big["baseline-s02-strong-15kg"]


# ---------------------------------------------------------------------------- results


def test_results_reductions_match_a_hand_calculation(tmp_path):
    out = tmp_path / "c"
    res = _run(out, cp.CampaignDesign("baseline", "full", subjects=2))
    assert res.ok and res.done == 24
    cp.build_results(out)
    df = _results(out)
    assert len(df) == 24 * 8
    assert list(df.columns[:12]) == [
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

    def summ(tid):
        return json.loads((out / "trials" / tid / "summary.json").read_text())["metrics"]["emg"]

    for tid, m, kg in [
        ("baseline-s01-strong-15kg", "esl_l", 15),
        ("baseline-s00-low-5kg", "rf_r", 5),
    ]:
        x, ref = summ(tid)[m], summ(f"baseline-s{tid[10:12]}-no_exo-{kg}kg")[m]
        row = df[(df.trial_id == tid) & (df.muscle == m)].iloc[0]
        assert row["mean"] == pytest.approx(x["mean"])
        assert row.reduction_mean_pct == pytest.approx(100 * (1 - x["mean"] / ref["mean"]))
        assert row.reduction_peak_pct == pytest.approx(100 * (1 - x["peak"] / ref["peak"]))
    assert (df[df.condition == "no_exo"].reduction_mean_pct == 0).all()
    assert df[df.condition == "strong"].assistance.eq(1.0).all()
    assert df.muscle_group.isin(["back", "leg"]).all()
    # interaction estimates: zero without the exoskeleton, torque / lever with it
    ne = df[df.condition == "no_exo"]
    assert (ne.cuff_force_peak_n == 0).all()
    st = df[df.trial_id == "baseline-s00-strong-5kg"].iloc[0]
    assert st.cuff_force_peak_n == pytest.approx(
        st.exo_hip_torque_peak_nm / (cp.CUFF_LEVER_PER_HEIGHT * _height(out, "s00")), rel=0.02
    )


def _height(out, sid):
    s = json.loads((out / "trials" / f"baseline-{sid}-no_exo-5kg" / "summary.json").read_text())
    return s["subject"]["height_m"]


def test_validation_rows_per_box_and_decisions(tmp_path):
    out = tmp_path / "v"
    assert _run(out, cp.CampaignDesign("validation", subjects=2)).ok
    cp.build_results(out)
    df = _results(out)
    assert len(df) == 2 * 3 * 3 * 8
    tid = "validation-s00-static"
    folder = out / "trials" / tid
    ts = pd.read_parquet(folder / "timeseries.parquet")
    w = (ts.time_s >= 2.0) & (ts.time_s < 4.0)  # box b1 (10 kg)
    row = df[(df.trial_id == tid) & (df.muscle == "esi_r") & (df.payload_kg == 10.0)].iloc[0]
    assert row["mean"] == pytest.approx(ts.loc[w, "emg_esi_r"].mean())
    assert row["peak"] == pytest.approx(ts.loc[w, "emg_esi_r"].max())
    ref = pd.read_parquet(out / "trials" / "validation-s00-no_exo" / "timeseries.parquet")
    assert row.reduction_mean_pct == pytest.approx(
        100 * (1 - row["mean"] / ref.loc[w, "emg_esi_r"].mean())
    )
    dec = pd.read_parquet(out / "decisions.parquet")
    assert len(dec) == 2 * 3 and set(dec.true_class) == {"light", "medium", "heavy"}


# ---------------------------------------------------------------------------- resume


def test_resume_skips_done_and_redoes_unfinished(tmp_path):
    d = cp.CampaignDesign("baseline", "fractional", subjects=2, seed=3)
    ref_out, out = tmp_path / "ref", tmp_path / "run"
    _run(ref_out, d)
    cp.build_results(ref_out)
    # interrupted after 5 trials
    part = _run(out, d, stop_after=5)
    assert part.done == 5
    state = json.loads((out / "campaign.json").read_text())
    assert state["counts"] == {"pending": 11, "running": 0, "done": 5, "failed": 0}
    done = [k for k, v in state["trials"].items() if v["status"] == "done"]
    # a crash mid-write: one finished trial lost its summary, a temp folder lies beside
    (out / "trials" / done[0] / "summary.json").unlink()
    (out / "trials" / f".{done[1]}.tmp-abc").mkdir()
    (out / "trials" / f".{done[1]}.tmp-abc" / "summary.json").write_text("{")
    calls = []

    def counting(spec, opts):
        calls.append((spec.condition, spec.payload_kg, spec.subject.id))
        return fake_trial(spec, opts)

    res = _run(out, d, resume=True, trial_fn=counting)
    assert res.skipped == 4 and res.done == 12 and len(calls) == 12
    assert not any(p.name.startswith(".") for p in (out / "trials").iterdir())
    state = json.loads((out / "campaign.json").read_text())
    assert state["counts"]["done"] == 16 and [h["action"] for h in state["history"]] == [
        "start",
        "resume",
    ]
    cp.build_results(out)
    pd.testing.assert_frame_equal(_results(out), _results(ref_out))
    # a second resume runs nothing
    calls.clear()
    assert _run(out, d, resume=True, trial_fn=counting).skipped == 16 and not calls


def test_resume_refuses_another_design_and_start_refuses_existing(tmp_path):
    out = tmp_path / "c"
    _run(out, cp.CampaignDesign("baseline", "fractional", subjects=1))
    with pytest.raises(cp.CampaignError, match="different design .*design = 'fractional'"):
        _run(out, cp.CampaignDesign("baseline", "full", subjects=1), resume=True)
    with pytest.raises(cp.CampaignError, match="pass --resume"):
        _run(out, cp.CampaignDesign("baseline", "fractional", subjects=1))


def test_failed_trial_is_recorded_and_does_not_stop(tmp_path):
    out = tmp_path / "c"
    res = _run(out, cp.CampaignDesign("baseline", "full", subjects=1), trial_fn=failing_trial)
    assert res.failed == 3 and res.done == 9 and not res.ok
    st = json.loads((out / "campaign.json").read_text())["trials"]
    err = st["baseline-s00-medium-10kg"]["error"]
    assert st["baseline-s00-medium-10kg"]["status"] == "failed"
    assert err.startswith("DivergenceError: t=3.210 s") and "\n" not in err
    assert not (out / "trials" / "baseline-s00-medium-10kg").exists()
    cp.build_results(out)
    assert "medium" not in set(_results(out).condition)


# ---------------------------------------------------------------------------- backends


def test_local_spawn_backend_matches_in_process(tmp_path):
    d = cp.CampaignDesign("baseline", "fractional", subjects=1, seed=5)
    _run(tmp_path / "a", d)
    with LocalBackend(2) as be:
        res = _run(tmp_path / "b", d, backend=be)
    assert res.ok and res.done == 8
    # and the ship-files path (what Ray workers use) writes the same folders
    _run(tmp_path / "c", d, backend=InProcessBackend(2, ships_files=True))
    for name in ("a", "b", "c"):
        cp.build_results(tmp_path / name)
    pd.testing.assert_frame_equal(_results(tmp_path / "a"), _results(tmp_path / "b"))
    pd.testing.assert_frame_equal(_results(tmp_path / "a"), _results(tmp_path / "c"))
    s_a = (tmp_path / "a" / "trials" / "baseline-s00-low-5kg" / "summary.json").read_bytes()
    s_c = (tmp_path / "c" / "trials" / "baseline-s00-low-5kg" / "summary.json").read_bytes()
    assert s_a == s_c


class _FakeRef:
    def __init__(self, fut):
        self._fut = fut

    def future(self):
        return self._fut


def _fake_ray_module(calls):
    """A stand-in for ``ray``: remote functions run at once, in this process."""
    import concurrent.futures as cf

    mod = types.ModuleType("ray")
    st = {"init": False}

    def init(**kw):
        calls.append(("init", kw))
        st["init"] = True

    def remote(**opts):
        def deco(fn):
            class R:
                def remote(self, *args):
                    calls.append(("remote", opts))
                    f = cf.Future()
                    f.set_result(fn(*args))
                    return _FakeRef(f)

            return R()

        return deco

    mod.init = init
    mod.is_initialized = lambda: st["init"]
    mod.cluster_resources = lambda: {"CPU": 3.0}
    mod.remote = remote
    mod.shutdown = lambda: st.update(init=False)
    return mod


def test_ray_backend_through_the_cli_with_a_fake_ray(tmp_path, monkeypatch, capsys):
    calls = []
    monkeypatch.setitem(sys.modules, "ray", _fake_ray_module(calls))
    monkeypatch.setattr(runner, "default_trial_fn", fake_trial)
    monkeypatch.setenv("RAY_ADDRESS", "ray://head:10001")
    args = ["baseline", "--subjects", "1", "--design", "fractional", "--no-report"]
    assert main(["campaign", *args, "--backend", "ray", "--out", str(tmp_path / "r")]) == 0
    init = [c for c in calls if c[0] == "init"][0][1]
    assert init["address"] == "ray://head:10001"
    assert sum(c[0] == "remote" for c in calls) == 8
    assert all(c[1]["num_cpus"] == 1 for c in calls if c[0] == "remote")
    monkeypatch.setattr(
        "exolift.experiments.campaign.backends.make_backend", lambda *a, **k: InProcessBackend(1)
    )
    assert main(["campaign", *args, "--out", str(tmp_path / "l")]) == 0
    pd.testing.assert_frame_equal(_results(tmp_path / "r"), _results(tmp_path / "l"))
    hist = json.loads((tmp_path / "r" / "campaign.json").read_text())["history"][0]
    assert hist["backend"] == "ray" and hist["workers"] == 3


def test_ray_missing_is_a_one_line_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)
    rc = main(["campaign", "baseline", "--backend", "ray", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "pip install exolift[ray]" in err


# ---------------------------------------------------------------------------- the CLI


@pytest.mark.parametrize(
    "argv, match",
    [
        (["campaign", "baseline", "--subjects", "0"], "--subjects must be at least 1"),
        (["campaign", "baseline", "--workers", "0"], "--workers must be at least 1"),
        (["campaign", "validation", "--design", "fractional"], "baseline protocol only"),
        (["campaign", "baseline", "--duration-s", "3", "--cycles", "2"], "longer than the 3 s"),
        (["campaign", "baseline", "--cycles", "0"], "--cycles must be at least 1"),
    ],
)
def test_bad_input_is_a_one_line_error(tmp_path, capsys, argv, match):
    rc = main([*argv, "--out", str(tmp_path / "c")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("exolift: error: ") and "\n" not in err
    assert match in err
    assert not (tmp_path / "c" / "campaign.json").exists()


def test_report_errors_and_cli_exit_status_on_failures(tmp_path, monkeypatch, capsys):
    rc = main(["report", str(tmp_path / "nope")])
    assert rc == 2 and "not a folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    rc = main(["report", str(tmp_path / "empty")])
    assert rc == 2 and "no finished trials" in capsys.readouterr().err
    monkeypatch.setattr(runner, "default_trial_fn", failing_trial)
    monkeypatch.setattr(
        "exolift.experiments.campaign.backends.make_backend", lambda *a, **k: InProcessBackend(1)
    )
    out = tmp_path / "c"
    rc = main(["campaign", "baseline", "--subjects", "1", "--no-report", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and "3 trial(s) failed" in err and "failed baseline-s00-medium-5kg" in err
    assert (out / "results.parquet").exists()


def test_fake_campaign_end_to_end_with_analysis_and_report(tmp_path, monkeypatch, capsys):
    """Orchestration + the analysis: the folder ends with every file the contract names."""
    monkeypatch.setattr(runner, "default_trial_fn", fake_trial)
    monkeypatch.setattr(
        "exolift.experiments.campaign.backends.make_backend", lambda *a, **k: InProcessBackend(1)
    )
    out = tmp_path / "b"
    assert main(["campaign", "baseline", "--subjects", "2", "--out", str(out)]) == 0
    for f in ("campaign.json", "results.parquet", "report.md", "optimization.json"):
        assert (out / f).exists(), f
    assert any((out / "figures").glob("*.png"))
    opt = json.loads((out / "optimization.json").read_text())
    assert "exponential_fit" in opt
    (out / "results.parquet").unlink()
    shutil.rmtree(out / "figures")
    assert main(["report", str(out)]) == 0
    assert (out / "results.parquet").exists() and any((out / "figures").glob("*.png"))


def test_fake_validation_campaign_compares_a_user_controller(tmp_path, monkeypatch):
    """A controller condition beside static and adaptive: in the results, the mixed model (its
    own coefficient), the post-hoc tests against both policies, the figures and the report."""
    monkeypatch.setattr(runner, "default_trial_fn", fake_trial)
    monkeypatch.setattr(
        "exolift.experiments.campaign.backends.make_backend", lambda *a, **k: InProcessBackend(1)
    )
    out = tmp_path / "v"
    name = "examples.laws:GravityCompensation"
    argv = ["campaign", "validation", "--subjects", "3", "--controller", name, "--out", str(out)]
    assert main(argv) == 0
    res = _results(out)
    assert set(res["condition"]) == {"no_exo", "static", "adaptive", name}
    st = json.loads((out / "stats.json").read_text())
    terms = st["lmm_emg"]["fixed_effects"]
    assert any(name in t for t in terms), list(terms)
    # the planted effect: the controller sits between static (a = -1) and adaptive (a = 0.5)
    vs = st["posthoc_controllers"][name]
    for against, sign in (("vs_static", 1.0), ("vs_adaptive", -1.0)):
        diffs = [r["mean_diff"] for r in vs[against] if r["muscle"].startswith("es")]
        assert len(diffs) == 4 * 3 and sign * np.mean(diffs) > 1.0, (against, diffs)
    report = (out / "report.md").read_text()
    assert "## User controllers" in report and f"`{name}`" in report
    assert name in report.split("## EMG reduction")[1]


# ---------------------------------------------------------------------------- real trials


def test_real_short_trial_through_a_worker(tmp_path):
    """The real trial function runs in execute_trial and its folder makes results rows."""
    d = cp.CampaignDesign("baseline", "fractional", subjects=1, **TINY)
    task = next(t for t in cp.plan(d) if t.condition == "strong")
    res = cp.execute_trial(task.to_dict(), d.to_dict(), str(tmp_path / "trials"))
    assert res["status"] == "done", res["error"]
    folder = tmp_path / "trials" / task.trial_id
    s = json.loads((folder / "summary.json").read_text())
    assert s["seed"] == task.seed and s["motion"]["cycles"] == 1
    assert s["subject"]["id"] == "s00"
    rows = cp.trial_rows(task.trial_id, s, pd.read_parquet(folder / "timeseries.parquet"), "s00")
    assert len(rows) == 8 and rows[0]["assistance"] == 1.0
    assert rows[0]["cuff_force_peak_n"] > 0 and rows[0]["n_cycles"] == 1


@pytest.mark.slow
def test_real_tiny_campaign_killed_and_resumed_equals_uninterrupted(tmp_path):
    d = cp.CampaignDesign("baseline", "fractional", subjects=1, **TINY)
    with LocalBackend(2) as be:
        full = cp.run_campaign(tmp_path / "a", d, be, progress=False)
    # a trial the simulation cannot finish is a recorded failure, the same in both runs
    assert full.done >= 5 and full.analysis_error is None, (full.failures, full.analysis_error)
    with LocalBackend(2) as be:
        cp.run_campaign(tmp_path / "b", d, be, progress=False, stop_after=3)
    with LocalBackend(2) as be:
        res = cp.run_campaign(tmp_path / "b", d, be, progress=False, resume=True)
    assert res.failures == full.failures
    assert res.skipped + res.done + res.failed == 8 and res.skipped >= 3 - len(full.failures)
    pd.testing.assert_frame_equal(_results(tmp_path / "a"), _results(tmp_path / "b"))
    for f in ("report.md", "optimization.json"):
        assert (tmp_path / "a" / f).exists()


@pytest.mark.slow
def test_real_ray_matches_local(tmp_path):
    pytest.importorskip("ray")
    from exolift.experiments.campaign.backends import RayBackend

    d = cp.CampaignDesign("baseline", "fractional", subjects=1, **TINY)
    with LocalBackend(2) as be:
        cp.run_campaign(tmp_path / "l", d, be, progress=False, analyse=False)
    with RayBackend(2) as be:
        cp.run_campaign(tmp_path / "r", d, be, progress=False, analyse=False)
    cp.build_results(tmp_path / "l")
    cp.build_results(tmp_path / "r")
    pd.testing.assert_frame_equal(_results(tmp_path / "l"), _results(tmp_path / "r"))


def test_workers_auto_is_the_cpus_this_process_may_use(capsys):
    import os

    from exolift.experiments.cli.main import build_parser

    args = build_parser().parse_args(["campaign", "baseline", "--workers", "auto", "--out", "x"])
    assert args.workers == len(os.sched_getaffinity(0))
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["campaign", "baseline", "--workers", "two", "--out", "x"])
    assert exc.value.code == 2
    assert "--workers must be a whole number or auto, got 'two'" in capsys.readouterr().err


def _simulate_schedule(tasks, workers, pick):
    """Run ``tasks`` (equal durations) on ``workers`` slots with the ``pick(queue, last,
    running)`` rule; returns each slot's subjects in the order it ran them."""
    queue = runner.run_order(tasks)
    last: list = [None] * workers
    ran: list[list[int]] = [[] for _ in range(workers)]
    while queue:  # one round: every slot takes one trial, all finish together
        running: set[int] = set()
        for slot in range(workers):
            if not queue:
                break
            t = queue.pop(pick(queue, last[slot], running))
            running.add(t.subject)
            last[slot] = t.subject
            ran[slot].append(t.subject)
    return ran


def test_scheduler_keeps_a_subject_on_one_worker_and_runs_exo_trials_first():
    d = cp.CampaignDesign(protocol="baseline", subjects=5, seed=3)
    tasks = cp.plan(d)
    order = runner.run_order(tasks)
    assert sorted(t.trial_id for t in order) == sorted(t.trial_id for t in tasks)
    for s in range(d.subjects):  # within a subject: every exo trial before no_exo
        conds = [t.condition for t in order if t.subject == s]
        assert "no_exo" in conds
        assert conds.index("no_exo") == len(conds) - conds[::-1].count("no_exo")
    workers = 2
    ran = _simulate_schedule(tasks, workers, runner.pick_task)
    assert sum(len(r) for r in ran) == len(tasks)
    # calibrations paid = distinct (worker, subject) pairs: a subject is split over two
    # workers only at the end of the campaign, at most workers - 1 times
    pairs = sum(len(set(r)) for r in ran)
    assert d.subjects <= pairs <= d.subjects + workers - 1
    assert max(len(r) for r in ran) - min(len(r) for r in ran) <= 1  # balanced
    # first-in first-out over the plan (the old queue) splits every subject over both workers
    fifo = _simulate_schedule(tasks, workers, lambda q, last, running: 0)
    assert sum(len(set(r)) for r in fifo) == workers * d.subjects


def _worker_threads():
    import os

    import torch

    return os.environ.get("OMP_NUM_THREADS"), torch.get_num_threads(), os.getpid()


def test_local_workers_run_one_thread_each_and_honour_their_slot():
    with LocalBackend(2) as be:
        a = be.submit(_worker_threads, slot=0).result(timeout=120)
        b = be.submit(_worker_threads, slot=1).result(timeout=120)
        a2 = be.submit(_worker_threads, slot=0).result(timeout=120)
    assert a[:2] == ("1", 1) and b[:2] == ("1", 1)
    assert a[2] == a2[2] != b[2]  # slot 0 is one process, slot 1 another


def test_campaign_benchmark_gives_each_run_its_own_empty_cache(tmp_path, monkeypatch):
    """Both runs of a pair start cold: a cache the first run filled would make the second
    faster for a reason that is not its workers."""
    import os

    from exolift.benchmarks.common import own_cache
    from exolift.cache import CACHE_ENV

    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "user"))
    seen = []
    for name in ("a", "b"):
        with own_cache(tmp_path / "runs" / name) as folder:
            assert os.environ[CACHE_ENV] == str(folder) and not any(folder.iterdir())
            (folder / "entry").write_text("filled by the run")
            seen.append(folder)
    assert seen[0] != seen[1]
    assert os.environ[CACHE_ENV] == str(tmp_path / "user")  # put back
    monkeypatch.delenv(CACHE_ENV)
    with own_cache(tmp_path / "runs" / "c"):
        pass
    assert CACHE_ENV not in os.environ
    with pytest.raises(FileExistsError):  # never a folder that holds something already
        with own_cache(seen[0]):
            pass


@pytest.mark.slow  # four fake campaigns with their analyses: ~75 s
def test_campaign_benchmark_runs_both_campaigns_whole_on_1_and_n_workers():
    from exolift.benchmarks import bench_campaign

    r = bench_campaign.run(subjects=2, workers=2, backend_cls=InProcessBackend, trial_fn=fake_trial)
    n_base = len(cp.plan(cp.CampaignDesign(protocol="baseline", subjects=2)))
    n_val = len(cp.plan(cp.CampaignDesign(protocol="validation", subjects=2)))
    assert r["baseline"]["w1"]["trials"] == r["baseline"]["w2"]["trials"] == n_base
    assert r["validation"]["w2"]["trials"] == n_val and r["validation"]["perception"] == "vision"
    for c in (r["baseline"], r["validation"]):
        assert c["w1"]["failed"] == 0 and c["w1"]["analysis_error"] is None
        assert c["speedup"] == pytest.approx(c["w1"]["wall_s"] / c["w2"]["wall_s"])
