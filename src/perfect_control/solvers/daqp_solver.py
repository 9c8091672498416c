"""DAQP through its own ``daqp.Model``: the Hessian factorised once, per step only the changed vectors, warm started.

DAQP (Arnström, Bemporad and Axehill, IEEE TAC 2022) is a dual active-set
solver for dense QPs

.. math::  \\min_z \\tfrac12 z^T H z + f^T z \\quad \\text{s.t.} \\quad
           b_{lower} \\le \\begin{bmatrix} z_{1:m_s} \\\\ A z \\end{bmatrix} \\le b_{upper},

where the first ``m_s`` rows are simple bounds on the first ``m_s`` variables.
The adapter maps the package's OSQP form ``l <= A z <= u`` onto it once, at
set-up:

- rows of ``A`` with one non-zero equal to 1 (:func:`~perfect_control.solvers.backend.split_box_rows`)
  become DAQP's simple bounds (``m_s`` is one more than the largest variable
  so bounded; a variable below it without a bound row gets ``±1e30``, DAQP's
  infinity), the other rows its dense general rows;
- a row with ``l_i = u_i`` is an equality, DAQP's ``sense = 5``
  (active and immutable); the sense is sent again only when the pattern of
  equality rows changes;
- absent sides (``±inf``) are given at ``±1e30``
  (:data:`~perfect_control.solvers.contract.BOUND_CLIP`).

Per step
    ``solve(q, l, u)`` calls ``Model.update`` with only what changed
    (``f`` when ``q`` is given, ``bupper``/``blower`` when ``l`` or ``u``
    is) and ``Model.solve``. The model keeps the factorisation of ``H`` and
    the working set of the last solve, so a step whose active set did not
    change costs one or two iterations. DAQP's multipliers ``lam`` follow
    OSQP's sign convention (``Hz + f + A'lam = 0``, ``lam_i > 0`` at an active
    upper side) and are mapped back to the rows of ``A``. The returned point's
    simply bounded variables are moved onto their bounds where they cross them
    (DAQP solves in a transformed space and meets an active bound only to the
    rounding of that transformation, ~1e-14 on a condensed MPC with
    ``R = 1e-3``): a move no larger than the violation, after which the
    checks run on the point returned.

Certification
    An answer is accepted from the returned point and multipliers only:
    :meth:`~perfect_control.solvers.checker.AnswerChecker.quick_accept` checks
    the violation of ``l <= Az <= u`` against its rounding floor and bounds the
    error of ``z`` by the stationarity residual ``||Hz + f + A'y||_2`` over
    the curvature ``mu`` of ``H`` plus the complementarity term, in a few
    matrix-vector products; an answer it does not accept goes to the full
    :meth:`~perfect_control.solvers.checker.AnswerChecker.assess` (the relative
    violation test, the distance to the verified KKT point of the active
    set). DAQP's own exit flag is necessary (``1`` optimal) but never
    sufficient. A negative flag raises
    :class:`~perfect_control.errors.SolverError` (``-1``, infeasible:
    :class:`~perfect_control.errors.InfeasibleError`) whose record's status
    names the flag (:data:`~perfect_control.solvers.exit_codes.DAQP_EXIT_FLAGS`).

A singular ``H``
    DAQP solves a positive semidefinite QP by proximal-point iterations
    (its ``eps_prox``, automatic by default). The minimiser is then not
    unique, and what is certified is what the checks of a singular ``P``
    certify (see :class:`~perfect_control.solvers.checker.AnswerChecker`):
    small stationarity and complementarity residuals relative to the terms,
    and the error of the part of ``z`` that every minimiser shares; not
    which minimiser was returned. ``solver="auto"`` sends such problems to
    OSQP (:func:`~perfect_control.solvers.selection.choose_solver`), except a least-squares QP over a box
    whose factor is given, which goes to
    :class:`~perfect_control.solvers.box_least_squares.BoxLeastSquaresSolver`.

Options (:data:`DAQP_DEFAULTS`) are DAQP's settings; the adapter checks their
names and types itself, as ``Model.settings`` accepts any key silently.
"""

from __future__ import annotations

import math
import numbers
import time
from typing import Any

import daqp
import numpy as np

from ..errors import InvalidParameterError, InvalidTypeError, SolverError
from .backend import split_box_rows
from .checker import AnswerChecker
from .contract import BOUND_CLIP, QPProblem, QPSolution, QPSolver, fast_record, solution_recorded_later
from .exit_codes import DAQP_EXIT_FLAGS, DAQP_INFEASIBLE, exit_text
from .silence import silenced

__all__ = ["DAQP_DEFAULTS", "DAQPSolver"]

#: Settings every DAQP solve uses unless overridden. ``primal_tol = 1e-10``: DAQP adds a violated row to
#: the working set only beyond this (its default 1e-6 would leave violations above the package's primal
#: tolerance 1e-7 to the checks); ``dual_tol = 1e-14``: a row leaves the working set when its multiplier
#: has the wrong sign beyond this (at its default 1e-12 it can stop early on a singular problem, a
#: bounded least-squares stage; the same setting as the package's ``"qpsolvers:daqp"``).
DAQP_DEFAULTS: dict[str, Any] = {"primal_tol": 1e-10, "dual_tol": 1e-14}

#: DAQP's integer settings; every other setting is a float.
_INT_SETTINGS = frozenset({"cycle_tol", "iter_limit", "eq_reduction", "presolve"})
#: Settings that must be >= 0 (``eps_prox`` and ``eta_prox`` take negative values: automatic).
_NONNEGATIVE = frozenset(
    {"primal_tol", "dual_tol", "zero_tol", "pivot_tol", "progress_tol", "sing_tol", "refactor_tol", "time_limit"}
)
_OPTIMAL = 1
_SOFT_OPTIMAL = 2
_EQUALITY = 5  # DAQP's sense bits ACTIVE | IMMUTABLE
_isfinite = math.isfinite
_CLIP_SQUARED = BOUND_CLIP * BOUND_CLIP
_sqrt = math.sqrt
_clock = time.perf_counter
_record = fast_record
_solution = QPSolution.fast
_later = solution_recorded_later


def _accepted_record(name: str, info: dict, accepted: tuple, elapsed: float):
    """The record of an answer :meth:`~perfect_control.solvers.checker.AnswerChecker.quick_accept` accepted."""
    estimate, violation, stationarity, objective = accepted
    raw = {"exitflag": _OPTIMAL, "solve_time": info["solve_time"]}
    return _record(
        name, "optimal", True, info["iterations"], objective, violation, stationarity, elapsed, raw, estimate, ""
    )


def _settings_of(options: dict, name: str) -> dict:
    """:data:`DAQP_DEFAULTS` merged with ``options``, each checked by name, type and range."""
    known = set(daqp.Model().settings)
    for key, value in options.items():
        if key not in known:
            raise InvalidParameterError(
                f"{name}: DAQP has no setting {key!r}; its settings are {', '.join(sorted(known))}."
            )
        if key in _INT_SETTINGS:
            if isinstance(value, bool) or not isinstance(value, numbers.Integral):
                raise InvalidTypeError(f"{name}: the setting {key!r} must be an integer, got {value!r}.")
            if key == "iter_limit" and value < 1:
                raise InvalidParameterError(f"{name}: the setting 'iter_limit' must be >= 1, got {value}.")
        elif isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise InvalidTypeError(
                f"{name}: the setting {key!r} must be a number, got {value!r} of type {type(value).__name__}."
            )
        elif key in _NONNEGATIVE and not value >= 0:
            raise InvalidParameterError(f"{name}: the setting {key!r} must be >= 0, got {value!r}.")
    return {**DAQP_DEFAULTS, **options}


class DAQPSolver(QPSolver):
    """A dense QP solved by DAQP's ``Model``, set up once; :meth:`solve` updates only what changed.

    Parameters
    ----------
    problem:
        The QP; ``P`` is used as the full symmetric matrix (dense).
    options:
        DAQP settings overriding :data:`DAQP_DEFAULTS`.
    primal_tolerance, dual_tolerance:
        Accepted constraint violation and implied error, see
        :class:`~perfect_control.solvers.checker.AnswerChecker`.
    verbose:
        Let DAQP print (it prints nothing in a normal solve).

    Attributes
    ----------
    name: ``"daqp"``.
    problem: the problem the solver was set up with (its matrices are fixed).
    checker: the :class:`~perfect_control.solvers.checker.AnswerChecker` that judges each answer.
    settings: the DAQP settings in use.
    """

    _handles = ("_model",)

    def __init__(
        self,
        problem: QPProblem,
        options: dict | None = None,
        *,
        primal_tolerance: float,
        dual_tolerance: float | None = None,
        verbose: bool = False,
        name: str = "daqp",
    ) -> None:
        self.name = name
        self.problem = problem
        self.verbose = bool(verbose)
        self.settings = _settings_of(dict(options or {}), name)
        self.checker = checker = AnswerChecker(problem, primal_tolerance, dual_tolerance, name=name)
        n, m = problem.n_variables, problem.n_constraints
        box_rows, box_vars, general = split_box_rows(problem.A)
        ms = int(box_vars.max()) + 1 if box_vars.size else 0
        # DAQP's rows are [z_0 .. z_{ms-1}; A_general z]; row j of DAQP takes entry order[j] of [v; absent]
        order = np.full(ms + general.size, m, dtype=np.intp)
        order[box_vars] = box_rows
        order[ms:] = general
        self._ms = ms
        self._identity = bool(order.size == m and np.array_equal(order, np.arange(m)))
        self._order = order
        self._rows = order < m  # DAQP rows that are rows of A (the others: absent simple bounds)
        self._A_general = np.ascontiguousarray(checker.A[general]) if general.size else np.zeros((0, n))
        self._H = np.ascontiguousarray(0.5 * (checker.P + checker.P.T))
        self._eq = np.zeros(order.size, dtype=bool)
        self._resend = False
        self._set_up(None)

    # ------------------------------------------------------------ the DAQP form
    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(bupper, blower)`` of DAQP's rows from the checker's clipped ``u``, ``l``."""
        checker = self.checker
        if self._identity:
            return checker.u_clipped, checker.l_clipped
        order = self._order
        upper = np.append(checker.u_clipped, BOUND_CLIP)[order]
        lower = np.append(checker.l_clipped, -BOUND_CLIP)[order]
        return upper, lower

    def _sense(self, upper: np.ndarray, lower: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
        """DAQP's sense: ``5`` on equality rows, the working set ``start`` (or 0) elsewhere; keeps the pattern."""
        eq = upper == lower
        self._eq = eq
        self._all_equalities = bool(eq.all()) and self._ms == 0
        sense = np.zeros(eq.size, dtype=np.intc) if start is None else np.array(start, dtype=np.intc)
        sense[eq] = _EQUALITY
        return sense

    def _set_up(self, start: np.ndarray | None) -> None:
        """DAQP's model for the problem with the checker's current vectors (working set ``start``, if given)."""
        upper, lower = self._bounds()
        self._box = (upper[: self._ms], lower[: self._ms])
        self._model = model = daqp.Model()
        model.settings = self.settings
        with silenced(not self.verbose):
            flag, _ = model.setup(
                self._H, np.array(self.checker.q), self._A_general, upper, lower, self._sense(upper, lower, start)
            )
        if flag < 0:
            raise SolverError(
                f"{self.name} refused the problem at setup: DAQP exit flag {flag} "
                f"({exit_text(DAQP_EXIT_FLAGS, flag)}). A non-convex P is refused; use another solver otherwise."
            )

    # ------------------------------------------------------------ copies and pickles
    def _warm_point(self) -> np.ndarray | None:
        """The working set of the last answer as DAQP's sense (from the signs of its non-zero multipliers)."""
        lam = getattr(self, "_lam", None)
        if lam is None:
            return None
        return np.where(lam > 0, 1, np.where(lam < 0, 3, 0)).astype(np.intc)  # ACTIVE, ACTIVE | LOWER

    def _restore(self, point) -> str:
        """DAQP set up again with the current vectors, from the carried working set."""
        self._set_up(point)
        if point is None:
            return ""
        return (
            f"{self.name} set up again by a copy or unpickling: warm started from the working set of the last "
            "answer (its non-zero multipliers)"
        )

    # ------------------------------------------------------------ per step
    def solve(self, q=None, l=None, u=None) -> QPSolution:
        """Update what changed (``Model.update``), solve warm started from the last working set, check."""
        if not self._resend:
            if l is None and u is None and q is not None:
                return self.solve_linear_term(q)
            if q is None and l is u and l is not None and self._all_equalities:
                return self._solve_equalities(l)
        return self._solve_general(q, l, u)

    def _solve_general(self, q, l, u) -> QPSolution:
        """:meth:`solve` for any change of the vectors."""
        checker = self.checker
        checker.take(q, l, u)
        if self._resend:
            q, l = checker.q, checker.l
        model = self._model
        t0 = _clock()
        if q is not None and not _isfinite(checker._q_norm) and not np.isfinite(q).all():  # (the norm: take's)
            self._resend = True
            raise SolverError(
                f"{self.name} refused the data of this solve: q holds NaN or inf (the step's data overflowed: "
                "rescale the plant's units)."
            )
        if (l is not None or u is not None) and self._order.size:  # (no row: nothing to update)
            upper, lower = self._bounds()
            self._box = (upper[: self._ms], lower[: self._ms])
            # the pattern of equality rows: unchanged when every row was one and l is u (the one-step QPs)
            if not (l is u and self._all_equalities) and ((upper == lower) != self._eq).any():  # a new sense
                code = model.update(f=q, bupper=upper, blower=lower, sense=self._sense(upper, lower))
            else:
                code = model.update(f=q, bupper=upper, blower=lower)
        elif q is not None:
            code = model.update(f=q)
        else:
            code = 0
        self._refuse_update(code)
        return self._judge(*model.solve(), t0)  # DAQP's solve prints nothing (its set-up is silenced)

    def solve_linear_term(self, q: np.ndarray, q_norm: float | None = None) -> QPSolution:
        """:meth:`solve` when only ``q`` changes (a condensed MPC's step): the same steps, fewer branches.

        The record of an accepted answer is built when first read
        (:func:`~perfect_control.solvers.contract.solution_recorded_later`).
        """
        if self._resend:
            return self.solve(q=q)
        checker = self.checker
        if q_norm is None:
            q_norm = _sqrt(q.dot(q))
        checker.q = q
        checker._q_norm = q_norm  # (what take computes)
        if not _isfinite(q_norm) and not np.isfinite(q).all():
            self._resend = True
            raise SolverError(
                f"{self.name} refused the data of this solve: q holds NaN or inf (the step's data overflowed: "
                "rescale the plant's units)."
            )
        model = self._model
        t0 = _clock()
        code = model.update(f=q)
        if code < 0:
            self._refuse_update(code)
        z, fval, flag, info = model.solve()
        if flag == _OPTIMAL and self._identity:  # (_short_answer's accepting path, one call fewer)
            lam = info["lam"]
            self._lam = lam
            accepted = checker.quick_accept(z, lam, n_box=self._ms)
            if accepted is not None:
                return _later(z, lam, _accepted_record, (self.name, info, accepted, _clock() - t0))
            return self._judge(z, fval, flag, info, t0, tried=True)
        return self._short_answer(z, fval, flag, info, t0)

    def _solve_equalities(self, b: np.ndarray) -> QPSolution:
        """:meth:`solve` when every row is an equality ``A z = b`` and only ``b`` changes (the unbounded one-step
        QP): the same steps, fewer branches; the record built when first read."""
        if not b.dot(b) < _CLIP_SQUARED:  # NaN, inf, or a side at DAQP's infinity: the general path names it
            return self._solve_general(None, b, b)
        checker = self.checker
        checker.l = checker.u = checker.l_clipped = checker.u_clipped = b  # (what take leaves: |b| < 1e30)
        model = self._model
        t0 = _clock()
        code = model.update(bupper=b, blower=b)
        if code < 0:
            self._refuse_update(code)
        return self._short_answer(*model.solve(), t0)  # (every row an equality: identity order, no box)

    def _short_answer(self, z: np.ndarray, fval: float, flag: int, info: dict, t0: float) -> QPSolution:
        """The short paths' end: an optimal answer in DAQP's identity order certified in place (the pass moves
        ``z`` onto the box), its record built when read; anything else judged by :meth:`_judge`."""
        tried = flag == _OPTIMAL and self._identity
        if tried:
            lam = info["lam"]
            self._lam = lam
            accepted = self.checker.quick_accept(z, lam, n_box=self._ms)
            if accepted is not None:
                return _later(z, lam, _accepted_record, (self.name, info, accepted, _clock() - t0))
        return self._judge(z, fval, flag, info, t0, tried=tried)

    def _refuse_update(self, code: int) -> None:
        """Raise when DAQP's ``update`` refused the data (``code < 0``); the next solve sends everything again."""
        if code < 0:
            self._resend = True
            why = self._beyond_infinity() or "check that l <= u in every row."
            raise SolverError(f"{self.name} refused the data of this solve (DAQP's update returned {code}): {why}")
        self._resend = False

    def _judge(self, z: np.ndarray, fval: float, flag: int, info: dict, t0: float, tried: bool = False) -> QPSolution:
        """The answer of ``Model.solve`` checked from the point: accepted with its record, or raised
        (``tried``: :meth:`~perfect_control.solvers.checker.AnswerChecker.quick_accept` refused it already)."""
        checker = self.checker
        # onto the simple bounds: DAQP meets an active one only to its rounding (~1e-14 seen); with DAQP's
        # rows those of A (identity order) the certificate's pass does it
        n_box = self._ms if self._identity and flag == _OPTIMAL else 0
        if self._ms and not n_box:
            zb = z[: self._ms]
            np.minimum(zb, self._box[0], out=zb)
            np.maximum(zb, self._box[1], out=zb)
        elapsed = _clock() - t0
        lam = info["lam"]
        self._lam = lam
        y = lam if self._identity else self._duals(lam)
        if flag == _OPTIMAL and not tried:
            accepted = checker.quick_accept(z, y, n_box=n_box)
            if accepted is not None:  # the per-step path
                return _solution(z, y, _accepted_record(self.name, info, accepted, _clock() - t0))
        status = f"DAQP exit flag {flag} ({exit_text(DAQP_EXIT_FLAGS, flag)})"
        ok = flag in (_OPTIMAL, _SOFT_OPTIMAL)
        if not ok and self._beyond_infinity():  # not an infeasibility: data DAQP cannot represent
            raise SolverError(f"{self.name} refused the data of this solve: {self._beyond_infinity()}")
        if not ok:
            z = np.full(z.size, np.nan) if flag == DAQP_INFEASIBLE else z
        return checker.finish(
            z,
            y if ok else None,
            status="optimal" if flag == _OPTIMAL else status,
            ok=ok,
            iterations=info["iterations"],
            solve_time=elapsed,
            infeasible=flag == DAQP_INFEASIBLE,
            raw={"exitflag": flag, "solve_time": info["solve_time"]},
        )

    def _beyond_infinity(self) -> str:
        """What makes the checker's current bounds unrepresentable in DAQP, naming the first such row
        (``""`` when nothing does): a side at or beyond ``±1e30``, which DAQP reads as absent."""
        checker = self.checker
        with np.errstate(invalid="ignore"):
            beyond = np.flatnonzero(~(checker.l < BOUND_CLIP) | ~(checker.u > -BOUND_CLIP))
        if beyond.size:
            i = int(beyond[0])
            return (
                f"row {i} has l = {checker.l[i]:.3g}, u = {checker.u[i]:.3g}, beyond DAQP's infinity "
                f"±{BOUND_CLIP:.0e}, where a bound is read as absent; the data are too large (e.g. a state of "
                "that size): rescale the plant's units."
            )
        return ""

    def _duals(self, lam: np.ndarray) -> np.ndarray:
        """Multipliers of the rows of ``A`` from DAQP's (absent simple bounds dropped)."""
        y = np.zeros(self.checker.l.size)
        rows = self._rows
        y[self._order[rows]] = lam[rows]
        return y
