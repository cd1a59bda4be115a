"""An on-disk cache of deterministic results that are costly to recompute and reused across
processes: today the subject's closed-loop calibration lifts (two 8 s lifts, most of a trial's
set-up; :func:`exolift.experiments.trial.calibration.calibration_peaks`).

An entry is one small JSON file, ``<cache dir>/<kind>/<key>.json``, that a person can open: the
inputs, the value and the code key. The key is a SHA-256 of the inputs *and* of exolift's own
code and assets and the versions of the libraries that compute the result
(:func:`code_key`), so a changed line of code, a changed asset or another MuJoCo build gives
another key: nothing computed by other code is ever read back. Floats are stored with
Python's shortest round-trip ``repr`` (JSON), so a value read back is bitwise the value
computed.

Where: ``$EXOLIFT_CACHE_DIR`` if set (``off`` turns the cache off), else
``$XDG_CACHE_HOME/exolift``, else ``~/.cache/exolift``. The cache is best effort: a folder that
cannot be written, or an entry that cannot be read or does not match its inputs, only means
the value is computed (an unreadable entry is left as it is, never overwritten). Entries are
written atomically (several campaign workers may compute the same one). Clear it with
``rm -r ~/.cache/exolift`` (or the folder above); exolift never deletes it.

A JSON file rather than :class:`joblib.Memory`: the value is two floats, the entry should be
readable by a person, and nothing is unpickled from a shared folder.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import platform
from pathlib import Path

from exolift.io import write_text_atomic

__all__ = ["CACHE_ENV", "CACHE_OFF", "cache_dir", "code_key", "entry_path", "lookup", "store"]

#: Environment variable naming the cache folder (or ``off``).
CACHE_ENV = "EXOLIFT_CACHE_DIR"
#: Values of :data:`CACHE_ENV` that turn the cache off.
CACHE_OFF = ("off", "0", "none", "false", "no")
#: Written into every entry (an entry without it is not read).
WRITER = "exolift.cache"
#: The package folders whose code and data the key covers (import names).
_PACKAGES = (
    "exolift",
    "exolift.sim",
    "exolift.controllers",
    "exolift.experiments",
    "exolift.perception",
    "exolift.assets",
)
#: The libraries whose version the key covers (they compute the cached results).
_LIBRARIES = ("mujoco", "numpy", "scipy", "numba")


def cache_dir() -> Path | None:
    """The cache folder, or None when the cache is off (``EXOLIFT_CACHE_DIR=off``)."""
    v = os.environ.get(CACHE_ENV)
    if v is not None:
        if v.strip().lower() in CACHE_OFF or not v.strip():
            return None
        return Path(v).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "exolift"


def _files(package: str) -> tuple[Path | None, list[Path]]:
    """The package's folder and the files of it the key covers."""
    import importlib.util

    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        return None, []
    root = Path(next(iter(spec.submodule_search_locations)))
    out = []
    for p in sorted(root.rglob("*")):
        if not p.is_file() or "__pycache__" in p.parts:
            continue
        # in the assets folder every file; elsewhere the Python files (editor and build debris
        # beside them is not read at run time)
        if package == "exolift.assets" or p.suffix == ".py":
            out.append(p)
    return root, out


@functools.cache
def code_key() -> str:
    """SHA-256 of every Python file of exolift's packages and every file of its assets (path
    relative to its package, then the bytes), and of the versions of Python and of
    :data:`_LIBRARIES`. Computed once per process (the installed code does not change under
    a running job)."""
    from importlib.metadata import PackageNotFoundError, version

    h = hashlib.sha256()
    for package in _PACKAGES:
        root, files = _files(package)
        for p in files:
            rel = p.relative_to(root)
            h.update(f"{package}:{rel.as_posix()}\0".encode())
            h.update(p.read_bytes())
            h.update(b"\0")
    libs = {"python": platform.python_version()}
    for dist in _LIBRARIES:
        try:
            libs[dist] = version(dist)
        except PackageNotFoundError:  # pragma: no cover - all are dependencies
            libs[dist] = None
    h.update(json.dumps(libs, sort_keys=True).encode())
    return h.hexdigest()


def _key(kind: str, inputs: dict) -> str:
    blob = json.dumps({"kind": kind, "inputs": inputs, "code": code_key()}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def entry_path(kind: str, inputs: dict) -> Path | None:
    """Where the entry for ``inputs`` lives (None with the cache off)."""
    folder = cache_dir()
    if folder is None:
        return None
    return folder / kind / f"{_key(kind, inputs)}.json"


def _finite_floats(value) -> bool:
    return (
        isinstance(value, list)
        and bool(value)
        and all(isinstance(x, float) and math.isfinite(x) for x in value)
    )


def lookup(kind: str, inputs: dict) -> list[float] | None:
    """The stored value (a list of finite floats) for ``inputs``, or None: no cache, no entry,
    or an entry that is not exolift's, does not parse, or holds other inputs or code."""
    path = entry_path(kind, inputs)
    if path is None:
        return None
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(raw, dict) or raw.get("written_by") != WRITER:
        return None
    # the inputs as JSON sees them (tuples become lists), compared whole: a key collision or
    # an edited file gives a miss, not someone else's value
    same = json.loads(json.dumps(inputs, sort_keys=True))
    if raw.get("kind") != kind or raw.get("inputs") != same or raw.get("code") != code_key():
        return None
    value = raw.get("value")
    return list(value) if _finite_floats(value) else None


def store(kind: str, inputs: dict, value) -> Path | None:
    """Write the entry for ``inputs`` (a list of finite floats) unless the cache is off, the
    entry exists already (computed by another worker, or not ours: left as it is) or the
    folder cannot be written; returns the path written, else None."""
    path = entry_path(kind, inputs)
    value = [float(x) for x in value]
    if path is None or not _finite_floats(value) or path.exists():
        return None
    entry = {
        "written_by": WRITER,
        "kind": kind,
        "inputs": inputs,
        "code": code_key(),
        "value": value,
    }
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(path, json.dumps(entry, sort_keys=True, indent=1) + "\n")
    except OSError:
        return None
    return path
