"""Helpers shared by the benchmarks."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path


@contextlib.contextmanager
def own_cache(folder: Path):
    """``EXOLIFT_CACHE_DIR`` set to ``folder`` (new, empty) for the run and its spawned workers,
    then put back: every run starts cold, as a user's first trial or campaign does, whatever
    the user's cache holds. (With the default cache, the first run of a campaign benchmark's
    pair would fill it with the subjects' calibration lifts and the second would read them
    back, and the 1 -> 2 worker ratio would count that as speed-up.)"""
    from exolift.cache import CACHE_ENV

    folder.mkdir(parents=True)
    before = os.environ.get(CACHE_ENV)
    os.environ[CACHE_ENV] = str(folder)
    try:
        yield folder
    finally:
        if before is None:
            os.environ.pop(CACHE_ENV, None)
        else:
            os.environ[CACHE_ENV] = before
