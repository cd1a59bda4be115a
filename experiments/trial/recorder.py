"""The trial's per-tick record: the log columns, the state at the log ticks, the residual.

:class:`Recorder` owns the buffers of one run (allocated for ``n_log`` rows), fills one row per
log tick (:meth:`Recorder.log_tick`) and sums up the residual and the tracking error.
"""

from __future__ import annotations

import math

import numpy as np

from exolift.experiments.trial.scenario import GRAVITY, MOMENT_JOINTS, Scenario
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


class Recorder:
    """The buffers of one run of ``n_log`` log ticks, and the residual's running sums.

    Attributes: ``log`` (column -> array), ``drive_cols`` (the drive's columns, created on
    first sight), ``tau_log`` (the human's joint torques), ``qpos``/``qvel``/``qacc`` (the state
    at the log ticks), ``li`` (rows written).
    """

    def __init__(self, scene: Scenario, n_log: int) -> None:
        self.scene = scene
        m = scene.model
        self.n_log = n_log
        self.log = {k: np.zeros(n_log) for k in LOG_COLUMNS}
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

    @property
    def full(self) -> bool:
        return self.li >= self.n_log

    def accumulate(self, out) -> None:
        """Add one tick's (residual, tracking error) to the running sums."""
        res, err = out
        f = float(np.linalg.norm(res[:3]))
        mo = float(np.linalg.norm(res[3:]))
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
        # human net moments, extension positive: minus the actuator torque on the flexion dof
        for k, v in s.moment_v.items():
            log[k][i] = -d.qfrc_actuator[v]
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
                log[key][i] = float(np.linalg.norm(f[r0 : r0 + 3]))
        log["box_in_hands_kg"][i] = s.box_mass[held] if held else 0.0
        log["hand_load_n"][i] = s.hand_load(held)
        log["lift_phase"][i] = phase
        log["residual_force_n"][i] = float(np.linalg.norm(res[:3]))
        log["residual_moment_nm"][i] = float(np.linalg.norm(res[3:]))
        log["reserve_saturated"][i] = float(
            np.any(np.abs(d.ctrl[s.reserve]) >= s.reserve_lim - 1e-9)
        )
        log["payload_class_est"][i] = drive.payload_class_est()
        self.tau_log[i] = d.qfrc_actuator[s.j_vadr]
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
