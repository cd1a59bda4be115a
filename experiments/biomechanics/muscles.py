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

import weakref
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from exolift.errors import InvalidInputError
from exolift.experiments.biomechanics import emg as emg_mod
from exolift.experiments.biomechanics.static_opt import solve
from exolift.sim.human import muscle_names, tendon_jacobian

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


#: Physics models compiled without muscles -> what gives their muscled twin (same subject,
#: same qpos/qvel layout; see :func:`register_muscle_model`).
_MUSCLE_MODELS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def register_muscle_model(
    model: mujoco.MjModel, twin: mujoco.MjModel | Callable[[], mujoco.MjModel]
) -> None:
    """Record the muscled twin (a model, or a callable that compiles it) of a physics model
    without muscles: :func:`muscle_gains` and :func:`solve_trial` given ``model`` use it."""
    _MUSCLE_MODELS[model] = twin


def with_muscles(model: mujoco.MjModel) -> mujoco.MjModel:
    """``model``'s registered muscled twin, or ``model`` itself."""
    twin = _MUSCLE_MODELS.get(model)
    if twin is None:
        return model
    return twin() if callable(twin) else twin


def muscle_gains(
    model: mujoco.MjModel, qpos: np.ndarray, qvel: np.ndarray, *, prefix: str = "human/"
) -> tuple[np.ndarray, np.ndarray]:
    """Moment per unit activation and passive moment at each frame.

    ``model`` has the muscles, or is a physics model without them whose muscled twin was
    registered (:func:`register_muscle_model`; a trial's is). Returns ``gains`` (frames,
    len(SO_JOINTS), muscles) in Nm and ``passive`` (frames, joints).
    """
    model = with_muscles(model)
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
    # the posture-dependent part frame by frame (MuJoCo's kinematics and tendons), then the
    # muscle curves for all frames at once (the same element-wise operations as per frame)
    jd = np.zeros((n, len(dofs), len(acts)))  # dL/dq on the joints, (frames, joints, muscles)
    length = np.zeros((n, len(acts)))
    vel = np.zeros((n, len(acts)))
    for k in range(n):
        data.qpos[:] = qpos[k]
        data.qvel[:] = qvel[k]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_tendon(model, data)
        jac = tendon_jacobian(model, data)[tendons]  # dL/dq (muscles, nv)
        length[k] = data.ten_length[tendons]
        vel[k] = jac @ qvel[k]
        jd[k] = jac[:, dofs].T
    g = muscle_gain(length, vel, lr, acc0, prm)
    b = muscle_bias(length, lr, acc0, bprm)
    # generalised force of muscle i at activation a: jac[i] * (g_i a + b_i)
    gains = jd * g[:, None, :]
    passive = np.zeros((n, len(dofs)))
    for k in range(n):
        passive[k] = jd[k] @ b[k]
    return gains, passive


def _unpack(lengthrange, acc0, prm):
    rng0, rng1, force, scale, lmin, lmax, vmax, fpmax, fvmax = (prm[:, i] for i in range(9))
    l0 = (lengthrange[:, 1] - lengthrange[:, 0]) / (rng1 - rng0)
    f0 = np.where(force < 0, scale / acc0, force)
    return rng0, l0, f0, lmin, lmax, vmax, fpmax, fvmax


def _fl(x, lmin, lmax):
    """MuJoCo's piecewise-quadratic active force-length curve (normalised length ``x``; the
    per-muscle ``lmin``, ``lmax`` broadcast against it, e.g. ``x`` (frames, muscles))."""
    lmin, lmax = np.broadcast_to(lmin, x.shape), np.broadcast_to(lmax, x.shape)
    a = 0.5 * (lmin + 1.0)
    b = 0.5 * (1.0 + lmax)
    out = np.zeros_like(x)
    m1 = (x > lmin) & (x <= a)
    out[m1] = 0.5 * ((x[m1] - lmin[m1]) / (a[m1] - lmin[m1])) ** 2
    m2 = (x > a) & (x <= 1.0)
    out[m2] = 1.0 - 0.5 * ((1.0 - x[m2]) / (1.0 - a[m2])) ** 2
    m3 = (x > 1.0) & (x <= b)
    out[m3] = 1.0 - 0.5 * ((x[m3] - 1.0) / (b[m3] - 1.0)) ** 2
    m4 = (x > b) & (x < lmax)
    out[m4] = 0.5 * ((lmax[m4] - x[m4]) / (lmax[m4] - b[m4])) ** 2
    return out


def muscle_gain(length, velocity, lengthrange, acc0, prm) -> np.ndarray:
    """MuJoCo's muscle gain ``-F0 FL(L) FV(V)`` for arrays of muscles (``mju_muscleGain``):
    ``length``, ``velocity`` (muscles,) or (frames, muscles), the parameters per muscle."""
    rng0, l0, f0, lmin, lmax, vmax, _, fvmax = _unpack(lengthrange, acc0, prm)
    x = rng0 + (length - lengthrange[:, 0]) / l0
    v = velocity / (l0 * vmax)
    y = fvmax - 1.0
    fv = np.where(
        v <= -1.0,
        0.0,
        np.where(v <= 0.0, (v + 1.0) ** 2, np.where(v <= y, fvmax - (y - v) ** 2 / y, fvmax)),
    )
    return -f0 * _fl(x, lmin, lmax) * fv


def muscle_bias(length, lengthrange, acc0, prm) -> np.ndarray:
    """MuJoCo's passive muscle force (``mju_muscleBias``) for arrays of muscles."""
    rng0, l0, f0, _, lmax, _, fpmax, _ = _unpack(lengthrange, acc0, prm)
    x = rng0 + (length - lengthrange[:, 0]) / l0
    b = 0.5 * (1.0 + lmax)
    return np.where(
        x <= 1.0,
        0.0,
        np.where(
            x <= b,
            -f0 * fpmax * 0.5 * ((x - 1.0) / (b - 1.0)) ** 2,
            -f0 * fpmax * (0.5 + (x - b) / (b - 1.0)),
        ),
    )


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
    subject_seed: int | None = None,
    cycles: list[tuple[float, float]] | None = None,
) -> tuple[dict[str, dict[str, float]], np.ndarray]:
    """The EMG proxy, processed like the paper's EMG; returns ``{muscle: {mean, peak}}`` and
    the normalised envelope at the activations' rate (for the time series).

    ``subject_seed`` (the trial's ``TrialSpec.motion_seed``, from the subject's id and body):
    each muscle's MVC and its EMG carrier and noise floor come from that subject's streams
    (:func:`emg.subject_streams`), one draw per subject and muscle shared by all the subject's
    trials, so a campaign's reductions vs no exoskeleton are paired (the paper normalises each
    subject once). Then ``seed`` is not used. ``None``: the earlier per-trial draw from
    ``[seed, 7]`` (a new MVC in every trial, ~2.9 % s.d.: reductions carry that noise).
    """
    act = np.clip(activations, 0.0, 1.0)
    if subject_seed is None:
        rng = np.random.default_rng([seed, 7])
        raw = emg_mod.synthesize_emg(act, rate_hz, rng=rng)
        env = emg_mod.process(raw)
        mvc = np.array([emg_mod.simulated_mvc(rng=rng) for _ in names])
    else:
        if act.ndim != 2 or act.shape[1] != len(names):
            raise InvalidInputError(
                f"activations of shape {np.shape(activations)} do not match {len(names)} muscle "
                "names; pass (frames, muscles) with one name per column"
            )
        raw = np.column_stack(
            [
                emg_mod.synthesize_emg(
                    act[:, i], rate_hz, rng=emg_mod.subject_streams(subject_seed, n)[1]
                )
                for i, n in enumerate(names)
            ]
        )
        env = emg_mod.process(raw)
        mvc = emg_mod.subject_mvc(subject_seed, names)
    norm = emg_mod.normalise(env, mvc)
    emg_rate = emg_mod.EMG_RATE_HZ
    summary = emg_mod.summarise(norm, rate_hz=emg_rate, cycles=cycles, names=names)
    # back to the activation rate for the time series
    t_act = np.arange(activations.shape[0]) / rate_hz
    idx = np.clip(np.round(t_act * emg_rate).astype(int), 0, norm.shape[0] - 1)
    return {k: {"mean": v.mean, "peak": v.peak} for k, v in summary.items()}, norm[idx]
