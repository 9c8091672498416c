"""How an answer of a QP solver is judged: pure checks on ``(P, q, A, l, u, z, y)``.

A residual means nothing without the curvature it is divided by: a
stationarity residual ``r = Pz + q + A'y`` moves the minimiser by about
``||r|| / mu``, with ``mu`` the smallest eigenvalue of ``P`` on the
directions the equality rows leave free (:func:`curvature`). A residual that
is small against ``||q||`` can therefore be a large error of ``z`` when the
curvature is weak. So when ``mu > 0`` an answer is accepted only if the
error it implies, ``||r||_2 / mu`` (:func:`stationarity_error`) plus the
complementarity term (:func:`complementarity_term`), is at most
``dual_tolerance * max(1, ||z||_inf)``. When ``mu = 0`` the minimiser is not
unique (``P`` singular on the feasible directions) and no error in ``z`` can
be bounded: the residuals are then judged relative to the size of the terms
(:func:`kkt_residuals`).

The functions are pure; :class:`~perfect_control.solvers.checker.AnswerChecker`
applies them to one solver's data, and
:mod:`~perfect_control.solvers.kkt` measures an answer against the exact KKT
point of its active set.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg as sla

__all__ = [
    "CURVATURE_MAX_VARIABLES",
    "primal_violation",
    "curvature",
    "curvature_from_eigenvalues",
    "kkt_residuals",
    "complementarity_term",
    "rounding_constants",
    "residual_floor",
    "stationarity_error",
    "drop_absent_multipliers",
]

#: Largest problem whose curvature is computed (a dense eigenvalue problem, once per solver): beyond it
#: the residuals are judged relative to the size of the terms only.
CURVATURE_MAX_VARIABLES = 4000

#: A curvature below this times ``nz * eps * lambda_max`` is rounding: ``P`` is singular there.
_SINGULAR_FACTOR = 10.0


def primal_violation(A: np.ndarray, z: np.ndarray, l: np.ndarray, u: np.ndarray) -> float:
    """The largest violation of ``l <= A z <= u`` for a dense ``A``: ``max_i max(l_i - (Az)_i, (Az)_i - u_i, 0)``.

    It is ``nan`` when ``z`` holds NaN, so that such a point is never accepted.
    """
    if A.shape[0] == 0:
        return 0.0 if np.isfinite(z).all() else float("nan")
    Az = A @ z
    viol = float(np.maximum(l - Az, Az - u).max())  # nan propagates
    return viol if (viol > 0.0 or viol != viol) else 0.0


def curvature(P: np.ndarray, A_eq: np.ndarray | None = None) -> float:
    """``mu``: the smallest eigenvalue of ``P`` on the null space of the equality rows ``A_eq``.

    .. math::  \\mu = \\lambda_{min}(Z^T P Z), \\qquad \\operatorname{range} Z = \\ker A_{eq},\\ Z^T Z = I

    It bounds the error a stationarity residual implies: if ``z`` and the
    minimiser ``z*`` satisfy the same active constraints,
    ``||z - z*||_2 <= ||P z + q + A'y||_2 / mu``. It is a lower bound of the
    curvature on the free directions of any active set (more active rows
    only shrink the subspace), so the estimate is never optimistic.

    Returns ``0.0`` when ``P`` is singular there (to rounding,
    ``mu <= 10 nz eps lambda_max``: the minimiser is not unique), ``inf``
    when the equality rows leave no free direction, and ``nan`` for problems
    larger than :data:`CURVATURE_MAX_VARIABLES` (not computed). The null
    space is taken from a pivoted QR of ``A_eq'`` (dependent rows allowed).
    """
    n = P.shape[0]
    if n == 0:
        return math.inf
    if n > CURVATURE_MAX_VARIABLES:
        return math.nan
    H = 0.5 * (P + P.T)
    if A_eq is not None and A_eq.shape[0]:
        Q, R, _ = sla.qr(A_eq.T, mode="full", pivoting=True)
        diag = np.abs(np.diag(R))
        rank = int(np.count_nonzero(diag > max(A_eq.shape) * np.finfo(float).eps * diag.max(initial=0.0)))
        if rank >= n:
            return math.inf
        Z = Q[:, rank:]
        H = Z.T @ H @ Z
    w = np.linalg.eigvalsh(H)
    top = max(float(w[-1]), 0.0)
    mu = float(w[0])
    return 0.0 if mu <= _SINGULAR_FACTOR * H.shape[0] * np.finfo(float).eps * top else mu


def curvature_from_eigenvalues(eigenvalues: np.ndarray) -> float:
    """:func:`curvature` without equality rows, from the ascending eigenvalues of ``P`` (``0.0`` if singular)."""
    top = max(float(eigenvalues[-1]), 0.0)
    mu = float(eigenvalues[0])
    return 0.0 if mu <= _SINGULAR_FACTOR * eigenvalues.size * np.finfo(float).eps * top else mu


def kkt_residuals(P, q, A, l, u, z, y) -> tuple[float, float, float, float]:
    """``(stationarity, its scale, complementarity, its scale)`` of ``(z, y)``: the relative test (``mu = 0``).

    Stationarity ``||Pz + q + A'y||_inf`` is scaled by
    ``max(1, ||q||_inf, ||Pz||_inf, ||A'y||_inf)``, complementarity
    ``max_i |y_i| * (distance of (Az)_i to the side y_i points at)`` by
    ``max(1, ||y||_inf)``; a multiplier on an absent (infinite) side must
    itself vanish, so its distance counts as 1.
    """
    Pz, Aty, Az = P @ z, A.T @ y, A @ z
    stationarity = float(np.abs(Pz + q + Aty).max(initial=0.0))
    stat_scale = max(
        1.0,
        float(np.abs(q).max(initial=0.0)),
        float(np.abs(Pz).max(initial=0.0)),
        float(np.abs(Aty).max(initial=0.0)),
    )
    gap_u = np.where(np.isfinite(u), u - Az, 1.0)
    gap_l = np.where(np.isfinite(l), Az - l, 1.0)
    upper = np.where(y > 0, y * gap_u, 0.0)
    lower = np.where(y < 0, -y * gap_l, 0.0)
    comp = max(float(np.abs(upper).max(initial=0.0)), float(np.abs(lower).max(initial=0.0)))
    return stationarity, stat_scale, comp, max(1.0, float(np.abs(y).max(initial=0.0)))


def complementarity_term(A, l_clipped, u_clipped, row_norms, z, y, mu: float) -> float:
    """The complementarity term ``max_i min(|y_i| ||a_i|| / mu, g_i, sqrt(|y_i| g_i / mu))`` of the estimate.

    Over the rows given (``A`` dense or CSR, ``row_norms`` their 2-norms
    ``||a_i||``, ``y`` non-empty). ``g_i >= 0`` is the distance of
    ``(Az)_i`` to the side ``y_i`` points at; an absent side is given at
    ``±``:data:`~perfect_control.solvers.contract.BOUND_CLIP`, so that a
    multiplier there costs its whole weight ``|y_i| ||a_i|| / mu``. Per row
    it is the cheapest way to complementarity: drop ``y_i``, move onto the
    side, or the bound of a nearly degenerate row. NaN in ``z`` or ``y``
    gives NaN, which no test accepts.
    """
    Az = A @ z
    gap = np.where(y > 0, u_clipped - Az, Az - l_clipped)
    np.maximum(gap, 0.0, out=gap)
    t = np.abs(y) / mu
    comp = np.minimum(np.minimum(t * row_norms, gap), np.sqrt(t * gap))
    return float(comp.max())


def rounding_constants(P: np.ndarray, A: np.ndarray) -> tuple[float, float, float]:
    """``(sqrt(k) eps, ||P||_inf, ||A'||_inf)`` for the rounding floor of ``r = Pz + q + A'y``.

    ``k`` is the most terms a row of ``r`` sums (the typical, not the
    worst-case, growth of rounding errors is ``sqrt(k) eps``).
    """
    absP, absA = np.abs(P), np.abs(A)
    P_norm = float(absP.sum(axis=1).max(initial=0.0))
    At_norm = float(absA.sum(axis=0).max(initial=0.0))
    terms = np.count_nonzero(absP, axis=1) + np.count_nonzero(absA, axis=0) + 1 if P.size else np.ones(1)
    return math.sqrt(float(np.max(terms, initial=1))) * np.finfo(np.float64).eps, P_norm, At_norm


def residual_floor(z: np.ndarray, q: np.ndarray, y: np.ndarray, rounding: float, P_norm: float, At_norm: float):
    r"""A cheap upper bound of what rounding alone leaves in a computed ``r = Pz + q + A'y``, per entry.

    .. math::  \delta = \sqrt{k}\, \epsilon \,(\|P\|_\infty \|z\|_2 + \|q\|_2
               + \|A^T\|_\infty \|y\|_2)

    (``k`` the most terms a row sums, :func:`rounding_constants`; the
    2-norms bound the inf-norms of the rounding analysis). A residual at or
    below it says nothing more: on a curvature ``mu`` the minimiser is only
    determined to about ``sqrt(nz) delta / mu``, even when the computed
    residual is exactly zero. It needs no matrix product, which suits the
    per-step path; :func:`stationarity_error` takes the floor from the
    computed terms instead.
    """
    zn, qn = math.sqrt(z.dot(z)), math.sqrt(q.dot(q))
    yn = math.sqrt(y.dot(y)) if y.size else 0.0
    return rounding * (P_norm * zn + qn + At_norm * yn)


def stationarity_error(P, q, A, z, y, rounding: float) -> tuple[float, float]:
    """``(||r||_inf, ||r||_2 + delta_2)`` of ``r = Pz + q + A'y``, with its rounding floor ``delta_2``.

    ``delta_2 = sqrt(k) eps (||Pz||_2 + ||q||_2 + ||A'y||_2)`` (``rounding``
    is ``sqrt(k) eps``, :func:`rounding_constants`): from the terms
    themselves, far less pessimistic on a large dense ``P`` than the norm
    product of :func:`residual_floor`.
    """
    Pz, Aty = P @ z, A.T @ y
    r = Pz + q + Aty
    floor = rounding * (np.linalg.norm(Pz) + np.linalg.norm(q) + np.linalg.norm(Aty))
    return float(np.abs(r).max(initial=0.0)), float(np.linalg.norm(r)) + float(floor)


def drop_absent_multipliers(y: np.ndarray, l: np.ndarray, u: np.ndarray) -> np.ndarray:
    """A copy of ``y`` without the multipliers on absent (infinite) sides: their weight moves into ``r``."""
    y = np.array(y, dtype=np.float64)
    y[((y > 0) & ~np.isfinite(u)) | ((y < 0) & ~np.isfinite(l))] = 0.0
    return y
