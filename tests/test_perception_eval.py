"""``exolift perception eval``: the four groups, the metrics' closed forms, input checks."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from exolift.errors import InvalidInputError  # noqa: E402
from exolift.perception import eval as ev  # noqa: E402
from exolift.sim.boxes import (  # noqa: E402
    GENERATED_TEST_RANGE,
    GENERATED_TRAIN_RANGE,
    load_catalogue,
)

CAT = load_catalogue()


def test_groups_split_types_and_layouts_as_named():
    pools = ev.group_pools()
    assert tuple(k for k in pools if k != "detector") == ev.GROUPS
    train_t, train_l = CAT.split(held_out=False)
    test_t, test_l = CAT.split(held_out=True)
    g1, g2, g3, g4 = (pools[g] for g in ev.GROUPS)
    for g in (g1, g2):
        assert set(g.types) <= set(train_t)
        assert all(CAT.box_type(t).translucent for t in g.types)
    assert set(g1.layouts) == set(train_l) and g1.generated is None
    for g in (g2, g3, g4):
        assert set(g.layouts) == set(test_l) and g.generated == GENERATED_TEST_RANGE
        assert not set(range(*g.generated)[:: 10**5]) & set(range(*GENERATED_TRAIN_RANGE))
    assert set(g3.types) <= set(test_t) and all(CAT.box_type(t).translucent for t in g3.types)
    assert set(g4.types) <= set(test_t) and not any(CAT.box_type(t).translucent for t in g4.types)
    assert set(pools["detector"].types) == set(test_t)


def test_head_metrics_closed_forms():
    y = np.array([0, 1, 2, 2])
    sure = np.eye(3)[y] * 50.0  # right and confident
    m = ev.head_metrics(sure, y, 1.0)
    assert m["accuracy"] == 1.0 and m["abstain_rate"] == 0.0
    assert m["confusion"] == [[1, 0, 0], [0, 1, 0], [0, 0, 2]]
    assert m["ece"] == pytest.approx(0.0, abs=1e-12)
    # equal logits: top probability 1/3 < 0.5 -> every decision abstains
    flat = ev.head_metrics(np.zeros((4, 3)), y, 1.0)
    assert flat["abstain_rate"] == 1.0 and flat["accuracy_not_abstained"] is None
    # confidently wrong: ECE = |0 - 1| = 1; a high temperature makes it 1/3-ish and abstaining
    wrong = np.eye(3)[(y + 1) % 3] * 50.0
    w = ev.head_metrics(wrong, y, 1.0)
    assert w["accuracy"] == 0.0 and w["ece"] == pytest.approx(1.0, abs=1e-9)
    hot = ev.head_metrics(wrong, y, 1e6)
    assert hot["abstain_rate"] == 1.0 and hot["ece"] == pytest.approx(1 / 3, abs=1e-4)


def test_gated_metrics_closed_forms():
    """The gate's call abstains whatever the head says; a right class is counted only where it
    was sent; abstained-or-right is their union."""
    y = np.array([0, 1, 2, 2])
    sure = np.eye(3)[y] * 50.0
    none = ev.gated_metrics(sure, y, 1.0, np.zeros(4, bool))
    assert none == {"n": 4, "sent_right": 1.0, "abstain_rate": 0.0, "abstained_or_right": 1.0}
    wrong = np.eye(3)[(y + 1) % 3] * 50.0
    called = np.array([True, True, False, False])
    g = ev.gated_metrics(wrong, y, 1.0, called)
    assert g["sent_right"] == 0.0 and g["abstain_rate"] == 0.5 and g["abstained_or_right"] == 0.5
    g = ev.gated_metrics(sure, y, 1.0, called)  # right but stopped by the gate: not sent
    assert g["sent_right"] == 0.5 and g["abstained_or_right"] == 1.0
    assert ev.gated_metrics(sure[:0], y[:0], 1.0, called[:0]) == {"n": 0}


def test_eval_streams_are_never_a_splits():
    from exolift.perception.dataset import DatasetConfig, DatasetError, render_split

    cfg = DatasetConfig(n_train=0, n_test=1, seed=0)
    with pytest.raises(DatasetError, match="stream"):
        render_split(cfg, "test", 1, stream=1)


@pytest.mark.parametrize(
    "kw",
    [{"views_per_group": 0}, {"heads": ("vit",)}, {"p_generated": 1.5}, {"seed": -1}],
)
def test_config_refuses_bad_values(kw):
    with pytest.raises(InvalidInputError):
        ev.EvalConfig(**kw)


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--views-per-group", "0"], "--views-per-group"),
        (["--heads", "vit"], "--heads"),
        (["--p-generated", "2"], "--p-generated"),
        (["--detector-views", "-3"], "--detector-views"),
    ],
)
def test_cli_refuses_bad_input_before_any_work(tmp_path, capsys, extra, needle):
    from exolift.experiments.cli import main

    out = tmp_path / "o"
    assert main(["perception", "eval", "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.slow
def test_cli_writes_json_and_markdown_deterministically(tmp_path):
    from exolift.experiments.cli import main

    args = ["perception", "eval", "--views-per-group", "3", "--detector-views", "3"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    a = json.loads((tmp_path / "a" / "eval.json").read_text())
    b = json.loads((tmp_path / "b" / "eval.json").read_text())
    assert a["groups"] == b["groups"] and a["detector"] == b["detector"]
    assert set(a["groups"]) == set(ev.GROUPS)
    md = (tmp_path / "a" / "eval.md").read_text()
    assert all(g in md for g in ev.GROUPS) and "Detector on unseen shell colours" in md
    # the shipped weights have the opacity gate: every group reports it, every head gated
    for g in a["groups"].values():
        if g["crops"]:
            assert 0.0 <= g["opacity_gate"]["called_opaque"] <= 1.0
            assert all("with_gate" in m for m in g["heads"].values())
    assert "With the opacity gate" in md
    # refuses to overwrite its own output without --overwrite
    assert main([*args, "--out", str(tmp_path / "a")]) == 2


# -- the counting model's targets and probabilities (closed forms) -----------------------------


def test_density_targets_spread_each_visible_items_mass_over_its_pixels():
    from exolift.perception.counting import KINDS, density_targets

    m = np.zeros((1, 128, 128), np.uint8)
    m[0, 16:32, 16:32] = 1  # item 0: 16x16 px = 2x2 cells of 8 px
    m[0, 64:72, 64:68] = 2  # item 1: half of one cell
    meta = [
        {
            "items": [
                {"kind": "plate", "mass_kg": 3.0},
                {"kind": "kettlebell", "mass_kg": 2.0},
                {"kind": "dumbbell", "mass_kg": 4.0},  # hidden: no pixel, no mass
            ]
        }
    ]
    dens, kind = density_targets(m, meta)
    assert dens.shape == (1, 16, 16)
    assert dens.sum() == pytest.approx(5.0)
    np.testing.assert_allclose(dens[0, 2:4, 2:4], 0.75)
    assert dens[0, 8, 8] == pytest.approx(2.0)
    assert kind[0, 2, 2] == KINDS.index("plate")
    # half the cell is the kettlebell, half nothing: a tie goes to the lower index (none)
    assert kind[0, 8, 8] == KINDS.index("none")
    assert kind[0, 0, 0] == KINDS.index("none")


def test_class_probabilities_are_the_gaussian_mass_between_the_limits():
    from scipy.stats import norm

    from exolift.perception.counting import class_probabilities

    p = class_probabilities(np.array([2.0, 7.5, 10.0, 12.5, 30.0]), 1.0)
    np.testing.assert_allclose(p.sum(1), 1.0)
    assert p[0].argmax() == 0 and p[2].argmax() == 1 and p[4].argmax() == 2
    assert p[1, 0] == pytest.approx(0.5) and p[3, 2] == pytest.approx(0.5)
    assert p[2, 1] == pytest.approx(norm.cdf(2.5) - norm.cdf(-2.5))
