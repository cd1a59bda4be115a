"""Rerun recordings (experiments/rerun_log.py), checked with rerun's own tools."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402


def _rerun_cli() -> str:
    import sys

    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.exists() else (shutil.which("rerun") or "rerun")


def _rerun(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "CI": "true"}  # no analytics files in the home folder
    return subprocess.run(
        [_rerun_cli(), "rrd", *args], capture_output=True, text=True, env=env, timeout=120
    )


@pytest.fixture(scope="module")
def rrd(tmp_path_factory):
    from exolift.experiments.media.rerun_log import write_rrd
    from exolift.experiments.trial.options import TrialOptions
    from exolift.experiments.trial.run import run_trial
    from exolift.experiments.trial.spec import TrialSpec
    from exolift.sim.motion import MotionParams

    motion = MotionParams(cycles=1, duration_s=8.0)
    spec = TrialSpec(protocol="baseline", condition="low", payload_kg=5.0, motion=motion)
    run = run_trial(spec, TrialOptions(perception="oracle"))
    path = tmp_path_factory.mktemp("rerun") / "trial.rrd"
    info = write_rrd(path, run, image_hz=5.0)
    return path, info, run


def test_rrd_verifies_with_rerun(rrd):
    path, info, _ = rrd
    assert path.is_file() and path.stat().st_size == info["bytes"] > 0
    res = _rerun("verify", str(path))
    assert res.returncode == 0, res.stderr[-2000:]


def test_rrd_has_the_expected_entities(rrd):
    path, info, run = rrd
    res = _rerun("stats", str(path))
    assert res.returncode == 0, res.stderr[-2000:]
    out = res.stdout + res.stderr
    for entity in (
        "/world/bodies/human_pelvis",
        "/world/bodies/exo_belt",
        "/world/bodies/box_b0/geoms/boxes",
        "/world/skeleton",
        "/exo/tau_adj_nm",
        "/exo/exo_hip_torque_nm",
        "/exo/payload_class_est",
        "/human/trunk_flexion_rad",
        "/human/lift_phase",
        "/muscles/act/esl_l",
        "/world/hip_rgb/image",
        "/world/hip_rgb/detections",
        "/world/hip_tof/depth",
        "/events",
    ):
        assert entity in out, f"{entity} missing from the recording"
    assert info["image_frames"] == 40  # 8 s at 5 Hz
    assert info["pose_samples"] == 400  # 8 s at 50 Hz
    for name in ("EncodedImage", "EncodedDepthImage", "Scalars", "Transform3D", "Boxes2D"):
        assert name in out


def test_rrd_carries_a_blueprint_of_the_views(rrd):
    """The viewer opens on a layout (scene, hip camera, torque, back vs leg EMG, phase), not
    on ~100 ungrouped series: the recording holds a blueprint whose views name those."""
    from exolift.experiments.media.rerun_log import BACK_PREFIXES, blueprint

    path, _, run = rrd
    res = _rerun("print", "-vvv", str(path))  # -vvv prints the blueprint tables
    out = res.stdout + res.stderr
    assert res.returncode == 0, out[-2000:]
    for view in (
        "Scene",
        "Hip camera",
        "Assistance torque (Nm): commanded vs delivered",
        "Back EMG (fraction of MVC)",
        "Leg and trunk-flexor EMG (fraction of MVC)",
        "Lift phase",
    ):
        assert view in out, f"view {view!r} missing from the recording's blueprint"
    # back and legs split the EMG columns between them, none lost, none twice
    emg = [c for c in run["timeseries"] if c.startswith("emg_")]
    back = [c for c in emg if c[4:].startswith(BACK_PREFIXES)]
    assert {"emg_esl_l", "emg_esi_r", "emg_mf_l"} <= set(back)
    assert not any(c[4:].startswith(("bf", "rf")) for c in back)
    assert blueprint(run["timeseries"]) is not None
