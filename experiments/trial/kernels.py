"""Compiled kernels of the human's computed torque (numba), called at every control tick.

The human's drive at 1 kHz is a few dozen small array operations per tick (errors, the
followers' constraint system, the ground wrench split, the actuator limits); as numpy calls
each costs ~1-2 us of interpreter and dispatch overhead for a few hundred flops. These kernels
do the same arithmetic in one compiled call each, on the drive's preallocated buffers:

- :func:`desired_acc`: the tracking errors and ``a_des = qdd_ref + Kp e + Kd ed``;
- :func:`followers_rhs` / :func:`followers_solve`: the followers' right-hand sides for
  ``mj_solveM`` and, after it, their soft-constraint forces and accelerations;
- :func:`finish_control`: the ground wrench over the planted soles, the joint actuators'
  controls within their limits, the root's residual;
- :func:`solve_batch`: the recorder's hand and coupling wrench systems (6 x 6 each).

Elementwise operations are done in the same order as the numpy code they replace (bitwise the
same); the dot products and the Cholesky solves sum in index order, which differs from BLAS's
blocked order in the last bits (``tests/test_kernels.py`` checks them against numpy and LAPACK
on random systems, ``tests/test_speed_exact.py`` the drive against its numpy path from the same
state at every tick of a lift: 2e-11 relative at most). No fast-math: IEEE arithmetic, the
same on every machine. Compiled once and cached on disk (numba's ``cache=True``, beside this
file or in ``NUMBA_CACHE_DIR``).
"""

from __future__ import annotations

import numba
import numpy as np

_jit = numba.njit(cache=True, nogil=True, boundscheck=False)


@_jit
def chol_solve(a, b, n):
    """Solve ``a[:n, :n] x = b[:n]`` for symmetric positive definite ``a`` in place (``a``'s
    lower triangle becomes its Cholesky factor, ``b`` the solution). False when a pivot is not
    positive (the matrix is not positive definite; ``a`` and ``b`` are then undefined)."""
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            s -= a[j, k] * a[j, k]
        if not s > 0.0:  # also catches NaN
            return False
        djj = np.sqrt(s)
        a[j, j] = djj
        for i in range(j + 1, n):
            s = a[i, j]
            for k in range(j):
                s -= a[i, k] * a[j, k]
            a[i, j] = s / djj
    for i in range(n):  # L y = b
        s = b[i]
        for k in range(i):
            s -= a[i, k] * b[k]
        b[i] = s / a[i, i]
    for i in range(n - 1, -1, -1):  # L^T x = y
        s = b[i]
        for k in range(i + 1, n):
            s -= a[k, i] * b[k]
        b[i] = s / a[i, i]
    return True


@_jit
def desired_acc(q_ref, v_ref, acc_ref, qpos, qvel, root_q, jq, hv, e, kp, kd, qacc_prev, a_full):
    """Tracking errors into ``e`` (root position, then joints; ``e[3:6]`` already holds the
    root's rotation error from ``mju_subQuat``) and the desired accelerations: ``a_full`` is
    the previous step's ``qacc`` with the human's dofs ``hv`` replaced by
    ``(acc_ref + e kp) + (v_ref - qvel) kd``."""
    for i in range(3):
        e[i] = q_ref[i] - qpos[root_q + i]
    for i in range(jq.size):
        e[6 + i] = q_ref[7 + i] - qpos[jq[i]]
    for i in range(a_full.size):
        a_full[i] = qacc_prev[i]
    for i in range(hv.size):
        ed = v_ref[i] - qvel[hv[i]]
        a_full[hv[i]] = (acc_ref[i] + e[i] * kp) + ed * kd


@_jit
def followers_rhs(rhs, o, passive, bias, act, act_dof, act_gear, ctrl, jac, nr, nv, mask):
    """The right-hand sides of the followers' ``mj_solveM``: row 0 their own forces
    ``tau_o`` (passive minus bias on the followers' dofs, plus the exoskeleton's actuators),
    rows ``1..nr`` the constraint Jacobian's rows (``jac``, flat, row-major ``nr x nv``)
    restricted to the followers' columns (``mask`` 1.0 there, 0.0 elsewhere)."""
    for c in range(nv):
        rhs[0, c] = 0.0
    for k in range(o.size):
        i = o[k]
        rhs[0, i] = passive[i] - bias[i]
    for k in range(act.size):
        rhs[0, act_dof[k]] += act_gear[k] * ctrl[act[k]]
    for r in range(nr):
        for c in range(nv):
            rhs[1 + r, c] = jac[r * nv + c] * mask[c]


@_jit
def followers_solve(sol, rhs, o, hv, jac, nr, nv, efc_r, efc_aref, a_full, a_mat, b):
    """The followers' constraint forces and accelerations after ``mj_solveM`` (``sol`` =
    ``M^-1 rhs``): ``(J_o M_oo^-1 J_o^T + R) f = aref - J_h a_h - J_o M_oo^-1 tau_o`` by
    Cholesky, then ``a_o = M_oo^-1 tau_o + M_oo^-1 J_o^T f`` into ``a_full``. False when the
    system is not positive definite."""
    no = o.size
    for r in range(nr):
        for s in range(r + 1):
            acc = 0.0
            for k in range(no):
                acc += rhs[1 + r, o[k]] * sol[1 + s, o[k]]
            a_mat[r, s] = acc
            a_mat[s, r] = acc
    for r in range(nr):
        a_mat[r, r] += efc_r[r]
    for r in range(nr):
        jh_a = 0.0
        for k in range(hv.size):
            jh_a += jac[r * nv + hv[k]] * a_full[hv[k]]
        jo_m = 0.0
        for k in range(no):
            jo_m += rhs[1 + r, o[k]] * sol[0, o[k]]
        b[r] = (efc_aref[r] - jh_a) - jo_m
    if not chol_solve(a_mat, b, nr):
        return False
    for k in range(no):
        acc = 0.0
        for r in range(nr):
            acc += sol[1 + r, o[k]] * b[r]
        a_full[o[k]] = sol[0, o[k]] + acc
    return True


@_jit
def finish_control(
    tau, qfrc_inverse, planted, jfeet, rv0, wscale, ga_t, gaat, gw, yv, hv, jv, l5, passive,
    lim, res_idx, ctrl, residual, qfrc_applied,
):  # fmt: skip
    """From the inverse dynamics' ``qfrc_inverse`` to the controls.

    ``planted``: the root's wrench (``tau``'s 6 root rows from ``rv0``) goes to the ground at
    the soles (``jfeet``, the two soles' 6 x nv Jacobians stacked): the weighted least-norm
    sole wrenches ``W = S A^T (A A^T)^-1 r`` with ``A = (J_root S)^T``, ``S = diag(wscale)``,
    and ``J_h^T W`` comes off the human's dofs. Then the joint torques (``jv``) plus the
    passive lumbar moment on joint ``l5``, clipped to ``+-lim``, are the reserves' controls
    (``ctrl[res_idx]``; also left in ``tau``), and the root rows are the residual, applied to
    the root (``qfrc_applied``). False when the soles' Jacobian lost its rank."""
    for i in range(tau.size):
        tau[i] = qfrc_inverse[i]
    if planted:
        nr = jfeet.shape[0]
        for r in range(nr):
            for c in range(6):
                ga_t[r, c] = jfeet[r, rv0 + c] * wscale[r]
        for i in range(6):
            for j in range(i + 1):
                acc = 0.0
                for r in range(nr):
                    acc += ga_t[r, i] * ga_t[r, j]
                gaat[i, j] = acc
                gaat[j, i] = acc
        for i in range(6):
            yv[i] = tau[rv0 + i]
        if not chol_solve(gaat, yv, 6):
            return False
        for r in range(nr):
            acc = 0.0
            for i in range(6):
                acc += ga_t[r, i] * yv[i]
            gw[r] = acc * wscale[r]
        for k in range(hv.size):
            acc = 0.0
            for r in range(nr):
                acc += jfeet[r, hv[k]] * gw[r]
            tau[hv[k]] -= acc
    for i in range(jv.size):
        t = tau[jv[i]]
        if i == l5:
            t += passive
        if t < -lim[i]:  # np.clip's order: the lower bound, then the upper; NaN stays NaN
            t = -lim[i]
        if t > lim[i]:
            t = lim[i]
        tau[jv[i]] = t
        ctrl[res_idx[i]] = t
    for i in range(6):
        residual[i] = tau[rv0 + i]
        qfrc_applied[rv0 + i] = tau[rv0 + i]
    return True


@_jit
def solve_batch(a, b, n, x):
    """Solve the ``n`` square systems ``a[s] x[s] = b[s]`` (``a``: (>= n, m, m), ``b``: (>= n,
    m)) by Gaussian elimination with partial pivoting (LAPACK ``dgesv``'s method) on copies:
    the solutions into ``x[:n]``. False when a system is singular (an exactly zero pivot)."""
    m = a.shape[1]
    lu = np.empty((m, m))
    y = np.empty(m)
    for s in range(n):
        for i in range(m):
            y[i] = b[s, i]
            for j in range(m):
                lu[i, j] = a[s, i, j]
        for k in range(m):
            p = k
            big = abs(lu[k, k])
            for i in range(k + 1, m):
                v = abs(lu[i, k])
                if v > big:
                    big, p = v, i
            if big == 0.0 or not big == big:  # singular, or NaN
                return False
            if p != k:
                for j in range(m):
                    lu[k, j], lu[p, j] = lu[p, j], lu[k, j]
                y[k], y[p] = y[p], y[k]
            inv = 1.0 / lu[k, k]
            for i in range(k + 1, m):
                f = lu[i, k] * inv
                if f != 0.0:
                    for j in range(k + 1, m):
                        lu[i, j] -= f * lu[k, j]
                    y[i] -= f * y[k]
        for i in range(m - 1, -1, -1):
            acc = y[i]
            for j in range(i + 1, m):
                acc -= lu[i, j] * x[s, j]
            x[s, i] = acc / lu[i, i]
    return True
