"""Scripted motions: protocol timing, joint ranges, planted feet, balance, reach, seeds."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from exolift.experiments.biomechanics.segmentation import segment_lifts
from exolift.sim.anthropometry import Subject
from exolift.sim.boxes import load_catalogue
from exolift.sim.human import JOINT_RANGES_DEG, base_joint, human_mjcf
from exolift.sim.motion import (
    GRASP_CLEARANCE_M,
    PHASES,
    SAMPLE_HZ,
    MotionError,
    MotionParams,
    baseline_reference,
    coords_to_state,
    minimum_jerk,
    validation_reference,
)
from tests.conftest import SUBJECTS

CAT = load_catalogue()
BOX = CAT.box_type(CAT.split(held_out=False)[0][0])


MEAN = Subject(1.76, 72.0)


def _ref(subject=MEAN, seed=0, **kw):
    return baseline_reference(
        subject,
        box_type=BOX,
        box_mass_kg=10.0,
        params=MotionParams(**kw),
        rng=np.random.default_rng(seed),
    )


@pytest.fixture(scope="module")
def stoop():
    return _ref()


def _fk(subject, ref, idx):
    """World positions from the reference coordinates, on a separate human-only model."""
    model = mujoco.MjModel.from_xml_string(human_mjcf(subject))
    data = mujoco.MjData(model)
    out = []
    for i in idx:
        q, _, _ = coords_to_state(ref.coords[i], ref.coords[i] * 0, ref.coords[i] * 0)
        data.qpos[:7] = q[:7]
        for k, name in enumerate(ref.joint_names):
            data.qpos[model.joint(name).qposadr[0]] = q[7 + k]
        mujoco.mj_kinematics(model, data)
        out.append(
            {
                "soles": [data.site_xpos[model.site(f"foot_{s}_sole").id].copy() for s in "lr"],
                "grips": [data.site_xpos[model.site(f"hand_{s}_grip").id].copy() for s in "lr"],
                "com": (model.body_mass[:, None] * data.xipos).sum(0) / model.body_mass.sum(),
                "spheres": [
                    data.geom_xpos[g].copy()
                    for g in range(model.ngeom)
                    if model.geom_bodyid[g] == model.body("foot_l").id and model.geom_contype[g] & 1
                ],
                "head_z": data.xpos[model.body("head").id][2],
            }
        )
    return out


def test_baseline_follows_the_metronome(stoop):
    ref, _ = stoop
    beat = 60.0 / 35.0
    assert len(ref.cycles) == 7
    assert ref.duration_s == pytest.approx(30.0, abs=0.01)
    for k, c in enumerate(ref.cycles):
        # lower on odd beats, lift on even beats
        assert c.start_s == pytest.approx(1.0 + 2 * k * beat, abs=0.011)
        assert c.onset_s == pytest.approx(1.0 + (2 * k + 1) * beat, abs=0.011)
        assert c.end_s - c.onset_s == pytest.approx(0.75 * beat, rel=0.2)


@pytest.mark.parametrize("style", ["stoop", "squat", "mixed"])
@pytest.mark.parametrize("subject", SUBJECTS[:3], ids=lambda s: f"{s.height_m}m{s.mass_kg}kg")
def test_motions_respect_joint_ranges(style, subject):
    ref, _ = _ref(subject, seed=5, style=style)
    for k, name in enumerate(ref.joint_names):
        lo, hi = (math.radians(v) for v in JOINT_RANGES_DEG[base_joint(name)])
        q = ref.coords[:, 5 + k]
        assert q.min() >= lo - 1e-9 and q.max() <= hi + 1e-9, name


def test_stoop_is_near_ninety_degrees_with_straight_knees_squat_bends_them(stoop):
    ref, _ = stoop
    j = {n: k for k, n in enumerate(ref.joint_names)}
    trunk = ref.coords[:, 4] + ref.coords[:, 5 + j["l5s1_flexion"]]
    knee = ref.coords[:, 5 + j["knee_flexion_l"]]
    assert 75.0 < math.degrees(trunk.max()) < 125.0
    assert math.degrees(knee.max()) < 40.0
    squat, _ = _ref(style="squat")
    assert math.degrees(squat.coords[:, 5 + j["knee_flexion_l"]].max()) > 80.0


def test_feet_stay_planted_and_centre_of_mass_over_them(stoop):
    ref, _ = stoop
    subject = Subject(1.76, 72.0)
    idx = np.arange(0, len(ref.times), 40)
    fk = _fk(subject, ref, idx)
    soles0 = fk[0]["soles"]
    for f in fk:
        for s0, s in zip(soles0, f["soles"], strict=True):
            assert np.linalg.norm(s - s0) < 1e-6
            assert abs(s[2]) < 1e-9
    # centre of mass of the body (and the box when it is counted) above the feet's support:
    # between heel and toe spheres
    for i, f in zip(idx, fk, strict=True):
        xs = [p[0] for p in f["spheres"]]
        m_box = ref.held_kg[i]
        hands = 0.5 * (f["grips"][0] + f["grips"][1])
        com = (f["com"] * 72.0 + m_box * hands) / (72.0 + m_box)
        assert min(xs) < com[0] < max(xs)
        assert com[0] == pytest.approx(np.mean(xs), abs=0.01)


def test_hands_reach_the_handles_at_the_bottom(stoop):
    ref, place = stoop
    grasps = [e for e in ref.events if e.kind == "grasp"]
    assert len(grasps) == 7
    i = int(round(grasps[0].time_s * SAMPLE_HZ))
    f = _fk(Subject(1.76, 72.0), ref, [i])[0]
    hands = 0.5 * (f["grips"][0] + f["grips"][1])
    from exolift.sim.boxes import FLOOR_GAP_M, HANDLE_HEIGHT_FRAC

    handle_z = FLOOR_GAP_M + HANDLE_HEIGHT_FRAC * BOX.size_m[2]
    assert hands[2] == pytest.approx(handle_z + GRASP_CLEARANCE_M, abs=2e-3)
    assert hands[0] == pytest.approx(place["pos_xy"][0], abs=1e-3)


def test_motion_is_smooth(stoop):
    ref, _ = stoop
    t = np.arange(0, ref.duration_s, 0.001)
    acc = ref._d2(t)[:, 5:]
    vel = ref._d1(t)[:, 5:]
    assert np.abs(vel).max() < 4.0  # rad/s
    assert np.abs(acc).max() < 30.0  # rad/s^2
    # continuous accelerations: no jumps between 1 ms samples
    assert np.abs(np.diff(acc, axis=0)).max() < 0.5


def test_seeds_vary_the_subject_and_zero_variation_does_not(stoop):
    a, _ = stoop
    b, _ = _ref(seed=0)
    c, _ = _ref(seed=1)
    assert np.array_equal(a.coords, b.coords)
    assert not np.allclose(a.coords, c.coords)
    d, _ = _ref(seed=1, variation=0.0)
    e, _ = _ref(seed=2, variation=0.0)
    assert np.array_equal(d.coords, e.coords)


def test_minimum_jerk_closed_form():
    u = np.linspace(0, 1, 11)
    assert np.allclose(minimum_jerk(u), 10 * u**3 - 15 * u**4 + 6 * u**5)
    assert minimum_jerk(-1.0) == 0.0 and minimum_jerk(2.0) == 1.0


def test_validation_protocol_lifts_each_box_every_round():
    boxes = [(f"b{k}", BOX, m) for k, m in enumerate((5.0, 10.0, 15.0))]
    rounds = [
        [("b0", (2.5, 0.8)), ("b1", (2.5, 0.0)), ("b2", (2.5, -0.8))],
        [("b2", (2.5, 0.8)), ("b0", (2.5, 0.0)), ("b1", (2.5, -0.8))],
    ]
    ref = validation_reference(
        Subject(1.76, 72.0),
        boxes=boxes,
        rounds=rounds,
        params=MotionParams(walk_speed_m_s=1.0),
        rng=np.random.default_rng(0),
    )
    lifted = [c.box for c in ref.cycles]
    assert lifted == ["b0", "b1", "b2", "b2", "b0", "b1"]
    assert sum(e.kind == "release" for e in ref.events) == 6
    walk = ref.phases == PHASES["walk"]
    assert walk.mean() > 0.3
    # mean walking speed while walking is about the cruising speed asked for
    v = np.hypot(*ref._d1(ref.times)[:, :2].T)
    assert 0.5 < v[walk].mean() < 1.2


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"style": "crawl"}, "style"),
        ({"bpm": 200.0}, "bpm"),
        ({"cycles": 0}, "cycles"),
        ({"cycles": 12}, "longer than"),
    ],
)
def test_bad_motion_parameters(kw, match):
    with pytest.raises(MotionError, match=match):
        _ref(**kw)


def test_segmentation_recovers_known_cycles():
    """Synthetic trunk flexion with known descents; one ends without a box (a put-down)."""
    t = np.arange(0, 12, 0.005)
    th = np.zeros_like(t)
    box = np.zeros_like(t)
    cycles = [(1.0, 2.5, 3.5, True), (5.0, 6.5, 7.5, False), (8.0, 9.5, 10.5, True)]
    for start, onset, end, lift in cycles:
        down = (t >= start) & (t < start + 1.0)
        th[down] = 1.5 * minimum_jerk((t[down] - start) / 1.0)
        th[(t >= start + 1.0) & (t < onset)] = 1.5
        up = (t >= onset) & (t < end)
        th[up] = 1.5 * (1 - minimum_jerk((t[up] - onset) / (end - onset)))
        if lift:
            box[(t >= start + 1.2) & (t < end + 0.5)] = 10.0
    segs = segment_lifts(t, th, box, threshold_rad=0.35, onset_speed_rad_s=0.1)
    assert len(segs) == 2
    for seg, (start, onset, end, _) in zip(segs, [cycles[0], cycles[2]], strict=True):
        # threshold crossings of the minimum-jerk profile, in closed form
        u = np.linspace(0, 1, 100001)
        u_cross = u[np.argmax(1.5 * minimum_jerk(u) > 0.35)]
        assert seg.start_s == pytest.approx(start + u_cross, abs=0.006)
        assert seg.end_s == pytest.approx(onset + (1 - u_cross) * (end - onset), abs=0.006)
        assert onset <= seg.onset_s < onset + 0.1


def test_a_style_that_cannot_reach_low_handles_bends_the_knees_more():
    """A subject whose own style (here a stoop with half the usual bottom angles) cannot
    bring the hands down to 0.18 m handles blends its bottom posture towards the squat until
    it can (the hands then at the handles, the knees more flexed, the style otherwise the
    same); a style that reaches them is used unchanged."""
    from dataclasses import replace

    from exolift.sim.motion import (
        STYLE_BOTTOM_DEG,
        HumanKinematics,
        OutOfReachError,
        SubjectStyle,
        reach_for_box,
        solve_depth,
        towards_squat,
    )

    kin = HumanKinematics(Subject(1.76, 72.0, id="m"))
    stoop = SubjectStyle(
        bottom_deg=dict(STYLE_BOTTOM_DEG["stoop"]),
        elbow_deg=12.0,
        timing_scale=1.0,
        arm_lead_deg=0.0,
        neck_deg=-10.0,
    )
    hand_z, depth_m, mass = 0.18, 0.3, 10.0
    st, _, info = reach_for_box(kin, stoop, 0.35, depth_m, box_mass_kg=mass)
    assert st.bottom_deg == stoop.bottom_deg  # reachable: the subject's own style
    shallow = replace(stoop, bottom_deg={k: 0.5 * v for k, v in stoop.bottom_deg.items()})
    with pytest.raises(OutOfReachError):
        solve_depth(kin, shallow, hand_z, box_mass_kg=mass)
    st, depth, info = reach_for_box(kin, shallow, hand_z, depth_m, box_mass_kg=mass)
    assert info["hands"][1] == pytest.approx(hand_z, abs=2e-3)
    assert st.bottom_deg["knee_flexion"] > shallow.bottom_deg["knee_flexion"]
    # the first blend that reaches: the one before it does not
    w = next(
        k / 10
        for k in range(1, 11)
        if towards_squat(shallow, k / 10).bottom_deg["knee_flexion"]
        == pytest.approx(st.bottom_deg["knee_flexion"])
    )
    with pytest.raises(OutOfReachError):
        solve_depth(kin, towards_squat(shallow, w - 0.1), hand_z, box_mass_kg=mass)
    assert (st.elbow_deg, st.timing_scale, st.neck_deg) == (12.0, 1.0, -10.0)
    assert towards_squat(shallow, 1.0).bottom_deg == pytest.approx(STYLE_BOTTOM_DEG["squat"])
    assert issubclass(OutOfReachError, MotionError)
