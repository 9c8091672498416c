"""The one contract between QP builders and solver adapters.

A problem is held in OSQP's form,

.. math::  \\min_z \\tfrac12 z^T P z + q^T z \\quad \\text{s.t.} \\quad l \\le A z \\le u,

(equality rows have ``l = u``; ``±inf`` marks a missing side). Matrices are
fixed when a solver is set up; per step only the vectors ``q``, ``l``, ``u``
change, as in OSQP's ``update``. Every solve returns a :class:`QPSolution`
carrying a :class:`SolveRecord`; a failed or inaccurate solve raises
:class:`~perfect_control.errors.SolverError` (or ``InfeasibleError``) with
that record attached, never a silently wrong ``z``.

How an answer is judged (:class:`CheckedSolver`)
    A residual means nothing without the curvature it is divided by: a
    stationarity residual ``r = Pz + q + A'y`` moves the minimiser by about
    ``||r|| / mu``, with ``mu`` the smallest eigenvalue of ``P`` on the
    directions the equality rows leave free (:func:`curvature`). On an MPC
    with input weight ``1e-3`` (``mu = 2e-3``) a residual of ``2.4e-6`` —
    "small" against ``||q|| = 43`` — is an input error of ``1e-3``. So when
    ``mu > 0`` the answer is accepted only if the error it implies,
    ``||r||_2 / mu`` plus the complementarity term (see :meth:`CheckedSolver._assess`),
    is at most ``dual_tolerance * max(1, ||z||_inf)``. When ``mu = 0`` the
    minimiser is not unique (``P`` singular on the feasible directions) and no
    error in ``z`` can be bounded: the residuals are then judged relative to
    the size of the terms, as before.
"""

from __future__ import annotations

import ctypes
import io
import math
import os
import sys
import warnings
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .._frozen import fast_init
from ..errors import InfeasibleError, InvalidParameterError, SolverError

__all__ = [
    "QPProblem",
    "SolveRecord",
    "QPSolution",
    "QPSolver",
    "Tolerance",
    "DEFAULT_PRIMAL_TOLERANCE",
    "DEFAULT_DUAL_TOLERANCE",
    "CURVATURE_MAX_VARIABLES",
    "primal_violation",
    "split_box_rows",
    "curvature",
    "silenced",
    "CheckedSolver",
    "BackendSolver",
]


@dataclass(frozen=True)
class QPProblem:
    """``min 1/2 z'Pz + q'z  s.t.  l <= A z <= u`` with ``P`` (nz, nz) symmetric PSD, ``A`` (m, nz).

    ``P`` and ``A`` are scipy CSC matrices (upper triangle of ``P`` is what
    OSQP reads; adapters symmetrise as their solver needs).
    """

    P: sp.csc_matrix
    q: np.ndarray
    A: sp.csc_matrix
    l: np.ndarray
    u: np.ndarray

    @property
    def n_variables(self) -> int:
        return self.P.shape[0]

    @property
    def n_constraints(self) -> int:
        return self.A.shape[0]


@fast_init
@dataclass(frozen=True, init=False)
class SolveRecord:
    """What a solver said about one solve (qpsolvers' ``Solution`` spirit).

    Attributes
    ----------
    solver: the solver's name as given to :func:`make_solver`, e.g. ``"osqp"``.
    status: the solver's own status text (``"solved"``, ``"primal infeasible"``, ...), with what the
        adapter did beyond the solver (e.g. ``"solved (polish unsuccessful, refined on its active set)"``).
    success: whether the package accepted the answer.
    iterations: iteration count, when the solver reports one.
    objective: ``1/2 z'Pz + q'z`` at the returned point.
    primal_residual: ``max`` violation of ``l <= A z <= u``.
    dual_residual: the stationarity residual ``||P z + q + A' y||_inf`` — the solver's own
        (OSQP's unscaled ``dual_res``) or computed from the returned duals; ``nan`` without duals.
    solve_time: wall time of the solve call, seconds (refinements and re-solves included).
    raw: the solver's raw result object, for inspection.
    error_estimate: the error ``||z - z*||`` the residuals imply through the curvature of ``P``
        (see :class:`CheckedSolver`); ``nan`` when it cannot be bounded (non-unique minimiser,
        no duals, or a failed solve).
    rejection: why the package refused the answer, naming each failed check with its numbers
        (``""`` when accepted).
    """

    solver: str
    status: str
    success: bool
    iterations: int | None
    objective: float
    primal_residual: float
    dual_residual: float
    solve_time: float
    raw: Any = None
    error_estimate: float = float("nan")
    rejection: str = ""


@fast_init
@dataclass(frozen=True, init=False)
class QPSolution:
    """A primal solution ``z``, the duals of ``l <= A z <= u`` when known, and the record."""

    z: np.ndarray
    dual: np.ndarray | None
    record: SolveRecord


class QPSolver(ABC):
    """A solver set up once for a problem's matrices; :meth:`solve` updates only vectors."""

    name: str

    @abstractmethod
    def solve(
        self,
        q: np.ndarray | None = None,
        l: np.ndarray | None = None,
        u: np.ndarray | None = None,
    ) -> QPSolution:
        """Solve with the given vectors (``None`` keeps the previous ones); warm started where supported."""


@dataclass(frozen=True)
class Tolerance:
    """A tolerance kept as data, with the reason it has the value it has."""

    value: float
    reason: str


#: Accepted violation of ``l <= A z <= u``, relative to ``max(1, ||A z||_inf)``.
DEFAULT_PRIMAL_TOLERANCE = Tolerance(
    1e-7,
    "Every solver is run at tolerances of 1e-9 or tighter; a violation above 1e-7 (relative) means the "
    "returned point is not the solution, whatever the solver's status says.",
)


#: Accepted error of ``z`` implied by the KKT residuals (see :class:`CheckedSolver`).
DEFAULT_DUAL_TOLERANCE = Tolerance(
    1e-6,
    "The issues require agreement with an exact active-set solution to 1e-6: an answer whose residuals imply "
    "an error ||r||/mu above 1e-6 x max(1, ||z||) is refused (seen: OSQP 'solved' with a stationarity "
    "residual of 2.4e-6 on a curvature of 2e-3, off by 8e-4). Without curvature (singular P) the residuals "
    "are judged relative to the size of the terms (seen: ProxQP complementarity 1e-5, off by that much).",
)

#: Bounds beyond this are absent sides (OSQP's ``OSQP_INFTY``); infinite ones are clipped to it where
#: arithmetic needs finite numbers.
BOUND_CLIP = 1e30

#: Largest problem whose curvature is computed (a dense eigenvalue problem, once per solver): beyond it
#: the residuals are judged relative to the size of the terms only.
CURVATURE_MAX_VARIABLES = 4000

#: A curvature below this times ``nz * eps * lambda_max`` is rounding: ``P`` is singular there.
_SINGULAR_FACTOR = 10.0

#: Above this many entries a sparse block of ``A`` (density at most :data:`_SPARSE_DENSITY`) is multiplied
#: as CSR in the per-step checks.
_DENSE_PRODUCT_MAX = 20_000
_SPARSE_DENSITY = 0.1

#: KKT solves the active-set refinement may spend (each corrects the guessed active set once).
_REFINE_MAX_SOLVES = 10

#: Largest KKT system (variables + active rows) the refinement solves densely; larger ones go to SuperLU.
_DENSE_KKT_MAX = 2000


def primal_violation(A: np.ndarray, z: np.ndarray, l: np.ndarray, u: np.ndarray) -> float:
    """The largest violation of ``l <= A z <= u`` for a dense ``A``: ``max_i max(l_i - (Az)_i, (Az)_i - u_i, 0)``.

    It is ``nan`` when ``z`` holds NaN, so that such a point is never accepted.
    """
    if A.shape[0] == 0:
        return 0.0 if np.isfinite(z).all() else float("nan")
    Az = A @ z
    viol = float(np.maximum(l - Az, Az - u).max())  # nan propagates
    return viol if (viol > 0.0 or viol != viol) else 0.0


def split_box_rows(A: sp.spmatrix) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split the rows of ``A`` into simple bounds on single variables and general rows.

    A row with exactly one non-zero, equal to 1, bounds one variable
    (``l_i <= z_j <= u_i``); solvers with a separate box (``lb <= z <= ub``)
    handle those better. Only the first such row of each variable is taken.

    Returns
    -------
    box_rows, box_vars, general_rows:
        Row indices of the bound rows, the variable each bounds, and the
        indices of the remaining rows.
    """
    A = sp.csr_matrix(A)
    box_rows: list[int] = []
    box_vars: list[int] = []
    taken: set[int] = set()
    for i in range(A.shape[0]):
        start, stop = A.indptr[i], A.indptr[i + 1]
        data = A.data[start:stop]
        nonzero = data != 0
        if np.count_nonzero(nonzero) == 1 and data[nonzero][0] == 1.0:
            j = int(A.indices[start:stop][nonzero][0])
            if j not in taken:
                taken.add(j)
                box_rows.append(i)
                box_vars.append(j)
    general = np.setdiff1d(np.arange(A.shape[0]), np.asarray(box_rows, dtype=int))
    return np.asarray(box_rows, dtype=int), np.asarray(box_vars, dtype=int), general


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


def _load_libc_fflush():
    try:
        libc = ctypes.CDLL(None)
        fflush = libc.fflush
        fflush.argtypes = [ctypes.c_void_p]
        fflush.restype = ctypes.c_int
        return fflush
    except (OSError, AttributeError):  # pragma: no cover - no C library to flush (e.g. some Windows builds)
        return None


_libc_fflush = _load_libc_fflush()


def _flush_c_streams() -> None:
    """Flush C stdio buffers: text a solver printed must reach the descriptor we point at devnull."""
    if _libc_fflush is not None:
        _libc_fflush(None)


def _flush_python_streams() -> None:
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (AttributeError, ValueError):  # pragma: no cover - closed or replaced streams
            pass


class _NullStream(io.TextIOBase):
    """A text stream that discards what is written to it."""

    def write(self, text: str) -> int:
        return len(text)


_NULL_STREAM = _NullStream()


class silenced:
    """Context manager sending file descriptors 1 and 2 to ``os.devnull`` (C output included).

    Solver libraries print from C, either with ``printf`` (qpOASES, HiGHS,
    CasADi plugins), which ``contextlib.redirect_stdout`` cannot catch, or
    through Python's ``sys.stdout`` (OSQP's Python build, whose polish prints
    "Polishing not needed ..." whatever its ``verbose`` setting; CasADi's
    messages). This redirects both the descriptors and the Python streams,
    and restores them on exit. Does nothing when ``active`` is false
    (``verbose=True``). One instance may be entered again and again (not
    nested), so a hot loop can keep it.

    Parameters
    ----------
    active:
        Whether to silence at all.
    fds:
        The descriptors to silence; ``()`` for a library that prints only
        through Python (OSQP), which makes the context almost free.
    python_streams:
        Also replace ``sys.stdout``/``sys.stderr`` by a sink.
    """

    __slots__ = ("active", "fds", "python_streams", "_saved", "_streams")
    _devnull: int | None = None

    def __init__(self, active: bool = True, fds: tuple[int, ...] = (1, 2), python_streams: bool = True) -> None:
        self.active = bool(active)
        self.fds = tuple(fds)
        self.python_streams = bool(python_streams)
        self._saved: list[int] = []
        self._streams: tuple = ()

    def __enter__(self) -> silenced:
        if self.active:
            if self.fds:
                _flush_c_streams()  # what others printed before goes where it was meant to
                _flush_python_streams()
                if silenced._devnull is None:
                    silenced._devnull = os.open(os.devnull, os.O_WRONLY)
                self._saved = [os.dup(fd) for fd in self.fds]
                for fd in self.fds:
                    os.dup2(silenced._devnull, fd)
            if self.python_streams:
                self._streams = (sys.stdout, sys.stderr)
                sys.stdout = sys.stderr = _NULL_STREAM
        return self

    def __exit__(self, *exc: object) -> None:
        if self.active:
            if self.python_streams:
                sys.stdout, sys.stderr = self._streams
                self._streams = ()
            if self.fds:
                _flush_c_streams()  # what the solver printed goes to devnull, not to the restored descriptor
                for fd, saved in zip(self.fds, self._saved):
                    os.dup2(saved, fd)
                    os.close(saved)
                self._saved = []


@fast_init
@dataclass(frozen=True, init=False)
class _Assessment:
    """The checks of one answer (see :meth:`CheckedSolver._assess`); ``failures`` names each failed one.

    ``kkt_point`` is the verified KKT point ``(z, y, KKT solves)`` the answer was measured against, when
    the residual bounds alone could not settle the matter (``None`` otherwise); ``refined`` says whether
    that was attempted.
    """

    violation: float
    stationarity: float
    error_estimate: float
    failures: tuple[str, ...]
    kkt_point: tuple[np.ndarray, np.ndarray, int] | None = None
    refined: bool = False

    @property
    def accepted(self) -> bool:
        return not self.failures


class CheckedSolver(QPSolver):
    """Shared machinery of the adapters: current vectors, the accuracy checks, the record.

    Subclasses set up their solver in ``__init__`` (after calling
    ``super().__init__``) and implement :meth:`solve` by calling
    :meth:`_take_vectors` first and :meth:`_finish` last.

    An answer ``z`` with duals ``y`` (OSQP's sign convention:
    ``Pz + q + A'y = 0``, ``y_i > 0`` at an active upper side) is accepted when

    - the solver reports success;
    - the constraint violation ``max(l - Az, Az - u, 0)`` is at most
      ``primal_tolerance * max(1, ||Az||_inf)``;
    - with a curvature ``mu > 0`` (:meth:`curvature`): the error the KKT
      residuals imply,

      .. math::  e = \\frac{\\|Pz + q + A^T y\\|_2}{\\mu}
                 + \\max_i \\min\\Big(\\frac{|y_i| \\|a_i\\|}{\\mu},\\ g_i,\\ \\sqrt{|y_i| g_i / \\mu}\\Big),

      is at most ``dual_tolerance * max(1, ||z||_inf)``; ``g_i >= 0`` is the
      distance of ``(Az)_i`` to the side ``y_i`` points at and ``a_i`` row
      ``i`` of ``A`` (a multiplier on an absent side is dropped first, which
      moves its weight into the residual). The first term is the first-order
      error of the minimiser; the second estimates the complementarity error
      by the cheapest way to make row ``i`` complementary: drop its
      multiplier (an inactive row of an interior-point answer, ``y_i g_i``
      at the barrier level), move ``z`` onto its side (an active row
      ``g_i`` short of it), or, for a nearly degenerate row, the bound
      ``sqrt(|y_i| g_i / mu)`` that follows from
      ``mu ||z - z*||^2 <= r'(z - z*) + sum_i |y_i| g_i``. With only the
      solver's own ``||r||_inf`` (OSQP) the cheap bound
      ``sqrt(nz) ||r||_inf / mu`` is tried first; the exact terms are
      computed from ``y`` only when it does not already settle the matter.
      ``e`` is a bound for the worst direction (the residual could lie along
      the eigenvector of ``mu``); when it exceeds the tolerance the actual
      error is measured instead: the distance ``||z - z_kkt||_inf`` to the
      verified KKT point of the active set that ``(z, y)`` indicate
      (:meth:`_refine_on_active_set`, a factorisation paid only then; seen:
      HiGHS on a Tikhonov QP with ``mu = 1e-6``, bound 7e-2, actual error
      9e-7). Without such a point the bound decides;
    - with ``mu = 0`` (or not computed, see :data:`CURVATURE_MAX_VARIABLES`):
      the stationarity residual ``||r||_inf`` is at most
      ``dual_tolerance * max(1, ||q||_inf, ||Pz||_inf, ||A'y||_inf)`` and the
      complementarity ``max_i |y_i| * (distance of (Az)_i to the side y_i
      points at; 1 if that side is absent)`` at most
      ``dual_tolerance * max(1, ||y||_inf)``.

    Without duals (and without the solver's own residual) the primal test and
    the solver's status decide. A refused answer raises
    :class:`~perfect_control.errors.SolverError` whose message and
    ``record.rejection`` name each failed check with its numbers.

    Attributes
    ----------
    name: the name given to :func:`~perfect_control.solvers.make_solver`.
    problem: the problem the solver was set up with (its matrices are fixed).
    primal_tolerance, dual_tolerance: the two tolerances above.
    verbose: whether the solver may print.
    """

    def __init__(
        self,
        name: str,
        problem: QPProblem,
        primal_tolerance: float,
        verbose: bool,
        dual_tolerance: float | None = None,
    ) -> None:
        self.name = name
        self.problem = problem
        self.primal_tolerance = float(primal_tolerance)
        self.dual_tolerance = float(DEFAULT_DUAL_TOLERANCE.value if dual_tolerance is None else dual_tolerance)
        self.verbose = bool(verbose)
        self._P = np.ascontiguousarray(problem.P.toarray(), dtype=np.float64)  # C order: faster products
        self._A = np.ascontiguousarray(problem.A.toarray(), dtype=np.float64)
        self._q = np.array(problem.q, dtype=np.float64)
        self._l = np.array(problem.l, dtype=np.float64)
        self._u = np.array(problem.u, dtype=np.float64)
        self._l_clipped = np.maximum(self._l, -BOUND_CLIP)
        self._u_clipped = np.minimum(self._u, BOUND_CLIP)
        self._row_norms = np.linalg.norm(self._A, axis=1)
        self._sqrt_nz = math.sqrt(max(problem.n_variables, 1))
        # For the rounding floor of r = Pz + q + A'y (:meth:`_residual_floor`): ||P||_inf, ||A'||_inf, and
        # sqrt(k) eps with k the most terms a row of r sums (the typical, not the worst-case, growth).
        absP, absA = np.abs(self._P), np.abs(self._A)
        self._P_norm = float(absP.sum(axis=1).max(initial=0.0))
        self._At_norm = float(absA.sum(axis=0).max(initial=0.0))
        terms = np.count_nonzero(absP, axis=1) + np.count_nonzero(absA, axis=0) + 1 if self._P.size else np.ones(1)
        self._rounding = math.sqrt(float(np.max(terms, initial=1))) * np.finfo(np.float64).eps
        self._mu: float | None = None  # curvature, computed at the first check that needs it
        self._set_rows(np.zeros(0, dtype=int), np.arange(self._l.size))  # the rows mu was computed for
        self._bounds_changed = False

    def _take_vectors(self, q, l, u) -> None:
        """Keep the vectors of this solve (``None`` keeps the previous one), and ``l``, ``u`` clipped.

        The clipped copies ``_l_clipped``, ``_u_clipped`` hold ``±``:data:`BOUND_CLIP`
        for an absent side: what OSQP is given, and what keeps ``0 x inf``
        out of :meth:`_complementarity`.
        """
        if q is not None:
            self._q = q
        if l is not None:
            self._l = l
            self._l_clipped = np.maximum(l, -BOUND_CLIP)
            self._bounds_changed = True
        if u is not None:
            self._u = u
            self._u_clipped = np.minimum(u, BOUND_CLIP)
            self._bounds_changed = True

    # ------------------------------------------------------------------ curvature
    def curvature(self) -> float:
        """``mu`` of :func:`curvature` for the current equality rows (``l == u``), computed once.

        It is recomputed only when a row it was computed with stops being an
        equality (new equality rows only raise the true curvature, so the
        cached value stays a valid lower bound).
        """
        if self._mu is not None:
            eq = self._eq_rows
            # l is u (one array, as the one-step plans pass): every row is still an equality, no test needed
            if (
                not self._bounds_changed
                or not self._eq_count
                or self._l is self._u
                or (self._l[eq] == self._u[eq]).all()
            ):
                self._bounds_changed = False
                return self._mu
        is_eq = self._l == self._u
        eq = np.flatnonzero(is_eq)
        self._set_rows(eq, np.flatnonzero(~is_eq))
        self._mu = curvature(self._P, self._A[eq] if eq.size else None)
        self._bounds_changed = False
        return self._mu

    def _set_rows(self, eq: np.ndarray, ineq: np.ndarray) -> None:
        """Keep the equality rows ``mu`` is computed for, and the others with their part of ``A``.

        A block of rows (the dynamics of a sparse MPC, its bounds) is kept as
        a slice: a view per step, not a gather.
        """

        def block(rows: np.ndarray):
            return slice(int(rows[0]), int(rows[-1]) + 1) if rows.size and rows[-1] - rows[0] + 1 == rows.size else rows

        self._eq_rows, self._eq_count = block(eq), eq.size
        self._ineq_rows = block(ineq)
        A_ineq = self._A[ineq]
        nnz = np.count_nonzero(A_ineq)
        # a large, sparse block (a sparse MPC's bounds) is multiplied as CSR: scipy's per-call cost (~8 µs)
        # is paid back above ~2e4 entries (random n = 20, nu = 30 MPC at N = 20: 97 -> 50 µs per check)
        sparse = A_ineq.size > _DENSE_PRODUCT_MAX and nnz <= _SPARSE_DENSITY * A_ineq.size
        self._A_ineq = sp.csr_matrix(A_ineq) if sparse else np.ascontiguousarray(A_ineq)
        self._row_norms_ineq = self._row_norms[ineq]

    def _seed_curvature(self, eigenvalues: np.ndarray) -> None:
        """Take ``mu`` from the ascending eigenvalues of ``P`` when no row is an equality (saves a solve)."""
        if self._mu is None and not np.any(self._l == self._u) and eigenvalues.size:
            top = max(float(eigenvalues[-1]), 0.0)
            mu = float(eigenvalues[0])
            small = _SINGULAR_FACTOR * eigenvalues.size * np.finfo(float).eps * top
            self._mu = 0.0 if mu <= small else mu
            self._set_rows(np.zeros(0, dtype=int), np.arange(self._l.size))

    # ------------------------------------------------------------------ residuals
    def _objective(self, z: np.ndarray) -> float:
        return float(0.5 * z @ (self._P @ z) + self._q @ z)

    def _kkt_residuals(self, z: np.ndarray, y: np.ndarray) -> tuple[float, float, float, float]:
        """``(stationarity, its scale, complementarity, its scale)`` of ``(z, y)``, the relative test (``mu = 0``)."""
        Pz, Aty, Az = self._P @ z, self._A.T @ y, self._A @ z
        stationarity = float(np.abs(Pz + self._q + Aty).max(initial=0.0))
        stat_scale = max(
            1.0,
            float(np.abs(self._q).max(initial=0.0)),
            float(np.abs(Pz).max(initial=0.0)),
            float(np.abs(Aty).max(initial=0.0)),
        )
        # A multiplier on an absent (infinite) side must itself vanish: count |y_i| there.
        gap_u = np.where(np.isfinite(self._u), self._u - Az, 1.0)
        gap_l = np.where(np.isfinite(self._l), Az - self._l, 1.0)
        upper = np.where(y > 0, y * gap_u, 0.0)
        lower = np.where(y < 0, -y * gap_l, 0.0)
        comp = max(float(np.abs(upper).max(initial=0.0)), float(np.abs(lower).max(initial=0.0)))
        return stationarity, stat_scale, comp, max(1.0, float(np.abs(y).max(initial=0.0)))

    def _complementarity(self, z: np.ndarray, y: np.ndarray, mu: float) -> float:
        """The complementarity term ``max_i min(|y_i| ||a_i|| / mu, g_i, sqrt(|y_i| g_i / mu))`` of the estimate.

        ``g_i >= 0`` is the distance of ``(Az)_i`` to the side ``y_i`` points
        at; an absent side is taken at :data:`BOUND_CLIP`, so that a
        multiplier there costs its whole weight ``|y_i| ||a_i|| / mu``. A
        multiplier of the wrong sign — seen from a polish on a wrongly
        guessed active set, whose stationarity residual is at rounding level
        — is counted here. Only the rows that were not equalities at the last
        :meth:`curvature` (which every caller has just run) count: on an
        equality row any sign is right, and ``g_i`` is its violation, tested
        already. NaN in ``z`` or ``y`` gives NaN, which no test accepts.
        """
        if self._l is self._u:
            return 0.0
        rows = self._ineq_rows  # the equality rows of the last curvature() check need no sign
        y = np.asarray(y, dtype=np.float64)[rows]
        if not y.size:
            return 0.0
        Az = self._A_ineq @ z
        gap = np.where(y > 0, self._u_clipped[rows] - Az, Az - self._l_clipped[rows])
        np.maximum(gap, 0.0, out=gap)
        t = np.abs(y) / mu
        # per row the cheapest way to complementarity: drop y_i, move onto the side, or the degenerate bound
        comp = np.minimum(np.minimum(t * self._row_norms_ineq, gap), np.sqrt(t * gap))
        return float(comp.max())

    def _residual_floor(self, z: np.ndarray, y: np.ndarray) -> float:
        r"""A cheap upper bound of what rounding alone leaves in a computed ``r = Pz + q + A'y``, per entry.

        .. math::  \delta = \sqrt{k}\, \epsilon \,(\|P\|_\infty \|z\|_2 + \|q\|_2
                   + \|A^T\|_\infty \|y\|_2)

        (``k`` the most terms a row sums; the 2-norms bound the inf-norms of the
        rounding analysis). A residual at or below it says nothing more: on a
        curvature ``mu`` the minimiser is only determined to about
        ``sqrt(nz) delta / mu`` (seen: Tikhonov ``eps = 1e-10`` on example C, a
        computed residual of exactly 0 at a point 4.4e-7 off). The per-step
        path uses this bound (no products needed); an answer it refuses goes to
        the full checks, whose floor :meth:`_error_terms` takes from the
        computed terms ``||Pz||_2 + ||q||_2 + ||A'y||_2`` instead.
        """
        # one dot product each, no temporaries: cheap on the per-step path
        q = self._q
        zn, qn = math.sqrt(z.dot(z)), math.sqrt(q.dot(q))
        yn = math.sqrt(y.dot(y)) if y.size else 0.0
        return self._rounding * (self._P_norm * zn + qn + self._At_norm * yn)

    def _error_terms(self, z: np.ndarray, y: np.ndarray, mu: float) -> tuple[float, float, float]:
        """``(||r||_inf, ||r||_2 + delta_2, complementarity term)`` of the error estimate.

        See the class docstring; ``delta_2 = sqrt(k) eps (||Pz||_2 + ||q||_2 +
        ||A'y||_2)`` is the rounding floor of the computed ``r`` (see
        :meth:`_residual_floor`). A multiplier on an absent side is dropped
        first, which moves its weight into the residual ``r``.
        """
        y = np.array(y, dtype=np.float64)
        y[((y > 0) & ~np.isfinite(self._u)) | ((y < 0) & ~np.isfinite(self._l))] = 0.0
        Pz, Aty = self._P @ z, self._A.T @ y
        r = Pz + self._q + Aty
        comp = self._complementarity(z, y, mu)
        # the rounding floor from the terms themselves (||Pz||, not ||P|| ||z||: far less pessimistic on a
        # large dense P — the condensed MPC of the benchmarks' random plant at N = 50, where the bound of
        # _residual_floor is 1e5 times too large)
        floor = self._rounding * (np.linalg.norm(Pz) + np.linalg.norm(self._q) + np.linalg.norm(Aty))
        r2 = float(np.linalg.norm(r)) + float(floor)
        return float(np.abs(r).max(initial=0.0)), r2, comp

    def _quick_accept(self, z: np.ndarray, y: np.ndarray, violation: float, stationarity: float) -> float | None:
        """The per-step path of :meth:`_assess`: the estimate if the cheap bound accepts ``(z, y)``, else ``None``.

        With the solver's own constraint violation and ``||Pz + q + A'y||_inf``
        (OSQP's unscaled ``prim_res`` and ``dual_res``): accepted when the
        violation is at most ``primal_tolerance``, the curvature ``mu`` is
        positive, and ``sqrt(nz) (||r||_inf + delta) / mu`` (``delta`` the
        rounding floor, :meth:`_residual_floor`) plus the complementarity term
        (:meth:`_complementarity`) is at most ``dual_tolerance``. ``None``
        sends the answer to the full checks, which may still accept it.
        """
        if not violation <= self.primal_tolerance:  # also nan
            return None
        mu = self.curvature()
        if not mu > 0.0:  # singular P, or not computed
            return None
        estimate = self._cheap_estimate(z, y, stationarity, mu, self.dual_tolerance)
        return estimate if estimate <= self.dual_tolerance else None

    def _cheap_estimate(self, z: np.ndarray, y: np.ndarray, stationarity: float, mu: float, stop: float) -> float:
        """``sqrt(nz) (||r||_inf + delta) / mu`` plus the complementarity term, from the solver's own ``||r||_inf``.

        The complementarity term (:meth:`_complementarity`, skipped for an
        empty ``y``) is only added when the first part is at most ``stop``:
        beyond it the estimate already fails whatever the term is.
        """
        estimate = self._sqrt_nz * (stationarity + self._residual_floor(z, y)) / mu
        if estimate <= stop and y.size:
            estimate += self._complementarity(z, y, mu)
        return estimate

    def _assess(
        self,
        z: np.ndarray,
        dual: np.ndarray | None,
        *,
        ok: bool,
        dual_residual: float | None = None,
        violation: float | None = None,
        refine: bool = True,
    ) -> _Assessment:
        """Run the checks of the class docstring on ``(z, dual)``; the solver's own figures when trusted.

        ``violation`` and ``dual_residual`` are the solver's reports of the
        constraint violation and of ``||Pz + q + A'y||_inf`` (OSQP's unscaled
        ``prim_res`` and ``dual_res``); otherwise they are computed here.
        The dual checks run only when the solver reports success and the
        point is feasible. ``refine=False`` lets the bound decide without
        measuring the actual error (no factorisation: for a first pass that a
        more accurate solve will follow if it is refused).
        """
        failures: list[str] = []
        viol = primal_violation(self._A, z, self._l, self._u) if violation is None else float(violation)
        tol = self.primal_tolerance
        accurate = viol <= tol  # False for nan; the relative test is only needed (and paid) above tol
        if not accurate:
            scale = max(1.0, float(np.abs(self._A @ z).max(initial=0.0))) if viol == viol else 1.0
            accurate = viol <= tol * scale
            if not accurate:
                failures.append(
                    f"constraint violation {viol:.3g} > tolerance {tol:.1g} x max(1, ||Az||_inf) = {tol * scale:.3g}"
                )
        stationarity = float("nan") if dual_residual is None else float(dual_residual)
        estimate = float("nan")
        if not (ok and accurate):
            return _Assessment(viol, stationarity, estimate, tuple(failures))
        if dual is None and self._l.size == 0:
            dual = np.zeros(0)
        if dual is None and dual_residual is None:  # nothing to judge optimality by
            return _Assessment(viol, stationarity, estimate, ())
        dtol = self.dual_tolerance
        mu = self.curvature()
        if mu > 0.0:  # False for nan: not computed
            comp, tried = 0.0, False
            limit = dtol * max(1.0, float(np.abs(z).max(initial=0.0)))
            if dual_residual is not None:  # the solver's own residual: the cheap bound first (as _quick_accept)
                y = np.zeros(0) if dual is None else np.asarray(dual, dtype=np.float64)
                estimate = self._cheap_estimate(z, y, stationarity, mu, limit)
                if estimate <= dtol:  # within the tolerance whatever ||z||
                    return _Assessment(viol, stationarity, estimate, ())
            if not estimate <= limit and dual is not None:  # also when estimate is nan
                y = np.asarray(dual, dtype=np.float64)
                stationarity, r2, comp = self._error_terms(z, y, mu)
                estimate = r2 / mu + comp
                if not estimate <= limit and refine:  # the bound is for the worst direction: measure the error
                    tried = True
                    point = self._refine_on_active_set(z, y)
                    if point is not None:
                        distance = float(np.abs(z - point[0]).max(initial=0.0))
                        # The KKT point is itself computed in floating point: its residuals are rounding, not
                        # zero, and on a curvature mu they allow an error of ||r_kkt|| / mu (seen: Tikhonov
                        # eps = 1e-13, cond(P) ~ 1e13, the KKT point 2.5e-3 off the minimiser). Measured
                        # error = distance + that bound: what is certified, not what is hoped.
                        _, r2_kkt, comp_kkt = self._error_terms(point[0], point[1], mu)
                        own = r2_kkt / mu + comp_kkt
                        measured = distance + own
                        if not measured <= limit:
                            failures.append(
                                f"distance {distance:.3g} to the KKT point of its active set, plus that point's "
                                f"own error bound {own:.3g}, > tolerance {dtol:.1g} x max(1, ||z||_inf) = "
                                f"{limit:.3g} (stationarity residual ||Pz + q + A'y||_inf = {stationarity:.3g}, "
                                f"curvature mu = {mu:.3g} of P)"
                            )
                        return _Assessment(viol, stationarity, measured, tuple(failures), point, True)
            if not estimate <= limit:
                failures.append(
                    f"estimated error of z {estimate:.3g} > tolerance {dtol:.1g} x max(1, ||z||_inf) = {limit:.3g} "
                    f"(stationarity residual ||Pz + q + A'y||_inf = {stationarity:.3g} on the curvature "
                    f"mu = {mu:.3g} of P" + (f", complementarity term {comp:.3g})" if comp else ")")
                )
            return _Assessment(viol, stationarity, estimate, tuple(failures), None, tried)
        why = "P is singular on the feasible directions" if mu == 0.0 else "curvature not computed (large problem)"
        if dual is None:  # the solver's own residual only
            stat_scale = 1.0
            if not stationarity <= dtol and stationarity == stationarity:
                stat_scale = max(1.0, float(np.abs(self._q).max(initial=0.0)))
            if not stationarity <= dtol * stat_scale:
                failures.append(
                    f"stationarity residual ||Pz + q + A'y||_inf = {stationarity:.3g} > tolerance {dtol:.1g} x "
                    f"max(1, ||q||_inf) = {dtol * stat_scale:.3g} ({why})"
                )
            return _Assessment(viol, stationarity, estimate, tuple(failures))
        stationarity, stat_scale, comp, comp_scale = self._kkt_residuals(z, np.asarray(dual, dtype=np.float64))
        if not stationarity <= dtol * stat_scale:
            failures.append(
                f"stationarity residual ||Pz + q + A'y||_inf = {stationarity:.3g} > tolerance {dtol:.1g} x "
                f"max(1, ||q||, ||Pz||, ||A'y||) = {dtol * stat_scale:.3g} ({why})"
            )
        if not comp <= dtol * comp_scale:
            failures.append(
                f"complementarity max |y_i| x gap_i = {comp:.3g} > tolerance {dtol:.1g} x max(1, ||y||_inf) = "
                f"{dtol * comp_scale:.3g} ({why})"
            )
        return _Assessment(viol, stationarity, estimate, tuple(failures))

    # ------------------------------------------------------------------ active-set refinement
    def _refine_on_active_set(self, z: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, int] | None:
        """The exact KKT point of the active set that ``(z, y)`` indicate, corrected until it is optimal.

        The active set is guessed as OSQP's polish does (row ``i`` at its lower
        side when ``(Az)_i - l_i < -y_i``, at its upper side when
        ``u_i - (Az)_i < y_i``, equality rows always); the KKT system

        .. math::  \\begin{bmatrix} P & A_a^T \\\\ A_a & 0 \\end{bmatrix}
                   \\begin{bmatrix} z \\\\ y_a \\end{bmatrix} = \\begin{bmatrix} -q \\\\ b_a \\end{bmatrix}

        is solved (LU with one refinement step; least squares if singular).
        The point is kept only if it is primal feasible (within the primal
        tolerance) and dual feasible (every inequality multiplier points at
        its side, within ``dual_tolerance * max(1, ||y||_inf)``); otherwise
        rows with a wrong-signed multiplier leave the set, violated rows
        join it, and the system is solved again, at most
        :data:`_REFINE_MAX_SOLVES` times (a primal-dual active-set method).
        A point that passes is a KKT point of the QP, hence its minimiser.

        Returns ``(z, y, number of KKT solves)``, or ``None`` if no optimal
        active set was found. Costs a factorisation per solve: only for
        answers the checks refused.
        """
        A, l, u = self._A, self._l, self._u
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
            sol = self._kkt_solve(rows, np.where(lower, l, u)[rows])
            if sol is None:
                return None
            z_new = sol[:n]
            y_new = np.zeros(l.size)
            y_new[rows] = sol[n:]
            Az = A @ z_new
            free = ~(lower | upper)
            slack = self.primal_tolerance * max(1.0, float(np.abs(Az).max(initial=0.0)))
            over = free & (Az - u > slack)
            under = free & (l - Az > slack)
            ytol = self.dual_tolerance * max(1.0, float(np.abs(y_new).max(initial=0.0)))
            wrong = (lower & ~eq & (y_new > ytol)) | (upper & (y_new < -ytol))
            if not (over.any() or under.any() or wrong.any()):
                y_new[(lower & ~eq & (y_new > 0)) | (upper & (y_new < 0))] = 0.0  # rounding-level wrong signs
                return z_new, y_new, solves
            lower = (lower & ~wrong) | under
            upper = (upper & ~wrong) | over
        return None

    def _kkt_solve(self, rows: np.ndarray, b: np.ndarray) -> np.ndarray | None:
        """``[z; y_a]`` of the KKT system of the rows ``rows`` held at ``b`` (see :meth:`_refine_on_active_set`)."""
        n, k = self._q.size, rows.size
        rhs = np.concatenate([-self._q, b])
        if n + k <= _DENSE_KKT_MAX:
            Aa = self._A[rows]
            K = np.block([[self._P, Aa.T], [Aa, np.zeros((k, k))]])
            with np.errstate(all="ignore"), warnings.catch_warnings():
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
        Aa = sp.csr_matrix(self.problem.A)[rows]
        K = sp.bmat([[sp.csc_matrix(self.problem.P), Aa.T], [Aa, None]], format="csc")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                lu = spla.splu(K)
                sol = lu.solve(rhs)
                sol += lu.solve(rhs - K @ sol)
        except RuntimeError:  # exactly singular
            return None
        return sol if np.isfinite(sol).all() else None

    # ------------------------------------------------------------------ the verdict
    def _finish(
        self,
        z: np.ndarray,
        dual: np.ndarray | None,
        *,
        status: str,
        ok: bool,
        iterations: int | None,
        solve_time: float,
        objective: float | None = None,
        dual_residual: float | None = None,
        infeasible: bool = False,
        raw: Any = None,
        violation: float | None = None,
        assessment: _Assessment | None = None,
    ) -> QPSolution:
        """Check the answer (:meth:`_assess`, unless ``assessment`` is given), build the record, raise or return.

        Raises :class:`~perfect_control.errors.InfeasibleError` when the
        solver certified infeasibility, :class:`~perfect_control.errors.SolverError`
        when it failed or a check refused its answer; both carry the record,
        whose ``rejection`` lists the failed checks.
        """
        if assessment is None:
            assessment = self._assess(z, dual, ok=ok, dual_residual=dual_residual, violation=violation)
        if objective is None:
            objective = self._objective(z) if np.isfinite(z).all() else float("nan")
        failures = list(assessment.failures)
        if not ok:
            it = "" if iterations is None else f" after {iterations} iterations"
            failures.insert(0, f"the solver reports no success (status {status!r}{it})")
        record = SolveRecord(
            solver=self.name,
            status=status,
            success=bool(not failures and not infeasible),
            iterations=iterations,
            objective=float(objective),
            primal_residual=assessment.violation,
            dual_residual=assessment.stationarity,
            solve_time=solve_time,
            raw=raw,
            error_estimate=assessment.error_estimate,
            rejection="; ".join(failures),
        )
        if infeasible:
            raise InfeasibleError(
                f"{self.name}: the constraints admit no solution (status {status!r}). "
                "Check that the bounds leave a feasible input, e.g. u_min <= u_max.",
                record,
            )
        if not ok:
            raise SolverError(
                f"{self.name} failed: {record.rejection}. "
                "Try another solver or looser options; see error.record for details.",
                record,
            )
        if failures:
            raise SolverError(
                f"{self.name} returned an inaccurate answer (status {status!r}): {record.rejection}. "
                "The solver was content but the point is not the solution to the tolerance; tighten the "
                "solver's tolerances or use another solver (see error.record).",
                record,
            )
        return QPSolution(z=z, dual=dual, record=record)


class BackendSolver(CheckedSolver):
    """An adapter to one backend of a library with many (``"qpsolvers:<name>"``, ``"casadi:<plugin>"``).

    Checks that the backend is available, names the solver
    ``"<family>:<backend>"``, splits the rows of ``A`` into bounds on single
    variables (the library's ``lb <= z <= ub``) and general rows
    (:func:`split_box_rows`), then calls the subclass's :meth:`_setup` with
    the options. :meth:`_box_bounds` and :meth:`_duals` map vectors between
    the two forms.

    Subclasses set :attr:`family`, :attr:`whole_rows` and implement
    :meth:`available`, :meth:`_setup` and :meth:`solve`.

    Parameters
    ----------
    backend:
        The backend's name within the family, one of :meth:`available`.
    problem:
        The QP (``P`` full symmetric).
    options:
        Backend options, merged by :meth:`_setup` over the package's defaults.
    primal_tolerance, dual_tolerance, verbose:
        See :class:`CheckedSolver`.
    """

    #: The prefix of the solver names: ``"qpsolvers"`` or ``"casadi"``.
    family: str = ""
    #: Backends whose bound rows stay general rows (a backend that mishandles a separate box).
    whole_rows: frozenset[str] = frozenset()

    def __init__(
        self,
        backend: str,
        problem: QPProblem,
        options: dict | None = None,
        *,
        primal_tolerance: float,
        dual_tolerance: float | None = None,
        verbose: bool = False,
    ) -> None:
        available = self.available()
        if backend not in available:
            raise InvalidParameterError(
                f"{self.family} has no usable solver {backend!r} here; available: {', '.join(available)}."
            )
        super().__init__(f"{self.family}:{backend}", problem, primal_tolerance, verbose, dual_tolerance)
        self.backend = backend
        if backend in self.whole_rows:
            empty = np.zeros(0, dtype=int)
            self._box_rows, self._box_vars, self._general = empty, empty, np.arange(problem.n_constraints)
        else:
            self._box_rows, self._box_vars, self._general = split_box_rows(problem.A)
        self._A_general = sp.csr_matrix(problem.A)[self._general]
        self._setup(dict(options or {}))

    @classmethod
    @abstractmethod
    def available(cls) -> tuple[str, ...]:
        """The backends usable here."""

    @abstractmethod
    def _setup(self, options: dict) -> None:
        """Set the backend up for :attr:`problem` (matrices fixed from now on)."""

    def _box_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lb, ub)`` over all variables from the current ``l``, ``u`` (``-inf``/``inf`` where unbounded)."""
        n = self._q.size
        lb, ub = np.full(n, -np.inf), np.full(n, np.inf)
        lb[self._box_vars] = self._l[self._box_rows]
        ub[self._box_vars] = self._u[self._box_rows]
        return lb, ub

    def _duals(self, general: np.ndarray, box: np.ndarray | None) -> np.ndarray:
        """Duals of all rows from those of the general rows and the per-variable box duals (OSQP's signs)."""
        y = np.zeros(self._l.size)
        y[self._general] = general
        if box is not None and self._box_rows.size:
            y[self._box_rows] = np.asarray(box)[self._box_vars]
        return y
