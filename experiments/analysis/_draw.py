"""Minimal plotting on Pillow: axes, heatmaps, lines, points, box plots, text.

matplotlib is not installed in this project's environment; Pillow is (it comes with imageio).
Only what the report's figures need: linear axes with ticks, a diverging/sequential colour
map with a colour bar, and PNG output.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

PALETTE = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
]

# viridis, 9 anchors
_VIRIDIS = np.array(
    [
        (68, 1, 84),
        (71, 44, 122),
        (59, 81, 139),
        (44, 113, 142),
        (33, 144, 141),
        (39, 173, 129),
        (92, 200, 99),
        (170, 220, 50),
        (253, 231, 37),
    ],
    float,
)


def font(size: int = 13) -> ImageFont.ImageFont:
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # old Pillow without scalable default font
        return ImageFont.load_default()


def colour(t: float) -> tuple[int, int, int]:
    """Viridis at t in [0, 1]."""
    t = min(max(float(t), 0.0), 1.0) * (len(_VIRIDIS) - 1)
    i = min(int(t), len(_VIRIDIS) - 2)
    c = _VIRIDIS[i] + (t - i) * (_VIRIDIS[i + 1] - _VIRIDIS[i])
    return tuple(int(round(v)) for v in c)


def nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo]
    raw = (hi - lo) / max(n - 1, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = min((s * mag for s in (1, 2, 2.5, 5, 10) if s * mag >= raw), default=raw)
    start = math.ceil(lo / step - 1e-9) * step
    out, v = [], start
    while v <= hi + 1e-9 * step:
        out.append(round(v, 10))
        v += step
    return out


def _fmt(v: float) -> str:
    return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.2e}"


class Axes:
    """A rectangle of the canvas with a data range."""

    def __init__(
        self,
        fig: Figure,
        box: tuple[int, int, int, int],
        xlim,
        ylim,
        title: str = "",
        xlabel: str = "",
        ylabel: str = "",
    ):
        self.fig, self.box = fig, box
        self.xlim, self.ylim = (float(xlim[0]), float(xlim[1])), (float(ylim[0]), float(ylim[1]))
        self.title, self.xlabel, self.ylabel = title, xlabel, ylabel

    def px(self, x, y):
        x0, y0, x1, y1 = self.box
        fx = (np.asarray(x, float) - self.xlim[0]) / (self.xlim[1] - self.xlim[0])
        fy = (np.asarray(y, float) - self.ylim[0]) / (self.ylim[1] - self.ylim[0])
        return x0 + fx * (x1 - x0), y1 - fy * (y1 - y0)

    def frame(self, xticks=None, yticks=None, xticklabels=None, grid: bool = False):
        d, f = self.fig.draw, self.fig.font
        x0, y0, x1, y1 = self.box
        xt = nice_ticks(*self.xlim) if xticks is None else list(xticks)
        yt = nice_ticks(*self.ylim) if yticks is None else list(yticks)
        for i, v in enumerate(xt):
            px, _ = self.px(v, self.ylim[0])
            if grid:
                d.line([(px, y0), (px, y1)], fill=(225, 225, 225))
            d.line([(px, y1), (px, y1 + 4)], fill="black")
            lab = xticklabels[i] if xticklabels is not None else _fmt(v)
            d.text((px, y1 + 6), lab, fill="black", font=f, anchor="ma")
        for v in yt:
            _, py = self.px(self.xlim[0], v)
            if grid:
                d.line([(x0, py), (x1, py)], fill=(225, 225, 225))
            d.line([(x0 - 4, py), (x0, py)], fill="black")
            d.text((x0 - 6, py), _fmt(v), fill="black", font=f, anchor="rm")
        d.rectangle(self.box, outline="black")
        if self.title:
            d.text(
                ((x0 + x1) / 2, y0 - 6), self.title, fill="black", font=self.fig.font_b, anchor="md"
            )
        if self.xlabel:
            d.text(((x0 + x1) / 2, y1 + 24), self.xlabel, fill="black", font=f, anchor="ma")
        if self.ylabel:
            self.fig.vtext((x0 - 44, (y0 + y1) / 2), self.ylabel)

    def heatmap(self, z: np.ndarray, vmin=None, vmax=None):
        """``z[i, j]`` at x = xlim grid i, y = ylim grid j (cell centres span the limits)."""
        z = np.asarray(z, float)
        vmin = float(np.nanmin(z)) if vmin is None else vmin
        vmax = float(np.nanmax(z)) if vmax is None else vmax
        span = vmax - vmin if vmax > vmin else 1.0
        x0, y0, x1, y1 = self.box
        w, h = x1 - x0, y1 - y0
        t = (z - vmin) / span
        rgb = np.zeros((z.shape[1], z.shape[0], 3), np.uint8)
        for i in range(z.shape[0]):
            for j in range(z.shape[1]):
                rgb[z.shape[1] - 1 - j, i] = colour(t[i, j])
        img = Image.fromarray(rgb, "RGB").resize((w, h), Image.BILINEAR)
        self.fig.img.paste(img, (x0, y0))
        return vmin, vmax

    def colourbar(self, vmin: float, vmax: float, label: str = ""):
        x0, y0, x1, y1 = self.box
        bx0, bx1 = x1 + 10, x1 + 24
        for k in range(y1 - y0):
            self.fig.draw.line([(bx0, y1 - k), (bx1, y1 - k)], fill=colour(k / (y1 - y0 - 1)))
        self.fig.draw.rectangle((bx0, y0, bx1, y1), outline="black")
        for v in nice_ticks(vmin, vmax, 4):
            py = y1 - (v - vmin) / (vmax - vmin if vmax > vmin else 1) * (y1 - y0)
            self.fig.draw.text(
                (bx1 + 4, py), _fmt(v), fill="black", font=self.fig.font, anchor="lm"
            )
        if label:
            self.fig.draw.text((bx0, y0 - 6), label, fill="black", font=self.fig.font, anchor="ld")

    def line(self, x, y, col=(0, 0, 0), width: int = 2):
        px, py = self.px(x, y)
        pts = [(a, b) for a, b in zip(px, py, strict=True) if np.isfinite(a) and np.isfinite(b)]
        if len(pts) > 1:
            self.fig.draw.line(pts, fill=col, width=width)

    def points(self, x, y, col=(214, 39, 40), r: int = 4, outline=(0, 0, 0)):
        px, py = self.px(x, y)
        for a, b in zip(np.atleast_1d(px), np.atleast_1d(py), strict=True):
            if np.isfinite(a) and np.isfinite(b):
                self.fig.draw.ellipse((a - r, b - r, a + r, b + r), fill=col, outline=outline)

    def boxplot(self, xc: float, values: Sequence[float], width: float, col):
        v = np.asarray(values, float)
        v = v[np.isfinite(v)]
        if len(v) == 0:
            return
        q1, med, q3 = np.percentile(v, [25, 50, 75])
        iqr = q3 - q1
        lo = v[v >= q1 - 1.5 * iqr].min()
        hi = v[v <= q3 + 1.5 * iqr].max()
        d = self.fig.draw
        xl, _ = self.px(xc - width / 2, 0)
        xr, _ = self.px(xc + width / 2, 0)
        xm, _ = self.px(xc, 0)
        _, pq1 = self.px(0, q1)
        _, pq3 = self.px(0, q3)
        _, pmed = self.px(0, med)
        _, plo = self.px(0, lo)
        _, phi = self.px(0, hi)
        d.line([(xm, plo), (xm, pq1)], fill="black")
        d.line([(xm, pq3), (xm, phi)], fill="black")
        d.rectangle((xl, pq3, xr, pq1), fill=col, outline="black")
        d.line([(xl, pmed), (xr, pmed)], fill="white", width=2)
        rng = np.random.default_rng(0)
        jit = (rng.random(len(v)) - 0.5) * width * 0.6
        self.points(xc + jit, v, col=(20, 20, 20), r=2, outline=None)

    def hline(self, y: float, col=(120, 120, 120)):
        _, py = self.px(self.xlim[0], y)
        x0, _, x1, _ = self.box
        self.fig.draw.line([(x0, py), (x1, py)], fill=col)


class Figure:
    def __init__(self, width: int, height: int, title: str = ""):
        self.img = Image.new("RGB", (width, height), "white")
        self.draw = ImageDraw.Draw(self.img)
        self.font = font(12)
        self.font_b = font(14)
        if title:
            self.draw.text((width / 2, 8), title, fill="black", font=font(16), anchor="ma")

    def axes(self, box, xlim, ylim, **kw) -> Axes:
        return Axes(self, box, xlim, ylim, **kw)

    def vtext(self, centre, text: str):
        w = int(self.draw.textlength(text, font=self.font)) + 4
        tmp = Image.new("RGB", (w, 16), "white")
        ImageDraw.Draw(tmp).text((2, 0), text, fill="black", font=self.font)
        tmp = tmp.rotate(90, expand=True)
        self.img.paste(tmp, (int(centre[0] - 8), int(centre[1] - w / 2)))

    def text(self, xy, s: str, **kw):
        self.draw.text(xy, s, fill=kw.pop("fill", "black"), font=kw.pop("font", self.font), **kw)

    def legend(self, xy, entries: Sequence[tuple[str, tuple[int, int, int]]]):
        x, y = xy
        for name, col in entries:
            self.draw.rectangle((x, y, x + 12, y + 12), fill=col, outline="black")
            self.draw.text((x + 18, y + 6), name, fill="black", font=self.font, anchor="lm")
            y += 18

    def save(self, path: Path) -> Path:
        self.img.save(path, format="PNG")
        return path
