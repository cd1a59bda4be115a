"""Static optimisation frames per second at the human's size (17 joints, 34 muscles)."""

from __future__ import annotations

import time

import numpy as np

from exolift.experiments.biomechanics.static_opt import solve


def run(*, frames: int = 5000, seed: int = 0, method: str = "newton") -> dict:
    """Random lifting-like problems: moments the muscles can mostly produce.

    ``method="active_set"`` times the original (reference) solver on the same problem.
    """
    rng = np.random.default_rng(seed)
    joints, muscles = 17, 34
    sign = rng.choice([-1.0, 1.0], (1, joints, muscles))
    sparse = rng.random((1, joints, muscles)) < 0.25  # each muscle crosses a few joints
    A = np.abs(rng.normal(0, 60.0, (frames, joints, muscles))) * sign * sparse
    M = np.einsum("kji,ki->kj", A, rng.uniform(0, 0.6, (frames, muscles)))
    t0 = time.perf_counter()
    res = solve(A, M, reserve_scale_nm=1.0, method=method)
    dt = time.perf_counter() - t0
    return {
        "method": method,
        "frames": frames,
        "joints": joints,
        "muscles": muscles,
        "frames_per_s": frames / dt,
        "converged_fraction": float(res.converged.mean()),
        "iterations": res.iterations,
    }
