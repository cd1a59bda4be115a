"""exolift.cache and the calibration it memorises across processes: a value read back is
bitwise the one computed, any change of the inputs or of the code is a miss, and the cache
never reads or overwrites what it did not write."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exolift import cache
from exolift.controllers.law import LawParams
from exolift.experiments.trial import calibration as cal
from exolift.sim.anthropometry import Subject

KIND = "test_kind"


@pytest.fixture
def folder(tmp_path, monkeypatch):
    monkeypatch.setenv(cache.CACHE_ENV, str(tmp_path / "c"))
    return tmp_path / "c"


def test_the_cache_folder_follows_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv(cache.CACHE_ENV, str(tmp_path / "x"))
    assert cache.cache_dir() == tmp_path / "x"
    for off in ("off", "OFF", "0", "none", " "):
        monkeypatch.setenv(cache.CACHE_ENV, off)
        assert cache.cache_dir() is None
    monkeypatch.delenv(cache.CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache.cache_dir() == tmp_path / "xdg" / "exolift"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache.cache_dir() == tmp_path / "home" / ".cache" / "exolift"


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(allow_nan=False, allow_infinity=False, allow_subnormal=True), min_size=1),
    st.integers(0, 2**40),
)
def test_a_value_read_back_is_bitwise_the_value_stored(tmp_path_factory, value, seed):
    old = os.environ.get(cache.CACHE_ENV)
    os.environ[cache.CACHE_ENV] = str(tmp_path_factory.mktemp("c"))
    try:
        inputs = {"seed": seed, "x": [1.5, "a"]}
        assert cache.lookup(KIND, inputs) is None
        path = cache.store(KIND, inputs, value)
        assert path is not None and path.is_file()
        back = cache.lookup(KIND, inputs)
        assert [x.hex() for x in back] == [float(x).hex() for x in value]
    finally:
        if old is None:
            os.environ.pop(cache.CACHE_ENV)
        else:
            os.environ[cache.CACHE_ENV] = old


def test_other_inputs_other_code_or_cache_off_is_a_miss(folder, monkeypatch):
    inputs = {"a": 1.0, "b": [2, 3]}
    cache.store(KIND, inputs, [4.0, 5.0])
    assert cache.lookup(KIND, inputs) == [4.0, 5.0]
    assert cache.lookup(KIND, {"a": 1.0 + 1e-16 * 2, "b": [2, 3]}) is None
    assert cache.lookup(KIND, {"a": 1.0, "b": [2, 4]}) is None
    assert cache.lookup("other_kind", inputs) is None
    monkeypatch.setattr(cache, "code_key", lambda: "another build")
    assert cache.lookup(KIND, inputs) is None
    monkeypatch.undo()
    monkeypatch.setenv(cache.CACHE_ENV, "off")
    assert cache.lookup(KIND, inputs) is None
    assert cache.store(KIND, {"new": 1}, [1.0]) is None
    # only the one entry was ever written
    assert len(list(folder.rglob("*.json"))) == 1


def test_entries_not_ours_or_edited_are_not_read_and_not_overwritten(folder):
    inputs = {"a": 1}
    path = cache.entry_path(KIND, inputs)
    path.parent.mkdir(parents=True)
    for text in ("not json", json.dumps({"value": [1.0]}), "[1.0]"):
        path.write_text(text)
        assert cache.lookup(KIND, inputs) is None
        assert cache.store(KIND, inputs, [2.0]) is None
        assert path.read_text() == text  # left as it was
    path.unlink()
    cache.store(KIND, inputs, [2.0])
    raw = json.loads(path.read_text())
    assert raw["written_by"] == cache.WRITER and raw["inputs"] == inputs
    for edit in ({"inputs": {"a": 2}}, {"value": [math.nan]}, {"value": []}, {"value": ["1"]}):
        path.write_text(json.dumps({**raw, **edit}))
        assert cache.lookup(KIND, inputs) is None, edit
    # non-finite values are not stored
    assert cache.store(KIND, {"b": 1}, [math.inf]) is None


def test_an_unwritable_folder_only_means_no_cache(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv(cache.CACHE_ENV, str(blocker / "c"))  # under a file: cannot be made
    assert cache.store(KIND, {"a": 1}, [1.0]) is None
    assert cache.lookup(KIND, {"a": 1}) is None


def test_the_code_key_covers_the_code_and_the_assets(tmp_path, monkeypatch):
    covered = {p for pkg in cache._PACKAGES for p in cache._files(pkg)[1]}
    assert Path(cal.__file__).resolve() in {p.resolve() for p in covered}
    names = {p.name for p in covered}
    assert {"cascade.py", "human.py", "law.py"} <= names  # controllers, sim
    assert any(p.suffix == ".xml" for p in covered)  # the MJCF assets
    # one byte of one covered file changes the key
    f = tmp_path / "m.py"
    f.write_text("x = 1\n")
    monkeypatch.setattr(cache, "_files", lambda pkg: (tmp_path, [f]))
    cache.code_key.cache_clear()
    try:
        k1 = cache.code_key()
        f.write_text("x = 2\n")
        cache.code_key.cache_clear()
        assert cache.code_key() != k1
    finally:
        monkeypatch.undo()
        cache.code_key.cache_clear()


def test_calibration_is_computed_once_then_read_back_bitwise(folder, monkeypatch):
    calls = []

    def fake_peak(subject, law, payload, *, seed, k_pyl):
        calls.append(payload)
        return (0.1 + payload / 3.0) * k_pyl  # not a round number in binary

    monkeypatch.setattr(cal, "delivered_peak_nm", fake_peak)
    subject, law = Subject(height_m=1.81, mass_kg=77.0, id="c"), LawParams()
    cal.calibration_peaks.cache_clear()
    first = cal.calibration_peaks(subject, law, seed=5)
    assert calls == [5.0, 15.0]
    want = tuple((0.1 + p / 3.0) * cal.PROBE_K_PYL / cal.PROBE_K_PYL for p in (5.0, 15.0))
    assert first == want
    cal.calibration_peaks.cache_clear()  # a new process: only the disk remains
    second = cal.calibration_peaks(subject, law, seed=5)
    assert calls == [5.0, 15.0]  # not recomputed
    assert [x.hex() for x in second] == [x.hex() for x in first]
    entry = cache.entry_path(cal.CACHE_KIND, cal.cache_inputs(subject, law, 5))
    raw = json.loads(entry.read_text())  # a person can read what it holds
    assert raw["inputs"]["subject"]["mass_kg"] == 77.0 and raw["inputs"]["seed"] == 5
    # another seed, subject or law is computed anew
    for args in (
        (subject, law, 6),
        (Subject(height_m=1.81, mass_kg=78.0, id="c"), law, 5),
        (subject, LawParams(k_v=5.6), 5),
    ):
        n = len(calls)
        cal.calibration_peaks(args[0], args[1], seed=args[2])
        assert len(calls) == n + 2
    cal.calibration_peaks.cache_clear()
