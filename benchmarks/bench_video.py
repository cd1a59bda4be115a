"""Trial video and rerun recording speed: frames rendered per second at 640x480 with the inset.

One short baseline trial (1 lift cycle, 8 s of simulated time, with the exoskeleton so the hip
camera inset is drawn) is rendered at 30 fps / 640x480 (``render_fps``: frames over the
render-and-encode loop in the spawned renderer; ``wall_s``: the whole ``write_video`` call,
process start and model transfer included), then written as a rerun recording.
Aim: ``render_fps`` >= 30, so that a video takes no longer than the trial it shows.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def run(*, fps: float = 30.0, size: tuple[int, int] = (640, 480)) -> dict:
    from exolift.experiments.media.rerun_log import write_rrd
    from exolift.experiments.media.video import write_video
    from exolift.experiments.trial.options import TrialOptions
    from exolift.experiments.trial.run import run_trial
    from exolift.experiments.trial.spec import TrialSpec
    from exolift.sim.motion import MotionParams

    motion = MotionParams(cycles=1, duration_s=8.0)
    spec = TrialSpec(protocol="baseline", condition="low", payload_kg=10.0, motion=motion)
    t0 = time.perf_counter()
    trial = run_trial(spec, TrialOptions(perception="oracle"))
    trial_s = time.perf_counter() - t0
    sim_s = len(trial["timeseries"]["time_s"]) / spec.log_hz
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        video = write_video(Path(tmp) / "video.mp4", trial, fps=fps, size=size)
        video_wall = time.perf_counter() - t0
        video_bytes = (Path(tmp) / "video.mp4").stat().st_size
        t0 = time.perf_counter()
        rrd = write_rrd(Path(tmp) / "trial.rrd", trial)
        rrd_wall = time.perf_counter() - t0
    return {
        "simulated_s": sim_s,
        "trial_wall_s": trial_s,
        "video": {
            "size": list(size),
            "fps": fps,
            "frames": video["frames"],
            "inset": video["inset"],
            "detections": video["detections"],
            "render_fps": video["render_fps"],
            "wall_s": video_wall,
            "bytes": video_bytes,
            "realtime_factor": sim_s / video_wall,
        },
        "rerun": {
            "wall_s": rrd_wall,
            "bytes": rrd["bytes"],
            "image_frames": rrd["image_frames"],
            "pose_samples": rrd["pose_samples"],
            "scalars": rrd["scalars"],
        },
    }


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
