"""Progress lines without a terminal: periodic, with the fraction and the time left."""

from __future__ import annotations

import io

from exolift.experiments.progress import Progress


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_plain_lines_every_interval_when_not_a_tty(monkeypatch):
    monkeypatch.delenv("EXOLIFT_PROGRESS", raising=False)
    monkeypatch.setenv("EXOLIFT_PROGRESS_EVERY_S", "10")
    out, clock = io.StringIO(), _Clock()
    with Progress("trial baseline/strong", stream=out, clock=clock) as bar:
        for k in range(1, 11):  # 10 % per 4 s of wall time
            clock.t += 4.0
            bar.update(k / 10)
    lines = out.getvalue().splitlines()
    # lines at 12 s (30 %), 24 s (60 %), 36 s (90 %), then the closing line at 40 s (100 %)
    assert lines == [
        "exolift: trial baseline/strong:  30 % (12 s elapsed, ~28 s left)",
        "exolift: trial baseline/strong:  60 % (24 s elapsed, ~16 s left)",
        "exolift: trial baseline/strong:  90 % (36 s elapsed, ~4 s left)",
        "exolift: trial baseline/strong: 100 % (40 s elapsed)",
    ]


def test_short_work_prints_nothing_and_zero_silences(monkeypatch):
    out, clock = io.StringIO(), _Clock()
    with Progress("quick", stream=out, clock=clock) as bar:
        clock.t += 1.0
        bar.update(1.0)
    assert out.getvalue() == ""
    monkeypatch.setenv("EXOLIFT_PROGRESS", "0")
    with Progress("silent", stream=out, clock=clock) as bar:
        for k in range(1, 5):
            clock.t += 60.0
            bar.update(k / 4)
    assert out.getvalue() == ""
