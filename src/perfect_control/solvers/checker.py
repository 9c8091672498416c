"""The checker each adapter owns: its current vectors, cached curvature, the verdict on an answer, the record.

:class:`AnswerChecker` applies the pure checks of
:mod:`~perfect_control.solvers.checks` to one solver's problem and turns an
answer into an :class:`Assessment` and a
:class:`~perfect_control.solvers.contract.SolveRecord`, returned in a
:class:`~perfect_control.solvers.contract.QPSolution` or raised with a
:class:`~perfect_control.errors.SolverError`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from ..errors import InfeasibleError, SolverError
from .checks import (
    complementarity_term,
    curvature,
    curvature_from_eigenvalues,
    drop_absent_multipliers,
    kkt_residuals,
    primal_violation,
    residual_floor,
    rounding_constants,
    stationarity_error,
)
from .contract import BOUND_CLIP, DEFAULT_DUAL_TOLERANCE, QPProblem, QPSolution, SolveRecord
from .kkt import KKTPoint, refine_on_active_set

__all__ = ["Assessment", "AnswerChecker"]

#: Above this many entries a sparse block of ``A`` (density at most :data:`_SPARSE_DENSITY`) is multiplied
#: as CSR in the per-step checks.
_DENSE_PRODUCT_MAX = 20_000
_SPARSE_DENSITY = 0.1


@dataclass(frozen=True)
class Assessment:
    """The checks of one answer (see :meth:`AnswerChecker.assess`); ``failures`` names each failed one.

    ``kkt_point`` is the verified KKT point the answer was measured against, when the residual bounds
    alone could not settle the matter (``None`` otherwise); ``refined`` says whether that was attempted.
    """

    violation: float
    stationarity: float
    error_estimate: float
    failures: tuple[str, ...]
    kkt_point: KKTPoint | None = None
    refined: bool = False

    @property
    def accepted(self) -> bool:
        return not self.failures


class AnswerChecker:
    """The accuracy checks of one solver: its current vectors, its cached curvature, the verdict, the record.

    An adapter owns one (``self.checker = AnswerChecker(problem, ...)``),
    hands it the vectors of each solve (:meth:`take`) and the answer
    (:meth:`finish`, or :meth:`quick_accept` / :meth:`assess` first).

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
      the eigenvector of ``mu``, and on an ill-conditioned ``P`` it can
      exceed the actual error by orders of magnitude); when it exceeds the
      tolerance the actual error is measured instead: the distance
      ``||z - z_kkt||_inf`` to the verified KKT point of the active set that
      ``(z, y)`` indicate (:meth:`refine`, a factorisation paid only then).
      Without such a point the bound decides;
    - with ``mu = 0`` (or not computed, see :data:`~perfect_control.solvers.checks.CURVATURE_MAX_VARIABLES`):
      the stationarity residual ``||r||_inf`` is at most
      ``dual_tolerance * max(1, ||q||_inf, ||Pz||_inf, ||A'y||_inf)`` and the
      complementarity ``max_i |y_i| * (distance of (Az)_i to the side y_i
      points at; 1 if that side is absent)`` at most
      ``dual_tolerance * max(1, ||y||_inf)``.

    Without duals (and without the solver's own residual) the primal test and
    the solver's status decide. A refused answer raises
    :class:`~perfect_control.errors.SolverError` whose message and
    ``record.rejection`` name each failed check with its numbers.

    Parameters and attributes
    -------------------------
    problem: the problem the solver was set up with (its matrices are fixed).
    primal_tolerance, dual_tolerance: the two tolerances above (``dual_tolerance``
        defaults to :data:`~perfect_control.solvers.contract.DEFAULT_DUAL_TOLERANCE`).
    name: the solver's name, for the record and the messages.
    P, A: dense copies of the problem's matrices (C order).
    q, l, u: the current vectors; ``l_clipped``, ``u_clipped`` the bounds clipped at
        ``±``:data:`~perfect_control.solvers.contract.BOUND_CLIP` (what OSQP is given).
    """

    def __init__(
        self,
        problem: QPProblem,
        primal_tolerance: float,
        dual_tolerance: float | None = None,
        *,
        name: str,
    ) -> None:
        self.name = name
        self.problem = problem
        self.primal_tolerance = float(primal_tolerance)
        self.dual_tolerance = float(DEFAULT_DUAL_TOLERANCE.value if dual_tolerance is None else dual_tolerance)
        self.P = np.ascontiguousarray(problem.P.toarray(), dtype=np.float64)  # C order: faster products
        self.A = np.ascontiguousarray(problem.A.toarray(), dtype=np.float64)
        self.q = np.array(problem.q, dtype=np.float64)
        self.l = np.array(problem.l, dtype=np.float64)
        self.u = np.array(problem.u, dtype=np.float64)
        self.l_clipped = np.maximum(self.l, -BOUND_CLIP)
        self.u_clipped = np.minimum(self.u, BOUND_CLIP)
        self._row_norms = np.linalg.norm(self.A, axis=1)
        self._sqrt_nz = math.sqrt(max(problem.n_variables, 1))
        self._rounding, self._P_norm, self._At_norm = rounding_constants(self.P, self.A)
        self._mu: float | None = None  # curvature, computed at the first check that needs it
        self._set_rows(np.zeros(0, dtype=int), np.arange(self.l.size))  # the rows mu was computed for
        self._bounds_changed = False

    def take(self, q, l, u) -> None:
        """Keep the vectors of this solve (``None`` keeps the previous one), and ``l``, ``u`` clipped.

        The clipped copies ``l_clipped``, ``u_clipped`` hold ``±``:data:`~perfect_control.solvers.contract.BOUND_CLIP`
        for an absent side: what OSQP is given, and what keeps ``0 x inf``
        out of the complementarity term.
        """
        if q is not None:
            self.q = q
        if l is not None:
            self.l = l
            self.l_clipped = np.maximum(l, -BOUND_CLIP)
            self._bounds_changed = True
        if u is not None:
            self.u = u
            self.u_clipped = np.minimum(u, BOUND_CLIP)
            self._bounds_changed = True

    # ------------------------------------------------------------------ curvature
    def curvature(self) -> float:
        """``mu`` for the current equality rows (``l == u``), computed once.

        :func:`~perfect_control.solvers.checks.curvature` of ``P`` and those
        rows. It is recomputed only when a row it was computed with stops
        being an equality (new equality rows only raise the true curvature,
        so the cached value stays a valid lower bound).
        """
        if self._mu is not None:
            eq = self._eq_rows
            # l is u (one array, as the one-step plans pass): every row is still an equality, no test needed
            if not self._bounds_changed or not self._eq_count or self.l is self.u or (self.l[eq] == self.u[eq]).all():
                self._bounds_changed = False
                return self._mu
        is_eq = self.l == self.u
        eq = np.flatnonzero(is_eq)
        self._set_rows(eq, np.flatnonzero(~is_eq))
        self._mu = curvature(self.P, self.A[eq] if eq.size else None)
        self._bounds_changed = False
        return self._mu

    def seed_curvature(self, eigenvalues: np.ndarray) -> None:
        """Take ``mu`` from the ascending eigenvalues of ``P`` when no row is an equality (saves a solve)."""
        if self._mu is None and not np.any(self.l == self.u) and eigenvalues.size:
            self._mu = curvature_from_eigenvalues(eigenvalues)
            self._set_rows(np.zeros(0, dtype=int), np.arange(self.l.size))

    def _set_rows(self, eq: np.ndarray, ineq: np.ndarray) -> None:
        """Keep the equality rows ``mu`` is computed for, and the others with their part of ``A``.

        A block of rows (the dynamics of a sparse MPC, its bounds) is kept as
        a slice: a view per step, not a gather.
        """

        def block(rows: np.ndarray):
            return slice(int(rows[0]), int(rows[-1]) + 1) if rows.size and rows[-1] - rows[0] + 1 == rows.size else rows

        self._eq_rows, self._eq_count = block(eq), eq.size
        self._ineq_rows = block(ineq)
        A_ineq = self.A[ineq]
        nnz = np.count_nonzero(A_ineq)
        # a large, sparse block (a sparse MPC's bounds) is multiplied as CSR: scipy's fixed per-call cost
        # is paid back on large blocks
        sparse = A_ineq.size > _DENSE_PRODUCT_MAX and nnz <= _SPARSE_DENSITY * A_ineq.size
        self._A_ineq = sp.csr_matrix(A_ineq) if sparse else np.ascontiguousarray(A_ineq)
        self._row_norms_ineq = self._row_norms[ineq]

    # ------------------------------------------------------------------ residuals
    def objective(self, z: np.ndarray) -> float:
        """``1/2 z'Pz + q'z`` with the current ``q``."""
        return float(0.5 * z @ (self.P @ z) + self.q @ z)

    def _complementarity(self, z: np.ndarray, y: np.ndarray, mu: float) -> float:
        """The complementarity term over the rows that were not equalities at the last :meth:`curvature`.

        :func:`~perfect_control.solvers.checks.complementarity_term` of those
        rows; every caller has just run :meth:`curvature`. On an equality row
        any sign is right, and ``g_i`` is its violation, tested already; on
        the others a multiplier of the wrong sign is counted (a polish on a
        wrongly guessed active set can give one with a stationarity residual
        at rounding level).
        """
        if self.l is self.u:
            return 0.0
        rows = self._ineq_rows
        y = np.asarray(y, dtype=np.float64)[rows]
        if not y.size:
            return 0.0
        return complementarity_term(
            self._A_ineq, self.l_clipped[rows], self.u_clipped[rows], self._row_norms_ineq, z, y, mu
        )

    def _error_terms(self, z: np.ndarray, y: np.ndarray, mu: float) -> tuple[float, float, float]:
        """``(||r||_inf, ||r||_2 + delta_2, complementarity term)`` of the error estimate.

        See :func:`~perfect_control.solvers.checks.stationarity_error`. A
        multiplier on an absent side is dropped first, which moves its weight
        into the residual ``r``.
        """
        y = drop_absent_multipliers(y, self.l, self.u)
        r_inf, r2 = stationarity_error(self.P, self.q, self.A, z, y, self._rounding)
        return r_inf, r2, self._complementarity(z, y, mu)

    def _cheap_estimate(self, z: np.ndarray, y: np.ndarray, stationarity: float, mu: float, stop: float) -> float:
        """``sqrt(nz) (||r||_inf + delta) / mu`` plus the complementarity term, from the solver's own ``||r||_inf``.

        ``delta`` is :func:`~perfect_control.solvers.checks.residual_floor`. The complementarity term
        (skipped for an empty ``y``) is only added when the first part is at
        most ``stop``: beyond it the estimate already fails whatever the term is.
        """
        floor = residual_floor(z, self.q, y, self._rounding, self._P_norm, self._At_norm)
        estimate = self._sqrt_nz * (stationarity + floor) / mu
        if estimate <= stop and y.size:
            estimate += self._complementarity(z, y, mu)
        return estimate

    # ------------------------------------------------------------------ the checks
    def quick_accept(self, z: np.ndarray, y: np.ndarray, violation: float, stationarity: float) -> float | None:
        """The per-step path of :meth:`assess`: the estimate if the cheap bound accepts ``(z, y)``, else ``None``.

        With the solver's own constraint violation and ``||Pz + q + A'y||_inf``
        (OSQP's unscaled ``prim_res`` and ``dual_res``): accepted when the
        violation is at most ``primal_tolerance``, the curvature ``mu`` is
        positive, and ``sqrt(nz) (||r||_inf + delta) / mu`` (``delta`` the
        rounding floor, :func:`~perfect_control.solvers.checks.residual_floor`) plus the complementarity term
        (:func:`~perfect_control.solvers.checks.complementarity_term`) is at most ``dual_tolerance``. ``None``
        sends the answer to the full checks, which may still accept it.
        """
        if not violation <= self.primal_tolerance:  # also nan
            return None
        mu = self.curvature()
        if not mu > 0.0:  # singular P, or not computed
            return None
        estimate = self._cheap_estimate(z, y, stationarity, mu, self.dual_tolerance)
        return estimate if estimate <= self.dual_tolerance else None

    def refine(self, z: np.ndarray, y: np.ndarray) -> KKTPoint | None:
        """:func:`~perfect_control.solvers.kkt.refine_on_active_set` on the current data and tolerances."""
        return refine_on_active_set(
            self.P,
            self.q,
            self.A,
            self.l,
            self.u,
            z,
            y,
            primal_tolerance=self.primal_tolerance,
            dual_tolerance=self.dual_tolerance,
            sparse=(self.problem.P, self.problem.A),
        )

    def assess(
        self,
        z: np.ndarray,
        dual: np.ndarray | None,
        *,
        ok: bool,
        dual_residual: float | None = None,
        violation: float | None = None,
        refine: bool = True,
    ) -> Assessment:
        """Run the checks of the class docstring on ``(z, dual)``; the solver's own figures when trusted.

        ``violation`` and ``dual_residual`` are the solver's reports of the
        constraint violation and of ``||Pz + q + A'y||_inf`` (OSQP's unscaled
        ``prim_res`` and ``dual_res``); otherwise they are computed here.
        The dual checks run only when the solver reports success and the
        point is feasible. ``refine=False`` lets the bound decide without
        measuring the actual error (no factorisation: for a first pass that a
        more accurate solve will follow if it is refused).
        """
        viol, failures = self._primal_check(z, violation)
        stationarity = float("nan") if dual_residual is None else float(dual_residual)
        if not ok or failures:
            return Assessment(viol, stationarity, float("nan"), tuple(failures))
        if dual is None and self.l.size == 0:
            dual = np.zeros(0)
        if dual is None and dual_residual is None:  # nothing to judge optimality by
            return Assessment(viol, stationarity, float("nan"), ())
        mu = self.curvature()
        if mu > 0.0:  # False for nan: not computed
            return self._bounded_checks(z, dual, viol, stationarity, dual_residual is not None, mu, refine)
        return self._relative_checks(z, dual, viol, stationarity, mu)

    def _primal_check(self, z: np.ndarray, violation: float | None) -> tuple[float, list[str]]:
        """The constraint violation (the solver's, when given) and the failure it makes, if any."""
        viol = primal_violation(self.A, z, self.l, self.u) if violation is None else float(violation)
        tol = self.primal_tolerance
        if viol <= tol:  # False for nan; the relative test is only needed (and paid) above tol
            return viol, []
        scale = max(1.0, float(np.abs(self.A @ z).max(initial=0.0))) if viol == viol else 1.0
        if viol <= tol * scale:
            return viol, []
        return viol, [f"constraint violation {viol:.3g} > tolerance {tol:.1g} x max(1, ||Az||_inf) = {tol * scale:.3g}"]

    def _bounded_checks(self, z, dual, viol: float, stationarity: float, own: bool, mu: float, refine: bool):
        """The checks for ``mu > 0``: the cheap bound (solver's own residual), the full bound, the KKT point."""
        dtol = self.dual_tolerance
        estimate, comp = float("nan"), 0.0
        limit = dtol * max(1.0, float(np.abs(z).max(initial=0.0)))
        if own:  # the solver's own residual: the cheap bound first (as quick_accept)
            y = np.zeros(0) if dual is None else np.asarray(dual, dtype=np.float64)
            estimate = self._cheap_estimate(z, y, stationarity, mu, limit)
            if estimate <= dtol:  # within the tolerance whatever ||z||
                return Assessment(viol, stationarity, estimate, ())
        if estimate <= limit or dual is None:  # accepted by the cheap bound, or nothing more to compute from
            failures = () if estimate <= limit else (self._bound_failure(estimate, limit, stationarity, mu, comp),)
            return Assessment(viol, stationarity, estimate, failures)
        y = np.asarray(dual, dtype=np.float64)
        stationarity, r2, comp = self._error_terms(z, y, mu)
        estimate = r2 / mu + comp
        if estimate <= limit or not refine:
            failures = () if estimate <= limit else (self._bound_failure(estimate, limit, stationarity, mu, comp),)
            return Assessment(viol, stationarity, estimate, failures)
        point = self.refine(z, y)  # the bound is for the worst direction: measure the error
        if point is None:
            failure = self._bound_failure(estimate, limit, stationarity, mu, comp)
            return Assessment(viol, stationarity, estimate, (failure,), None, True)
        distance = float(np.abs(z - point.z).max(initial=0.0))
        # The KKT point is itself computed in floating point: its residuals are rounding, not zero, and on a
        # curvature mu they allow an error of ||r_kkt|| / mu. Measured error = distance + that bound: what is
        # certified, not what is hoped.
        _, r2_kkt, comp_kkt = self._error_terms(point.z, point.y, mu)
        own_bound = r2_kkt / mu + comp_kkt
        measured = distance + own_bound
        failures = ()
        if not measured <= limit:
            failures = (
                f"distance {distance:.3g} to the KKT point of its active set, plus that point's "
                f"own error bound {own_bound:.3g}, > tolerance {dtol:.1g} x max(1, ||z||_inf) = "
                f"{limit:.3g} (stationarity residual ||Pz + q + A'y||_inf = {stationarity:.3g}, "
                f"curvature mu = {mu:.3g} of P)",
            )
        return Assessment(viol, stationarity, measured, failures, point, True)

    def _bound_failure(self, estimate: float, limit: float, stationarity: float, mu: float, comp: float) -> str:
        return (
            f"estimated error of z {estimate:.3g} > tolerance {self.dual_tolerance:.1g} x max(1, ||z||_inf) = "
            f"{limit:.3g} (stationarity residual ||Pz + q + A'y||_inf = {stationarity:.3g} on the curvature "
            f"mu = {mu:.3g} of P" + (f", complementarity term {comp:.3g})" if comp else ")")
        )

    def _relative_checks(self, z, dual, viol: float, stationarity: float, mu: float) -> Assessment:
        """The checks for ``mu = 0`` or not computed: residuals relative to the size of the terms."""
        dtol = self.dual_tolerance
        why = "P is singular on the feasible directions" if mu == 0.0 else "curvature not computed (large problem)"
        failures = []
        if dual is None:  # the solver's own residual only
            stat_scale = 1.0
            if not stationarity <= dtol and stationarity == stationarity:
                stat_scale = max(1.0, float(np.abs(self.q).max(initial=0.0)))
            if not stationarity <= dtol * stat_scale:
                failures.append(
                    f"stationarity residual ||Pz + q + A'y||_inf = {stationarity:.3g} > tolerance {dtol:.1g} x "
                    f"max(1, ||q||_inf) = {dtol * stat_scale:.3g} ({why})"
                )
            return Assessment(viol, stationarity, float("nan"), tuple(failures))
        y = np.asarray(dual, dtype=np.float64)
        stationarity, stat_scale, comp, comp_scale = kkt_residuals(self.P, self.q, self.A, self.l, self.u, z, y)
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
        return Assessment(viol, stationarity, float("nan"), tuple(failures))

    # ------------------------------------------------------------------ the record
    def finish(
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
        assessment: Assessment | None = None,
    ) -> QPSolution:
        """Check the answer (:meth:`assess`, unless ``assessment`` is given), build the record, raise or return.

        Raises :class:`~perfect_control.errors.InfeasibleError` when the
        solver certified infeasibility, :class:`~perfect_control.errors.SolverError`
        when it failed or a check refused its answer; both carry the record,
        whose ``rejection`` lists the failed checks.
        """
        if assessment is None:
            assessment = self.assess(z, dual, ok=ok, dual_residual=dual_residual, violation=violation)
        if objective is None:
            objective = self.objective(z) if np.isfinite(z).all() else float("nan")
        failures = list(assessment.failures)
        if not ok:
            it = "" if iterations is None else f" after {iterations} iterations"
            failures.insert(0, f"the solver reports no success (status {status!r}{it})")
        name = self.name
        record = SolveRecord(
            solver=name,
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
                f"{name}: the constraints admit no solution (status {status!r}). "
                "Check that the bounds leave a feasible input, e.g. u_min <= u_max.",
                record,
            )
        if not ok:
            raise SolverError(
                f"{name} failed: {record.rejection}. "
                "Try another solver or looser options; see error.record for details.",
                record,
            )
        if failures:
            raise SolverError(
                f"{name} returned an inaccurate answer (status {status!r}): {record.rejection}. "
                "The solver was content but the point is not the solution to the tolerance; tighten the "
                "solver's tolerances or use another solver (see error.record).",
                record,
            )
        return QPSolution(z=z, dual=dual, record=record)
