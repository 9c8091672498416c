"""All inverses of CB: the H-, sigma- and least-squares parametrisations, the law with them, control zeros."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from conftest import TOL, rng_for

from perfect_control import (
    DimensionError,
    PerfectControl,
    Plant,
    RankConditionError,
    control_zeros,
    h_inverse,
    least_squares_inverse,
    sigma_inverse,
)
from perfect_control.core.inverses import check_inverse
from perfect_control.core.random_plants import random_matrix_of_rank, random_plant

SHAPES = [(m, n) for m in (1, 2, 3, 5) for n in (1, 2, 3, 5, 7)]
#: Identities of a computed inverse, relative to max(1, ||M|| ||X||) (||M|| for M X M - M): rounding of O(10) products.
IDENTITY_RTOL = 1e-11
#: A nonzero eigenvalue computed twice (as a pole of two matrices): relative to 1 + |lambda|, simple eigenvalues of
#: random plants (condition numbers up to ~1e3) -- eps * 1e3 * a margin of 1e4.
EIG_RTOL = 1e-8


def _cases():
    for m, n in SHAPES:
        for r in sorted({0, 1, min(m, n) - 1, min(m, n)} - {-1}):
            yield m, n, r


def _norm(M):
    return float(np.linalg.norm(M, 2)) if M.size else 0.0


def _assert_least_squares_inverse(M, X):
    s = max(1.0, _norm(M) * _norm(X))
    assert _norm(M @ X @ M - M) <= IDENTITY_RTOL * s * max(1.0, _norm(M))
    assert _norm(M @ X - (M @ X).T) <= IDENTITY_RTOL * s
    assert _norm(M @ X - M @ np.linalg.pinv(M)) <= IDENTITY_RTOL * s  # the same projector for every W


@pytest.mark.parametrize("m,n,r", list(_cases()))
def test_least_squares_inverses_on_every_shape_and_rank(m, n, r):
    rng = rng_for(m, n, r, 12)
    M = random_matrix_of_rank(rng, m, n, r)
    X0 = least_squares_inverse(M)
    assert X0.shape == (n, m)
    assert _norm(X0 - np.linalg.pinv(M)) <= TOL["pinv_rel"] * max(1.0, _norm(X0))  # W = 0 gives M^+
    for _ in range(3):
        X = least_squares_inverse(M, rng.standard_normal((n, m)))
        _assert_least_squares_inverse(M, X)
        r_vec = rng.standard_normal(m)  # X r is a least-squares solution of M u = r
        best = np.linalg.lstsq(M, r_vec, rcond=None)[0]
        assert abs(np.linalg.norm(M @ X @ r_vec - r_vec) - np.linalg.norm(M @ best - r_vec)) <= 1e-10 * (
            1 + np.linalg.norm(r_vec)
        )


@pytest.mark.parametrize("m,n", [(m, n) for m, n in SHAPES if n >= m])
def test_right_inverses_h_sigma_and_least_squares_are_the_same_family(m, n):
    rng = rng_for(m, n, 13)
    M = rng.standard_normal((m, n))
    P = np.linalg.pinv(M)
    scale = max(1.0, _norm(P))
    assert _norm(h_inverse(M) - P) <= TOL["pinv_rel"] * scale  # H = 0
    assert _norm(h_inverse(M, np.zeros((n - m, m))) - P) <= TOL["pinv_rel"] * scale
    assert _norm(sigma_inverse(M, M.T) - P) <= TOL["pinv_rel"] * scale  # beta = M^T
    U, _, Vt = np.linalg.svd(M)
    V2 = Vt[m:].T  # spans ker M
    for _ in range(3):
        H = rng.standard_normal((n - m, m))
        X = h_inverse(M, H)
        assert _norm(M @ X - np.eye(m)) <= IDENTITY_RTOL * max(1.0, _norm(M) * _norm(X))
        assert np.allclose(V2.T @ X @ U, H, atol=1e-12)  # H is the kernel part, in the SVD bases
        assert np.allclose(X, P + V2 @ H @ U.T, atol=1e-12)  # = M^+ + N W with N = V2, W = H U^T
        assert np.allclose(sigma_inverse(M, X), X, atol=1e-10)  # beta = X reproduces it
        W = rng.standard_normal((n, m))
        assert np.allclose(least_squares_inverse(M, W), h_inverse(M, V2.T @ W @ U), atol=1e-10)
        beta = rng.standard_normal((n, m))
        Xs = sigma_inverse(M, beta)
        assert _norm(M @ Xs - np.eye(m)) <= IDENTITY_RTOL * max(1.0, _norm(M) * _norm(Xs))
        assert np.allclose(h_inverse(M, V2.T @ Xs @ U), Xs, atol=1e-9)


def test_bad_arguments_are_refused_with_what_was_expected():
    rng = rng_for(14)
    M = rng.standard_normal((2, 4))
    with pytest.raises(DimensionError, match=r"\(2, 2\)"):
        h_inverse(M, np.zeros((2, 3)))
    with pytest.raises(DimensionError, match=r"\(4, 2\)"):
        sigma_inverse(M, np.zeros((2, 4)))
    with pytest.raises(DimensionError, match=r"\(4, 2\)"):
        least_squares_inverse(M, np.zeros((2, 2)))
    with pytest.raises(DimensionError):
        h_inverse(np.ones(3))
    deficient = random_matrix_of_rank(rng, 3, 4, 2)
    for call in (lambda: h_inverse(deficient), lambda: sigma_inverse(deficient, deficient.T)):
        with pytest.raises(RankConditionError, match="full-row-rank.*least_squares_inverse"):
            call()
    with pytest.raises(RankConditionError, match="full-row-rank"):
        h_inverse(rng.standard_normal((4, 2)))  # tall: no right inverse
    N = np.linalg.svd(M)[2][2:].T  # ker M: M beta = 0
    with pytest.raises(RankConditionError, match="M beta invertible.*beta = M\\^T"):
        sigma_inverse(M, N)


def test_check_inverse_refuses_an_inverse_of_the_rounding():
    """An X inverting a singular value the rank rule counts as zero satisfies both identities to rounding,
    but M X is then not the projector of the decided rank: the trace test refuses it."""
    M = np.diag([1.0, 1e-13])
    check_inverse(M, np.diag([1.0, 0.0]), 1, 1e-12)
    with pytest.raises(RankConditionError, match="at rank 2, not at the rank 1"):
        check_inverse(M, np.diag([1.0, 1e13]), 1, 1e-12)
    with pytest.raises(RankConditionError, match="not symmetric"):
        check_inverse(np.diag([1.0, 0.0]), np.array([[1.0, 1.0], [0.0, 0.0]]), 1)  # M X M = M, M X not symmetric


def _rollout_output(plant, x, u_past, u):
    """y(k+d) by stepping x(j+1) = A x(j) + B u(j-d+1) from x(k) with u(k-d+1), ..., u(k-1), u(k)."""
    inputs = [*reversed(list(u_past)), u]  # oldest first
    for v in inputs:
        x = plant.A @ x + plant.B @ v
    return plant.C @ x


@pytest.mark.parametrize("n,nu,ny,rank,d", [(4, 3, 3, 2, 1), (5, 4, 3, 2, 2), (3, 2, 4, 1, 3), (4, 3, 2, 1, 2)])
def test_every_least_squares_inverse_gives_the_law_the_least_squares_error(n, nu, ny, rank, d):
    rng = rng_for(n, nu, ny, rank, d, 15)
    plant = random_plant(rng, n, nu, ny, delay=d, rank_B=rank)
    M = plant.CB
    assert np.linalg.matrix_rank(M) == rank < ny
    projector_gap = np.eye(ny) - M @ np.linalg.pinv(M)
    x, u_past, y_ref = rng.standard_normal(n), rng.standard_normal((d - 1, nu)), rng.standard_normal(ny)
    f = _rollout_output(plant, x, u_past, np.zeros(nu))  # brute-force free response
    expected = projector_gap @ (f - y_ref)
    inputs = []
    for W in (None, rng.standard_normal((nu, ny)), 10 * rng.standard_normal((nu, ny))):
        X = least_squares_inverse(M, W)
        law = PerfectControl(plant, inverse=X)
        u = law.control(x, u_past, y_ref)
        error = _rollout_output(plant, x, u_past, u) - y_ref
        size = 1 + np.linalg.norm(f) + np.linalg.norm(y_ref)
        assert np.linalg.norm(error - expected) <= TOL["error_formula"] * size
        inputs.append(u)
    assert not np.allclose(inputs[0], inputs[1])  # another inverse, another input (rank < nu), the same error


# ------------------------------------------------------------------ control zeros
def _match(found, wanted, rtol=EIG_RTOL):
    """Each of ``wanted`` is within ``rtol (1 + |z|)`` of a distinct entry of ``found``; returns the rest."""
    rest = list(found)
    for z in wanted:
        gaps = [abs(p - z) for p in rest]
        i = int(np.argmin(gaps))
        assert gaps[i] <= rtol * (1 + abs(z)), (z, rest)
        rest.pop(i)
    return np.array(rest)


@pytest.mark.parametrize("n,nu,ny,d", [(3, 2, 2, 1), (4, 3, 2, 2), (5, 3, 3, 3), (4, 2, 3, 2)])
def test_closed_loop_poles_are_the_control_zeros_and_d_minus_1_nu_zeros(n, nu, ny, d):
    rng = rng_for(n, nu, ny, d, 16)
    plant = random_plant(rng, n, nu, ny, delay=d)
    inverses = ["pinv"]
    if nu >= ny:
        inverses.append(h_inverse(plant.CB, rng.standard_normal((nu - ny, ny))))
    for X in inverses:
        zeros = control_zeros(plant, X)
        assert zeros.shape == (n,)
        law = PerfectControl(plant, inverse=X)
        big = [z for z in zeros if abs(z) > 1e-4]
        rest = _match(law.closed_loop_poles(), big)
        # what is left: the small control zeros and (d-1) nu zeros, rounded (Jordan blocks: ~ eps^(1/m))
        assert rest.size == n - len(big) + (d - 1) * nu
        assert np.abs(rest).max(initial=0.0) <= 1e-4


def _finite_pencil_eigenvalues(A, B, C):
    """Invariant zeros of a square plant: finite generalised eigenvalues of [[A, B], [C, 0]] - z [[I, 0], [0, 0]]."""
    n, m = A.shape[0], B.shape[1]
    R = np.block([[A, B], [C, np.zeros((C.shape[0], m))]])
    E = np.block([[np.eye(n), np.zeros((n, m))], [np.zeros((C.shape[0], n + m))]])
    w = scipy.linalg.eig(R, E, right=False)
    return w[np.isfinite(w) & (np.abs(w) < 1e8)]


def test_invariant_zeros_of_a_square_plant_are_control_zeros():
    rng = rng_for(17)
    plant = random_plant(rng, 5, 2, 2, delay=2)
    zeros = _finite_pencil_eigenvalues(plant.A, plant.B, plant.C)
    assert zeros.size == 3  # n - ny, as C B is invertible
    for beta in [plant.CB.T, *(rng.standard_normal((2, 2)) for _ in range(3))]:
        # a square invertible C B has one right inverse, whatever beta: the zeros are n - ny control zeros and ny zeros
        rest = _match(control_zeros(plant, sigma_inverse(plant.CB, beta)), zeros)
        assert np.abs(rest).max() <= 1e-6


def test_invariant_zero_of_a_wide_plant_stays_for_every_right_inverse_while_the_others_move():
    """A plant with nu = 3 > ny = 2 built with an invariant zero z = 1.3 (non-minimum phase): a left zero direction
    (w, v) with w^T B = 0 and w^T (A - z I) + v^T C = 0."""
    rng = rng_for(18)
    n, nu, ny, z = 5, 3, 2, 1.3
    w, v = rng.standard_normal(n), rng.standard_normal(ny)
    C = rng.standard_normal((ny, n))
    B = rng.standard_normal((n, nu))
    B -= np.outer(w, w @ B) / (w @ w)
    A0 = rng.standard_normal((n, n)) / np.sqrt(n)
    A = A0 + np.outer(w, z * w - C.T @ v - A0.T @ w) / (w @ w)
    plant = Plant(A, B, C, delay=2)
    pencil = np.block([[A - z * np.eye(n), B], [C, np.zeros((ny, nu))]])
    s = np.linalg.svd(pencil, compute_uv=False)
    assert s[-1] <= 1e-12 * s[0] and s[-2] > 1e-3 * s[0]  # rank n + ny - 1: z is an invariant zero
    seen = []
    for k in range(5):
        X = h_inverse(plant.CB, rng.standard_normal((nu - ny, ny))) if k else sigma_inverse(plant.CB, B.T @ C.T)
        zeros = control_zeros(plant, X)
        _match(zeros, [z])
        # the control zeros of X are the invariant zeros of the square plant (A, B X, C) and ny zeros
        rest = _match(zeros, _finite_pencil_eigenvalues(A, B @ X, C))
        assert rest.size == ny and np.abs(rest).max() <= 1e-6
        seen.append(np.sort_complex(zeros))
    assert not np.allclose(seen[1], seen[2])  # the other zeros move with the inverse
    assert max(abs(control_zeros(plant))) > 1  # M^+ too: the law is unstable for every inverse
