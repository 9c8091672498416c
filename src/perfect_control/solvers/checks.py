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
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..core._blas import single_threaded_blas

__all__ = [
    "CURVATURE_MAX_VARIABLES",
    "primal_violation",
    "curvature",
    "curvature_parts",
    "curvature_from_eigenvalues",
    "kkt_residuals",
    "complementarity_term",
    "rounding_constants",
    "residual_floor",
    "violation_floor",
    "violation_effect",
    "VIOLATION_FLOOR_FACTOR",
    "stationarity_error",
    "drop_absent_multipliers",
    "abs_sums",
    "checker_matrices",
    "SPARSE_COPY_MIN",
]

#: Largest problem whose curvature is computed (a dense eigenvalue problem, once per solver): beyond it
#: the residuals are judged relative to the size of the terms only.
CURVATURE_MAX_VARIABLES = 4000

#: The elimination route to ``ker A_eq`` (:func:`_eliminated_null_space`) is taken while the bound
#: ``||W||_1 ||W||_inf`` of ``||W||_2^2`` stays below this (``Z = [I; -W]``, so ``cond(Z)^2 <= 1 + ||W||_2^2``):
#: the angle between the computed and the exact null space grows as ``eps cond(Z)``, 1e-10 at this limit.
_ELIMINATION_MAX_GROWTH = 1e12

#: A curvature below this times ``nz * eps * lambda_max`` is rounding: ``P`` is singular there.
_SINGULAR_FACTOR = 10.0

#: A checker asked to keep a problem sparse keeps it so when dense copies of ``P`` and ``A`` would hold more
#: than this many entries (32 MB) and the matrices at most a tenth of them (:func:`checker_matrices`).
SPARSE_COPY_MIN = 4_000_000

#: A constraint violation at most this times ``sqrt(k) eps ||A||_inf ||z||_2`` is the rounding of ``Az - b``
#: itself (:func:`violation_floor`).
VIOLATION_FLOOR_FACTOR = 20.0


def checker_matrices(P, A, keep_sparse: bool) -> tuple:
    """``(P, A, sparse)``: a checker's copies of the problem's sparse ``P`` and ``A``.

    Dense (C order: faster products) unless ``keep_sparse`` and the dense
    copies would hold more than :data:`SPARSE_COPY_MIN` entries with at most
    a tenth of them non-zero; then CSR (``sparse`` is ``True``).
    """
    n, m = P.shape[0], A.shape[0]
    entries = n * (n + m)
    if keep_sparse and entries > SPARSE_COPY_MIN and P.nnz + A.nnz <= 0.1 * entries:
        return sp.csr_matrix(P, dtype=np.float64), sp.csr_matrix(A, dtype=np.float64), True
    dense = [np.ascontiguousarray(M.toarray(), dtype=np.float64) for M in (P, A)]
    return dense[0], dense[1], False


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
    space is parametrised by eliminating a nonsingular sparse block of
    ``A_eq`` (:func:`_eliminated_null_space`: for a sparse MPC, whose
    equality rows are the dynamics, the states in terms of the inputs, so
    that ``Z'PZ`` is the condensed Hessian in an orthonormal basis), and
    taken from a pivoted QR of ``A_eq'`` when there is no such block
    (dependent rows). ``P`` and ``A_eq`` may be dense or sparse. See
    :func:`curvature_parts` for the singular case.
    """
    return curvature_parts(P, A_eq)[0]


def curvature_parts(P: np.ndarray, A_eq: np.ndarray | None = None) -> tuple[float, float, np.ndarray | None]:
    """``(mu, mu_plus, kernel)``: :func:`curvature`, and what bounds an error when ``P`` is singular.

    With ``Z`` an orthonormal basis of ``ker A_eq`` and ``H = Z'PZ``:
    ``kernel`` is an orthonormal basis (``nz x k``) of the directions
    ``Z ker(H)`` along which the minimiser is not unique (``k = 0`` when
    ``mu > 0``), and ``mu_plus`` the smallest eigenvalue of ``H`` above the
    rounding threshold of :func:`curvature` (``inf`` when there is none).
    Every minimiser has the same component orthogonal to ``kernel`` (two
    minimisers differ by a vector ``w`` with ``Pw = 0``), and for any ``z``
    that meets the equality rows, the error of that component is at most
    ``||P z + q + A_eq'y||_2 / mu_plus`` (only the equality rows active).
    ``(nan, nan, None)`` for problems larger than :data:`CURVATURE_MAX_VARIABLES`.
    """
    n = P.shape[0]
    if n == 0:
        return math.inf, math.inf, np.zeros((0, 0))
    if n > CURVATURE_MAX_VARIABLES:
        return math.nan, math.nan, None
    with single_threaded_blas(n):  # a few hundred rows: faster on one thread, and independent of the machine's load
        return _curvature_parts(P, A_eq, n)


def _curvature_parts(P, A_eq, n: int) -> tuple[float, float, np.ndarray | None]:
    Z = None
    if A_eq is not None and A_eq.shape[0]:
        Z = _eliminated_null_space(A_eq)
        if Z is None:  # dependent rows, or no well-conditioned block to eliminate: pivoted QR of A_eq'
            A_eq = A_eq.toarray() if sp.issparse(A_eq) else np.asarray(A_eq)
            Q, R, _ = sla.qr(A_eq.T, mode="full", pivoting=True)
            diag = np.abs(np.diag(R))
            rank = int(np.count_nonzero(diag > max(A_eq.shape) * np.finfo(float).eps * diag.max(initial=0.0)))
            Z = Q[:, rank:]
        if Z.shape[1] == 0:
            return math.inf, math.inf, np.zeros((n, 0))
        Ps = sp.csr_matrix(P)  # a sparse MPC's P is block diagonal: Z'PZ at nnz(P) k + n k^2 flops
        H = Z.T @ np.asarray(Ps @ Z)
        H = 0.5 * (H + H.T)
    else:
        H = 0.5 * (P + P.T)
        H = H.toarray() if sp.issparse(H) else H

    def singular_of(w):
        return w <= _SINGULAR_FACTOR * H.shape[0] * np.finfo(float).eps * max(float(w[-1]), 0.0)

    w = np.linalg.eigvalsh(H)  # the eigenvectors (three times the cost at nz = 3000) only for a kernel
    kernel = np.zeros((H.shape[0], 0))
    if singular_of(w)[0]:
        w, V = np.linalg.eigh(H)
        kernel = V[:, singular_of(w)]
    singular = singular_of(w)
    mu = 0.0 if singular[0] else float(w[0])
    mu_plus = float(w[~singular][0]) if (~singular).any() else math.inf
    if Z is not None:
        kernel = Z @ kernel
    return mu, mu_plus, kernel


def _eliminated_null_space(A_eq) -> np.ndarray | None:
    """An orthonormal basis of ``ker A_eq`` without a dense factorisation of ``A_eq``, or ``None``.

    The last ``m`` columns of ``A_eq`` (``m x n``) that are not zero form the
    block ``E_B``, the others ``E_F``; if ``E_B`` is nonsingular (a sparse LU,
    :func:`scipy.sparse.linalg.splu`), ``W = E_B^{-1} E_F`` and
    ``Z = [I; -W]`` (rows in the columns' order) spans ``ker A_eq``:
    ``A_eq Z = E_F - E_B W = 0``. For a sparse MPC, ``z = [U; X; s]`` and
    ``E_B`` is the dynamics' block in the states, ``I - (S ⊗ A)``, unit lower
    triangular, so ``W`` maps the inputs to the predicted states and
    ``Z'PZ`` is the condensed Hessian. ``Z`` is orthonormalised by a QR of
    the ``n x (n - m)`` basis (the null space only, not ``A_eq``). ``None``
    when ``E_B`` is singular (dependent rows) or ``W`` so large
    (:data:`_ELIMINATION_MAX_GROWTH`) that the basis would be inaccurate.
    """
    A = sp.csc_matrix(A_eq)
    m, n = A.shape
    nonzero = np.flatnonzero(np.diff(A.indptr))
    if nonzero.size < m:
        return None  # fewer non-zero columns than rows: the rows are dependent
    basic = nonzero[nonzero.size - m :]
    free = np.setdiff1d(np.arange(n), basic, assume_unique=True)
    try:
        lu = spla.splu(A[:, basic].tocsc())
    except RuntimeError:  # exactly singular
        return None
    W = lu.solve(A[:, free].toarray()) if free.size else np.zeros((m, 0))
    with np.errstate(over="ignore", invalid="ignore"):
        growth = float(np.abs(W).sum(axis=0).max(initial=0.0)) * float(np.abs(W).sum(axis=1).max(initial=0.0))
    if not (np.isfinite(W).all() and growth <= _ELIMINATION_MAX_GROWTH):
        return None
    Z = np.zeros((n, free.size))
    Z[free, np.arange(free.size)] = 1.0
    Z[basic] = -W
    return np.linalg.qr(Z)[0] if free.size else Z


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
    with np.errstate(invalid="ignore"):  # NaN propagates into the result, which no test accepts
        gap_u = np.where(np.isinf(u), 1.0, u - Az)  # an absent side; NaN stays NaN
        gap_l = np.where(np.isinf(l), 1.0, Az - l)
        upper = np.where(y < 0, 0.0, y * gap_u)  # NaN in y gives NaN, not 0
        lower = np.where(y > 0, 0.0, -y * gap_l)
    comp = max(float(np.abs(upper).max(initial=0.0)), float(np.abs(lower).max(initial=0.0)))
    if np.isnan(l).any() or np.isnan(u).any() or comp != comp:  # a NaN bound, on either side, is never passed
        comp = float("nan")
    return stationarity, stat_scale, comp, max(1.0, float(np.abs(y).max(initial=0.0)))


def complementarity_term(A, l_clipped, u_clipped, row_norms, z, y, mu: float) -> float:
    """The complementarity term ``max_i min(|y_i| ||a_i|| / mu, g_i, sqrt(|y_i| g_i / mu))`` of the estimate.

    Over the rows given (``A`` dense or CSR, ``row_norms`` their 2-norms
    ``||a_i||``, ``y`` non-empty). ``g_i >= 0`` is the distance of
    ``(Az)_i`` to the side ``y_i`` points at; an absent side is given at
    ``±``:data:`~perfect_control.solvers.contract.BOUND_CLIP`, so that a
    multiplier there costs its whole weight ``|y_i| ||a_i|| / mu``. Per row
    it is the cheapest way to complementarity: drop ``y_i``, move onto the
    side, or the bound of a nearly degenerate row. NaN in ``A``, ``z``,
    ``y`` or the side a multiplier points at gives NaN, which no test
    accepts (a NaN on the other side is the violation check's to refuse).
    """
    Az = A @ z
    gap = np.where(y > 0, u_clipped - Az, Az - l_clipped)
    np.maximum(gap, 0.0, out=gap)
    t = np.abs(y) / mu
    comp = np.minimum(np.minimum(t * row_norms, gap), np.sqrt(t * gap))
    return float(comp.max())


def rounding_constants(P, A) -> tuple[float, float, float]:
    """``(sqrt(k) eps, ||P||_inf, ||A'||_inf)`` for the rounding floor of ``r = Pz + q + A'y``.

    ``k`` is the most terms a row of ``r`` sums (the typical, not the
    worst-case, growth of rounding errors is ``sqrt(k) eps``). ``P`` and
    ``A`` dense or sparse (a stored zero of a sparse one counts as a term).
    """
    P_norm = float(abs_sums(P, 1).max(initial=0.0))
    At_norm = float(abs_sums(A, 0).max(initial=0.0))
    if sp.issparse(P) or sp.issparse(A):
        P_terms, A_terms = np.diff(sp.csr_matrix(P).indptr), np.diff(sp.csc_matrix(A).indptr)
    else:
        P_terms, A_terms = np.count_nonzero(P, axis=1), np.count_nonzero(A, axis=0)
    terms = P_terms + A_terms + 1 if P.shape[0] else np.ones(1)
    return math.sqrt(float(np.max(terms, initial=1))) * np.finfo(np.float64).eps, P_norm, At_norm


def abs_sums(M, axis: int) -> np.ndarray:
    """The sums of ``|M|`` along ``axis`` as a 1-d array (``axis=1``: row sums), ``M`` dense or sparse."""
    return np.asarray(abs(M).sum(axis=axis)).ravel()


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


def violation_floor(z_norm: float, rounding: float, A_norm: float) -> float:
    r"""What rounding alone leaves in a computed violation of ``l <= Az <= u``, per entry.

    .. math::  \delta_p = c \sqrt{k}\, \epsilon\, \|A\|_\infty \|z\|_2

    (``c`` = :data:`VIOLATION_FLOOR_FACTOR`, which also covers the rounding of
    a bound ``b ~ Az``). Why it matters: the error estimate from the KKT
    residuals assumes a feasible point. A point that violates its active
    rows by ``delta`` is off by up to ``delta / sigma_min(A_active)``, which
    no residual shows: a bounded one-step QP's stage 2 was accepted 2e-5 off
    with an estimate of 3e-10, its rows violated by 4e-8 (within the primal
    tolerance) and an active row with a coefficient of 0.0037. So the
    residual bound alone is trusted only for a violation within this floor;
    beyond it the violation's effect through the active rows is added to the
    bound, and where that is too large the error is measured (the distance
    to the verified KKT point of the active set, which meets its rows
    exactly).
    """
    return VIOLATION_FLOOR_FACTOR * rounding * A_norm * z_norm


def violation_effect(A, l, u, z, viol: float, primal_tolerance: float, condition: float) -> float:
    """A bound of how far a violation ``viol`` of the active rows moves ``z``: ``sqrt(m_a) viol / sigma_+ sqrt(c)``.

    The active rows are the equality rows and those within
    ``primal_tolerance * max(1, ||Az||_inf)`` of a side; ``sigma_+`` is
    their smallest singular value above the package's rank rule (dependent
    rows allowed: a violation of rows that ``z`` meets lies in their range).
    For ``P = I`` (the minimum-norm stages) ``A_a^+ delta`` is the exact
    first-order effect; ``c = max(1, lambda_max(P) / mu)`` covers a general
    curvature. ``inf`` when the active rows vanish, NaN when ``z`` does.
    """
    Az = A @ z
    if not (math.isfinite(viol) and np.isfinite(Az).all()):
        return math.nan
    slack = primal_tolerance * max(1.0, float(np.abs(Az).max(initial=0.0)))
    with np.errstate(invalid="ignore"):
        near = (l == u) | ~(Az - l > slack) | ~(u - Az > slack)  # NaN counts as near
    rows = A[near]
    rows = rows.toarray() if sp.issparse(rows) else rows  # (a sparse A: the rows near a side, on this rare path)
    if not rows.size:
        return 0.0
    s = np.linalg.svd(rows, compute_uv=False)
    kept = s[s > max(rows.shape) * np.finfo(np.float64).eps * s[0]]
    if not kept.size:
        return math.inf
    return math.sqrt(rows.shape[0]) * viol / float(kept[-1]) * math.sqrt(max(condition, 1.0))


def stationarity_error(P, q, A, z, y, rounding: float, At=None) -> tuple[float, float]:
    """``(||r||_inf, ||r||_2 + delta_2)`` of ``r = Pz + q + A'y``, with its rounding floor ``delta_2``.

    ``delta_2 = sqrt(k) eps (||Pz||_2 + ||q||_2 + ||A'y||_2)`` (``rounding``
    is ``sqrt(k) eps``, :func:`rounding_constants`): from the terms
    themselves, far less pessimistic on a large dense ``P`` than the norm
    product of :func:`residual_floor`. ``At``: ``A'`` when kept (e.g. as CSR), else ``A.T`` is used.
    """
    Pz, Aty = P @ z, (A.T if At is None else At) @ y
    r = Pz + q + Aty
    floor = rounding * (np.linalg.norm(Pz) + np.linalg.norm(q) + np.linalg.norm(Aty))
    return float(np.abs(r).max(initial=0.0)), float(np.linalg.norm(r)) + float(floor)


def drop_absent_multipliers(y: np.ndarray, l: np.ndarray, u: np.ndarray) -> np.ndarray:
    """A copy of ``y`` without the multipliers on absent (infinite) sides: their weight moves into ``r``."""
    y = np.array(y, dtype=np.float64)
    y[((y > 0) & np.isinf(u)) | ((y < 0) & np.isinf(l))] = 0.0  # NaN bounds are not absent sides: kept
    return y
