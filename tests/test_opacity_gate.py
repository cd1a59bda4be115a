"""The opacity gate (perception/opacity.py): its fit against scikit-learn's own, the shipped
gate on freshly rendered held-out boxes, and the pipeline abstaining on an opaque box (and
only there) with the reason logged."""

from __future__ import annotations

import math
import os
import shutil

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from exolift.perception import opacity as op  # noqa: E402
from exolift.perception.dataset import _rig_quat, rig_spec  # noqa: E402
from exolift.perception.pipeline import PerceptionError, VisionPipeline  # noqa: E402
from exolift.sim.boxes import BoxPlacement, load_catalogue  # noqa: E402


def test_gate_probabilities_are_the_fitted_logistic_regression():
    """The stored state reproduces scikit-learn's predict_proba of a pipeline refitted
    independently with the chosen C; the labels of separable classes are recovered."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    rng = np.random.default_rng(3)
    y = rng.random(400) < 0.35
    x = rng.normal(0.0, 1.0, (400, 12)) * rng.uniform(0.5, 4.0, 12) + 5.0
    x[:, 0] = rng.normal(0.0, 1.0, 400) + np.where(y, 2.5, -2.5)  # one informative feature
    state, info = op.fit_gate(x, y, seed=0)
    assert info["C"] in op.C_GRID and info["C_on_grid_bound"] == (
        info["C"] in (op.C_GRID[0], op.C_GRID[-1])
    )
    ref = make_pipeline(StandardScaler(), LogisticRegression(C=info["C"], max_iter=5000)).fit(x, y)
    p = op._p_opaque(state, x)
    np.testing.assert_allclose(p, ref.predict_proba(x)[:, 1], atol=1e-5)  # float32 storage
    assert ((p >= 0.5) == y).mean() > 0.97
    with pytest.raises(Exception, match="both labels"):
        op.fit_gate(x, np.zeros(400, bool))


def _rig(type_id: str):
    cat = load_catalogue()
    layout = cat.layouts_for(15.0, held_out=True)[0]
    model = rig_spec(boxes=[BoxPlacement("h", type_id, layout, (1.6, 0.0))]).compile()
    data = mujoco.MjData(model)
    data.mocap_quat[0] = _rig_quat(0.0, math.radians(5), 0.0)
    return model, data


#: The domain-randomised detector head: the shipped one finds no opaque box in this rig (its
#: recall on the held-out opaque colour is 0.15, docs/perception.md); the gate needs a track.
DETECTOR = "dr"


def _walk_up(pipe, model, data):
    """Walk up to the box at 1 m/s from 2.6 m (as test_perception_models' latch test)."""
    for k in range(151):
        t = k * 0.01
        data.mocap_pos[0] = (-1.0 + min(t, 1.2), 0.0, 0.9)
        mujoco.mj_forward(model, data)
        pipe.update(t, data, target_box="box_h", box_released=False)
    return pipe.decisions


@pytest.mark.parametrize(
    ("type_id", "opaque"),
    [("opaque_yellow_tote", True), ("opaque_red_crate", True), ("clear_wide_60l", False)],
)
def test_pipeline_abstains_on_an_opaque_box_and_only_there(type_id, opaque):
    """The opaque boxes' decisions abstain because the gate calls them opaque (the yellow tote
    a held-out type, its colour in no training view; the red crate a training type); the
    held-out translucent box's decision is not stopped by it."""
    model, data = _rig(type_id)
    with VisionPipeline(model, latency_s=0.0, seed=0, detector=DETECTOR) as p:
        (d,) = _walk_up(p, model, data)
    assert d["seen_box"] == "box_h" and d["frames_averaged"] >= 2
    assert (d["p_opaque"] >= 0.5) == opaque and d["opacity_threshold"] == op.OPACITY_THRESHOLD
    if opaque:
        assert d["abstained"] and d["abstain_reason"] == "opaque" and d["predicted_class"] == -1
    else:
        assert d["abstain_reason"] != "opaque"
        assert d["abstained"] == (d["abstain_reason"] == "low_confidence")


def test_with_a_paper_head_the_gate_reads_the_classifiers_backbone():
    """head = "cnn": the gate's P(opaque) comes from the taps of the classifier's own backbone
    pass, equal to the gate run on the crop by itself."""
    model, data = _rig("opaque_yellow_tote")
    seen = []
    with VisionPipeline(model, latency_s=0.0, seed=0, detector=DETECTOR, head="cnn") as p:
        real = p._classify

        def spy(*a):
            out = real(*a)
            seen.append((out[1], p._p_opaque))
            return out

        p._classify = spy
        (d,) = _walk_up(p, model, data)
    assert d["abstained"] and d["abstain_reason"] == "opaque"
    gate = op.OpacityGate()
    alone = [float(gate(crop[None])[0]) for crop, _ in seen]
    np.testing.assert_allclose([q for _, q in seen], alone, atol=1e-6)
    n = d["frames_averaged"]
    assert d["p_opaque"] == pytest.approx(np.mean(alone[-n:]), abs=1e-6)


def test_without_the_gate_the_opaque_box_gets_the_heads_guess():
    model, data = _rig("opaque_yellow_tote")
    with VisionPipeline(model, latency_s=0.0, seed=0, detector=DETECTOR, opacity_gate=False) as p:
        (d,) = _walk_up(p, model, data)
    assert d["p_opaque"] is None and d["abstain_reason"] != "opaque"
    assert p.gate is None


def test_a_weights_folder_without_the_gate_is_refused_naming_the_fix(tmp_path):
    from exolift.perception.models import default_weights_dir

    folder = tmp_path / "w"
    shutil.copytree(default_weights_dir(), folder)
    (folder / op.OPACITY_WEIGHTS).unlink()
    model, _ = _rig("opaque_yellow_tote")
    with pytest.raises(PerceptionError, match="opacity_gate.pt.*opacity_gate = false"):
        VisionPipeline(model, weights=folder)
    VisionPipeline(model, weights=folder, opacity_gate=False).close()  # off: not needed


def test_shipped_gate_on_fresh_held_out_crops():
    """Freshly rendered close-range crops of the held-out types (seed 2027, not the recorded
    evaluation's 42): the opaque type is called opaque and the translucent ones are not.
    Floors below opacity.json's figures (recall 0.99, translucent called opaque 0.016 on 396
    crops) so that a small sample passes reliably."""
    out = op.render("eval", 2027, 60)
    metas = out["crop_meta"]
    gate = op.OpacityGate()
    p = gate(out["crops"])
    m = op.gate_metrics(p, metas, gate.threshold)
    assert m["crops"] >= 30 and 0 < sum(not x["translucent"] for x in metas) < len(metas)
    assert m["opaque_recall"] >= 0.9 and m["translucent_called_opaque"] <= 0.1


def test_cli_refuses_missing_data_and_an_existing_prefix_in_one_line(tmp_path, capsys):
    out = tmp_path / "w"
    assert (
        op.main(
            [
                "train",
                "--data",
                str(tmp_path / "none"),
                "--eval",
                str(tmp_path / "e"),
                "--out",
                str(out),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "none.npz" in err and "render it first" in err
    assert not out.exists()
    (tmp_path / "taken.npz").write_bytes(b"")
    assert (
        op.main(
            [
                "render",
                "--split",
                "eval",
                "--seed",
                "1",
                "--views",
                "1",
                "--out",
                str(tmp_path / "taken"),
            ]
        )
        == 2
    )
    assert "exists; choose a new prefix" in capsys.readouterr().err
    assert (tmp_path / "taken.npz").read_bytes() == b""  # not overwritten


def test_record_sum_replaces_the_files_line_and_keeps_the_others(tmp_path):
    import hashlib

    from exolift.perception.models import read_sums, record_sum

    (tmp_path / "SHA256SUMS").write_text(f"{'a' * 64}  other.pt\n{'b' * 64}  gate.pt\n")
    (tmp_path / "gate.pt").write_bytes(b"new weights")
    digest = record_sum(tmp_path / "gate.pt")
    assert digest == hashlib.sha256(b"new weights").hexdigest()
    assert read_sums(tmp_path) == {"other.pt": "a" * 64, "gate.pt": digest}


def test_render_and_train_write_a_gate_that_loads_checksummed(tmp_path):
    """The module's two commands end to end on a small render: the folder gets the weights,
    their SHA256SUMS line and opacity.json; OpacityGate loads them and reproduces the
    recorded held-out figures."""
    for split, seed, views in (("train", 41, 80), ("eval", 42, 12)):
        assert (
            op.main(
                [
                    "render",
                    "--split",
                    split,
                    "--seed",
                    str(seed),
                    "--views",
                    str(views),
                    "--out",
                    str(tmp_path / split),
                ]
            )
            == 0
        )
    out = tmp_path / "w"
    assert (
        op.main(
            [
                "train",
                "--data",
                str(tmp_path / "train"),
                "--eval",
                str(tmp_path / "eval"),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    gate = op.OpacityGate(out)
    meta = gate.meta["eval_held_out_types"]
    crops, metas = op._load(tmp_path / "eval")
    again = op.gate_metrics(gate(crops), metas, gate.threshold)
    for key in ("crops", "opaque_recall", "translucent_called_opaque"):
        assert again[key] == pytest.approx(meta[key])
    for t, row in meta["per_type"].items():
        assert again["per_type"][t] == pytest.approx(row, abs=1e-6)  # (float32 weights)
    assert gate.meta["fit"]["train_crops"] > 0 and 0 < gate.meta["fit"]["train_opaque"]
