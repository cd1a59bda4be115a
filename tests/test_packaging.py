"""The package as a user installs it: one import name, a complete wheel, the entry points.

The wheel is built from a copy of the tracked tree (so that nothing lying around in the
checkout can make it pass), then unpacked into a folder of its own and imported from there.
"""

from __future__ import annotations

import configparser
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: The folders setuptools maps to ``exolift.<name>``, and the root package itself.
MAPPED = ("sim", "controllers", "perception", "experiments", "assets", "benchmarks")


def _tracked_files() -> list[str]:
    out = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    )
    return [f for f in out.stdout.splitlines() if (ROOT / f).is_file()]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    if shutil.which("git") is None:
        pytest.skip("git is needed to list the tracked files")
    src = tmp_path_factory.mktemp("src")
    for rel in _tracked_files():
        (src / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, src / rel)
    dist = tmp_path_factory.mktemp("dist")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation"]
        + ["-w", str(dist), str(src)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (whl,) = dist.glob("exolift-*.whl")
    return whl


@pytest.fixture(scope="module")
def unpacked(wheel, tmp_path_factory) -> Path:
    site = tmp_path_factory.mktemp("site")
    with zipfile.ZipFile(wheel) as z:
        z.extractall(site)
    return site


def test_only_exolift_at_the_top_of_the_wheel(wheel):
    with zipfile.ZipFile(wheel) as z:
        top = {name.split("/")[0] for name in z.namelist()}
    version = wheel.name.split("-")[1]
    assert top == {"exolift", f"exolift-{version}.dist-info"}


def test_every_shipped_asset_is_in_the_wheel(wheel):
    """Each file under ``assets/`` that git tracks is package data of ``exolift.assets``."""
    assets = [f for f in _tracked_files() if f.startswith("assets/")]
    assert any(f.endswith(".pt") for f in assets) and "assets/perception/SHA256SUMS" in assets
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
    missing = [f for f in assets if f"exolift/{f}" not in names]
    assert missing == []


def test_every_module_is_in_the_wheel(wheel):
    modules = [f for f in _tracked_files() if f.endswith(".py") and f.split("/")[0] in MAPPED]
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
    assert [f for f in modules if f"exolift/{f}" not in names] == []
    assert "exolift/__init__.py" in names and "exolift/__main__.py" in names


def test_entry_points(wheel):
    with zipfile.ZipFile(wheel) as z:
        (ep,) = [n for n in z.namelist() if n.endswith(".dist-info/entry_points.txt")]
        text = z.read(ep).decode()
    cfg = configparser.ConfigParser()
    cfg.read_string(text)
    assert cfg["console_scripts"]["exolift"] == "exolift.experiments.cli:main"
    assert cfg["gymnasium.envs"]["exolift"].startswith("exolift.experiments.")


def _python(site: Path, code: str) -> subprocess.CompletedProcess:
    """Run ``code`` with the unpacked wheel first on the path, outside the checkout."""
    return subprocess.run(
        [sys.executable, "-c", f"import sys; sys.path.insert(0, {str(site)!r}); {code}"],
        cwd=site,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_installed_wheel_imports_as_exolift_only(unpacked):
    r = _python(
        unpacked,
        "import exolift, exolift.sim.paths as p;"
        "print(exolift.__file__); print(p.asset_path('perception', 'SHA256SUMS'))",
    )
    assert r.returncode == 0, r.stderr
    lines = r.stdout.split()
    assert all(Path(x).is_relative_to(unpacked) for x in lines), lines
    for bare in MAPPED:
        r = _python(unpacked, f"import {bare}")
        assert r.returncode != 0 and "ModuleNotFoundError" in r.stderr, bare


def test_installed_wheel_finds_every_asset_the_code_locates(unpacked):
    """The locators (catalogue, weights, MJCF, tables) resolve inside the installed package."""
    code = (
        "from exolift.sim.boxes import default_catalogue_path, load_catalogue;"
        "from exolift.perception.pipeline import default_weights_dir;"
        "from exolift.sim.paths import asset_path;"
        "load_catalogue();"
        "w = default_weights_dir();"
        "assert all((w / n).is_file() for n in ('detector_head.pt', 'classifier_cnn.pt',"
        " 'classifier_attention.pt', 'SHA256SUMS', 'metrics.json', 'COMMAND.txt'));"
        "[asset_path(*p.split('/')) for p in ('exo/exo.xml', 'scene/scene.xml',"
        " 'human/deleva_male.csv', 'human/muscles.toml')];"
        "print(default_catalogue_path()); print(w)"
    )
    r = _python(unpacked, code)
    assert r.returncode == 0, r.stderr
    assert all(Path(x).is_relative_to(unpacked / "exolift" / "assets") for x in r.stdout.split())


def test_version_on_the_command_line():
    import exolift

    for cmd in (["-m", "exolift", "--version"], ["-m", "exolift.experiments", "--version"]):
        r = subprocess.run([sys.executable, *cmd], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert r.stdout.strip() == f"exolift {exolift.__version__}"
    assert exolift.__version__ != "0+unknown"
