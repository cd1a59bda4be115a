"""Where the shipped assets live."""

from __future__ import annotations

from pathlib import Path

ASSETS_DIR = Path(__file__).resolve().parents[1] / "assets"


class MissingAssetError(FileNotFoundError):
    """A file that ships with exolift is not where it should be."""


def asset_path(*parts: str) -> Path:
    """Path of a shipped asset, e.g. ``asset_path("exo", "exo.xml")``.

    Raises:
        MissingAssetError: the file is missing (a broken install).
    """
    path = ASSETS_DIR.joinpath(*parts)
    if not path.exists():
        raise MissingAssetError(
            f"asset file {path} is missing; reinstall exolift (pip install -e .) or restore it "
            "from git (git checkout -- assets)"
        )
    return path
