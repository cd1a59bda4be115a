"""Image helpers shared by the dataset generator and the in-loop pipeline (no scene, no torch)."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["crop_square", "crop_square_labels"]


def _padded_square(arr: np.ndarray, box, margin: float) -> np.ndarray:
    """The square around ``box`` (its longer side plus ``margin``, at least 2 px) cut from
    ``arr`` (``(H, W)`` or ``(H, W, C)`` uint8), zero where it leaves the image."""
    x0, y0, x1, y1 = (float(v) for v in box)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    half = max(x1 - x0, y1 - y0, 2.0) * (1 + margin) / 2
    a0, b0 = int(math.floor(cx - half)), int(math.floor(cy - half))
    side = max(int(math.ceil(2 * half)), 2)
    h, w = arr.shape[:2]
    out = np.zeros((side, side) + arr.shape[2:], dtype=np.uint8)
    sx0, sy0 = max(a0, 0), max(b0, 0)
    sx1, sy1 = min(a0 + side, w), min(b0 + side, h)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - b0 : sy1 - b0, sx0 - a0 : sx1 - a0] = arr[sy0:sy1, sx0:sx1]
    return out


def crop_square(image: np.ndarray, box: np.ndarray, size: int, margin: float = 0.1) -> np.ndarray:
    """The square around a box (side ``(1 + margin) * max(w, h)``), zero-padded, resized.

    Args:
        image: uint8 ``(H, W, 3)``.
        box: ``(x0, y0, x1, y1)`` in this image's pixels.
        size: output side, px.

    Returns:
        uint8 ``(size, size, 3)``.
    """
    from PIL import Image

    out = _padded_square(image, box, margin)
    return np.asarray(Image.fromarray(out).resize((size, size), Image.BILINEAR))


def crop_square_labels(labels: np.ndarray, box: np.ndarray, size: int, margin: float = 0.1):
    """The same square as :func:`crop_square` of an integer label map, nearest-neighbour
    resized (labels are not blended); 0 outside the image.

    Args:
        labels: uint8 ``(H, W)``.
        box: ``(x0, y0, x1, y1)`` in this map's pixels.
        size: output side, px.

    Returns:
        uint8 ``(size, size)``.
    """
    from PIL import Image

    out = _padded_square(labels, box, margin)
    return np.asarray(Image.fromarray(out).resize((size, size), Image.NEAREST))
