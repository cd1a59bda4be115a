"""Where the shipped assets live: the one asset locator.

Every file exolift reads at run time ships as package data of ``exolift.assets`` (the
repository's ``assets/`` folder), in a source checkout, an editable install and a wheel alike.
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path

from exolift.errors import MissingFileError

ASSETS_DIR = Path(str(importlib.resources.files("exolift.assets")))


class MissingAssetError(MissingFileError):
    """A file that ships with exolift is not where it should be."""


def asset_location(*parts: str) -> Path:
    """Where a shipped asset belongs, e.g. ``asset_location("perception")``; not checked."""
    return ASSETS_DIR.joinpath(*parts)


def asset_path(*parts: str) -> Path:
    """Path of a shipped asset, e.g. ``asset_path("exo", "exo.xml")``.

    Raises:
        MissingAssetError: the file is missing (a broken install).
    """
    path = asset_location(*parts)
    if not path.exists():
        raise MissingAssetError(
            f"asset file {path} is missing; reinstall exolift (pip install -e .) or restore it "
            "from git (git checkout -- assets)"
        )
    return path
