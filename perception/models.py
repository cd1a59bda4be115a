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

__all__ = ["DETECTOR_WEIGHTS", "WeightsError", "default_weights_dir", "load_models"]

DETECTOR_WEIGHTS = "detector_head.pt"
"""File name of the detector head's weights in a weights folder."""


class WeightsError(ExoliftError):
    """Trained weights missing or not matching the networks."""


def default_weights_dir() -> Path:
    """``assets/perception`` (the shipped, trained weights)."""
    from exolift.sim.paths import asset_location

    return asset_location("perception")


def _state(path: Path) -> dict:
    import torch

    if not path.is_file():
        raise WeightsError(
            f"trained weights {path} not found; restore assets/perception from git or train them "
            "with `exolift perception train --data DIR --out DIR` and pass that folder"
        )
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
        weights: folder with ``detector_head.pt`` and ``classifier_<head>.pt``
            (default: ``assets/perception``).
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
