"""The scaled human: anthropometry against de Leva, stature, inertia and muscle moment arms."""

from __future__ import annotations

import math
import tomllib

import mujoco
import numpy as np
import pytest

from exolift.sim.anthropometry import Subject, SubjectError
from exolift.sim.human import (
    JOINT_RANGES_DEG,
    base_joint,
    human_mjcf,
    joint_names,
    moment_arms,
    muscle_names,
    standing_height,
)
from exolift.sim.paths import asset_path
from tests.conftest import SUBJECTS

# de Leva (1996) Table 4, males, typed in independently of assets/human/deleva_male.csv:
# (mass %, length mm) of the segments the tests look at.
DELEVA = {
    "head": (6.94, 242.9),
    "trunk": (43.46, 603.3),
    "upper_arm": (2.71, 281.7),
    "forearm": (1.62, 268.9),
    "hand": (0.61, 86.2),
    "thigh": (14.16, 422.2),
    "shank": (4.33, 434.0),
    "foot": (1.37, 258.1),
}


def _model(subject: Subject) -> tuple[mujoco.MjModel, mujoco.MjData]:
    model = mujoco.MjModel.from_xml_string(human_mjcf(subject))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


@pytest.mark.parametrize("subject", SUBJECTS, ids=lambda s: s.id)
def test_total_mass_equals_subject_mass(subject):
    model, _ = _model(subject)
    assert model.body_subtreemass[model.body("pelvis").id] == pytest.approx(
        subject.mass_kg, abs=1e-9
    )


@pytest.mark.parametrize("subject", SUBJECTS, ids=lambda s: s.id)
def test_segment_masses_follow_de_leva(subject):
    model, _ = _model(subject)
    mass = {model.body(i).name: model.body_mass[i] for i in range(model.nbody)}
    trunk = mass["pelvis"] + mass["lumbar"] + mass["thorax"]
    assert trunk == pytest.approx(DELEVA["trunk"][0] / 100 * subject.mass_kg, rel=1e-3)
    assert mass["head"] == pytest.approx(DELEVA["head"][0] / 100 * subject.mass_kg, rel=1e-3)
    for seg in ("upper_arm", "forearm", "hand", "thigh", "shank", "foot"):
        for side in ("l", "r"):
            expected = DELEVA[seg][0] / 100 * subject.mass_kg
            assert mass[f"{seg}_{side}"] == pytest.approx(expected, rel=1e-3), seg


@pytest.mark.parametrize("subject", SUBJECTS, ids=lambda s: s.id)
def test_standing_stature_matches_height(subject):
    model, data = _model(subject)
    assert standing_height(model, data) == pytest.approx(subject.height_m, abs=1e-3)


@pytest.mark.parametrize("subject", SUBJECTS, ids=lambda s: s.id)
def test_joint_centre_distances_are_de_leva_lengths(subject):
    model, data = _model(subject)
    s = subject.height_m / 1.741

    def dist(a: str, b: str) -> float:
        return float(np.linalg.norm(data.xpos[model.body(a).id] - data.xpos[model.body(b).id]))

    for side in ("l", "r"):
        assert dist(f"thigh_{side}", f"shank_{side}") == pytest.approx(0.4222 * s, rel=1e-6)
        assert dist(f"shank_{side}", f"foot_{side}") == pytest.approx(0.4340 * s, rel=1e-6)
        assert dist(f"upper_arm_{side}", f"forearm_{side}") == pytest.approx(0.2817 * s, rel=1e-6)
        assert dist(f"forearm_{side}", f"hand_{side}") == pytest.approx(0.2689 * s, rel=1e-6)
    # hip joint centres to the head's base: lower + middle + upper trunk along the vertical
    top = data.xpos[model.body("head").id][2] - data.xpos[model.body("pelvis").id][2]
    assert top == pytest.approx(0.6033 * s, rel=1e-6)


def test_inertia_from_radii_of_gyration(mean_subject):
    model, _ = _model(mean_subject)
    thigh = model.body("thigh_l")
    m, length = thigh.mass[0], 0.4222 * mean_subject.height_m / 1.741
    # de Leva thigh radii of gyration: 32.9 % (sagittal), 32.9 % (transverse), 14.9 % (long)
    expected = [m * (0.329 * length) ** 2, m * (0.329 * length) ** 2, m * (0.149 * length) ** 2]
    np.testing.assert_allclose(thigh.inertia, expected, rtol=1e-4)
    com = thigh.ipos
    np.testing.assert_allclose(com, [0, 0, -0.4095 * length], atol=1e-6)


def test_whole_body_centre_of_mass_height(mean_subject):
    """Standing CoM height of adult men is 55-57 % of stature (Winter 2009, ch. 4)."""
    model, data = _model(mean_subject)
    com_z = data.subtree_com[model.body("pelvis").id][2]
    assert 0.54 * mean_subject.height_m < com_z < 0.58 * mean_subject.height_m


def test_joint_ranges_are_physiological(mean_subject):
    model, _ = _model(mean_subject)
    for name in joint_names():
        lo, hi = np.degrees(model.joint(name).range)
        exp_lo, exp_hi = JOINT_RANGES_DEG[base_joint(name)]
        assert (lo, hi) == pytest.approx((exp_lo, exp_hi), abs=1e-6)
        assert lo <= 0.0 <= hi, "the standing posture must be inside every range"
    # Lifting needs ~90 deg trunk flexion from hip + lumbar flexion together.
    assert JOINT_RANGES_DEG["hip_flexion"][1] + JOINT_RANGES_DEG["l5s1_flexion"][1] >= 120


def test_every_joint_has_a_strength_limited_reserve(mean_subject):
    model, _ = _model(mean_subject)
    for name in joint_names():
        act = model.actuator(f"reserve_{name}")
        assert act.trnid[0] == model.joint(name).id
        assert 0 < act.ctrlrange[1] < 500 and act.ctrlrange[0] == -act.ctrlrange[1]


def _muscle_spans():
    with open(asset_path("human", "muscles.toml"), "rb") as fh:
        raw = tomllib.load(fh)
    for m in raw["muscle"]:
        for span in m.get("spans", []):
            for side in ("l", "r"):
                joint = (
                    span["joint"] if span["joint"].startswith("l5s1") else f"{span['joint']}_{side}"
                )
                yield pytest.param(
                    f"{m['name']}_{side}",
                    joint,
                    tuple(span["band_m"]),
                    id=f"{m['name']}_{side}-{joint}",
                )


@pytest.mark.parametrize(("muscle", "joint", "band"), list(_muscle_spans()))
def test_moment_arms_at_neutral_within_literature_band(mean_subject, muscle, joint, band):
    model, data = _model(mean_subject)
    r = moment_arms(model, data)[(muscle, joint)]
    assert band[0] <= r <= band[1], f"{muscle} about {joint}: {r:.4f} m not in {band}"


def test_erector_spinae_moment_arm_about_l5s1_is_5_to_6_cm(mean_subject):
    model, data = _model(mean_subject)
    arms = moment_arms(model, data)
    for m in ("esl_l", "esl_r", "esi_l", "esi_r"):
        assert 0.050 <= -arms[(m, "l5s1_flexion")] <= 0.062, m


def test_moment_arm_is_minus_dl_dq_by_finite_differences(mean_subject):
    """Independent check of the Jacobian-based moment arms: -dL/dq by central differences."""
    model, data = _model(mean_subject)
    arms = moment_arms(model, data)
    h = 1e-5
    for muscle, joint in [
        ("esl_l", "l5s1_flexion"),
        ("bf_r", "knee_flexion_r"),
        ("rf_l", "hip_flexion_l"),
        ("gas_l", "ankle_dorsiflexion_l"),
    ]:
        adr = model.joint(joint).qposadr[0]
        lengths = []
        for dq in (h, -h):
            data.qpos[:] = model.qpos0
            data.qpos[adr] += dq
            mujoco.mj_fwdPosition(model, data)
            lengths.append(data.ten_length[model.tendon(muscle).id])
        fd = -(lengths[0] - lengths[1]) / (2 * h)
        assert fd == pytest.approx(arms[(muscle, joint)], abs=1e-6)


def test_paper_muscles_exist_on_both_sides(mean_subject):
    names = set(muscle_names())
    for m in ("esl", "esi", "bf", "rf"):
        assert {f"{m}_l", f"{m}_r"} <= names
    model, _ = _model(mean_subject)
    for name in names:
        assert model.actuator(name).dyntype == mujoco.mjtDyn.mjDYN_MUSCLE
        lo, hi = model.actuator(name).lengthrange
        assert 0 < lo < hi


def test_muscles_can_produce_lifting_moments(mean_subject):
    """Peak stoop-lift moments (~250 Nm at L5/S1, ~120 Nm per hip) lie within muscle capacity."""
    model, data = _model(mean_subject)
    arms = moment_arms(model, data)
    fmax = {model.actuator(i).name: model.actuator_gainprm[i, 2] for i in range(model.nu)}

    def capacity(joint: str, sign: float) -> float:
        return sum(fmax[m] * r * sign for (m, j), r in arms.items() if j == joint and r * sign > 0)

    assert capacity("l5s1_flexion", -1) > 250.0  # extension
    assert capacity("hip_flexion_l", -1) > 120.0
    assert capacity("knee_flexion_l", -1) > 120.0
    assert capacity("l5s1_flexion", +1) > 50.0  # antagonists exist
    assert capacity("hip_flexion_l", +1) > 50.0


@pytest.mark.parametrize(
    ("height", "mass", "fragment"),
    [
        (1.49, 70, "height"),
        (2.06, 70, "height"),
        (1.8, 44.9, "mass"),
        (1.8, 121, "mass"),
        (float("nan"), 70, "height"),
    ],
)
def test_bad_subjects_are_refused_with_the_fix(height, mass, fragment):
    with pytest.raises(SubjectError) as err:
        Subject(height_m=height, mass_kg=mass)
    msg = str(err.value)
    assert fragment in msg and "\n" not in msg and "pass --" in msg


def test_strength_scales_with_mass_to_two_thirds():
    light, heavy = Subject(1.76, 50.0), Subject(1.76, 100.0)
    fm = {}
    for s in (light, heavy):
        model, _ = _model(s)
        fm[s.mass_kg] = model.actuator_gainprm[model.actuator("esl_l").id, 2]
    assert fm[100.0] / fm[50.0] == pytest.approx(2 ** (2 / 3), rel=1e-6)
    assert math.isfinite(fm[50.0])
