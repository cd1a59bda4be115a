"""Shared fixtures. Rendering is headless (EGL) in tests."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from exolift.sim.anthropometry import Subject  # noqa: E402

#: The corners of the valid subject range and the paper's mean subject.
SUBJECTS = [
    Subject(height_m=1.50, mass_kg=45.0, id="short_light"),
    Subject(height_m=1.50, mass_kg=120.0, id="short_heavy"),
    Subject(height_m=2.05, mass_kg=45.0, id="tall_light"),
    Subject(height_m=2.05, mass_kg=120.0, id="tall_heavy"),
    Subject(height_m=1.76, mass_kg=72.0, id="mean"),
]


@pytest.fixture(scope="session", autouse=True)
def _session_cache_dir(tmp_path_factory):
    """exolift's on-disk cache (exolift.cache) in a folder of this test session, unless the
    caller chose one: the tests never read or write the user's ~/.cache, and the trials of
    the campaign tests' spawned workers (which inherit the environment) share one session's
    calibrations."""
    if "EXOLIFT_CACHE_DIR" not in os.environ:
        os.environ["EXOLIFT_CACHE_DIR"] = str(tmp_path_factory.mktemp("exolift-cache"))
    yield


@pytest.fixture(scope="session")
def mean_subject() -> Subject:
    return Subject(height_m=1.76, mass_kg=72.0, id="mean")


def warnings_raised(data: mujoco.MjData) -> dict[str, int]:
    """MuJoCo warnings raised so far, by name."""
    return {
        mujoco.mjtWarning(i).name: int(data.warning[i].number)
        for i in range(len(data.warning))
        if data.warning[i].number
    }


def noisy_controls(model: mujoco.MjModel, rng: np.random.Generator, scale: float) -> np.ndarray:
    """Controls at ``scale`` of each actuator's half range around the middle (muscles near 0)."""
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    mid = np.where(lo >= 0, lo, 0.5 * (lo + hi))
    return np.clip(mid + scale * 0.5 * (hi - lo) * rng.standard_normal(model.nu), lo, hi)
