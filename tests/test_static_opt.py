"""Static optimisation against closed forms and an independent bounded least-squares solver."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from experiments.static_opt import solve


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
