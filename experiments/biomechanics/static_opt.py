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

Substituting ``r = M - A a`` leaves a strictly convex quadratic in ``a`` with box bounds, whose
minimiser is unique. It is found, for all frames at once, through its joint-space dual: with
``y = W r`` (``W = diag(1 / r0^2)``) the activations are ``a = clip(A'y, 0, 1)`` and ``y``
maximises a concave piecewise quadratic, solved by a damped semismooth Newton method whose
linear systems are n_joints x n_joints (see ``_dual_newton``). The problem is first split into
its independent blocks (the gains' sparsity pattern: e.g. trunk and each leg), each solved on
chunks of frames with the frames as the vector lanes (batched Cholesky factorisations, sparse
segment sums). Each frame's solution is checked against the KKT conditions to the stated
tolerance, and frames that fail are flagged. ``method="active_set"`` runs the original primal
active-set method instead (slow; the reference of the fast path).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from exolift.errors import InvalidInputError


@dataclass(frozen=True)
class StaticOptResult:
    """Solution of a batch of static-optimisation frames.

    Attributes:
        activations: (n_frames, n_muscles), in [0, 1].
        reserves_nm: (n_frames, n_joints), the reserve torques; ``A a + r = M`` exactly.
        converged: (n_frames,) bool, KKT conditions met.
        iterations: iterations used (Newton iterations, plus those of the active-set method
            on the frames handed to it).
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
    method: str = "newton",
) -> StaticOptResult:
    """Solve static optimisation for every frame.

    Args:
        gains: (n_frames, n_joints, n_muscles) moment at full activation (Nm).
        moments_nm: (n_frames, n_joints) net moments to produce (Nm).
        reserve_scale_nm: ``r0``, scalar or (n_joints,): the reserve torque that costs as much
            as one fully active muscle.
        max_iter: iterations before frames are declared not converged (the Newton method
            stops after ``min(max_iter, 12)``; frames it leaves unconverged are solved again by
            the active-set method, with ``max_iter`` iterations of its own).
        tol: tolerance of the KKT checks (in units of the cost gradient).
        method: ``"newton"`` (default): the joint-space dual solved by a damped semismooth
            Newton method on each independent block of joints and muscles;
            ``"active_set"``: the primal active-set method on the whole problem (slow; kept
            as the reference). Both return the same, unique, minimiser.

    Returns:
        The activations, reserves and convergence flags.
    """
    A = np.asarray(gains, dtype=float)
    M = np.asarray(moments_nm, dtype=float)
    if A.ndim != 3 or M.shape != A.shape[:2]:
        raise InvalidInputError(
            f"gains must be (frames, joints, muscles) and moments (frames, joints); got "
            f"{A.shape} and {M.shape}"
        )
    if not (np.isfinite(A).all() and np.isfinite(M).all()):
        raise InvalidInputError("gains and moments must be finite (a diverged trial?)")
    n_frames, n_joints, n = A.shape
    r0 = np.broadcast_to(np.asarray(reserve_scale_nm, dtype=float), (n_joints,))
    if (r0 <= 0).any():
        raise InvalidInputError("reserve_scale_nm must be positive")
    w = 1.0 / r0**2  # reserve weights
    if method == "active_set":
        return _solve_active_set(A, M, w, max_iter, tol)
    if method != "newton":
        raise InvalidInputError(f"unknown method {method!r}")

    activations = np.zeros((n_frames, n))
    iterations = 0
    newton_iter = min(max_iter, _NEWTON_ITER)
    if n_frames and n:
        pattern = (A != 0).any(axis=0)
        for joints, muscles in _blocks(pattern):
            pat = _Pattern(pattern[np.ix_(joints, muscles)])
            rows, cols = joints[pat.nz_j], muscles[pat.nz_i]
            # chunks of frames keep the work arrays small (cache-resident, no page faults)
            for c0 in range(0, n_frames, _CHUNK):
                c1 = min(c0 + _CHUNK, n_frames)
                a_blk, it = _dual_newton(
                    pat, A[c0:c1, rows, cols], M[c0:c1, joints], r0[joints] ** 2, newton_iter
                )
                activations[c0:c1, muscles] = a_blk
                iterations = max(iterations, it)
    reserves = M - np.einsum("kji,ki->kj", A, activations)
    converged = _kkt_ok(A, M, w, activations, reserves, tol)
    if not converged.all() and max_iter > newton_iter:
        # rare hard frames (many saturated muscles, where the damped Newton steps get short):
        # solve them again with the primal active-set method, which has its own budget
        bad = np.flatnonzero(~converged)
        fin = _solve_active_set(A[bad], M[bad], w, max_iter, tol)
        activations[bad] = fin.activations
        reserves[bad] = fin.reserves_nm
        converged[bad] = _kkt_ok(A[bad], M[bad], w, fin.activations, fin.reserves_nm, tol)
        iterations += fin.iterations
    return StaticOptResult(activations, reserves, converged, iterations)


#: Frames solved together (vector length of the batched steps).
_CHUNK = 1024
#: Newton iterations before a frame is handed to the active-set method.
_NEWTON_ITER = 12


def _blocks(pattern: np.ndarray):
    """Independent sub-problems: connected components of the joint-muscle coupling graph.

    Two joints (muscles) are in one block when a chain of nonzero gains (in any frame) links
    them; reserves are separable, so the blocks are independent problems. Joints no muscle
    crosses need no solve (their reserves take the whole moment), nor do muscles that cross no
    joint (they stay off). ``pattern`` is (n_joints, n_muscles): where any frame's gain is
    nonzero. Yields ``(joints, muscles)`` index arrays.
    """
    n_joints, n = pattern.shape
    parent = list(range(n_joints + n))  # union-find over joints then muscles

    def find(u: int) -> int:
        while parent[u] != u:
            parent[u] = parent[parent[u]]
            u = parent[u]
        return u

    for j, i in zip(*np.nonzero(pattern), strict=True):
        ru, rv = find(int(j)), find(n_joints + int(i))
        if ru != rv:
            parent[ru] = rv
    groups: dict[int, tuple[list[int], list[int]]] = {}
    for u in range(n_joints + n):
        js, ms = groups.setdefault(find(u), ([], []))
        (js if u < n_joints else ms).append(u if u < n_joints else u - n_joints)
    for js, ms in groups.values():
        if js and ms:
            yield np.array(js), np.array(ms)


def _kkt_ok(A, M, w, a, r, tol) -> np.ndarray:
    """Frames whose activations meet the KKT conditions (projected gradient within ``tol``)."""
    Wr = r * w
    grad = a - np.einsum("kji,kj->ki", A, Wr)  # gradient / 2 of the cost in a
    g = np.einsum("kji,kj->ki", A, M * w)
    # rounding of the moment balance, in the same units, is part of the tolerance
    scale = tol * (1.0 + np.abs(g) + np.abs(g - a + grad))  # |A'W M| + |A'W A a|
    proj = a - np.clip(a - grad, 0.0, 1.0)
    inside = (a >= 0.0) & (a <= 1.0)
    return (inside & (np.abs(proj) <= scale)).all(axis=1)


class _Pattern:
    """Sparse index structures of one block (nonzero pattern of the gains over all frames).

    Frames are kept on the last axis of every array, so each step below is a vector operation
    over the frames; the segment sums are sparse 0/1 matrix products.
    """

    def __init__(self, pattern: np.ndarray):
        m, n = pattern.shape
        self.m, self.n = m, n
        # nonzeros in muscle-major order
        ii, jj = np.nonzero(pattern.T)
        self.nz_i, self.nz_j = ii, jj
        nnz = ii.size
        pos = -np.ones((n, m), dtype=np.int64)
        pos[ii, jj] = np.arange(nnz)
        self.sum_by_muscle = sp.csr_matrix((np.ones(nnz), (ii, np.arange(nnz))), shape=(n, nnz))
        self.sum_by_joint = sp.csr_matrix((np.ones(nnz), (jj, np.arange(nnz))), shape=(m, nnz))
        # products A[j, i] A[l, i], j <= l, of every muscle: the terms of A_F A_F^T
        ta, tb, ti, tp = [], [], [], []
        for i in range(n):
            js = jj[ii == i]
            for x, j in enumerate(js):
                for k in js[x:]:
                    ta.append(pos[i, j])
                    tb.append(pos[i, k])
                    ti.append(i)
                    tp.append(j * m + k)
        tp = np.array(tp, dtype=np.int64)
        pairs, slot = np.unique(tp, return_inverse=True)
        self.t_a, self.t_b, self.t_i = np.array(ta), np.array(tb), np.array(ti)
        self.sum_by_pair = sp.csr_matrix(
            (np.ones(tp.size), (slot, np.arange(tp.size))), shape=(pairs.size, tp.size)
        )
        # lower triangle of the (m, m) matrix from the pair sums; npairs = a zero row
        full = np.full((m, m), pairs.size, dtype=np.int64)
        pj, pl = pairs // m, pairs % m
        full[pl, pj] = np.arange(pairs.size)
        full[pj, pl] = np.arange(pairs.size)
        self.pair_of = full


def _dual_newton(pat: _Pattern, A_nz: np.ndarray, M: np.ndarray, w_inv: np.ndarray, max_iter: int):
    """One block, all frames: maximise the (concave, piecewise quadratic) dual.

    With ``y = W r`` the multipliers of the moment balance, the optimal activations are
    ``a = clip(A' y, 0, 1)`` and ``y`` maximises
    ``phi(y) = y'M - y'W^-1 y / 2 - sum_i psi(A_i' y)``, ``psi(s) = int_0^s clip(t, 0, 1) dt``.
    A Newton step with the current free set ``F`` (``0 < A_i' y < 1``) and saturated set ``U``
    solves ``(W^-1 + A_F A_F') y = M - A_U 1`` (joint-space, n_joints x n_joints, positive
    definite); it is exact once the sets stop changing, which ends the frame. Steps that change
    the sets are damped by an Armijo backtracking on ``phi`` (global convergence).

    Args: the block's pattern, A_nz (frames, nnz) its nonzero gains (in ``pat`` order),
    M (frames, m), w_inv (m,) = r0^2.
    Returns: activations (frames, n) and the iterations used.
    """
    K = A_nz.shape[0]
    n = pat.n
    # frames last: every step is a vector operation over the frames of the chunk
    Anz = np.ascontiguousarray(A_nz.T)  # (nnz, K)
    Q = Anz[pat.t_a] * Anz[pat.t_b]  # (T, K): the terms of A_F A_F'
    Mk = np.ascontiguousarray(M.T)  # (m, K)
    wi = w_inv[:, None]
    ids = np.arange(K)
    out = np.zeros((K, n))
    free = up = y = s = None
    it = 0
    while ids.size and it < max_iter:
        it += 1
        # Newton point of the current sets (the first: all muscles free)
        if free is None:
            Gp = pat.sum_by_pair @ Q
            rhs = Mk
        else:
            Gp = pat.sum_by_pair @ (Q * np.take(free, pat.t_i, axis=0))
            rhs = Mk - pat.sum_by_joint @ (Anz * np.take(up, pat.nz_i, axis=0))
        yn = _chol_solve(Gp, pat.pair_of, w_inv, rhs)
        sn = pat.sum_by_muscle @ (Anz * np.take(yn, pat.nz_j, axis=0))
        nfree = (sn > 0.0) & (sn < 1.0)
        nup = sn >= 1.0
        if free is None:
            done = nfree.all(axis=0)
        else:
            done = (nfree == free).all(axis=0) & (nup == up).all(axis=0)
            if not done.all():
                # damp the steps that change the sets: Armijo on phi along y -> yn
                d, q = yn - y, sn - s
                p0 = _phi(y, s, Mk, wi)
                slope = (d * (Mk - wi * y)).sum(0) - (q * np.clip(s, 0.0, 1.0)).sum(0)
                slack = 1e-12 * (1.0 + np.abs(p0))
                bad = ~done & (_phi(yn, sn, Mk, wi) < p0 + 1e-4 * slope - slack)
                if bad.any():
                    b = np.flatnonzero(bad)
                    y0b, s0b = np.take(y, b, axis=1), np.take(s, b, axis=1)
                    db, qb, Mb = (
                        np.take(d, b, axis=1),
                        np.take(q, b, axis=1),
                        np.take(Mk, b, axis=1),
                    )
                    p0b, gb, eb = p0[b], slope[b], slack[b]
                    tb = np.ones(b.size)
                    still = np.ones(b.size, dtype=bool)
                    for _ in range(40):
                        tb = np.where(still, 0.5 * tb, tb)
                        pt = _phi(y0b + tb * db, s0b + tb * qb, Mb, wi)
                        still &= pt < p0b + 1e-4 * tb * gb - eb
                        if not still.any():
                            break
                    yn[:, b] = y0b + tb * db
                    sn[:, b] = s0b + tb * qb
                    nfree[:, b] = (sn[:, b] > 0.0) & (sn[:, b] < 1.0)
                    nup[:, b] = sn[:, b] >= 1.0
        if done.any():
            out[ids[done]] = np.clip(np.compress(done, sn, axis=1), 0.0, 1.0).T
            keep = ~done
            ids = ids[keep]
            if not ids.size:
                break
            Anz, Q, Mk = (np.compress(keep, x, axis=1) for x in (Anz, Q, Mk))
            yn, sn, nfree, nup = (np.compress(keep, x, axis=1) for x in (yn, sn, nfree, nup))
        y, s, free, up = yn, sn, nfree, nup
    if ids.size and s is not None:  # not converged within max_iter: the last iterate
        out[ids] = np.clip(s, 0.0, 1.0).T
    return out, it


def _phi(y, s, M, w_inv):
    """The dual objective (frames last)."""
    c = np.clip(s, 0.0, 1.0)
    return (y * (M - 0.5 * w_inv * y)).sum(0) - (c * (s - 0.5 * c)).sum(0)


def _chol_solve(Gp: np.ndarray, pair_of: np.ndarray, w_inv: np.ndarray, b: np.ndarray):
    """Solve ``(diag(w_inv) + G) y = b`` for every frame (frames last) by Cholesky.

    ``Gp`` holds the distinct entries of the symmetric ``G`` (one row per joint pair), indexed by
    ``pair_of``; only the lower triangle is factorised (in place), one frame per vector lane.
    """
    m = b.shape[0]
    Gz = np.concatenate([Gp, np.zeros((1, Gp.shape[1]))])
    L = Gz[pair_of]  # (m, m, K)
    L[np.arange(m), np.arange(m)] += w_inv[:, None]
    z = np.array(b, dtype=float)
    tiny = 1e-300
    # left-looking: column j of L from the columns before it, then forward substitution
    for j in range(m):
        v = L[j:, j]
        if j:
            v -= np.einsum("ikK,kK->iK", L[j:, :j], L[j, :j])
        d = np.sqrt(np.maximum(v[0], tiny))
        v[0] = d
        v[1:] /= d
        z[j] /= d
        if j + 1 < m:
            z[j + 1 :] -= v[1:] * z[j]
    for j in range(m - 1, -1, -1):
        z[j] /= L[j, j]
        if j:
            z[:j] -= L[j, :j] * z[j]
    return z


def _solve_active_set(
    A: np.ndarray,
    M: np.ndarray,
    w: np.ndarray,
    max_iter: int,
    tol: float,
    start: np.ndarray | None = None,
) -> StaticOptResult:
    """The original primal active-set method on the full problem (one bound change per
    iteration); kept as the reference of the fast path (``method="active_set"``)."""
    n_frames, n_joints, n = A.shape
    # cost  a'a + (M - A a)' W (M - A a)  ->  gradient/2 = H a - g
    AtW = np.transpose(A, (0, 2, 1)) * w[None, None, :]
    H = np.eye(n)[None] + AtW @ A
    g = np.einsum("kij,kj->ki", AtW, M)
    H = 0.5 * (H + np.transpose(H, (0, 2, 1)))

    # Warm start: the unconstrained minimiser, clipped; its clipped variables start at bounds.
    # (or from ``start``, feasible activations whose bound variables start at their bounds)
    x0 = np.linalg.solve(H, g[..., None])[..., 0] if start is None else start
    lower = x0 <= 0.0 if start is not None else x0 < 0.0  # at a = 0
    upper = x0 >= 1.0 if start is not None else x0 > 1.0  # at a = 1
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
