"""The vision pipeline's per-frame savings (issue 15 item 5) leave every decision unchanged.

Each saving in :data:`perception.pipeline.SPEEDUPS` can be switched off (``speedups=()`` is
the pipeline as before), so both paths run here on the same states and are compared frame by
frame: the in-force class, the selected detection and its trigger, and the decisions (class,
time, box). The states are (a) recorded from a closed-loop validation trial with vision
(mean subject, seed 0; ``tests/perception_speed_states.npz``, written by
``python -m tests.test_perception_speed OUT.npz``, see :func:`record`) and (b) random camera
poses in the dataset's camera rig. The frustum test is checked against a segmentation render
(no box pixel in any frame it skips) and against the detector (no selectable detection in a
frame it skips); the in-place ToF model against the original one, bit for bit.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from exolift.perception.sensors import TOF_SIZE, HipSensors, ToFModel  # noqa: E402

STATES = Path(__file__).with_name("perception_speed_states.npz")
#: the head the states' decisions were recorded with (the default then; the replay is about
#: the per-frame savings, which leave every head's decisions alone)
HEAD = "cnn"


# ------------------------------------------------------------------------------ ToF model
@pytest.mark.parametrize(
    "tof",
    [
        ToFModel(),
        ToFModel(bits=0),
        ToFModel(noise_std_m=0.0),
        ToFModel(range_m=2.5, noise_std_m=0.05, noise_clip_m=0.03, bits=12),
    ],
)
def test_in_place_tof_equals_the_original_bit_for_bit(tof):
    rng = np.random.default_rng(3)
    d = rng.uniform(-0.1, 6.0, (TOF_SIZE[1], TOF_SIZE[0])).astype(np.float32)
    d[0, :4] = [np.inf, tof.range_m, np.nextafter(np.float32(tof.range_m), np.float32(9)), 0.0]
    a_rng, b_rng = np.random.default_rng(11), np.random.default_rng(11)
    work = np.empty(d.shape)
    for _ in range(3):  # the generators stay in step frame after frame
        ref = tof.apply(d, a_rng)
        z = b_rng.standard_normal(d.shape) if tof.noise_std_m > 0 else None
        got = tof.apply_unit_noise(d, z, work)
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, ref)
    assert a_rng.bit_generator.state == b_rng.bit_generator.state


def test_in_place_tof_refuses_missing_noise_in_one_line():
    from exolift.perception.sensors import SensorError

    with pytest.raises(SensorError, match="unit_noise must be standard normals") as e:
        ToFModel().apply_unit_noise(np.ones((4, 4)), None)
    assert "\n" not in str(e.value)


# ------------------------------------------------------------------------------ camera rig
def _rig(n_boxes: int = 3, seed: int = 0):
    from exolift.perception.dataset import rig_spec
    from exolift.sim.boxes import BoxPlacement, load_catalogue

    cat = load_catalogue()
    rng = np.random.default_rng(seed)
    types = sorted(cat.box_types)
    places = []
    for i in range(n_boxes):
        t = types[i % len(types)]
        lay = cat.layouts_for(5.0 + 5.0 * (i % 3), held_out=False)[0]
        xy = rng.uniform(-3.0, 3.0, 2)
        places.append(BoxPlacement(f"r{i}", t, lay, (float(xy[0]), float(xy[1]))))
    model = rig_spec(boxes=places).compile()
    return model, mujoco.MjData(model)


def _pose(model, data, rng) -> None:
    """A random pose of the camera rig: anywhere over the floor, any yaw, pitch and roll
    within the mount's range and beyond (-20..60 deg down, +-15 deg)."""
    from exolift.perception.dataset import _rig_quat

    data.mocap_pos[0] = (*rng.uniform(-4.0, 4.0, 2), rng.uniform(0.6, 1.2))
    data.mocap_quat[0] = _rig_quat(
        rng.uniform(-math.pi, math.pi),
        math.radians(rng.uniform(-20.0, 60.0)),
        math.radians(rng.uniform(-15.0, 15.0)),
    )
    mujoco.mj_forward(model, data)


def test_in_place_sensor_frames_equal_read_and_keep_the_noise_in_step():
    model, data = _rig()
    rng = np.random.default_rng(5)
    with HipSensors(model, seed=7) as a, HipSensors(model, seed=7) as b:
        for k in range(6):
            _pose(model, data, rng)
            _, ref = a.read(data)
            b.draw_tof_noise()
            if k % 2:  # frames whose depth is not rendered leave the later noise unchanged
                np.testing.assert_array_equal(b.tof_frame(data), ref)
        assert a.rng.bit_generator.state == b.rng.bit_generator.state


def test_frustum_skip_never_hides_a_box_pixel():
    """Over random poses: every frame with a pixel of a box (segmentation render) is one the
    frustum test keeps; and it does skip frames (a test that never skips proves nothing)."""
    from exolift.perception.pipeline import VisionPipeline

    model, data = _rig(n_boxes=4, seed=1)
    rng = np.random.default_rng(2)
    box_bodies = {b for b in range(model.nbody) if model.body(b).name.startswith("box_")}
    kept = skipped = seen_frames = 0
    with (
        VisionPipeline(model, seed=0) as p,
        HipSensors(model, seed=0, segmentation=True) as s,
    ):
        for _ in range(300):
            _pose(model, data, rng)
            seg = s.segment(data)
            seen = np.isin(model.body_rootid[np.maximum(seg, 0)], list(box_bodies)) & (seg >= 0)
            in_view = p.boxes_in_view(data)
            assert in_view or not seen.any()
            seen_frames += bool(seen.any())
            kept += in_view
            skipped += not in_view
    assert skipped >= 30 and kept >= 30 and seen_frames >= 30


def test_frustum_skip_only_skips_frames_where_the_detector_selects_nothing():
    """Over random poses of the rig: where the frustum test skips, the full path (render,
    detect, depth, select) selects no detection."""
    from exolift.perception.pipeline import VisionPipeline

    model, data = _rig(n_boxes=4, seed=1)
    rng = np.random.default_rng(4)
    checked = 0
    with VisionPipeline(model, seed=0, speedups=()) as full:
        for _ in range(400):
            _pose(model, data, rng)
            if full.boxes_in_view(data):
                continue
            rgb, _, boxes, scores, dist, cut = full.sense(data)
            ok = (np.asarray(scores) >= full.threshold) & np.isfinite(dist)
            assert not ok.any(), (boxes, scores, dist)
            checked += 1
            if checked >= 60:
                break
    assert checked >= 60


def test_speedups_refuse_unknown_names_in_one_line():
    from exolift.perception.pipeline import PerceptionError, VisionPipeline

    model, _ = _rig(n_boxes=1)
    with pytest.raises(PerceptionError, match="speedups = 'warp'") as e:
        VisionPipeline(model, speedups=("lazy_depth", "warp"))
    assert "\n" not in str(e.value) and "hide_tendons" in str(e.value)


# ------------------------------------------------------------------ recorded trial states
def _recorded():
    from exolift.experiments.trial.engine import Trial
    from exolift.experiments.trial.spec import TrialSpec

    z = np.load(STATES)
    rec = {k: z[k] for k in z.files}
    spec = TrialSpec(protocol="validation", condition="adaptive", seed=int(rec["trial_seed"]))
    model = Trial(spec).model
    assert model.nq == rec["qpos"].shape[1], (
        f"{STATES.name} was recorded for nq={rec['qpos'].shape[1]}, the scene has nq="
        f"{model.nq}; record it again: python -m tests.test_perception_speed {STATES}"
    )
    return model, rec


def _lockstep(model, rec, rows: int):
    """Both paths (speedups=() and the default) over the first ``rows`` recorded states;
    per update: the class in force, the selected detection, its trigger, the decisions."""
    from exolift.perception.hipview import set_state
    from exolift.perception.pipeline import VisionPipeline

    data = mujoco.MjData(model)
    seed = int(rec["seed"])
    with (
        VisionPipeline(model, latency_s=0.1, seed=seed, speedups=(), head=HEAD) as old,
        VisionPipeline(model, latency_s=0.1, seed=seed, head=HEAD) as new,
    ):
        for i in range(rows):
            set_state(model, data, rec["qpos"][i])
            target = str(rec["target"][i]) or None
            kw = dict(target_box=target, box_released=bool(rec["released"][i]))
            t = float(rec["t"][i])
            assert old.update(t, data, **kw) == new.update(t, data, **kw), t
            lo, ln = old.last_frame, new.last_frame
            assert (lo is None) == (ln is None)
            if lo is not None:
                assert (lo["selected"], lo["trigger"]) == (ln["selected"], ln["trigger"]), t
                if lo["selected"] >= 0:
                    np.testing.assert_allclose(
                        ln["boxes"][ln["selected"]], lo["boxes"][lo["selected"]], atol=1e-3
                    )
            assert len(old.decisions) == len(new.decisions), t
    keys = ("box_id", "seen_box", "predicted_class", "decided_at_s", "frame_t_s", "abstained")
    dec_old = [tuple(d[k] for k in keys) for d in old.decisions]
    assert [tuple(d[k] for k in keys) for d in new.decisions] == dec_old
    for a, b in zip(old.decisions, new.decisions, strict=True):
        np.testing.assert_allclose(b["probabilities"], a["probabilities"], atol=1e-6)
    return old, new


@pytest.mark.slow  # 33-41 s on the shared 2-core machine (the scene, two pipelines, 62 frames)
def test_recorded_first_approach_decides_alike_on_both_paths():
    """The first 3 s of the trial: the approach to the first box and its latch (frame 2.7 s,
    heavy, decided 2.8 s in the closed loop)."""
    model, rec = _recorded()
    old, new = _lockstep(model, rec, 31)
    first = old.decisions[0]
    assert (first["seen_box"], first["predicted_class"]) == (str(rec["dec_seen"][0]), 2)
    assert first["decided_at_s"] == pytest.approx(float(rec["dec_t"][0]))


@pytest.mark.slow
def test_recorded_thirty_seconds_decide_alike_and_as_in_the_closed_loop():
    """30 s of the trial (two approaches, two lifts): both paths take the closed loop's
    decisions; the fast path skips frames and leaves out depth renders."""
    model, rec = _recorded()
    old, new = _lockstep(model, rec, len(rec["t"]))
    got = [(d["seen_box"], d["predicted_class"], d["decided_at_s"]) for d in old.decisions]
    want = [
        (str(s), int(c), pytest.approx(float(t)))
        for s, c, t in zip(rec["dec_seen"], rec["dec_class"], rec["dec_t"], strict=True)
    ]
    assert got == want
    assert new.frames_skipped > 0 and new.frames_depth < new.frames_processed
    assert old.frames_skipped == 0 and old.frames_depth == old.frames_processed
    # the per-frame timing (what exolift bench reports): one entry per processed frame, and
    # the kinds count what the frames did; a skipped frame costs a small part of a rendered one
    for p in (old, new):
        assert len(p.frame_wall_s) == len(p.frame_kinds) == p.frames_processed
        assert p.frame_kinds.count("skipped") == p.frames_skipped
        assert p.frame_kinds.count("classified") > 0
    kinds, wall = np.array(new.frame_kinds), np.array(new.frame_wall_s)
    assert np.median(wall[kinds == "skipped"]) < 0.25 * np.median(wall[kinds == "rendered"])


def record(out: str, seed: int = 0, seconds: float = 30.0) -> None:
    """Run the closed-loop validation trial (mean subject, vision) and store the states the
    pipeline saw: each update that took a frame, delivered a decision or released a box."""
    from exolift.experiments.trial.options import TrialOptions
    from exolift.experiments.trial.run import run_trial
    from exolift.experiments.trial.spec import TrialSpec
    from exolift.perception import pipeline as pp

    rows: dict[str, list] = {"t": [], "qpos": [], "target": [], "released": []}
    made: list = []
    update, init = pp.VisionPipeline.update, pp.VisionPipeline.__init__

    def spy_init(self, *a, **kw):
        init(self, *a, **kw)
        made.append((self, kw["seed"]))

    def spy(self, t_s, data, *, target_box, box_released):
        due = self._t0 is None or t_s + 1e-9 >= self._t0 + self._k / self.rate_hz
        pend = self._pending is not None and t_s + 1e-9 >= self._pending["decided_at_s"]
        rel = box_released and (self._latched or self._pending is not None or self._class >= 0)
        if (due or pend or rel) and t_s <= seconds:
            rows["t"].append(t_s)
            rows["qpos"].append(data.qpos.copy())
            rows["target"].append(target_box or "")
            rows["released"].append(bool(box_released))
        return update(self, t_s, data, target_box=target_box, box_released=box_released)

    pp.VisionPipeline.__init__, pp.VisionPipeline.update = spy_init, spy
    try:
        spec = TrialSpec(protocol="validation", condition="adaptive", seed=seed)
        run_trial(spec, TrialOptions(perception="vision", perception_head=HEAD))
    finally:
        pp.VisionPipeline.__init__, pp.VisionPipeline.update = init, update
    p, pseed = made[0]
    dec = [d for d in p.decisions if d["frame_t_s"] <= rows["t"][-1]]
    np.savez_compressed(
        out,
        **{k: np.array(v) for k, v in rows.items()},
        seed=np.int64(pseed),
        trial_seed=np.int64(seed),
        dec_seen=np.array([d["seen_box"] for d in dec]),
        dec_class=np.array([d["predicted_class"] for d in dec]),
        dec_t=np.array([d["decided_at_s"] for d in dec]),
    )


if __name__ == "__main__":
    import sys

    record(sys.argv[1] if len(sys.argv) > 1 else str(STATES))


def test_compiled_detector_agrees_with_the_eager_one():
    """Heat logits and regression within 1e-5 (relative to their scale) on rendered frames,
    and the same detections."""
    import torch

    from exolift.perception.detector import CompiledDetector, to_input
    from exolift.perception.models import load_models

    det, _ = load_models(head="cnn")
    fast = CompiledDetector(det)
    model, data = _rig(n_boxes=4, seed=1)
    rng = np.random.default_rng(8)
    with HipSensors(model, seed=0) as s, torch.no_grad():
        for _ in range(6):
            _pose(model, data, rng)
            rgb = s.render_rgb(data)
            x = to_input(rgb)
            f = det.backbone(x)
            for a, b in zip(det.head(f["s8"], f["s16"]), fast.raw(x), strict=True):
                scale = float(a.abs().max())
                assert float((a - b).abs().max()) <= 1e-5 * max(scale, 1.0)
            (b0, s0), (b1, s1) = det(rgb), fast(rgb)
            assert b0.shape == b1.shape
            np.testing.assert_allclose(b1, b0, atol=1e-3)
            np.testing.assert_allclose(s1, s0, atol=1e-5)
