"""Static optimisation: muscle activations from net joint moments, frame by frame, vectorised.

For every frame ``k`` it solves::

    minimise    sum_i a_i^2  +  sum_j (r_j / r0_j)^2
    subject to  A_k a + r = M_k,   0 <= a_i <= 1

where ``A_k[j, i]`` is the moment (Nm) muscle ``i`` produces about joint ``j`` at full activation
in frame ``k`` (moment arm times maximum isometric force times the force-length-velocity
factor), ``M_k`` are the net moments the human must produce and ``r`` the torques of the joint
"reserve" actuators. The reserves make every frame feasible; ``r0`` (Nm) sets how dear they
are: a small ``r0`` means reserves take only what the muscles cannot (OpenSim's reserve
actuators with a small optimal force). The reserves are returned, never hidden.

Substituting ``r = M - A a`` leaves a strictly convex quadratic in ``a`` with box bounds,
solved by a primal active-set method run on all frames at once (batched linear solves); each
frame's solution satisfies the KKT conditions to the stated tolerance, and frames that do not
converge are flagged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StaticOptResult:
    """Solution of a batch of static-optimisation frames.

    Attributes:
        activations: (n_frames, n_muscles), in [0, 1].
        reserves_nm: (n_frames, n_joints), the reserve torques; ``A a + r = M`` exactly.
        converged: (n_frames,) bool, KKT conditions met.
        iterations: active-set iterations used.
    """

    activations: np.ndarray
    reserves_nm: np.ndarray
    converged: np.ndarray
    iterations: int

    def muscle_moments_nm(self, gains: np.ndarray) -> np.ndarray:
        """Net moment the muscles produce, (n_frames, n_joints), for the ``gains`` solved."""
        return np.einsum("kji,ki->kj", gains, self.activations)


def solve(
    gains: np.ndarray,
    moments_nm: np.ndarray,
    *,
    reserve_scale_nm: float | np.ndarray = 1.0,
    max_iter: int = 60,
    tol: float = 1e-9,
) -> StaticOptResult:
    """Solve static optimisation for every frame.

    Args:
        gains: (n_frames, n_joints, n_muscles) moment at full activation (Nm).
        moments_nm: (n_frames, n_joints) net moments to produce (Nm).
        reserve_scale_nm: ``r0``, scalar or (n_joints,): the reserve torque that costs as much
            as one fully active muscle.
        max_iter: active-set iterations before frames are declared not converged.
        tol: tolerance of the KKT checks (in units of the cost gradient).

    Returns:
        The activations, reserves and convergence flags.
    """
    A = np.asarray(gains, dtype=float)
    M = np.asarray(moments_nm, dtype=float)
    if A.ndim != 3 or M.shape != A.shape[:2]:
        raise ValueError(
            f"gains must be (frames, joints, muscles) and moments (frames, joints); got "
            f"{A.shape} and {M.shape}"
        )
    if not (np.isfinite(A).all() and np.isfinite(M).all()):
        raise ValueError("gains and moments must be finite (a diverged trial?)")
    n_frames, n_joints, n = A.shape
    r0 = np.broadcast_to(np.asarray(reserve_scale_nm, dtype=float), (n_joints,))
    if (r0 <= 0).any():
        raise ValueError("reserve_scale_nm must be positive")
    w = 1.0 / r0**2  # reserve weights
    # cost  a'a + (M - A a)' W (M - A a)  ->  gradient/2 = H a - g
    AtW = np.transpose(A, (0, 2, 1)) * w[None, None, :]
    H = np.eye(n)[None] + AtW @ A
    g = np.einsum("kij,kj->ki", AtW, M)
    H = 0.5 * (H + np.transpose(H, (0, 2, 1)))

    # Warm start: the unconstrained minimiser, clipped; its clipped variables start at bounds.
    x0 = np.linalg.solve(H, g[..., None])[..., 0]
    lower = x0 < 0.0  # at a = 0
    upper = x0 > 1.0  # at a = 1
    eye = np.eye(n)[None]
    a = np.clip(x0, 0.0, 1.0)
    converged = np.zeros(n_frames, dtype=bool)
    active = np.ones(n_frames, dtype=bool)  # frames still iterating
    iterations = 0
    while active.any() and iterations < max_iter:
        iterations += 1
        idx = np.flatnonzero(active)
        lo, up = lower[idx], upper[idx]
        free = ~(lo | up)
        fixed_val = up.astype(float)  # 1 at upper, 0 at lower
        Hs, gs = H[idx], g[idx]
        # Solve H_FF a_F = g_F - H_FB a_B, with the bound variables pinned by identity rows.
        rhs = np.where(free, gs - np.einsum("kij,kj->ki", Hs, fixed_val), fixed_val)
        mask = free[:, :, None] & free[:, None, :]
        Hr = np.where(mask, Hs, 0.0) + eye * (~free)[:, :, None]
        x = np.linalg.solve(Hr, rhs[..., None])[..., 0]
        # Primal feasibility: the most violating free variable of each frame hits its bound.
        viol_lo = free & (x < -tol)
        viol_up = free & (x > 1 + tol)
        infeasible = (viol_lo | viol_up).any(axis=1)
        if infeasible.any():
            # step from the previous feasible point towards x until the first bound is hit
            prev = a[idx]
            d = x - prev
            with np.errstate(divide="ignore", invalid="ignore"):
                t_lo = np.where(viol_lo & (d < 0), -prev / d, np.inf)
                t_up = np.where(viol_up & (d > 0), (1 - prev) / d, np.inf)
            t = np.minimum(t_lo, t_up)
            tmin = np.clip(t.min(axis=1), 0.0, 1.0)
            j = t.argmin(axis=1)
            rows = np.flatnonzero(infeasible)
            step = prev + tmin[:, None] * d
            new = np.where(infeasible[:, None], step, x)
            hit_up = t_up[rows, j[rows]] <= t_lo[rows, j[rows]]
            lower[idx[rows], j[rows]] = ~hit_up
            upper[idx[rows], j[rows]] = hit_up
            new = np.clip(new, 0.0, 1.0)
            new[rows, j[rows]] = hit_up.astype(float)
            a[idx] = new
        else:
            a[idx] = x
        # Dual feasibility for the frames that are primal feasible: release a wrong-signed bound.
        ok = ~infeasible
        if ok.any():
            k = idx[ok]
            grad = np.einsum("kij,kj->ki", H[k], a[k]) - g[k]
            # at a = 0 the gradient must be >= 0; at a = 1 it must be <= 0
            bad_lo = lower[k] & (grad < -tol * (1 + np.abs(g[k])))
            bad_up = upper[k] & (grad > tol * (1 + np.abs(g[k])))
            score = np.where(bad_lo, -grad, 0.0) + np.where(bad_up, grad, 0.0)
            release = (bad_lo | bad_up).any(axis=1)
            j = score.argmax(axis=1)
            rel = np.flatnonzero(release)
            lower[k[rel], j[rel]] = False
            upper[k[rel], j[rel]] = False
            done = k[~release]
            converged[done] = True
            active[done] = False
    activations = np.clip(a, 0.0, 1.0)
    reserves = M - np.einsum("kji,ki->kj", A, activations)
    return StaticOptResult(activations, reserves, converged, iterations)
