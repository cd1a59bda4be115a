"""The human's drive: computed torque, the ground reaction split over the feet, the followers.

At every human control tick the joint torques are ``[M(q) a_des + c(q, qd) - f_passive -
f_constraint]`` on the human's joints, where ``a_des = qdd_ref + Kp (q_ref - q) + Kd (qd_ref -
qd)`` and ``f_constraint`` are the contact, grasp and exoskeleton-coupling forces consistent
with ``a_des`` and the followers' own dynamics (the exoskeleton's dofs and the held box, see
:meth:`HumanDrive.follower_dynamics`). The torques go through the human's strength-limited
joint actuators (``human/reserve_<joint>``).

The free root (pelvis) has no actuator; the inverse-dynamics force it would need is the
*residual*: applied in full while walking and turning, and only what the planted feet cannot
take over (:meth:`HumanDrive.ground_wrench`) while standing and lifting.
"""

from __future__ import annotations

import mujoco
import numpy as np

from exolift.errors import DivergenceError
from exolift.experiments.trial.scenario import SOLE_MOMENT_ARM_M, Scenario
from exolift.experiments.trial.spec import TrialSpec
from exolift.sim.motion import PHASES, SAMPLE_HZ, coords_to_state

#: Plain ints: comparing an int array against a pybind enum costs ~25 us a call.
_EQUALITY = int(mujoco.mjtConstraint.mjCNSTR_EQUALITY)
#: mj_step1 has already run the position and velocity stages (and their sensors) of the
#: state the human's inverse dynamics is evaluated at: only the acceleration stage is redone.
_SKIP_STAGE = int(mujoco.mjtStage.mjSTAGE_VEL)


class HumanDrive:
    """Computed-torque tracking of the reference by the human of a :class:`Scenario`.

    :meth:`prepare` precomputes the reference at every physics step (and lowers the pelvis by
    the floor sink); :meth:`control` then sets the human's actuator controls and the root's
    residual for one step.
    """

    def __init__(self, scene: Scenario, spec: TrialSpec) -> None:
        self.scene = scene
        self.spec = spec
        m = scene.model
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

    # -- per run ----------------------------------------------------------------------------
    def prepare(self, n_steps: int, sink_m: tuple[float, float]) -> None:
        """The reference at physics steps ``0..n_steps`` (vectorised spline evaluation), its
        phases, the walking mask, and the pelvis lowered by the floor sink (with the box's
        weight when it is held) so that the ground, not the residual, carries the weight."""
        spec, ref = self.spec, self.scene.reference
        m = self.scene.model
        dt = spec.physics_dt_s
        tt = np.minimum(np.arange(n_steps + 1) * dt, ref.duration_s)
        self.c, self.cd, self.cdd = ref._spline(tt), ref._d1(tt), ref._d2(tt)
        sample = np.clip(np.round(tt * SAMPLE_HZ).astype(int), 0, len(ref.phases) - 1)
        self.phases = ref.phases[sample]
        self.guide_all = np.isin(self.phases, [PHASES["walk"], PHASES["turn"]])
        sink0, sink_per_kg = sink_m
        self.c[:, 2] -= sink0 + sink_per_kg * ref.held_kg[sample]
        self.kp = spec.tracking.omega_n**2
        self.kd = 2.0 * spec.tracking.zeta * spec.tracking.omega_n
        self.a_full = np.zeros(m.nv)
        self.qacc_prev = np.zeros(m.nv)
        self._quat_err = np.zeros(3)

    def set_feet_contacts(self, on: bool) -> None:
        """Walking is kinematic: the feet's floor contacts are off while the pelvis is guided."""
        m = self.scene.model
        for g, (ct, ca) in self.scene.feet_geoms.items():
            m.geom_contype[g], m.geom_conaffinity[g] = (ct, ca) if on else (0, 0)
        self.feet_off = not on

    # -- the control ------------------------------------------------------------------------
    def control(self, k: int, held: str | None, log_now: bool):
        """Computed torque for the human at step ``k``; returns (residual, error) when logging."""
        s = self.scene
        m, d = s.model, s.data
        vh, jv = s.human_v, s.j_vadr
        q_ref, v_ref, acc_ref = coords_to_state(self.c[k], self.cd[k], self.cdd[k])
        # errors in generalised velocity coordinates
        e = self._e
        e[:3] = q_ref[:3] - d.qpos[self._rq]
        mujoco.mju_subQuat(self._quat_err, q_ref[3:7], d.qpos[self._rquat])
        e[3:6] = self._quat_err
        e[6:] = q_ref[7:] - d.qpos[s.j_qadr]
        ed = v_ref - d.qvel[vh]
        a_full = self.a_full
        a_full[:] = self.qacc_prev
        a_full[vh] = acc_ref + self.kp * e + self.kd * ed
        self.follower_dynamics(a_full, held)
        # inverse dynamics at the current state for the desired accelerations: the contact,
        # grasp and coupling forces are those consistent with them (soft-constraint inverse).
        # The position and velocity stages are mj_step1's (bitwise what mj_inverse would
        # recompute); mj_inverse's position stage leaves no constraint islands, so the
        # mj_step2 that follows solved the constraints as one problem: keep it that way
        d.qacc[:] = a_full
        mujoco.mj_inverseSkip(m, d, _SKIP_STAGE, 0)
        d.nisland = 0
        tau = d.qfrc_inverse.copy()
        if not self.guide_all[k]:
            # feet planted: the ground, not the residual, supplies the wrench the pelvis
            # needs; the legs transmit it (least-norm split over both soles)
            self.ground_wrench(tau)
        tj = tau[jv]
        np.clip(tj, -s.reserve_lim, s.reserve_lim, out=tj)
        d.ctrl[s.reserve] = tj
        res = tau[self._rv].copy()
        d.qfrc_applied[self._rv] = res
        if not log_now:
            return None
        return res, float(np.sqrt(np.mean(e[6:] ** 2)))

    def tracking_error(self, k: int) -> float:
        """RMS joint-angle error against the reference at step ``k`` (rad)."""
        q_ref = self.c[k][5:]
        e = q_ref - self.scene.data.qpos[self.scene.j_qadr]
        return float(np.sqrt(np.mean(e * e)))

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
        rv = self._rv
        # weighted least norm: a sole moment costs as much as the force that gives it at
        # SOLE_MOMENT_ARM_M, so roll and pitch balance come mostly from shifting load between
        # the feet and along them (forces), not from moments a foot cannot hold
        a = jac[:, rv].T * self._wscale  # 6 x 12, full row rank
        w = a.T @ np.linalg.solve(a @ a.T, tau[rv]) * self._wscale  # least-norm solution
        tau[s.human_v] -= jac[:, s.human_v].T @ w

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

    def constrained_all(self, held: str | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`constrained` with every exoskeleton dof among the followers, and their mask
        (cached per held box)."""
        cached = self._followers.get(held)
        if cached is None:
            other, _ = self.constrained(held)
            if self.scene.exo_v.size:
                other = np.union1d(other, self.scene.exo_v)
            mask = np.zeros(self.scene.model.nv, dtype=bool)
            mask[other] = True
            cached = self._followers[held] = (other, mask, ~mask)
        other, mask, _ = cached
        _, rows = self.constrained(held)
        return other, rows, mask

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
        """
        s = self.scene
        m, d = s.model, s.data
        other, rows, mask = self.constrained_all(held)
        if other.size == 0:
            return
        not_mask = self._followers[held][2]
        tau_o = self._tau_o
        tau_o[:] = 0.0
        tau_o[other] = d.qfrc_passive[other] - d.qfrc_bias[other]
        for a, dof, gear in s.exo_act:
            tau_o[dof] += gear * d.ctrl[a]
        minv_tau = self._minv_tau
        mujoco.mj_solveM(m, d, minv_tau.reshape(1, -1), tau_o.reshape(1, -1))
        minv_tau[not_mask] = 0.0
        if rows.size == 0:
            a_full[other] = minv_tau[other]
            return
        jac = d.efc_J[: d.nefc * m.nv].reshape(d.nefc, m.nv)[rows]
        jo = jac * mask
        minv_jt = np.zeros_like(jo)
        mujoco.mj_solveM(m, d, minv_jt, jo)
        minv_jt[:, not_mask] = 0.0
        a_mat = jo @ minv_jt.T + np.diag(d.efc_R[rows])
        b = d.efc_aref[rows] - jac[:, s.human_v] @ a_full[s.human_v] - jo @ minv_tau
        f = np.linalg.solve(a_mat, b)
        a_full[other] = (minv_tau + minv_jt.T @ f)[other]
