"""Muscle activity from a simulated trial: static optimisation over its frames, then the EMG proxy.

For every logged frame the human's posture and velocity are put into the scene model with the
muscles enabled; each muscle's moment arms (``-dL/dq`` from the tendon Jacobian) and its
force-length-velocity gain (MuJoCo's muscle curves, ``mju_muscleGain``, at that length and
velocity) give the moment it would produce at full activation. Passive muscle forces
(``mju_muscleBias``) are subtracted from the net moments first. :func:`experiments.static_opt.solve`
then distributes the net joint moments over the muscles (minimum sum of squared activations,
activations in [0, 1]); strength-scaled reserves take what the muscles cannot, and are reported.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from experiments import emg as emg_mod
from experiments.static_opt import solve
from sim.human import muscle_names, tendon_jacobian

#: Joints with muscles across them, in the order of the static-optimisation problem.
SO_JOINTS = (
    "l5s1_flexion",
    "l5s1_lateral_bending",
    "l5s1_axial_rotation",
    *(
        f"{j}_{s}"
        for s in ("l", "r")
        for j in (
            "hip_flexion",
            "hip_adduction",
            "hip_rotation",
            "knee_flexion",
            "ankle_dorsiflexion",
        )
    ),
)
#: Reserve torque that costs as much as one fully active muscle (Nm): reserves are expensive.
RESERVE_SCALE_NM = 1.0


@dataclass
class MuscleSolution:
    names: list[str]
    activations: np.ndarray  # (frames, muscles)
    reserves_nm: np.ndarray  # (frames, joints)
    moments_nm: np.ndarray  # (frames, joints) net moments asked of the muscles (after passive)
    muscle_moments_nm: np.ndarray  # (frames, joints) what the activations produce
    gains: np.ndarray  # (frames, joints, muscles)
    converged_fraction: float


def muscle_gains(
    model: mujoco.MjModel, qpos: np.ndarray, qvel: np.ndarray, *, prefix: str = "human/"
) -> tuple[np.ndarray, np.ndarray]:
    """Moment per unit activation and passive moment at each frame.

    Returns ``gains`` (frames, len(SO_JOINTS), muscles) in Nm and ``passive`` (frames, joints).
    """
    data = mujoco.MjData(model)
    names = muscle_names()
    acts = np.array([model.actuator(prefix + n).id for n in names])
    tendons = np.array([model.actuator_trnid[a, 0] for a in acts])
    dofs = np.array([model.joint(prefix + j).dofadr[0] for j in SO_JOINTS])
    prm = model.actuator_gainprm[acts, :9]
    bprm = model.actuator_biasprm[acts, :9]
    lr = model.actuator_lengthrange[acts]
    acc0 = model.actuator_acc0[acts]
    n = qpos.shape[0]
    gains = np.zeros((n, len(dofs), len(acts)))
    passive = np.zeros((n, len(dofs)))
    for k in range(n):
        data.qpos[:] = qpos[k]
        data.qvel[:] = qvel[k]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_tendon(model, data)
        jac = tendon_jacobian(model, data)[tendons]  # dL/dq (muscles, nv)
        length = data.ten_length[tendons]
        vel = jac @ qvel[k]
        g = np.empty(len(acts))
        b = np.empty(len(acts))
        for i in range(len(acts)):
            g[i] = mujoco.mju_muscleGain(length[i], vel[i], lr[i], acc0[i], prm[i])
            b[i] = mujoco.mju_muscleBias(length[i], lr[i], acc0[i], bprm[i])
        # generalised force of muscle i at activation a: jac[i] * (g_i a + b_i)
        jd = jac[:, dofs].T  # (joints, muscles)
        gains[k] = jd * g[None, :]
        passive[k] = jd @ b
    return gains, passive


def solve_trial(
    model: mujoco.MjModel,
    qpos: np.ndarray,
    qvel: np.ndarray,
    joint_torques: dict[str, np.ndarray],
    *,
    prefix: str = "human/",
) -> MuscleSolution:
    """Static optimisation of every frame; ``joint_torques[j]`` are the human's torques (Nm)."""
    gains, passive = muscle_gains(model, qpos, qvel, prefix=prefix)
    moments = np.stack([joint_torques[j] for j in SO_JOINTS], axis=1) - passive
    res = solve(gains, moments, reserve_scale_nm=RESERVE_SCALE_NM)
    return MuscleSolution(
        names=muscle_names(),
        activations=res.activations,
        reserves_nm=res.reserves_nm,
        moments_nm=moments,
        muscle_moments_nm=res.muscle_moments_nm(gains),
        gains=gains,
        converged_fraction=float(np.mean(res.converged)),
    )


def emg_proxy(
    activations: np.ndarray,
    rate_hz: float,
    names: list[str],
    *,
    seed: int,
    cycles: list[tuple[float, float]] | None = None,
) -> tuple[dict[str, dict[str, float]], np.ndarray]:
    """The EMG proxy, processed like the paper's EMG; returns ``{muscle: {mean, peak}}`` and
    the normalised envelope at the activations' rate (for the time series)."""
    rng = np.random.default_rng([seed, 7])
    raw = emg_mod.synthesize_emg(np.clip(activations, 0.0, 1.0), rate_hz, rng=rng)
    env = emg_mod.process(raw)
    mvc = np.array([emg_mod.simulated_mvc(rng=rng) for _ in names])
    norm = emg_mod.normalise(env, mvc)
    emg_rate = emg_mod.EMG_RATE_HZ
    summary = emg_mod.summarise(norm, rate_hz=emg_rate, cycles=cycles, names=names)
    # back to the activation rate for the time series
    t_act = np.arange(activations.shape[0]) / rate_hz
    idx = np.clip(np.round(t_act * emg_rate).astype(int), 0, norm.shape[0] - 1)
    return {k: {"mean": v.mean, "peak": v.peak} for k, v in summary.items()}, norm[idx]
