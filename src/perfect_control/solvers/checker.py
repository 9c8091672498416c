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
from typing import Any

import numpy as np
import scipy.sparse as sp

from ..errors import InfeasibleError, SolverError
from .assessment import Assessment, singular_checks
from .checks import (
    abs_sums,
    checker_matrices,
    complementarity_term,
    curvature,
    curvature_from_eigenvalues,
    curvature_parts,
    drop_absent_multipliers,
    primal_violation,
    rounding_constants,
    stationarity_error,
    violation_effect,
    violation_floor,
)
from .contract import BOUND_CLIP, DEFAULT_DUAL_TOLERANCE, QPProblem, QPSolution, SolveRecord
from .kkt import ActiveSetRefiner, KKTPoint

__all__ = ["Assessment", "AnswerChecker"]

_ACCEPTED, _NEEDS_COMPLEMENTARITY = 0, 2  # the codes of solvers.certificate_kernel (checked by the tests)
_certify = _pack = None  # solvers.certificate_kernel's, imported at the first check (numba's import is slow)


def _load_kernel():
    global _certify, _pack
    from .certificate_kernel import certify_packed, pack

    _certify, _pack = certify_packed, pack


#: Above this many entries a sparse block of ``A`` (density at most :data:`_SPARSE_DENSITY`) is multiplied
#: as CSR in the per-step checks.
_DENSE_PRODUCT_MAX = 20_000
_SPARSE_DENSITY = 0.1
#: Above this many variables the certificate's ``Pz`` is one BLAS/scipy product before the compiled pass
#: (which then does the rest); up to it, the pass computes it from the dense ``P`` (one call instead of two).
_PZ_OUTSIDE = 400
_EMPTY = np.zeros(0)
_EMPTY_2D = np.zeros((0, 0))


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
      ``mu ||z - z*||^2 <= r'(z - z*) + sum_i |y_i| g_i``. ``e`` is a bound
      for the worst direction (the residual could lie along the eigenvector
      of ``mu``, and on an ill-conditioned ``P`` it can exceed the actual
      error by orders of magnitude); when it exceeds the
      tolerance the actual error is measured instead: the distance
      ``||z - z_kkt||_inf`` to the verified KKT point of the active set that
      ``(z, y)`` indicate (:meth:`refine`: a factorisation paid only then, or, once
      refinements recur, a few products with ``P^{-1}`` kept across solves).
      Without such a point the bound decides;
    - with ``mu = 0`` (``P`` singular on the free directions: the minimiser
      is not unique): the stationarity residual ``||r||_inf`` is at most
      ``dual_tolerance * max(1, ||q||_inf, ||Pz||_inf, ||A'y||_inf)``, the
      complementarity ``max_i |y_i| * (distance of (Az)_i to the side y_i
      points at; 1 if that side is absent)`` at most
      ``dual_tolerance * max(1, ||y||_inf)``, *and* the error of the part of
      ``z`` that every minimiser shares (its component orthogonal to the
      directions along which the minimiser is not unique, see
      :func:`~perfect_control.solvers.checks.curvature_parts`; for a
      least-squares QP ``min ||Mz - r||^2`` it determines ``M z``) is at most
      ``dual_tolerance * max(1, ||z||_inf)``. That error is bounded by
      ``||r||_2 / mu_plus`` (``mu_plus`` the smallest non-zero curvature)
      when no inequality row exists, and otherwise measured as the distance
      of that component to the verified KKT point of the answer's active set
      plus that point's own bound. Residuals small relative to the terms do
      not bound that error: the bounded least-squares stage of a one-step QP
      (rank CB = 1) was accepted by them alone, with an error estimate of NaN;
    - with the curvature not computed (problems beyond
      :data:`~perfect_control.solvers.checks.CURVATURE_MAX_VARIABLES`), the
      relative residual tests and the distance to the verified KKT point.

    Every figure is computed from the returned point and duals, never taken
    from the solver's report; an answer without duals cannot be checked for
    optimality and is refused. NaN or inf anywhere in a check refuses the
    answer (every comparison is written ``not x <= tol``), and an accepted
    answer always has a finite ``error_estimate``. A refused answer raises
    :class:`~perfect_control.errors.SolverError` whose message and
    ``record.rejection`` name each failed check with its numbers.

    Parameters and attributes
    -------------------------
    problem: the problem the solver was set up with (its matrices are fixed).
    primal_tolerance, dual_tolerance: the two tolerances above (``dual_tolerance``
        defaults to :data:`~perfect_control.solvers.contract.DEFAULT_DUAL_TOLERANCE`).
    name: the solver's name, for the record and the messages.
    keep_sparse: keep ``P`` and ``A`` sparse when worth it (:func:`~perfect_control.solvers.checks.checker_matrices`):
        then no dense copy, CSR products, and KKT systems factorised by SuperLU.
    P, A: dense copies of the problem's matrices (C order), or CSR ones (``sparse`` is then ``True``).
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
        keep_sparse: bool = False,
    ) -> None:
        self.name = name
        self.problem = problem
        problem.check_finite(name)
        self.primal_tolerance = float(primal_tolerance)
        self.dual_tolerance = float(DEFAULT_DUAL_TOLERANCE.value if dual_tolerance is None else dual_tolerance)
        self.P, self.A, self.sparse = checker_matrices(problem.P, problem.A, keep_sparse)
        self.q = np.array(problem.q, dtype=np.float64)
        self.l = np.array(problem.l, dtype=np.float64)
        self.u = np.array(problem.u, dtype=np.float64)
        self.l_clipped = np.maximum(self.l, -BOUND_CLIP)
        self.u_clipped = np.minimum(self.u, BOUND_CLIP)
        self._owns_vectors = False  # whether l, u and their clipped copies are this checker's (take_equalities)
        self._equality_rows: slice | None = None  # the rows take_equalities checked are equalities
        m, n = self.A.shape
        # the per-step certificate's operands (solvers.certificate_kernel): P and A in CSR form; above
        # _PZ_OUTSIDE variables the product Pz is taken by BLAS (dense) or scipy (sparse) before the pass
        self._P_csr = P_csr = sp.csr_matrix(self.P)
        self._A_csr = sp.csr_matrix(self.A)
        self._packed: tuple | None = None  # (floats, ints) of the compiled pass, laid out at the first check
        self._Pz_outside = n > _PZ_OUTSIDE
        self._P_dense = self.P if not (self._Pz_outside or self.sparse) else _EMPTY_2D  # small: the pass's loops
        # on it vectorise
        self._P_product = self.P if P_csr.nnz > _SPARSE_DENSITY * max(self.P.size, 1) else P_csr
        # the full checks' and refinements' products with A and A': CSR when A is large and sparse
        sparse_A = self.sparse or (m * n > _DENSE_PRODUCT_MAX and self._A_csr.nnz <= _SPARSE_DENSITY * m * n)
        self._A_prod, self._At_prod = (self._A_csr, self._A_csr.T.tocsr()) if sparse_A else (self.A, None)
        self._row_norms = np.sqrt(abs_sums(self._A_csr.multiply(self._A_csr), 1))
        self._sqrt_nz = math.sqrt(max(problem.n_variables, 1))
        self._rounding, self._P_norm, self._At_norm = rounding_constants(self.P, self.A)
        self._A_norm = float(abs_sums(self.A, 1).max(initial=0.0))  # ||A||_inf, for the violation floor
        self._P_lambda_max: float | None = None
        self._q_norm = math.sqrt(self.q.dot(self.q))
        self._violation_factor = violation_floor(1.0, self._rounding, self._A_norm)
        # [c_v, gamma, ||P||, ||A'||, sqrt(nz), dual_tolerance] of the certificate (mu and ||q|| are per call)
        self._constants = np.array(
            [self._violation_factor, self._rounding, self._P_norm, self._At_norm, self._sqrt_nz, self.dual_tolerance]
        )
        self._mu: float | None = None  # curvature, computed at the first check that needs it
        self._singular: tuple[float, np.ndarray | None] | None = None  # (mu_plus, kernel), when mu = 0
        self._set_rows(np.zeros(0, dtype=int), np.arange(self.l.size))  # the rows mu was computed for
        self._bounds_changed = False
        self._refiner = ActiveSetRefiner(self.P, self._A_prod, (problem.P, problem.A))

    def take(self, q, l, u) -> None:
        """Keep the vectors of this solve (``None`` keeps the previous one), and ``l``, ``u`` clipped.

        The clipped copies ``l_clipped``, ``u_clipped`` hold ``±``:data:`~perfect_control.solvers.contract.BOUND_CLIP`
        for an absent side: what OSQP is given, and what keeps ``0 x inf``
        out of the complementarity term.
        """
        if q is not None:
            self.q = q
            self._q_norm = math.sqrt(q.dot(q))  # for the rounding floor; NaN stays NaN
        if l is not None:
            self.l = l
            self.l_clipped = np.maximum(l, -BOUND_CLIP)
            self._bounds_changed = True
            self._owns_vectors = False
        if u is not None:
            self.u = u
            self.u_clipped = np.minimum(u, BOUND_CLIP)
            self._bounds_changed = True
            self._owns_vectors = False

    def take_equalities(self, rows: slice, values: np.ndarray) -> bool:
        """Set ``l = u = values`` on ``rows`` (a slice), equality rows of the current vectors, in place; nothing else
        changes, so the curvature computed for the current equality rows stays valid (no re-check).

        ``False``, with nothing taken, when a row is not an equality now or ``values`` holds NaN, inf or an
        entry at or beyond ``±``:data:`~perfect_control.solvers.contract.BOUND_CLIP`. The first call after
        :meth:`take` copies the vectors (they may be the caller's arrays).
        """
        if not values.dot(values) < BOUND_CLIP * BOUND_CLIP:
            return False
        if not self._owns_vectors or rows != self._equality_rows:
            if not (self.l[rows] == self.u[rows]).all():
                return False
            if not self._owns_vectors:
                self.l, self.u = self.l.copy(), self.u.copy()
                self.l_clipped, self.u_clipped = self.l_clipped.copy(), self.u_clipped.copy()
                self._owns_vectors = True
            self._equality_rows = rows  # checked: equality rows of the vectors owned
        self.l[rows] = values
        self.u[rows] = values
        self.l_clipped[rows] = values
        self.u_clipped[rows] = values
        return True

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
        self._singular = None
        self._bounds_changed = False
        return self._mu

    def singular_parts(self) -> tuple[float, np.ndarray | None]:
        """``(mu_plus, kernel)`` of :func:`~perfect_control.solvers.checks.curvature_parts` for the rows of
        the last :meth:`curvature` (computed once per set of equality rows; for a singular ``P``)."""
        if self._singular is None:
            eq = self._eq_rows
            A_eq = self.A[eq] if self._eq_count else None
            _, mu_plus, kernel = curvature_parts(self.P, A_eq)
            self._singular = (mu_plus, kernel)
        return self._singular

    def seed_curvature(self, eigenvalues: np.ndarray) -> None:
        """Take ``mu`` from the ascending eigenvalues of ``P`` when no row is an equality (saves a solve)."""
        if self._mu is None and not np.any(self.l == self.u) and eigenvalues.size:
            self._mu = curvature_from_eigenvalues(eigenvalues)
            self._singular = None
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
        nnz = A_ineq.nnz if self.sparse else np.count_nonzero(A_ineq)
        # a large, sparse block (a sparse MPC's bounds) is multiplied as CSR: scipy's fixed per-call cost
        # is paid back on large blocks
        size = A_ineq.shape[0] * A_ineq.shape[1]
        sparse = self.sparse or (size > _DENSE_PRODUCT_MAX and nnz <= _SPARSE_DENSITY * size)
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
        r_inf, r2 = stationarity_error(self.P, self.q, self._A_prod, z, y, self._rounding, self._At_prod)
        return r_inf, r2, self._complementarity(z, y, mu)

    # ------------------------------------------------------------------ the checks
    def quick_accept(
        self, z: np.ndarray, y: np.ndarray, objective: float | None = None, *, n_box: int = 0
    ) -> tuple[float, float, float, float] | None:
        """The per-step path of :meth:`assess`: ``(estimate, violation, stationarity, objective)`` if a cheap bound
        accepts ``(z, y)``, else ``None`` (the answer then goes to :meth:`assess`, which may still accept it).

        Everything is computed from the point, in one compiled pass over
        ``P`` and ``A`` (:func:`~perfect_control.solvers.certificate_kernel.certify`,
        which states the arithmetic): ``Az``, ``r = Pz + q + A'y``. Accepted when the violation of
        ``l <= Az <= u`` is at the rounding floor
        (:func:`~perfect_control.solvers.checks.violation_floor`; its 2-norm
        against ``sqrt(m)`` floors), the curvature ``mu`` is positive, and
        ``(||r||_2 + sqrt(nz) delta) / mu`` (``delta`` the rounding floor,
        :func:`~perfect_control.solvers.checks.residual_floor`, or the elementwise floor of the products when
        that one is too pessimistic) plus the
        complementarity term is at most ``dual_tolerance * max(1, ||z||_inf)``; that term is
        first bounded by the largest gap ``g_i`` of a row with ``y_i != 0``
        (each row's term is a minimum that includes ``g_i``; for an
        active-set answer, whose multipliers vanish off its working set, it
        is the rounding of the active rows), and computed here only when that bound
        is too loose. Once the checker's refiner keeps a factor of ``P``, a bound that refuses a feasible
        answer gives way to its error measured as :meth:`assess` measures it (:meth:`_measured`), in a few
        products. NaN or inf anywhere gives ``None``. The figures returned (for the record) are
        the largest violation and ``||r||_inf``; the objective ``1/2 z'Pz + q'z`` is computed
        from the point (``objective``, a solver's own value, is not evidence and is ignored).

        ``n_box``: rows ``i < n_box`` are the bounds ``l_i <= z_i <= u_i`` of the first variables; ``z`` is
        first moved onto them in place (an active-set solver meets an active bound only to its rounding).
        """
        mu = self._mu if (self._mu is not None and not self._bounds_changed) else self.curvature()
        equalities = self.l is self.u  # every row an equality (one array, as the one-step plans pass)
        lo, hi = (self.l, self.l) if equalities else (self.l_clipped, self.u_clipped)
        if self._Pz_outside:  # large: the product by BLAS / scipy, after the move onto the box
            if n_box:
                zb = z[:n_box]
                np.minimum(zb, hi[:n_box], out=zb)
                np.maximum(zb, lo[:n_box], out=zb)
            Pz = self._P_product.dot(z)
            n_box = 0
        else:
            Pz = _EMPTY
        if _certify is None:  # (also in a process that unpickled this checker)
            _load_kernel()
        if self._packed is None:
            self._packed = _pack(self._P_dense, self._P_csr, self._A_csr, self._constants)
        code, estimate, violation, stationarity, value = _certify(
            z, y, Pz, self.q, lo, hi, equalities, n_box, mu, self._q_norm, *self._packed
        )
        if code == _ACCEPTED:
            return estimate, violation, stationarity, value
        limit = self.dual_tolerance * max(1.0, float(np.abs(z).max(initial=0.0)))
        if code == _NEEDS_COMPLEMENTARITY:  # the gap bound was too loose: the term itself
            estimate = estimate + self._complementarity(z, y, mu)
            if estimate <= limit:
                return estimate, violation, stationarity, value
        if estimate == estimate and self._refiner.factor:  # the bound refused a feasible answer: measure it
            measured = self._measured(z, y, mu, Pz if Pz.size else None)[0]
            if measured <= limit:  # (NaN: refused)
                return measured, max(violation, 0.0), stationarity, value
        return None

    def refine(self, z: np.ndarray, y: np.ndarray, Pz: np.ndarray | None = None) -> KKTPoint | None:
        """:func:`~perfect_control.solvers.kkt.refine_on_active_set` on the current data and tolerances, by the
        checker's :class:`~perfect_control.solvers.kkt.ActiveSetRefiner` (once it keeps a factor of ``P``,
        :meth:`quick_accept` also measures an answer its bound does not accept; ``Pz``: ``P @ z``, if known)."""
        tolerances = {"primal_tolerance": self.primal_tolerance, "dual_tolerance": self.dual_tolerance}
        return self._refiner(self.q, self.A, self.l, self.u, z, y, **tolerances, Pz=Pz)

    def assess(self, z: np.ndarray, dual: np.ndarray | None, *, ok: bool, refine: bool = True) -> Assessment:
        """Run the checks of the class docstring on ``(z, dual)``, every figure computed from the point.

        The dual checks run only when the solver reports success and the
        point is feasible. ``refine=False`` lets the bound decide without
        measuring the actual error when ``mu > 0`` (no factorisation: for a
        first pass that a more accurate solve will follow if it is refused);
        with ``mu = 0`` the error can only be measured, and is.
        """
        viol, failures = self._primal_check(z)
        nan = float("nan")
        if not ok or failures:
            return Assessment(viol, nan, nan, tuple(failures))
        if dual is None and self.l.size == 0:
            dual = np.zeros(0)
        if dual is None:
            return Assessment(
                viol, nan, nan, ("the solver returned no duals, so the optimality of its point cannot be checked",)
            )
        y = np.asarray(dual, dtype=np.float64)
        if y.shape != self.l.shape:
            return Assessment(viol, nan, nan, (f"the duals have shape {y.shape}, expected {self.l.shape}",))
        mu = self.curvature()
        if mu > 0.0:  # False for nan: not computed
            assessment = self._bounded_checks(z, y, viol, mu, refine)
        else:
            assessment = singular_checks(self, z, y, viol, mu)  # mu = 0 or not computed
        if assessment.accepted and not math.isfinite(assessment.error_estimate):  # never accept without a bound
            return Assessment(
                viol,
                assessment.stationarity,
                assessment.error_estimate,
                (f"error estimate {assessment.error_estimate} is not a finite number: the answer cannot be certified",),
                assessment.kkt_point,
                assessment.refined,
            )
        return assessment

    def _primal_check(self, z: np.ndarray) -> tuple[float, list[str]]:
        """The constraint violation at ``z`` and the failure it makes, if any (NaN or inf fails)."""
        viol = primal_violation(self._A_prod, z, self.l, self.u)
        tol = self.primal_tolerance
        if viol <= tol:  # False for nan; the relative test is only needed (and paid) above tol
            return viol, []
        scale = max(1.0, float(np.abs(self._A_prod @ z).max(initial=0.0))) if math.isfinite(viol) else 1.0
        if viol <= tol * scale and math.isfinite(scale):
            return viol, []
        return viol, [f"constraint violation {viol:.3g} > tolerance {tol:.1g} x max(1, ||Az||_inf) = {tol * scale:.3g}"]

    def _limit(self, z: np.ndarray) -> float:
        """``dual_tolerance * max(1, ||z||_inf)`` (NaN when ``z`` is not finite, which no test passes)."""
        size = float(np.abs(z).max(initial=0.0))
        return self.dual_tolerance * (size if size > 1.0 or size != size else 1.0)

    def _bounded_checks(self, z, y, viol: float, mu: float, refine: bool) -> Assessment:
        """The checks for ``mu > 0``: the bound from the residuals, else the distance to the KKT point."""
        dtol = self.dual_tolerance
        limit = self._limit(z)
        stationarity, r2, comp = self._error_terms(z, y, mu)
        estimate = r2 / mu + comp
        if estimate <= limit and not self._at_rounding(z, viol):  # the residual bound ignores the violation's effect
            estimate += self._violation_effect(z, viol, mu)
        if estimate <= limit:
            return Assessment(viol, stationarity, estimate, ())
        if not refine:
            failure = self._bound_failure(estimate, limit, stationarity, mu, comp)
            return Assessment(viol, stationarity, estimate, (failure,))
        measured, distance, own_bound, point = self._measured(z, y, mu)  # the bound is for the worst
        if point is None:  # direction: the error measured
            failure = self._bound_failure(estimate, limit, stationarity, mu, comp)
            return Assessment(viol, stationarity, estimate, (failure,), None, True)
        failures = ()
        if not measured <= limit:
            failures = (
                f"distance {distance:.3g} to the KKT point of its active set, plus that point's "
                f"own error bound {own_bound:.3g}, > tolerance {dtol:.1g} x max(1, ||z||_inf) = "
                f"{limit:.3g} (stationarity residual ||Pz + q + A'y||_inf = {stationarity:.3g}, "
                f"curvature mu = {mu:.3g} of P)",
            )
        return Assessment(viol, stationarity, measured, failures, point, True)

    def _measured(self, z, y, mu: float, Pz=None) -> tuple[float, float, float, KKTPoint | None]:
        """``(measured, distance, own bound, point)``: the error of ``z`` measured against the verified KKT point
        of its active set (:meth:`refine`); ``(nan, nan, nan, None)`` without such a point.

        The KKT point is itself computed in floating point: its residuals are rounding, not zero, and on a
        curvature ``mu`` they allow an error of ``||r_kkt|| / mu`` (plus its complementarity term). Measured
        error = ``||z - z_kkt||_inf`` + that bound: what is certified, not what is hoped.
        """
        point = self.refine(z, y, Pz)
        if point is None:
            return math.nan, math.nan, math.nan, None
        distance = float(np.abs(z - point.z).max(initial=0.0))
        _, r2_kkt, comp_kkt = self._error_terms(point.z, point.y, mu)
        own_bound = r2_kkt / mu + comp_kkt
        return distance + own_bound, distance, own_bound, point

    def _at_rounding(self, z: np.ndarray, viol: float) -> bool:
        """Whether ``viol`` is at most rounding (:func:`~perfect_control.solvers.checks.violation_floor`)."""
        return viol <= violation_floor(math.sqrt(z.dot(z)), self._rounding, self._A_norm)

    def _violation_effect(self, z: np.ndarray, viol: float, mu: float) -> float:
        """:func:`~perfect_control.solvers.checks.violation_effect` on this problem (an SVD, paid only then)."""
        if self._P_lambda_max is None:  # (kept sparse: ||P||_inf, an upper bound of lambda_max)
            dense = float(np.linalg.norm(self.P, 2)) if self.P.shape[0] and not self.sparse else 0.0
            self._P_lambda_max = self._P_norm if self.sparse else dense
        return violation_effect(self.A, self.l, self.u, z, viol, self.primal_tolerance, self._P_lambda_max / mu)

    def _bound_failure(self, estimate: float, limit: float, stationarity: float, mu: float, comp: float) -> str:
        return (
            f"estimated error of z {estimate:.3g} > tolerance {self.dual_tolerance:.1g} x max(1, ||z||_inf) = "
            f"{limit:.3g} (stationarity residual ||Pz + q + A'y||_inf = {stationarity:.3g} on the curvature "
            f"mu = {mu:.3g} of P" + (f", complementarity term {comp:.3g})" if comp else ")")
        )

    def _has_inequalities(self) -> bool:
        """Whether a row that is not an equality exists (at the last :meth:`curvature`)."""
        rows = self._ineq_rows
        return (rows.stop > rows.start) if isinstance(rows, slice) else bool(rows.size)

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
        infeasible: bool = False,
        raw: Any = None,
        assessment: Assessment | None = None,
    ) -> QPSolution:
        """Check the answer (:meth:`assess`, unless ``assessment`` is given), build the record, raise or return.

        Raises :class:`~perfect_control.errors.InfeasibleError` when the
        solver certified infeasibility, :class:`~perfect_control.errors.SolverError`
        when it failed or a check refused its answer; both carry the record,
        whose ``rejection`` lists the failed checks.
        """
        if assessment is None:
            assessment = self.assess(z, dual, ok=ok)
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
