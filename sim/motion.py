"""Scripted reference motions of the virtual subject: paced stoop/squat lifting and walk-to-box.

A motion is a *reference*: smooth trajectories of the human's generalised coordinates (free root
and every joint) that the trial's computed-torque controller tracks with the joint actuators.
It is built from segments on one timeline:

- ``lift``: lower to the box, hold at the bottom (grasp or release), lift; the posture is a
  blend of a style's bottom posture (stoop, squat or mixed) scaled by a *depth* that is solved so
  that the hands reach the box's handles. The feet stay planted: the pelvis pose is computed from
  the legs by forward kinematics from the feet up, and the ankle angle is solved at every sample
  so that the whole-body centre of mass (with the box when it is held) stays above a point of
  the feet. The lift is therefore quasi-statically balanced by construction.
- ``walk`` and ``turn``: the pelvis follows a straight path (minimum-jerk distance profile) or a
  turn in place, and the legs step with a parameterised gait pattern. Walking is *not* balanced
  dynamically: the trial guides the pelvis with a soft residual force (see experiments/trial.py).

Samples are taken at ``SAMPLE_HZ`` and interpolated by cubic splines, which gives continuous
velocities and accelerations for the inverse dynamics. Per-subject variation (timing, depth
shares, style blend, elbow flexion) is drawn from a seeded generator.

Sign conventions are the human model's (flexion positive); the root orientation is yaw about z
then pitch about the pelvis' y (forward tilt positive), no roll.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np
from scipy.interpolate import CubicSpline

from exolift.errors import ExoliftError, InvalidInputError
from exolift.sim.anthropometry import Subject
from exolift.sim.human import JOINT_RANGES_DEG, base_joint, human_mjcf, joint_names
from exolift.validate import check_fields, choice, number

SAMPLE_HZ = 200.0
STYLES = ("stoop", "squat", "mixed")

#: Lift phases, as logged in ``lift_phase`` (int codes).
PHASES = {"stand": 0, "walk": 1, "turn": 2, "lower": 3, "bottom": 4, "lift": 5}

#: Bottom postures of each style at depth 1 (deg): hip flexion, L5/S1 flexion, knee flexion.
#: Stoop: trunk near horizontal with almost straight knees; squat: deep knee bend, upright trunk.
STYLE_BOTTOM_DEG = {
    "stoop": {"hip_flexion": 75.0, "l5s1_flexion": 36.0, "knee_flexion": 22.0},
    "squat": {"hip_flexion": 110.0, "l5s1_flexion": 38.0, "knee_flexion": 80.0},
}
STYLE_BOTTOM_DEG["mixed"] = {
    k: 0.5 * (STYLE_BOTTOM_DEG["stoop"][k] + STYLE_BOTTOM_DEG["squat"][k])
    for k in STYLE_BOTTOM_DEG["stoop"]
}

ELBOW_FLEXION_DEG = 12.0


class MotionError(ExoliftError):
    """A motion that cannot be built (box out of reach, bad timing)."""


class OutOfReachError(MotionError):
    """The deepest balanced posture of a style, within the joint ranges, leaves the hands
    above the handles."""


class MotionParamError(MotionError, InvalidInputError):
    """A :class:`MotionParams` field of the wrong type or out of its range."""


def _num(**kw):
    return lambda key, value: number(key, value, error=MotionParamError, **kw)


#: MotionParams field -> check (type, finiteness, range; the reason for each upper bound).
_MOTION_RULES = {
    "style": lambda k, v: choice(k, v, STYLES, what="lifting style", error=MotionParamError),
    "bpm": _num(ge=10.0, le=80.0, why="metronome rate, beats per minute"),
    "cycles": _num(integer=True, ge=1, le=200, why="200 cycles already take 20 min at 20 bpm"),
    "duration_s": _num(gt=0.0, le=3600.0, why="at most an hour of simulated time"),
    "lead_in_s": _num(ge=0.0, le=600.0, why="quiet standing, s; at most 10 min"),
    "motion_fraction": _num(ge=0.3, le=1.0, why="fraction of a beat spent moving"),
    "walk_speed_m_s": _num(ge=0.2, le=2.0, why="m/s, a walking speed"),
    "step_length_m": _num(ge=0.2, le=0.6, why="step length per metre of stature"),
    "rounds": _num(integer=True, ge=1, le=100, why="rounds of the validation protocol"),
    "variation": _num(ge=0.0, le=5.0, why="relative size of the per-subject variation"),
}


@dataclass(frozen=True)
class MotionParams:
    """Parameters of a scripted motion.

    Attributes:
        style: "stoop", "squat" or "mixed" (blend of the two).
        bpm: metronome rate (beats per minute) of the baseline protocol: lower on odd beats, lift
            on even beats, so one lifting cycle takes two beats.
        cycles: lifting cycles in the baseline protocol.
        duration_s: length of the baseline acquisition (s); must hold the lead-in and the cycles.
        lead_in_s: quiet standing before the first beat (s).
        motion_fraction: fraction of a beat spent moving (the rest is the hold at either end).
        walk_speed_m_s: cruising walking speed (validation protocol).
        step_length_m: step length per metre of stature (sets the cadence with the speed).
        rounds: rounds of the validation protocol (each box is lifted once per round).
        variation: relative size of the per-subject variation (0 gives the nominal motion).
    """

    style: str = "stoop"
    bpm: float = 35.0
    cycles: int = 7
    duration_s: float = 30.0
    lead_in_s: float = 1.0
    motion_fraction: float = 0.75
    walk_speed_m_s: float = 1.0
    step_length_m: float = 0.36
    rounds: int = 3
    variation: float = 1.0

    def __post_init__(self) -> None:
        check_fields(self, _MOTION_RULES)
        if self.lead_in_s >= self.duration_s:
            raise MotionParamError(
                f"lead_in_s = {self.lead_in_s:g} s must be shorter than duration_s = "
                f"{self.duration_s:g} s; shorten the lead-in or lengthen the acquisition"
            )

    @property
    def beat_s(self) -> float:
        return 60.0 / self.bpm


@dataclass(frozen=True)
class Event:
    """A grasp or release of a box, at the end of a lowering."""

    time_s: float
    kind: str  # "grasp" or "release"
    box: str


@dataclass(frozen=True)
class LiftCycle:
    """One lifting cycle: descent to the box, the lift, and where the lift starts."""

    start_s: float  # the descent towards the box begins
    onset_s: float  # the box leaves the floor: the lift begins
    end_s: float  # upright again with the box
    box: str


@dataclass
class Reference:
    """A sampled reference motion with spline interpolation.

    ``coords`` columns: x, y, z, yaw, pitch, then the human's joints in ``joint_names()`` order.
    """

    times: np.ndarray
    coords: np.ndarray
    phases: np.ndarray  # int code per sample (PHASES)
    held_kg: np.ndarray  # box mass in the hands per sample, as the balance counts it (kg)
    targets: list  # box name (or None) per sample: the box approached, lifted or carried
    events: list[Event]
    cycles: list[LiftCycle]
    joint_names: list[str]
    box_positions: dict = field(default_factory=dict)  # box name -> (x, y, yaw) where it starts
    _spline: CubicSpline | None = None

    def __post_init__(self) -> None:
        self._spline = CubicSpline(self.times, self.coords, axis=0, bc_type="clamped")
        self._d1 = self._spline.derivative(1)
        self._d2 = self._spline.derivative(2)

    @property
    def duration_s(self) -> float:
        return float(self.times[-1])

    def coords_at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = min(max(t, 0.0), self.duration_s)
        return self._spline(t), self._d1(t), self._d2(t)

    def state_at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Human qpos (7 + nj), qvel (6 + nj) and qacc (6 + nj) at time ``t``."""
        c, cd, cdd = self.coords_at(t)
        return coords_to_state(c, cd, cdd)

    @staticmethod
    def _sample(t: float, n: int) -> int:
        """The sample nearest ``t`` of ``n`` (clamped; called every physics step, so plain
        ``min``/``max``: ``np.clip`` of a scalar costs ~15 us)."""
        return min(max(round(t * SAMPLE_HZ), 0), n - 1)

    def phase_at(self, t: float) -> int:
        return int(self.phases[self._sample(t, len(self.phases))])

    def target_at(self, t: float) -> str | None:
        return self.targets[self._sample(t, len(self.targets))]


def coords_to_state(c: np.ndarray, cd: np.ndarray, cdd: np.ndarray):
    """Coordinates (x, y, z, yaw, pitch, joints) and derivatives -> MuJoCo qpos, qvel, qacc.

    The free joint's angular velocity is in the body frame: for R = Rz(yaw) Ry(pitch),
    w_body = (-yaw' sin(pitch), pitch', yaw' cos(pitch)).
    """
    yaw, pitch = c[3], c[4]
    dyaw, dpitch = cd[3], cd[4]
    ddyaw, ddpitch = cdd[3], cdd[4]
    qz = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    qy = np.array([math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0])
    quat = np.empty(4)
    mujoco.mju_mulQuat(quat, qz, qy)
    sp, cp = math.sin(pitch), math.cos(pitch)
    w = np.array([-dyaw * sp, dpitch, dyaw * cp])
    dw = np.array([-ddyaw * sp - dyaw * dpitch * cp, ddpitch, ddyaw * cp - dyaw * dpitch * sp])
    qpos = np.concatenate([c[:3], quat, c[5:]])
    qvel = np.concatenate([cd[:3], w, cd[5:]])
    qacc = np.concatenate([cdd[:3], dw, cdd[5:]])
    return qpos, qvel, qacc


def minimum_jerk(u: np.ndarray | float) -> np.ndarray | float:
    """The minimum-jerk blend 10u^3 - 15u^4 + 6u^5 on [0, 1] (clipped outside)."""
    # (a float: plain min/max, the per-step case; np.clip of a scalar costs ~15 us)
    u = min(max(u, 0.0), 1.0) if isinstance(u, float) else np.clip(u, 0.0, 1.0)
    return u**3 * (10.0 - 15.0 * u + 6.0 * u * u)


# ---------------------------------------------------------------------------------------------
# Kinematics of the human alone


class HumanKinematics:
    """Forward kinematics of one subject's human (no exoskeleton) for building references."""

    def __init__(self, subject: Subject) -> None:
        self.subject = subject
        self.model = mujoco.MjModel.from_xml_string(human_mjcf(subject))
        self.data = mujoco.MjData(self.model)
        self.joints = joint_names()
        self.jadr = np.array([self.model.joint(j).qposadr[0] for j in self.joints])
        self.idx = {j: k for k, j in enumerate(self.joints)}
        m = self.model
        self.feet = [m.body(f"foot_{s}").id for s in ("l", "r")]
        self.upper = np.array([b for b in range(1, m.nbody) if b not in self.feet], dtype=int)
        self.ankle_l = m.joint("ankle_dorsiflexion_l").id
        self.sole_l = m.site("foot_l_sole").id
        self.sole_r = m.site("foot_r_sole").id
        self.grip = [m.site(f"hand_{s}_grip").id for s in ("l", "r")]
        self.body_mass = m.body_mass.copy()
        self.total_mass = float(self.body_mass[1:].sum())
        # where a flat foot's soft contact carries the weight: the centroid of its contact spheres
        self._fk(np.zeros(len(self.joints)), pitch=0.0)
        spheres = [
            g for g in range(m.ngeom) if m.geom_bodyid[g] == self.feet[0] and m.geom_contype[g] & 1
        ]
        ankle_x = self.data.xanchor[self.ankle_l][0]
        self.cop_ahead = float(np.mean([self.data.geom_xpos[g][0] for g in spheres]) - ankle_x)
        # how far the toes reach ahead of the ankles (the front of the contact spheres)
        self.toe_ahead = float(
            max(self.data.geom_xpos[g][0] + m.geom_size[g][0] for g in spheres) - ankle_x
        )
        self.ranges = {
            j: tuple(math.radians(v) for v in JOINT_RANGES_DEG[base_joint(j)]) for j in self.joints
        }
        # Stance: where the soles are when standing with all joints at zero (root at the origin).
        self._fk(np.zeros(len(self.joints)), pitch=0.0)
        self.sole_half_width = float(self.data.site_xpos[self.sole_l][1])
        self.standing_root_z = float(-self.data.site_xpos[self.sole_l][2])

    def _fk(self, joints: np.ndarray, *, pitch: float, pos=(0.0, 0.0, 0.0)) -> None:
        d = self.data
        d.qpos[:] = 0.0
        d.qpos[:3] = pos
        d.qpos[3:7] = [math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0]
        d.qpos[self.jadr] = joints
        mujoco.mj_kinematics(self.model, d)

    def pose(self, joints: np.ndarray, *, box_mass_kg: float = 0.0) -> tuple[np.ndarray, dict]:
        """Balance and plant a posture (yaw 0, stance at the origin).

        Given every joint but the ankles, solve the ankle dorsiflexion that keeps the centre of
        mass (with a box of ``box_mass_kg`` at the hands) ``cop_ahead`` in front of the ankles,
        then place the root so that the soles are flat at the stance points. Returns the joints
        (ankles filled in) and ``{"root": (x, z), "pitch", "hands": (x, z), "com": (x, z)}``.
        """
        j = np.array(joints, dtype=float)
        i = self.idx
        hip = j[i["hip_flexion_l"]]
        knee = j[i["knee_flexion_l"]]
        for s in ("l", "r"):
            j[i[f"ankle_dorsiflexion_{s}"]] = 0.0
        self._fk(j, pitch=hip - knee)
        d = self.data
        com = (self.body_mass[self.upper, None] * d.xipos[self.upper]).sum(0)
        m_up = self.body_mass[self.upper].sum()
        hands = 0.5 * (d.site_xpos[self.grip[0]] + d.site_xpos[self.grip[1]])
        com = (com + box_mass_kg * hands) / (m_up + box_mass_kg)
        ankle = d.xanchor[self.ankle_l]
        dx, dz = com[0] - ankle[0], com[2] - ankle[2]
        r = math.hypot(dx, dz)
        a = math.asin(np.clip(self.cop_ahead / r, -1, 1)) - math.atan2(dx, dz)
        lo, hi = self.ranges["ankle_dorsiflexion_l"]
        if not lo <= a <= hi:
            raise MotionError(
                f"balancing this posture needs {math.degrees(a):.0f} deg at the ankles, outside "
                "their range; use a shallower depth or another style"
            )
        for s in ("l", "r"):
            j[i[f"ankle_dorsiflexion_{s}"]] = a
        pitch = hip - knee + a
        self._fk(j, pitch=pitch)
        sole = d.site_xpos[self.sole_l]
        root = np.array([-sole[0], 0.0, -sole[2]])
        hands = 0.5 * (d.site_xpos[self.grip[0]] + d.site_xpos[self.grip[1]]) + root
        com_w = (self.body_mass[1:, None] * d.xipos[1:]).sum(0) / self.total_mass + root
        ankle_w = d.xanchor[self.ankle_l][0] + root[0]
        return j, {
            "ankle_x": float(ankle_w),
            "root": (float(root[0]), float(root[2])),
            "pitch": float(pitch),
            "hands": (float(hands[0]), float(hands[2])),
            "com": (float(com_w[0]), float(com_w[2])),
        }


# ---------------------------------------------------------------------------------------------
# Postures


@dataclass(frozen=True)
class SubjectStyle:
    """A subject's own way of lifting (drawn once per subject and seed)."""

    bottom_deg: dict  # hip_flexion, l5s1_flexion, knee_flexion at depth 1
    elbow_deg: float
    timing_scale: float  # multiplies motion_fraction
    arm_lead_deg: float  # extra shoulder flexion beyond hanging vertically
    neck_deg: float


def draw_style(params: MotionParams, rng: np.random.Generator) -> SubjectStyle:
    v = params.variation
    base = STYLE_BOTTOM_DEG[params.style]
    bottom = {k: val * (1.0 + 0.08 * v * rng.standard_normal()) for k, val in base.items()}
    return SubjectStyle(
        bottom_deg=bottom,
        elbow_deg=ELBOW_FLEXION_DEG * (1.0 + 0.3 * v * rng.standard_normal()),
        timing_scale=float(np.clip(1.0 + 0.05 * v * rng.standard_normal(), 0.85, 1.15)),
        arm_lead_deg=5.0 * v * rng.standard_normal(),
        neck_deg=-10.0 + 4.0 * v * rng.standard_normal(),
    )


def posture(kin: HumanKinematics, style: SubjectStyle, depth: float) -> np.ndarray:
    """Joint angles (ankles left at zero) of a style at ``depth`` (0 upright, 1 the style's bottom).

    The arms hang vertically (shoulder flexion equals the trunk's pitch) with the style's lead,
    the elbows slightly flexed; the neck keeps the gaze ahead.
    """
    j = np.zeros(len(kin.joints))
    i = kin.idx
    b = {k: math.radians(v) * depth for k, v in style.bottom_deg.items()}
    for s in ("l", "r"):
        j[i[f"hip_flexion_{s}"]] = b["hip_flexion"]
        j[i[f"knee_flexion_{s}"]] = b["knee_flexion"]
    j[i["l5s1_flexion"]] = b["l5s1_flexion"]
    trunk_pitch = b["hip_flexion"] - b["knee_flexion"] + b["l5s1_flexion"]
    for s in ("l", "r"):
        j[i[f"shoulder_flexion_{s}"]] = trunk_pitch + math.radians(style.arm_lead_deg) * depth
        j[i[f"elbow_flexion_{s}"]] = math.radians(style.elbow_deg)
        j[i[f"shoulder_abduction_{s}"]] = math.radians(4.0)
    j[i["neck_flexion"]] = math.radians(style.neck_deg) * depth
    return j


def solve_depth(
    kin: HumanKinematics, style: SubjectStyle, hand_z: float, *, box_mass_kg: float
) -> float:
    """Depth at which the balanced posture puts the hands at height ``hand_z`` (bisection)."""

    def feasible(depth: float) -> bool:
        try:
            j, _ = kin.pose(posture(kin, style, depth), box_mass_kg=box_mass_kg)
            check_ranges(kin, j)
        except MotionError:
            return False
        return True

    def z_at(depth: float) -> float:
        _, info = kin.pose(posture(kin, style, depth), box_mass_kg=box_mass_kg)
        return info["hands"][1]

    lo, hi = 0.2, 1.6
    if not feasible(hi):  # the deepest balanced posture within the joint ranges
        a, b = lo, hi
        for _ in range(30):
            mid = 0.5 * (a + b)
            a, b = (mid, b) if feasible(mid) else (a, mid)
        hi = a
    if z_at(hi) > hand_z:
        raise OutOfReachError(
            f"the handles at {hand_z:.2f} m are out of reach for this subject in this style "
            "(balanced, within the joint ranges); use a taller box or another style"
        )
    if z_at(lo) < hand_z:
        return lo
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if z_at(mid) > hand_z:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


#: Gap kept between the toes and the box's near side (m).
TOE_CLEARANCE_M = 0.04


def reach_for_box(
    kin: HumanKinematics,
    style: SubjectStyle,
    hand_z: float,
    box_depth_m: float,
    *,
    box_mass_kg: float,
) -> tuple[SubjectStyle, float, dict]:
    """The style (arm lead) and depth that put the hands at ``hand_z`` over a box whose near
    side keeps :data:`TOE_CLEARANCE_M` from the toes.

    Hands that would come down on the box's near half (a tall subject's, or a squat's) reach
    forward instead: the shoulders flex a little more, in 2-degree steps, and the depth is
    solved again. A style whose deepest balanced posture cannot bring the hands down to the
    handles bends the knees more, as people do when a load is too low to reach with their
    usual technique: its bottom angles are blended towards the squat style's in steps of
    :data:`SQUAT_BLEND_STEP` until the handles are in reach (a style that reaches them is
    used as it is). Returns the style, the depth and the balanced pose's ``info``.
    """
    steps = int(round(1.0 / SQUAT_BLEND_STEP))
    for k in range(steps + 1):
        base = style if k == 0 else towards_squat(style, k * SQUAT_BLEND_STEP)
        try:
            for extra in range(0, 62, 2):
                st = replace(base, arm_lead_deg=base.arm_lead_deg + extra)
                depth = solve_depth(kin, st, hand_z, box_mass_kg=box_mass_kg)
                _, info = kin.pose(posture(kin, st, depth), box_mass_kg=box_mass_kg)
                toe_x = info["ankle_x"] + kin.toe_ahead
                if info["hands"][0] >= toe_x + TOE_CLEARANCE_M + 0.5 * box_depth_m:
                    return st, depth, info
        except OutOfReachError:
            if k == steps:
                raise
            continue
        raise MotionError(
            "the box cannot be reached without stepping on it in this style; "
            "use another style or a smaller box"
        )
    raise AssertionError("unreachable")  # pragma: no cover


#: Step of the blend towards the squat style when a style cannot reach the handles.
SQUAT_BLEND_STEP = 0.1


def towards_squat(style: SubjectStyle, w: float) -> SubjectStyle:
    """``style`` with its bottom angles a fraction ``w`` of the way to the squat style's."""
    sq = STYLE_BOTTOM_DEG["squat"]
    return replace(
        style, bottom_deg={k: (1.0 - w) * v + w * sq[k] for k, v in style.bottom_deg.items()}
    )


def check_ranges(kin: HumanKinematics, joints: np.ndarray) -> None:
    for k, name in enumerate(kin.joints):
        lo, hi = kin.ranges[name]
        if not lo - 1e-9 <= joints[k] <= hi + 1e-9:
            raise MotionError(
                f"{name} reaches {math.degrees(joints[k]):.0f} deg, outside its range "
                f"[{math.degrees(lo):.0f}, {math.degrees(hi):.0f}]; reduce the depth or variation"
            )


# ---------------------------------------------------------------------------------------------
# The timeline


@dataclass
class _Builder:
    kin: HumanKinematics
    style: SubjectStyle
    params: MotionParams
    t: list = field(default_factory=list)
    c: list = field(default_factory=list)
    ph: list = field(default_factory=list)
    hm: list = field(default_factory=list)
    tg: list = field(default_factory=list)
    events: list = field(default_factory=list)
    cycles: list = field(default_factory=list)
    now: float = 0.0
    stance: tuple = (0.0, 0.0, 0.0)  # x, y, yaw of the stance frame
    held_mass: float = 0.0

    def _emit(self, local: np.ndarray, joints: np.ndarray, phase: str, target) -> None:
        """Append one sample; ``local`` = (x_fwd, z, pitch) in the stance frame."""
        x0, y0, yaw = self.stance
        cy, sy = math.cos(yaw), math.sin(yaw)
        row = np.concatenate(
            [[x0 + cy * local[0], y0 + sy * local[0], local[1], yaw, local[2]], joints]
        )
        self.t.append(self.now)
        self.c.append(row)
        self.ph.append(PHASES[phase])
        self.hm.append(self.held_mass)
        self.tg.append(target)
        self.now += 1.0 / SAMPLE_HZ

    def _pose(self, depth: float) -> tuple[np.ndarray, tuple]:
        j, info = self.kin.pose(posture(self.kin, self.style, depth), box_mass_kg=self.held_mass)
        return j, (info["root"][0], info["root"][1], info["pitch"])

    def stand(self, duration: float, target=None) -> None:
        j, local = self._pose(0.0)
        for _ in range(max(1, round(duration * SAMPLE_HZ))):
            self._emit(np.array(local), j, "stand", target)

    def move_depth(
        self,
        d0: float,
        d1: float,
        duration: float,
        phase: str,
        target,
        *,
        mass_to: float | None = None,
        ramp_fraction: float = 0.4,
    ) -> None:
        """Move between depths (minimum jerk); with ``mass_to`` the box weight in the balance
        ramps to that value over the first ``ramp_fraction`` of the movement."""
        n = max(1, round(duration * SAMPLE_HZ))
        m0 = self.held_mass
        m1 = m0 if mass_to is None else mass_to
        for k in range(n):
            u = (k + 0.5) / n
            self.held_mass = m0 + (m1 - m0) * float(minimum_jerk(u / ramp_fraction))
            depth = d0 + (d1 - d0) * float(minimum_jerk(u))
            j, local = self._pose(depth)
            check_ranges(self.kin, j)
            self._emit(np.array(local), j, phase, target)
        self.held_mass = m1

    def hold(
        self, depth: float, duration: float, phase: str, target, *, mass_to: float | None = None
    ) -> None:
        """Hold a posture; with ``mass_to`` the box weight in the balance ramps to that value
        (the subject shifts its weight smoothly as the box is taken up or let go)."""
        n = max(1, round(duration * SAMPLE_HZ))
        m0 = self.held_mass
        m1 = m0 if mass_to is None else mass_to
        for k in range(n):
            self.held_mass = m0 + (m1 - m0) * float(minimum_jerk((k + 0.5) / n))
            j, local = self._pose(depth)
            self._emit(np.array(local), j, phase, target)
        self.held_mass = m1

    def walk(self, to_xy: tuple[float, float], target) -> None:
        """Walk straight from the stance point to ``to_xy`` (already facing it)."""
        x0, y0, yaw = self.stance
        dist = math.hypot(to_xy[0] - x0, to_xy[1] - y0)
        if dist < 1e-6:
            return
        v = self.params.walk_speed_m_s
        duration = 1.5 * dist / v + 0.6  # minimum-jerk peaks at 1.875x its mean speed
        step = self.params.step_length_m * self.kin.subject.height_m
        n = max(2, round(duration * SAMPLE_HZ))
        j0, local0 = self._pose(0.0)
        i = self.kin.idx
        for k in range(n):
            u = (k + 0.5) / n
            s = dist * float(minimum_jerk(u))
            # gait phase advances with distance: one stride (two steps) per 2*step metres
            phi = math.pi * s / step
            amp = float(minimum_jerk(min(u, 1 - u) * 5.0))  # ramp the stepping in and out
            j = j0.copy()
            for side, off in (("l", 0.0), ("r", math.pi)):
                p = phi + off
                j[i[f"hip_flexion_{side}"]] += amp * math.radians(18.0) * math.sin(p)
                swing = max(0.0, math.sin(p + 0.6)) ** 2
                j[i[f"knee_flexion_{side}"]] += amp * math.radians(5.0 + 50.0 * swing)
                j[i[f"ankle_dorsiflexion_{side}"]] += amp * math.radians(6.0) * math.sin(p - 0.8)
                if self.held_mass == 0.0:  # the arms swing only when the hands are free
                    j[i[f"shoulder_flexion_{side}"]] -= amp * math.radians(12.0) * math.sin(p)
            # pelvis height drops with the knees a little, leans forward a little
            z = local0[1] - amp * 0.015 * self.kin.subject.height_m * (1 - math.cos(2 * phi)) / 2
            # samples are emitted in the starting stance frame, ``s`` metres along its heading
            self._emit(
                np.array([s + local0[0], z, local0[2] + amp * math.radians(3.0)]), j, "walk", target
            )
        self.stance = (to_xy[0], to_xy[1], yaw)

    def turn(self, to_yaw: float, target) -> None:
        x0, y0, yaw0 = self.stance
        dyaw = (to_yaw - yaw0 + math.pi) % (2 * math.pi) - math.pi
        if abs(dyaw) < 1e-6:
            return
        duration = 1.0 + 1.0 * abs(dyaw) / math.pi
        n = max(2, round(duration * SAMPLE_HZ))
        cycles = max(1, round(duration * 0.9))  # stepping in place at ~0.9 strides/s
        j0, local = self._pose(0.0)
        i = self.kin.idx
        for k in range(n):
            u = (k + 0.5) / n
            yaw = yaw0 + dyaw * float(minimum_jerk(u))
            self.stance = (x0, y0, yaw)
            j = j0.copy()
            phi = 2 * math.pi * cycles * u
            amp = math.sin(math.pi * u)
            for side, off in (("l", 0.0), ("r", math.pi)):
                lift = max(0.0, math.sin(phi + off)) ** 2
                j[i[f"hip_flexion_{side}"]] += amp * math.radians(15.0) * lift
                j[i[f"knee_flexion_{side}"]] += amp * math.radians(30.0) * lift
            self._emit(np.array(local), j, "turn", target)
        self.stance = (x0, y0, yaw0 + dyaw)

    def lift_cycle(
        self,
        box: str,
        box_mass: float,
        depth: float,
        *,
        down_s: float,
        bottom_s: float,
        up_s: float,
        pick: bool,
        put: bool,
    ) -> None:
        """Lower (to pick up or put down), hold at the bottom, lift back up.

        The balance anticipates the box: its weight enters the centre-of-mass target during an
        empty descent (the subject leans back a little on the way down, as people do) and
        stays there until the subject rises without it, so nothing shifts while the hands are
        at the box. The centre of pressure that the ground must supply therefore moves within
        the feet before the grasp instead of jumping when the box leaves the floor.
        """
        start = self.now
        self.move_depth(0.0, depth, down_s, "lower", box, mass_to=box_mass, ramp_fraction=1.0)
        if put:
            self.events.append(Event(self.now, "release", box))
        if pick:
            self.hold(depth, 0.4 * bottom_s, "bottom", box)
            self.events.append(Event(self.now, "grasp", box))
            self.hold(depth, 0.6 * bottom_s, "bottom", box)
        else:
            self.hold(depth, bottom_s, "bottom", box)
        onset = self.now
        self.move_depth(
            depth,
            0.0,
            up_s,
            "lift",
            box if pick else None,
            mass_to=None if pick else 0.0,
            ramp_fraction=1.0,
        )
        if pick:
            self.cycles.append(LiftCycle(start, onset, self.now, box))

    def reference(self, box_positions: dict) -> Reference:
        return Reference(
            times=np.array(self.t) - self.t[0],
            coords=np.array(self.c),
            phases=np.array(self.ph, dtype=np.int8),
            held_kg=np.array(self.hm),
            targets=list(self.tg),
            events=self.events,
            cycles=self.cycles,
            joint_names=list(self.kin.joints),
            box_positions=box_positions,
        )


#: The hands stop this far above the handles: boxes are put down from just above the floor.
GRASP_CLEARANCE_M = 0.015


def _handle_height(box_type) -> float:
    from exolift.sim.boxes import FLOOR_GAP_M, HANDLE_HEIGHT_FRAC

    height = box_type.size_m[2]
    handle = FLOOR_GAP_M + (HANDLE_HEIGHT_FRAC * height if box_type.handles else height)
    return handle + GRASP_CLEARANCE_M


def baseline_reference(
    subject: Subject,
    *,
    box_type,
    box_mass_kg: float,
    params: MotionParams | None = None,
    rng: np.random.Generator,
    box: str = "b0",
) -> tuple[Reference, dict]:
    """The baseline protocol: fixed stance, lifting paced by the metronome.

    Lower on odd beats and lift on even beats: each cycle is a descent to the box at the feet
    (put it down, pick it up again), a short hold and the lift. The first descent only picks
    the box up; after the last cycle the box is put down once more and the subject stands.
    Returns the reference and the box placement ``{"pos_xy", "yaw_rad", "depth"}`` that puts
    its handles at the hands of the bottom posture.
    """
    params = params or MotionParams()
    kin = HumanKinematics(subject)
    style = draw_style(params, rng)
    hand_z = _handle_height(box_type)
    # the balance at the bottom counts the box (the subject anticipates it); the box stands
    # in front of the toes, the hands reach for it
    style, depth, info = reach_for_box(
        kin, style, hand_z, box_type.size_m[1], box_mass_kg=box_mass_kg
    )
    box_x = info["hands"][0]
    beat = params.beat_s
    move = beat * params.motion_fraction * style.timing_scale
    move = min(move, beat - 0.1)
    b = _Builder(kin=kin, style=style, params=params)
    b.stand(params.lead_in_s)
    for k in range(params.cycles):
        # beat 2k+1: lower; beat 2k+2: lift. The lowering ends with the box on the floor.
        b.lift_cycle(
            box,
            box_mass_kg,
            depth,
            down_s=move,
            bottom_s=beat - move,
            up_s=move,
            pick=True,
            put=k > 0,
        )
        b.stand(beat - move, None if k == params.cycles - 1 else box)
    b.move_depth(0.0, depth, move, "lower", box)
    b.events.append(Event(b.now, "release", box))
    b.hold(depth, beat - move, "bottom", None)
    b.move_depth(depth, 0.0, move, "lift", None, mass_to=0.0, ramp_fraction=1.0)
    remaining = params.duration_s - b.now
    if remaining < -1e-9:
        raise MotionError(
            f"{params.cycles} cycles at {params.bpm:g} bpm take {b.now:.1f} s, longer than the "
            f"{params.duration_s:g} s acquisition; lengthen duration_s or use fewer cycles"
        )
    b.stand(max(remaining, 1.0 / SAMPLE_HZ))
    placement = {"pos_xy": (box_x, 0.0), "yaw_rad": -math.pi / 2, "depth": depth}
    return b.reference({box: (box_x, 0.0, -math.pi / 2)}), placement


def validation_reference(
    subject: Subject,
    *,
    boxes: list[tuple[str, object, float]],
    rounds: list[list[tuple[str, tuple[float, float]]]],
    params: MotionParams | None = None,
    rng: np.random.Generator,
) -> Reference:
    """The validation protocol: walk to a box, lift it, carry it to the start, put it down.

    ``boxes``: (name, box type, mass kg). ``rounds``: per round, the boxes in the order they are
    lifted with the (x, y) where each stands ahead at the round's start (shuffled by the
    caller). Before each round the experimenter sets the boxes out (a ``place`` event the trial
    carries out while nobody touches them). The subject starts at the origin facing +x, turns
    towards the box, walks to where the bottom posture's hands meet its handles, picks it up,
    turns, walks back to the start line, turns to face away from the course and puts the box
    down behind the line (one spot per box), then turns to the course again.
    """
    params = params or MotionParams()
    kin = HumanKinematics(subject)
    style = draw_style(params, rng)
    b = _Builder(kin=kin, style=style, params=params)
    base_style = style
    spec = {name: (bt, mass) for name, bt, mass in boxes}
    drop_y = {name: y for (name, _, _), y in zip(boxes, (0.9, 0.0, -0.9), strict=False)}
    move = params.beat_s * params.motion_fraction * style.timing_scale
    first_positions = {}
    for round_k, round_boxes in enumerate(rounds):
        for name, xy in round_boxes:
            heading0 = math.atan2(xy[1], xy[0])
            yaw = heading0 - math.pi / 2
            first_positions.setdefault(name, (float(xy[0]), float(xy[1]), yaw))
            b.events.append(PlaceEvent(b.now, "place", name, (float(xy[0]), float(xy[1])), yaw))
        b.stand(params.lead_in_s if round_k == 0 else 0.5)
        for name, xy in round_boxes:
            box_type, mass = spec[name]
            b.style, depth, info = reach_for_box(
                kin, base_style, _handle_height(box_type), box_type.size_m[1], box_mass_kg=mass
            )
            reach = info["hands"][0]
            x0, y0, _ = b.stance
            goal = np.asarray(xy, dtype=float)
            # approach along the line from the start (the box's handles face that line)
            heading = math.atan2(goal[1], goal[0])
            stop = goal - reach * np.array([math.cos(heading), math.sin(heading)])
            b.turn(math.atan2(stop[1] - y0, stop[0] - x0), name)
            b.walk((float(stop[0]), float(stop[1])), name)
            b.turn(heading, name)
            b.stand(0.2, name)
            b.lift_cycle(
                name, mass, depth, down_s=move, bottom_s=0.4, up_s=move, pick=True, put=False
            )
            home = (0.0, drop_y[name])
            x0, y0, _ = b.stance
            b.turn(math.atan2(home[1] - y0, home[0] - x0), name)
            b.walk(home, name)
            b.turn(math.pi, name)
            b.move_depth(0.0, depth, move, "lower", name)
            b.events.append(Event(b.now, "release", name))
            b.hold(depth, 0.4, "bottom", None)
            b.move_depth(depth, 0.0, move, "lift", None, mass_to=0.0, ramp_fraction=1.0)
        b.turn(0.0, None)
    b.stand(1.0)
    return b.reference(first_positions)


@dataclass(frozen=True)
class PlaceEvent(Event):
    """The experimenter sets a box out at ``xy`` with ``yaw`` (between rounds)."""

    xy: tuple[float, float] = (0.0, 0.0)
    yaw: float = 0.0


def hold_reference(
    subject: Subject,
    *,
    depth: float,
    box_mass_kg: float = 0.0,
    duration_s: float = 2.0,
    params: MotionParams | None = None,
    rng: np.random.Generator,
    box: str = "b0",
) -> tuple[Reference, dict]:
    """A static hold: the subject holds a posture (``depth`` of its style) still for
    ``duration_s``, with a box grasped from the start. Returns the reference and the hands'
    position (x, z) where the trial puts the box (used by tests against hand calculations).
    """
    params = params or MotionParams()
    kin = HumanKinematics(subject)
    style = draw_style(params, rng)
    b = _Builder(kin=kin, style=style, params=params)
    b.held_mass = box_mass_kg
    b.events.append(Event(0.0, "grasp", box))
    b.hold(depth, duration_s, "bottom", box)
    _, info = kin.pose(posture(kin, style, depth), box_mass_kg=box_mass_kg)
    return b.reference({box: (info["hands"][0], 0.0, -math.pi / 2)}), {"hands": info["hands"]}
