"""Whole campaigns, measured end to end on the local backend (``exolift bench --campaigns``).

Runs the 12 x 12 baseline campaign and the 12 x 3 validation campaign with vision (issue 15's
throughput targets: <= 5 min and <= 8 min on 2 workers, a 1 -> 2 worker speed-up >= 1.85),
each on 1 and on ``workers`` local workers, in a temporary folder that is removed afterwards.
Trials, analysis and report are all included: the figure is what a user waits for. At the
defaults this takes about an hour of wall time on 2 cores, so it is not part of the default
``exolift bench``; ``subjects`` makes a smaller one (the figures then say so). Each run has its
own empty calibration cache (:func:`benchmarks.common.own_cache`): both worker counts start cold.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from exolift.benchmarks.common import own_cache


def _one(protocol, subjects, workers, perception, root, backend_cls, trial_fn) -> dict:
    from exolift.experiments.campaign import CampaignDesign, run_campaign

    design = CampaignDesign(protocol=protocol, subjects=subjects, perception=perception)
    out = root / f"{protocol}-{workers}w"
    with own_cache(root / f"cache-{protocol}-{workers}w"):
        t0 = time.perf_counter()
        with backend_cls(workers) as backend:
            outcome = run_campaign(out, design, backend, progress=False, trial_fn=trial_fn)
        wall = time.perf_counter() - t0
    return {
        "trials": outcome.total,
        "failed": outcome.failed,
        "analysis_error": outcome.analysis_error,
        "wall_s": wall,
        "trials_per_min": 60.0 * outcome.total / wall,
    }


def run(*, subjects: int = 12, workers: int = 2, backend_cls=None, trial_fn=None) -> dict:
    """``{protocol: {"w1": {...}, "w<N>": {...}, "speedup": ...}}`` plus the settings.

    ``backend_cls`` (default :class:`~exolift.experiments.campaign.backends.LocalBackend`) and
    ``trial_fn`` (default: the real trial) are there for tests of the benchmark itself."""
    if backend_cls is None:
        from exolift.experiments.campaign.backends import LocalBackend as backend_cls
    res: dict = {"subjects": subjects, "workers": workers}
    with tempfile.TemporaryDirectory(prefix="exolift-bench-campaign-") as tmp:
        root = Path(tmp)
        for protocol, perception in (("baseline", "oracle"), ("validation", "vision")):
            one = _one(protocol, subjects, 1, perception, root, backend_cls, trial_fn)
            many = _one(protocol, subjects, workers, perception, root, backend_cls, trial_fn)
            res[protocol] = {
                "perception": perception,
                "w1": one,
                f"w{workers}": many,
                "speedup": one["wall_s"] / many["wall_s"],
            }
    return res
