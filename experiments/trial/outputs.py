"""A trial folder: ``summary.json`` and ``timeseries.parquet``, written atomically."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from exolift.experiments.trial.schema import arrow_table
from exolift.io import atomic_dir


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating | float):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    return x


def write_trial(
    out: str | Path, run: dict, *, extra_files=None, overwrite: bool = False
) -> list[Path]:
    """Write ``summary.json`` and ``timeseries.parquet`` (and extras) atomically into ``out``.

    The table's columns carry their declared dtypes, units and meanings (:mod:`.schema`).
    ``out`` must be new, or a trial folder exolift wrote and ``overwrite`` (or one inside a
    campaign folder): see :func:`exolift.io.atomic_dir`.
    """
    import pyarrow.parquet as pq

    table = arrow_table(run["timeseries"])

    with atomic_dir(out, overwrite=overwrite, kind="trial") as tmp:
        (tmp / "summary.json").write_text(json.dumps(_jsonable(run["summary"]), indent=2))
        pq.write_table(table, tmp / "timeseries.parquet")
        if extra_files is not None:
            extra_files(tmp, run)
        names = sorted(p.name for p in tmp.iterdir())
    return [Path(out) / n for n in names]
