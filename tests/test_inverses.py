"""inverses: rank rule, skeleton factorisation, pinv, right/left inverses against numpy."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import TOL, rng_for
from hypothesis import given, settings
from hypothesis import strategies as st

from perfect_control import (
    InvalidTypeError,
    NonFiniteError,
    RankConditionError,
    least_squares_left_inverse,
    min_norm_right_inverse,
    numerical_rank,
    pinv,
    rank_factorization,
)
from perfect_control.core.random_plants import random_matrix_of_rank

SHAPES = [(m, n) for m in (1, 2, 3, 5, 8) for n in (1, 2, 3, 5, 8)]


def _cases():
    for m, n in SHAPES:
        for r in sorted({0, 1, min(m, n) // 2, min(m, n) - 1, min(m, n)} - {-1}):
            yield m, n, r


@pytest.mark.parametrize("m,n,r", list(_cases()))
def test_pinv_and_rank_match_numpy_on_every_shape_and_rank(m, n, r):
    M = random_matrix_of_rank(rng_for(m, n, r), m, n, r)
    assert numerical_rank(M) == np.linalg.matrix_rank(M) == r
    X = pinv(M)
    Xn = np.linalg.pinv(M)
    assert X.shape == (n, m)
    assert np.linalg.norm(X - Xn) <= TOL["pinv_rel"] * max(1.0, np.linalg.norm(Xn))
    F, G = rank_factorization(M)
    assert F.shape == (m, r) and G.shape == (r, n)
    assert np.allclose(F @ G, M, atol=1e-12 * max(1.0, np.abs(M).max()))
    assert numerical_rank(F) == r if r else F.size == 0
    assert numerical_rank(G) == r if r else G.size == 0


@pytest.mark.parametrize("small", [1e-6, 1e-10, 1e-13, 1e-15, 1e-17])
def test_near_rank_deficient_decisions_agree_with_numpy(small):
    rng = rng_for(7)
    U, _ = np.linalg.qr(rng.standard_normal((6, 6)))
    V, _ = np.linalg.qr(rng.standard_normal((4, 4)))
    s = np.array([3.0, 1.0, small, 0.0])
    M = U[:, :4] @ np.diag(s) @ V.T
    assert numerical_rank(M) == np.linalg.matrix_rank(M)
    X, Xn = pinv(M), np.linalg.pinv(M)
    assert np.linalg.norm(X - Xn) <= TOL["pinv_rel"] * max(1.0, np.linalg.norm(Xn))


def test_tolerance_override_changes_the_decision():
    M = np.diag([1.0, 1e-8])
    assert numerical_rank(M) == 2
    assert numerical_rank(M, tol=1e-6) == 1
    assert np.allclose(pinv(M, tol=1e-6), np.diag([1.0, 0.0]))
    assert np.allclose(pinv(M, tol=1e-6), np.linalg.pinv(M, rcond=1e-6))


def test_penrose_conditions_and_eq7_formula():
    """M^+ from the SVD factors equals eq. (7) G^T (G G^T)^-1 (F^T F)^-1 F^T and meets all four Penrose conditions."""
    M = random_matrix_of_rank(rng_for(11), 5, 4, 2)
    F, G = rank_factorization(M)
    eq7 = G.T @ np.linalg.inv(G @ G.T) @ np.linalg.inv(F.T @ F) @ F.T
    X = pinv(M)
    assert np.allclose(X, eq7, atol=1e-12)
    assert np.allclose(M @ X @ M, M, atol=1e-12)
    assert np.allclose(X @ M @ X, X, atol=1e-12)
    assert np.allclose((M @ X).T, M @ X, atol=1e-12)
    assert np.allclose((X @ M).T, X @ M, atol=1e-12)


def test_ill_conditioned_pinv_is_not_squared():
    """With cond = 1e9, Gram-matrix formulas (cond^2 = 1e18) lose everything; the SVD route does not."""
    rng = rng_for(3)
    U, _ = np.linalg.qr(rng.standard_normal((5, 3)))
    V, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    M = U @ np.diag([1.0, 1e-4, 1e-9]) @ V.T
    X = pinv(M)
    # X M = I to the accuracy the conditioning allows (cond * eps ~ 1e-7), not cond^2 * eps.
    assert np.linalg.norm(X @ M - np.eye(3)) < 1e-5


def test_right_and_left_inverses():
    rng = rng_for(5)
    G = rng.standard_normal((2, 5))
    R = min_norm_right_inverse(G)
    assert np.allclose(G @ R, np.eye(2))
    b = rng.standard_normal(2)
    assert np.allclose(R @ b, np.linalg.lstsq(G, b, rcond=None)[0])
    F = rng.standard_normal((5, 2))
    L = least_squares_left_inverse(F)
    assert np.allclose(L @ F, np.eye(2))
    y = rng.standard_normal(5)
    assert np.allclose(L @ y, np.linalg.lstsq(F, y, rcond=None)[0])
    with pytest.raises(RankConditionError, match="full row rank"):
        min_norm_right_inverse(np.ones((2, 3)))
    with pytest.raises(RankConditionError, match="full column rank"):
        least_squares_left_inverse(np.ones((3, 2)))


def test_zero_and_empty_matrices():
    F, G = rank_factorization(np.zeros((3, 2)))
    assert F.shape == (3, 0) and G.shape == (0, 2)
    assert np.array_equal(pinv(np.zeros((3, 2))), np.zeros((2, 3)))
    assert numerical_rank(np.zeros((0, 3))) == 0


@pytest.mark.parametrize(
    "bad,err",
    [
        ([[1.0, np.nan]], NonFiniteError),
        ([[1.0, np.inf]], NonFiniteError),
        ([[1 + 1j]], InvalidTypeError),
        ("ab", InvalidTypeError),
    ],
)
def test_bad_matrices_are_refused(bad, err):
    with pytest.raises(err):
        pinv(bad)


@settings(max_examples=60, deadline=None)
@given(
    m=st.integers(1, 7),
    n=st.integers(1, 7),
    data=st.data(),
)
def test_property_pinv_equals_numpy(m, n, data):
    r = data.draw(st.integers(0, min(m, n)))
    seed = data.draw(st.integers(0, 2**32 - 1))
    scale = data.draw(st.sampled_from([1e-3, 1.0, 1e3]))
    M = random_matrix_of_rank(np.random.default_rng(seed), m, n, r, scale=scale)
    assert numerical_rank(M) == np.linalg.matrix_rank(M)
    Xn = np.linalg.pinv(M)
    assert np.linalg.norm(pinv(M) - Xn) <= TOL["pinv_rel"] * max(1.0, np.linalg.norm(Xn))
