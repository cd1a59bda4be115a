"""Single-class box detector (the role YOLOv11 plays in the paper), and AP@0.5.

A CenterNet-style fully convolutional detector: the frozen pretrained backbone (EfficientNet-
Lite0 by default, :mod:`perception.backbones`) gives stride-8 and stride-16 features of the
RGB frame resized to 224x128; a small trained head merges them (FPN-style) and predicts, on the
stride-8 grid (28x16), a centre heatmap, the box size (log of its width and height as fractions
of the image) and the sub-cell offset of the centre. Decoding takes 3x3 local maxima of the
heatmap as detections, with the heatmap value as the confidence.

Because the backbone is frozen, its features are computed once per training image
(:func:`backbone_features`) and only the head is trained.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

__all__ = [
    "DET_INPUT",
    "CompiledDetector",
    "Detector",
    "DetectorHead",
    "average_precision",
    "backbone_features",
    "decode",
    "detector_targets",
    "iou",
    "to_input",
]

DET_INPUT = (224, 128)
"""Detector input (width, height), px; the grid is (28, 16) at stride 8."""

GRID = (DET_INPUT[0] // 8, DET_INPUT[1] // 8)


def to_input(rgb: np.ndarray) -> torch.Tensor:
    """uint8 ``(N, H, W, 3)`` or ``(H, W, 3)`` frames -> float ``(N, 3, 128, 224)`` in [0, 1]."""
    x = torch.from_numpy(np.array(rgb, dtype=np.uint8, copy=True))
    if x.ndim == 3:
        x = x[None]
    x = x.permute(0, 3, 1, 2).float().div_(255.0)
    return F.interpolate(x, size=(DET_INPUT[1], DET_INPUT[0]), mode="bilinear", align_corners=False)


@torch.no_grad()
def backbone_features(backbone: nn.Module, rgb: np.ndarray, batch: int = 32, progress=None):
    """Stride-8 and stride-16 features of frames, float16 tensors (for training the head)."""
    s8, s16 = [], []
    for i in range(0, len(rgb), batch):
        f = backbone(to_input(rgb[i : i + batch]))
        s8.append(f["s8"].half())
        s16.append(f["s16"].half())
        if progress:
            progress(min(batch, len(rgb) - i))
    return torch.cat(s8), torch.cat(s16)


def _cbr(cin: int, cout: int, k: int = 3, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, padding=dilation * (k // 2), dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class DetectorHead(nn.Module):
    """The trained part: FPN merge of s16 into s8, then heatmap / size / offset heads."""

    def __init__(self, c8: int = 40, c16: int = 112, width: int = 64) -> None:
        super().__init__()
        self.lat16 = nn.Sequential(_cbr(c16, width, 1), _cbr(width, width, 3, 2))
        self.lat8 = _cbr(c8, width, 1)
        self.trunk = nn.Sequential(_cbr(width, width), _cbr(width, width))
        self.heat = nn.Sequential(_cbr(width, width), nn.Conv2d(width, 1, 1))
        self.reg = nn.Sequential(_cbr(width, width), nn.Conv2d(width, 4, 1))
        nn.init.constant_(self.heat[-1].bias, -2.19)  # prior 0.1, as CenterNet

    def forward(self, s8: torch.Tensor, s16: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x16 = self.lat16(s16.float())
        x = self.lat8(s8.float()) + F.interpolate(x16, size=s8.shape[-2:], mode="nearest")
        x = self.trunk(x)
        return self.heat(x)[:, 0], self.reg(x)


def detector_targets(labels: list[list[np.ndarray]], image_size: tuple[int, int]):
    """Training targets from ground-truth boxes (pixel ``x0, y0, x1, y1`` per image).

    Returns:
        ``heat (N, gh, gw)`` Gaussian peaks, ``reg (N, 4, gh, gw)`` (offset x, y, log w, log h
        as fractions of the image), ``mask (N, gh, gw)`` (1 at centre cells).
    """
    gw, gh = GRID
    w_img, h_img = image_size
    n = len(labels)
    heat = np.zeros((n, gh, gw), np.float32)
    reg = np.zeros((n, 4, gh, gw), np.float32)
    mask = np.zeros((n, gh, gw), np.float32)
    yy, xx = np.mgrid[0:gh, 0:gw]
    for i, boxes in enumerate(labels):
        for b in boxes:
            x0, y0, x1, y1 = b
            cx, cy = (x0 + x1) / 2 / w_img * gw, (y0 + y1) / 2 / h_img * gh
            bw, bh = (x1 - x0) / w_img, (y1 - y0) / h_img
            ix, iy = min(int(cx), gw - 1), min(int(cy), gh - 1)
            sx, sy = max(bw * gw / 6, 0.5), max(bh * gh / 6, 0.5)
            g = np.exp(-((xx - ix) ** 2) / (2 * sx**2) - ((yy - iy) ** 2) / (2 * sy**2))
            heat[i] = np.maximum(heat[i], g)
            reg[i, :, iy, ix] = (cx - ix, cy - iy, math.log(bw), math.log(bh))
            mask[i, iy, ix] = 1.0
    return torch.from_numpy(heat), torch.from_numpy(reg), torch.from_numpy(mask)


def detector_loss(heat_logit, reg, t_heat, t_reg, t_mask) -> torch.Tensor:
    """CenterNet focal loss on the heatmap + L1 on offsets and log sizes at centre cells."""
    p = torch.sigmoid(heat_logit).clamp(1e-4, 1 - 1e-4)
    pos = t_mask
    neg_w = (1 - t_heat) ** 4
    pos_loss = -(torch.log(p) * (1 - p) ** 2 * pos).sum()
    neg_loss = -(torch.log(1 - p) * p**2 * neg_w * (1 - pos)).sum()
    npos = pos.sum().clamp(min=1.0)
    l1 = (F.l1_loss(reg, t_reg, reduction="none") * pos[:, None]).sum() / npos
    return (pos_loss + neg_loss) / npos + l1


def decode(
    heat_logit: torch.Tensor,
    reg: torch.Tensor,
    image_size: tuple[int, int],
    *,
    k: int = 20,
    min_score: float = 0.05,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Detections per image: ``(boxes (M, 4) px in image_size, scores (M,))``, best first."""
    gw, gh = GRID
    w_img, h_img = image_size
    p = torch.sigmoid(heat_logit)
    peaks = (p == F.max_pool2d(p[:, None], 3, 1, 1)[:, 0]) & (p >= min_score)
    out = []
    for i in range(p.shape[0]):
        iy, ix = torch.nonzero(peaks[i], as_tuple=True)
        s = p[i, iy, ix]
        order = torch.argsort(s, descending=True)[:k]
        iy, ix, s = iy[order], ix[order], s[order]
        r = reg[i][:, iy, ix]
        cx = (ix.float() + r[0]) / gw * w_img
        cy = (iy.float() + r[1]) / gh * h_img
        bw, bh = torch.exp(r[2]) * w_img, torch.exp(r[3]) * h_img
        boxes = torch.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], 1)
        boxes[:, [0, 2]] = boxes[:, [0, 2]].clamp(0, w_img)
        boxes[:, [1, 3]] = boxes[:, [1, 3]].clamp(0, h_img)
        b, sc = boxes.numpy().astype(np.float64), s.numpy().astype(np.float64)
        keep = _nms(b, sc, 0.5)
        out.append((b[keep], sc[keep]))
    return out


def _nms(boxes: np.ndarray, scores: np.ndarray, thr: float) -> list[int]:
    keep: list[int] = []
    for i in np.argsort(-scores):
        if all(iou(boxes[i], boxes[j]) < thr for j in keep):
            keep.append(int(i))
    return keep


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two ``x0, y0, x1, y1`` boxes."""
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def average_precision(
    detections: list[tuple[np.ndarray, np.ndarray]],
    ground_truth: list[np.ndarray],
    *,
    iou_threshold: float = 0.5,
    ignore: list[np.ndarray] | None = None,
) -> float:
    """All-point interpolated average precision (PASCAL VOC 2010+ style) over a set of images.

    Detections of all images are ranked by score; each is a true positive if it overlaps an
    unmatched ground-truth box of its image with IoU >= ``iou_threshold`` (greedy, best IoU
    first), else a false positive. A detection whose best match is an *ignored* ground truth
    counts as neither. AP is the area under the precision envelope over recall.

    Args:
        detections: per image ``(boxes (M, 4), scores (M,))``.
        ground_truth: per image ``(G, 4)`` boxes.
        iou_threshold: the IoU for a match.
        ignore: per image ``(G,)`` booleans: ground truths not counted (e.g. out of range).

    Returns:
        AP in [0, 1] (NaN if there is no counted ground truth).
    """
    records = []  # (score, image, box)
    for i, (boxes, scores) in enumerate(detections):
        for b, s in zip(
            np.asarray(boxes).reshape(-1, 4), np.asarray(scores).reshape(-1), strict=False
        ):
            records.append((float(s), i, b))
    records.sort(key=lambda r: -r[0])
    ign = ignore or [np.zeros(len(g), bool) for g in ground_truth]
    n_gt = int(sum((~np.asarray(g, bool)).sum() for g in ign))
    if n_gt == 0:
        return float("nan")
    used = [np.zeros(len(g), bool) for g in ground_truth]
    tp, fp = [], []
    for _, i, b in records:
        gts = np.asarray(ground_truth[i]).reshape(-1, 4)
        ious = np.array([iou(b, g) for g in gts]) if len(gts) else np.zeros(0)
        j = -1
        for cand in np.argsort(-ious):
            if ious[cand] < iou_threshold:
                break
            if not used[i][cand]:
                j = int(cand)
                break
        if j >= 0:
            used[i][j] = True
            if ign[i][j]:
                continue
            tp.append(1.0)
            fp.append(0.0)
        else:
            tp.append(0.0)
            fp.append(1.0)
    if not tp:
        return 0.0
    ctp, cfp = np.cumsum(tp), np.cumsum(fp)
    recall = ctp / n_gt
    precision = ctp / (ctp + cfp)
    mrec = np.concatenate([[0.0], recall, [recall[-1]]])
    mpre = np.concatenate([[1.0], precision, [0.0]])
    for k in range(len(mpre) - 2, -1, -1):
        mpre[k] = max(mpre[k], mpre[k + 1])
    idx = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]))


@dataclass
class Detector:
    """Backbone + trained head, for frames at any resolution (resized to ``DET_INPUT``)."""

    backbone: nn.Module
    head: DetectorHead

    def __post_init__(self) -> None:
        self.backbone.eval()
        self.head.eval()

    @torch.no_grad()
    def __call__(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Detections in one uint8 ``(H, W, 3)`` frame: ``boxes (M, 4)`` px, ``scores (M,)``."""
        f = self.backbone(to_input(rgb))
        heat, reg = self.head(f["s8"], f["s16"])
        h, w = rgb.shape[:2]
        return decode(heat, reg, (w, h))[0]


class _Net(nn.Module):
    """Backbone + head as one module (frame tensor -> heat logits, regression)."""

    def __init__(self, backbone: nn.Module, head: DetectorHead) -> None:
        super().__init__()
        self.backbone = backbone
        self.head = head

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f = self.backbone(x)
        return self.head(f["s8"], f["s16"])


class CompiledDetector:
    """A :class:`Detector` traced and frozen for inference (TorchScript): batch norms folded
    into the convolutions, constants inlined; the same decoding.

    Its heat logits and regression agree with the eager detector's to about 1e-5 (float32
    rounding of the folded weights; checked in ``tests/test_perception_speed.py``), at about
    0.6x its time on one CPU thread. The trace is of the one input shape every frame has
    after the resize to ``DET_INPUT``, so frames of any size work.

    Args:
        detector: the eager detector (its modules are not modified).
        optimize: also run ``torch.jit.optimize_for_inference`` (MKL-DNN convolutions where
            the build has them).
    """

    def __init__(self, detector: Detector, *, optimize: bool = True) -> None:
        import warnings

        net = _Net(detector.backbone, detector.head).eval()
        example = torch.zeros(1, 3, DET_INPUT[1], DET_INPUT[0])
        self.eager = detector
        self.compiled = True
        try:
            # torch 2.13 marks TorchScript deprecated (in favour of torch.compile, which needs
            # a C++ toolchain and minutes of compiling); it still works, and where it no longer
            # does the eager network runs instead (same outputs, no saving)
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                traced = torch.jit.freeze(torch.jit.trace(net, example))
                if optimize:
                    traced = torch.jit.optimize_for_inference(traced)
                for _ in range(2):  # the profiling runs of the TorchScript executor
                    traced(example)
        except (AttributeError, RuntimeError):
            traced, self.compiled = net, False
        self.net = traced

    @torch.no_grad()
    def raw(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Heat logits and regression of an input batch (:func:`to_input`)."""
        return self.net(x)

    @torch.no_grad()
    def __call__(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Detections in one uint8 ``(H, W, 3)`` frame, as :meth:`Detector.__call__`."""
        heat, reg = self.net(to_input(rgb))
        h, w = rgb.shape[:2]
        return decode(heat, reg, (w, h))[0]
