"""One closed-loop trial: the virtual subject tracks a scripted motion with its joint actuators.

The human is driven by computed torque: at every physics step the joint torques are
``[M(q) a_des + c(q, qd) - f_passive - f_constraint]`` on the human's joints, where
``a_des = qdd_ref + Kp (q_ref - q) + Kd (qd_ref - qd)`` and ``f_constraint`` are the contact,
grasp and exoskeleton-coupling forces of the previous step (1 ms old). The torques go through
the human's strength-limited joint actuators (``human/reserve_<joint>``); whatever the
exoskeleton supplies through its couplings is therefore torque the human no longer produces.

The free root (pelvis) has no actuator. The inverse-dynamics force it would need is the
*residual* (as in OpenSim's residual reduction): applied in full while walking and turning (a
soft guide of the pelvis along the path), and only its horizontal, roll and yaw parts while
standing and lifting, where the feet are planted and the ground must carry the subject. The
residual is logged and summarised.

The exoskeleton is driven by an :class:`ExoDrive`: none (``no_exo``), a prescribed hip torque
through the ideal torque sources (this module), or the controller cascade (controllers/).

Divergence (non-finite state, energy blow-up, a body through the floor, tracking lost) stops the
trial with :class:`sim.errors.DivergenceError` naming the time and the cause.
"""

from __future__ import annotations

import math
import time
import zlib
from dataclasses import dataclass, field

import mujoco
import numpy as np

from exolift.errors import DivergenceError, ExoliftError
from exolift.sim.anthropometry import Subject
from exolift.sim.boxes import BoxPlacement, load_catalogue, payload_class
from exolift.sim.human import joint_names
from exolift.sim.motion import (
    PHASES,
    SAMPLE_HZ,
    MotionParams,
    PlaceEvent,
    Reference,
    baseline_reference,
    coords_to_state,
    hold_reference,
    validation_reference,
)
from exolift.sim.scene import EXO_PREFIX, HUMAN_PREFIX, SceneConfig, build_spec

PROTOCOLS = ("baseline", "validation", "hold")
CONDITIONS = ("no_exo", "low", "medium", "strong", "static", "adaptive")
PAYLOADS_KG = (5.0, 10.0, 15.0)
GRAVITY = 9.81
#: Weighting length of the sole moments in the split of the ground reaction over the feet (m).
SOLE_MOMENT_ARM_M = 0.03

#: Flexion joints whose moments are reported, extension positive (= minus the flexion torque).
MOMENT_JOINTS = {
    "l5s1_moment_nm": "l5s1_flexion",
    "hip_moment_l_nm": "hip_flexion_l",
    "hip_moment_r_nm": "hip_flexion_r",
    "knee_moment_l_nm": "knee_flexion_l",
    "knee_moment_r_nm": "knee_flexion_r",
}


class TrialError(ExoliftError):
    """Bad trial settings."""


@dataclass(frozen=True)
class TrackingGains:
    """Computed-torque feedback: natural frequency (rad/s) and damping ratio of the error."""

    omega_n: float = 20.0
    zeta: float = 1.0


@dataclass
class TrialSpec:
    """What a trial runs. ``exo_drive`` decides what drives the exoskeleton (see ExoDrive)."""

    protocol: str = "baseline"
    condition: str = "no_exo"
    payload_kg: float = 10.0
    subject: Subject = field(default_factory=lambda: Subject(height_m=1.76, mass_kg=72.0))
    seed: int = 0
    motion: MotionParams = field(default_factory=MotionParams)
    physics_dt_s: float = 0.001
    log_hz: float = 200.0
    tracking: TrackingGains = field(default_factory=TrackingGains)
    box_type: str | None = None  # baseline: the box's type (default: first training type)
    hold_depth: float = 0.5  # "hold" protocol (static hold of a posture, for checks): depth
    human_control_hz: float = 250.0  # rate of the computed-torque update of the human
    #: seed of the subject's own way of moving and of its calibration (None: from the subject's
    #: id and body), so a subject lifts alike in all its conditions; ``seed`` drives the noise
    subject_seed: int | None = None
    #: validation boxes of the held-out types and layouts (never seen by the vision models)
    held_out_boxes: bool = False

    def __post_init__(self) -> None:
        if self.protocol not in PROTOCOLS:
            raise TrialError(f"unknown protocol {self.protocol!r}; use baseline or validation")
        if self.condition not in CONDITIONS:
            raise TrialError(
                f"unknown condition {self.condition!r}; use one of {', '.join(CONDITIONS)}"
            )
        if self.protocol != "validation" and self.payload_kg not in PAYLOADS_KG:
            raise TrialError(
                f"payload {self.payload_kg:g} kg is not one of 5, 10, 15; pass --payload-kg 5|10|15"
            )
        steps_per_ctl = 1.0 / (self.physics_dt_s * self.human_control_hz)
        if abs(steps_per_ctl - round(steps_per_ctl)) > 1e-9 or round(steps_per_ctl) < 1:
            raise TrialError(
                f"human control rate {self.human_control_hz:g} Hz is not an integer divisor of "
                f"the physics rate {1 / self.physics_dt_s:g} Hz; choose e.g. 250 or 500 Hz"
            )
        steps_per_log = 1.0 / (self.physics_dt_s * self.log_hz)
        if abs(steps_per_log - round(steps_per_log)) > 1e-9 or round(steps_per_log) < 1:
            raise TrialError(
                f"log rate {self.log_hz:g} Hz is not an integer divisor of the physics rate "
                f"{1 / self.physics_dt_s:g} Hz; choose e.g. 100 or 200 Hz"
            )

    @property
    def exo(self) -> bool:
        return self.condition != "no_exo"

    @property
    def motion_seed(self) -> int:
        if self.subject_seed is not None:
            return int(self.subject_seed)
        key = f"{self.subject.id}|{self.subject.height_m:.6f}|{self.subject.mass_kg:.6f}"
        return zlib.crc32(key.encode())


class ExoDrive:
    """What drives the exoskeleton. Subclasses set actuator controls each physics step."""

    columns: tuple[str, ...] = ()

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData, trial: Trial) -> None:
        self.model, self.data, self.trial = model, data, trial

    def control(self, t: float) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def log(self) -> dict[str, float]:
        return {}

    def parameters(self) -> dict:
        return {}

    def faults(self) -> list[dict]:
        return []

    def payload_class_est(self) -> int:
        return -1


class NoDrive(ExoDrive):
    def control(self, t: float) -> None:
        return None


class PrescribedHipTorque(ExoDrive):
    """Ideal hip torque sources driven by a prescribed profile of the true trunk flexion.

    ``tau = peak_nm * clip(sin(theta_trunk), 0, 1)`` split evenly over both hips (extension),
    applied exactly between the exoskeleton's frame and thigh links (no SEA).
    """

    def __init__(self, peak_nm: float = 20.0) -> None:
        self.peak_nm = peak_nm
        self._tau = 0.0

    def bind(self, model, data, trial) -> None:
        super().bind(model, data, trial)
        self.act = [model.actuator(EXO_PREFIX + f"ideal_hip_{s}").id for s in ("l", "r")]

    def control(self, t: float) -> None:
        theta = self.trial.trunk_flexion()
        self._tau = self.peak_nm * min(max(math.sin(theta), 0.0), 1.0)
        for a in self.act:
            self.data.ctrl[a] = 0.5 * self._tau

    def log(self) -> dict[str, float]:
        return {"tau_adj_nm": self._tau}

    def parameters(self) -> dict:
        return {"drive": "prescribed", "peak_nm": self.peak_nm, "ablations": ["sea"]}


@dataclass
class TrialResult:
    """What a finished trial produced (before static optimisation and EMG)."""

    spec: TrialSpec
    log: dict[str, np.ndarray]
    reference: Reference
    boxes: list[dict]
    grasp_log: list[dict]
    residual: dict
    tracking_rmse_rad: float
    wall_s: float
    steps: int
    drive: ExoDrive
    qpos: np.ndarray  # (n_log, nq) full state at the log ticks, for static optimisation
    qvel: np.ndarray
    qacc: np.ndarray  # (n_log, nv) the accelerations the physics produced at those ticks
    model: mujoco.MjModel
    joint_torques: dict  # joint -> (n_log,) torque of the human's joint actuators (Nm)
    sink_m: tuple

    @property
    def realtime_factor(self) -> float:
        return self.steps * self.spec.physics_dt_s / self.wall_s


def _rot_quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


class Trial:
    """Build the scene and reference of a :class:`TrialSpec` and run it."""

    def __init__(self, spec: TrialSpec, drive: ExoDrive | None = None) -> None:
        self.spec = spec
        self.rng = np.random.default_rng(spec.seed)
        self.drive = drive if drive is not None else NoDrive()
        if not spec.exo and not isinstance(self.drive, NoDrive):
            raise TrialError("the no_exo condition takes no exoskeleton drive")
        self.just_released = False
        self._build()

    # -- construction ---------------------------------------------------------------------
    def _build(self) -> None:
        spec = self.spec
        catalogue = load_catalogue()
        types, _ = catalogue.split(held_out=False)
        motion_rng = np.random.default_rng([spec.motion_seed, 1])
        if spec.protocol == "hold":
            type_id = spec.box_type or types[0]
            layout = catalogue.layouts_for(spec.payload_kg, held_out=False)[0]
            ref, info = hold_reference(
                spec.subject,
                depth=spec.hold_depth,
                box_mass_kg=catalogue.layout(layout).payload_kg,
                duration_s=spec.motion.duration_s,
                params=spec.motion,
                rng=motion_rng,
            )
            self._hold_hands = info["hands"]
            placements = (
                BoxPlacement("b0", type_id, layout, (info["hands"][0], 0.0), -math.pi / 2),
            )
        elif spec.protocol == "baseline":
            type_id = spec.box_type or types[0]
            layout = catalogue.layouts_for(spec.payload_kg, held_out=False)[0]
            box_type = catalogue.box_type(type_id)
            ref, place = baseline_reference(
                spec.subject,
                box_type=box_type,
                box_mass_kg=catalogue.layout(layout).payload_kg,
                params=spec.motion,
                rng=motion_rng,
            )
            placements = (BoxPlacement("b0", type_id, layout, place["pos_xy"], place["yaw_rad"]),)
        else:
            layouts = []
            vtypes = catalogue.split(held_out=True)[0] if spec.held_out_boxes else types
            for k, payload in enumerate(PAYLOADS_KG):
                pool = catalogue.layouts_for(payload, held_out=spec.held_out_boxes)
                layouts.append((f"b{k}", vtypes[k % len(vtypes)], pool[0]))
            slots = [(2.5, 0.8), (2.5, 0.0), (2.5, -0.8)]
            rounds = []
            for _ in range(spec.motion.rounds):
                perm = self.rng.permutation(3)
                order = self.rng.permutation(3)
                rounds.append([(layouts[i][0], slots[perm[i]]) for i in order])
            boxes = [
                (name, catalogue.box_type(t), catalogue.layout(lay).payload_kg)
                for name, t, lay in layouts
            ]
            ref = validation_reference(
                spec.subject, boxes=boxes, rounds=rounds, params=spec.motion, rng=motion_rng
            )
            placements = tuple(
                BoxPlacement(name, t, lay, ref.box_positions[name][:2], ref.box_positions[name][2])
                for name, t, lay in layouts
            )
        self.reference = ref
        self.placements = placements
        self.box_info = [
            {
                "id": p.name,
                "type": p.type_id,
                "layout": p.layout_id,
                "mass_kg": catalogue.layout(p.layout_id).payload_kg,
                "class": payload_class(catalogue.layout(p.layout_id).payload_kg),
                "position_xy_m": list(map(float, p.pos_xy)),
            }
            for p in placements
        ]
        scene = SceneConfig(exo=spec.exo, boxes=placements)
        mspec = build_spec(spec.subject, scene)
        mspec.option.timestep = spec.physics_dt_s
        # grasp: a weld between each hand and each box, off until the hands reach the handles
        for p in placements:
            for side in ("l", "r"):
                eq = mspec.add_equality()
                eq.name = f"grasp_{p.name}_{side}"
                eq.type = mujoco.mjtEq.mjEQ_WELD
                eq.objtype = mujoco.mjtObj.mjOBJ_BODY
                eq.name1 = HUMAN_PREFIX + f"hand_{side}"
                eq.name2 = f"box_{p.name}"
                eq.active = False
                eq.solref = [0.005, 1.0]
        # the hands hold boxes through the grasp welds; their contact spheres touch only the floor
        for side in ("l", "r"):
            g = mspec.geom(HUMAN_PREFIX + f"hand_{side}_contact")
            g.contype, g.conaffinity = 2, 0
        # the muscles do not act in the physics (static optimisation computes them afterwards)
        for a in mspec.actuators:
            if a.name.startswith(HUMAN_PREFIX) and not a.name.startswith(HUMAN_PREFIX + "reserve"):
                a.group = 1
        self.model = mspec.compile()
        self.model.opt.disableactuator = 1 << 1
        self.model.opt.jacobian = mujoco.mjtJacobian.mjJAC_DENSE
        self.model.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_INVDISCRETE
        self.data = mujoco.MjData(self.model)
        self._index()

    def _index(self) -> None:
        m = self.model
        root = m.joint(HUMAN_PREFIX + "root")
        self.root_qadr = int(root.qposadr[0])
        self.root_vadr = int(root.dofadr[0])
        self.joints = joint_names()
        self.j_qadr = np.array([m.joint(HUMAN_PREFIX + j).qposadr[0] for j in self.joints])
        self.j_vadr = np.array([m.joint(HUMAN_PREFIX + j).dofadr[0] for j in self.joints])
        self.human_v = np.concatenate([np.arange(self.root_vadr, self.root_vadr + 6), self.j_vadr])
        self.reserve = np.array([m.actuator(HUMAN_PREFIX + f"reserve_{j}").id for j in self.joints])
        self.reserve_lim = m.actuator_ctrlrange[self.reserve, 1].copy()
        self.moment_v = {k: m.joint(HUMAN_PREFIX + j).dofadr[0] for k, j in MOMENT_JOINTS.items()}
        self.thorax = m.body(HUMAN_PREFIX + "thorax").id
        self.pelvis = m.body(HUMAN_PREFIX + "pelvis").id
        self.head = m.body(HUMAN_PREFIX + "head").id
        self.human_bodies = np.array(
            [b for b in range(m.nbody) if m.body(b).name.startswith(HUMAN_PREFIX)]
        )
        self.box_body = {p.name: m.body(f"box_{p.name}").id for p in self.placements}
        self.box_qadr = {p.name: m.joint(f"box_{p.name}_free").qposadr[0] for p in self.placements}
        self.box_vadr = {p.name: m.joint(f"box_{p.name}_free").dofadr[0] for p in self.placements}
        self.grasp_eq = {
            (p.name, s): m.equality(f"grasp_{p.name}_{s}").id
            for p in self.placements
            for s in ("l", "r")
        }
        self.coupling_eq = [i for i in range(m.neq) if m.equality(i).name.startswith("coupling_")]
        self.grip = [m.site(HUMAN_PREFIX + f"hand_{s}_grip").id for s in ("l", "r")]
        self.hands = [m.body(HUMAN_PREFIX + f"hand_{s}").id for s in ("l", "r")]
        self.handles = {
            p.name: [m.site(f"box_{p.name}_handle_{h}").id for h in ("left", "right")]
            for p in self.placements
        }
        self.box_mass = {
            p.name: float(m.body_subtreemass[self.box_body[p.name]]) for p in self.placements
        }
        self.floor_geom = m.geom("floor").id
        self.soles = [m.site(HUMAN_PREFIX + f"foot_{s}_sole").id for s in ("l", "r")]
        feet = {m.body(HUMAN_PREFIX + f"foot_{s}").id for s in ("l", "r")}
        self._feet_geoms = {
            g: (int(m.geom_contype[g]), int(m.geom_conaffinity[g]))
            for g in range(m.ngeom)
            if m.geom_bodyid[g] in feet and (m.geom_contype[g] or m.geom_conaffinity[g])
        }
        self._feet_off = False
        self._bad_warnings = [
            (mujoco.mjtWarning.mjWARN_BADQACC, "non-finite or huge acceleration"),
            (mujoco.mjtWarning.mjWARN_BADQVEL, "non-finite or huge velocity"),
            (mujoco.mjtWarning.mjWARN_BADQPOS, "non-finite or huge position"),
        ]
        self._jfeet = np.zeros((12, m.nv))
        self.exo_v = np.array(
            [v for v in range(m.nv) if m.joint(m.dof_jntid[v]).name.startswith(EXO_PREFIX)],
            dtype=int,
        )
        # the exoskeleton's dofs that follow the human through the couplings (not the rotor,
        # which the SEA spring and the motor move)
        rotor = m.joint(EXO_PREFIX + "motor").dofadr[0] if self.exo_v.size else -1
        self.exo_follow = np.array([v for v in self.exo_v if v != rotor], dtype=int)
        self.exo_act = [
            (a, int(m.jnt_dofadr[m.actuator_trnid[a, 0]]), float(m.actuator_gear[a, 0]))
            for a in range(m.nu)
            if m.actuator(a).name.startswith(EXO_PREFIX)
            and m.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
        ]
        # rows of the couplings (weld 6, connect 3) and the per-held-state follower sets
        self._coupling_rows = sum(
            6 if m.eq_type[i] == mujoco.mjtEq.mjEQ_WELD else 3 for i in self.coupling_eq
        )
        self._row_range = np.arange(self._coupling_rows + 12)
        keys = {
            "coupling_belt": "belt_force_n",
            "coupling_chest": "chest_force_n",
            "coupling_cuff_l": "cuff_force_l_n",
            "coupling_cuff_r": "cuff_force_r_n",
        }
        self._coupling_force_rows = []
        r0 = 0
        for i in self.coupling_eq:
            self._coupling_force_rows.append((keys[m.equality(i).name], r0))
            r0 += 6 if m.eq_type[i] == mujoco.mjtEq.mjEQ_WELD else 3
        self._followers: dict = {}
        self._wscale = np.tile(np.r_[np.ones(3), np.full(3, SOLE_MOMENT_ARM_M)], 2)

    # -- helpers --------------------------------------------------------------------------
    def trunk_flexion(self) -> float:
        """True trunk flexion (rad): forward pitch of the thorax from vertical, in its heading."""
        z = self.data.xmat[self.thorax].reshape(3, 3)[:, 2]
        x = self.data.xmat[self.pelvis].reshape(3, 3)[:, 0]
        fwd = np.array([x[0], x[1], 0.0])
        n = np.linalg.norm(fwd)
        fwd = fwd / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
        return math.atan2(float(fwd @ z), float(z[2]))

    def _set_weld(self, eq: int, box: str, side: int) -> None:
        """Set a grasp weld's relative pose to the current one (no jump when it switches on)."""
        m, d = self.model, self.data
        a, b = self.hands[side], self.box_body[box]
        pa, pb = d.xpos[a], d.xpos[b]
        qa, qb = d.xquat[a], d.xquat[b]
        qa_inv = np.empty(4)
        mujoco.mju_negQuat(qa_inv, qa)
        rel = np.empty(3)
        mujoco.mju_rotVecQuat(rel, pb - pa, qa_inv)
        relq = np.empty(4)
        mujoco.mju_mulQuat(relq, qa_inv, qb)
        m.eq_data[eq, 0:3] = 0.0
        m.eq_data[eq, 3:6] = rel
        m.eq_data[eq, 6:10] = relq
        m.eq_data[eq, 10] = 1.0

    def _initial_state(self, z_offset: float = 0.0) -> None:
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        q, qd, _ = self.reference.state_at(0.0)
        d.qpos[self.root_qadr : self.root_qadr + 7] = q[:7]
        d.qpos[self.root_qadr + 2] += z_offset
        d.qpos[self.j_qadr] = q[7:]
        if self.spec.protocol == "hold":
            # the box hangs from the hands: its handles' midpoint at the grips' midpoint
            mujoco.mj_kinematics(m, d)
            name = self.placements[0].name
            grips = 0.5 * (d.site_xpos[self.grip[0]] + d.site_xpos[self.grip[1]])
            handles = 0.5 * sum(d.site_xpos[h] for h in self.handles[name])
            a = self.box_qadr[name]
            d.qpos[a : a + 3] += grips - handles
        if self.spec.exo:
            # the exoskeleton's free belt keeps its model-pose offset from the pelvis
            belt = m.joint(EXO_PREFIX + "belt_free").qposadr[0]
            p0, q0 = (
                m.qpos0[self.root_qadr : self.root_qadr + 3],
                m.qpos0[self.root_qadr + 3 : self.root_qadr + 7],
            )
            b0, bq0 = m.qpos0[belt : belt + 3], m.qpos0[belt + 3 : belt + 7]
            q0_inv = np.empty(4)
            mujoco.mju_negQuat(q0_inv, q0)
            rel_p = np.empty(3)
            mujoco.mju_rotVecQuat(rel_p, b0 - p0, q0_inv)
            rel_q = np.empty(4)
            mujoco.mju_mulQuat(rel_q, q0_inv, bq0)
            p1, q1 = (
                d.qpos[self.root_qadr : self.root_qadr + 3],
                d.qpos[self.root_qadr + 3 : self.root_qadr + 7],
            )
            off = np.empty(3)
            mujoco.mju_rotVecQuat(off, rel_p, q1)
            d.qpos[belt : belt + 3] = p1 + off
            bq = np.empty(4)
            mujoco.mju_mulQuat(bq, q1, rel_q)
            d.qpos[belt + 3 : belt + 7] = bq
        mujoco.mj_forward(m, d)

    def _vertical_residual(self, dz: float, extra_n: float) -> float:
        """Vertical root force inverse dynamics needs to hold still the initial pose sunk by dz."""
        m, d = self.model, self.data
        self._initial_state(z_offset=-dz)
        d.qacc[:] = 0.0
        mujoco.mj_inverse(m, d)
        return float(d.qfrc_inverse[self.root_vadr + 2] - extra_n)

    def _calibrate_sink(self) -> tuple[float, float]:
        """Depth (m) at which the floor carries the standing subject, and its growth per kg held.

        Secant search of the sink that zeroes the vertical residual of the inverse dynamics,
        for the subject alone and with the heaviest box's weight added.
        """

        def solve(extra_n: float) -> float:
            x0, x1 = 0.0, 0.002
            f0, f1 = self._vertical_residual(x0, extra_n), self._vertical_residual(x1, extra_n)
            for _ in range(30):
                if abs(f1 - f0) < 1e-12:
                    break
                x2 = x1 - f1 * (x1 - x0) / (f1 - f0)
                x0, f0 = x1, f1
                x1 = float(np.clip(x2, -0.005, 0.03))
                f1 = self._vertical_residual(x1, extra_n)
                if abs(f1) < 1e-3:
                    break
            return x1

        heavy = max(self.box_mass.values()) if self.box_mass else 0.0
        s0 = solve(0.0)
        s1 = solve(-heavy * GRAVITY) if heavy > 0 else s0
        return s0, (s1 - s0) / heavy if heavy > 0 else 0.0

    # -- the loop -------------------------------------------------------------------------
    LOG_COLUMNS = (
        "time_s",
        "trunk_flexion_rad",
        "trunk_flexion_ref_rad",
        "tracking_error_rad",
        *MOMENT_JOINTS,
        "exo_hip_torque_nm",
        "exo_l5s1_moment_nm",
        "exo_hip_moment_l_nm",
        "exo_hip_moment_r_nm",
        "box_in_hands_kg",
        "hand_load_n",
        "lift_phase",
        "residual_force_n",
        "residual_moment_nm",
        "reserve_saturated",
        "payload_class_est",
        "belt_force_n",
        "chest_force_n",
        "cuff_force_l_n",
        "cuff_force_r_n",
    )

    def run(self, *, preroll_s: float = 0.5, progress=None) -> TrialResult:
        """Run the whole trial: :meth:`start`, every physics step, :meth:`finish`."""
        self.start(preroll_s=preroll_s)
        n = self.n_steps
        while self.k < n:
            self.step()
            if progress is not None and self.k % 1000 == 0:
                progress(self.k / n)
        return self.finish()

    def start(self, *, preroll_s: float = 0.5) -> None:
        """Precompute the reference, settle the initial pose; then call :meth:`step`."""
        spec = self.spec
        m, d = self.model, self.data
        dt = spec.physics_dt_s
        ref = self.reference
        self.n_steps = int(round(ref.duration_s / dt))
        self.steps_per_log = int(round(1.0 / (dt * spec.log_hz)))
        self.n_log = self.n_steps // self.steps_per_log
        # the reference at every physics step, precomputed (vectorised spline evaluation)
        tt = np.minimum(np.arange(self.n_steps + 1) * dt, ref.duration_s)
        self._c, self._cd, self._cdd = ref._spline(tt), ref._d1(tt), ref._d2(tt)
        sample = np.clip(np.round(tt * SAMPLE_HZ).astype(int), 0, len(ref.phases) - 1)
        self._phases = ref.phases[sample]
        self._guide_all = np.isin(self._phases, [PHASES["walk"], PHASES["turn"]])
        # the feet sink into the soft floor until it carries the subject: lower the reference
        # pelvis by that depth (with the box's weight when it is held) so the ground, not the
        # residual, carries the weight
        sink0, sink_per_kg = self._calibrate_sink()
        self._c[:, 2] -= sink0 + sink_per_kg * ref.held_kg[sample]
        self.sink_m = (sink0, sink_per_kg)

        self._initial_state(z_offset=-sink0)
        self.drive.bind(m, d, self)
        self._kp = spec.tracking.omega_n**2
        self._kd = 2.0 * spec.tracking.zeta * spec.tracking.omega_n
        self._events = sorted(ref.events, key=lambda e: e.time_s)
        self._ev_i = 0
        self.held: str | None = None
        self.grasp_log: list[dict] = []
        n_log = self.n_log
        self.log = {k: np.zeros(n_log) for k in self.LOG_COLUMNS}
        self._drive_cols: dict[str, np.ndarray] = {}
        self.tau_log = np.zeros((n_log, len(self.joints)))
        self._qpos_log = np.zeros((n_log, m.nq))
        self._qvel_log = np.zeros((n_log, m.nv))
        self._qacc_log = np.zeros((n_log, m.nv))
        self._res_sq = np.zeros(2)
        self._res_peak = np.zeros(2)
        self._res_n = 0
        self._track_sq = 0.0
        self._track_n = 0
        self._a_full = np.zeros(m.nv)
        self._qacc_prev = np.zeros(m.nv)
        self._quat_err = np.zeros(3)
        self._hip_exo = (
            [m.joint(EXO_PREFIX + f"hip_{s}").dofadr[0] for s in ("l", "r")] if spec.exo else []
        )
        # events at time 0 (boxes set out, a box already in the hands) happen before the pre-roll
        mujoco.mj_kinematics(m, d)
        while self._ev_i < len(self._events) and self._events[self._ev_i].time_s <= 1e-12:
            self.held = self._event(self._events[self._ev_i], 0.0, self.held, self.grasp_log)
            self._ev_i += 1
        # pre-roll: hold the initial reference so that contacts and couplings settle
        for _ in range(int(round(preroll_s / dt))):
            mujoco.mj_step1(m, d)
            self.drive.control(0.0)
            self._control(0, False)
            mujoco.mj_step2(m, d)
            self._qacc_prev[:] = d.qacc
        d.time = 0.0
        self._check(0.0)
        self.k = 0
        self._li = 0
        self._wall = 0.0
        self._control_every = int(round(1.0 / (spec.human_control_hz * dt)))
        self._last_out = (np.zeros(6), 0.0)

    def _set_feet_contacts(self, on: bool) -> None:
        """Walking is kinematic: the feet's floor contacts are off while the pelvis is guided."""
        m = self.model
        for g, (ct, ca) in self._feet_geoms.items():
            m.geom_contype[g], m.geom_conaffinity[g] = (ct, ca) if on else (0, 0)
        self._feet_off = not on

    @property
    def time_s(self) -> float:
        return self.k * self.spec.physics_dt_s

    @property
    def done(self) -> bool:
        return self.k >= self.n_steps

    def step(self) -> None:
        """One physics step of the closed loop (events, drive, human, log, divergence checks)."""
        t0 = time.perf_counter()
        m, d = self.model, self.data
        k = self.k
        t = k * self.spec.physics_dt_s
        while self._ev_i < len(self._events) and self._events[self._ev_i].time_s <= t + 1e-12:
            ev = self._events[self._ev_i]
            self._ev_i += 1
            self.held = self._event(ev, t, self.held, self.grasp_log)
        walking = bool(self._guide_all[k])
        if walking != self._feet_off:
            self._set_feet_contacts(not walking)
        mujoco.mj_step1(m, d)
        log_now = k % self.steps_per_log == 0 and self._li < self.n_log
        self.drive.control(t)
        self.just_released = False
        if k % self._control_every == 0:
            self._last_out = self._control(k, True)
        out = (self._last_out[0], self._tracking_error(k)) if log_now else None
        if log_now:
            self._accumulate(out)
        li = self._li
        if log_now:
            self._qpos_log[li] = d.qpos
            self._qvel_log[li] = d.qvel
        mujoco.mj_step2(m, d)
        self._qacc_prev[:] = d.qacc
        if log_now:
            # after step2 the forces and constraint rows are those of the state at time t
            self._qacc_log[li] = d.qacc
            self._log_tick(
                self.log,
                self._drive_cols,
                li,
                t,
                self._c[k],
                out,
                self.held,
                self._phases[k],
                self._hip_exo,
            )
            self._li += 1
        if k % 50 == 0 or d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number:
            self._check(t)
        self.k += 1
        self._wall += time.perf_counter() - t0

    def _control(self, k: int, log_now: bool):
        """Computed torque for the human at step ``k``; returns (residual, error) when logging."""
        m, d = self.model, self.data
        vh, jv = self.human_v, self.j_vadr
        r_q, r_v = self.root_qadr, self.root_vadr
        q_ref, v_ref, acc_ref = coords_to_state(self._c[k], self._cd[k], self._cdd[k])
        # errors in generalised velocity coordinates
        e = np.empty(6 + len(jv))
        e[:3] = q_ref[:3] - d.qpos[r_q : r_q + 3]
        mujoco.mju_subQuat(self._quat_err, q_ref[3:7], d.qpos[r_q + 3 : r_q + 7])
        e[3:6] = self._quat_err
        e[6:] = q_ref[7:] - d.qpos[self.j_qadr]
        ed = v_ref - d.qvel[vh]
        a_full = self._a_full
        a_full[:] = self._qacc_prev
        a_full[vh] = acc_ref + self._kp * e + self._kd * ed
        self._follower_dynamics(a_full, self.held)
        # inverse dynamics at the current state for the desired accelerations: the contact,
        # grasp and coupling forces are those consistent with them (soft-constraint inverse)
        d.qacc[:] = a_full
        mujoco.mj_inverse(m, d)
        tau = d.qfrc_inverse.copy()
        if not self._guide_all[k]:
            # feet planted: the ground, not the residual, supplies the wrench the pelvis
            # needs; the legs transmit it (least-norm split over both soles)
            self._ground_wrench(tau)
        tj = tau[jv]
        np.clip(tj, -self.reserve_lim, self.reserve_lim, out=tj)
        d.ctrl[self.reserve] = tj
        res = tau[r_v : r_v + 6].copy()
        d.qfrc_applied[r_v : r_v + 6] = res
        if not log_now:
            return None
        return res, float(np.sqrt(np.mean(e[6:] ** 2)))

    def _tracking_error(self, k: int) -> float:
        """RMS joint-angle error against the reference at step ``k`` (rad)."""
        q_ref = self._c[k][5:]
        e = q_ref - self.data.qpos[self.j_qadr]
        return float(np.sqrt(np.mean(e * e)))

    def _accumulate(self, out) -> None:
        res, err = out
        f = float(np.linalg.norm(res[:3]))
        mo = float(np.linalg.norm(res[3:]))
        self._res_sq += (f * f, mo * mo)
        self._res_peak[:] = np.maximum(self._res_peak, (f, mo))
        self._res_n += 1
        self._track_sq += err * err
        self._track_n += 1

    def finish(self) -> TrialResult:
        """Collect the logs of a finished (or stopped) run."""
        spec = self.spec
        self._check(self.time_s)
        n = self._li
        log = {k: v[:n] for k, v in self.log.items()}
        log.update({k: v[:n] for k, v in self._drive_cols.items()})
        weight = spec.subject.mass_kg * GRAVITY
        rms = np.sqrt(self._res_sq / max(self._res_n, 1))
        residual = {
            "force_rms_n": float(rms[0]),
            "moment_rms_nm": float(rms[1]),
            "force_peak_n": float(self._res_peak[0]),
            "moment_peak_nm": float(self._res_peak[1]),
            "force_rms_fraction_of_weight": float(rms[0] / weight),
        }
        for phase_name in ("stand", "walk", "turn", "lower", "bottom", "lift"):
            mask = log["lift_phase"] == PHASES[phase_name]
            if mask.any():
                residual[f"force_rms_{phase_name}_n"] = float(
                    np.sqrt(np.mean(log["residual_force_n"][mask] ** 2))
                )
        return TrialResult(
            spec=spec,
            log=log,
            reference=self.reference,
            boxes=self.box_info,
            grasp_log=self.grasp_log,
            residual=residual,
            tracking_rmse_rad=float(math.sqrt(self._track_sq / max(self._track_n, 1))),
            wall_s=self._wall,
            steps=self.k,
            drive=self.drive,
            qpos=self._qpos_log[:n],
            qvel=self._qvel_log[:n],
            qacc=self._qacc_log[:n],
            model=self.model,
            joint_torques={j: self.tau_log[:n, i].copy() for i, j in enumerate(self.joints)},
            sink_m=self.sink_m,
        )

    def _ground_wrench(self, tau: np.ndarray) -> None:
        """Move the root residual onto the planted feet as a ground reaction (in place).

        With both soles on the floor, the wrench the pelvis would need (``tau``'s root rows) is
        supplied by the ground at the soles: find sole wrenches ``W`` with ``J_root^T W = r``
        (least norm) and take ``J_joints^T W`` off the joint torques, so the legs carry it to
        the floor. What remains on the root is the residual that is reported (numerically ~0
        here; a wrench the feet cannot give shows as tipping or slipping, not as a residual).
        """
        m, d = self.model, self.data
        jac = self._jfeet
        for k, site in enumerate(self.soles):
            mujoco.mj_jacSite(m, d, jac[6 * k : 6 * k + 3], jac[6 * k + 3 : 6 * k + 6], site)
        rv = slice(self.root_vadr, self.root_vadr + 6)
        # weighted least norm: a sole moment costs as much as the force that gives it at
        # SOLE_MOMENT_ARM_M, so roll and pitch balance come mostly from shifting load between
        # the feet and along them (forces), not from moments a foot cannot hold
        a = jac[:, rv].T * self._wscale  # 6 x 12, full row rank
        w = a.T @ np.linalg.solve(a @ a.T, tau[rv]) * self._wscale  # least-norm solution
        tau[self.human_v] -= jac[:, self.human_v].T @ w

    def _constrained(self, held: str | None) -> tuple[np.ndarray, np.ndarray]:
        """The non-human dofs moved through constraints (the exoskeleton's followers and the
        held box), and those constraints' rows: MuJoCo puts the active equality constraints
        first in the constraint rows, in order, and only couplings and one box's grasp welds
        are ever active, so the rows are the first ones (checked)."""
        d = self.data
        other = self.exo_follow
        n_rows = self._coupling_rows
        if held is not None:
            v = self.box_vadr[held]
            other = np.concatenate([other, np.arange(v, v + 6)])
            n_rows += 12
        rows = self._row_range[:n_rows]
        if n_rows and not (
            np.all(d.efc_type[:n_rows] == mujoco.mjtConstraint.mjCNSTR_EQUALITY)
            and (n_rows == d.nefc or d.efc_type[n_rows] != mujoco.mjtConstraint.mjCNSTR_EQUALITY)
        ):
            raise DivergenceError(f"t={d.time:.3f} s: unexpected equality constraint rows")
        return other, rows

    def _follower_dynamics(self, a_full: np.ndarray, held: str | None) -> None:
        """Accelerations of the exoskeleton and the held box, by their forward dynamics.

        The human's accelerations are prescribed; the followers (every exoskeleton dof, the
        held box) move under their own inertia, gravity, passive and actuator forces and the
        soft coupling/grasp constraints to the human. With ``M`` block-diagonal over the
        kinematic trees, their constraint forces solve
        ``(J_o M_oo^-1 J_o^T + R) f = aref - J_h a_h - J_o M_oo^-1 tau_o`` and then
        ``a_o = M_oo^-1 (tau_o + J_o^T f)``: exactly MuJoCo's soft-constraint forward model
        for these rows, so the inverse dynamics that follows finds the same forces and loads
        the human with them (contacts and limits of the followers are left to the physics).
        """
        m, d = self.model, self.data
        other, rows, mask = self._constrained_all(held)
        if other.size == 0:
            return
        tau_o = np.zeros(m.nv)
        tau_o[other] = d.qfrc_passive[other] - d.qfrc_bias[other]
        for a, dof, gear in self.exo_act:
            tau_o[dof] += gear * d.ctrl[a]
        minv_tau = np.zeros(m.nv)
        mujoco.mj_solveM(m, d, minv_tau.reshape(1, -1), tau_o.reshape(1, -1))
        minv_tau[~mask] = 0.0
        if rows.size == 0:
            a_full[other] = minv_tau[other]
            return
        jac = d.efc_J[: d.nefc * m.nv].reshape(d.nefc, m.nv)[rows]
        jo = jac * mask
        minv_jt = np.zeros_like(jo)
        mujoco.mj_solveM(m, d, minv_jt, jo)
        minv_jt[:, ~mask] = 0.0
        a_mat = jo @ minv_jt.T + np.diag(d.efc_R[rows])
        b = d.efc_aref[rows] - jac[:, self.human_v] @ a_full[self.human_v] - jo @ minv_tau
        f = np.linalg.solve(a_mat, b)
        a_full[other] = (minv_tau + minv_jt.T @ f)[other]

    def _constrained_all(self, held: str | None) -> tuple[np.ndarray, np.ndarray]:
        cached = self._followers.get(held)
        if cached is None:
            other, _ = self._constrained(held)
            if self.exo_v.size:
                other = np.union1d(other, self.exo_v)
            mask = np.zeros(self.model.nv, dtype=bool)
            mask[other] = True
            cached = self._followers[held] = (other, mask)
        other, mask = cached
        _, rows = self._constrained(held)
        return other, rows, mask

    def _event(self, ev, t: float, held, grasp_log: list[dict]):
        m, d = self.model, self.data
        if isinstance(ev, PlaceEvent):
            if held == ev.box:
                raise DivergenceError(f"t={t:.3f} s: box {ev.box} set out while held")
            a, v = self.box_qadr[ev.box], self.box_vadr[ev.box]
            h = m.body_pos[self.box_body[ev.box]][2]
            d.qpos[a : a + 3] = [ev.xy[0], ev.xy[1], d.qpos[a + 2] if h == 0 else h]
            d.qpos[a + 3 : a + 7] = _rot_quat(ev.yaw)
            d.qvel[v : v + 6] = 0.0
            return held
        if ev.kind == "grasp":
            mujoco.mj_kinematics(m, d)
            grips = [d.site_xpos[g] for g in self.grip]
            handles = [d.site_xpos[h] for h in self.handles[ev.box]]
            mid_g = 0.5 * (grips[0] + grips[1])
            mid_h = 0.5 * (handles[0] + handles[1])
            miss = float(np.linalg.norm(mid_g - mid_h))
            grasp_log.append(
                {
                    "time_s": round(t, 4),
                    "event": "grasp",
                    "box": ev.box,
                    "hands_to_handles_m": round(miss, 4),
                }
            )
            if miss > 0.15:
                raise DivergenceError(
                    f"t={t:.3f} s: the hands are {miss:.2f} m from box {ev.box}'s handles at the "
                    "grasp; the subject lost the motion"
                )
            for s in (0, 1):
                eq = self.grasp_eq[(ev.box, "lr"[s])]
                self._set_weld(eq, ev.box, s)
                d.eq_active[eq] = 1
            return ev.box
        if ev.kind == "release":
            self.just_released = True
            for s in "lr":
                d.eq_active[self.grasp_eq[(ev.box, s)]] = 0
            grasp_log.append({"time_s": round(t, 4), "event": "release", "box": ev.box})
            return None
        return held

    def _log_tick(self, log, drive_cols, i, t, c_ref, out, held, phase, hip_exo) -> None:
        d = self.data
        res, err = out
        log["time_s"][i] = t
        log["trunk_flexion_rad"][i] = self.trunk_flexion()
        log["trunk_flexion_ref_rad"][i] = c_ref[4] + c_ref[5]  # root pitch + L5/S1 flexion
        log["tracking_error_rad"][i] = err
        # human net moments, extension positive: minus the actuator torque on the flexion dof
        for k, v in self.moment_v.items():
            log[k][i] = -d.qfrc_actuator[v]
        # the exoskeleton's torque on the human's joints: J^T f of the coupling constraints
        if self.coupling_eq:
            ex = self._coupling_qfrc()
            log["exo_l5s1_moment_nm"][i] = -ex[self.moment_v["l5s1_moment_nm"]]
            log["exo_hip_moment_l_nm"][i] = -ex[self.moment_v["hip_moment_l_nm"]]
            log["exo_hip_moment_r_nm"][i] = -ex[self.moment_v["hip_moment_r_nm"]]
            # extension torque the device applies at its hip joints (both together)
            log["exo_hip_torque_nm"][i] = float(
                sum(d.qfrc_actuator[v] + d.qfrc_passive[v] for v in hip_exo)
            )
        if self.coupling_eq:
            # strap forces: the translational rows of each coupling (world x, y, z components)
            f = d.efc_force
            for key, r0 in self._coupling_force_rows:
                log[key][i] = float(np.linalg.norm(f[r0 : r0 + 3]))
        log["box_in_hands_kg"][i] = self.box_mass[held] if held else 0.0
        log["hand_load_n"][i] = self._hand_load(held)
        log["lift_phase"][i] = phase
        log["residual_force_n"][i] = float(np.linalg.norm(res[:3]))
        log["residual_moment_nm"][i] = float(np.linalg.norm(res[3:]))
        log["reserve_saturated"][i] = float(
            np.any(np.abs(d.ctrl[self.reserve]) >= self.reserve_lim - 1e-9)
        )
        log["payload_class_est"][i] = self.drive.payload_class_est()
        self.tau_log[i] = d.qfrc_actuator[self.j_vadr]
        for k, v in self.drive.log().items():
            if k not in drive_cols:
                drive_cols[k] = np.full(len(log["time_s"]), np.nan)
            drive_cols[k][i] = v

    def _rows_qfrc(self, start: int, stop: int) -> np.ndarray:
        """Generalised force of constraint rows ``start:stop`` (J^T f): the couplings' rows
        come first, a held box's two grasp welds next (see :meth:`_constrained`)."""
        m, d = self.model, self.data
        jac = d.efc_J[: d.nefc * m.nv].reshape(d.nefc, m.nv)  # dense (set in _build)
        return jac[start:stop].T @ d.efc_force[start:stop]

    def _coupling_qfrc(self) -> np.ndarray:
        return self._rows_qfrc(0, self._coupling_rows)

    def _hand_load(self, held) -> float:
        """Vertical force the hands exert on the held box (N)."""
        if held is None:
            return 0.0
        c = self._coupling_rows
        f = self._rows_qfrc(c, c + 12)
        return float(f[self.box_vadr[held] + 2])

    def _check(self, t: float) -> None:
        d = self.data
        for w, what in self._bad_warnings:
            if d.warning[w].number > 0:
                raise DivergenceError(
                    f"t={t:.3f} s: MuJoCo found a {what} (the simulation blew up and was reset)"
                )
        if not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            raise DivergenceError(f"t={t:.3f} s: the state became non-finite (NaN or inf)")
        vmax = float(np.max(np.abs(d.qvel[self.human_v])))
        if vmax > 60.0:
            raise DivergenceError(
                f"t={t:.3f} s: energy blow-up, a human joint or the pelvis moves at {vmax:.0f} "
                "(rad or m)/s"
            )
        zmin = float(np.min(d.xpos[self.human_bodies, 2]))
        if zmin < -0.05:
            raise DivergenceError(
                f"t={t:.3f} s: the subject fell through the floor (z={zmin:.2f} m)"
            )
        if d.xpos[self.head, 2] < 0.35 * self.spec.subject.height_m:
            raise DivergenceError(
                f"t={t:.3f} s: the subject fell (head at {d.xpos[self.head, 2]:.2f} m)"
            )
        err = np.max(np.abs(self.reference_error()))
        if err > 0.6:
            raise DivergenceError(f"t={t:.3f} s: tracking lost (joint error {err:.2f} rad)")

    def reference_error(self) -> np.ndarray:
        t = self.data.time
        q, _, _ = self.reference.state_at(t)
        return q[7:] - self.data.qpos[self.j_qadr]
