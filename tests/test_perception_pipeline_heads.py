"""The vision pipeline's head choices (issue 13): classifier ``cnn | attention | counting`` and
detector ``shipped | dr``, validated at the door; ``counting`` routes the crop to
:class:`perception.counting.CountingModel` (the default); ``cnn`` loads as before."""

from __future__ import annotations

import inspect
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

import exolift.perception.counting as counting  # noqa: E402
import exolift.perception.pipeline as pp  # noqa: E402
from exolift.experiments.trial.options import TrialOptions, load_config  # noqa: E402
from exolift.experiments.trial.spec import TrialError, TrialInputError  # noqa: E402
from exolift.perception.classifier import geom_features  # noqa: E402
from exolift.perception.models import DETECTOR_WEIGHTS, WeightsError  # noqa: E402
from tests.test_perception_models import _box_ahead_rig  # noqa: E402


# -- options at the door ----------------------------------------------------------------------
def test_option_defaults_are_the_counting_head_and_the_shipped_detector():
    opts = TrialOptions()
    assert opts.perception_head == pp.DEFAULT_HEAD == "counting"
    assert opts.perception_detector == "shipped"
    sig = inspect.signature(pp.VisionPipeline)
    assert sig.parameters["head"].default == opts.perception_head  # one default for both


@pytest.mark.parametrize(
    ("field", "value", "allowed"),
    [
        ("perception_head", "dino", "cnn, attention, counting"),
        ("perception_head", 1, "cnn, attention, counting"),
        ("perception_detector", "DR", "shipped, dr"),
    ],
)
def test_options_refuse_unknown_heads_in_one_line(field, value, allowed):
    with pytest.raises(TrialInputError) as exc:
        TrialOptions(**{field: value})
    msg = str(exc.value)
    assert "\n" not in msg and field in msg and repr(value) in msg and allowed in msg


def test_config_perception_section_sets_and_validates_the_heads(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text('[perception]\nmode = "vision"\nhead = "counting"\ndetector = "dr"\n')
    opts = load_config(good).options
    assert (opts.perception, opts.perception_head, opts.perception_detector) == (
        "vision",
        "counting",
        "dr",
    )
    for key, value, allowed in (("head", "dino", "counting"), ("detector", "big", "shipped, dr")):
        bad = tmp_path / f"bad_{key}.toml"
        bad.write_text(f'[perception]\n{key} = "{value}"\n')
        with pytest.raises(TrialError) as exc:
            load_config(bad)
        msg = str(exc.value)
        assert "\n" not in msg and f"[perception] {key}" in msg
        assert repr(value) in msg and allowed in msg


def test_cli_flags_offer_exactly_the_pipeline_heads():
    from exolift.experiments.cli import build_parser

    args = build_parser().parse_args(
        ["trial", "--protocol", "validation", "--condition", "adaptive", "--out", "x"]
    )
    assert args.perception_head is None and args.perception_detector is None
    trial = next(
        a
        for a in build_parser()._subparsers._group_actions[0].choices["trial"]._actions
        if a.dest == "perception_head"
    )
    assert tuple(trial.choices) == pp.CLASSIFIER_HEADS
    det = next(
        a
        for a in build_parser()._subparsers._group_actions[0].choices["trial"]._actions
        if a.dest == "perception_detector"
    )
    assert tuple(det.choices) == tuple(pp.DETECTOR_HEADS)


# -- the pipeline ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kw", "words"),
    [
        ({"head": "dino"}, ("head", "'dino'", "cnn, attention, counting")),
        ({"detector": "big"}, ("detector", "'big'", "shipped, dr")),
        ({"head": "counting", "temperature": 2.0}, ("temperature", "2.0", "counting")),
    ],
)
def test_pipeline_refuses_bad_heads_before_loading_anything(monkeypatch, kw, words):
    def no_load(*a, **k):
        raise AssertionError("weights loaded before the arguments were checked")

    monkeypatch.setattr(pp, "load_models", no_load)
    monkeypatch.setattr(pp, "_load_detector", no_load)
    model = mujoco.MjModel.from_xml_string("<mujoco/>")
    with pytest.raises(pp.PerceptionError) as exc:
        pp.VisionPipeline(model, **kw)
    msg = str(exc.value)
    assert "\n" not in msg and all(w in msg for w in words)


def test_dr_detector_is_its_own_checksummed_file():
    assert pp.DETECTOR_HEADS == {"shipped": DETECTOR_WEIGHTS, "dr": "detector_head_dr.pt"}
    folder = pp.default_weights_dir()
    shipped = pp._load_detector(folder, DETECTOR_WEIGHTS).head.state_dict()
    dr = pp._load_detector(folder, "detector_head_dr.pt").head.state_dict()
    assert shipped.keys() == dr.keys()
    assert any(not torch.equal(shipped[k], dr[k]) for k in shipped)  # really another head


def test_dr_detector_refused_when_its_checksum_fails(tmp_path):
    folder = pp.default_weights_dir()
    (tmp_path / "detector_head_dr.pt").write_bytes((folder / "detector_head_dr.pt").read_bytes())
    (tmp_path / "SHA256SUMS").write_text("0" * 64 + "  detector_head_dr.pt\n")
    with pytest.raises(WeightsError, match="SHA-256"):
        pp._load_detector(tmp_path, "detector_head_dr.pt")


class _FakeCounter:
    """Stands in for CountingModel: records what it is given, returns a fixed answer."""

    calls: list = []
    PROB = np.array([0.1, 0.2, 0.7])

    def __init__(self, folder=None) -> None:
        self.folder = folder

    def predict(self, crops, geom):
        type(self).calls.append((np.array(crops), geom.clone()))
        return np.array([13.25]), self.PROB[None, :].copy()


def test_counting_routes_the_crop_to_the_counting_model(monkeypatch):
    _FakeCounter.calls = []
    monkeypatch.setattr(counting, "CountingModel", _FakeCounter)

    def no_classifier(*a, **k):
        raise AssertionError("the cnn/attention classifier was loaded for head='counting'")

    monkeypatch.setattr(pp, "_load_classifier", no_classifier)
    monkeypatch.setattr(pp, "load_models", no_classifier)
    model, data = _box_ahead_rig()
    with pp.VisionPipeline(model, latency_s=0.0, seed=0, head="counting", selection="paper") as p:
        assert p.classifier is None and isinstance(p.counter, _FakeCounter)
        assert p.temperature == 1.0 and p.calibrated
        for k in range(3):
            p.update(k * 0.01, data, target_box="box_h", box_released=False)
    assert len(_FakeCounter.calls) == 1
    crops, geom = _FakeCounter.calls[0]
    assert crops.shape == (1, 128, 128, 3) and crops.dtype == np.uint8
    d = p.decisions[0]
    # the geometry is the box's metric size at its distance, as for the classifier heads
    box = p.last_frame["boxes"][p.last_frame["selected"]]
    f, dist = p.sensors.rgb_focal_px, d["distance_m"]
    want = geom_features([dist * (box[2] - box[0]) / f], [dist * (box[3] - box[1]) / f], [dist])
    torch.testing.assert_close(geom, want)
    # the decision is the counting model's probabilities, untouched (temperature 1)
    np.testing.assert_allclose(d["probabilities"], _FakeCounter.PROB)
    assert d["predicted_class"] == 2 and d["mass_kg"] == 13.25
    assert d["head"] == "counting" and d["detector"] == "shipped"


def test_the_cnn_head_loads_as_before_the_head_choice(monkeypatch):
    """head='cnn' (the default before the counting model): load_models(folder, head='cnn')
    with the shipped detector, the fitted temperature of calibration.json, no counting
    model."""
    from exolift.perception.calibration import load_temperature

    seen = []
    real = pp.load_models

    def spy(folder, **kw):
        seen.append((folder, kw))
        return real(folder, **kw)

    monkeypatch.setattr(pp, "load_models", spy)
    monkeypatch.setattr(pp, "_load_detector", lambda *a: pytest.fail("not the default path"))
    model, data = _box_ahead_rig()
    with pp.VisionPipeline(model, latency_s=0.0, seed=0, head="cnn") as p:
        for k in range(3):
            p.update(k * 0.01, data, target_box="box_h", box_released=False)
    assert seen == [(pp.default_weights_dir(), {"head": "cnn"})]
    assert p.counter is None and p.head == "cnn" and p.detector_head == "shipped"
    assert p.temperature == load_temperature(pp.default_weights_dir(), "cnn")[0]
