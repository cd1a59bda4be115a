"""``exolift regress``: the tolerance logic on hand-made values, the reference file, and the
command on the reduced (``--quick``) trial set: it passes on the unchanged controller and
fails, naming the metrics, when a gain of the law is changed by 10 %."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from exolift.experiments import regress as rg
from exolift.experiments.cli.main import main

# -- tolerances and comparison on hand-made values ---------------------------------------------


def _rows(ref: dict, now: dict, rules=rg.DEFAULT_TOLERANCES):
    return {(r.trial, r.key): r for r in rg.compare(ref, now, rules)}


def test_a_moment_just_inside_passes_and_just_outside_regresses():
    # bound = abs + rel * |ref| = 1e-9 + 1e-4 * 200 Nm = 0.020000001 Nm
    key = "metrics.l5s1_moment_peak_nm"
    bound = 1e-9 + rg.REL * 200.0
    ref = {"t": {key: 200.0}}
    inside = _rows(ref, {"t": {key: 200.0 + 0.999 * bound}})[("t", key)]
    outside = _rows(ref, {"t": {key: 200.0 - 1.001 * bound}})[("t", key)]
    assert inside.status == rg.OK and not inside.bad
    assert outside.status == rg.MOVED and outside.bad
    assert outside.bound == pytest.approx(bound, rel=1e-12)
    assert outside.delta == pytest.approx(-1.001 * bound, rel=1e-9)
    assert outside.ratio == pytest.approx(1.001, rel=1e-6)


def test_a_series_statistic_is_scaled_by_the_series_peak():
    # the mean of a trace from -10 to 60 Nm: rel applies to 60 Nm, not to the 0.5 Nm mean
    ref = {"t": {"ts.tau_cmd_nm.mean": 0.5, "ts.tau_cmd_nm.min": -10.0, "ts.tau_cmd_nm.max": 60.0}}
    bound = 1e-9 + rg.REL * 60.0
    now_in = {"t": {**ref["t"], "ts.tau_cmd_nm.mean": 0.5 + 0.99 * bound}}
    now_out = {"t": {**ref["t"], "ts.tau_cmd_nm.mean": 0.5 + 1.01 * bound}}
    assert _rows(ref, now_in)[("t", "ts.tau_cmd_nm.mean")].status == rg.OK
    row = _rows(ref, now_out)[("t", "ts.tau_cmd_nm.mean")]
    assert row.status == rg.MOVED
    assert row.bound == pytest.approx(bound, rel=1e-12)
    # the min itself: |ref| = 10 < 60, so it shares the series' scale
    assert rg.scale_for("ts.tau_cmd_nm.min", -10.0, ref["t"]) == 60.0


def test_reserves_share_the_largest_reserve_as_their_scale():
    vals = {"metrics.reserves_rms_nm.a": 6.0, "metrics.reserves_rms_nm.b": 0.004}
    assert rg.scale_for("metrics.reserves_rms_nm.b", 0.004, vals) == 6.0
    assert rg.scale_for("metrics.l5s1_moment_peak_nm", 3.0, vals) == 3.0


def test_event_times_get_two_ticks_of_the_1khz_loop():
    key = "faults.first.latency_s"
    ref = {"t": {key: 0.25}}
    assert _rows(ref, {"t": {key: 0.2519}})[("t", key)].status == rg.OK
    assert _rows(ref, {"t": {key: 0.2521}})[("t", key)].status == rg.MOVED


def test_exact_values_counts_strings_booleans_and_none():
    ref = {
        "t": {
            "faults.detections": 1,
            "faults.first.monitor": "imu_bias",
            "faults.detected": True,
            "perception.decisions[0].predicted_class": 1,
            "faults.first.time_s": None,
        }
    }
    same = _rows(ref, {"t": dict(ref["t"])})
    assert all(r.status == rg.OK for r in same.values())
    changed = {
        "faults.detections": 2,
        "faults.first.monitor": "encoder_consistency",
        "faults.detected": False,
        "perception.decisions[0].predicted_class": 2,
        "faults.first.time_s": 3.0,
    }
    for key, value in changed.items():
        row = _rows(ref, {"t": {**ref["t"], key: value}})[("t", key)]
        assert row.status == rg.MOVED, key
        assert math.isinf(row.ratio), key
    # a boolean is not the number 1
    row = _rows({"t": {"x": True}}, {"t": {"x": 1}})[("t", "x")]
    assert row.status == rg.MOVED


def test_missing_values_and_trials_regress_new_ones_do_not():
    ref = {"a": {"x": 1.0, "y": 2.0}, "b": {"x": 1.0}}
    rows = rg.compare(ref, {"a": {"x": 1.0, "z": 3.0}}, failures={})
    by = {(r.trial, r.key): r for r in rows}
    assert by[("a", "y")].status == rg.MISSING and by[("a", "y")].bad
    assert by[("a", "z")].status == rg.NEW and not by[("a", "z")].bad
    assert by[("b", "(trial)")].status == rg.MISSING
    rows = rg.compare(ref, {"a": ref["a"]}, failures={"b": "DivergenceError: boom"})
    failed = [r for r in rows if r.trial == "b"]
    assert [r.status for r in failed] == [rg.FAILED]


def test_reference_tolerances_come_first_and_are_checked():
    rules = rg.parse_tolerances({"ts.*": {"rel": 1e-2}, "t/metrics.x": "exact"}, "ref.json")
    assert rg.tolerance("t", "ts.tau_cmd_nm.max", rules + rg.DEFAULT_TOLERANCES).rel == 1e-2
    assert rg.tolerance("t", "metrics.x", rules + rg.DEFAULT_TOLERANCES).exact
    assert not rg.tolerance("u", "metrics.x", rules + rg.DEFAULT_TOLERANCES).exact
    for bad in ({"ts.*": {"rel": -1.0}}, {"ts.*": {"relative": 1e-3}}, {"ts.*": 1e-3}, [1]):
        with pytest.raises(rg.RegressInputError):
            rg.parse_tolerances(bad, "ref.json")


def test_table_lists_regressions_worst_first_and_everything_with_verbose():
    ref = {"t": {"metrics.a_nm": 100.0, "metrics.b_nm": 100.0, "metrics.c_nm": 100.0}}
    now = {"t": {"metrics.a_nm": 100.05, "metrics.b_nm": 101.0, "metrics.c_nm": 100.0}}
    rows = rg.compare(ref, now)
    text = rg.format_table(rows)
    lines = text.splitlines()
    assert lines[0].split() == ["metric", "reference", "now", "delta", "tolerance", "status"]
    assert "t/metrics.b_nm" in lines[2] and "t/metrics.a_nm" in lines[3]  # 100x before 5x
    assert "metrics.c_nm" not in text
    assert "REGRESSED" in lines[2]
    assert "t/metrics.c_nm" in rg.format_table(rows, verbose=True)


# -- what is extracted from a trial -----------------------------------------------------------


def test_series_stats_closed_forms():
    s = rg.series_stats(np.array([0.0, 1.0, np.nan, 2.0, 3.0, 4.0]))
    assert s["mean"] == 2.0 and s["min"] == 0.0 and s["max"] == 4.0
    assert s["rms"] == pytest.approx(math.sqrt((0 + 1 + 4 + 9 + 16) / 5), rel=1e-15)
    assert s["p50"] == 2.0 and s["p25"] == 1.0 and s["p75"] == 3.0
    assert s["mad_step"] == 1.0  # |steps| of the finite samples 0, 1, 2, 3, 4
    assert set(rg.series_stats(np.array([np.nan])).values()) == {None}


def test_fault_values_count_detections_from_the_faults_start():
    from exolift.controllers.faults import FaultSpec

    records = [
        {"kind": "detection", "time_s": 1.0, "monitor": "imu_bias", "reaction": "ramp_down"},
        {"kind": "detection", "time_s": 3.25, "monitor": "m2", "reaction": "r2", "latency_s": 0.25},
        {"kind": "detection", "time_s": 3.5, "monitor": "m3", "reaction": "r3", "latency_s": 0.5},
        {"kind": "limit", "cause": "torque_rate_limit", "ticks": 10, "episodes": 2},
        {"kind": "limit", "cause": "torque_rate_limit", "ticks": 5, "episodes": 1},
        {"kind": "fallback", "time_s": 3.25},
    ]
    v = rg.fault_values(records, FaultSpec("sea_encoder", "stuck", 3.0, 2.0))
    assert v["faults.detections"] == 2 and v["faults.detected"] is True
    assert v["faults.first.monitor"] == "m2" and v["faults.first.latency_s"] == 0.25
    assert v["faults.limit.torque_rate_limit.ticks"] == 15
    assert v["faults.limit.torque_rate_limit.episodes"] == 3
    nominal = rg.fault_values(records)
    assert nominal["faults.detections"] == 3 and nominal["faults.first.monitor"] == "imu_bias"


def test_every_scalar_of_the_summary_metrics_is_kept():
    run = {
        "summary": {
            "metrics": {
                "emg": {"esl_l": {"mean": 0.3, "peak": 0.9}},
                "l5s1_moment_peak_nm": 200.0,
                "sea_tracking_rmse_nm": None,
                "emg_window": "whole trial",
                "lift_cycles": [{"box": "b0", "onset_s": 2.7}],
            },
            "faults": [],
        },
        "timeseries": {"tau_cmd_nm": np.array([1.0, 3.0])},
    }
    v = rg.trial_values(run)
    assert v["metrics.emg.esl_l.mean"] == 0.3 and v["metrics.emg.esl_l.peak"] == 0.9
    assert v["metrics.l5s1_moment_peak_nm"] == 200.0
    assert v["metrics.sea_tracking_rmse_nm"] is None
    assert v["metrics.emg_window"] == "whole trial"
    assert v["metrics.lift_cycles[0].onset_s"] == 2.7
    assert v["ts.tau_cmd_nm.mean"] == 2.0 and v["ts.tau_cmd_nm.max"] == 3.0
    assert "ts.l5s1_moment_nm.mean" not in v  # a column the trial lacks


def test_default_set_is_the_documented_one_and_seeded_like_a_campaign():
    from exolift.experiments.campaign.design import trial_seed

    trials = rg.default_trials()
    names = [t.name for t in trials]
    assert len(names) == len(set(names)) == 13
    base = [t for t in trials if t.protocol == "baseline" and t.fault is None]
    assert {(t.subject, t.payload_kg) for t in base if t.condition == "strong"} == {
        (s, kg) for s in (0, 1) for kg in (5.0, 10.0, 15.0)
    }
    for t in base:
        assert t.seed == trial_seed(0, "baseline", t.subject, t.condition, t.payload_kg)
    assert {t.fault for t in trials if t.fault} == {
        ("sea_encoder", "sign_flip"),
        ("imu_gyro", "stuck"),
        ("perception_link", "disconnect"),
    }
    val = [t for t in trials if t.protocol == "validation"]
    assert {(t.condition, t.perception) for t in val} == {("adaptive", "oracle"), ("static", None)}
    for t in trials:
        assert rg.RegressTrial.from_dict(json.loads(json.dumps(t.as_dict()))) == t


def test_cli_defaults_match_the_module():
    from exolift.experiments.cli import regress as cli

    assert cli.DEFAULT_REFERENCE == rg.DEFAULT_REFERENCE
    assert cli.DEFAULT_WORKERS == rg.DEFAULT_WORKERS


# -- the measured noise floor ------------------------------------------------------------------


def test_noise_floor_pools_the_largest_relative_move_per_key_over_trials_and_runs():
    nominal = {
        "a": {"metrics.x": 2.0, "metrics.y": 2.0, "faults.detections": 3, "c": "heavy"},
        "b": {"metrics.x": 10.0, "metrics.z": 0.0, "metrics.y": 2.0},
    }
    runs = [
        {"a": {**nominal["a"], "metrics.x": 2.5}, "b": {**nominal["b"], "metrics.x": 10.5}},
        {
            "a": {**nominal["a"], "faults.detections": 4, "c": "medium"},
            "b": {**nominal["b"], "metrics.z": 1e-3},
        },
    ]
    noise = rg.noise_floor(nominal, runs)
    # x: 0.5 / 2 in trial a beats 0.5 / 10 in b; y never moved; z has no scale (|ref| = 0)
    assert noise["relative"] == {"metrics.x": 0.25}
    assert noise["absolute"] == {"metrics.z": 1e-3}
    # values held exactly that a nudge changed are named, not loosened
    assert noise["unstable"] == ["a/c", "a/faults.detections"]


def test_a_value_within_its_noise_floor_passes_and_beyond_it_regresses():
    key = "ts.motor_current_a.max"
    ref = {"t": {key: 10.0}}
    rule = 1e-9 + rg.REL * 10.0  # 1e-3 A
    noise = {"relative": {key: 0.005}, "absolute": {}}  # nudges moved it by 0.5 % of 10 A
    floor = rg.NOISE_FACTOR * 0.005 * 10.0
    inside = rg.compare(ref, {"t": {key: 10.0 + 0.99 * floor}}, noise=noise)
    outside = rg.compare(ref, {"t": {key: 10.0 - 1.01 * floor}}, noise=noise)
    assert inside[0].status == rg.OK and "noise" in inside[0].tol
    assert outside[0].status == rg.MOVED and outside[0].bound == pytest.approx(floor)
    # without the floor the same move is far beyond the rule; a floor below the rule is no
    # loosening; an exact value stays exact whatever its noise
    assert rg.compare(ref, {"t": {key: 10.0 + 0.99 * floor}})[0].status == rg.MOVED
    low = {"relative": {key: rg.REL / 100}, "absolute": {}}
    small = rg.compare(ref, {"t": {key: 10.0 + 2 * rule}}, noise=low)
    assert small[0].status == rg.MOVED and small[0].bound == pytest.approx(rule)
    exact = {"t": {"faults.detections": 2}}
    loud = {"relative": {"faults.detections": 10.0}, "absolute": {}}
    assert rg.compare(exact, {"t": {"faults.detections": 3}}, noise=loud)[0].status == rg.MOVED


def test_the_nudge_raises_the_pelvis_once_at_the_first_step():
    from types import SimpleNamespace

    qpos = np.zeros(10)
    trial = SimpleNamespace(
        k=0, data=SimpleNamespace(qpos=qpos), scene=SimpleNamespace(root_qadr=3)
    )
    nudge = rg.Nudge(1e-12)
    nudge.before_step(trial)
    nudge.before_step(trial)  # the same step again (a hook called twice): no second nudge
    trial.k = 1
    nudge.before_step(trial)
    assert qpos[5] == 1e-12 and np.count_nonzero(qpos) == 1


# -- the reference file -----------------------------------------------------------------------


def _tiny_reference(trials=None) -> dict:
    trials = trials or rg.quick_trials()
    res = rg.SetResult(values={t.name: {"metrics.x": 1.0} for t in trials})
    rec = {"spec": "paper", "kwargs": {}, "law": {}, "ablations": [], "config": None}
    return rg.make_reference("quick", trials, res, rec, reason="test")


def test_reference_round_trip_and_identifying_key(tmp_path):
    path = tmp_path / "ref.json"
    rg.write_reference(path, _tiny_reference())
    raw = json.loads(path.read_text())
    assert raw["written_by"] == rg.WRITER and raw["schema_version"] == rg.SCHEMA_VERSION
    for key in ("exolift_version", "created", "reason", "trial_set", "controller", "values"):
        assert key in raw, key
    ref = rg.read_reference(path)
    assert ref["trial_set"]["trials"] == list(rg.quick_trials())
    rg.write_reference(path, {**_tiny_reference(), "reason": "again"})  # ours: replaced
    assert json.loads(path.read_text())["reason"] == "again"


def test_a_file_exolift_did_not_write_is_never_replaced(tmp_path):
    from exolift.io import OutputError

    path = tmp_path / "regress.json"
    path.write_text('{"mine": 1}\n')
    with pytest.raises(OutputError, match="not written by exolift regress"):
        rg.write_reference(path, _tiny_reference())
    assert path.read_text() == '{"mine": 1}\n'
    with pytest.raises(rg.RegressError, match="not written by exolift regress"):
        rg.read_reference(path)
    path.write_text("not json")
    with pytest.raises(rg.RegressError, match="not readable JSON"):
        rg.read_reference(path)


# -- the command on the quick set -------------------------------------------------------------


def _regress(capsys, *args) -> tuple[int, str, str]:
    rc = main(["regress", "--quick", "--workers", "1", *map(str, args)])
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture(scope="module")
def quick_reference(tmp_path_factory):
    path = tmp_path_factory.mktemp("regress") / "regress.json"
    rc = main(
        ["regress", "--quick", "--workers", "1", "--update", "--reason", "test"]
        + ["--reference", str(path)]
    )
    assert rc == 0
    return path


def test_unchanged_controller_passes(quick_reference, capsys, monkeypatch):
    monkeypatch.setenv("EXOLIFT_PROGRESS", "0")
    rc, out, _ = _regress(capsys, "--reference", quick_reference)
    assert rc == 0, out
    assert "regress: ok:" in out and "REGRESSED" not in out
    assert json.loads(quick_reference.read_text())["reason"] == "test"


def test_the_reference_holds_a_noise_floor_that_sees_the_loops_amplification(quick_reference):
    """The nudged runs move values: nudges of 1e-12 m, yet the motor current's extremes move
    by a percent (the loop amplifies them, through its discrete parts), while the law's own
    command stays within its 1e-4 rule."""
    ref = rg.read_reference(quick_reference)
    noise = ref["_noise"]
    assert noise["nudges_m"] == list(rg.NUDGES_M) and noise["factor"] == rg.NOISE_FACTOR
    (values,) = ref["values"].values()
    assert set(noise["relative"]) <= set(values) and noise["relative"]
    assert noise["relative"]["ts.motor_current_a.max"] > 1e6 * max(map(abs, rg.NUDGES_M))
    assert noise["relative"].get("ts.tau_cmd_nm.max", 0.0) < rg.REL


def test_a_gain_changed_by_10_percent_fails_naming_the_metrics(
    quick_reference, capsys, monkeypatch, tmp_path
):
    from exolift.controllers.law import LawParams

    monkeypatch.setenv("EXOLIFT_PROGRESS", "0")
    cfg = tmp_path / "k_theta.toml"
    cfg.write_text(f"[law]\nk_theta = {LawParams().k_theta * 1.1!r}\n")
    rc, out, _ = _regress(capsys, "--reference", quick_reference, "--config", cfg)
    assert rc == 1
    lines = out.splitlines()
    assert lines[0].split() == ["metric", "reference", "now", "delta", "tolerance", "status"]
    regressed = [ln.split()[0] for ln in lines if "REGRESSED" in ln]
    trial = rg.quick_trials()[0].name
    for metric in ("ts.tau_cmd_nm.max", "ts.exo_hip_torque_nm.mean", "metrics.emg.esl_l.mean"):
        assert f"{trial}/{metric}" in regressed, metric
    assert "controller.k_theta" in out  # the parameters in force are shown beside
    assert "regress: FAIL:" in lines[-1]


def test_update_needs_a_reason(tmp_path, capsys):
    path = tmp_path / "r.json"
    for extra in ([], ["--reason", "  "]):
        rc, _, err = _regress(capsys, "--update", "--reference", path, *extra)
        assert rc == 2 and "--update needs --reason" in err
    assert not path.exists()
    rc, _, err = _regress(capsys, "--reason", "why", "--reference", path)
    assert rc == 2 and "--reason goes with --update" in err


def test_missing_reference_is_bad_input_with_the_fix(tmp_path, capsys):
    rc, out, err = _regress(capsys, "--reference", tmp_path / "none.json")
    assert rc == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and "--update" in err


def test_foreign_reference_is_refused_before_any_trial(tmp_path, capsys):
    path = tmp_path / "regress.json"
    path.write_text("[1, 2]\n")
    rc, _, err = _regress(capsys, "--update", "--reason", "x", "--reference", path)
    assert rc == 2 and "not written by exolift regress" in err
    assert path.read_text() == "[1, 2]\n"


def test_reference_of_another_trial_set_is_refused(tmp_path, capsys):
    path = tmp_path / "regress.json"
    rg.write_reference(path, _tiny_reference())
    rc = main(["regress", "--workers", "1", "--reference", str(path)])  # default set
    err = capsys.readouterr().err
    assert rc == 2 and "trial set" in err


def test_config_faults_and_bad_controllers_are_refused_at_the_door(tmp_path, capsys):
    path = tmp_path / "regress.json"
    rg.write_reference(path, _tiny_reference())
    cfg = tmp_path / "f.toml"
    cfg.write_text(
        '[[faults]]\ntarget = "imu_gyro"\nkind = "stuck"\nstart_s = 1.0\nduration_s = 1.0\n'
    )
    rc, _, err = _regress(capsys, "--reference", path, "--config", cfg)
    assert rc == 2 and "[[faults]]" in err
    rc, _, err = _regress(capsys, "--reference", path, "--controller", "no_such_pkg.mod:Law")
    assert rc == 2 and "--controller" in err


def test_a_spawned_worker_gives_the_numbers_of_this_process(quick_reference):
    """Same seed, same numbers: the quick trial in a spawned worker equals, bit for bit, the
    reference that ran in this process."""
    from exolift.experiments.trial.outputs import _jsonable

    (t,) = rg.quick_trials()
    res = rg.run_set((t,), workers=2)  # one trial: one spawned worker
    assert not res.failures
    ref = json.loads(quick_reference.read_text())["values"][t.name]
    assert _jsonable(res.values[t.name]) == ref
