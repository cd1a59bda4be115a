"""What produced an output: exolift's version, its git commit when run from a checkout, and
the versions of the libraries that set the numbers.

Every output exolift writes (trial summaries, campaign files, the analysis, benchmark
figures, model folders) carries :func:`provenance` under ``versions``.
"""

from __future__ import annotations

import functools
import importlib.metadata as md
import platform
import subprocess
from pathlib import Path

#: Distributions whose versions are recorded (import name differs for some: scikit-learn).
LIBRARIES = (
    "mujoco",
    "numpy",
    "scipy",
    "torch",
    "scikit-learn",
    "statsmodels",
    "pandas",
    "pyarrow",
    "gymnasium",
)


def _version(dist: str) -> str | None:
    try:
        return md.version(dist)
    except md.PackageNotFoundError:
        return None


def git_commit(root: Path | None = None) -> dict | None:
    """``{"commit": sha, "dirty": bool}`` of the checkout exolift runs from, else ``None``.

    ``None`` for an installed wheel (no ``.git`` beside the package) or without git.
    """
    root = root or Path(__file__).resolve().parents[1]
    if not (root / ".git").exists():
        return None
    try:
        sha = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        status = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": sha, "dirty": bool(status.strip())}


@functools.cache
def provenance() -> dict:
    """Versions of exolift, Python and :data:`LIBRARIES`, and the git commit if any.

    Cached: computed once per process (the checkout does not change under a running job).
    """
    from exolift import __version__

    out: dict = {
        "exolift": __version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
    }
    for dist in LIBRARIES:
        out[dist] = _version(dist)
    out["git"] = git_commit()
    return out
