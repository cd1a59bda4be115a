"""The package's architecture holds: one home for each shared fact, errors, layering, outputs."""

from __future__ import annotations

import ast
import importlib
import inspect
import json
import os
import pkgutil
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import exolift
from exolift import vocabulary as vocab
from exolift.errors import ExoliftError
from exolift.experiments.trial import schema
from exolift.io import atomic_dir, write_text_atomic
from exolift.provenance import provenance

ROOT = Path(__file__).resolve().parents[1]
SOURCE_DIRS = ("exolift", "sim", "controllers", "perception", "experiments", "benchmarks")
BARE = ("sim", "controllers", "perception", "experiments", "assets", "benchmarks")


def _modules() -> list[str]:
    names = ["exolift"]
    for info in pkgutil.walk_packages(exolift.__path__, "exolift."):
        names.append(info.name)
    for sub in ("sim", "controllers", "perception", "experiments", "benchmarks"):
        pkg = importlib.import_module(f"exolift.{sub}")
        names.append(pkg.__name__)
        names += [i.name for i in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + ".")]
    return sorted(set(names))


def _sources() -> list[Path]:
    return [p for d in SOURCE_DIRS for p in (ROOT / d).rglob("*.py")]


def test_no_module_imports_a_bare_top_level_name():
    bad = []
    for path in [*_sources(), *(ROOT / "tests").rglob("*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            bad += [
                f"{path.relative_to(ROOT)}:{node.lineno} {n}"
                for n in names
                if n.split(".")[0] in BARE
            ]
    assert bad == []


def test_every_exception_a_user_can_cause_is_an_exolift_error():
    """Each exception class exolift defines derives from ExoliftError (the CLI's one line)."""
    found = []
    for name in _modules():
        if name.endswith("__main__"):
            continue
        mod = importlib.import_module(name)
        for obj in vars(mod).values():
            if inspect.isclass(obj) and issubclass(obj, BaseException):
                if obj.__module__ == mod.__name__:
                    found.append(obj)
    assert len(found) >= 15  # the walk saw the package's errors
    assert [c.__qualname__ for c in found if not issubclass(c, ExoliftError)] == []


def test_perception_never_imports_the_experiments_layer():
    for path in (ROOT / "perception").rglob("*.py"):
        assert "exolift.experiments" not in path.read_text(), path.name
    for path in [*(ROOT / "sim").rglob("*.py"), *(ROOT / "controllers").rglob("*.py")]:
        text = path.read_text()
        assert "exolift.experiments" not in text and "exolift.perception" not in text, path.name


# -- one home for each shared fact ------------------------------------------------------------
def test_the_vocabulary_is_declared_once_and_used_everywhere():
    from exolift.controllers import cascade, law
    from exolift.experiments.analysis import stats
    from exolift.experiments.campaign import design
    from exolift.experiments.cli import build_parser
    from exolift.experiments.trial import options, spec
    from exolift.sim import boxes

    assert boxes.payload_class is vocab.payload_class
    assert cascade.ABLATIONS is vocab.ABLATIONS is options.ABLATIONS
    assert options.PERCEPTION_MODES is vocab.PERCEPTION_MODES
    assert law.LEVELS is vocab.PAYLOAD_CLASSES is stats.CLASSES
    assert spec.PAYLOADS_KG is vocab.PAYLOADS_KG is design.PAYLOADS_KG
    assert spec.CONDITIONS is vocab.CONDITIONS
    trial = build_parser()._subparsers._group_actions[0].choices["trial"]
    choices = {a.dest: a.choices for a in trial._actions if a.choices}
    assert tuple(choices["protocol"]) == vocab.PROTOCOLS
    assert tuple(choices["condition"]) == vocab.CONDITIONS
    assert tuple(choices["perception"]) == vocab.PERCEPTION_MODES


def test_payload_classes_by_mass_and_name():
    assert [vocab.payload_class(kg) for kg in (0.0, 5.0, 7.49, 7.5, 10.0, 12.5, 12.51, 15.0)] == [
        0,
        0,
        0,
        1,
        1,
        1,
        2,
        2,
    ]
    names = [vocab.payload_class_name(vocab.payload_class(kg)) for kg in vocab.PAYLOADS_KG]
    assert names == list(vocab.PAYLOAD_CLASSES)
    assert vocab.payload_class_name(vocab.NO_CLASS) == "none"
    with pytest.raises(ExoliftError):
        vocab.payload_class_name(3)
    with pytest.raises(ExoliftError):
        vocab.payload_class(float("nan"))


def test_one_atomic_writer():
    """No module but exolift.io renames temporary files into place."""
    writers = [
        p.relative_to(ROOT).as_posix()
        for p in _sources()
        if "os.replace(" in p.read_text() or "mkstemp(" in p.read_text()
    ]
    assert writers == ["exolift/io.py"]


def test_outputs_are_readable_by_others(tmp_path):
    old = os.umask(0o022)
    try:
        with atomic_dir(tmp_path / "out") as d:
            (d / "a.txt").write_text("x")
        write_text_atomic(tmp_path / "f.json", "{}")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "out").stat().st_mode) == 0o755
    assert stat.S_IMODE((tmp_path / "f.json").stat().st_mode) == 0o644
    assert (tmp_path / "out" / "a.txt").read_text() == "x"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.json", "out"]


def test_provenance_names_the_package_the_commit_and_the_libraries():
    p = provenance()
    assert p["exolift"] == exolift.__version__
    for lib in ("mujoco", "numpy", "scipy", "torch", "scikit-learn", "statsmodels"):
        assert p[lib], lib
    import mujoco

    assert p["mujoco"] == mujoco.__version__
    if (ROOT / ".git").exists():
        head = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True
        ).stdout.strip()
        assert p["git"]["commit"] == head
    json.dumps(p)


# -- the trial folder's schema ----------------------------------------------------------------
def _table(n=4, muscles=("esl_l", "bf_r")):
    cols = schema.timeseries_columns(muscles)
    return {k: np.zeros(n, dtype=c.dtype) for k, c in cols.items()}


def test_schema_accepts_its_own_table_and_catches_each_kind_of_drift():
    ts = _table()
    schema.check_timeseries(ts)
    missing = dict(ts)
    del missing["tau_adj_nm"]
    with pytest.raises(schema.SchemaError, match="missing \\['tau_adj_nm'\\]"):
        schema.check_timeseries(missing)
    with pytest.raises(schema.SchemaError, match="undeclared \\['new_thing'\\]"):
        schema.check_timeseries({**ts, "new_thing": np.zeros(4)})
    with pytest.raises(schema.SchemaError, match="lift_phase is float64"):
        schema.check_timeseries({**ts, "lift_phase": np.zeros(4)})
    with pytest.raises(schema.SchemaError, match="different lengths"):
        schema.check_timeseries({**ts, "k_pyl": np.zeros(3)})
    # every declared name carries its unit
    units = ("_s", "_rad", "_rad_s", "_rad_s2", "_nm", "_n", "_a", "_kg")
    unitless = {"k_pyl", "payload_class_est", "lift_phase", "watchdog_scale"}
    assert all(c.endswith(units) or c in unitless for c in schema.TIMESERIES)


def test_summary_schema_catches_a_missing_key_and_a_wrong_version():
    good = {k: (t[0] if isinstance(t, tuple) else t)() for k, t in schema.SUMMARY.items()}
    good.update(schema_version=schema.SCHEMA_VERSION, protocol="validation", boxes=[])
    good["metrics"] = {
        k: (t[0] if isinstance(t, tuple) else t)() for k, t in schema.METRICS.items()
    }
    schema.check_summary(good)
    with pytest.raises(schema.SchemaError, match="lacks 'boxes'"):
        schema.check_summary({k: v for k, v in good.items() if k != "boxes"})
    with pytest.raises(schema.SchemaError, match="schema_version"):
        schema.check_summary({**good, "schema_version": schema.SCHEMA_VERSION + 1})
    with pytest.raises(schema.SchemaError, match="'seed'"):
        schema.check_summary({**good, "seed": "0"})


# -- Gymnasium ---------------------------------------------------------------------------------
def _fresh(code: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT.parent
    )


def test_gymnasium_finds_the_env_through_its_plugin_entry_point():
    """The ``gymnasium.envs`` entry point registers the id without importing the simulation."""
    r = _fresh(
        "import importlib.metadata as md, sys, gymnasium as gym;"
        "(ep,) = [e for e in md.entry_points(group='gymnasium.envs') if e.name == 'exolift'];"
        "ep.load()();"
        "assert 'exolift/Lift-v0' in gym.registry;"
        "assert 'mujoco' not in sys.modules, 'registering must stay light';"
        "env = gym.make('exolift/Lift-v0'); print(type(env.unwrapped).__name__)"
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[-1] == "LiftEnv"


def test_gymnasium_make_with_the_module_prefix_in_a_fresh_interpreter():
    r = _fresh(
        "import gymnasium as gym;"
        "env = gym.make('exolift.experiments.envs:exolift/Lift-v0');"
        "print(env.spec.id, type(env.unwrapped).__name__)"
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[-2:] == ["exolift/Lift-v0", "LiftEnv"]
