"""Every input validated at the door (issue 14).

(a) a table of bad inputs through the real command line: exit 2, exactly one line
``exolift: error: ...`` naming the offending key, nothing left on disk; (b) property tests
throwing random TOML values at every ``--config`` key: accepted and in range, or refused with
an :class:`ExoliftError` naming the key, never another exception; (c) tampered and incomplete
campaign folders (``report``, ``--allow-incomplete``, ``--resume``).
"""

from __future__ import annotations

import json
import math
import shutil
import string
from dataclasses import fields

import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from exolift.errors import ExoliftError, InvalidInputError
from exolift.experiments import campaign as cp
from exolift.experiments.campaign import runner
from exolift.experiments.campaign.backends import InProcessBackend
from exolift.experiments.cli import main
from exolift.experiments.trial.options import SPEC_TRIAL_KEYS, TrialOptions, load_config
from exolift.experiments.trial.spec import TrialSpec
from exolift.sim.motion import MotionParams
from exolift.validate import boolean, choice, number
from tests.test_campaign import fake_trial

# ---------------------------------------------------------------------------- the checkers


def test_number_checker_messages_name_key_value_range_and_fix():
    with pytest.raises(InvalidInputError) as e:
        number("bpm", 200.0, ge=10, le=80)
    msg = str(e.value)
    assert msg.startswith("bpm ") and "200" in msg and "[10, 80]" in msg and "; pass" in msg
    for bad in ("3", True, None, [1], float("nan"), float("inf")):
        with pytest.raises(InvalidInputError, match="^cycles "):
            number("cycles", bad, integer=True, ge=1)
    with pytest.raises(InvalidInputError, match="whole number"):
        number("cycles", 1.5, integer=True)
    assert number("cycles", 3.0, integer=True) == 3 and isinstance(number("x", 3), float)
    assert number("x", float("inf"), finite=False, gt=0) == math.inf
    with pytest.raises(InvalidInputError, match="a positive number"):
        number("--duration-s", 0.0, gt=0)
    with pytest.raises(InvalidInputError, match="true or false"):
        boolean("noise", "off")
    with pytest.raises(InvalidInputError, match="use one of 5, 10, 15"):
        choice("--payload-kg", 7.0, (5.0, 10.0, 15.0))
    assert choice("--payload-kg", 10, (5.0, 10.0, 15.0)) == 10


# ---------------------------------------------------------------------------- (a) the CLI


#: (argv, config text or None, a word the message must hold)
BAD_CLI = [
    # config values of the wrong type, NaN, inf, zero or negative rates and durations
    (["trial"], '[motion]\nbpm = "fast"\n', "bpm"),
    (["trial"], "[motion]\nbpm = nan\n", "bpm"),
    (["trial"], "[motion]\nbpm = inf\n", "bpm"),
    (["trial"], "[motion]\nduration_s = 0.0\n", "duration_s"),
    (["trial"], "[motion]\nduration_s = -3.0\n", "duration_s"),
    (["trial"], "[motion]\nduration_s = 1e5\n", "duration_s"),
    (["trial"], "[motion]\nlead_in_s = -5\n", "lead_in_s"),
    (["trial"], '[motion]\ncycles = "3"\n', "cycles"),
    (["trial"], "[motion]\ncycles = 1.5\n", "cycles"),
    (["trial"], "[motion]\nwalk_speed_m_s = -1.0\n", "walk_speed_m_s"),
    (["trial"], "[trial]\nphysics_dt_s = 0.0\n", "physics_dt_s"),
    (["trial"], "[trial]\nphysics_dt_s = 0.003\n", "physics_dt_s"),
    (["trial"], "[trial]\nlog_hz = 0\n", "log_hz"),
    (["trial"], "[trial]\nlog_hz = 300\n", "log_hz"),
    (["trial"], "[trial]\nhuman_control_hz = -250\n", "human_control_hz"),
    (["trial"], "[law]\neps = nan\n", "eps"),
    (["trial"], "[law]\neps = -0.01\n", "eps"),
    (["trial"], '[law]\nk_theta = "26"\n', "k_theta"),
    (["trial"], "[perception]\ndropout = 1.5\n", "dropout"),
    (["trial"], "[perception]\nlatency_s = -0.1\n", "latency_s"),
    (["trial"], '[imu]\nnoise = "off"\n', "noise"),
    (["trial"], '[trial]\nablations = "dob"\n', "ablations"),
    (["trial"], "[trial]\nvideo_fps = 0\n", "video_fps"),
    (["trial"], "motion = 3\n", "motion"),
    # flags
    (["trial", "--seed", "-1"], None, "--seed"),
    (["trial", "--subject", "-1"], None, "--subject"),
    (["trial", "--cohort-seed", "-1"], None, "--cohort-seed"),
    (["trial", "--payload-kg", "7"], None, "--payload-kg"),
    (["trial", "--payload-kg", "nan"], None, "--payload-kg"),
    (["campaign", "baseline", "--seed", "-1"], None, "--seed"),
    (["campaign", "baseline", "--cohort-seed", "-1"], None, "--cohort-seed"),
    (["campaign", "baseline", "--subjects", "0"], None, "--subjects"),
    (["campaign", "baseline", "--workers", "0"], None, "--workers"),
    (["campaign", "baseline", "--cycles", "0"], None, "--cycles"),
    (["campaign", "baseline", "--duration-s", "nan"], None, "--duration-s"),
    (["campaign", "baseline", "--duration-s", "1e5"], None, "--duration-s"),
    (["campaign", "validation", "--rounds", "0"], None, "--rounds"),
    (["demo", "--workers", "0"], None, "--workers"),
    (["demo", "--subjects", "0"], None, "--subjects"),
    (["demo", "--rounds", "0"], None, "--rounds"),
    (["model", "--height-m", "nan", "--mass-kg", "72"], None, "--height-m"),
    (["model", "--height-m", "1.76", "--mass-kg", "inf"], None, "--mass-kg"),
    (["perception", "dataset", "--n-train", "0"], None, "--n-train"),
    (["perception", "dataset", "--n-test", "0"], None, "--n-test"),
    (["perception", "dataset", "--seed", "-1"], None, "--seed"),
    (["perception", "dataset", "--workers", "0"], None, "--workers"),
    (["perception", "dataset", "--close-range", "2", "1"], None, "--close-range"),
]


def _argv(argv: list[str], tmp_path, config: str | None) -> list[str]:
    out = ["--out", str(tmp_path / "out")]
    if argv[0] == "trial":
        extra = ["--protocol", "baseline", "--condition", "no_exo"]
        if config is not None:
            cfg = tmp_path.parent / f"{tmp_path.name}.toml"  # outside tmp_path: it stays empty
            cfg.write_text(config)
            extra += ["--config", str(cfg)]
        return [*argv, *extra, *out]
    return [*argv, *out]


@pytest.mark.parametrize(
    "argv, config, key", BAD_CLI, ids=[f"{' '.join(a)} {c or ''}".strip() for a, c, _ in BAD_CLI]
)
def test_bad_input_through_the_cli_is_one_line_exit_2(tmp_path, capsys, argv, config, key):
    rc = main(_argv(argv, tmp_path, config))
    cap = capsys.readouterr()
    lines = cap.err.strip().splitlines()
    assert rc == 2, cap.err
    assert len(lines) == 1 and lines[0].startswith("exolift: error: "), cap.err
    assert key in lines[0], lines[0]
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------- (b) properties

_TEXT = st.text(alphabet=string.ascii_letters + string.digits + " _-.", max_size=6)
#: A value TOML can hold: wrong types, NaN, inf, negative, huge, strings, lists, tables.
TOML_VALUES = st.one_of(
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, 1, -1, 0.0, 0.5, 1.5, 1e5, 1e300, -1e-9, 3, 7, 200, 0.001, 0.0005]),
    _TEXT,
    st.sampled_from(["stoop", "oracle", "vision", "dob", "controller", "prescribed", "3"]),
    st.lists(st.one_of(st.integers(-5, 2000), st.floats(-1, 2), _TEXT), max_size=4),
    st.lists(st.lists(st.floats(0, 1), min_size=3, max_size=3), min_size=3, max_size=3),
    st.dictionaries(_TEXT, st.integers(), max_size=2),
)

_OPTION_KEYS = [f.name for f in fields(TrialOptions) if f.name not in ("law", "faults")]
#: every ``--config`` key: (section, key as written in the file)
CONFIG_KEYS = (
    [("motion", f.name) for f in fields(MotionParams)]
    + [("law", k) for k in ("k_theta", "k_v", "alpha_e", "omega_e", "a_e", "eps")]
    + [("perception", k) for k in ("mode", "latency_s", "jitter_s", "dropout", "head", "detector")]
    + [("imu", "noise")]
    + [("trial", k) for k in (*SPEC_TRIAL_KEYS, *_OPTION_KEYS)]
)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def _in_range(cfg, section: str, key: str) -> None:
    """The accepted value lies inside its documented range."""
    o, spec = cfg.options, cfg.spec
    if section == "motion":
        m = spec["motion"]
        assert m.style in ("stoop", "squat", "mixed")
        assert 10 <= m.bpm <= 80 and isinstance(m.cycles, int) and 1 <= m.cycles <= 200
        assert 0 < m.duration_s <= 3600 and 0 <= m.lead_in_s < m.duration_s
        assert 0.3 <= m.motion_fraction <= 1 and 0.2 <= m.walk_speed_m_s <= 2
        assert isinstance(m.rounds, int) and m.rounds >= 1 and m.variation >= 0
    elif section == "law":
        p = o.law
        for name in ("k_theta", "k_v", "alpha_e", "omega_e", "a_e", "eps"):
            v = getattr(p, name)
            assert isinstance(v, float) and math.isfinite(v) and v >= 0
        assert p.omega_e > 0 and p.a_e > 0 and p.eps > 0
    elif section in ("perception", "imu", "trial"):
        assert 0 <= o.perception_latency_s <= 5 and 0 <= o.perception_jitter_s <= 5
        assert 0 <= o.perception_dropout <= 1
        assert isinstance(o.imu_noise, bool) and isinstance(o.video, bool)
        assert isinstance(o.rerun, bool) and 1 <= o.video_fps <= 240
        assert all(abs(sum(r) - 1) < 1e-6 and min(r) >= 0 for r in o.confusion_matrix)
        assert isinstance(o.ablations, tuple) and all(isinstance(a, str) for a in o.ablations)
        assert 0 <= o.prescribed_peak_nm <= 200
        if spec:
            s = TrialSpec(**{k: v for k, v in spec.items() if k != "motion"})
            assert 1e-5 <= s.physics_dt_s <= 2e-3 and 1 <= s.log_hz <= 1 / s.physics_dt_s
            assert isinstance(s.held_out_boxes, bool)


@pytest.mark.parametrize("section, key", CONFIG_KEYS, ids=[f"{s}.{k}" for s, k in CONFIG_KEYS])
@settings(
    max_examples=25,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(value=TOML_VALUES)
def test_any_toml_value_at_any_config_key_is_accepted_in_range_or_named(
    tmp_path, section, key, value
):
    path = tmp_path / "c.toml"
    path.write_text(f"[{section}]\n{key} = {_toml_value(value)}\n")
    try:
        cfg = load_config(path)
    except ExoliftError as exc:
        msg = str(exc)
        assert "\n" not in msg and key in msg and f"[{section}]" in msg, msg
        return
    _in_range(cfg, section, key)


@settings(max_examples=60, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(["bpm", "cycles", "duration_s", "lead_in_s", "rounds", "variation"]),
        TOML_VALUES,
        max_size=4,
    )
)
def test_motion_params_from_python_hold_their_ranges(kw):
    try:
        m = MotionParams(**kw)
    except ExoliftError as exc:
        assert any(k in str(exc) for k in kw) and "\n" not in str(exc)
        return
    assert 10 <= m.bpm <= 80 and 0 <= m.lead_in_s < m.duration_s <= 3600 and m.cycles >= 1


# ---------------------------------------------------------------------------- (c) folders


def _campaign(tmp_path, monkeypatch, subjects=1):
    monkeypatch.setattr(runner, "default_trial_fn", fake_trial)
    monkeypatch.setattr(
        "exolift.experiments.campaign.backends.make_backend", lambda *a, **k: InProcessBackend(1)
    )
    out = tmp_path / "c"
    argv = ["campaign", "baseline", "--design", "fractional", "--subjects", str(subjects)]
    assert main([*argv, "--no-report", "--out", str(out)]) == 0
    return out


def _summary(out, tid="baseline-s00-low-5kg"):
    return out / "trials" / tid / "summary.json"


def _tamper(path, fn):
    s = json.loads(path.read_text())
    fn(s)
    path.write_text(json.dumps(s))


@pytest.mark.parametrize(
    "tamper, what",
    [
        (lambda s: s["metrics"]["emg"]["esl_l"].update(mean=None), "metrics.emg.esl_l.mean"),
        (lambda s: s["metrics"].pop("emg"), "metrics.emg"),
        (lambda s: s.update(payload_kg="heavy"), "payload_kg"),
        (lambda s: s["metrics"]["lift_cycles"][0].update(onset_s="x"), "lift_cycles[0].onset_s"),
    ],
)
def test_report_on_a_tampered_summary_names_the_file(tmp_path, monkeypatch, capsys, tamper, what):
    out = _campaign(tmp_path, monkeypatch)
    capsys.readouterr()
    _tamper(_summary(out), tamper)
    rc = main(["report", str(out), "--rebuild"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("exolift: error: ")
    assert str(_summary(out)) in err[0] and what in err[0]
    with pytest.raises(ExoliftError, match="summary.json"):
        cp.build_results(out)


def test_report_on_a_corrupt_parquet_names_the_file(tmp_path, monkeypatch, capsys):
    out = _campaign(tmp_path, monkeypatch)
    ts = out / "trials" / "baseline-s00-low-5kg" / "timeseries.parquet"
    ts.write_bytes(b"PAR1 not really")
    capsys.readouterr()
    assert main(["report", str(out), "--rebuild"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and str(ts) in err and "parquet" in err
    # a corrupt results.parquet too
    shutil.rmtree(ts.parent)
    (out / "results.parquet").write_bytes(b"garbage")
    assert main(["report", str(out), "--allow-incomplete"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("exolift: error: ") and "results.parquet" in err[-1]


def test_report_on_an_incomplete_campaign_names_the_missing_trials(tmp_path, monkeypatch, capsys):
    out = _campaign(tmp_path, monkeypatch, subjects=2)
    shutil.rmtree(out / "trials" / "baseline-s01-no_exo-10kg")
    (out / "trials" / "baseline-s01-medium-10kg" / "summary.json").unlink()
    capsys.readouterr()
    rc = main(["report", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and err.startswith("exolift: error: ")
    assert "2 of 16 trials are not done" in err and "--allow-incomplete" in err
    assert "baseline-s01-no_exo-10kg" in err and "baseline-s01-medium-10kg" in err
    assert not (out / "report.md").exists()
    assert main(["report", str(out), "--allow-incomplete", "--rebuild"]) == 0
    cap = capsys.readouterr()
    assert "warning" in cap.err and "baseline-s01-no_exo-10kg" in cap.err
    assert (out / "report.md").exists()
    res = pd.read_parquet(out / "results.parquet")
    assert "baseline-s01-no_exo-10kg" not in set(res["trial_id"])


def test_resume_redoes_a_tampered_trial_and_says_so(tmp_path, monkeypatch, capsys):
    out = _campaign(tmp_path, monkeypatch)
    _tamper(_summary(out), lambda s: s["metrics"]["emg"]["esl_l"].update(mean=None))
    (out / "trials" / "baseline-s00-strong-5kg" / "timeseries.parquet").write_bytes(b"x")
    capsys.readouterr()
    argv = ["campaign", "baseline", "--design", "fractional", "--subjects", "1", "--no-report"]
    assert main([*argv, "--resume", "--out", str(out)]) == 0
    cap = capsys.readouterr()
    assert "2 run, 6 already done" in cap.out
    assert "redone baseline-s00-low-5kg" in cap.err and "metrics.emg.esl_l.mean" in cap.err
    assert "redone baseline-s00-strong-5kg" in cap.err
    hist = json.loads((out / "campaign.json").read_text())["history"][-1]
    assert set(hist["redone_invalid"]) == {"baseline-s00-low-5kg", "baseline-s00-strong-5kg"}
    s = json.loads(_summary(out).read_text())
    assert s["metrics"]["emg"]["esl_l"]["mean"] is not None
    cp.build_results(out)  # every folder validates again


def test_campaign_design_checks_types_too():
    for kw, flag in (
        ({"subjects": "2"}, "--subjects"),
        ({"subjects": 1.5}, "--subjects"),
        ({"seed": -1}, "--seed"),
        ({"duration_s": math.inf}, "--duration-s"),
        ({"held_out_boxes": "yes"}, "--held-out-boxes"),
    ):
        with pytest.raises(cp.CampaignError, match=flag):
            cp.CampaignDesign(**kw)
