"""The trial's per-tick record: the log columns, the state at the log ticks, the residual.

:class:`Recorder` owns the buffers of one run (allocated for ``n_log`` rows), fills one row per
log tick (:meth:`Recorder.log_tick`) and sums up the residual and the tracking error.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from exolift.experiments.trial import kernels
from exolift.experiments.trial.scenario import GRAVITY, MOMENT_JOINTS, Scenario
from exolift.experiments.trial.schema import FOOT_SIDES, kinematics_columns
from exolift.sim.motion import PHASES

#: The trial's own log columns (the drive's columns follow, see :meth:`Recorder.log_tick`).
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

_ZERO6 = (0.0,) * 6

#: The full kinematics and kinetics (joint coordinates, pelvis pose, ground reactions, hand
#: loads, box pose: see :func:`exolift.experiments.trial.schema.kinematics_columns`), and the
#: passive lumbar tissue's moment.
KINEMATICS_COLUMNS = (*kinematics_columns(), "l5s1_passive_moment_nm")


def _norm(v: np.ndarray) -> float:
    """``float(np.linalg.norm(v))`` of a 1-D float vector, without its wrapper: the same
    ``sqrt(v.dot(v))``, bitwise."""
    return math.sqrt(v.dot(v))


def euler_zyx(quat: np.ndarray) -> tuple[float, float, float]:
    """Intrinsic z-y-x angles (yaw, pitch, roll; rad) of a unit quaternion (w, x, y, z):
    ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    r = np.empty(9)
    mujoco.mju_quat2Mat(r, np.asarray(quat, dtype=float))
    r = r.reshape(3, 3)
    yaw = math.atan2(r[1, 0], r[0, 0])
    pitch = math.asin(max(-1.0, min(1.0, -r[2, 0])))
    roll = math.atan2(r[2, 1], r[2, 2])
    return yaw, pitch, roll


def cop_of(force: np.ndarray, moment: np.ndarray, *, min_fz: float = 1.0):
    """Centre of pressure on the floor plane z = 0 and free moment (about the vertical there)
    of a wrench given as a force and its moment about the world origin; (0, 0) and the moment's
    z when the vertical force is below ``min_fz`` (N), as OpenSim's files have it."""
    fx, fy, fz = force
    if fz < min_fz:
        return 0.0, 0.0, 0.0
    cx = -moment[1] / fz
    cy = moment[0] / fz
    tz = moment[2] - (cx * fy - cy * fx)
    return cx, cy, tz


class Recorder:
    """The buffers of one run of ``n_log`` log ticks, and the residual's running sums.

    Attributes: ``log`` (column -> array), ``drive_cols`` (the drive's columns, created on
    first sight), ``tau_log`` (the human's joint actuator torques: the active part, without
    the passive lumbar tissue), ``qpos``/``qvel``/``qacc`` (the state
    at the log ticks), ``li`` (rows written).
    """

    def __init__(self, scene: Scenario, n_log: int) -> None:
        self.scene = scene
        m = scene.model
        self.n_log = n_log
        self.log = {k: np.zeros(n_log) for k in LOG_COLUMNS + KINEMATICS_COLUMNS}
        self._kin_index()
        self.drive_cols: dict[str, np.ndarray] = {}
        self.tau_log = np.zeros((n_log, len(scene.joints)))
        self.qpos = np.zeros((n_log, m.nq))
        self.qvel = np.zeros((n_log, m.nv))
        self.qacc = np.zeros((n_log, m.nv))
        self.li = 0
        self._res_sq = np.zeros(2)
        self._res_peak = np.zeros(2)
        self._res_n = 0
        self._track_sq = 0.0
        self._track_n = 0
        # the lumbar flexion dof: the passive tissue's force is applied there (qfrc_applied)
        self._l5_v = int(scene.moment_v["l5s1_moment_nm"])
        # the reserves' saturation test's threshold, and their actuators (a slice when a run)
        self._reserve_sat = scene.reserve_lim - 1e-9
        r = scene.reserve
        consecutive = r.size and np.array_equal(r, np.arange(r[0], r[0] + r.size))
        self._reserve = slice(int(r[0]), int(r[0]) + r.size) if consecutive else r
        jv = scene.j_vadr
        consecutive = jv.size and np.array_equal(jv, np.arange(jv[0], jv[0] + jv.size))
        self._jv = slice(int(jv[0]), int(jv[0]) + jv.size) if consecutive else jv

    def _kin_index(self) -> None:
        s = self.scene
        m = s.model
        prefix = "human/"
        self._feet = [m.body(prefix + f"foot_{side}").id for side in FOOT_SIDES]
        self._foot_geoms = [
            {g for g in range(m.ngeom) if m.geom_bodyid[g] == b} for b in self._feet
        ]
        # geom -> foot index (0, 1) or -1: the contact loop looks each geom up once
        self._foot_of = np.full(m.ngeom, -1, dtype=int)
        for k, geoms in enumerate(self._foot_geoms):
            self._foot_of[list(geoms)] = k
        self._jac6 = np.zeros((6, m.nv))
        self._q_cols = [f"q_{j}_rad" for j in s.joints]
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))
        self._f6 = np.zeros(6)
        self._con_f6 = np.zeros((64, 6))  # the contacts' forces of a log tick (grown on demand)
        self._rv = slice(s.root_vadr, s.root_vadr + 6)
        # each coupling: (first row, rows, human site, its body, its columns)
        self._couplings = []
        for eq, (_, r0) in zip(s.coupling_eq, s.coupling_force_rows, strict=True):
            rows = 6 if m.eq_type[eq] == mujoco.mjtEq.mjEQ_WELD else 3
            site = int(m.eq_obj1id[eq])
            name = m.equality(eq).name.removeprefix("coupling_")  # belt, chest, cuff_l, ...
            cols = tuple(
                [self.log[f"exo_{name}_{what}_{ax}_{unit}"] for ax in "xyz"]
                for what, unit in (("force", "n"), ("point", "m"), ("torque", "nm"))
            )
            self._couplings.append((r0, rows, site, int(m.site_bodyid[site]), cols))
        # the columns' arrays, looked up once (not by formatted name at every tick)
        log = self.log
        self._q_arr = [log[c] for c in self._q_cols]
        self._pelvis_cols = [log[f"pelvis_t{ax}_m"] for ax in "xyz"]
        self._foot_cols = [
            (
                [log[f"grf_{side}_{ax}_n"] for ax in "xyz"],
                [log[f"cop_{side}_{ax}_m"] for ax in "xyz"],
                log[f"free_moment_{side}_nm"],
            )
            for side in FOOT_SIDES
        ]
        self._hand_cols = [
            tuple(
                [log[f"hand_{what}_{side}_{ax}_{unit}"] for ax in "xyz"]
                for what, unit in (("point", "m"), ("force", "n"), ("torque", "nm"))
            )
            for side in FOOT_SIDES
        ]
        self._box_cols = [log[f"box_{ax}_m"] for ax in "xyz"]
        # the wrench systems of a log tick (two hands, the couplings), solved in one batch
        n_sys = 2 + len(self._couplings)
        self._sys_a = np.zeros((n_sys, 6, 6))
        self._sys_b = np.zeros((n_sys, 6))
        self._sys_x = np.zeros((n_sys, 6))

    def _log_kinematics(self, i: int, held) -> None:
        """The kinematics at the log tick (the state before the step) and the kinetics of
        the step (contacts and constraint forces of that state)."""
        s = self.scene
        m, d = s.model, s.data
        log = self.log
        q = self.qpos[i]
        for col, a in zip(self._q_arr, s.j_qadr, strict=True):
            col[i] = q[a]
        r = s.root_qadr
        for k, col in enumerate(self._pelvis_cols):
            col[i] = q[r + k]
        yaw, pitch, roll = euler_zyx(q[r + 3 : r + 7])
        log["pelvis_rotation_rad"][i] = yaw
        log["pelvis_tilt_rad"][i] = pitch
        log["pelvis_list_rad"][i] = roll
        # ground reaction per foot: the floor contacts' forces on the foot, and their moment
        # about the world origin, reduced to a centre of pressure on z = 0 and a free moment
        # (sums of Python floats in contact order: the same additions as numpy rows')
        force = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
        moment = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
        floor = s.floor_geom
        ncon = d.ncon
        if ncon:
            con = d.contact
            g1s, g2s = con.geom1[:ncon].tolist(), con.geom2[:ncon].tolist()
            foot_of = self._foot_of
            f6 = self._con_f6
            if f6.shape[0] < ncon:
                f6 = self._con_f6 = np.zeros((2 * ncon, 6))
            feet = []
            for c in range(ncon):
                g1, g2 = g1s[c], g2s[c]
                if g1 == floor:
                    other = g2
                elif g2 == floor:
                    other = g1
                else:
                    continue
                k = foot_of[other]
                if k < 0:
                    continue
                mujoco.mj_contactForce(m, d, c, f6[c])
                feet.append((c, k, other == g1))
            if feet:
                # frame.T @ f of every contact in one batched matmul (the same gemv per
                # contact on the same strided 3 x 3): on geom2, world frame
                frames_t = con.frame[:ncon].reshape(ncon, 3, 3).transpose(0, 2, 1)
                fw = np.matmul(frames_t, f6[:ncon, :3, None])[:, :, 0].tolist()
                poss = con.pos[:ncon].tolist()
                for c, k, neg in feet:
                    f0, f1, f2 = fw[c]
                    if neg:
                        f0, f1, f2 = -f0, -f1, -f2
                    fk = force[k]
                    fk[0] += f0
                    fk[1] += f1
                    fk[2] += f2
                    # np.cross(pos, f), the same operations without its overhead
                    p0, p1, p2 = poss[c]
                    mk = moment[k]
                    mk[0] += p1 * f2 - p2 * f1
                    mk[1] += p2 * f0 - p0 * f2
                    mk[2] += p0 * f1 - p1 * f0
        for k, (grf, cop, free) in enumerate(self._foot_cols):
            fk = force[k]
            cx, cy, tz = cop_of(fk, moment[k])
            for a, col in enumerate(grf):
                col[i] = fk[a]
            cop[0][i] = cx
            cop[1][i] = cy
            cop[2][i] = 0.0
            free[i] = tz
        # the held box's load on each hand: its grasp weld's generalised force on the human,
        # as the wrench at the grip point that gives it (the free root makes that unique);
        # the exoskeleton's load on the human through each coupling, the same way. The 6 x 6
        # systems are solved in one compiled call (Gaussian elimination with partial
        # pivoting, kernels.solve_batch)
        jac = s.efc_jacobian()
        jac6, sys_a, sys_b = self._jac6, self._sys_a, self._sys_b
        rv = self._rv
        n_sys = 0
        site_xpos = d.site_xpos
        if held is not None:
            for k in range(2):
                r0 = s.coupling_rows + 6 * k
                qf = s.rows_qfrc(r0, r0 + 6, jac)
                mujoco.mj_jac(m, d, jac6[:3], jac6[3:], site_xpos[s.grip[k]], s.hands[k])
                sys_a[n_sys] = jac6[:, rv].T
                sys_b[n_sys] = qf[rv]
                n_sys += 1
        for r0, rows, site, body, _ in self._couplings:
            qf = s.rows_qfrc(r0, r0 + rows, jac)
            mujoco.mj_jac(m, d, jac6[:3], jac6[3:], site_xpos[site], body)
            sys_a[n_sys] = jac6[:, rv].T
            sys_b[n_sys] = qf[rv]
            n_sys += 1
        wrench = []
        if n_sys:
            if not kernels.solve_batch(sys_a, sys_b, n_sys, self._sys_x):
                raise np.linalg.LinAlgError("a hand or coupling wrench system is singular")
            wrench = self._sys_x[:n_sys].tolist()
        j = 0
        for k, (point, hforce, htorque) in enumerate(self._hand_cols):
            p = site_xpos[s.grip[k]].tolist()
            if held is not None:
                w = wrench[j]
                j += 1
            else:
                w = _ZERO6
            for a in range(3):
                point[a][i] = p[a]
                hforce[a][i] = w[a]
                htorque[a][i] = w[3 + a]
        for _, _, site, _, (cforce, cpoint, ctorque) in self._couplings:
            p = site_xpos[site].tolist()
            w = wrench[j]
            j += 1
            for a in range(3):
                cforce[a][i] = w[a]
                cpoint[a][i] = p[a]
                ctorque[a][i] = w[3 + a]
        box = (
            held
            or s.reference.target_at(float(log["time_s"][i]))
            or (s.placements[0].name if s.placements else None)
        )
        if box in s.box_qadr:
            b = s.box_qadr[box]
            for a, col in enumerate(self._box_cols):
                col[i] = q[b + a]
            yaw, pitch, roll = euler_zyx(q[b + 3 : b + 7])
            log["box_yaw_rad"][i], log["box_pitch_rad"][i] = yaw, pitch
            log["box_roll_rad"][i] = roll

    @property
    def full(self) -> bool:
        return self.li >= self.n_log

    def accumulate(self, out) -> None:
        """Add one tick's (residual, tracking error) to the running sums."""
        res, err = out
        f = _norm(res[:3])
        mo = _norm(res[3:])
        self._res_sq += (f * f, mo * mo)
        self._res_peak[:] = np.maximum(self._res_peak, (f, mo))
        self._res_n += 1
        self._track_sq += err * err
        self._track_n += 1

    def log_state(self) -> None:
        """The state before the physics step of the log tick being written."""
        d = self.scene.data
        self.qpos[self.li] = d.qpos
        self.qvel[self.li] = d.qvel

    def log_tick(self, t, c_ref, out, held, phase, drive) -> None:
        """Write row :attr:`li` after the physics step (forces and constraint rows are then
        those of the state at time ``t``; ``c_ref``: the reference coordinates, ``out``: the
        residual and tracking error, ``drive``: the exoskeleton's, for its columns), and move
        on to the next row."""
        s = self.scene
        d = s.data
        log, drive_cols, i = self.log, self.drive_cols, self.li
        self.qacc[i] = d.qacc
        res, err = out
        log["time_s"][i] = t
        log["trunk_flexion_rad"][i] = s.trunk_flexion()
        log["trunk_flexion_ref_rad"][i] = c_ref[4] + c_ref[5]  # root pitch + L5/S1 flexion
        log["tracking_error_rad"][i] = err
        # human net moments, extension positive: minus the actuator torque on the flexion dof,
        # and at L5/S1 plus the passive tissue's moment (what the physics applied this step)
        for k, v in s.moment_v.items():
            log[k][i] = -d.qfrc_actuator[v]
        passive = -float(d.qfrc_applied[self._l5_v])
        log["l5s1_passive_moment_nm"][i] = passive
        log["l5s1_moment_nm"][i] += passive
        # the exoskeleton's torque on the human's joints: J^T f of the coupling constraints
        if s.coupling_eq:
            ex = s.coupling_qfrc()
            log["exo_l5s1_moment_nm"][i] = -ex[s.moment_v["l5s1_moment_nm"]]
            log["exo_hip_moment_l_nm"][i] = -ex[s.moment_v["hip_moment_l_nm"]]
            log["exo_hip_moment_r_nm"][i] = -ex[s.moment_v["hip_moment_r_nm"]]
            # extension torque the device applies at its hip joints (both together)
            log["exo_hip_torque_nm"][i] = float(
                sum(d.qfrc_actuator[v] + d.qfrc_passive[v] for v in s.hip_exo)
            )
        if s.coupling_eq:
            # strap forces: the translational rows of each coupling (world x, y, z components)
            f = d.efc_force
            for key, r0 in s.coupling_force_rows:
                log[key][i] = _norm(f[r0 : r0 + 3])
        log["box_in_hands_kg"][i] = s.box_mass[held] if held else 0.0
        log["hand_load_n"][i] = s.hand_load(held)
        log["lift_phase"][i] = phase
        log["residual_force_n"][i] = _norm(res[:3])
        log["residual_moment_nm"][i] = _norm(res[3:])
        log["reserve_saturated"][i] = float(
            (np.abs(d.ctrl[self._reserve]) >= self._reserve_sat).any()
        )
        log["payload_class_est"][i] = drive.payload_class_est()
        self._log_kinematics(i, held)
        self.tau_log[i] = d.qfrc_actuator[self._jv]
        for k, v in drive.log().items():
            if k not in drive_cols:
                drive_cols[k] = np.full(len(log["time_s"]), np.nan)
            drive_cols[k][i] = v
        self.li += 1

    # -- summaries --------------------------------------------------------------------------
    def logs(self) -> dict[str, np.ndarray]:
        """The rows written: the trial's columns, then the drive's."""
        n = self.li
        log = {k: v[:n] for k, v in self.log.items()}
        log.update({k: v[:n] for k, v in self.drive_cols.items()})
        return log

    def residual(self, log: dict[str, np.ndarray], mass_kg: float) -> dict:
        """RMS and peak of the root residual (overall and per lift phase)."""
        weight = mass_kg * GRAVITY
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
        return residual

    def tracking_rmse(self) -> float:
        return float(math.sqrt(self._track_sq / max(self._track_n, 1)))
