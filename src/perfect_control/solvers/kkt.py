"""The exact KKT point of the active set an answer indicates: how a refused answer is measured and recovered.

Pure functions on the data ``(P, q, A, l, u)`` of a QP in OSQP's form
(``l <= A z <= u``, duals ``y`` with ``Pz + q + A'y = 0`` and ``y_i > 0`` at
an active upper side). :func:`refine_on_active_set` is a primal-dual
active-set method started from the active set that ``(z, y)`` indicate;
:func:`kkt_solve` solves the KKT system of one active set, and
:class:`KKTFactor` solves it again and again with one factorisation of ``P``
kept across solves (the per-step route of a positive definite ``P``).
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..core._blas import single_threaded_blas

__all__ = [
    "FACTOR_AT_CALL",
    "FACTOR_MAX_VARIABLES",
    "ActiveSetRefiner",
    "KKTFactor",
    "KKTPoint",
    "refine_on_active_set",
    "kkt_solve",
]

#: KKT solves the active-set refinement may spend (each corrects the guessed active set once).
_REFINE_MAX_SOLVES = 10

#: Largest KKT system (variables + active rows) solved densely; larger ones go to SuperLU.
_DENSE_KKT_MAX = 2000

#: Largest positive definite ``P`` (variables) whose inverse :class:`KKTFactor` keeps: ``8 nz^2`` bytes,
#: 72 MB at ``nz = 3000``.
FACTOR_MAX_VARIABLES = 4000

#: The call of an :class:`ActiveSetRefiner` that builds its :class:`KKTFactor` (refinements that recur pay
#: it back; a one-off is solved by :func:`kkt_solve`).
FACTOR_AT_CALL = 2

#: Most refinement steps of :meth:`KKTFactor.solve` (each: two dense products of ``nz x nz``); a step is
#: taken after the first only while the correction exceeds :data:`_FACTOR_SMALL_STEP` ``max(1, ||z||_inf)``,
#: beyond which the error of the computed ``X`` (``cond(P) eps`` relative to the correction) could matter.
_FACTOR_STEPS = 3
_FACTOR_SMALL_STEP = 1e-8


class KKTPoint(NamedTuple):
    """A verified KKT point ``(z, y)`` of a QP and the number of KKT solves it took."""

    z: np.ndarray
    y: np.ndarray
    solves: int


def refine_on_active_set(
    P: np.ndarray,
    q: np.ndarray,
    A: np.ndarray,
    l: np.ndarray,
    u: np.ndarray,
    z: np.ndarray,
    y: np.ndarray,
    *,
    primal_tolerance: float,
    dual_tolerance: float,
    sparse: tuple[sp.spmatrix, sp.spmatrix] | None = None,
    factor: KKTFactor | None = None,
    Pz: np.ndarray | None = None,
) -> KKTPoint | None:
    """The exact KKT point of the active set that ``(z, y)`` indicate, corrected until it is optimal.

    The active set is guessed as OSQP's polish does (row ``i`` at its lower
    side when ``(Az)_i - l_i < -y_i``, at its upper side when
    ``u_i - (Az)_i < y_i``, equality rows always); the KKT system

    .. math::  \\begin{bmatrix} P & A_a^T \\\\ A_a & 0 \\end{bmatrix}
               \\begin{bmatrix} z \\\\ y_a \\end{bmatrix} = \\begin{bmatrix} -q \\\\ b_a \\end{bmatrix}

    is solved (:func:`kkt_solve`: LU with one refinement step; least squares
    if singular). The point is kept only if it is primal feasible (within
    ``primal_tolerance * max(1, ||Az||_inf)``) and dual feasible (every
    inequality multiplier points at its side, within
    ``dual_tolerance * max(1, ||y||_inf)``); otherwise rows with a
    wrong-signed multiplier leave the set, violated rows join it, and the
    system is solved again, at most :data:`_REFINE_MAX_SOLVES` times (a
    primal-dual active-set method). A point that passes is a KKT point of the
    QP, hence its minimiser.

    ``P`` and ``A`` are dense; ``sparse``, the problem's sparse ``(P, A)``,
    is used for systems larger than :data:`_DENSE_KKT_MAX`. With ``factor``
    (a :class:`KKTFactor` of this ``P`` and ``A``) each system is solved by
    it instead, refined from the current point (the first from ``(z, y)``
    itself), and by :func:`kkt_solve` only where it gives no solution
    (dependent active rows); the products with ``A`` then use its sparse copy.
    How a system was solved does not matter to the verdict: the point is
    kept only if it passes the tests above, and a caller judges its
    residuals itself. ``Pz``: ``P @ z`` when the caller has it (for the factor).

    Returns the :class:`KKTPoint`, or ``None`` if no optimal active set was
    found. Costs a factorisation per solve: meant for answers the checks
    refused.
    """
    n = z.size
    if not (np.isfinite(z).all() and np.isfinite(y).all()):
        return None
    eq = l == u
    A_op = A if factor is None else factor.A  # the products: CSR when the factor keeps one
    Az = A_op @ z
    with np.errstate(invalid="ignore"):
        lower = eq | (np.isfinite(l) & (Az - l < -y))
        upper = ~lower & np.isfinite(u) & (u - Az < y)
    seen: set[bytes] = set()
    for solves in range(1, _REFINE_MAX_SOLVES + 1):
        key = lower.tobytes() + upper.tobytes()
        if key in seen:  # cycling
            return None
        seen.add(key)
        rows = np.flatnonzero(lower | upper)
        b = np.where(lower, l, u)[rows]
        sol = None if factor is None else factor.solve(q, rows, b, z, y[rows], Pz)
        Pz = None  # (of the first point only)
        if sol is None:
            sol = kkt_solve(P, q, A, rows, b, sparse=sparse)
        if sol is None:
            return None
        z_new = sol[:n]
        y_new = np.zeros(l.size)
        y_new[rows] = sol[n:]
        z, y = z_new, y_new  # the next system (a corrected set) is refined from this point
        Az = A_op @ z_new
        free = ~(lower | upper)
        slack = primal_tolerance * max(1.0, float(np.abs(Az).max(initial=0.0)))
        with np.errstate(invalid="ignore"):  # written "not <=": NaN counts as a violation, never as a pass
            over = free & ~(Az - u <= slack)
            under = free & ~(l - Az <= slack)
        ytol = dual_tolerance * max(1.0, float(np.abs(y_new).max(initial=0.0)))
        wrong = (lower & ~eq & ~(y_new <= ytol)) | (upper & ~(y_new >= -ytol))
        if not (over.any() or under.any() or wrong.any()):
            y_new[(lower & ~eq & (y_new > 0)) | (upper & (y_new < 0))] = 0.0  # rounding-level wrong signs
            return KKTPoint(z_new, y_new, solves)
        lower = (lower & ~wrong) | under
        upper = (upper & ~wrong) | over
    return None


def kkt_solve(
    P: np.ndarray,
    q: np.ndarray,
    A: np.ndarray,
    rows: np.ndarray,
    b: np.ndarray,
    *,
    sparse: tuple[sp.spmatrix, sp.spmatrix] | None = None,
) -> np.ndarray | None:
    """``[z; y_a]`` of the KKT system of the rows ``rows`` of ``A`` held at ``b`` (see :func:`refine_on_active_set`).

    Up to :data:`_DENSE_KKT_MAX` unknowns the system is factorised densely
    (LU, one refinement step; least squares when singular, also to rounding
    (a pivot below ``(nz + k) eps`` times the largest: LU's answer would be
    noise, seen: multipliers of ``7e13`` for two copies of one active row):
    dependent active rows, or ``P`` singular on them); beyond it, or for a sparse ``P``, by SuperLU on the sparse
    ``(P, A)`` of ``sparse`` (built from the dense ones when not given).
    ``None`` when no finite solution is found.
    """
    n, k = q.size, rows.size
    rhs = np.concatenate([-q, b])  # (a sparse P: a checker that keeps the problem sparse; SuperLU below)
    if n + k <= _DENSE_KKT_MAX and not sp.issparse(P):
        Aa = A[rows]
        K = np.block([[P, Aa.T], [Aa, np.zeros((k, k))]])
        with np.errstate(all="ignore"), warnings.catch_warnings(), single_threaded_blas(n + k):  # see core._blas
            warnings.simplefilter("ignore")  # SciPy's LinAlgWarning on a singular matrix: handled below
            try:
                lu = sla.lu_factor(K, check_finite=False)
                pivots = np.abs(np.diag(lu[0]))
                if not pivots.min() > (n + k) * np.finfo(np.float64).eps * pivots.max():
                    raise np.linalg.LinAlgError  # singular to rounding (dependent rows): LU's answer is noise
                sol = sla.lu_solve(lu, rhs, check_finite=False)
                sol += sla.lu_solve(lu, rhs - K @ sol, check_finite=False)
            except (np.linalg.LinAlgError, ValueError):
                sol = np.full(n + k, np.nan)
            if not np.isfinite(sol).all():  # singular: dependent active rows or P singular on them
                sol = np.linalg.lstsq(K, rhs, rcond=None)[0]
        return sol if np.isfinite(sol).all() else None
    P_sparse, A_sparse = sparse if sparse is not None else (P, A)
    Aa = sp.csr_matrix(A_sparse)[rows]
    K = sp.bmat([[sp.csc_matrix(P_sparse), Aa.T], [Aa, None]], format="csc")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            lu = spla.splu(K)
            sol = lu.solve(rhs)
            sol += lu.solve(rhs - K @ sol)
    except RuntimeError:  # exactly singular
        return None
    return sol if np.isfinite(sol).all() else None


class ActiveSetRefiner:
    """:func:`refine_on_active_set` for one problem's ``P`` and ``A``, with a :class:`KKTFactor` once it pays.

    The :data:`FACTOR_AT_CALL`-th call builds the factor (if ``P`` is
    positive definite and not too large: :meth:`KKTFactor.of`), which every
    later call uses. ``factor`` is ``None`` before, the factor or ``False``
    (not available) after. ``A_prod`` is ``A`` for products (CSR when kept
    so), ``sparse`` the problem's sparse ``(P, A)`` for :func:`kkt_solve`.
    """

    __slots__ = ("P", "A_prod", "sparse", "calls", "factor")

    def __init__(self, P: np.ndarray, A_prod, sparse: tuple[sp.spmatrix, sp.spmatrix]) -> None:
        self.P, self.A_prod, self.sparse = P, A_prod, sparse
        self.calls = 0
        self.factor: KKTFactor | None | bool = None

    def __call__(self, q, A, l, u, z, y, *, primal_tolerance: float, dual_tolerance: float, Pz=None) -> KKTPoint | None:
        """:func:`refine_on_active_set` of ``(z, y)`` on the vectors ``q``, ``l``, ``u`` (``A``: the dense one)."""
        self.calls += 1
        if self.factor is None and self.calls >= FACTOR_AT_CALL:
            self.factor = KKTFactor.of(self.P, self.A_prod) or False
        tolerances = {"primal_tolerance": primal_tolerance, "dual_tolerance": dual_tolerance}
        return refine_on_active_set(
            self.P, q, A, l, u, z, y, **tolerances, sparse=self.sparse, factor=self.factor or None, Pz=Pz
        )  # fmt: skip


class KKTFactor:
    """``X = P^{-1}`` of a positive definite ``P``, kept across solves: the KKT system of any rows, cheaply.

    The KKT system of the rows ``a`` of ``A`` held at ``b``,

    .. math::  \\begin{bmatrix} P & A_a^T \\\\ A_a & 0 \\end{bmatrix}
               \\begin{bmatrix} z \\\\ y_a \\end{bmatrix} = \\begin{bmatrix} -q \\\\ b \\end{bmatrix},

    is solved by the range-space method: for a correction ``(dz, dy)`` of a
    point ``(z, y_a)`` with residuals ``r = Pz + q + A_a^T y_a`` and
    ``g = b - A_a z``,

    .. math::  S\\,dy = -(g + A_a X r), \\qquad dz = -X r - X A_a^T dy,
               \\qquad S = A_a X A_a^T,

    so that a solve costs two products with the dense ``X`` and ``P``
    (``nz^2`` each), the ``nz x k`` block ``X A_a^T`` (``nnz(A_a) nz``) and a
    Cholesky factorisation of the ``k x k`` Schur complement ``S`` (``k`` the
    active rows), instead of a factorisation of the whole system. Started
    from a point near the answer (an active-set solver's), the correction is
    small, so the error of the computed ``X`` (about ``cond(P) eps``
    relative) enters only relative to it; further steps of this iterative
    refinement are taken while the correction is not small
    (:data:`_FACTOR_STEPS`, :data:`_FACTOR_SMALL_STEP`). Nothing here certifies the result:
    :func:`refine_on_active_set` verifies the point and the checker its
    residuals, computed from ``P``, ``q`` and ``A`` themselves.

    Built by :meth:`of` (``None`` when ``P`` is not positive definite or
    larger than :data:`FACTOR_MAX_VARIABLES`): one Cholesky factorisation
    and ``X`` from it, ``nz^3`` flops once.

    When every row of ``A`` is a unit row (one non-zero, equal to 1: the
    input bounds of a condensed MPC) ``A_a`` is a selection of the
    variables ``cols``, and ``X A_a^T = X[:, cols]``, ``S = X[cols, cols]``
    are gathers, not products.

    Attributes: ``P`` (dense), ``A`` and ``At`` (``A'``, both CSR), ``X``, ``cols`` (the variable of each
    row when every row is a unit row, else ``None``).
    """

    __slots__ = ("P", "A", "At", "X", "cols")

    def __init__(self, P: np.ndarray, A: sp.csr_matrix, X: np.ndarray) -> None:
        self.P, self.A, self.X = P, A, X
        self.At = A.T.tocsr()
        unit = A.copy()
        unit.eliminate_zeros()
        one_each = bool((np.diff(unit.indptr) == 1).all() and (unit.data == 1.0).all())
        self.cols = unit.indices.astype(np.intp) if one_each else None

    @classmethod
    def of(cls, P: np.ndarray, A) -> KKTFactor | None:
        """The factor of the dense ``P`` and ``A`` (dense or sparse), or ``None`` (not positive definite, too large)."""
        n = P.shape[0]
        if not 0 < n <= FACTOR_MAX_VARIABLES or sp.issparse(P):  # (a problem kept sparse: no dense inverse)
            return None
        with single_threaded_blas(n), np.errstate(all="ignore"):
            cho = _cholesky(P)
            if cho is None:
                return None
            X = sla.cho_solve(cho, np.eye(n), check_finite=False)
        if not np.isfinite(X).all():
            return None
        return cls(P, sp.csr_matrix(A), np.ascontiguousarray(0.5 * (X + X.T)))

    def solve(
        self, q: np.ndarray, rows: np.ndarray, b: np.ndarray, z: np.ndarray, y_a: np.ndarray, Pz=None
    ) -> np.ndarray | None:
        """``[z; y_a]`` of the KKT system of ``rows`` held at ``b``, refined from ``(z, y_a)``; ``None`` if ``S``
        is not positive definite (dependent active rows) or the result is not finite. ``Pz``: ``P @ z`` when
        the caller has it (saves a product)."""
        P, X, n = self.P, self.X, self.P.shape[0]
        z = np.array(z, dtype=np.float64)
        y_a = np.array(y_a, dtype=np.float64)
        cols = None if self.cols is None else self.cols[rows]
        if cols is None:  # general rows: A_a z, A_a' y_a by the sparse A
            Aa = self.A[rows]
            y = np.zeros(self.A.shape[0])

            def times(v):
                return Aa @ v

            def transposed(w):
                y[rows] = w
                return self.At @ y
        else:  # unit rows: a selection of the variables cols

            def times(v):
                return v[cols]

            def transposed(w):
                return np.bincount(cols, weights=w, minlength=n)

        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if rows.size:
                Gt = X[cols] if cols is not None else np.asarray(Aa @ X)  # A_a X = (X A_a')', rows gathered
                S = Gt[:, cols] if cols is not None else np.asarray(Aa @ Gt.T)
                G = Gt.T
                cho = _cholesky(S)
                if cho is None:
                    return None
            for _ in range(_FACTOR_STEPS):
                r = (P @ z if Pz is None else Pz) + q
                Pz = None
                if rows.size:
                    r += transposed(y_a)
                    Xr = X @ r
                    dy = -sla.cho_solve(cho, (b - times(z)) + times(Xr), check_finite=False)
                    dz = Xr + G @ dy
                    y_a += dy
                else:
                    dz = X @ r
                z -= dz
                if not np.abs(dz).max(initial=0.0) > _FACTOR_SMALL_STEP * max(1.0, float(np.abs(z).max(initial=0.0))):
                    break  # (NaN too: the result is refused below)
        sol = np.concatenate([z, y_a])
        return sol if np.isfinite(sol).all() else None


def _cholesky(M: np.ndarray):
    """SciPy's Cholesky factor of the symmetric part of ``M``, or ``None`` when ``M`` is not positive definite
    to working precision (a pivot ``L_ii^2`` at most ``k eps ||M||_inf``, ``k`` its size)."""
    k = M.shape[0]
    try:
        cho = sla.cho_factor(0.5 * (M + M.T), lower=True, check_finite=False)
    except (np.linalg.LinAlgError, ValueError):
        return None
    if not np.diag(cho[0]).min() ** 2 > k * np.finfo(np.float64).eps * float(np.abs(M).sum(axis=1).max()):
        return None  # (NaN too)
    return cho
