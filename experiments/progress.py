"""Progress of long work on stderr: a tqdm bar on a terminal, plain lines elsewhere.

On a terminal: a bar with the time left. Without one (a log file, a CI job, a pipe): one line
``exolift: <label>: 42 % (12 s elapsed, ~16 s left)`` every ``EXOLIFT_PROGRESS_EVERY_S``
seconds (default 10) and one when the work ends, so that a job that runs for minutes is seen
to be alive. ``EXOLIFT_PROGRESS=0`` silences both; ``EXOLIFT_PROGRESS=1`` forces the bar.
"""

from __future__ import annotations

import os
import sys
import time

from tqdm import tqdm

DEFAULT_EVERY_S = 10.0


class Progress:
    """``with Progress("label") as bar: bar.update(fraction)``; ``fraction`` in [0, 1]."""

    def __init__(self, label: str, *, total: int = 1000, stream=None, clock=time.monotonic):
        self.label = label
        self.total = total
        self._bar = None
        self._done = 0
        self._stream = stream
        self._clock = clock
        self._plain = False
        self._t0 = self._last = 0.0
        self._every = DEFAULT_EVERY_S

    def __enter__(self) -> Progress:
        stream = self._stream or sys.stderr
        mode = os.environ.get("EXOLIFT_PROGRESS")
        tty = stream.isatty() if hasattr(stream, "isatty") else False
        if mode != "0" and (tty or mode == "1"):
            self._bar = tqdm(
                total=self.total,
                desc=self.label,
                leave=False,
                unit="‰",
                file=stream,
                bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining}",
            )
        elif mode != "0":
            self._plain = True
            self._stream = stream
            try:
                self._every = max(0.1, float(os.environ.get("EXOLIFT_PROGRESS_EVERY_S", "")))
            except ValueError:
                self._every = DEFAULT_EVERY_S
            self._t0 = self._last = self._clock()
        return self

    def _line(self, now: float) -> None:
        frac = self._done / self.total
        elapsed = now - self._t0
        left = f", ~{elapsed * (1 - frac) / frac:.0f} s left" if 0 < frac < 1 else ""
        print(
            f"exolift: {self.label}: {100 * frac:3.0f} % ({elapsed:.0f} s elapsed{left})",
            file=self._stream,
            flush=True,
        )
        self._last = now

    def update(self, fraction: float) -> None:
        n = int(round(min(max(fraction, 0.0), 1.0) * self.total))
        if n <= self._done:
            return
        if self._bar is not None:
            self._bar.update(n - self._done)
        self._done = n
        if self._plain:
            now = self._clock()
            if now - self._last >= self._every:
                self._line(now)

    def __exit__(self, exc_type, *exc) -> None:
        if self._bar is not None:
            self._bar.close()
        if self._plain and exc_type is None and self._last > self._t0:
            self._line(self._clock())  # a closing line, for work that printed any
