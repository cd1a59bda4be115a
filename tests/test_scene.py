"""Composed scenes: every scene compiles and steps cleanly; the model command and its errors."""

from __future__ import annotations

import csv
import subprocess
import sys

import imageio.v3 as iio
import mujoco
import numpy as np
import pytest

from exolift.sim.anthropometry import Subject
from exolift.sim.boxes import BoxPlacement, UnknownBoxTypeError
from exolift.sim.paths import MissingAssetError
from exolift.sim.scene import FLOOR_STYLES, SceneConfig, build_model, default_boxes
from tests.conftest import SUBJECTS, noisy_controls, warnings_raised

SCENES = {
    "full": SceneConfig(),
    "no_exo": SceneConfig(exo=False),
    "exo_no_boxes": SceneConfig(boxes=()),
    "clutter_table": SceneConfig(table=True, clutter=6, floor="concrete", seed=3),
}


@pytest.mark.parametrize("scene", list(SCENES))
@pytest.mark.parametrize("subject", SUBJECTS, ids=lambda s: s.id)
def test_scene_steps_two_seconds_without_warnings(subject, scene):
    model, _ = build_model(subject, SCENES[scene])
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    steps = int(round(2.0 / model.opt.timestep))
    for k in range(steps):
        if k % 10 == 0:
            data.ctrl[:] = noisy_controls(model, rng, 0.02)
        mujoco.mj_step(model, data)
    assert warnings_raised(data) == {}
    assert np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all()
    # nothing fell through the floor
    assert data.xpos[1:, 2].min() > -0.05


def test_no_exo_scene_is_the_same_human(mean_subject):
    with_exo, _ = build_model(mean_subject, SceneConfig(boxes=()))
    without, _ = build_model(mean_subject, SceneConfig(exo=False, boxes=()))
    for i in range(without.nbody):
        name = without.body(i).name
        if name.startswith("human/"):
            j = with_exo.body(name).id
            assert with_exo.body_mass[j] == without.body_mass[i]
            np.testing.assert_array_equal(with_exo.body_inertia[j], without.body_inertia[i])
    assert all(not without.body(i).name.startswith("exo/") for i in range(without.nbody))
    assert without.neq == 0 and with_exo.neq == 4


def test_default_boxes_are_5_10_15_kg(mean_subject):
    from exolift.sim.boxes import load_catalogue

    cat = load_catalogue()
    model, _ = build_model(mean_subject, SceneConfig(exo=False))
    masses = sorted(
        model.body_subtreemass[model.body(f"box_{b.name}").id] for b in default_boxes(cat)
    )
    assert masses == pytest.approx([5.0, 10.0, 15.0], abs=1e-9)


def test_unknown_box_type_and_floor_are_refused(mean_subject):
    bad = (
        BoxPlacement(name="x", type_id="no_such_box", layout_id="p05_plates_flat", pos_xy=(1, 0)),
    )
    with pytest.raises(UnknownBoxTypeError, match="known types"):
        build_model(mean_subject, SceneConfig(boxes=bad))
    with pytest.raises(ValueError, match="floor"):
        SceneConfig(floor="lava")
    assert "checker" in FLOOR_STYLES


def test_missing_asset_names_the_file_and_the_fix(tmp_path, monkeypatch, mean_subject):
    from exolift import sim

    monkeypatch.setattr(sim.paths, "ASSETS_DIR", tmp_path)
    with pytest.raises(MissingAssetError) as err:
        sim.paths.asset_path("exo", "exo.xml")
    assert str(tmp_path / "exo" / "exo.xml") in str(err.value)
    assert "reinstall" in str(err.value)


def _exolift(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "exolift", *args], capture_output=True, text=True, timeout=300
    )


def test_model_command_writes_a_loadable_model_and_pictures(tmp_path):
    out = tmp_path / "model"
    res = _exolift("model", "--height-m", "1.76", "--mass-kg", "72", "--out", str(out))
    assert res.returncode == 0, res.stderr
    model = mujoco.MjModel.from_xml_path(str(out / "model.xml"))
    ref, _ = build_model(Subject(1.76, 72.0))
    assert (model.nq, model.nv, model.nu, model.nbody, model.neq) == (
        ref.nq,
        ref.nv,
        ref.nu,
        ref.nbody,
        ref.neq,
    )
    with open(out / "segments.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert sum(float(r["mass_kg"]) for r in rows) == pytest.approx(72.0, abs=1e-4)
    assert {"segment", "mass_kg", "length_m", "com_z_m"} <= set(rows[0])
    for name in ("tracking.png", "side.png", "exo_hip_rgb.png"):
        img = iio.imread(out / name)
        assert img.shape == (480, 640, 3)
        assert img.std() > 10, f"{name} looks blank"


def test_model_command_without_exo(tmp_path):
    out = tmp_path / "m"
    res = _exolift(
        "model", "--height-m", "1.6", "--mass-kg", "55", "--no-exo", "--no-boxes", "--out", str(out)
    )
    assert res.returncode == 0, res.stderr
    model = mujoco.MjModel.from_xml_path(str(out / "model.xml"))
    assert all(not model.body(i).name.startswith(("exo/", "box_")) for i in range(model.nbody))
    assert not (out / "exo_hip_rgb.png").exists()


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--height-m", "2.3", "--mass-kg", "70"], "height"),
        (["--height-m", "1.8", "--mass-kg", "30"], "mass"),
    ],
)
def test_model_command_bad_input_is_one_line_and_writes_nothing(tmp_path, args, fragment):
    out = tmp_path / "bad"
    res = _exolift("model", *args, "--out", str(out))
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0] and lines[0].startswith("exolift: error:")
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []
