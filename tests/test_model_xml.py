"""``exolift model``'s ``model.xml``: portable MJCF (no ``/`` in names, no ``<frame>``) with a
``stand`` keyframe at the trial's initial state."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest

from exolift.experiments.model_cmd import write_model
from exolift.experiments.trial.scenario import Scenario
from exolift.experiments.trial.spec import TrialSpec
from exolift.sim.anthropometry import Subject
from exolift.sim.mjcf_export import portable_mjcf
from exolift.sim.scene import SceneConfig, build_model

SUBJECT = Subject(height_m=1.76, mass_kg=72)


def _flat(name: str) -> str:
    return name.replace("/", "_")


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("model") / "s1"
    write_model(subject=SUBJECT, out=out, width=64, height=48)
    return out / "model.xml"


@pytest.fixture(scope="module")
def built():
    model, _ = build_model(SUBJECT, SceneConfig())
    return model


@pytest.fixture(scope="module")
def loaded(written):
    return mujoco.MjModel.from_xml_path(str(written))


def _stand(model):
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("stand").id)
    mujoco.mj_forward(model, data)
    return data


def test_no_slash_in_names_and_no_frames(written):
    root = ET.parse(written).getroot()
    assert root.find(".//frame") is None
    slashed = [
        (el.tag, attr, v)
        for el in root.iter()
        for attr, v in el.attrib.items()
        if "/" in v and not (attr.startswith("file") or attr.endswith("dir"))
    ]
    assert slashed == []
    names = [el.get("name") for el in root.iter() if el.get("name")]
    assert "human_pelvis" in names and "exo_belt" in names
    assert [k.get("name") for k in root.iter("key")] == ["stand"]


def test_loads_as_the_built_model(loaded, built):
    for attr in ("nbody", "njnt", "nq", "nv", "nu", "nsensor", "ngeom", "nsite", "ntendon", "neq"):
        assert getattr(loaded, attr) == getattr(built, attr), attr
    assert abs(loaded.body_mass.sum() - built.body_mass.sum()) < 1e-9
    for b in range(built.nbody):
        mine = loaded.body(_flat(built.body(b).name))
        np.testing.assert_allclose(mine.pos, built.body_pos[b], atol=1e-9)
        np.testing.assert_allclose(mine.quat, built.body_quat[b], atol=1e-9)
        assert abs(mine.mass[0] - built.body_mass[b]) < 1e-9
    for g in range(built.ngeom):
        mine = loaded.geom(_flat(built.geom(g).name))
        np.testing.assert_allclose(mine.pos, built.geom_pos[g], atol=1e-6)
    np.testing.assert_allclose(loaded.qpos0, built.qpos0, atol=1e-9)
    assert loaded.nkey == 1 and built.nkey == 0


def test_stand_keyframe_is_the_trial_initial_state(loaded):
    spec = TrialSpec(subject=SUBJECT, condition="medium")
    scenario = Scenario(spec, np.random.default_rng(spec.seed))
    scenario.initial_state(z_offset=-scenario.calibrate_sink()[0])
    trial, td = scenario.model, scenario.data
    data = _stand(loaded)
    n = 0
    for b in range(1, trial.nbody):
        name = trial.body(b).name
        if name.startswith(("human/", "exo/")):
            np.testing.assert_allclose(
                data.xpos[loaded.body(_flat(name)).id], td.xpos[b], atol=1e-6
            )
            n += 1
    assert n > 20
    # feet on the floor: the soles in contact, at most a few mm into it
    soles = [data.site_xpos[loaded.site(f"human_foot_{s}_sole").id][2] for s in ("l", "r")]
    assert all(-0.01 < z < 0.005 for z in soles)


def test_stand_starts_carried_by_the_floor(loaded):
    """Zero controls (no muscle drive, no reserve torques): the floor carries the subject at
    the start (the trial's sink), so the pelvis moves less than 5 mm in the first 0.1 s. The
    passive body then folds (nothing holds its joints): this is not a balance test."""
    data = _stand(loaded)
    assert not data.ctrl.any()
    pelvis = loaded.body("human_pelvis").id
    z0 = data.xpos[pelvis][2]
    root_v = loaded.joint("human_root").dofadr[0]
    assert abs(data.qacc[root_v + 2]) < 0.3 * 9.81
    for _ in range(int(round(0.1 / loaded.opt.timestep))):
        mujoco.mj_step(loaded, data)
        assert abs(data.xpos[pelvis][2] - z0) < 0.005


def test_loads_steps_and_renders_in_dm_control(written):
    from dm_control import mjcf

    mjcf_model = mjcf.from_path(str(written))
    assert mjcf_model.find("body", "human_pelvis") is not None
    physics = mjcf.Physics.from_mjcf_model(mjcf_model)
    with physics.reset_context():
        physics.data.qpos[:] = physics.model.key_qpos[0]
    t0 = physics.data.time
    for _ in range(10):
        physics.step()
    assert physics.data.time > t0
    img = physics.render(height=48, width=64)
    assert img.shape == (48, 64, 3) and img.std() > 0


FRAMES = """
<mujoco>
  <compiler angle="degree" eulerseq="zyx"/>
  <default><default class="a/red"><geom rgba="1 0 0 1"/></default></default>
  <worldbody>
    <frame name="f/1" pos="0.1 0.2 0.3" euler="30 20 10" childclass="a/red">
      <body name="x/b" pos="0.3 0 0.1" axisangle="0 0 1 40">
        <joint name="x/j" type="hinge" axis="0 1 0"/>
        <geom name="x/g" size="0.1" mass="1"/>
        <frame pos="0 0.1 0" xyaxes="0 1 0 -1 0 0">
          <geom name="x/cap" type="capsule" fromto="0 0 0 0.2 0 0.1" size="0.02"/>
          <site name="x/s" pos="0.1 0 0" zaxis="1 1 0"/>
        </frame>
      </body>
      <light name="l/1" pos="0 0 2" dir="0 0 -1"/>
      <camera name="c/1" pos="1 0 0" quat="0.5 0.5 0.5 0.5"/>
    </frame>
  </worldbody>
  <sensor><jointpos joint="x/j" name="x/jp"/></sensor>
</mujoco>
"""


def test_flattening_keeps_the_world_poses():
    a = mujoco.MjModel.from_xml_string(FRAMES)
    text = portable_mjcf(FRAMES, {"k": {"qpos": [0.3]}})
    flat = ET.fromstring(text)
    assert flat.find(".//frame") is None
    assert not any("/" in v for el in flat.iter() for v in el.attrib.values())
    b = mujoco.MjModel.from_xml_string(text)
    da, db = mujoco.MjData(a), mujoco.MjData(b)
    mujoco.mj_forward(a, da)
    mujoco.mj_resetDataKeyframe(b, db, 0)
    assert db.qpos[0] == 0.3
    db.qpos[0] = 0.0
    mujoco.mj_forward(b, db)
    for attr in ("xpos", "xquat", "geom_xpos", "site_xpos", "site_xmat", "cam_xpos", "cam_xmat"):
        np.testing.assert_allclose(getattr(db, attr), getattr(da, attr), atol=1e-9, err_msg=attr)
    # a fromto capsule's frame is fixed only up to a roll about its axis: compare the axis
    cap = a.geom("x/cap").id
    np.testing.assert_allclose(db.geom_xmat[0], da.geom_xmat[0], atol=1e-9)
    np.testing.assert_allclose(db.geom_xmat[cap, 2::3], da.geom_xmat[cap, 2::3], atol=1e-9)
    np.testing.assert_allclose(db.light_xpos, da.light_xpos, atol=1e-9)
    np.testing.assert_allclose(db.light_xdir, da.light_xdir, atol=1e-9)
    np.testing.assert_allclose(b.geom_rgba, a.geom_rgba)
    assert b.sensor_objid[0] == b.joint("x_j").id
