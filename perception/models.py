"""Where the trained weights live and loading them: the detector and the payload classifier.

The home of the weights location (:func:`default_weights_dir`, the shipped
``assets/perception``) and of :func:`load_models`. Importing this module does not import torch
(the networks are imported by :func:`load_models`), so the oracle and confusion modes of
:mod:`perception.pipeline` and the videos' "truth" mode stay torch-free.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from exolift.errors import ExoliftError

if TYPE_CHECKING:
    from exolift.perception.classifier import PayloadClassifier
    from exolift.perception.detector import Detector

__all__ = [
    "DETECTOR_WEIGHTS",
    "SUMS_FILE",
    "WeightsError",
    "default_weights_dir",
    "load_models",
    "read_sums",
    "verify_weights",
]

DETECTOR_WEIGHTS = "detector_head.pt"
"""File name of the detector head's weights in a weights folder."""


class WeightsError(ExoliftError):
    """Trained weights missing, failing their ``SHA256SUMS`` check, or not matching the networks."""


def default_weights_dir() -> Path:
    """``assets/perception`` (the shipped, trained weights)."""
    from exolift.sim.paths import asset_location

    return asset_location("perception")


SUMS_FILE = "SHA256SUMS"
"""Checksum manifest of a weights folder (``<sha256>  <file name>`` a line, as ``sha256sum``)."""

_FIX = (
    "restore assets/perception from git or train them with "
    "`exolift perception train --data DIR --out DIR` and pass that folder"
)


def read_sums(folder: Path) -> dict[str, str]:
    """File name -> expected sha256 from ``folder/SHA256SUMS``; a folder without one is refused."""
    sums_path = Path(folder) / SUMS_FILE
    if not sums_path.is_file():
        raise WeightsError(f"weights folder {folder} has no {SUMS_FILE} (unverifiable); {_FIX}")
    sums = {}
    for line in sums_path.read_text().splitlines():
        if not line.strip():
            continue
        digest, sep, name = line.strip().partition("  ")
        if not sep or len(digest) != 64:
            raise WeightsError(f"{sums_path} has a malformed line {line!r}; {_FIX}")
        sums[name.lstrip("*")] = digest.lower()
    return sums


def record_sum(path: Path) -> str:
    """Enter ``path``'s sha256 in ``SHA256SUMS`` beside it (replacing its old line, keeping
    the others); returns the digest."""
    import hashlib

    path = Path(path)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    sums = path.parent / SUMS_FILE
    lines = [
        ln
        for ln in (sums.read_text().splitlines() if sums.is_file() else [])
        if ln.strip() and not ln.endswith("  " + path.name)
    ]
    sums.write_text("".join(ln + "\n" for ln in lines) + f"{digest}  {path.name}\n")
    return digest


def verify_weights(path: Path) -> None:
    """Refuse ``path`` unless its sha256 matches its entry in ``SHA256SUMS`` beside it."""
    import hashlib

    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"trained weights {path} not found; {_FIX}")
    expected = read_sums(path.parent).get(path.name)
    if expected is None:
        raise WeightsError(f"{path.name} is not listed in {path.parent / SUMS_FILE}; {_FIX}")
    actual = hashlib.sha256(path.read_bytes()).hexdigest()
    if actual != expected:
        raise WeightsError(
            f"{path} fails its SHA-256 check (tampered or corrupted: {actual[:12]}... != "
            f"{expected[:12]}... in {SUMS_FILE}); {_FIX}"
        )


def _state(path: Path) -> dict:
    import torch

    verify_weights(path)
    state = torch.load(path, map_location="cpu", weights_only=True)
    return {k: v.float() if v.is_floating_point() else v for k, v in state.items()}


def load_models(
    weights: str | Path | None = None,
    *,
    head: str = "attention",
    backbone: str = "efficientnet_lite0",
) -> tuple[Detector, PayloadClassifier]:
    """The detector and one payload classifier, in eval mode.

    Args:
        weights: folder with ``detector_head.pt``, ``classifier_<head>.pt`` and their
            ``SHA256SUMS`` (default: ``assets/perception``); each file's sha256 is checked
            against it on every load (:func:`verify_weights`), then loaded tensors-only.
        head: ``"attention"`` or ``"cnn"``.
        backbone: registered backbone name (the heads were trained on its features).
    """
    from exolift.perception.backbones import load_backbone
    from exolift.perception.classifier import HEADS, PayloadClassifier, make_head
    from exolift.perception.detector import Detector, DetectorHead

    if head not in HEADS:
        raise WeightsError(f"unknown classifier head {head!r}; use one of {', '.join(HEADS)}")
    folder = Path(weights) if weights is not None else default_weights_dir()
    det_head = DetectorHead()
    det_head.load_state_dict(_state(folder / DETECTOR_WEIGHTS))
    detector = Detector(load_backbone(backbone, upto="s16"), det_head)
    cls_head = make_head(head)
    cls_head.load_state_dict(_state(folder / f"classifier_{head}.pt"))
    classifier = PayloadClassifier(load_backbone(backbone, upto="head"), cls_head).eval()
    return detector, classifier
