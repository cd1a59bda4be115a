"""Perception cost per frame on one CPU thread: render (RGB + ToF), detect, select, classify.

``run()`` builds the mean subject's validation scene (exoskeleton, the three default boxes),
renders the hip cameras at the pipeline's resolution, and times each stage over repeated frames
(median ms); the classifier runs once per lift in the pipeline, timed here per crop.

The pipeline's per-frame savings (issue 15 item 5, :data:`perception.pipeline.SPEEDUPS`) are
timed beside the stages they replace: ``render_rgb_fast_ms`` (tendons hidden),
``detect_compiled_ms`` (the traced, frozen detector), ``render_tof_lazy_ms`` (noise drawn,
depth rendered with tendons hidden, the in-place ToF model), ``tof_noise_ms``
(the noise draw alone: the cost of a frame whose depth is not rendered), ``frustum_test_ms``;
``frame_fast_ms`` is a frame with a detection on the fast path (RGB + compiled detector +
ToF + select), ``frame_fast_no_detection_ms`` one without (no depth), and
``frame_skipped_ms`` one whose frustum holds no box. These are of one state; the frames of a
whole trial, as the pipeline times them, are in the trial benchmark
(:func:`benchmarks.bench_trial.validation_run`).
"""

from __future__ import annotations

import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")


def _median_ms(fn, n: int) -> float:
    import numpy as np

    fn()
    times = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e3)


def run(frames: int = 30, threads: int = 1) -> dict:
    """Median milliseconds per stage and the frame rate they allow."""
    import mujoco
    import numpy as np
    import torch

    from exolift.perception.classifier import geom_features
    from exolift.perception.dataset import crop_square
    from exolift.perception.models import load_models
    from exolift.perception.selection import select
    from exolift.perception.sensors import HipSensors, median_depth_in_box
    from exolift.sim.anthropometry import Subject
    from exolift.sim.scene import build_model

    torch.set_num_threads(threads)
    model, _ = build_model(Subject(height_m=1.76, mass_kg=72.0))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    out: dict = {"threads": threads, "frames": frames}
    with HipSensors(model, seed=0) as s:
        out["rgb_size"] = list(s.rgb_size)
        out["render_rgb_ms"] = _median_ms(lambda: s.render_rgb(data), frames)
        out["render_tof_ms"] = _median_ms(
            lambda: s.tof.apply(s.render_depth_true(data), s.rng), frames
        )
        rgb, depth = s.read(data)
        hi_size = (2 * s.rgb_size[0], 2 * s.rgb_size[1])
        out["render_crop_frame_ms"] = _median_ms(lambda: s.render_rgb(data, hi_size), 5)
        det, cls_att = load_models(head="attention")
        _, cls_cnn = load_models(head="cnn")
        out["detect_ms"] = _median_ms(lambda: det(rgb), frames)
        from exolift.perception.detector import CompiledDetector
        from exolift.perception.pipeline import VisionPipeline

        fast = CompiledDetector(det)
        out["detect_compiled_ms"] = _median_ms(lambda: fast(rgb), frames)

        with HipSensors(model, seed=0, hide_tendons=True) as st:  # the pipeline's renders

            def lazy_tof():
                st.draw_tof_noise()
                return st.tof_frame(data)

            out["render_rgb_fast_ms"] = _median_ms(lambda: st.render_rgb(data), frames)
            out["render_tof_lazy_ms"] = _median_ms(lazy_tof, frames)
            out["tof_noise_ms"] = _median_ms(st.draw_tof_noise, frames)
        with VisionPipeline(model, seed=0) as vp:
            out["frustum_test_ms"] = _median_ms(lambda: vp.boxes_in_view(data), frames)
            out["boxes_in_view"] = vp.boxes_in_view(data)
        boxes, scores = det(rgb)
        f = s.rgb_focal_px

        def sel():
            d = np.array([median_depth_in_box(depth, s.rgb_box_to_tof(b)) for b in boxes])
            return select(boxes, scores, d, image_width=rgb.shape[1], focal_px=f)

        out["select_ms"] = _median_ms(sel, frames)
        out["detections"] = int(len(boxes))
        box = boxes[0] if len(boxes) else np.array([100, 60, 160, 120.0])
        crop = crop_square(s.render_rgb(data, hi_size), box * 2, 128)
        g = geom_features([0.4], [0.25], [1.5])
        out["classify_attention_ms"] = _median_ms(lambda: cls_att.predict(crop[None], g), frames)
        out["classify_cnn_ms"] = _median_ms(lambda: cls_cnn.predict(crop[None], g), frames)
    per_frame = out["render_rgb_ms"] + out["render_tof_ms"] + out["detect_ms"] + out["select_ms"]
    out["frame_ms"] = per_frame
    fast = out["render_rgb_fast_ms"] + out["detect_compiled_ms"] + out["select_ms"]
    out["frame_fast_ms"] = fast + out["frustum_test_ms"] + out["render_tof_lazy_ms"]
    out["frame_fast_no_detection_ms"] = fast + out["frustum_test_ms"] + out["tof_noise_ms"]
    out["frame_skipped_ms"] = out["frustum_test_ms"] + out["tof_noise_ms"]
    out["render_fps"] = 1e3 / (out["render_rgb_ms"] + out["render_tof_ms"])
    out["pipeline_fps"] = 1e3 / per_frame
    out["latch_frame_ms"] = per_frame + out["render_crop_frame_ms"] + out["classify_attention_ms"]
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
