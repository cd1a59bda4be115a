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
take over (:meth:`HumanDrive.ground_wrench`) while standing and lifting.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import mujoco
import numpy as np
from scipy.linalg.lapack import dposv as _dposv

from exolift.errors import DivergenceError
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
        self.n_rows = n_rows
        self.mask = np.zeros(nv, dtype=bool)
        self.mask[other] = True
        self.not_mask = ~self.mask
        # the mask as 1.0/0.0: what a product with the boolean one casts it to, without the cast
        self.mask_f = self.mask.astype(float)
        # the exoskeleton's joint actuators (one dof each), vectorised
        act = [(a, dof, gear) for a, dof, gear in scene.exo_act]
        self.act = np.array([a for a, _, _ in act], dtype=int)
        self.act_dof = np.array([dof for _, dof, _ in act], dtype=int)
        self.act_gear = np.array([gear for _, _, gear in act], dtype=float)
        self.act_list = [(int(a), int(dof), float(gear)) for a, dof, gear in act]
        # tau_o is written on the followers' dofs only (the actuated dofs among them)
        self.zero_tau_o = not set(self.act_dof.tolist()) <= set(np.asarray(other).tolist())
        if len(set(self.act_dof.tolist())) != len(act):
            raise ValueError("two exoskeleton actuators on one dof: use np.add.at")
        # row 0: tau_o; rows 1..: the constraint rows' Jacobian restricted to the followers
        self.rhs = np.zeros((1 + n_rows, nv))
        self.sol = np.zeros((1 + n_rows, nv))
        # the per-tick work arrays; the column gathers they replace (``x[:, idx]``) are
        # F-ordered, and so are these: the products then take the same BLAS paths
        no, nh = other.size, scene.human_v.size
        self.jo = np.zeros((n_rows, no), order="F")
        self.minv_jt = np.zeros((n_rows, no), order="F")
        self.jh = np.zeros((n_rows, nh), order="F")
        self.a_mat = np.zeros((n_rows, n_rows))
        self.diag = self.a_mat.reshape(-1)[:: n_rows + 1]
        self.b = np.zeros(n_rows)
        self.t_r = np.zeros(n_rows)
        self.t_o = np.zeros(no)
        self.a_h = np.zeros(nh)
        self.rhs_rows = self.rhs[1:]
        self.minv_jt_t = self.minv_jt.T
        self.views = None  # see bind

    def bind(self, human: HumanDrive) -> None:
        """Fixed views of the buffers and of the data on the followers' dofs, when they are
        a run (:attr:`views`; None otherwise: the tick then gathers)."""
        o = self.o
        if not isinstance(o, slice) or self.n_rows == 0:
            return
        self.views = SimpleNamespace(
            tau_o_o=self.rhs[0, o],
            passive_o=human._qfrc_passive[o],
            bias_o=human._qfrc_bias[o],
            sol0_o=self.sol[0, o],
            rhs_o=self.rhs[1:, o],
            sol_o=self.sol[1:, o],
            a_o=human.a_full[o],
        )


class HumanDrive:
    """Computed-torque tracking of the reference by the human of a :class:`Scenario`.

    :meth:`prepare` precomputes the reference at every physics step (coordinates, and the
    MuJoCo qpos/qvel/qacc they give, and lowers the pelvis by the floor sink); :meth:`control`
    then sets the human's actuator controls and the root's residual for one step, on
    preallocated buffers (no per-tick allocation but the LAPACK wrappers' results).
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
        self._rv = slice(scene.root_vadr, scene.root_vadr + 6)
        self._rq = slice(scene.root_qadr, scene.root_qadr + 3)
        self._rquat = slice(scene.root_qadr + 3, scene.root_qadr + 7)
        self._tau_o = np.zeros(m.nv)
        self._minv_tau = np.zeros(m.nv)
        # the addresses as slices where they are runs (views instead of gathers)
        self._nv = int(m.nv)
        self._hv = _index(scene.human_v)
        self._jv = _index(scene.j_vadr)
        self._jq = _index(scene.j_qadr)
        self._res_i = _index(scene.reserve)
        self._lim = scene.reserve_lim
        self._neg_lim = -scene.reserve_lim
        # MjData's arrays of fixed size, looked up once (each attribute read builds a view)
        self._qpos, self._qvel, self._qacc = d.qpos, d.qvel, d.qacc
        self._ctrl, self._qfrc_applied = d.ctrl, d.qfrc_applied
        self._qfrc_inverse, self._qfrc_passive = d.qfrc_inverse, d.qfrc_passive
        self._qfrc_bias = d.qfrc_bias
        # work buffers of the control
        nh = scene.human_v.size
        self._ed = np.zeros(nh)
        self._t1 = np.zeros(nh)
        self._t2 = np.zeros(nh)
        self._tau = np.zeros(m.nv)
        self._ej = np.zeros(len(scene.j_vadr))
        #: the root's residual of the latest :meth:`control` (what it applied; overwritten)
        self.residual = np.zeros(6)
        #: the desired accelerations of every dof (the human's, the followers', the rest's
        #: previous ones), allocated once: the views below stay valid across runs
        self.a_full = np.zeros(m.nv)
        # fixed views (each slicing builds an object: once here, not at every tick); the
        # gathers where an address set is not a run are taken at the tick instead
        e, tau = self._e, self._tau
        self._e_root, self._e_quat, self._e_j = e[:3], e[3:6], e[6:]
        self._qpos_root, self._qpos_quat = self._qpos[self._rq], self._qpos[self._rquat]
        self._tau_root, self._applied_root = tau[self._rv], self._qfrc_applied[self._rv]
        sl = isinstance
        self._qpos_j = self._qpos[self._jq] if sl(self._jq, slice) else None
        self._qvel_h = self._qvel[self._hv] if sl(self._hv, slice) else None
        self._a_h = self.a_full[self._hv] if sl(self._hv, slice) else None
        self._tau_j = tau[self._jv] if sl(self._jv, slice) else None
        self._ctrl_res = self._ctrl[self._res_i] if sl(self._res_i, slice) else None
        # the ground wrench's: the weighted soles' root Jacobian (6 x 12, F-ordered as the
        # product it replaces), its Gram matrix, the sole wrenches, the legs' part
        self._ga_t = np.zeros((12, 6))
        self._ga = self._ga_t.T
        self._wscale_col = self._wscale[:, None].copy()
        self._gaat = np.zeros((6, 6))
        self._gw = np.zeros(12)
        self._gjh = np.zeros((12, nh), order="F")  # F-ordered as the gather it replaces
        self._gt = np.zeros(nh)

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
        (the residual is also left in :attr:`residual` either way)."""
        s = self.scene
        m, d = s.model, s.data
        passive = self.lumbar.apply(d)
        q_ref, v_ref, acc_ref = self.q_ref[k], self.v_ref[k], self.acc_ref[k]
        # errors in generalised velocity coordinates
        e = self._e
        np.subtract(q_ref[:3], self._qpos_root, out=self._e_root)
        mujoco.mju_subQuat(self._e_quat, q_ref[3:7], self._qpos_quat)
        qpos_j = self._qpos_j
        np.subtract(q_ref[7:], self._qpos[self._jq] if qpos_j is None else qpos_j, out=self._e_j)
        ed = self._ed
        qvel_h = self._qvel_h
        np.subtract(v_ref, self._qvel[self._hv] if qvel_h is None else qvel_h, out=ed)
        a_full = self.a_full
        a_full[:] = self.qacc_prev
        # acc_ref + kp e + kd ed, in that order
        t1, t2 = self._t1, self._t2
        np.multiply(e, self.kp, out=t1)
        np.add(acc_ref, t1, out=t1)
        np.multiply(ed, self.kd, out=t2)
        if self._a_h is None:
            a_full[self._hv] = t1 + t2
        else:
            np.add(t1, t2, out=self._a_h)
        self.follower_dynamics(a_full, held)
        # inverse dynamics at the current state for the desired accelerations: the contact,
        # grasp and coupling forces are those consistent with them (soft-constraint inverse).
        # The position and velocity stages are mj_step1's (bitwise what mj_inverse would
        # recompute); mj_inverse's position stage leaves no constraint islands, so the
        # mj_step2 that follows solved the constraints as one problem: keep it that way
        self._qacc[:] = a_full
        mujoco.mj_inverseSkip(m, d, _SKIP_STAGE, 0)
        d.nisland = 0
        tau = self._tau
        tau[:] = self._qfrc_inverse
        if not self._guide[k]:
            # feet planted: the ground, not the residual, supplies the wrench the pelvis
            # needs; the legs transmit it (least-norm split over both soles)
            self.ground_wrench(tau)
        tj = self._tau_j
        if tj is None:
            tj = self._ej
            tj[:] = tau[self._jv]
        # the joint actuators supply what the applied passive lumbar force does not
        # (qfrc_applied = -passive on the flexion dof: extension is negative there)
        tj[self._l5_j] += passive
        np.maximum(tj, self._neg_lim, out=tj)  # np.clip(tj, -lim, lim), without its wrapper
        np.minimum(tj, self._lim, out=tj)
        if self._ctrl_res is None:
            self._ctrl[self._res_i] = tj
        else:
            self._ctrl_res[:] = tj
        res = self.residual
        res[:] = self._tau_root
        self._applied_root[:] = res
        if not log_now:
            return None
        ej = e[6:]
        return res.copy(), float(math.sqrt(np.add.reduce(ej * ej) / ej.size))

    def tracking_error(self, k: int) -> float:
        """RMS joint-angle error against the reference at step ``k`` (rad)."""
        e = self._ej
        np.subtract(self.c[k, 5:], self._qpos[self._jq], out=e)
        np.multiply(e, e, out=e)
        # np.sqrt(np.mean(e * e)): the same pairwise sum, division and rounded square root
        return float(math.sqrt(np.add.reduce(e) / e.size))

    def ground_wrench(self, tau: np.ndarray) -> None:
        """Move the root residual onto the planted feet as a ground reaction (in place).

        With both soles on the floor, the wrench the pelvis would need (``tau``'s root rows) is
        supplied by the ground at the soles: find sole wrenches ``W`` with ``J_root^T W = r``
        (least norm) and take ``J_joints^T W`` off the joint torques, so the legs carry it to
        the floor. What remains on the root is the residual that is reported (numerically ~0
        here; a wrench the feet cannot give shows as tipping or slipping, not as a residual).
        """
        s = self.scene
        m, d = s.model, s.data
        jac = self._jfeet
        for k, site in enumerate(s.soles):
            mujoco.mj_jacSite(m, d, jac[6 * k : 6 * k + 3], jac[6 * k + 3 : 6 * k + 6], site)
        rv, hv = self._rv, self._hv
        # weighted least norm: a sole moment costs as much as the force that gives it at
        # SOLE_MOMENT_ARM_M, so roll and pitch balance come mostly from shifting load between
        # the feet and along them (forces), not from moments a foot cannot hold
        a = self._ga  # 6 x 12, full row rank (jac[:, rv].T * wscale, filled as its transpose)
        np.multiply(jac[:, rv], self._wscale_col, out=self._ga_t)
        aat = self._gaat
        np.matmul(a, a.T, out=aat)
        _, y, info = _dposv(aat, tau[rv], overwrite_a=1)
        if info != 0:
            raise DivergenceError(f"t={d.time:.3f} s: the soles' Jacobian lost its rank")
        w = self._gw
        np.matmul(a.T, y, out=w)
        np.multiply(w, self._wscale, out=w)  # least-norm solution
        jh = self._gjh
        jh[:] = jac[:, hv]
        t = self._gt
        np.matmul(jh.T, w, out=t)
        if isinstance(hv, slice):
            np.subtract(tau[hv], t, out=tau[hv])
        else:
            tau[hv] -= t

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
            plan.bind(self)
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
        factorisation ``mj_step1`` left), on preallocated buffers; the SPD system is solved
        by Cholesky (LAPACK ``dposv``). The equality rows are checked to be the expected ones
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
        o = plan.o
        rhs, sol = plan.rhs, plan.sol
        tau_o = rhs[0]
        if plan.zero_tau_o:
            tau_o[:] = 0.0  # (else its entries off the followers are never written: still 0)
        views = plan.views if a_full is self.a_full else None
        if views is not None:
            np.subtract(views.passive_o, views.bias_o, out=views.tau_o_o)
        elif isinstance(o, slice):
            np.subtract(self._qfrc_passive[o], self._qfrc_bias[o], out=tau_o[o])
        else:
            tau_o[o] = self._qfrc_passive[o] - self._qfrc_bias[o]
        if plan.act.size:
            # tau_o[act_dof] += act_gear * ctrl[act], element by element (distinct dofs)
            ctrl = self._ctrl
            for a, dof, gear in plan.act_list:
                tau_o[dof] += gear * ctrl[a]
        if nr == 0:
            mujoco.mj_solveM(m, d, sol[:1], rhs[:1])
            a_full[o] = sol[0, o]
            return
        nv = self._nv
        jac = d.efc_J[: nr * nv].reshape(nr, nv)  # the first nr rows (dense, see compile_scene)
        np.multiply(jac, plan.mask_f, out=plan.rhs_rows)
        mujoco.mj_solveM(m, d, sol, rhs)
        # (the solution's non-follower columns are never read)
        jo, minv_jt = plan.jo, plan.minv_jt
        if views is not None:
            minv_tau = views.sol0_o
            jo[:] = views.rhs_o
            minv_jt[:] = views.sol_o
        else:
            minv_tau = sol[0, o]
            jo[:] = rhs[1:, o]
            minv_jt[:] = sol[1:, o]
        a_mat = plan.a_mat
        np.matmul(jo, plan.minv_jt_t, out=a_mat)
        np.add(plan.diag, d.efc_R[:nr], out=plan.diag)
        hv = self._hv
        jh, a_h = plan.jh, plan.a_h
        jh[:] = jac[:, hv]
        if views is not None:
            a_h = self._a_h  # a contiguous view: the gather's values, in place
        elif isinstance(hv, slice):
            a_h = a_full[hv]
        else:
            a_h[:] = a_full[hv]
        b, t_r = plan.b, plan.t_r
        np.matmul(jh, a_h, out=b)
        np.subtract(d.efc_aref[:nr], b, out=b)
        np.matmul(jo, minv_tau, out=t_r)
        np.subtract(b, t_r, out=b)
        _, f, info = _dposv(a_mat, b, overwrite_a=1, overwrite_b=1)
        if info != 0:
            raise DivergenceError(f"t={d.time:.3f} s: the followers' constraint system is singular")
        t_o = plan.t_o
        np.matmul(plan.minv_jt_t, f, out=t_o)
        if views is not None:
            np.add(minv_tau, t_o, out=views.a_o)
        elif isinstance(o, slice):
            np.add(minv_tau, t_o, out=a_full[o])
        else:
            a_full[o] = minv_tau + t_o
