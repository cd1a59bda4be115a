"""``exolift demo``: the main job, small enough for a laptop (a few minutes on 2 cores).

A validation campaign of two virtual subjects (one round: each walks to the three boxes of
5, 10 and 15 kg in turn, lifts it, carries it back) with no exoskeleton, static low assistance
and adaptive assistance driven by the rendered hip camera and the shipped vision models; its
report, figures and statistics; and a video of subject 0's adaptive trial. The video comes
from re-running that trial with the same seed (the numbers are identical with and without
video), in a spawned rendering process.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from exolift.io import atomic_path, write_text_atomic
from exolift.provenance import provenance

DEMO_SUBJECTS = 2
DEMO_ROUNDS = 1
VIDEO_TRIAL = "validation-s00-adaptive"


def run_demo(
    out: str | Path,
    *,
    subjects: int = DEMO_SUBJECTS,
    rounds: int = DEMO_ROUNDS,
    workers: int | None = None,
    perception: str = "vision",
    video: bool = True,
    video_size: tuple[int, int] = (640, 480),
    video_fps: float = 30.0,
    resume: bool = False,
    overwrite: bool = False,
) -> dict:
    """Run the demo into ``out``; returns what was made and how long it took.

    ``out`` is new, or a demo exolift wrote (finished with ``resume``, started again with
    ``overwrite``); anything else, and a bad video setting, is refused before any work.
    """
    import math
    import os

    from exolift.experiments.campaign.backends import make_backend
    from exolift.experiments.campaign.design import CampaignDesign, plan
    from exolift.experiments.campaign.runner import run_campaign, task_spec

    out = Path(out)
    t0 = time.perf_counter()
    design = CampaignDesign(
        protocol="validation", subjects=subjects, rounds=rounds, perception=perception
    )
    if video:  # what write_video would refuse after the campaign, refused now
        from exolift.experiments.media.video import VideoError, _check_size

        _check_size(video_size)
        if not (isinstance(video_fps, int | float) and math.isfinite(video_fps)):
            raise VideoError(f"video fps must lie in [1, 240], got {video_fps!r}")
        if not 1 <= video_fps <= 240:
            raise VideoError(f"video fps must lie in [1, 240], got {video_fps!r}")
    from exolift.experiments.campaign.state import check_campaign_out

    video_bytes = 200_000_000 if video else 0
    check_campaign_out(
        out,
        resume=resume,
        overwrite=overwrite,
        size_bytes=len(plan(design)) * 5_000_000 + video_bytes,
    )
    workers = workers or max(1, min(os.cpu_count() or 1, 2))
    with make_backend("local", workers) as backend:
        outcome = run_campaign(
            out, design, backend, resume=resume, overwrite=overwrite, analyse=True
        )
    campaign_s = time.perf_counter() - t0
    made = {"campaign": str(out), "report": str(out / "report.md")}
    video_s = None
    if video and outcome.ok:
        from exolift.experiments.media.video import write_video
        from exolift.experiments.trial.run import run_trial

        task = next(t for t in plan(design) if t.trial_id == VIDEO_TRIAL)
        spec, opts = task_spec(task.to_dict(), design.to_dict())
        t1 = time.perf_counter()
        run = run_trial(spec, opts)
        with atomic_path(out / "video.mp4") as tmp:
            write_video(tmp, run, fps=video_fps, size=video_size)
        video_s = time.perf_counter() - t1
        made["video"] = str(out / "video.mp4")
    info = {
        "made": made,
        "trials": {
            "done": outcome.done,
            "skipped": outcome.skipped,
            "failed": outcome.failed,
            "total": outcome.total,
        },
        "failures": dict(outcome.failures),
        "analysis_error": outcome.analysis_error,
        "wall_s": {"campaign": campaign_s, "video": video_s, "total": time.perf_counter() - t0},
        "workers": workers,
        "versions": provenance(),
    }
    write_text_atomic(out / "demo.json", json.dumps(info, indent=2))
    return info
