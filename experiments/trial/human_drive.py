"""The human's drive: computed torque, the ground reaction split over the feet, the followers.

At every human control tick the joint torques are ``[M(q) a_des + c(q, qd) - f_passive -
f_constraint]`` on the human's joints, where ``a_des = qdd_ref + Kp (q_ref - q) + Kd (qd_ref -
qd)`` and ``f_constraint`` are the contact, grasp and exoskeleton-coupling forces consistent
with ``a_des`` and the followers' own dynamics (the exoskeleton's dofs and the held box, see
:meth:`HumanDrive.follower_dynamics`). The torques go through the human's strength-limited
joint actuators (``human/reserve_<joint>``).

The passive lumbar tissue (:mod:`exolift.sim.lumbar`) acts in the physics as a generalised
force on the L5/S1 flexion dof (``qfrc_applied``), set from the current lumbar angle
(:meth:`HumanDrive.apply_passive`, at every control tick before the inverse dynamics): the
lumbar reserve supplies only the net moment minus the passive one (the active part, which
static optimisation then distributes over the muscles).

The free root (pelvis) has no actuator; the inverse-dynamics force it would need is the
*residual*: applied in full while walking and turning, and only what the planted feet cannot
take over (:meth:`HumanDrive.sole_jacobians`) while standing and lifting.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from exolift.errors import DivergenceError
from exolift.experiments.trial import kernels
from exolift.experiments.trial.scenario import SOLE_MOMENT_ARM_M, Scenario
from exolift.experiments.trial.spec import TrialSpec
from exolift.sim import lumbar
from exolift.sim.motion import PHASES, SAMPLE_HZ

#: Plain ints: comparing an int array against a pybind enum costs ~25 us a call.
_EQUALITY = int(mujoco.mjtConstraint.mjCNSTR_EQUALITY)
#: mj_step1 has already run the position and velocity stages (and their sensors) of the
#: state the human's inverse dynamics is evaluated at: only the acceleration stage is redone.
_SKIP_STAGE = int(mujoco.mjtStage.mjSTAGE_VEL)


def _index(idx) -> slice | np.ndarray:
    """A slice for a run of consecutive indices (a view, no gather), else the index array."""
    idx = np.asarray(idx, dtype=int)
    if idx.size and np.array_equal(idx, np.arange(idx[0], idx[0] + idx.size)):
        return slice(int(idx[0]), int(idx[0]) + idx.size)
    return idx


def reference_states(c: np.ndarray, cd: np.ndarray, cdd: np.ndarray):
    """:func:`exolift.sim.motion.coords_to_state` of every row of ``c``, ``cd``, ``cdd`` at
    once: human qpos (n, 7 + nj), qvel (n, 6 + nj) and qacc (n, 6 + nj), bitwise the per-row
    ones (the same libm ``cos``/``sin`` and ``mju_mulQuat`` per row, the same products in the
    same order)."""
    n = c.shape[0]
    nj = c.shape[1] - 5
    yaw, pitch = c[:, 3], c[:, 4]
    dyaw, dpitch = cd[:, 3], cd[:, 4]
    ddyaw, ddpitch = cdd[:, 3], cdd[:, 4]
    half_y, half_p = (yaw / 2).tolist(), (pitch / 2).tolist()
    qz = np.zeros((n, 4))
    qy = np.zeros((n, 4))
    qz[:, 0] = [math.cos(a) for a in half_y]
    qz[:, 3] = [math.sin(a) for a in half_y]
    qy[:, 0] = [math.cos(a) for a in half_p]
    qy[:, 2] = [math.sin(a) for a in half_p]
    pl = pitch.tolist()
    sp = np.array([math.sin(a) for a in pl])
    cp = np.array([math.cos(a) for a in pl])
    q = np.empty((n, 7 + nj))
    v = np.empty((n, 6 + nj))
    a = np.empty((n, 6 + nj))
    q[:, :3] = c[:, :3]
    q[:, 7:] = c[:, 5:]
    mul = mujoco.mju_mulQuat
    for i in range(n):
        mul(q[i, 3:7], qz[i], qy[i])
    v[:, :3] = cd[:, :3]
    v[:, 3] = -dyaw * sp
    v[:, 4] = dpitch
    v[:, 5] = dyaw * cp
    v[:, 6:] = cd[:, 5:]
    a[:, :3] = cdd[:, :3]
    a[:, 3] = -ddyaw * sp - dyaw * dpitch * cp
    a[:, 4] = ddpitch
    a[:, 5] = ddyaw * cp - dyaw * dpitch * sp
    a[:, 6:] = cdd[:, 5:]
    return q, v, a


class _FollowerPlan:
    """Indices, masks and buffers of the followers' dynamics for one held box."""

    def __init__(self, scene: Scenario, other: np.ndarray, n_rows: int) -> None:
        nv = scene.model.nv
        self.other = other
        self.o = _index(other)  # a slice where the followers' dofs are consecutive
        self.o_idx = np.ascontiguousarray(other, dtype=np.int64)  # for the kernels
        self.n_rows = n_rows
        # the followers' columns as 1.0/0.0 (the constraint rows restricted to them)
        self.mask_f = np.zeros(nv)
        self.mask_f[other] = 1.0
        # the exoskeleton's joint actuators (one dof each)
        act = list(scene.exo_act)
        self.act = np.array([a for a, _, _ in act], dtype=np.int64)
        self.act_dof = np.array([dof for _, dof, _ in act], dtype=np.int64)
        self.act_gear = np.array([gear for _, _, gear in act], dtype=float)
        if len(set(self.act_dof.tolist())) != len(act):
            raise ValueError("two exoskeleton actuators on one dof: their forces would add")
        # row 0: tau_o; rows 1..: the constraint rows' Jacobian restricted to the followers
        self.rhs = np.zeros((1 + n_rows, nv))
        self.sol = np.zeros((1 + n_rows, nv))
        # the constraint system and its right-hand side (then the forces)
        self.a_mat = np.zeros((n_rows, n_rows))
        self.b = np.zeros(n_rows)


class HumanDrive:
    """Computed-torque tracking of the reference by the human of a :class:`Scenario`.

    :meth:`prepare` precomputes the reference at every physics step (coordinates, and the
    MuJoCo qpos/qvel/qacc they give, and lowers the pelvis by the floor sink); :meth:`control`
    then sets the human's actuator controls and the root's residual for one step, on
    preallocated buffers (no per-tick allocation), its arithmetic in compiled
    :mod:`.kernels`.
    """

    def __init__(self, scene: Scenario, spec: TrialSpec) -> None:
        self.scene = scene
        self.spec = spec
        m, d = scene.model, scene.data
        # the passive lumbar tissue: a generalised force on the lumbar dof, in the physics
        self.lumbar = lumbar.PassiveLumbar(m, spec.subject, joint="human/l5s1_flexion")
        self._l5_j = scene.joints.index("l5s1_flexion")
        self.feet_off = False
        self._jfeet = np.zeros((12, m.nv))
        self._row_range = np.arange(scene.coupling_rows + 12)
        self._followers: dict = {}
        self._wscale = np.tile(np.r_[np.ones(3), np.full(3, SOLE_MOMENT_ARM_M)], 2)
        self._e = np.empty(6 + len(scene.j_vadr))
        self._rquat = slice(scene.root_qadr + 3, scene.root_qadr + 7)
        self._nv = int(m.nv)
        # the addresses: int64 arrays for the kernels (and the joints' qpos as a view)
        self._jq = _index(scene.j_qadr)
        self._hv_i = np.ascontiguousarray(scene.human_v, dtype=np.int64)
        self._jv_i = np.ascontiguousarray(scene.j_vadr, dtype=np.int64)
        self._jq_i = np.ascontiguousarray(scene.j_qadr, dtype=np.int64)
        self._res_idx = np.ascontiguousarray(scene.reserve, dtype=np.int64)
        self._lim = np.ascontiguousarray(scene.reserve_lim, dtype=float)
        self._root_q = int(scene.root_qadr)
        self._root_v = int(scene.root_vadr)
        # MjData's arrays of fixed size, looked up once (each attribute read builds a view)
        self._qpos, self._qvel, self._qacc = d.qpos, d.qvel, d.qacc
        self._ctrl, self._qfrc_applied = d.ctrl, d.qfrc_applied
        self._qfrc_inverse, self._qfrc_passive = d.qfrc_inverse, d.qfrc_passive
        self._qfrc_bias = d.qfrc_bias
        # work buffers of the control
        self._tau = np.zeros(m.nv)
        self._ej = np.zeros(len(scene.j_vadr))
        #: the root's residual of the latest :meth:`control` (what it applied; overwritten)
        self.residual = np.zeros(6)
        #: the desired accelerations of every dof (the human's, the followers', the rest's
        #: previous ones), allocated once
        self.a_full = np.zeros(m.nv)
        self._e_quat = self._e[3:6]
        self._qpos_quat = self._qpos[self._rquat]
        # the ground wrench's: the weighted soles' root Jacobian (12 x 6), its Gram matrix,
        # the root wrench (then the multipliers), the sole wrenches
        self._ga_t = np.zeros((12, 6))
        self._gaat = np.zeros((6, 6))
        self._gyv = np.zeros(6)
        self._gw = np.zeros(12)

    # -- per run ----------------------------------------------------------------------------
    def prepare(self, n_steps: int, sink_m: tuple[float, float]) -> None:
        """The reference at physics steps ``0..n_steps`` (vectorised spline evaluation), its
        phases, the walking mask, and the pelvis lowered by the floor sink (with the box's
        weight when it is held) so that the ground, not the residual, carries the weight;
        then the MuJoCo states of the reference at every step (:func:`reference_states`)."""
        spec, ref = self.spec, self.scene.reference
        m = self.scene.model
        dt = spec.physics_dt_s
        tt = np.minimum(np.arange(n_steps + 1) * dt, ref.duration_s)
        self.c, cd, cdd = ref._spline(tt), ref._d1(tt), ref._d2(tt)
        sample = np.clip(np.round(tt * SAMPLE_HZ).astype(int), 0, len(ref.phases) - 1)
        self.phases = ref.phases[sample]
        self.guide_all = np.isin(self.phases, [PHASES["walk"], PHASES["turn"]])
        self._guide = self.guide_all.tolist()
        sink0, sink_per_kg = sink_m
        self.c[:, 2] -= sink0 + sink_per_kg * ref.held_kg[sample]
        self.q_ref, self.v_ref, self.acc_ref = reference_states(self.c, cd, cdd)
        self.kp = spec.tracking.omega_n**2
        self.kd = 2.0 * spec.tracking.zeta * spec.tracking.omega_n
        self.a_full[:] = 0.0
        self.qacc_prev = np.zeros(m.nv)
        self._quat_err = np.zeros(3)

    def set_feet_contacts(self, on: bool) -> None:
        """Walking is kinematic: the feet's floor contacts are off while the pelvis is guided."""
        m = self.scene.model
        for g, (ct, ca) in self.scene.feet_geoms.items():
            m.geom_contype[g], m.geom_conaffinity[g] = (ct, ca) if on else (0, 0)
        self.feet_off = not on

    # -- the control ------------------------------------------------------------------------
    def apply_passive(self) -> float:
        """Set the passive lumbar tissue's force from the current lumbar angle (after
        ``mj_step1``, before the step's inverse dynamics); returns the moment (Nm, extension
        positive). :meth:`control` calls it; calling it at every physics step keeps the passive
        moment exact between control ticks."""
        return self.lumbar.apply(self.scene.data)

    def control(self, k: int, held: str | None, log_now: bool):
        """Computed torque for the human at step ``k``; returns (residual, error) when logging
        (the residual is also left in :attr:`residual` either way).

        The arithmetic is in the compiled :mod:`.kernels` (errors and desired accelerations,
        the followers, the ground wrench and the limits); the MuJoCo calls stay here."""
        s = self.scene
        m, d = s.model, s.data
        passive = self.lumbar.apply(d)
        q_ref = self.q_ref[k]
        # errors in generalised velocity coordinates (the root's rotation by mju_subQuat)
        e = self._e
        mujoco.mju_subQuat(self._e_quat, q_ref[3:7], self._qpos_quat)
        a_full = self.a_full
        kernels.desired_acc(
            q_ref, self.v_ref[k], self.acc_ref[k], self._qpos, self._qvel, self._root_q,
            self._jq_i, self._hv_i, e, self.kp, self.kd, self.qacc_prev, a_full,
        )  # fmt: skip
        self.follower_dynamics(a_full, held)
        # inverse dynamics at the current state for the desired accelerations: the contact,
        # grasp and coupling forces are those consistent with them (soft-constraint inverse).
        # The position and velocity stages are mj_step1's (bitwise what mj_inverse would
        # recompute); mj_inverse's position stage leaves no constraint islands, so the
        # mj_step2 that follows solved the constraints as one problem: keep it that way
        self._qacc[:] = a_full
        mujoco.mj_inverseSkip(m, d, _SKIP_STAGE, 0)
        d.nisland = 0
        # feet planted: the ground, not the residual, supplies the wrench the pelvis needs;
        # the legs transmit it (least-norm split over both soles, see sole_jacobians); the
        # joint actuators supply what the applied passive lumbar force does not
        # (qfrc_applied = -passive on the flexion dof: extension is negative there)
        planted = not self._guide[k]
        if planted:
            self.sole_jacobians()
        if not kernels.finish_control(
            self._tau, self._qfrc_inverse, planted, self._jfeet, self._root_v, self._wscale,
            self._ga_t, self._gaat, self._gw, self._gyv, self._hv_i, self._jv_i, self._l5_j,
            passive, self._lim, self._res_idx, self._ctrl, self.residual,
            self._qfrc_applied,
        ):  # fmt: skip
            raise DivergenceError(f"t={d.time:.3f} s: the soles' Jacobian lost its rank")
        if not log_now:
            return None
        ej = e[6:]
        return self.residual.copy(), float(math.sqrt(np.add.reduce(ej * ej) / ej.size))

    def tracking_error(self, k: int) -> float:
        """RMS joint-angle error against the reference at step ``k`` (rad)."""
        e = self._ej
        np.subtract(self.c[k, 5:], self._qpos[self._jq], out=e)
        np.multiply(e, e, out=e)
        # np.sqrt(np.mean(e * e)): the same pairwise sum, division and rounded square root
        return float(math.sqrt(np.add.reduce(e) / e.size))

    def sole_jacobians(self) -> None:
        """The two soles' site Jacobians (translation, rotation) into the 12 x nv buffer, for
        the ground wrench (:func:`.kernels.finish_control`).

        With both soles on the floor, the wrench the pelvis would need (the inverse dynamics'
        root rows) is supplied by the ground at the soles: sole wrenches ``W`` with
        ``J_root^T W = r`` (weighted least norm), and ``J_joints^T W`` taken off the joint
        torques, so the legs carry it to the floor. What remains on the root is the residual
        that is reported (numerically ~0 here; a wrench the feet cannot give shows as tipping
        or slipping, not as a residual). A sole moment costs as much as the force that gives
        it at SOLE_MOMENT_ARM_M, so roll and pitch balance come mostly from shifting load
        between the feet and along them (forces), not from moments a foot cannot hold."""
        s = self.scene
        m, d = s.model, s.data
        jac = self._jfeet
        for k, site in enumerate(s.soles):
            mujoco.mj_jacSite(m, d, jac[6 * k : 6 * k + 3], jac[6 * k + 3 : 6 * k + 6], site)

    # -- the followers ----------------------------------------------------------------------
    def constrained(self, held: str | None) -> tuple[np.ndarray, np.ndarray]:
        """The non-human dofs moved through constraints (the exoskeleton's followers and the
        held box), and those constraints' rows: MuJoCo puts the active equality constraints
        first in the constraint rows, in order, and only couplings and one box's grasp welds
        are ever active, so the rows are the first ones (checked)."""
        s = self.scene
        d = s.data
        other = s.exo_follow
        n_rows = s.coupling_rows
        if held is not None:
            v = s.box_vadr[held]
            other = np.concatenate([other, np.arange(v, v + 6)])
            n_rows += 12
        rows = self._row_range[:n_rows]
        if n_rows and not (
            np.all(d.efc_type[:n_rows] == _EQUALITY)
            and (n_rows == d.nefc or int(d.efc_type[n_rows]) != _EQUALITY)
        ):
            raise DivergenceError(f"t={d.time:.3f} s: unexpected equality constraint rows")
        return other, rows

    def _plan(self, held: str | None) -> _FollowerPlan:
        """The followers' indices, masks and work buffers for a held box (built once each)."""
        plan = self._followers.get(held)
        if plan is None:
            other, rows = self.constrained(held)
            if self.scene.exo_v.size:
                other = np.union1d(other, self.scene.exo_v)
            plan = self._followers[held] = _FollowerPlan(self.scene, other, rows.size)
        return plan

    def follower_dynamics(self, a_full: np.ndarray, held: str | None) -> None:
        """Accelerations of the exoskeleton and the held box, by their forward dynamics.

        The human's accelerations are prescribed; the followers (every exoskeleton dof, the
        held box) move under their own inertia, gravity, passive and actuator forces and the
        soft coupling/grasp constraints to the human. With ``M`` block-diagonal over the
        kinematic trees, their constraint forces solve
        ``(J_o M_oo^-1 J_o^T + R) f = aref - J_h a_h - J_o M_oo^-1 tau_o`` and then
        ``a_o = M_oo^-1 (tau_o + J_o^T f)``: exactly MuJoCo's soft-constraint forward model
        for these rows, so the inverse dynamics that follows finds the same forces and loads
        the human with them (contacts and limits of the followers are left to the physics).

        One ``mj_solveM`` solves for ``tau_o`` and every constraint row at once (the
        factorisation ``mj_step1`` left), on preallocated buffers; the right-hand sides and
        the SPD system (by Cholesky) are the compiled :func:`.kernels.followers_rhs` and
        :func:`.kernels.followers_solve`. The equality rows are checked to be the expected ones
        by their count (``d.ne``: MuJoCo orders the rows equality first; the same test as
        :meth:`constrained`'s, without reading ``efc_type``).
        """
        s = self.scene
        m, d = s.model, s.data
        plan = self._followers.get(held)
        if plan is None:
            plan = self._plan(held)
        if plan.other.size == 0:
            return
        nr = plan.n_rows
        if nr and d.ne != nr:
            raise DivergenceError(f"t={d.time:.3f} s: unexpected equality constraint rows")
        nv = self._nv
        efc_j = d.efc_J  # the first nr rows (dense, see compile_scene), flat
        kernels.followers_rhs(
            plan.rhs, plan.o_idx, self._qfrc_passive, self._qfrc_bias, plan.act, plan.act_dof,
            plan.act_gear, self._ctrl, efc_j, nr, nv, plan.mask_f,
        )  # fmt: skip
        if nr == 0:
            mujoco.mj_solveM(m, d, plan.sol[:1], plan.rhs[:1])
            a_full[plan.o] = plan.sol[0, plan.o]
            return
        mujoco.mj_solveM(m, d, plan.sol, plan.rhs)
        if not kernels.followers_solve(
            plan.sol, plan.rhs, plan.o_idx, self._hv_i, efc_j, nr, nv, d.efc_R, d.efc_aref,
            a_full, plan.a_mat, plan.b,
        ):  # fmt: skip
            raise DivergenceError(f"t={d.time:.3f} s: the followers' constraint system is singular")
