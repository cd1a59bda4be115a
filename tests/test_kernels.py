"""The compiled kernels of the human's computed torque against numpy and LAPACK (issue 15).

Random systems of the trial's sizes; the closed-loop comparison (every tick of a lift) is
tests/test_speed_exact.py's ``test_compiled_human_control_is_the_numpy_one``.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exolift.experiments.trial import kernels


def _spd(rng, n: int, cond: float = 1e3) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return (q * np.geomspace(1.0, 1.0 / cond, n)) @ q.T


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 30), seed=st.integers(0, 2**32 - 1))
def test_cholesky_solve_is_lapacks(n, seed):
    rng = np.random.default_rng(seed)
    a = _spd(rng, n)
    b = rng.normal(size=n)
    x = b.copy()
    assert kernels.chol_solve(a.copy(), x, n)
    want = np.linalg.solve(a, b)
    assert np.allclose(x, want, rtol=1e-9, atol=1e-9 * np.abs(want).max())
    assert np.allclose(a @ x, b, atol=1e-9 * np.abs(b).max())  # the residual itself


@pytest.mark.parametrize(
    "a",
    [
        np.diag([1.0, -1.0, 2.0]),  # indefinite
        np.array([[1.0, 2.0], [2.0, 1.0]]),  # indefinite, positive diagonal
        np.zeros((2, 2)),  # singular
        np.array([[np.nan, 0.0], [0.0, 1.0]]),
    ],
)
def test_cholesky_solve_refuses_what_is_not_positive_definite(a):
    n = a.shape[0]
    assert not kernels.chol_solve(a.copy(), np.ones(n), n)


def test_cholesky_solve_uses_only_the_leading_block():
    rng = np.random.default_rng(3)
    a = np.full((6, 6), np.nan)
    a[:4, :4] = _spd(rng, 4)
    b = np.r_[rng.normal(size=4), np.nan, np.nan]
    x = b.copy()
    assert kernels.chol_solve(a.copy(), x, 4)
    assert np.allclose(x[:4], np.linalg.solve(a[:4, :4], b[:4]))


def _followers_numpy(sol, rhs, o, hv, jac, nr, nv, efc_r, aref, a_full):
    j = jac[: nr * nv].reshape(nr, nv)
    jo, minv_jt, minv_tau = rhs[1:, o], sol[1:, o], sol[0, o]
    a_mat = jo @ minv_jt.T + np.diag(efc_r[:nr])
    b = aref[:nr] - j[:, hv] @ a_full[hv] - jo @ minv_tau
    out = a_full.copy()
    out[o] = minv_tau + minv_jt.T @ np.linalg.solve(a_mat, b)
    return out


@pytest.mark.parametrize("seed", range(5))
def test_followers_solve_is_the_numpy_formula(seed):
    rng = np.random.default_rng(seed)
    nv, nr = 47, 27
    o = np.arange(26, 47)
    hv = np.arange(26)
    # a symmetric positive definite inverse mass matrix on the followers' block, and the
    # constraint rows' Jacobian: sol = M^-1 rhs as mj_solveM would give
    minv = _spd(rng, o.size, 1e2)
    jac = rng.normal(size=(nr + 3) * nv)  # longer than nr rows: the kernel reads nr of them
    mask = np.zeros(nv)
    mask[o] = 1.0
    rhs = np.zeros((1 + nr, nv))
    passive, bias, ctrl = rng.normal(size=nv), rng.normal(size=nv), rng.normal(size=4)
    act, act_dof, gear = np.array([1, 3]), np.array([30, 33]), np.array([3.6, 1.0])
    kernels.followers_rhs(rhs, o, passive, bias, act, act_dof, gear, ctrl, jac, nr, nv, mask)
    tau_o = np.zeros(nv)
    tau_o[o] = passive[o] - bias[o]
    tau_o[act_dof] += gear * ctrl[act]
    assert np.array_equal(rhs[0], tau_o)
    assert np.array_equal(rhs[1:], jac[: nr * nv].reshape(nr, nv) * mask)
    sol = np.zeros_like(rhs)
    sol[:, o] = rhs[:, o] @ minv
    efc_r = rng.uniform(1e-3, 1e-1, nr + 3)
    aref = rng.normal(size=nr + 3)
    a_full = rng.normal(size=nv)
    want = _followers_numpy(sol, rhs, o, hv, jac, nr, nv, efc_r, aref, a_full)
    got = a_full.copy()
    a_mat, b = np.zeros((nr, nr)), np.zeros(nr)
    assert kernels.followers_solve(sol, rhs, o, hv, jac, nr, nv, efc_r, aref, got, a_mat, b)
    assert np.array_equal(got[hv], a_full[hv])  # the human's accelerations are prescribed
    assert np.allclose(got, want, rtol=1e-10, atol=1e-10 * np.abs(want).max())
    # the constraint rows' accelerations are the reference ones, up to the softness R f
    f = b
    j = jac[: nr * nv].reshape(nr, nv)
    assert np.allclose(j @ got, aref[:nr] - efc_r[:nr] * f, atol=1e-9 * np.abs(aref).max())


def _finish(rng, planted, n_j=20, nv=47):
    args = dict(
        tau=np.zeros(nv),
        qfrc_inverse=rng.normal(scale=50.0, size=nv),
        jfeet=rng.normal(size=(12, nv)),
        wscale=np.tile(np.r_[np.ones(3), np.full(3, 0.05)], 2),
        hv=np.arange(26),
        jv=np.arange(6, 26),
        lim=rng.uniform(20.0, 80.0, n_j),
        res_idx=np.arange(n_j)[::-1].copy(),
        passive=float(rng.normal(scale=10.0)),
    )
    ctrl, residual, applied = np.zeros(25), np.zeros(6), np.zeros(nv)
    ok = kernels.finish_control(
        args["tau"], args["qfrc_inverse"], planted, args["jfeet"], 0, args["wscale"],
        np.zeros((12, 6)), np.zeros((6, 6)), np.zeros(12), np.zeros(6), args["hv"],
        args["jv"], 0, args["passive"], args["lim"], args["res_idx"], ctrl, residual, applied,
    )  # fmt: skip
    return ok, args, ctrl, residual, applied


@pytest.mark.parametrize("planted", [True, False])
def test_finish_control_is_the_least_norm_ground_wrench_and_the_limits(planted):
    rng = np.random.default_rng(11)
    ok, a, ctrl, residual, applied = _finish(rng, planted)
    assert ok
    tau = a["qfrc_inverse"].copy()
    if planted:
        # weighted least norm: W = S A^T (A A^T)^-1 r, A = (J_root S)^T; then J_h^T W off
        s = a["wscale"]
        amat = a["jfeet"][:, :6].T * s
        w = s * (amat.T @ np.linalg.solve(amat @ amat.T, tau[:6]))
        assert np.allclose(a["jfeet"][:, :6].T @ w, tau[:6])  # the ground takes the wrench
        tau[a["hv"]] -= a["jfeet"][:, a["hv"]].T @ w
    tj = tau[a["jv"]]
    tj[0] += a["passive"]
    want = np.clip(tj, -a["lim"], a["lim"])
    assert (np.abs(tj) > a["lim"]).any()  # some limits are hit: the clip is exercised
    assert np.allclose(ctrl[a["res_idx"]], want, rtol=1e-10, atol=1e-9)
    assert np.allclose(residual, tau[:6], atol=1e-9 * max(1.0, np.abs(tau[:6]).max()))
    assert np.array_equal(applied[:6], residual) and not applied[6:].any()
    if planted:
        assert np.abs(residual).max() < 1e-9 * np.abs(a["qfrc_inverse"]).max()


def test_finish_control_reports_a_rank_lost_sole_jacobian_and_keeps_nan():
    rng = np.random.default_rng(5)
    nv = 47
    tau, qfrc = np.zeros(nv), rng.normal(size=nv)
    ws = np.ones(12)
    jfeet = np.zeros((12, nv))  # no root columns: A A^T = 0
    bufs = (np.zeros((12, 6)), np.zeros((6, 6)), np.zeros(12), np.zeros(6))
    hv, jv, lim, res = np.arange(26), np.arange(6, 26), np.full(20, 10.0), np.arange(20)
    ctrl, residual, applied = np.zeros(20), np.zeros(6), np.zeros(nv)
    args = (hv, jv, 0, 0.0, lim, res, ctrl, residual, applied)
    assert not kernels.finish_control(tau, qfrc, True, jfeet, 0, ws, *bufs, *args)
    qfrc[10] = np.nan  # a non-finite torque is passed on (the guards then report it)
    assert kernels.finish_control(tau, qfrc, False, jfeet, 0, ws, *bufs, *args)
    assert np.isnan(ctrl[4]) and np.isfinite(np.delete(ctrl, 4)).all()


def test_solve_batch_pivots_and_refuses_a_singular_system():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(3, 6, 6))
    a[1, 0, 0] = 0.0  # a zero leading pivot: only partial pivoting solves it
    a[1, 3, :] = a[1, 3, :] * 1e-8  # and a badly scaled row
    b = rng.normal(size=(3, 6))
    x = np.zeros((3, 6))
    assert kernels.solve_batch(a, b, 3, x)
    for s in range(3):
        assert np.allclose(a[s] @ x[s], b[s], atol=1e-9)
        assert np.allclose(x[s], np.linalg.solve(a[s], b[s]), rtol=1e-8)
    a[2, :, 4] = a[2, :, 1]  # two equal columns
    a[2, :, 4] -= a[2, :, 1]  # ... now a zero column: exactly singular
    assert not kernels.solve_batch(a, b, 3, x)
    assert kernels.solve_batch(a, b, 2, x)  # only the first n systems are read
