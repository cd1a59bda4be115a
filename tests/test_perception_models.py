"""The shipped weights: checksums, accuracy floors on freshly rendered held-out data, the
vision pipeline end to end, determinism, and the command line."""

from __future__ import annotations

import hashlib
import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from exolift.perception.dataset import DatasetConfig, _rig_quat, render_split, rig_spec  # noqa: E402
from exolift.perception.detector import average_precision  # noqa: E402
from exolift.perception.models import load_models  # noqa: E402
from exolift.perception.pipeline import VisionPipeline, default_weights_dir  # noqa: E402
from exolift.sim.boxes import BoxPlacement, load_catalogue  # noqa: E402

# Floors stated in docs/perception.md, set below the figures measured on the full held-out
# split so that a small fresh sample passes reliably.
# Measured on this fixture (seed 12345): AP50 0.730; CNN-head accuracy 0.463 on 41 crops
# (close-range views now 1.2-2.3 m; the previous weights: 0.512 on the same crops, 0.444 on the
# old fixture's 36). The floor is unchanged: the new heads are not better on held-out boxes.
AP50_FLOOR = 0.60
CLASSIFIER_FLOOR = 0.40  # chance is 1/3; held-out classification is barely above it


@pytest.fixture(scope="module")
def heldout():
    cfg = DatasetConfig(
        n_train=0, n_test=32, views_per_scene=8, n_train_close=0, n_test_close=24, seed=12345
    )
    return render_split(cfg, "test", 32)


def test_shipped_weights_match_their_checksums():
    folder = default_weights_dir()
    lines = (folder / "SHA256SUMS").read_text().split("\n")
    sums = dict(reversed(line.split("  ")) for line in lines if line.strip())
    shipped = {"detector_head.pt", "classifier_cnn.pt", "classifier_attention.pt"}
    # issue 13: the counting model, a detector head trained on domain-randomised frames and
    # the opacity gate ship beside them, in new files
    extra = {"counting_density.pt", "detector_head_dr.pt", "opacity_gate.pt"}
    assert shipped <= set(sums) <= shipped | extra
    for name, digest in sums.items():
        assert hashlib.sha256((folder / name).read_bytes()).hexdigest() == digest
    assert (folder / "COMMAND.txt").read_text().startswith("exolift perception train")


@pytest.mark.slow
def test_shipped_detector_meets_ap_floor_on_fresh_heldout(heldout):
    torch.set_num_threads(2)
    det, _ = load_models()
    dets = [det(f) for f in heldout["frames"]]
    gts = [np.array([b["bbox"] for b in lab["boxes"]]).reshape(-1, 4) for lab in heldout["labels"]]
    ign = [
        np.array(
            [not (np.isfinite(b["depth_m"]) and b["depth_m"] <= 4.0) for b in lab["boxes"]], bool
        )
        for lab in heldout["labels"]
    ]
    ap = average_precision(dets, gts, ignore=ign)
    print(f"held-out AP50 in range {ap:.3f}")
    assert ap >= AP50_FLOOR, ap


@pytest.mark.slow
def test_shipped_classifier_beats_chance_on_fresh_heldout(heldout):
    from exolift.perception.classifier import geom_features

    _, cls = load_models(head="cnn")
    meta = heldout["crop_meta"]
    assert len(meta) >= 20
    g = geom_features(
        [m["width_m"] for m in meta], [m["height_m"] for m in meta], [m["depth_m"] for m in meta]
    )
    pred = cls.predict(heldout["crops"], g).argmax(1)
    acc = float(np.mean(pred == np.array([m["payload_class"] for m in meta])))
    print(f"held-out classifier accuracy {acc:.3f} on {len(meta)} crops")
    assert acc >= CLASSIFIER_FLOOR, acc


def test_rendering_is_deterministic_with_a_seed():
    cfg = DatasetConfig(n_train=4, n_test=0, views_per_scene=4, n_train_close=0, seed=9)
    a = render_split(cfg, "train", 4)
    b = render_split(cfg, "train", 4)
    np.testing.assert_array_equal(a["frames"], b["frames"])
    np.testing.assert_array_equal(a["depth_q"], b["depth_q"])
    assert a["labels"] == b["labels"]


def _box_ahead_rig():
    cat = load_catalogue()
    place = BoxPlacement("h", "clear_wide_60l", cat.layouts_for(15.0, held_out=True)[0], (1.6, 0.0))
    model = rig_spec(boxes=[place]).compile()
    data = mujoco.MjData(model)
    data.mocap_pos[0] = (0.0, 0.0, 0.9)
    data.mocap_quat[0] = _rig_quat(0.0, math.radians(5), 0.0)
    mujoco.mj_forward(model, data)
    return model, data


def test_a_box_whose_centre_is_out_of_the_frame_is_matched_by_its_outline():
    """Scoring: walked up to 0.8 m, the box's centre projects below the frame (v > 180) and a
    detection of its visible part contains no centre; it is still that box (its clipped
    outline overlaps the detection with IoU >= 0.5), and a detection elsewhere is no box."""
    from exolift.perception.detector import iou
    from exolift.perception.hipview import (
        MATCH_IOU,
        box_geoms,
        box_outline,
        match_detections,
        scene_boxes,
    )
    from exolift.perception.sensors import HipSensors

    model, data = _box_ahead_rig()
    data.mocap_pos[0] = (0.8, 0.0, 0.9)
    mujoco.mj_forward(model, data)
    sensors = HipSensors(model)
    boxes = scene_boxes(model)
    centre = sensors.project_rgb(sensors.to_rgb_camera(data, data.xpos[boxes["box_h"]][None]))
    assert centre[0, 1] > sensors.rgb_size[1]  # below the frame
    outline = box_outline(sensors, data, box_geoms(model, boxes)["box_h"])
    seen = outline + np.array([6.0, 5.0, -6.0, -2.0])  # the detector's box of what is seen
    assert iou(outline, seen) >= MATCH_IOU
    far = np.array([0.0, 0.0, 40.0, 40.0])
    assert match_detections(sensors, data, boxes, np.array([seen, far])) == ["box_h", None]


def test_paper_selection_decides_on_the_box_ahead_at_once():
    model, data = _box_ahead_rig()
    with VisionPipeline(model, latency_s=0.1, seed=0, selection="paper") as p:
        classes = [
            p.update(k * 0.01, data, target_box="box_h", box_released=False) for k in range(31)
        ]
        assert p.last_frame is not None and p.last_frame["rgb"].shape == (180, 320, 3)
    assert p.frames_processed == 1  # latched on the first frame
    assert classes[9] == -1 and classes[10] >= 0  # arrives after exactly 100 ms
    d = p.decisions[0]
    assert d["seen_box"] == "box_h" and d["true_class"] == 2
    assert set(d) >= {"box_id", "true_class", "predicted_class", "decided_at_s"}


def test_vision_pipeline_latches_only_on_a_sustained_approach():
    model, data = _box_ahead_rig()
    # standing still 1.6 m from the box: no approach, no latch
    with VisionPipeline(model, latency_s=0.1, seed=0) as p:
        classes = [
            p.update(k * 0.01, data, target_box="box_h", box_released=False) for k in range(61)
        ]
    assert p.frames_processed == 7 and not p.decisions and set(classes) == {-1}
    # walking up to it at 1 m/s from 2.6 m: the decision comes once the depth has fallen
    # over three frames inside the 2 m latch range, 100 ms after that frame
    with VisionPipeline(model, latency_s=0.1, seed=0) as p:
        for k in range(151):
            t = k * 0.01
            data.mocap_pos[0] = (-1.0 + min(t, 1.2), 0.0, 0.9)
            mujoco.mj_forward(model, data)
            p.update(t, data, target_box="box_h", box_released=False)
    d = p.decisions[0]
    assert d["seen_box"] == "box_h" and d["true_class"] == 2  # (it may abstain: held-out box)
    assert d["decided_at_s"] == pytest.approx(d["frame_t_s"] + 0.1)
    assert d["distance_m"] < 2.0 + 0.05  # latched inside the latch range


def test_cli_help_and_bad_input(tmp_path, capsys):
    from exolift.experiments.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["perception", "train", "--help"])
    assert exc.value.code == 0
    assert (
        main(["perception", "eval", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "o")])
        == 2
    )
    err = capsys.readouterr().err
    assert "exolift: error:" in err and "perception dataset" in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    ("train_crops", "test_crops", "frames", "words"),
    [
        (5, 0, 4, ("test split has no classifier crops", "--n-test N")),
        (0, 5, 4, ("training split has no classifier crops", "--n-train N")),
        (5, 5, 0, ("no training frames for the detector", "--detector-from")),
    ],
)
def test_cli_train_refuses_data_it_cannot_train_on_before_training(
    tmp_path, capsys, monkeypatch, train_crops, test_crops, frames, words
):
    """A split without what training needs is refused in one line, exit 2, before any epoch
    (an empty test split used to fail after the detector's epochs, losing them)."""
    from exolift.experiments.cli import main
    from exolift.perception import train as tr

    def split(crops, rgb):
        return {"crops": np.zeros((crops, 128, 128, 3), np.uint8), "rgb": np.zeros((rgb, 4, 4, 3))}

    monkeypatch.setattr(
        tr, "load_data", lambda _: (split(train_crops, frames), split(test_crops, 1))
    )
    monkeypatch.setattr(tr, "train_detector", lambda *a, **k: pytest.fail("training started"))
    monkeypatch.setattr(tr, "train_classifiers", lambda *a, **k: pytest.fail("training started"))
    out = tmp_path / "w"
    assert main(["perception", "train", "--data", str(tmp_path / "d"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and str(tmp_path / "d") in err
    assert all(w in err for w in words), err
    assert not out.exists()


# image boxes of three scripted detections: left of the image, centre, right (320 x 180)
_SCRIPTED = {
    "A": [10.0, 60.0, 70.0, 110.0],
    "A2": [10.0, 120.0, 70.0, 170.0],  # A's column, lower in the image: A seen nearer
    "B": [130.0, 60.0, 190.0, 110.0],
    "C": [250.0, 60.0, 310.0, 110.0],
}


def _scripted_pipeline(monkeypatch, frames):
    """A VisionPipeline whose frames are scripted: ``frames`` is a list of {name: depth_m}
    (the detections of that frame at full confidence), classification a fixed, sure class
    per box (A light, B heavy, C medium); returns the decisions (seen box, class, frame)."""
    model, data = _box_ahead_rig()
    classes = {"A": 0, "A2": 0, "B": 2, "C": 1}
    with VisionPipeline(model, latency_s=0.0, seed=0, head="cnn") as p:
        script = iter(frames)

        def sense(_data):
            f = next(script)
            boxes = np.array([_SCRIPTED[n] for n in f]).reshape(-1, 4)
            dist = np.array(list(f.values()), dtype=float)
            return (
                np.zeros((180, 320, 3), np.uint8),
                None,
                boxes,
                np.ones(len(f)),
                dist,
                np.zeros(len(f), bool),
            )

        def name_of(box):
            return next(n for n, b in _SCRIPTED.items() if np.allclose(b, box))

        def classify(_data, box, _d):
            p.frame_kinds[-1] = "classified"
            return np.eye(3)[classes[name_of(box)]], None

        monkeypatch.setattr(p, "sense", sense)
        monkeypatch.setattr(p, "_classify", classify)
        monkeypatch.setattr(p, "_match", lambda _data, box: name_of(box))
        for k in range(len(frames)):
            p.update(0.1 * k, data, target_box=None, box_released=False)
    _scripted_pipeline.refinds = p.refinds
    return [(d["seen_box"], d["predicted_class"], round(d["frame_t_s"], 1)) for d in p.decisions]


def test_a_box_found_late_is_decided_on_even_when_it_is_near_already(monkeypatch):
    """A latched (a neighbour, while the target went undetected), then lost; the target B is
    found at 1.76 m and tracked to 1.47 m: once its approach is sustained (4 frames), it is
    decided on, although it is nearer than FINAL_DEPTH_M by then (the rule used to look at
    the selected box's depth and kept A's decision: 6 of 54 lifts of a campaign)."""
    from exolift.perception.pipeline import FINAL_DEPTH_M

    approach_a = [{"A": d} for d in (2.4, 2.3, 2.2, 2.1, 1.96)]
    target_b = [{"B": d} for d in (1.76, 1.66, 1.57, 1.47, 1.38, 1.3)]
    assert target_b[3]["B"] < FINAL_DEPTH_M
    got = _scripted_pipeline(monkeypatch, approach_a + target_b)
    assert got == [("A", 0, 0.4), ("B", 2, 0.8)]


def test_the_latched_box_found_again_after_a_gap_is_not_decided_on_again(monkeypatch):
    """A latched at 1.96 m, then undetected for 4 frames (the track dropped), then found again
    nearer, lower in the image (no overlap with its last detection) but at its heading: the
    same box, so no second decision (the recorded trial's third decision, on the latched box
    cut by the image's bottom edge, was this); B found after the same gap, 37 deg off, is
    decided on."""
    approach_a = [{"A": d} for d in (2.4, 2.3, 2.2, 2.1, 1.96)]
    gap = [{}] * 4
    again = [{"A2": d} for d in (1.6, 1.5, 1.4, 1.3, 1.2)]
    assert _scripted_pipeline(monkeypatch, approach_a + gap + again) == [("A", 0, 0.4)]
    assert _scripted_pipeline.refinds == 1
    other = [{"B": d} for d in (1.6, 1.5, 1.4, 1.3, 1.2)]
    got = _scripted_pipeline(monkeypatch, approach_a + gap + other)
    assert got == [("A", 0, 0.4), ("B", 2, 1.2)] and _scripted_pipeline.refinds == 0
    # a box at A's heading but farther than A was (2.4 m, A last at 1.96 m): another box
    far = [{"A2": d} for d in (2.4, 2.3, 2.2, 2.1, 1.96, 1.9)]
    got = _scripted_pipeline(monkeypatch, approach_a + gap + far)
    assert got == [("A", 0, 0.4), ("A2", 0, 1.3)] and _scripted_pipeline.refinds == 0


def test_the_decision_is_final_once_the_latched_box_is_near(monkeypatch):
    """B latched at 1.96 m and followed to 1.4 m: final. A neighbour C then approached (B
    lost from view at the box) is not decided on."""
    target_b = [{"B": d} for d in (2.3, 2.2, 2.1, 1.96, 1.8, 1.6, 1.4)]
    neighbour_c = [{"C": d} for d in (1.9, 1.8, 1.7, 1.6, 1.5)]
    got = _scripted_pipeline(monkeypatch, target_b + neighbour_c)
    assert got == [("B", 2, 0.3)]
