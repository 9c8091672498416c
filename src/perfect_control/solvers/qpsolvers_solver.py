"""Any solver that qpsolvers finds installed, behind the package's solver contract.

qpsolvers takes ``min 1/2 z'Pz + q'z  s.t.  G z <= h, A z = b, lb <= z <= ub``
and builds the solver's problem afresh on every call (there is no update), so
this adapter is the "solve from scratch each step" reference. The OSQP form
``l <= A z <= u`` is converted row by row:

- ``l_i == u_i``: an equality row of ``A``/``b``;
- a row with one non-zero equal to 1 (a bound on one variable): ``lb``/``ub``;
- otherwise a finite ``u_i`` gives ``A_i z <= u_i`` and a finite ``l_i``
  gives ``-A_i z <= -l_i`` in ``G``/``h``; infinite sides are dropped.

Duals are returned in OSQP's convention (``P z + q + A' y = 0``, ``y_i > 0``
at an active upper side). The solver's Python warnings (qpsolvers reports a
solver's refusal that way) are captured and put in the status text; nothing is
printed or warned unless ``verbose`` (then the warnings are re-issued).

The named backend really runs
    qpsolvers hands a QP without any constraint to SciPy's LSQR instead of
    some backends (:data:`LSQR_BYPASS`: clarabel, scs, ...), with a warning;
    a record labelled ``"qpsolvers:clarabel"`` would then be LSQR's answer
    (at LSQR's default tolerance 1e-6). The adapter gives such a problem one
    vacuous row, ``0'z <= 1``, so that the named backend solves it; should a
    backend not listed still bypass, the status says so: ``"solved by SciPy
    LSQR (qpsolvers bypasses <name> for unconstrained QPs)"``.

Why a backend failed
    Where qpsolvers passes no status (DAQP, HiGHS), the adapter says what it
    can: for ``"daqp"`` a failed solve is repeated by calling ``daqp.solve``
    directly on the same data to read DAQP's exit flag (see
    :data:`DAQP_EXIT_FLAGS`; ``-1`` means infeasible, which raises
    :class:`~perfect_control.errors.InfeasibleError`).

Default options (:data:`QPSOLVERS_DEFAULTS`) tighten every solver's
tolerances to about 1e-10, for the same reason as OSQP's (see
:mod:`perfect_control.solvers.osqp_solver`).
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np
import qpsolvers
import scipy.sparse as sp

from ..errors import InvalidParameterError
from .backend import BackendSolver
from .contract import QPSolution
from .exit_codes import DAQP_EXIT_FLAGS, DAQP_INFEASIBLE, exit_text
from .osqp_solver import OSQP_DEFAULTS
from .silence import silenced

__all__ = ["QPSOLVERS_DEFAULTS", "LSQR_BYPASS", "QpsolversSolver"]

#: Options passed to each qpsolvers backend unless overridden: tolerances near 1e-10.
QPSOLVERS_DEFAULTS: dict[str, dict[str, Any]] = {
    "osqp": {**{k: v for k, v in OSQP_DEFAULTS.items() if k not in ("verbose", "warm_starting")}, "raise_error": False},
    "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "tol_ktratio": 1e-8},
    # The duality-gap test too: without it ProxQP can stop early on a singular problem (a bounded
    # least-squares stage).
    "proxqp": {
        "eps_abs": 1e-10,
        "eps_rel": 0.0,
        "check_duality_gap": True,
        "eps_duality_gap_abs": 1e-10,
        "eps_duality_gap_rel": 0.0,
    },
    "piqp": {"eps_abs": 1e-10, "eps_rel": 1e-10},
    "highs": {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10},
    "scs": {"eps_abs": 1e-10, "eps_rel": 1e-10},
    # DAQP's dual tolerance decides when a constraint leaves the active set; at its default it can stop
    # early on a singular problem (a bounded least-squares stage). Its primal tolerance (default 1e-6)
    # decides when a violated row joins it: at the default an MPC answer came back 4.6e-7 outside a bound,
    # beyond the package's 1e-7 check (paper C, d = 3, N = 50); the direct adapter uses the same 1e-10.
    "daqp": {"dual_tol": 1e-14, "primal_tol": 1e-10},
    "quadprog": {},
}


#: Backends that qpsolvers replaces by SciPy's LSQR when the QP has no constraint (qpsolvers 4.x); the
#: adapter gives them a vacuous row ``0'z <= 1`` so that they run.
LSQR_BYPASS = frozenset({"clarabel", "scs", "mosek", "jaxopt_osqp", "qtqp"})


def _status_of(solution: qpsolvers.Solution) -> tuple[str, int | None, bool]:
    """Best-effort (status text, iterations, infeasible?) from a backend's extras."""
    extras = solution.extras or {}
    info = extras.get("info")
    status = extras.get("status", getattr(info, "status", None))
    iterations = extras.get("iterations", getattr(info, "iter", None))
    text = "solved" if solution.found else "no solution found (the backend gave no reason)"
    if status is not None:
        text = str(status)
    infeasible = "infeasib" in text.lower() and "dual" not in text.lower()
    if iterations is not None:  # quadprog reports [iterations, inactive-constraint drops]
        flat = np.asarray(iterations).reshape(-1)
        iterations = int(flat[0]) if flat.size else None
    return text, iterations, infeasible


class QpsolversSolver(BackendSolver):
    """A QP solved by ``qpsolvers.solve_problem(..., solver=backend)`` at each step.

    Parameters
    ----------
    backend:
        A name in ``qpsolvers.available_solvers``.
    problem:
        The QP; ``P`` is used as the full symmetric matrix.
    options:
        Backend options overriding :data:`QPSOLVERS_DEFAULTS`.
    primal_tolerance, dual_tolerance, verbose:
        See :class:`~perfect_control.solvers.backend.BackendSolver`.
    """

    family = "qpsolvers"

    @classmethod
    def available(cls) -> tuple[str, ...]:
        return tuple(qpsolvers.available_solvers)

    def _setup(self, options: dict) -> None:
        self.options = {**QPSOLVERS_DEFAULTS.get(self.backend, {}), **options}
        self._dense = self.backend not in qpsolvers.sparse_solvers
        if options:
            self._check_options(options)
        P = self.checker.P
        self._Pm = P if self._dense else sp.csc_matrix(P)
        self._Ag = self._A_general.toarray() if self._dense else sp.csc_matrix(self._A_general)
        n = self.problem.n_variables
        self._vacuous = (np.zeros((1, n)) if self._dense else sp.csc_matrix((1, n))), np.ones(1)
        self._last_split: tuple | None = None
        self._matrices: tuple = ()

    def _check_options(self, options: dict) -> None:
        """Refuse options the backend does not take now, not at the first solve: one solve of a 1-variable QP.

        qpsolvers hands options to the backend as keywords at every solve, so
        an unknown name or a value of the wrong kind surfaced only then, as a
        failed solve. The backend's complaint (a ``TypeError`` or
        ``ValueError``, e.g. DAQP's ``unexpected keyword argument``) is named here.
        """
        P, q, G, h = np.eye(1), np.zeros(1), np.ones((1, 1)), np.ones(1)
        if not self._dense:
            P, G = sp.csc_matrix(P), sp.csc_matrix(G)
        with warnings.catch_warnings(), silenced(not self.verbose):
            warnings.simplefilter("ignore")
            try:
                qpsolvers.solve_problem(qpsolvers.Problem(P, q, G, h), solver=self.backend, **self.options)
            except (TypeError, ValueError, KeyError) as exc:
                raise InvalidParameterError(
                    f"{self.name} refused the options {options!r}: {type(exc).__name__}: {exc}. See the backend's "
                    "documentation for its option names and values."
                ) from None
            except Exception:  # noqa: BLE001 - anything else is not about the options: the real solves judge it
                pass

    def _split(self, l: np.ndarray, u: np.ndarray) -> tuple:
        """Row masks of the general rows: equalities, finite upper sides, finite lower sides."""
        lg, ug = l[self._general], u[self._general]
        eq = lg == ug
        upper = np.isfinite(ug) & ~eq
        lower = np.isfinite(lg) & ~eq
        key = (eq.tobytes(), upper.tobytes(), lower.tobytes())
        if key != self._last_split:  # matrices depend on which sides are finite, built once per pattern
            Ag = self._Ag
            G = _stack(Ag[upper], -Ag[lower])
            self._matrices = (G, Ag[eq] if eq.any() else None)
            self._last_split = key
        G, A = self._matrices
        h = np.concatenate([ug[upper], -lg[lower]]) if G is not None else None
        b = lg[eq] if A is not None else None
        return G, h, A, b, eq, upper, lower

    def solve(self, q=None, l=None, u=None) -> QPSolution:
        """Solve the QP with the given vectors by a fresh ``qpsolvers.solve_problem`` call."""
        checker = self.checker
        checker.take(q, l, u)
        n = checker.q.size
        G, h, A, b, eq, upper, lower = self._split(checker.l, checker.u)
        lb = ub = None
        if self._box_rows.size:
            lb, ub = self._box_bounds()
        vacuous = G is None and A is None and lb is None and self.backend in LSQR_BYPASS
        if vacuous:  # make the named backend solve it, not SciPy's LSQR
            G, h = self._vacuous
        problem = qpsolvers.Problem(self._Pm, checker.q, G, h, A, b, lb, ub)
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught, silenced(not self.verbose):
            warnings.simplefilter("always")
            try:
                solution = qpsolvers.solve_problem(problem, solver=self.backend, verbose=self.verbose, **self.options)
                error = None
            except Exception as exc:  # every backend has its own exception types; all mean "refused"
                solution, error = None, exc
        elapsed = time.perf_counter() - t0
        if self.verbose:  # the user asked to see what the backend said
            for w in caught:
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        notes = "; ".join(str(w.message) for w in caught)
        nan = np.full(n, np.nan)
        if error is not None:
            status = f"error: {type(error).__name__}: {error}" + (f" [{notes}]" if notes else "")
            return checker.finish(nan, None, status=status, ok=False, iterations=None, solve_time=elapsed, raw=error)
        status, iterations, infeasible = _status_of(solution)
        found = bool(solution.found) and solution.x is not None
        if "LSQR" in notes:
            status = f"solved by SciPy LSQR (qpsolvers bypasses {self.backend} for unconstrained QPs)"
        if not found and self.backend == "daqp":
            status, infeasible = self._daqp_reason()
        if notes:
            status = f"{status} [{notes}]"
        z = np.array(solution.x, dtype=np.float64).reshape(-1) if solution.x is not None else nan
        dual = self._dual(solution, eq, upper, lower) if found else None
        return checker.finish(
            z,
            dual,
            status=status,
            ok=found,
            iterations=iterations,
            solve_time=elapsed,
            objective=None,
            infeasible=infeasible and not found,
            raw=solution,
        )

    def _daqp_reason(self) -> tuple[str, bool]:
        """DAQP's exit flag for the current data, from a direct ``daqp.solve`` (qpsolvers drops it)."""
        import daqp  # present: qpsolvers listed the backend

        checker = self.checker
        H = np.ascontiguousarray(checker.P)
        A = np.ascontiguousarray(checker.A) if checker.A.size else np.zeros((0, checker.q.size))
        big = 1e30  # DAQP's infinity, as qpsolvers passes it
        upper = np.minimum(checker.u, big)
        lower = np.maximum(checker.l, -big)
        sense = np.where(checker.l == checker.u, 5, 0).astype(np.intc)
        opts = {k: v for k, v in self.options.items() if k in ("primal_tol", "dual_tol", "iter_limit", "zero_tol")}
        try:
            with silenced(not self.verbose):
                flag = int(daqp.solve(H, checker.q, A, upper, lower, sense, **opts)[2])
        except Exception as exc:  # noqa: BLE001 - only a diagnosis; the failure stands either way
            return f"no solution found (DAQP's exit flag could not be read: {exc})", False
        return f"no solution found: DAQP exit flag {flag} ({exit_text(DAQP_EXIT_FLAGS, flag)})", flag == DAQP_INFEASIBLE

    def _dual(self, solution, eq, upper, lower) -> np.ndarray | None:
        """Duals of ``l <= A z <= u`` in OSQP's sign convention, when the backend gives them.

        The multiplier of a vacuous row (``0'z <= 1``, see the module docstring) is not read: that row
        is not one of the problem's.
        """
        if self.checker.l.size == 0:
            return np.zeros(0)  # no constraint: stationarity alone is P z + q = 0
        yg = np.zeros(self._general.size)
        try:
            if eq.any():
                yg[eq] = solution.y
            nup = int(upper.sum())
            if nup or lower.any():
                zg = np.asarray(solution.z)
                yg[upper] += zg[:nup]
                yg[lower] -= zg[nup : nup + int(lower.sum())]
            box = np.asarray(solution.z_box) if self._box_rows.size else None
        except (TypeError, ValueError, IndexError):  # backend without (some) duals
            return None
        return self._duals(yg, box)


def _stack(top, bottom):
    if top.shape[0] + bottom.shape[0] == 0:
        return None
    if sp.issparse(top):
        return sp.vstack([top, bottom], format="csc")
    return np.vstack([top, bottom])
