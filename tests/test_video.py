"""Trial videos (experiments/video.py): h264 mp4 read back, and --video changes no result."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from exolift.experiments.media.video import (  # noqa: E402
    CLASS_COLORS,
    VideoError,
    decision_at,
    draw_inset,
    frame_indices,
    write_video,
)
from exolift.perception.hipview import HipDetections as InsetDetections  # noqa: E402

CONFIG = """
[motion]
cycles = 1
duration_s = 8.0

[perception]
mode = "oracle"

[trial]
video_fps = 15
video_size = [320, 240]
"""
FPS = 15  # frame rate and size set through the config (the defaults are 30 fps, 640x480)
SIZE = (320, 240)


@pytest.fixture(scope="module")
def trials(tmp_path_factory):
    """The same short trial (seed 3) through `exolift trial`, with and without --video."""
    from exolift.experiments.cli import main

    root = tmp_path_factory.mktemp("video")
    cfg = root / "short.toml"
    cfg.write_text(CONFIG)
    common = [
        "trial",
        "--protocol",
        "baseline",
        "--condition",
        "low",
        "--payload-kg",
        "5",
        "--seed",
        "3",
        "--config",
        str(cfg),
    ]
    assert main([*common, "--video", "--out", str(root / "with")]) == 0
    assert main([*common, "--out", str(root / "without")]) == 0
    return root / "with", root / "without"


def test_video_reads_back_h264_with_right_frames(trials):
    import imageio.v2 as imageio

    path = trials[0] / "video.mp4"
    assert path.is_file()
    summary = json.loads((trials[0] / "summary.json").read_text())
    duration = 8.0
    with imageio.get_reader(path, format="FFMPEG") as reader:
        meta = reader.get_meta_data()
        frames = [f for f in reader]
    assert meta["codec"] == "h264"
    assert meta["fps"] == pytest.approx(FPS)
    assert abs(len(frames) - duration * FPS) <= 1
    assert frames[0].shape == (SIZE[1], SIZE[0], 3)
    # the frames change over the trial (the subject moves) and are not blank
    assert np.std(frames[0]) > 10
    assert np.mean(np.abs(frames[0].astype(int) - frames[len(frames) // 2].astype(int))) > 1
    assert summary["protocol"] == "baseline"


def test_same_seed_same_metrics_with_and_without_video(trials):
    with_v, without = (json.loads((d / "summary.json").read_text()) for d in trials)
    assert with_v["metrics"] == without["metrics"]
    assert with_v["controller"] == without["controller"]
    assert with_v["grasps"] == without["grasps"]
    assert not (trials[1] / "video.mp4").exists()


def test_frame_indices_cover_the_trial():
    t = np.arange(1600) / 200.0
    ft, idx = frame_indices(t, 30.0)
    assert len(ft) == 240 and idx[0] == 0 and idx[-1] <= 1599
    assert np.all(np.abs(t[idx] - ft) <= 0.5 / 200 + 1e-12)


def test_bad_settings_are_one_line_errors():
    with pytest.raises(VideoError, match="size"):
        write_video("x.mp4", {}, size=(641, 480))
    with pytest.raises(VideoError, match="fps"):
        write_video("x.mp4", {}, fps=0)
    with pytest.raises(VideoError, match="detections"):
        write_video("x.mp4", {}, detections="yolo")


def test_inset_draws_selected_and_decided_boxes():
    rgb = np.zeros((180, 320, 3), np.uint8)
    det = InsetDetections(
        boxes=np.array([[10, 20, 60, 80], [150, 40, 220, 120]], float),
        scores=np.ones(2),
        names=["box_b0", "box_b1"],
        distance_m=np.array([3.0, 1.5]),
        selected=1,
        trigger=True,
        source="truth",
    )
    out = draw_inset(rgb, det, None)
    assert tuple(out[40, 150]) == (255, 230, 0)  # selected: yellow outline
    decisions = [{"box": "box_b1", "predicted_class": 2, "true_class": 1, "decided_at_s": 1.0}]
    assert decision_at(decisions, 0.5, 2) is None and decision_at(decisions, 1.2, -1) is None
    dec = decision_at(decisions, 1.2, 2)
    out = draw_inset(rgb, det, dec)
    assert tuple(out[40, 150]) == CLASS_COLORS[2]  # decided: colour of the predicted class


def test_inset_shows_confident_boxes_and_the_decision_once():
    """Low-confidence detections are not drawn; a decision lands on one box, never on every
    detection matched to the decided box; only the selected and the decided box have labels."""
    from exolift.experiments.media.video import SEEN_COLOR, inset_annotations
    from exolift.perception.selection import CONFIDENCE_THRESHOLD

    det = InsetDetections(
        boxes=np.array(
            [
                [10, 20, 60, 80],
                [12, 22, 58, 78],
                [150, 40, 220, 120],
                [240, 40, 300, 100],
                [100, 100, 120, 120],
            ],
            float,
        ),
        scores=np.array([0.9, 0.95, 0.8, 0.7, 0.05]),
        names=["box_b0", "box_b0", "box_b1", "box_b2", "box_b1"],
        distance_m=np.array([3.0, 3.0, 1.5, 2.5, 1.4]),
        selected=2,
        trigger=True,
        source="detector",
    )
    assert det.scores[4] < CONFIDENCE_THRESHOLD
    dec = {"box": "box_b0", "predicted_class": 1, "true_class": 1, "decided_at_s": 1.0}
    ann = inset_annotations(det, dec)
    assert len(ann) == 4  # the 0.05 detection is gone
    decided = [a for a in ann if a[1] == CLASS_COLORS[1]]
    assert len(decided) == 1 and decided[0][0] == (12, 22, 58, 78)  # the better of the two b0
    assert decided[0][3] == "medium (true medium)"
    labelled = [a for a in ann if a[3]]
    assert [a[3] for a in labelled] == ["medium (true medium)", "selected 1.5 m TRIGGER"]
    assert sum(a[1] == SEEN_COLOR for a in ann) == 2
    # the decision on the selected box: one annotation, in the class colour
    ann = inset_annotations(det, {**dec, "box": "box_b1"})
    assert [a[0] for a in ann if a[1] == CLASS_COLORS[1]] == [(150, 40, 220, 120)]
    abst = inset_annotations(det, {**dec, "abstained": True})
    assert [a[3] for a in abst if a[3] == "abstained"] == ["abstained"]
