"""The exact KKT point of the active set an answer indicates: how a refused answer is measured and recovered.

Pure functions on the data ``(P, q, A, l, u)`` of a QP in OSQP's form
(``l <= A z <= u``, duals ``y`` with ``Pz + q + A'y = 0`` and ``y_i > 0`` at
an active upper side). :func:`refine_on_active_set` is a primal-dual
active-set method started from the active set that ``(z, y)`` indicate;
:func:`kkt_solve` solves the KKT system of one active set.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..core._blas import single_threaded_blas

__all__ = ["KKTPoint", "refine_on_active_set", "kkt_solve"]

#: KKT solves the active-set refinement may spend (each corrects the guessed active set once).
_REFINE_MAX_SOLVES = 10

#: Largest KKT system (variables + active rows) solved densely; larger ones go to SuperLU.
_DENSE_KKT_MAX = 2000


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
    is used for systems larger than :data:`_DENSE_KKT_MAX`.

    Returns the :class:`KKTPoint`, or ``None`` if no optimal active set was
    found. Costs a factorisation per solve: meant for answers the checks
    refused.
    """
    n = z.size
    if not (np.isfinite(z).all() and np.isfinite(y).all()):
        return None
    eq = l == u
    Az = A @ z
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
        sol = kkt_solve(P, q, A, rows, np.where(lower, l, u)[rows], sparse=sparse)
        if sol is None:
            return None
        z_new = sol[:n]
        y_new = np.zeros(l.size)
        y_new[rows] = sol[n:]
        Az = A @ z_new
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
    (LU, one refinement step; least squares when singular: dependent active
    rows, or ``P`` singular on them); beyond it by SuperLU on the sparse
    ``(P, A)`` of ``sparse`` (built from the dense ones when not given).
    ``None`` when no finite solution is found.
    """
    n, k = q.size, rows.size
    rhs = np.concatenate([-q, b])
    if n + k <= _DENSE_KKT_MAX:
        Aa = A[rows]
        K = np.block([[P, Aa.T], [Aa, np.zeros((k, k))]])
        with np.errstate(all="ignore"), warnings.catch_warnings(), single_threaded_blas(n + k):  # see core._blas
            warnings.simplefilter("ignore")  # SciPy's LinAlgWarning on a singular matrix: handled below
            try:
                lu = sla.lu_factor(K, check_finite=False)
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
