"""Loading the trained detector and payload classifier (shipped weights by default)."""

from __future__ import annotations

from pathlib import Path

import torch

from exolift.errors import ExoliftError
from exolift.perception.backbones import load_backbone
from exolift.perception.classifier import HEADS, PayloadClassifier, make_head
from exolift.perception.detector import Detector, DetectorHead

__all__ = ["WeightsError", "load_models"]


class WeightsError(ExoliftError):
    """Trained weights missing or not matching the networks."""


def _state(path: Path) -> dict:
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
    from exolift.perception.pipeline import default_weights_dir

    if head not in HEADS:
        raise WeightsError(f"unknown classifier head {head!r}; use one of {', '.join(HEADS)}")
    folder = Path(weights) if weights is not None else default_weights_dir()
    det_head = DetectorHead()
    det_head.load_state_dict(_state(folder / "detector_head.pt"))
    detector = Detector(load_backbone(backbone, upto="s16"), det_head)
    cls_head = make_head(head)
    cls_head.load_state_dict(_state(folder / f"classifier_{head}.pt"))
    classifier = PayloadClassifier(load_backbone(backbone, upto="head"), cls_head).eval()
    return detector, classifier
