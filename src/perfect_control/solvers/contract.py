"""The one contract between QP builders and solver adapters.

A problem is held in OSQP's form,

.. math::  \\min_z \\tfrac12 z^T P z + q^T z \\quad \\text{s.t.} \\quad l \\le A z \\le u,

(equality rows have ``l = u``; ``±inf`` marks a missing side). Matrices are
fixed when a solver is set up; per step only the vectors ``q``, ``l``, ``u``
change, as in OSQP's ``update``. Every solve returns a :class:`QPSolution`
carrying a :class:`SolveRecord`; a failed or inaccurate solve raises
:class:`~perfect_control.errors.SolverError` (or ``InfeasibleError``) with
that record attached, never a silently wrong ``z``. How an answer is judged
is the business of :mod:`~perfect_control.solvers.checks`.
"""

from __future__ import annotations

import copy
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, fields, replace
from functools import cached_property
from typing import Any

import numpy as np
import scipy.sparse as sp

from ..errors import NonFiniteError, SolverError

__all__ = [
    "QPProblem",
    "SolveRecord",
    "QPSolution",
    "QPSolver",
    "Tolerance",
    "DEFAULT_PRIMAL_TOLERANCE",
    "DEFAULT_DUAL_TOLERANCE",
    "BOUND_CLIP",
    "fast_record",
]


@dataclass(frozen=True)
class QPProblem:
    """``min 1/2 z'Pz + q'z  subject to  l <= A z <= u`` with ``P`` (nz, nz) symmetric PSD, ``A`` (m, nz).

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

    def check_finite(self, name: str = "QP") -> None:
        """Refuse NaN or inf in ``P``, ``A``, ``q`` and NaN in ``l``, ``u`` (``NonFiniteError`` naming the part).

        Such a problem can be neither solved nor checked: an infinity is
        allowed only as an absent side of a bound.
        """
        parts = (("P", self.P.data), ("A", self.A.data), ("q", np.asarray(self.q, dtype=np.float64)))
        for label, values in parts:
            if not np.isfinite(values).all():
                raise NonFiniteError(
                    f"{name}: the problem's {label} holds NaN or inf; a QP needs finite matrices and a finite q "
                    "(an absent bound, -inf in l or +inf in u, is the only infinity allowed)."
                )
        for label, values in (("l", self.l), ("u", self.u)):
            if np.isnan(np.asarray(values, dtype=np.float64)).any():
                raise NonFiniteError(
                    f"{name}: the problem's {label} holds NaN; an absent side is -inf (l) or +inf (u)."
                )

    @property
    def n_constraints(self) -> int:
        return self.A.shape[0]


@dataclass(frozen=True)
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
    primal_residual: ``max`` violation of ``l <= A z <= u`` at the returned point.
    dual_residual: the stationarity residual ``||P z + q + A' y||_inf``, computed from the returned
        point and duals (never taken from the solver's report); ``nan`` without duals.
    solve_time: wall time of the solve call, seconds (refinements and re-solves included).
    raw: the solver's raw result object, for inspection. Copies and pickles carry it as it is, except an
        exception a backend raised, which they carry as ``{"error": <type name>, "message": <text>}`` (an
        exception of a solver library need not survive unpickling).
    error_estimate: a bound of the error ``||z - z*||_inf`` from the residuals through the curvature of
        ``P`` (or the measured distance to the verified KKT point of the active set; see
        :class:`~perfect_control.solvers.checker.AnswerChecker`); for a ``P`` singular on the free
        directions, the error of the part of ``z`` that every minimiser shares. Always finite for an
        accepted answer; ``nan`` when it could not be bounded (the answer is then refused).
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

    def __reduce__(self):
        values = [getattr(self, f.name) for f in fields(self)]
        if isinstance(self.raw, BaseException):
            values[8] = {"error": type(self.raw).__name__, "message": str(self.raw)}
        return type(self), tuple(values)


_RECORD_FIELDS = tuple(f.name for f in fields(SolveRecord))
_new = object.__new__
_clock = time.perf_counter


def fast_record(*values: Any) -> SolveRecord:
    """``SolveRecord(*values)`` (all eleven fields, in order) without the frozen dataclass's
    ``object.__setattr__`` per field: the same object, for the per-step path of the adapters."""
    record = _new(SolveRecord)
    record.__dict__.update(zip(_RECORD_FIELDS, values))
    return record


class _SolutionRecordedLater:
    """Mixed into :class:`QPSolution` by :func:`solution_recorded_later`: ``record`` built when first read."""

    @cached_property
    def record(self) -> SolveRecord:
        build, args = self.__dict__.pop("_record_of")
        return build(*args)


def solution_recorded_later(z: np.ndarray, dual: np.ndarray | None, build, args: tuple) -> QPSolution:
    """A :class:`QPSolution` of an accepted answer whose :class:`SolveRecord` is ``build(*args)``, built when
    ``record`` is first read: the per-step path of a controller that keeps only the latest record pays for
    it only when someone looks. The same object otherwise (equality, copies and pickles read the record)."""
    solution = _new(_LaterSolution)
    solution.__dict__.update(z=z, dual=dual, _record_of=(build, args))
    return solution


#: The instance attributes over the class's methods that a restored solver's first solve removes.
_ONCE = ("solve", "solve_linear_term")


def _noted(record: SolveRecord, note: str) -> SolveRecord:
    return replace(record, status=f"{record.status}; {note}")


@dataclass(frozen=True)
class QPSolution:
    """A primal solution ``z``, the duals of ``l <= A z <= u`` when known, and the record."""

    z: np.ndarray
    dual: np.ndarray | None
    record: SolveRecord

    @classmethod
    def fast(cls, z: np.ndarray, dual: np.ndarray | None, record: SolveRecord) -> QPSolution:
        """``QPSolution(z, dual, record)`` without the frozen dataclass's ``object.__setattr__`` per field (the
        per-step path of the adapters; the same object)."""
        solution = _new(cls)
        solution.__dict__.update(z=z, dual=dual, record=record)
        return solution


class _LaterSolution(_SolutionRecordedLater, QPSolution):
    __slots__ = ()

    def __reduce__(self):
        return QPSolution, (self.z, self.dual, self.record)


class QPSolver(ABC):
    """A solver set up once for a problem's matrices; :meth:`solve` updates only vectors.

    Every adapter owns a :attr:`checker` (a :class:`~perfect_control.solvers.checker.AnswerChecker`)
    that judges each answer from the returned point and builds its record.

    Copies and pickles
        A solver survives :func:`copy.copy`, :func:`copy.deepcopy`, :mod:`pickle` and cloudpickle: the
        copy carries the problem, options, tolerances, ``verbose``, the checker with the current vectors,
        and the warm-start point, and sets the solver library's objects (:attr:`_handles`) up again
        (:meth:`_restore`), once, when it is loaded. ``copy.copy`` is a deep copy: two solvers never share
        a workspace or a warm start. Where the copy cannot continue exactly as the original would (OSQP:
        its ADMM step size, scaling and iterates restart from the carried answer), :attr:`restored` says
        so and the record of the copy's first solve has it appended to its status
        (``"...; <restored>"``); every later solve is the solver's own. ``restored`` is ``""`` for a
        solver set up by :func:`~perfect_control.solvers.make_solver` and for a copy that continues
        exactly (no handle, or the whole warm start passed as data at every solve).
    """

    name: str
    checker: Any
    #: Attributes holding the solver library's process-local objects: not copied, set up again on load.
    _handles: tuple[str, ...] = ()
    #: What a copy did differently from the original (see the class docstring); ``""`` when nothing.
    restored: str = ""
    #: Whether the next solve sends every vector again (an adapter with a workspace, DAQP's or OSQP's, reads it;
    #: :meth:`accept_point` sets it).
    _resend: bool = False

    def _warm_point(self) -> Any:
        """The warm-start state a copy carries beyond the instance's data (``None``: nothing more)."""
        return None

    def _restore(self, point: Any) -> str:
        """Set :attr:`_handles` up again from the carried data; return what differs from the original."""
        return ""

    def __getstate__(self) -> dict:
        state = {k: v for k, v in self.__dict__.items() if k not in self._handles and k not in _ONCE}
        pending = state.pop("_pending", None)  # a copy of a copy not solved since: carry the same point
        state["_carried"] = pending[0] if pending is not None else self._warm_point()
        return state

    def __setstate__(self, state: dict) -> None:
        carried = state.pop("_carried", None)
        self.__dict__.update(state)
        note = self._restore(carried)
        self.restored = note
        if note:  # the next solve's record says so (an instance attribute over the class's solve, once)
            self._pending = (carried, note)
            self.solve = self._first_solve_after_restore
            self.solve_linear_term = self._first_linear_solve_after_restore

    def __copy__(self) -> QPSolver:
        return copy.deepcopy(self)

    def _first_solve_after_restore(self, q=None, l=None, u=None) -> QPSolution:
        note = self._pending[1]
        for name in _ONCE:  # from now on the class's own solve, with no extra work per step
            self.__dict__.pop(name, None)
        self._pending = None
        try:
            solution = type(self).solve(self, q, l, u)
        except SolverError as exc:
            if exc.record is not None:
                exc.record = _noted(exc.record, note)
            raise
        return replace(solution, record=_noted(solution.record, note))

    def _first_linear_solve_after_restore(self, q: np.ndarray, q_norm: float | None = None) -> QPSolution:
        return self._first_solve_after_restore(q=q)

    @property
    def primal_tolerance(self) -> float:
        """The accepted constraint violation, relative to ``max(1, ||Az||_inf)``, that :attr:`checker` applies."""
        return self.checker.primal_tolerance

    @property
    def dual_tolerance(self) -> float:
        """The accepted error of ``z`` implied by the KKT residuals, that :attr:`checker` applies."""
        return self.checker.dual_tolerance

    @abstractmethod
    def solve(
        self,
        q: np.ndarray | None = None,
        l: np.ndarray | None = None,
        u: np.ndarray | None = None,
    ) -> QPSolution:
        """Solve with the given vectors (``None`` keeps the previous ones); warm started where supported."""

    def solve_linear_term(self, q: np.ndarray, q_norm: float | None = None) -> QPSolution:
        """:meth:`solve` with only ``q`` new (a condensed MPC's step); ``q_norm = ||q||_2`` when the caller has
        it. An adapter may take a shorter path here; the answer is checked as in every solve."""
        return self.solve(q=q)

    def accept_point(
        self,
        z: np.ndarray,
        y: np.ndarray,
        *,
        source: str,
        l=None,
        u=None,
        equalities: tuple | None = None,
        iterations: int = 0,
    ) -> QPSolution | None:
        """A point computed elsewhere, certified on this solver's problem: the answer if the checker accepts
        it, else ``None``.

        The problem's vectors become ``l``, ``u`` (``None`` keeps the current one), or with
        ``equalities = (rows, values)`` only the equality rows ``rows`` change, to ``l = u = values``
        (:meth:`~perfect_control.solvers.checker.AnswerChecker.take_equalities`; ``None`` is returned when
        they cannot be taken so). ``(z, y)`` are judged exactly as the solver's own answer would be
        (:meth:`~perfect_control.solvers.checker.AnswerChecker.quick_accept`: the violation of
        ``l <= Az <= u`` and the error the KKT residuals imply, from the point; ``y`` in OSQP's sign
        convention, ``Pz + q + A'y = 0``). The solver itself is not called: its next :meth:`solve` sends
        every vector again (its library still holds the previous ones). Accepted, the record's status is
        ``"optimal (<source>; certified, <name> not called)"``, its ``iterations`` those of the source.
        """
        checker = self.checker
        t0 = _clock()
        if equalities is None:
            checker.take(None, l, u)
        elif not checker.take_equalities(*equalities):
            return None
        self._resend = True  # the checker holds vectors the library was not given: all sent at the next solve
        accepted = checker.quick_accept(z, y)
        if accepted is None:
            return None
        return solution_recorded_later(z, y, _point_record, (self.name, source, iterations, accepted, _clock() - t0))


def _point_record(name: str, source: str, iterations: int, accepted: tuple, elapsed: float) -> SolveRecord:
    """The record of a point :meth:`QPSolver.accept_point` accepted."""
    estimate, violation, stationarity, objective = accepted
    status = f"optimal ({source}; certified, {name} not called)"
    return fast_record(name, status, True, iterations, objective, violation, stationarity, elapsed,
                       {"source": source}, estimate, "")  # fmt: skip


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


#: Accepted error of ``z`` implied by the KKT residuals (see :class:`~perfect_control.solvers.checks.AnswerChecker`).
DEFAULT_DUAL_TOLERANCE = Tolerance(
    1e-6,
    "The package requires agreement with an exact active-set solution to 1e-6: an answer whose residuals "
    "imply an error ||r||/mu above 1e-6 x max(1, ||z||) is refused, whatever the solver's status says (a "
    "residual small against ||q|| is a large error on a weak curvature mu). Without curvature (singular P) "
    "the residuals are judged relative to the size of the terms.",
)

#: Bounds beyond this are absent sides (OSQP's ``OSQP_INFTY``); infinite ones are clipped to it where
#: arithmetic needs finite numbers.
BOUND_CLIP = 1e30
