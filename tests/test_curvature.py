"""The curvature ``mu`` of the answer checks, by elimination of a sparse block, against a dense oracle.

``checks.curvature_parts`` parametrises ``ker A_eq`` by eliminating a nonsingular
sparse block of the equality rows (for a sparse MPC: the states, through its
dynamics). The oracle here is independent: an orthonormal null-space basis from
numpy's SVD of ``A_eq`` and the eigenvalues of ``Z'PZ``; and, for a sparse MPC,
the condensed Hessian of the same MPC, whose eigenvalues in the metric of the
null-space basis ``[I; W]`` (``W`` the states' dependence on the inputs, from a
rollout of the plant) are the same numbers.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg as sla
import scipy.sparse as sp

from perfect_control.core.random_plants import random_plant, rank_deficient_plant
from perfect_control.mpc.problem import mpc_bounds, mpc_weights, sparse_qp
from perfect_control.solvers import checks

#: Tolerances of this module, with the reason for each.
TOL = {
    # Eigenvalues of the same reduced Hessian in two orthonormal bases: rounding of O(||P|| cond(Z) eps),
    # relative to the largest eigenvalue.
    "eigenvalues": 1e-10,
    # The kernel and the basis meet A_eq z = 0 to rounding (relative to ||A_eq||).
    "null": 1e-12,
}


def _svd_oracle(P, A_eq):
    """Ascending eigenvalues of ``Z'PZ`` with ``Z`` from numpy's SVD of ``A_eq`` (dependent rows allowed)."""
    _, s, Vt = np.linalg.svd(A_eq)
    rank = int(np.count_nonzero(s > max(A_eq.shape) * np.finfo(float).eps * s[0]))
    Z = Vt[rank:].T
    return np.linalg.eigvalsh(Z.T @ (0.5 * (P + P.T)) @ Z)


def _mpc_problem(plant, N, **bounds):
    w = mpc_weights(plant, 1.0, 1e-3, 0.0)
    b = mpc_bounds(plant, u_min=-1.0, u_max=1.0, **bounds)
    p = sparse_qp(plant, N, w, b).problem
    A = p.A.toarray()
    eq = np.flatnonzero(p.l == p.u)
    return p.P.toarray(), A[eq]


CASES = [
    ("square plant d=1", random_plant(np.random.default_rng(41), 6, 3, 3, 1), 8),
    ("delay 3", random_plant(np.random.default_rng(42), 5, 2, 4, 3), 6),
    ("rank-deficient CB", rank_deficient_plant(np.random.default_rng(43), 6, 3, 3, 2), 5),
    ("unstable A", random_plant(np.random.default_rng(44), 4, 2, 2, 1, spectral_radius=1.2), 10),
]


@pytest.mark.parametrize("name, plant, N", CASES, ids=[c[0] for c in CASES])
def test_sparse_mpc_curvature_matches_svd_oracle(name, plant, N):
    P, A_eq = _mpc_problem(plant, N)
    assert checks._eliminated_null_space(A_eq) is not None  # the elimination route is the one taken
    mu, mu_plus, kernel = checks.curvature_parts(P, A_eq)
    ev = _svd_oracle(P, A_eq)
    scale = ev[-1]
    assert mu > 0.0  # R > 0: strictly convex in the inputs
    assert abs(mu - ev[0]) <= TOL["eigenvalues"] * scale
    assert mu_plus == mu and kernel.shape == (P.shape[0], 0)
    # Sparse arguments give the same number.
    assert checks.curvature(sp.csr_matrix(P), sp.csr_matrix(A_eq)) == mu


def test_sparse_mpc_curvature_is_the_condensed_hessian_in_the_basis_metric():
    """``Z = [I; W]`` with ``W`` the states' response to the inputs (a plant rollout): the generalised
    eigenvalues of ``(Z'PZ, Z'Z)`` are the curvature, and ``Z'PZ`` is the condensed Hessian."""
    plant, N = random_plant(np.random.default_rng(45), 5, 2, 3, 1), 6
    P, A_eq = _mpc_problem(plant, N)
    n, nu = plant.n, plant.nu
    W = np.zeros((N * n, N * nu))  # x(k+1+i) from u(k+j), j <= i: A^(i-j) B, by stepping the plant
    for j in range(N):
        for c in range(nu):
            x, u = np.zeros(n), np.zeros(nu)
            u[c] = 1.0
            for i in range(N):
                x = plant.step(x, u if i == j else np.zeros(nu))
                W[i * n : (i + 1) * n, j * nu + c] = x
    Z = np.vstack([np.eye(N * nu), W])
    Hc = Z.T @ P @ Z
    ev = sla.eigh(Hc, Z.T @ Z, eigvals_only=True)
    mu = checks.curvature(P, A_eq)
    assert abs(mu - ev[0]) <= TOL["eigenvalues"] * ev[-1]


def test_singular_reduced_hessian_gives_zero_and_an_orthonormal_kernel():
    """``R = 0``, ``R_delta = 0`` and ``rank C < nu``: the reduced Hessian is singular along inputs C
    cannot see; the kernel is orthonormal, in ``ker A_eq`` and in ``ker P``."""
    rng = np.random.default_rng(46)
    plant = random_plant(rng, 4, 3, 1, 1)
    w = mpc_weights(plant, 1.0, 0.0, 0.0)
    p = sparse_qp(plant, 3, w, mpc_bounds(plant)).problem
    P, A = p.P.toarray(), p.A.toarray()
    A_eq = A[np.flatnonzero(p.l == p.u)]
    mu, mu_plus, kernel = checks.curvature_parts(P, A_eq)
    ev = _svd_oracle(P, A_eq)
    threshold = 10.0 * ev.size * np.finfo(float).eps * ev[-1]
    assert mu == 0.0
    assert kernel.shape[1] == int(np.count_nonzero(ev <= threshold))
    np.testing.assert_allclose(kernel.T @ kernel, np.eye(kernel.shape[1]), atol=TOL["null"])
    assert np.abs(A_eq @ kernel).max() <= TOL["null"] * np.abs(A_eq).max()
    assert np.abs(P @ kernel).max() <= TOL["eigenvalues"] * ev[-1]
    assert abs(mu_plus - ev[ev > threshold][0]) <= TOL["eigenvalues"] * ev[-1]


def test_dependent_rows_fall_back_to_the_pivoted_qr():
    """A repeated equality row: no nonsingular block to eliminate; the QR route gives the oracle's answer."""
    rng = np.random.default_rng(47)
    n = 7
    M = rng.standard_normal((n, n))
    P = M @ M.T
    A_eq = rng.standard_normal((3, n))
    A_eq = np.vstack([A_eq, A_eq[1]])
    assert checks._eliminated_null_space(A_eq) is None
    ev = _svd_oracle(P, A_eq)
    assert abs(checks.curvature(P, A_eq) - ev[0]) <= TOL["eigenvalues"] * ev[-1]


def test_no_free_direction_gives_infinite_curvature():
    rng = np.random.default_rng(48)
    A_eq = rng.standard_normal((5, 5))
    assert checks.curvature(np.eye(5), A_eq) == math.inf
