"""ToF model, rendered depth against closed forms, exact segmentation boxes."""

from __future__ import annotations

import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from exolift.perception.dataset import _rig_quat, rig_spec  # noqa: E402
from exolift.perception.sensors import TOF_SIZE, HipSensors, SensorError, ToFModel, focal_px  # noqa: E402
from exolift.sim.boxes import BoxPlacement, load_catalogue  # noqa: E402


def test_tof_quantisation_and_range():
    tof = ToFModel(noise_std_m=0.0)
    assert tof.step_m == pytest.approx(4.0 / 255)
    d = np.linspace(0.0, 6.0, 10001)
    out = tof.apply(d, np.random.default_rng(0))
    inside = d <= 4.0
    assert np.all(out[~inside] == 0.0)  # no return beyond range
    assert np.max(np.abs(out[inside] - d[inside])) <= tof.step_m / 2 + 1e-6
    levels = np.unique(np.rint(out / tof.step_m))
    assert levels.min() >= 0 and levels.max() <= 255 and len(levels) == 256
    assert out.dtype == np.float32


def test_tof_zero_noise_no_quantisation_is_exact():
    d = np.random.default_rng(1).uniform(0.1, 3.9, (180, 240))
    out = ToFModel(noise_std_m=0.0, bits=0).apply(d, np.random.default_rng(0))
    np.testing.assert_array_equal(out, d.astype(np.float32))


def test_tof_noise_statistics_and_seed():
    tof = ToFModel(noise_std_m=0.006, bits=0)
    d = np.full(200_000, 2.0)
    a = tof.apply(d, np.random.default_rng(7))
    b = tof.apply(d, np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)
    err = a - 2.0
    assert abs(err.mean()) < 1e-4
    assert err.std() == pytest.approx(0.006, rel=0.02)  # truncation at 3.3 sigma is negligible
    assert np.abs(err).max() < 0.02  # the sensor's < 2 cm
    q = ToFModel().apply(d, np.random.default_rng(7))
    assert np.abs(q - 2.0).max() < 0.02 + ToFModel().step_m / 2 + 1e-6


def test_bad_tof_settings_raise():
    with pytest.raises(SensorError):
        ToFModel(range_m=0)
    with pytest.raises(SensorError):
        ToFModel(bits=40)


def _rig(boxes=(), pos=(0.0, 0.0, 0.9), yaw=0.0, pitch=0.0, roll=0.0):
    model = rig_spec(boxes=list(boxes)).compile()
    data = mujoco.MjData(model)
    data.mocap_pos[0] = pos
    data.mocap_quat[0] = _rig_quat(yaw, pitch, roll)
    mujoco.mj_forward(model, data)
    return model, data


def _rays(model, data, cam_name, w, h):
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam_name)
    f = focal_px(float(model.cam_fovy[cam]), h)
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    r = np.stack([(u - w / 2) / f, -(v - h / 2) / f, -np.ones_like(u)], -1)
    R = data.cam_xmat[cam].reshape(3, 3)
    return r @ R.T, data.cam_xpos[cam].copy(), f


def test_depth_of_the_floor_plane_matches_closed_form():
    model, data = _rig(pitch=math.radians(10))
    with HipSensors(model, tof=ToFModel(noise_std_m=0.0, bits=0)) as s:
        depth = s.render_depth_true(data)
    dirs, eye, _ = _rays(model, data, "exo/hip_tof", *TOF_SIZE)
    down = -dirs[..., 2]
    expected = np.where(down > 0.05, eye[2] / np.where(down > 0.05, down, 1), np.inf)
    floor = expected < 8  # the floor plane ends 12 m out
    assert floor.sum() > 0.3 * floor.size
    np.testing.assert_allclose(depth[floor], expected[floor], atol=2e-3, rtol=1e-3)
    # the ToF frame of the same view: quantised closed form, sky -> 0
    with HipSensors(model, tof=ToFModel(noise_std_m=0.0)) as s:
        _, tof = s.read(data)
    near = expected <= 3.9
    np.testing.assert_allclose(tof[near], expected[near], atol=4.0 / 255 / 2 + 2e-3)
    assert np.all(tof[expected > 4.1] == 0.0)


def test_segmentation_box_equals_projected_corners():
    cat = load_catalogue()
    bt = cat.box_type("clear_blue_30l")  # no handles: the outer box is the whole shell
    place = BoxPlacement("t", "clear_blue_30l", cat.split(held_out=False)[1][0], (2.0, 0.3), 0.4)
    model, data = _rig([place], pos=(0.0, 0.0, 0.95), pitch=math.radians(5))
    with HipSensors(model, segmentation=True) as s:
        seg = s.segment(data)
        w, h = s.rgb_size
        f = s.rgb_focal_px
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "box_t")
    ys, xs = np.nonzero(seg == bid)
    seg_box = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], float)
    half = np.array(bt.size_m) / 2
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    world = corners @ data.xmat[bid].reshape(3, 3).T + data.xpos[bid]
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "exo/hip_rgb")
    p = (world - data.cam_xpos[cam]) @ data.cam_xmat[cam].reshape(3, 3)
    u = w / 2 + f * p[:, 0] / -p[:, 2]
    v = h / 2 - f * p[:, 1] / -p[:, 2]
    proj = np.array([u.min(), v.min(), u.max(), v.max()])
    np.testing.assert_allclose(seg_box, proj, atol=1.0)


def test_missing_camera_and_closed_renderer_raise():
    model = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
    with pytest.raises(SensorError, match="hip_rgb"):
        HipSensors(model)
    m, d = _rig()
    s = HipSensors(m)
    with pytest.raises(SensorError, match="with"):
        s.read(d)
