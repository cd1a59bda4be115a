"""Insoles, the reactive payload estimate, its fusion with vision, and the honest score."""

from __future__ import annotations

import math
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest

from exolift.errors import InvalidInputError
from exolift.perception.fusion import FusedPerception, G, ReactiveEstimator
from exolift.perception.insoles import InsoleModel, Insoles

FEET_XML = """
<mujoco>
  <option timestep="0.002"/>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1"/>
    <body name="human/foot_l" pos="0 0.2 0.06"><freejoint/>
      <geom type="box" size="0.1 0.05 0.05" mass="3"/></body>
    <body name="human/foot_r" pos="0 -0.2 0.06"><freejoint/>
      <geom type="box" size="0.1 0.05 0.05" mass="5"/></body>
  </worldbody>
</mujoco>
"""


def _feet():
    model = mujoco.MjModel.from_xml_string(FEET_XML)
    data = mujoco.MjData(model)
    for _ in range(1500):  # 3 s: settle on the floor
        mujoco.mj_step(model, data)
    mujoco.mj_step1(model, data)  # as the drive sees the state: positions, not yet forces
    return model, data


def test_insoles_read_each_foots_weight_at_rest():
    model, data = _feet()
    ins = Insoles(model, InsoleModel.ideal(), seed=0)
    f = ins.true_force(data)
    np.testing.assert_allclose(f, [3 * 9.81, 5 * 9.81], rtol=2e-3)  # statics: N = m g
    before = data.qacc.copy()
    ins.true_force(data)
    np.testing.assert_array_equal(data.qacc, before)  # the running state is not touched


def test_insoles_rate_latency_and_seed():
    model, data = _feet()
    sensor = InsoleModel(rate_hz=100.0, latency_s=0.03, noise_sd_n=5.0, gain_sd=0.03)
    got = []
    ins = Insoles(model, sensor, seed=4)
    for k in range(101):  # 1 ms ticks for 0.1 s
        got += ins.update(k * 0.001, data)
    # samples at 0, 10, ..., 70 ms arrive 30 ms later (by 100 ms)
    assert [round(s[0], 3) for s in got] == [round(0.01 * i, 3) for i in range(8)]
    assert all(math.isclose(s[1] - s[0], 0.03) for s in got)
    again = Insoles(model, sensor, seed=4)
    assert [again.update(k * 0.001, data) for k in range(101)] and again.samples == got
    with pytest.raises(InvalidInputError, match="rate_hz"):
        InsoleModel(rate_hz=0.0)
    with pytest.raises(InvalidInputError, match="human/foot_l"):
        Insoles(mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>"))


def _step_signal(mass_kg, t_step=1.0, weight=750.0, t_end=1.6, rate=100.0):
    t = np.arange(0.0, t_end, 1.0 / rate)
    return t, weight + mass_kg * G * (t >= t_step)


@pytest.mark.parametrize("mass", [5.0, 10.0, 15.0])
def test_reactive_estimate_of_a_clean_step_is_exact(mass):
    t, f = _step_signal(mass)
    est = ReactiveEstimator()
    out = [e for e in (est.feed(a, b) for a, b in zip(t, f, strict=True)) if e]
    assert len(out) == 1
    assert out[0]["mass_kg"] == pytest.approx(mass, abs=1e-9)
    assert 0.97 - 1e-9 <= out[0]["step_s"] <= 1.0 + 1e-9  # the step lies in the 30 ms gap


def test_reactive_ignores_swings_walking_and_small_loads():
    t = np.arange(0.0, 3.0, 0.01)
    est = ReactiveEstimator()
    swing = 750 - 100 * np.cos(2 * np.pi * t / 1.2)  # a stoop's inertial swing, ~500 N/s
    assert not any(est.feed(a, b) for a, b in zip(t, swing, strict=True))
    est = ReactiveEstimator()
    walk_to_stand = np.where(t < 1.0, 0.0, 750.0)  # kinematic walk: feet off, then standing
    assert not any(est.feed(a, b) for a, b in zip(t, walk_to_stand, strict=True))
    t2, f2 = _step_signal(2.0)  # 2 kg: below half the 5 kg box's weight
    est = ReactiveEstimator()
    assert not any(est.feed(a, b) for a, b in zip(t2, f2, strict=True))


class _StubVision:
    def __init__(self, k):
        self.k, self.decisions, self.frames_processed, self.injector = k, [], 0, None

    def update(self, t_s, data, *, target_box, box_released):
        return -1 if box_released else self.k

    def __enter__(self):
        return self

    def close(self):
        pass


@pytest.mark.parametrize(
    "vision_k, agreement, final", [(-1, "alone", 1), (1, "confirmed", 1), (2, "corrected", 1)]
)
def test_fusion_vision_first_then_reactive_confirms_or_corrects(vision_k, agreement, final):
    model, data = _feet()
    fused = FusedPerception(model, _StubVision(vision_k), insoles=InsoleModel.ideal())
    t, f = _step_signal(10.0)
    feed = iter(zip(t, f, strict=True))
    fused.insoles.update = lambda t_s, d: [
        (a, a, b, 0.0) for a, b in filter(None, [next(feed, None)])
    ]
    classes = [fused.update(a, data, target_box=None, box_released=False) for a in t]
    assert classes[0] == vision_k  # vision sets the level before the lift
    assert classes[-1] == final  # 10 kg: medium, from the insoles
    (r,) = [d for d in fused.decisions if d["source"] == "reactive"]
    assert r["agreement"] == agreement and r["payload_mass_reactive_kg"] == pytest.approx(10.0)
    assert fused.update(2.0, data, target_box=None, box_released=True) == -1


# -------------------------------------------------------------------- honest scoring


def _summary(decisions, box_type="clear_20l"):
    from exolift.experiments.trial.options import TrialOptions
    from exolift.experiments.trial.run import perception_summary

    cycles = [SimpleNamespace(box="b0", start_s=4.0, onset_s=5.0, end_s=6.0)]
    t = np.arange(0.0, 7.0, 0.005)
    log = {
        "time_s": t,
        "box_in_hands_kg": np.where((t >= 4.8) & (t < 6.5), 5.0, 0.0),
        "payload_class_est": np.where(t >= 4.9, 0, -1),
    }
    result = SimpleNamespace(
        reference=SimpleNamespace(cycles=cycles), log=log, boxes=[{"id": "b0", "type": box_type}]
    )
    perc = SimpleNamespace(decisions=decisions, frames_processed=0)
    return perception_summary(perc, result, TrialOptions(perception="vision"))


def _dec(seen, pred, t=3.0, abstained=False):
    return {
        "box_id": "box_b0",
        "seen_box": seen,
        "true_class": 0,
        "predicted_class": pred,
        "decided_at_s": t,
        "abstained": abstained,
    }


def test_right_class_on_the_wrong_box_is_wrong():
    s = _summary([_dec("box_b1", 0)])
    assert s["decisions"][0]["seen_box"] == "b1" and not s["decisions"][0]["correct_before_onset"]
    assert s["accuracy"] == 0.0 and s["selection_accuracy"] == 0.0
    s = _summary([_dec("box_b0", 0)])
    assert s["decisions"][0]["correct_before_onset"] and s["accuracy"] == 1.0
    assert s["selection_accuracy"] == s["classification_accuracy"] == 1.0


def test_abstention_late_and_superseded_decisions_score_wrong():
    s = _summary([_dec("box_b0", -1, abstained=True)])
    assert s["accuracy"] == 0.0 and s["abstentions"] == 1 and s["abstained_at_onset"] == 1
    assert s["classification_accuracy"] is None
    s = _summary([_dec("box_b0", 0, t=5.2)])  # after onset
    assert s["accuracy"] == 0.0 and s["lifts_without_decision"] == 1
    s = _summary([_dec("box_b0", 0, t=3.0), _dec(None, 2, t=4.0)])  # re-decided, wrongly
    assert [d["in_force_at_onset"] for d in s["decisions"]] == [False, True]
    assert s["accuracy"] == 0.0 and s["decisions_on_lifted_box"] == 1


def test_opaque_lifts_count_an_abstention_on_the_lifted_box_as_no_wrong_class():
    """A lift of an opaque box is scored apart: an abstention on that box (no class sent, the
    controller's fallback) or the right class counts; a class guessed wrong, an abstention on
    another box or no decision does not. Translucent lifts stay scored as the accuracy is."""
    opaque = "opaque_yellow_tote"
    s = _summary([_dec("box_b0", -1, abstained=True)], box_type=opaque)
    assert s["opaque_lifts"] == 1 and s["opaque_abstained_or_right"] == 1.0
    assert s["translucent_lifts"] == 0 and s["translucent_accuracy"] is None
    assert s["accuracy"] == 0.0  # the abstention is still no right class
    assert _summary([_dec("box_b0", 0)], box_type=opaque)["opaque_abstained_or_right"] == 1.0
    for wrong in ([_dec("box_b0", 2)], [_dec("box_b1", -1, abstained=True)], []):
        assert _summary(wrong, box_type=opaque)["opaque_abstained_or_right"] == 0.0
    s = _summary([_dec("box_b0", -1, abstained=True)])
    assert s["opaque_lifts"] == 0 and s["opaque_abstained_or_right"] is None
    assert s["translucent_lifts"] == 1 and s["translucent_accuracy"] == 0.0
    assert _summary([_dec("box_b0", 0)])["translucent_accuracy"] == 1.0


def test_level_held_from_200_ms_after_lift_off():
    s = _summary([_dec("box_b0", 0)])
    (lv,) = s["lift_levels"]
    # the box is in the hands at 4.8 s, the right class (light) in force from 4.9 s
    assert lv["lift_off_s"] == pytest.approx(4.8) and lv["right_level_from_s"] == pytest.approx(4.9)
    assert lv["right_from_deadline"] and s["right_level_by_deadline_fraction"] == 1.0


def test_pipeline_metrics_report_selection_and_classification_separately():
    import pandas as pd

    from exolift.experiments.analysis.stats import pipeline_metrics

    d = pd.DataFrame(
        {
            "subject_id": ["s0"] * 4,
            "box_id": ["b0", "b1", "b2", "b0"],
            "seen_box": ["b0", "b2", "b2", "b0"],  # the second: right class, wrong box
            "abstained": [False, False, False, True],
            "true_class": ["light", "medium", "heavy", "light"],
            "predicted_class": ["light", "medium", "medium", None],
            "correct_before_onset": [True, False, False, False],
        }
    )
    m = pipeline_metrics(d)
    assert m["selection_accuracy"] == 0.75 and m["classification_accuracy"] == 0.5
    assert m["selection_x_classification"] == 0.375 and m["abstentions"] == 1
    assert m["accuracy"] == 0.25
    # every lift is in the confusion matrix, the abstention in the "none" column (pandas'
    # string dtype holds the missing class as NaN, not None), and so is the right class on
    # the wrong box (not a decision for the lifted box)
    assert m["confusion_matrix"]["columns_predicted"] == ["light", "medium", "heavy", "none"]
    assert m["confusion_matrix"]["counts"] == [[1, 0, 0, 1], [0, 0, 0, 1], [0, 1, 0, 0]]
    assert m["precision"] == {"light": 1.0, "medium": 0.0, "heavy": None}


def test_pipeline_metrics_score_opaque_lifts_apart():
    """Opaque lifts: an abstention on the lifted box or the right class counts, a wrong class,
    an abstention on another box and no decision do not; unknown shells are in neither."""
    import pandas as pd

    from exolift.experiments.analysis.stats import pipeline_metrics

    d = pd.DataFrame(
        {
            "subject_id": ["s0"] * 6,
            "box_id": ["b2"] * 5 + ["b0"],
            "seen_box": ["b2", "b2", "b2", "b1", None, "b0"],
            "abstained": [True, False, False, True, False, False],
            "true_class": ["heavy"] * 5 + ["light"],
            "predicted_class": [None, "heavy", "medium", None, None, "light"],
            "correct_before_onset": [False, True, False, False, False, True],
            "translucent": [False] * 5 + [True],
        }
    )
    m = pipeline_metrics(d)
    assert m["opaque_lifts"] == 5 and m["opaque_abstained_or_right"] == pytest.approx(2 / 5)
    assert m["translucent_lifts"] == 1 and m["translucent_accuracy"] == 1.0
    d["translucent"] = [None] * 6
    m = pipeline_metrics(d)
    assert m["opaque_lifts"] == m["translucent_lifts"] == 0
    assert m["opaque_abstained_or_right"] is None and m["translucent_accuracy"] is None


def test_with_the_insoles_the_camera_is_scored_on_its_own_decisions():
    """Fused perception: the decision in force at onset is the insoles' (source reactive);
    the camera's own decision in force at onset (decisions.parquet's vision_* columns) is
    scored apart, as the paper's pipeline accuracy is its camera's."""
    import pandas as pd

    from exolift.experiments.analysis.stats import pipeline_metrics, vision_decisions

    d = pd.DataFrame(
        {
            "subject_id": ["s0"] * 3,
            "box_id": ["b0", "b1", "b2"],
            "true_class": ["light", "medium", "heavy"],
            "predicted_class": ["light", "medium", "heavy"],
            "correct_before_onset": [True, True, True],
            "seen_box": ["b0", "b1", "b2"],
            "abstained": [False, False, False],
            "source": ["reactive"] * 3,
            "vision_predicted_class": ["light", None, "medium"],
            "vision_decided_at_s": [1.0, 2.0, 3.0],
            "vision_seen_box": ["b0", "b1", "b2"],
            "vision_abstained": [False, True, False],
            "vision_correct_before_onset": [True, False, False],
        }
    )
    assert pipeline_metrics(d)["accuracy"] == 1.0  # the insoles were right every time
    v = pipeline_metrics(vision_decisions(d))
    assert v["accuracy"] == pytest.approx(1 / 3) and v["abstentions"] == 1
    assert v["classification_accuracy"] == 0.5  # of the two it classified, one right
    assert v["confusion_matrix"]["counts"] == [[1, 0, 0, 0], [0, 0, 0, 1], [0, 1, 0, 0]]
    # vision alone (or no insoles' rows): nothing to split
    assert vision_decisions(d.assign(source="vision")) is None
    assert vision_decisions(d.drop(columns=["vision_seen_box"])) is None
