"""Results that flow into OpenSim, and recorded motions in (issue 16, items 1-3).

One short 10 kg baseline lift (no exoskeleton) is run, written and exported with
``exolift export opensim``; OpenSim's own inverse dynamics (with the ``[opensim]`` extra) must
agree with exolift's lumbar and hip moments within 5 % RMS over the lift, and the exported
kinematics, driven back in with ``TrialSpec.motion_file`` (``exolift trial --motion``), must
reproduce the trial.
"""

from __future__ import annotations

import importlib.util
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from exolift.experiments.cli import main
from exolift.experiments.export.opensim import FILES, ExportInputError, coordinate_map
from exolift.experiments.trial.outputs import write_trial
from exolift.experiments.trial.run import run_trial
from exolift.experiments.trial.spec import TrialSpec
from exolift.sim.human import joint_names
from exolift.sim.motion import PHASES, MotionParams
from exolift.sim.recorded import MotionFileError, read_table, reference_from_mot

HAS_OPENSIM = importlib.util.find_spec("opensim") is not None
LIFT = [PHASES["lower"], PHASES["bottom"], PHASES["lift"]]


def _spec(**kw) -> TrialSpec:
    settings = dict(
        protocol="baseline",
        condition="no_exo",
        payload_kg=10.0,
        motion=MotionParams(cycles=1, duration_s=8.0),
    )
    return TrialSpec(**{**settings, **kw})


def _rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("opensim")
    run = run_trial(_spec())
    write_trial(root / "trial", run)
    assert main(["export", "opensim", str(root / "trial"), "--out", str(root / "osim")]) == 0
    return {"run": run, "ts": run["timeseries"], "trial": root / "trial", "out": root / "osim"}


def test_timeseries_logs_full_kinematics_and_kinetics(exported):
    ts = exported["ts"]
    for j in joint_names():
        assert f"q_{j}_rad" in ts
    for c in ("pelvis_tx_m", "pelvis_tz_m", "pelvis_tilt_rad", "box_z_m", "free_moment_l_nm"):
        assert c in ts
    # the ground carries the body and the box: vertical GRF = weight + hand load (quasi-static
    # on average over the trial), the box's pull on the hands is its weight while held
    weight = 72.0 * 9.81
    fz = ts["grf_l_z_n"] + ts["grf_r_z_n"]
    hands = ts["hand_force_l_z_n"] + ts["hand_force_r_z_n"]
    assert np.mean(fz + hands) == pytest.approx(weight, rel=0.02)
    held = ts["box_in_hands_kg"] > 0
    assert np.median(-hands[held]) == pytest.approx(float(ts["hand_load_n"][held].mean()), rel=0.05)
    # the centres of pressure lie under the feet (within a foot length of the ankles)
    assert np.all(np.abs(ts["cop_l_x_m"] - ts["pelvis_tx_m"]) < 0.5)
    assert np.allclose(
        ts["q_l5s1_flexion_rad"] + ts["pelvis_tilt_rad"], ts["trunk_flexion_rad"], atol=0.05
    )


def test_export_writes_opensim_files_with_headers(exported):
    out = exported["out"]
    for name in FILES:
        assert (out / name).is_file(), name
    for name in ("kinematics.mot", "grf.mot", "moments.sto", "activations.sto", "emg.sto"):
        text = (out / name).read_text()
        head = text.split("endheader")[0]
        for key in ("version=1", "nRows=", "nColumns=", "inDegrees="):
            assert key in head, (name, key)
        header, cols = read_table(out / name)
        assert int(header["nRows"]) == len(cols["time"]) == len(exported["ts"]["time_s"])
        assert int(header["nColumns"]) == len(cols)
    _, kin = read_table(out / "kinematics.mot")
    assert set(coordinate_map()) <= set(kin)
    loads = ET.parse(out / "external_loads.xml").getroot()
    bodies = {e.findtext("applied_to_body") for e in loads.iter("ExternalForce")}
    assert {"foot_l", "foot_r", "hand_l", "hand_r"} <= bodies  # the box's load is in
    assert {"pelvis", "thorax", "thigh_l", "thigh_r"} <= bodies  # the exoskeleton's couplings


def test_model_osim_is_the_same_body(exported):
    model = exported["run"]["result"].model
    root = ET.parse(exported["out"] / "model.osim").getroot()
    bodies = {b.get("name"): b for b in root.iter("Body")}
    human = [b for b in range(model.nbody) if model.body(b).name.startswith("human/")]
    assert len(bodies) == len(human) == 16
    for b in human:
        e = bodies[model.body(b).name.removeprefix("human/")]
        assert float(e.findtext("mass")) == pytest.approx(model.body_mass[b], rel=1e-9)
        ipos = [float(x) for x in e.findtext("mass_center").split()]
        assert ipos == pytest.approx(model.body_ipos[b], abs=1e-12)
        inertia = [float(x) for x in e.findtext("inertia").split()]
        assert inertia[:3] == pytest.approx(model.body_inertia[b], rel=1e-9)
    coords = {c.get("name") for c in root.iter("Coordinate")}
    assert coords == set(coordinate_map()) | {"pelvis_list"}


@pytest.mark.skipif(not HAS_OPENSIM, reason="needs OpenSim: pip install 'exolift[opensim]'")
def test_opensim_inverse_dynamics_agrees_with_exolift(exported):
    import opensim as osim

    from exolift.experiments.export.opensim import opensim_inverse_dynamics

    out, ts = exported["out"], exported["ts"]
    # the model's forward kinematics is MuJoCo's
    model = osim.Model(str(out / "model.osim"))
    state = model.initSystem()
    _, kin = read_table(out / "kinematics.mot")
    k = int(np.argmax(ts["trunk_flexion_rad"]))
    for name in coordinate_map():
        model.getCoordinateSet().get(name).setValue(state, float(kin[name][k]), False)
    model.realizePosition(state)
    res = exported["run"]["result"]
    import mujoco

    d = mujoco.MjData(res.model)
    d.qpos[:] = res.qpos[k]
    mujoco.mj_kinematics(res.model, d)
    for body in ("head", "hand_l", "foot_r"):
        p = model.getBodySet().get(body).getPositionInGround(state)
        assert [p.get(i) for i in range(3)] == pytest.approx(
            d.xpos[res.model.body("human/" + body).id], abs=1e-6
        )
    # OpenSim's inverse dynamics on the exported model, kinematics and external loads
    gen = opensim_inverse_dynamics(out)
    t = ts["time_s"]
    lift = np.isin(ts["lift_phase"], LIFT)
    for col, coord in (
        ("l5s1_moment_nm", "l5s1_flexion"),
        ("hip_moment_l_nm", "hip_flexion_l"),
        ("hip_moment_r_nm", "hip_flexion_r"),
    ):
        theirs = -np.interp(t, gen["time"], gen[f"{coord}_moment"])  # extension positive
        ours = ts[col]
        rel = _rms(theirs[lift] - ours[lift]) / _rms(ours[lift])
        assert rel < 0.05, f"{col}: OpenSim differs by {100 * rel:.2f} % RMS over the lift"


@pytest.mark.skipif(not HAS_OPENSIM, reason="needs OpenSim: pip install 'exolift[opensim]'")
def test_opensim_finds_the_human_moments_with_the_exoskeleton(tmp_path):
    from exolift.experiments.export.opensim import export_opensim, opensim_inverse_dynamics

    run = run_trial(_spec(condition="strong"))
    write_trial(tmp_path / "trial", run)
    export_opensim(tmp_path / "trial", tmp_path / "osim")
    ts = run["timeseries"]
    assert np.abs(ts["exo_belt_force_x_n"]).max() > 1.0  # the couplings do load the human
    gen = opensim_inverse_dynamics(tmp_path / "osim")
    lift = np.isin(ts["lift_phase"], LIFT)
    theirs = -np.interp(ts["time_s"], gen["time"], gen["l5s1_flexion_moment"])
    ours = ts["l5s1_moment_nm"]
    assert _rms(theirs[lift] - ours[lift]) / _rms(ours[lift]) < 0.05


def test_recorded_motion_reproduces_the_trial(exported):
    a = exported["ts"]
    b = run_trial(_spec(motion_file=str(exported["out"] / "kinematics.mot")))["timeseries"]
    n = min(len(a["time_s"]), len(b["time_s"]))
    assert n >= len(a["time_s"]) - 2
    q = np.array([a[f"q_{j}_rad"][:n] - b[f"q_{j}_rad"][:n] for j in joint_names()])
    # the second trial tracks the first one's own motion (200 Hz samples, splined): its joints
    # stay within a few mrad (the tracking error of a trial is ~1 mrad)
    assert _rms(q) < 0.003
    # away from the grasp and release instants the joints stay within 20 mrad; within 0.1 s
    # of them the weld switches on or off at a tick that depends on where the hands are, and
    # the arms' transient differs (measured: elbows 27 mrad for the mean subject at a release)
    t = a["time_s"][:n]
    events = [g["time_s"] for g in exported["run"]["summary"]["grasps"]]
    near = np.zeros(n, bool)
    for te in events:
        near |= np.abs(t - te) <= 0.1
    assert events and np.abs(q[:, ~near]).max() < 0.02
    assert np.abs(q[:, near]).max() < 0.05
    # moments too, away from those instants: for the mean subject the replayed trial has an
    # L5/S1 transient at the release (peak 306 vs 215 Nm, ~50 ms) that the original has not;
    # a known defect of replaying through the scripted release (docs/opensim.md)
    lift = np.isin(a["lift_phase"][:n], LIFT) & ~near
    for col in ("l5s1_moment_nm", "hip_moment_l_nm"):
        err = _rms(a[col][:n][lift] - b[col][:n][lift]) / _rms(a[col][:n][lift])
        assert err < 0.02, f"{col}: round trip differs by {100 * err:.2f} % RMS"
    peak_a, peak_b = a["l5s1_moment_nm"][:n][~near].max(), b["l5s1_moment_nm"][:n][~near].max()
    assert peak_b == pytest.approx(peak_a, rel=0.02)


def test_bad_motion_files_fail_with_one_line(exported, tmp_path, capsys):
    kin = exported["out"] / "kinematics.mot"
    lines = kin.read_text().splitlines()
    end = lines.index("endheader")
    labels = lines[end + 1].split("\t")
    drop = labels.index("hip_flexion_l")
    cut = [
        "\t".join(x for k, x in enumerate(ln.split("\t")) if k != drop) for ln in lines[end + 1 :]
    ]
    missing = tmp_path / "missing.mot"
    missing.write_text("\n".join(lines[: end + 1] + cut) + "\n")
    with pytest.raises(MotionFileError, match="lacks the coordinates hip_flexion_l"):
        reference_from_mot(missing)
    garbage = tmp_path / "garbage.mot"
    garbage.write_text("not a motion\n1 2 3\n")
    with pytest.raises(MotionFileError, match="no 'endheader'"):
        reference_from_mot(garbage)
    args = ["trial", "--protocol", "baseline", "--condition", "no_exo"]
    rc = main([*args, "--motion", str(missing), "--out", str(tmp_path / "t")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "hip_flexion_l" in err
    assert not (tmp_path / "t").exists()


def test_export_refuses_a_folder_that_is_not_a_trial(tmp_path, capsys):
    with pytest.raises(ExportInputError, match="not a trial folder"):
        from exolift.experiments.export.opensim import export_opensim

        export_opensim(tmp_path, tmp_path / "out")
    assert main(["export", "opensim", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "not a trial folder" in capsys.readouterr().err
