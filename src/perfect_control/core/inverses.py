"""Rank decisions, skeleton factorisation and the generalised inverses of the paper.

The paper (eq. 7) writes the Moore–Penrose inverse of a non-full-rank matrix
through a skeleton (rank) factorisation ``M = F G`` with ``F`` of full column
rank and ``G`` of full row rank:

.. math::  M^+ = G^T (G G^T)^{-1} (F^T F)^{-1} F^T = G_0^R \\, F_0^L ,

the product of the minimum-norm right inverse of ``G`` and the least-squares
left inverse of ``F`` (Remark 7). Forming ``G G^T`` or ``F^T F`` squares the
condition number, so this module computes the factors from the singular value
decomposition ``M = U S V^T``: ``F = U_r S_r`` and ``G = V_r^T``. Then
``G G^T = I`` and ``F^T F = S_r^2`` exactly, and eq. (7) reduces to
``V_r S_r^{-1} U_r^T`` with no squaring at all.

Rank rule (one rule for the whole package, overridable everywhere): a
singular value counts when it exceeds

.. math::  \\text{tol} = \\max(m, n) \\, \\varepsilon \\, \\sigma_{\\max},

the default of ``numpy.linalg.matrix_rank`` and MATLAB's ``rank``.
"""

from __future__ import annotations

import numpy as np

from .._validation import as_matrix, as_nonnegative_float
from ..errors import RankConditionError

__all__ = [
    "default_tolerance",
    "singular_values",
    "numerical_rank",
    "rank_factorization",
    "pinv",
    "min_norm_right_inverse",
    "least_squares_left_inverse",
]


def default_tolerance(sigma: np.ndarray, shape: tuple[int, int]) -> float:
    """The rank threshold ``max(m, n) * eps * sigma_max`` (0 for an empty matrix)."""
    if sigma.size == 0:
        return 0.0
    return float(max(shape) * np.finfo(np.float64).eps * sigma.max())


def _tolerance(sigma: np.ndarray, shape: tuple[int, int], tol: float | None) -> float:
    if tol is None:
        return default_tolerance(sigma, shape)
    return as_nonnegative_float(tol, "tol")


def singular_values(M, name: str = "M") -> np.ndarray:
    """Singular values of ``M``, largest first."""
    M = as_matrix(M, name)
    if M.size == 0:
        return np.zeros(0)
    return np.linalg.svd(M, compute_uv=False)


def numerical_rank(M, tol: float | None = None) -> int:
    """The number of singular values of ``M`` above ``tol`` (default: the rule above)."""
    s = singular_values(M)
    return int(np.count_nonzero(s > _tolerance(s, np.shape(M), tol)))


def _svd_parts(M: np.ndarray, tol: float | None):
    m, n = M.shape
    if M.size == 0:
        return np.zeros((m, 0)), np.zeros(0), np.zeros((0, n))
    U, s, Vt = np.linalg.svd(M, full_matrices=False)
    r = int(np.count_nonzero(s > _tolerance(s, M.shape, tol)))
    return U[:, :r], s[:r], Vt[:r, :]


def rank_factorization(M, tol: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Skeleton factorisation ``M = F G`` with ``r = rank(M)``.

    Returns ``F`` of shape (m, r) with full column rank and ``G`` of shape
    (r, n) with full row rank; ``G`` has orthonormal rows and ``F``
    orthogonal columns (``F = U_r S_r``, ``G = V_r^T``). For rank 0 the
    factors are empty, ``F`` (m, 0) and ``G`` (0, n), and ``F @ G`` is the
    zero matrix. Works for any real matrix: tall, wide, square.
    """
    M = as_matrix(M, "M")
    U, s, Vt = _svd_parts(M, tol)
    return U * s, Vt


def pinv(M, tol: float | None = None) -> np.ndarray:
    """Moore–Penrose inverse through the skeleton factorisation (paper eq. 7).

    ``M^+ = G^T (G G^T)^{-1} (F^T F)^{-1} F^T`` with ``F = U_r S_r`` and
    ``G = V_r^T``; since ``G G^T = I_r`` and ``F^T F = S_r^2`` this is
    evaluated as ``V_r S_r^{-1} U_r^T`` without forming either Gram matrix.
    Agrees with ``numpy.linalg.pinv`` at the same tolerance.
    """
    M = as_matrix(M, "M")
    U, s, Vt = _svd_parts(M, tol)
    return (Vt.T / s) @ U.T


def min_norm_right_inverse(G, tol: float | None = None) -> np.ndarray:
    """Minimum-norm right inverse ``G^T (G G^T)^{-1}`` of a full-row-rank ``G`` (Remark 7).

    ``G X = I``, and ``X b`` is the smallest-norm solution of ``G u = b``.
    Raises :class:`RankConditionError` when ``G`` does not have full row rank.
    """
    G = as_matrix(G, "G")
    r = numerical_rank(G, tol)
    if r != G.shape[0]:
        raise RankConditionError(
            f"a right inverse needs full row rank: G is {G.shape[0]} x {G.shape[1]} with rank {r} "
            f"(expected {G.shape[0]}). Use pinv() for a rank-deficient matrix."
        )
    return pinv(G, tol)


def least_squares_left_inverse(F, tol: float | None = None) -> np.ndarray:
    """Least-squares left inverse ``(F^T F)^{-1} F^T`` of a full-column-rank ``F`` (Remark 7).

    ``X F = I``, and ``X y`` minimises ``||F u - y||``.
    Raises :class:`RankConditionError` when ``F`` does not have full column rank.
    """
    F = as_matrix(F, "F")
    r = numerical_rank(F, tol)
    if r != F.shape[1]:
        raise RankConditionError(
            f"a left inverse needs full column rank: F is {F.shape[0]} x {F.shape[1]} with rank {r} "
            f"(expected {F.shape[1]}). Use pinv() for a rank-deficient matrix."
        )
    return pinv(F, tol)
