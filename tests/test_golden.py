"""The golden closed-loop trial: any change of the controller's behaviour fails here until the
golden file is refreshed on purpose (``python -m tests.golden_trial --write``).

Tolerances are tight (1e-4 relative, and 1e-4 of each series' range) but not bitwise, so that a
CPU with other vector instructions does not fail it; a change to a gain, a filter or the
physics moves these numbers by far more."""

from __future__ import annotations

import json

import pytest

from tests.golden_trial import GOLDEN, golden_run


@pytest.fixture(scope="module")
def fresh():
    return golden_run()


def test_golden_metrics(fresh):
    stored = json.loads(GOLDEN.read_text())
    for key, value in stored["metrics"].items():
        assert fresh["metrics"][key] == pytest.approx(value, rel=1e-4, abs=1e-9), key


def test_golden_time_series(fresh):
    stored = json.loads(GOLDEN.read_text())
    assert fresh["times_s"] == stored["times_s"]
    for key, values in stored["samples"].items():
        scale = max(abs(v) for v in values) or 1.0
        assert fresh["samples"][key] == pytest.approx(values, rel=1e-4, abs=1e-4 * scale), key
