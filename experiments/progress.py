"""A progress bar on stderr (tqdm) with an estimate of the time left; silent when not a TTY
unless ``EXOLIFT_PROGRESS=1``."""

from __future__ import annotations

import os
import sys

from tqdm import tqdm


class Progress:
    """``with Progress("label") as bar: bar.update(fraction)``; ``fraction`` in [0, 1]."""

    def __init__(self, label: str, *, total: int = 1000) -> None:
        self.label = label
        self.total = total
        self._bar = None
        self._done = 0

    def __enter__(self) -> Progress:
        disable = not (sys.stderr.isatty() or os.environ.get("EXOLIFT_PROGRESS") == "1")
        self._bar = tqdm(
            total=self.total,
            desc=self.label,
            disable=disable,
            leave=False,
            unit="‰",
            bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining}",
        )
        return self

    def update(self, fraction: float) -> None:
        n = int(round(min(max(fraction, 0.0), 1.0) * self.total))
        if n > self._done and self._bar is not None:
            self._bar.update(n - self._done)
            self._done = n

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.close()
