"""Static optimisation against closed forms and an independent bounded least-squares solver."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from exolift.experiments.biomechanics.static_opt import solve


def _reference(A: np.ndarray, M: np.ndarray, r0: float) -> np.ndarray:
    """Same problem as one bounded linear least-squares problem, solved by scipy (per frame)."""
    n_joints, n = A.shape
    D = np.eye(n_joints) / r0
    lhs = np.vstack([np.eye(n), D @ A])
    rhs = np.concatenate([np.zeros(n), D @ M])
    return lsq_linear(lhs, rhs, bounds=(0.0, 1.0), method="bvls", tol=1e-12).x


def test_two_muscle_closed_form():
    """One joint, two agonists, no bound active: a_i = g_i M / (sum g^2) (least norm)."""
    g = np.array([[[40.0, 20.0]]])  # Nm at full activation
    M = np.array([[30.0]])
    res = solve(g, M, reserve_scale_nm=1e-3)
    expected = g[0, 0] * 30.0 / (g[0, 0] @ g[0, 0])
    np.testing.assert_allclose(res.activations[0], expected, rtol=1e-5)
    assert res.converged.all()
    assert abs(res.reserves_nm[0, 0]) < 1e-3


def test_antagonist_stays_off():
    g = np.array([[[50.0, -30.0]]])
    res = solve(g, np.array([[20.0]]), reserve_scale_nm=1e-3)
    assert res.activations[0, 1] == 0.0
    assert res.activations[0, 0] == pytest.approx(20.0 / 50.0, rel=1e-5)


def test_saturation_hands_the_rest_to_the_reserve():
    g = np.array([[[40.0, 20.0]]])
    res = solve(g, np.array([[100.0]]), reserve_scale_nm=1e-2)
    np.testing.assert_allclose(res.activations[0], [1.0, 1.0], atol=1e-9)
    assert res.reserves_nm[0, 0] == pytest.approx(40.0, abs=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_bounded_least_squares_on_random_problems(seed):
    rng = np.random.default_rng(seed)
    frames, joints, muscles = 40, 5, 12
    A = rng.normal(0, 30.0, (frames, joints, muscles))
    M = rng.normal(0, 60.0, (frames, joints))
    r0 = 5.0
    res = solve(A, M, reserve_scale_nm=r0)
    assert res.converged.all()
    assert (res.activations >= 0).all() and (res.activations <= 1).all()
    for k in range(frames):
        ref = _reference(A[k], M[k], r0)
        np.testing.assert_allclose(res.activations[k], ref, atol=1e-6)


def test_muscles_reproduce_the_moments_when_strong_enough():
    rng = np.random.default_rng(3)
    frames, joints, muscles = 200, 4, 16
    A = np.abs(rng.normal(0, 50.0, (frames, joints, muscles))) * rng.choice(
        [-1, 1], (1, joints, muscles)
    )
    a_true = rng.uniform(0.0, 0.4, (frames, muscles))
    M = np.einsum("kji,ki->kj", A, a_true)
    res = solve(A, M, reserve_scale_nm=0.01)
    produced = res.muscle_moments_nm(A)
    # within 0.1 % of the moment scale; reserves negligible
    assert np.abs(produced - M).max() < 1e-3 * np.abs(M).max()
    np.testing.assert_allclose(produced + res.reserves_nm, M, atol=1e-9)
    # the minimum-effort solution costs no more than the activations that made the moments
    assert ((res.activations**2).sum(1) <= (a_true**2).sum(1) + 1e-6).all()


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="frames, joints, muscles"):
        solve(np.zeros((3, 2)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="finite"):
        solve(np.full((1, 1, 2), np.nan), np.zeros((1, 1)))


# --- the fast path (dual Newton on independent blocks) against references -------------------


def _reference_w(A: np.ndarray, M: np.ndarray, r0: np.ndarray) -> np.ndarray:
    """As ``_reference`` with one reserve scale per joint."""
    n_joints, n = A.shape
    D = np.diag(1.0 / np.broadcast_to(r0, (n_joints,)))
    lhs = np.vstack([np.eye(n), D @ A])
    rhs = np.concatenate([np.zeros(n), D @ M])
    return lsq_linear(lhs, rhs, bounds=(0.0, 1.0), method="bvls", tol=1e-12).x


def _assert_matches_bvls(A, M, r0, res, atol=1e-7):
    assert res.converged.all()
    assert (res.activations >= 0).all() and (res.activations <= 1).all()
    np.testing.assert_allclose(res.muscle_moments_nm(A) + res.reserves_nm, M, atol=1e-8)
    for k in range(A.shape[0]):
        ref = _reference_w(A[k], M[k], r0)
        np.testing.assert_allclose(res.activations[k], ref, atol=atol, err_msg=f"frame {k}")


def _human_like(rng, frames, *, scale=1.0):
    """Block pattern like the human's: 3 L5/S1 dofs, two legs of hip (3), knee, ankle, and
    4 joints no muscle crosses; 34 muscles, biarticulars over hip+knee and knee+ankle."""
    joints, muscles = 17, 34
    mask = np.zeros((joints, muscles), dtype=bool)
    mask[0:3, 0:10] = rng.random((3, 10)) < 0.7  # trunk muscles on L5/S1
    mask[0, 0:10] = True
    for leg in range(2):
        j0, m0 = 3 + 5 * leg, 10 + 12 * leg
        hip, knee, ankle = slice(j0, j0 + 3), j0 + 3, j0 + 4
        mask[hip, m0 : m0 + 6] = rng.random((3, 6)) < 0.6  # uniarticular hip
        mask[j0, m0 : m0 + 6] = True
        mask[knee, m0 + 6 : m0 + 8] = True  # vasti
        mask[hip, m0 + 8] = True  # hamstrings: hip + knee
        mask[knee, m0 + 8] = True
        mask[j0, m0 + 9] = mask[knee, m0 + 9] = True  # rectus femoris
        mask[knee, m0 + 10] = mask[ankle, m0 + 10] = True  # gastrocnemius
        mask[ankle, m0 + 11] = True  # soleus
    sign = rng.choice([-1.0, 1.0], (1, joints, muscles))
    A = np.abs(rng.normal(0, 60.0, (frames, joints, muscles))) * sign * mask
    M = scale * np.einsum("kji,ki->kj", A, rng.uniform(0, 0.6, (frames, muscles)))
    M[:, 13:] = rng.normal(0, 5.0, (frames, 4))  # joints without muscles
    return A, M


def _benchmark_like(rng, frames, *, scale=1.0):
    joints, muscles = 17, 34
    sign = rng.choice([-1.0, 1.0], (1, joints, muscles))
    sparse = rng.random((1, joints, muscles)) < 0.25
    A = np.abs(rng.normal(0, 60.0, (frames, joints, muscles))) * sign * sparse
    M = scale * np.einsum("kji,ki->kj", A, rng.uniform(0, 0.6, (frames, muscles)))
    return A, M


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("scale", [1.0, 3.0])  # 3: moments beyond the muscles -> reserves
@pytest.mark.parametrize("kind", ["human", "benchmark"])
def test_fast_path_matches_bvls(seed, scale, kind):
    rng = np.random.default_rng(10 + seed)
    make = _human_like if kind == "human" else _benchmark_like
    A, M = make(rng, 60, scale=scale)
    r0 = 1.0
    res = solve(A, M, reserve_scale_nm=r0)
    _assert_matches_bvls(A, M, r0, res)
    if scale > 1:
        sat = res.activations > 1 - 1e-9
        assert sat.any() and (np.abs(res.reserves_nm) > 1.0).any()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fast_path_matches_bvls_dense_saturating(seed):
    """Dense gains of mixed sign, large moments, per-joint reserve scales."""
    rng = np.random.default_rng(20 + seed)
    frames, joints, muscles = 50, 6, 15
    A = rng.normal(0, 30.0, (frames, joints, muscles))
    M = rng.normal(0, 150.0, (frames, joints))
    r0 = rng.uniform(0.5, 20.0, joints)
    res = solve(A, M, reserve_scale_nm=r0)
    _assert_matches_bvls(A, M, r0, res)
    assert (res.activations == 1.0).any() and (res.activations == 0.0).any()


def test_fast_path_with_cheap_and_dear_reserves():
    rng = np.random.default_rng(5)
    A, M = _human_like(rng, 30, scale=2.0)
    for r0 in (0.05, 50.0):
        res = solve(A, M, reserve_scale_nm=r0)
        _assert_matches_bvls(A, M, r0, res, atol=1e-6)


@pytest.mark.parametrize("kind", ["human", "benchmark"])
def test_fast_path_equals_the_active_set_method(kind):
    rng = np.random.default_rng(7)
    make = _human_like if kind == "human" else _benchmark_like
    A, M = make(rng, 300, scale=1.5)
    fast = solve(A, M, reserve_scale_nm=1.0)
    slow = solve(A, M, reserve_scale_nm=1.0, method="active_set")
    assert fast.converged.all() and slow.converged.all()
    np.testing.assert_allclose(fast.activations, slow.activations, atol=1e-5)
    np.testing.assert_allclose(fast.reserves_nm, slow.reserves_nm, atol=1e-3)


def test_blocks_without_muscles_or_joints():
    """Joints no muscle crosses keep their whole moment as reserve; idle muscles stay off."""
    rng = np.random.default_rng(8)
    A, M = _human_like(rng, 20)
    A[:, :, 5] = 0.0  # a muscle crossing nothing
    res = solve(A, M, reserve_scale_nm=1.0)
    np.testing.assert_allclose(res.reserves_nm[:, 13:], M[:, 13:], atol=0)
    assert (res.activations[:, 5] == 0).all()
    _assert_matches_bvls(A, M, 1.0, res)


def test_chunking_does_not_change_the_result(monkeypatch):
    import exolift.experiments.biomechanics.static_opt as so

    rng = np.random.default_rng(9)
    A, M = _benchmark_like(rng, 257, scale=1.5)
    whole = solve(A, M)
    monkeypatch.setattr(so, "_CHUNK", 16)
    chunked = solve(A, M)
    np.testing.assert_allclose(chunked.activations, whole.activations, atol=1e-12)
    assert chunked.converged.all()


def test_iteration_limit_flags_frames():
    rng = np.random.default_rng(11)
    A, M = _benchmark_like(rng, 50, scale=2.0)
    res = solve(A, M, max_iter=1)
    assert not res.converged.all()
    assert res.iterations == 1
    assert (res.activations >= 0).all() and (res.activations <= 1).all()
    np.testing.assert_allclose(res.muscle_moments_nm(A) + res.reserves_nm, M, atol=1e-8)
    zero = solve(A, M, max_iter=0)
    assert zero.iterations == 0 and not zero.converged.any()


def test_unknown_method_is_refused():
    with pytest.raises(ValueError, match="method"):
        solve(np.ones((1, 1, 2)), np.ones((1, 1)), method="simplex")


def test_frames_the_newton_method_leaves_are_finished_by_the_active_set_method(monkeypatch):
    import exolift.experiments.biomechanics.static_opt as so

    rng = np.random.default_rng(12)
    A, M = _benchmark_like(rng, 40, scale=3.0)
    monkeypatch.setattr(so, "_NEWTON_ITER", 2)
    res = solve(A, M, reserve_scale_nm=1.0)
    assert res.iterations > 2  # the hand-over happened
    _assert_matches_bvls(A, M, 1.0, res)
