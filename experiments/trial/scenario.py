"""The scene of a trial: what a :class:`TrialSpec` builds before anything moves.

:class:`Scenario` holds the reference motion, the box placements, the compiled MuJoCo model
(human, exoskeleton, boxes, the grasp welds) with its ``MjData``, and every address the loop
needs (joints, dofs, bodies, sites, constraint rows). It also sets the initial state and finds
the depth the feet sink into the soft floor. It does not step the physics.
"""

from __future__ import annotations

import copy
import math
from collections import OrderedDict

import mujoco
import numpy as np

from exolift.experiments.biomechanics.muscles import register_muscle_model
from exolift.experiments.trial.spec import PAYLOADS_KG, TrialSpec
from exolift.sim.boxes import BoxPlacement, load_catalogue
from exolift.sim.human import joint_names
from exolift.sim.motion import (
    baseline_reference,
    hold_reference,
    validation_reference,
)
from exolift.sim.scene import EXO_PREFIX, HUMAN_PREFIX, SceneConfig, build_spec
from exolift.vocabulary import payload_class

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

#: Log column of each coupling's strap force.
COUPLING_FORCE_KEYS = {
    "coupling_belt": "belt_force_n",
    "coupling_chest": "chest_force_n",
    "coupling_cuff_l": "cuff_force_l_n",
    "coupling_cuff_r": "cuff_force_r_n",
}


def rot_quat(yaw: float) -> list[float]:
    """Quaternion of a rotation by ``yaw`` about the vertical."""
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def build_reference(spec: TrialSpec, rng: np.random.Generator):
    """The reference motion and the box placements of ``spec`` (``rng``: the trial's, for the
    validation protocol's box order). Returns ``(reference, placements, hold_hands)``."""
    catalogue = load_catalogue()
    types, _ = catalogue.split(held_out=False)
    motion_rng = np.random.default_rng([spec.motion_seed, 1])
    hold_hands = None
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
        hold_hands = info["hands"]
        placements = (BoxPlacement("b0", type_id, layout, (info["hands"][0], 0.0), -math.pi / 2),)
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
            perm = rng.permutation(3)
            order = rng.permutation(3)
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
    if getattr(spec, "motion_file", None):
        # a recorded motion (OpenSim .mot) replaces the scripted one; the protocol's boxes,
        # grasps and phases stay (sim/recorded.py)
        from exolift.sim.recorded import reference_from_mot

        ref = reference_from_mot(spec.motion_file, base=ref)
    return ref, placements, hold_hands


#: Per-process caches of what a trial's set-up builds identically for every condition of a
#: subject (issue 15): a campaign worker runs a subject's conditions in turn. Both builds are
#: deterministic functions of the inputs in their keys, and a hit hands out a copy of the
#: stored first result (and leaves the trial's generator where the build left it), so a
#: cached set-up is bitwise a fresh one. ``CACHE_SIZE`` entries each, least recently used out.
CACHE_SIZE = 4
_REFERENCES: OrderedDict = OrderedDict()
_MODELS: OrderedDict = OrderedDict()
#: Off: every trial builds afresh (for comparisons).
caching = True


def clear_caches() -> None:
    """Forget the cached references and compiled models."""
    _REFERENCES.clear()
    _MODELS.clear()


def _lookup(cache: OrderedDict, key, build):
    if not caching:
        return build()
    hit = cache.get(key)
    if hit is None:
        hit = cache[key] = build()
        while len(cache) > CACHE_SIZE:
            cache.popitem(last=False)
    cache.move_to_end(key)
    return hit


def cached_reference(spec: TrialSpec, rng: np.random.Generator):
    """:func:`build_reference`, from the cache when a trial of the same subject, protocol,
    payload, box, motion and generator state built it before (a recorded motion file is
    always read afresh)."""
    if getattr(spec, "motion_file", None):
        return build_reference(spec, rng)
    key = (
        build_reference,  # (a substituted builder is keyed apart)
        repr(spec.subject),
        spec.protocol,
        spec.box_type,
        float(spec.payload_kg),
        float(spec.hold_depth),
        repr(spec.motion),
        spec.motion_seed,
        bool(spec.held_out_boxes),
        repr(rng.bit_generator.state),
    )

    def build():
        out = build_reference(spec, rng)
        return copy.deepcopy(out), rng.bit_generator.state

    out, state_after = _lookup(_REFERENCES, key, build)
    rng.bit_generator.state = state_after
    return copy.deepcopy(out)


def cached_model(spec: TrialSpec, placements, *, muscles: bool = False) -> mujoco.MjModel:
    """A copy of :func:`compile_scene`'s model, compiled once per subject, exoskeleton or
    not, boxes, time step and muscles (and compiler: a substituted ``compile_scene`` is
    keyed apart)."""
    compile_fn = compile_scene
    key = (
        compile_fn,
        repr(spec.subject),
        bool(spec.exo),
        repr(tuple(placements)),
        float(spec.physics_dt_s),
        bool(muscles),
    )

    def build():  # called as before, so a substituted compiler's own defaults hold
        if muscles:
            return compile_fn(spec, placements, muscles=True)
        return compile_fn(spec, placements)

    return copy.copy(_lookup(_MODELS, key, build))


def box_info(placements) -> list[dict]:
    """The boxes of a trial as ``summary.json`` lists them."""
    catalogue = load_catalogue()
    return [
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


def compile_scene(spec: TrialSpec, placements, *, muscles: bool = False) -> mujoco.MjModel:
    """The trial's model: the scene with a grasp weld per hand and box (off), hand contact
    spheres that touch only the floor, and the muscles out of the physics.

    ``muscles=False`` (the physics model): without the muscle actuators and their tendons
    (they never act in the trial); ``True``: the same model with them, in a disabled
    actuator group, for static optimisation on the logged postures (same bodies, joints,
    geoms and sites; :attr:`Scenario.muscle_model`).
    """
    scene = SceneConfig(exo=spec.exo, boxes=placements)
    mspec = build_spec(spec.subject, scene, muscles=muscles)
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
    model = mspec.compile()
    model.opt.disableactuator = 1 << 1
    model.opt.jacobian = mujoco.mjtJacobian.mjJAC_DENSE
    model.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_INVDISCRETE
    return model


class _MuscleModel:
    """Compiles, once, the muscled twin of a trial's physics model (holds no reference to it)."""

    def __init__(self, spec: TrialSpec, placements) -> None:
        self.spec, self.placements = spec, placements
        self.model: mujoco.MjModel | None = None

    def __call__(self) -> mujoco.MjModel:
        if self.model is None:
            self.model = cached_model(self.spec, self.placements, muscles=True)
        return self.model


class Scenario:
    """The built scene of a :class:`TrialSpec` and its addresses.

    Attributes (besides the addresses): ``spec``, ``reference``, ``placements``, ``box_info``,
    ``model``, ``data``.
    """

    def __init__(self, spec: TrialSpec, rng: np.random.Generator) -> None:
        self.spec = spec
        self.reference, self.placements, self.hold_hands = cached_reference(spec, rng)
        self.box_info = box_info(self.placements)
        self.model = cached_model(spec, self.placements)
        self.data = mujoco.MjData(self.model)
        self._muscles = _MuscleModel(spec, self.placements)
        register_muscle_model(self.model, self._muscles)
        self._index()

    @property
    def muscle_model(self) -> mujoco.MjModel:
        """The scene's model with the muscles (compiled on first use): what static
        optimisation evaluates the logged postures in (the same qpos and qvel layout)."""
        return self._muscles()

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
        self.feet_geoms = {
            g: (int(m.geom_contype[g]), int(m.geom_conaffinity[g]))
            for g in range(m.ngeom)
            if m.geom_bodyid[g] in feet and (m.geom_contype[g] or m.geom_conaffinity[g])
        }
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
        self.hip_exo = (
            [m.joint(EXO_PREFIX + f"hip_{s}").dofadr[0] for s in ("l", "r")]
            if self.spec.exo
            else []
        )
        # rows of the couplings (weld 6, connect 3): MuJoCo puts the active equality rows
        # first, in order, so the couplings' rows come first and a held box's welds next
        self.coupling_rows = sum(
            6 if m.eq_type[i] == mujoco.mjtEq.mjEQ_WELD else 3 for i in self.coupling_eq
        )
        self.coupling_force_rows = []
        r0 = 0
        for i in self.coupling_eq:
            self.coupling_force_rows.append((COUPLING_FORCE_KEYS[m.equality(i).name], r0))
            r0 += 6 if m.eq_type[i] == mujoco.mjtEq.mjEQ_WELD else 3

    # -- measurements -----------------------------------------------------------------------
    def trunk_flexion(self) -> float:
        """True trunk flexion (rad): forward pitch of the thorax from vertical, in its heading."""
        z = self.data.xmat[self.thorax].reshape(3, 3)[:, 2]
        x = self.data.xmat[self.pelvis].reshape(3, 3)[:, 0]
        fwd = np.array([x[0], x[1], 0.0])
        n = math.sqrt(fwd.dot(fwd))  # np.linalg.norm(fwd), bitwise, without its wrapper
        fwd = fwd / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
        return math.atan2(float(fwd @ z), float(z[2]))

    def reference_error(self) -> np.ndarray:
        """Joint-angle error against the reference at the data's time (rad)."""
        ref = self.reference
        # state_at(t)'s joint coordinates are coords_at(t)'s: only the spline itself is needed
        c = ref._spline(min(max(self.data.time, 0.0), ref.duration_s))
        return c[5:] - self.data.qpos[self.j_qadr]

    def efc_jacobian(self) -> np.ndarray:
        """The constraint Jacobian (nefc x nv, dense: see compile_scene), a view of the data."""
        m, d = self.model, self.data
        return d.efc_J[: d.nefc * m.nv].reshape(d.nefc, m.nv)

    def rows_qfrc(self, start: int, stop: int, jac: np.ndarray | None = None) -> np.ndarray:
        """Generalised force of constraint rows ``start:stop`` (J^T f): the couplings' rows
        come first, a held box's two grasp welds next (see :class:`HumanDrive`). ``jac``: the
        :meth:`efc_jacobian` of the current rows, when the caller has it."""
        if jac is None:
            jac = self.efc_jacobian()
        return jac[start:stop].T @ self.data.efc_force[start:stop]

    def coupling_qfrc(self) -> np.ndarray:
        """The exoskeleton's generalised force on everything, through its couplings."""
        return self.rows_qfrc(0, self.coupling_rows)

    def hand_load(self, held) -> float:
        """Vertical force the hands exert on the held box (N)."""
        if held is None:
            return 0.0
        c = self.coupling_rows
        f = self.rows_qfrc(c, c + 12)
        return float(f[self.box_vadr[held] + 2])

    # -- state ------------------------------------------------------------------------------
    def set_weld(self, eq: int, box: str, side: int) -> None:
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

    def initial_state(self, z_offset: float = 0.0) -> None:
        """Reset the data to the reference's first pose, the pelvis raised by ``z_offset``."""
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

    def vertical_residual(self, dz: float, extra_n: float) -> float:
        """Vertical root force inverse dynamics needs to hold still the initial pose sunk by dz."""
        m, d = self.model, self.data
        self.initial_state(z_offset=-dz)
        d.qacc[:] = 0.0
        mujoco.mj_inverse(m, d)
        return float(d.qfrc_inverse[self.root_vadr + 2] - extra_n)

    def calibrate_sink(self) -> tuple[float, float]:
        """Depth (m) at which the floor carries the standing subject, and its growth per kg held.

        Secant search of the sink that zeroes the vertical residual of the inverse dynamics,
        for the subject alone and with the heaviest box's weight added. Leaves the data in a
        calibration pose (call :meth:`initial_state` next).
        """

        def solve(extra_n: float) -> float:
            x0, x1 = 0.0, 0.002
            f0, f1 = self.vertical_residual(x0, extra_n), self.vertical_residual(x1, extra_n)
            for _ in range(30):
                if abs(f1 - f0) < 1e-12:
                    break
                x2 = x1 - f1 * (x1 - x0) / (f1 - f0)
                x0, f0 = x1, f1
                x1 = float(np.clip(x2, -0.005, 0.03))
                f1 = self.vertical_residual(x1, extra_n)
                if abs(f1) < 1e-3:
                    break
            return x1

        heavy = max(self.box_mass.values()) if self.box_mass else 0.0
        s0 = solve(0.0)
        s1 = solve(-heavy * GRAVITY) if heavy > 0 else s0
        return s0, (s1 - s0) / heavy if heavy > 0 else 0.0
