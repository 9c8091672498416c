"""``OneStepQP``: the perfect control law obtained by solving the one-step QP of eq. (12).

At every step the controller solves

.. math::  \\min_{u(k)} \\| y(k+d) - y_{ref}(k+d) \\|^2, \\qquad y(k+d) = f(k) + C B \\, u(k),

in one of the formulations of :mod:`perfect_control.qp.one_step_problem`, with a solver of
:mod:`perfect_control.solvers`, optionally under input bounds. Without bounds
``"min-norm"`` reproduces the closed-form law ``u = (CB)^+ [y_ref - f]`` of
:class:`~perfect_control.core.law.PerfectControl` (to the solver's accuracy);
``"normal-equations"`` does so in exact arithmetic only: ``M'M`` squares the
conditioning, and its answer is the law's only to within its formulation
error bound (``~ eps cond(CB)^2 ||u||`` plus the rows' residual over
``sigma_r^2``), which can be far above the solver's error estimate;
``"tikhonov"`` is biased by at most ``eps ||r|| / sigma_r^3``;
``"least-squares"`` gives the same ``y(k+d)`` but, when ``CB`` is rank
deficient, an input that differs from the law by a vector of ``ker CB``.

Each answer's two errors are reported apart (:attr:`OneStepQP.last_step`, a
:class:`OneStepAnswer`): the solver's ``error_estimate`` (of the QP as posed,
from its record) and the formulation's ``formulation_error_bound`` (of what is
posed against the law; :meth:`~perfect_control.qp.one_step_problem.OneStepProblem.formulation_error_bound`).
The agreement reports of :mod:`perfect_control.analysis` never call an answer
the law's when the latter exceeds their tolerance.

Everything is set up at construction (QP matrices, solver workspaces); a step
validates ``x``, ``u_past`` and ``y_ref``, forms ``p = [x; vec(u_past);
y_ref]``, computes the QP vectors that change with one precomputed
matrix–vector product (:meth:`~perfect_control.qp.parametric.ParametricQP.updates`),
and calls the solver's ``solve`` with them (OSQP ``update`` + ``solve``, warm
started).
"""

from __future__ import annotations

import copy
import numbers
from collections import deque
from dataclasses import dataclass

import numpy as np

from .._validation import as_solver_options
from ..core._step_inputs import StepInputBuffer
from ..core.plant import Plant, as_plant
from ..errors import InvalidParameterError, SolverError
from ..solvers import available_solvers, make_solver
from ..solvers.box_least_squares import BoxLeastSquaresSolver
from ..solvers.contract import QPSolver, SolveRecord
from .lexicographic import SecondStageOnActiveSet
from .one_step_problem import (
    DEFAULT_TIKHONOV_EPS,
    FORMULATION_ERROR,
    FORMULATIONS,
    OneStepProblem,
    build_one_step_qp,
)

__all__ = ["OneStepQP", "OneStepAnswer", "one_step_combinations"]


@dataclass(frozen=True)
class OneStepAnswer:
    """One step of a :class:`OneStepQP`: the input and its two errors, reported apart.

    Attributes
    ----------
    u:
        The input returned.
    records:
        The solver's records, one per stage.
    error_estimate:
        The solver's error: the largest ``error_estimate`` of the stages'
        records (of the QP as posed).
    formulation_error_bound:
        The formulation's error: how far the exact answer of the QP as posed
        in floating point is from the law (see
        :meth:`~perfect_control.qp.one_step_problem.OneStepProblem.formulation_error_bound`;
        0 for ``"min-norm"`` without bounds).
    formulation_bound_reason:
        What that bound is made of (:data:`~perfect_control.qp.one_step_problem.FORMULATION_ERROR`).
    """

    u: np.ndarray
    records: tuple
    error_estimate: float
    formulation_error_bound: float
    formulation_bound_reason: str


def _history(keep_history) -> tuple[bool, list | deque]:
    """``(keep, container)`` for the ``keep_history`` argument (see :class:`OneStepQP`)."""
    if isinstance(keep_history, (bool, np.bool_)):
        return bool(keep_history), []
    if isinstance(keep_history, numbers.Integral) and keep_history >= 1:
        return True, deque(maxlen=int(keep_history))
    raise InvalidParameterError(
        f"keep_history must be False (no history, the default), True (every step) or an integer n >= 1 (the last "
        f"n steps), got {keep_history!r} of type {type(keep_history).__name__}."
    )


def one_step_combinations(solvers: list[str] | None = None) -> list[tuple[str, str]]:
    """Every ``(formulation, solver)`` pair, over :func:`~perfect_control.solvers.available_solvers` by default."""
    names = available_solvers() if solvers is None else list(solvers)
    return [(f, s) for f in FORMULATIONS for s in names]


class OneStepQP:
    """Perfect control by a QP solver: ``control(x, u_past, y_ref) -> u`` like :class:`PerfectControl`.

    Parameters
    ----------
    plant:
        The plant to control.
    formulation:
        ``"min-norm"`` (default), ``"normal-equations"``, ``"tikhonov"`` or
        ``"least-squares"``; see :mod:`perfect_control.qp.one_step_problem`.
    solver:
        ``"auto"`` (default) or a name from :func:`~perfect_control.solvers.available_solvers`:
        ``"osqp"``, ``"daqp"``, ``"qpsolvers:<name>"``, ``"casadi:<plugin>"``. ``"auto"`` gives
        each stage the solver of :func:`~perfect_control.solvers.selection.choose_solver`:
        DAQP for a stage with a positive definite Hessian (the min-norm, normal-equations and
        Tikhonov QPs, the second stage of the bounded min-norm pair) and for the singular
        least-squares stage over the box (the first stage of the bounded pair, ``"least-squares"``
        with bounds: :class:`~perfect_control.solvers.box_least_squares.BoxLeastSquaresSolver`,
        certified on its active set through ``CB``; ``"daqp"`` gives that stage the same
        solver), OSQP for the unbounded ``"least-squares"`` QP; :attr:`solver_names` and the
        records' ``solver`` say which ran. With ``"auto"``, bounds and ``"min-norm"``, stage 2 is
        first solved in closed form on an active set corrected from stage 1's and certified by
        its DAQP solver's checks (:mod:`~perfect_control.qp.lexicographic`; its record's status
        says so); DAQP solves it when that is refused.
    u_min, u_max:
        Input bounds: ``None``, a scalar, or a length-nu vector; ``-inf`` /
        ``inf`` for a missing side. With bounds, ``"min-norm"`` and
        ``"normal-equations"`` solve the lexicographic pair (best residual
        over the box, then the smallest input with that output).
    solver_options:
        Options for :func:`~perfect_control.solvers.make_solver`, merged over
        the package's accurate defaults.
    eps:
        Tikhonov weight (``"tikhonov"`` only).
    tol:
        Rank threshold of the skeleton factorisation of ``CB``.
    verbose:
        Let the solver print.
    keep_history:
        Keep the records of past steps in :attr:`history`: ``False``
        (default) keeps none (:attr:`last_records` and :attr:`last_step` still
        hold the last step's), ``True`` every step's (about 0.6 kB a step: 60 MB
        over 1e5 steps on example C, which is why it is not the default), an
        integer ``n >= 1`` the last ``n`` steps' (a ``collections.deque``).

    Attributes
    ----------
    problem:
        The :class:`~perfect_control.qp.one_step_problem.OneStepProblem` (matrices, maps, bounds).
    solvers:
        One set-up solver per stage.
    last_records:
        The records of the last step, one per stage (two when lexicographic).
    last_step:
        The last answer with its solver error and formulation error (:class:`OneStepAnswer`).
    history:
        ``last_records`` of past steps (failed steps included), as
        ``keep_history`` says: empty by default, a list of all, or a
        ``deque`` of the last ``n``.

    Copies and pickles
        :mod:`pickle`, cloudpickle, :func:`copy.deepcopy` and :func:`copy.copy`
        (a deep copy) give an independent controller with the history and
        records carried as data and each solver set up again where it is
        loaded, warm start carried (see
        :class:`~perfect_control.solvers.contract.QPSolver`). Where a solver
        cannot continue exactly (OSQP's ADMM state restarts), its ``restored``
        attribute and the status of the copy's first record say so; the copy's
        answers then agree with the original's within the solver's accuracy,
        not necessarily to the last bit.

    Raises
    ------
    InvalidParameterError, DimensionError, NonFiniteSettingError
        Unknown formulation or solver, or bad bounds (``u_min > u_max``,
        wrong length, NaN) — at construction; see
        :mod:`perfect_control._validation` for which class each mistake raises.
    InvalidTypeError
        ``plant`` is not a :class:`~perfect_control.core.plant.Plant`, or
        ``solver_options`` is not a mapping.
    SolverError, InfeasibleError
        From :meth:`control`, when a solve fails or is inaccurate; the
        exception carries the record.
    """

    def __init__(
        self,
        plant: Plant,
        formulation: str = "min-norm",
        solver: str = "auto",
        u_min=None,
        u_max=None,
        solver_options: dict | None = None,
        eps: float = DEFAULT_TIKHONOV_EPS,
        tol: float | None = None,
        verbose: bool = False,
        keep_history: bool | int = False,
    ) -> None:
        self.plant = plant = as_plant(plant)
        self.formulation = formulation
        self.solver_name = solver
        options = as_solver_options(solver_options)
        self.problem: OneStepProblem = build_one_step_qp(plant, formulation, u_min=u_min, u_max=u_max, eps=eps, tol=tol)
        factor = self.problem.least_squares_factor  # stage 1, when it is a singular least-squares QP over the box
        self.solvers: tuple[QPSolver, ...] = tuple(
            make_solver(solver, stage.problem, options, verbose, least_squares=factor if i == 0 else None)
            for i, stage in enumerate(self.problem.stages)
        )
        #: The solver of each stage (``"auto"`` resolved).
        self.solver_names: tuple[str, ...] = tuple(s.name for s in self.solvers)
        self._updates = tuple(stage.updates for stage in self.problem.stages)
        # "auto" with stage 1 certified on an active set: stage 2 first tried in closed form on that active set
        self._second_stage = None
        if (
            solver == "auto"
            and formulation == "min-norm"
            and self.problem.lexicographic
            and isinstance(self.solvers[0], BoxLeastSquaresSolver)
        ):
            self._second_stage = SecondStageOnActiveSet(self.problem, *self.solvers)
        self.keep_history, self.history = _history(keep_history)
        self._records: tuple[SolveRecord, ...] = ()
        self._solutions: tuple | None = None  # the last step's answers, until their records are read
        self._inputs = StepInputBuffer(plant)
        self._bounded = self.problem.bounded
        self._lo, self._hi = self.problem.u_min, self.problem.u_max
        # what last_step needs: the answer, and p where the formulation's bound depends on ||r||
        self._exact_formulation = formulation == "min-norm" and not self._bounded
        self._last_u: np.ndarray | None = None
        self._last_p: np.ndarray | None = None

    # ------------------------------------------------------------ the step
    def control(self, x, u_past=None, y_ref=None) -> np.ndarray:
        """The input ``u(k)`` minimising ``||y(k+d) - y_ref(k+d)||`` by the chosen formulation and solver.

        Parameters
        ----------
        x:
            The state ``x(k)``, length n.
        u_past:
            ``[u(k-1), ..., u(k-d+1)]``, shape (d-1, nu), newest first;
            ``None`` means zeros.
        y_ref:
            The reference ``y_ref(k+d)``, length ny; ``None`` means zero.

        Raises
        ------
        SolverError
            The solve failed or was inaccurate (``error.record`` says why).
        """
        p = self._inputs.fill(x, u_past, y_ref)  # [x; vec(u_past); y_ref], validated (see _step_inputs)
        q, l, u = self._updates[0](p)
        try:
            first = self.solvers[0].solve(q, l, u)
        except SolverError as exc:
            raise self._failed(exc, 0) from None
        clip = self._bounded  # the accepted violation (<= primal tolerance) is removed, so bounds hold exactly
        if len(self.solvers) == 1:
            solutions = (first,)
            z = first.z
        else:  # lexicographic: the smallest input with the optimal M u* (u* moved into the box first)
            try:
                second = None if self._second_stage is None else self._second_stage(first.z, first.dual)
                if second is None:
                    u_star = np.maximum(np.minimum(first.z, self._hi), self._lo)  # (np.clip's wrapper costs more)
                    second = self.solvers[1].solve(*self._updates[1](u_star))
                else:
                    clip = False  # (its answer is in the box exactly)
            except SolverError as exc:
                raise self._failed(exc, 1, first.record) from None
            solutions = (first, second)
            z = second.z
        self._solutions = solutions  # records built when read (a solver may build them lazily)
        if self.keep_history:
            self.history.append(self.last_records)
        if clip:
            z = np.maximum(np.minimum(z, self._hi), self._lo)
        self._last_u = z
        if not self._exact_formulation:
            self._last_p = p.copy()
        return z

    def _failed(self, exc: SolverError, stage: int, *done: SolveRecord) -> SolverError:
        records = (*done, exc.record) if exc.record is not None else done
        self.last_records = records
        self._last_u = None  # no answer: last_step is None
        if self.keep_history:
            self.history.append(records)
        where = ""
        if len(self.solvers) == 2:
            where = [" (stage 1 of 2: best residual over the box)", " (stage 2 of 2: minimum norm)"][stage]
        return type(exc)(f"OneStepQP {self.formulation!r} with {self.solver_name!r}{where}: {exc}", exc.record)

    # ------------------------------------------------------------- helpers
    @property
    def last_records(self) -> tuple[SolveRecord, ...]:
        """The records of the last step, one per stage (of the stages that ran, when one raised)."""
        if self._solutions is not None:
            self._records, self._solutions = tuple(s.record for s in self._solutions), None
        return self._records

    @last_records.setter
    def last_records(self, records: tuple[SolveRecord, ...]) -> None:
        self._records, self._solutions = records, None

    @property
    def last_record(self) -> SolveRecord | None:
        """The record of the last solve of the last step (stage 2 when lexicographic)."""
        return self.last_records[-1] if self.last_records else None

    @property
    def last_step(self) -> OneStepAnswer | None:
        """The last answer, its solver error and its formulation error, apart (``None`` before the first,
        and after a step that raised).

        Computed when asked for, so a step costs nothing for it.
        """
        if self._last_u is None or not self.last_records:
            return None
        records = self.last_records
        estimate = max((r.error_estimate for r in records), default=float("nan"))
        problem = self.problem
        if self._exact_formulation:
            bound = 0.0
        else:
            r_norm = float(np.linalg.norm(problem.residual(self._last_p)))
            violation = max((r.primal_residual for r in records), default=0.0)
            bound = problem.formulation_error_bound(self._last_u, r_norm, violation)
        reason = FORMULATION_ERROR[self.formulation]
        return OneStepAnswer(self._last_u, records, float(estimate), float(bound), reason)

    @property
    def last_solve_time(self) -> float:
        """Total solver time of the last step, seconds (both stages when lexicographic)."""
        return float(sum(r.solve_time for r in self.last_records))

    def clear_history(self) -> None:
        """Forget the records of past steps."""
        self.history.clear()

    def predicted_output(self, x, u_past=None, y_ref=None) -> np.ndarray:
        """``y(k+d) = f(k) + C B u(k)`` under this controller's input."""
        u = self.control(x, u_past, y_ref)
        return self.plant.free_response(x, u_past) + self.problem.M @ u

    def __copy__(self) -> OneStepQP:
        """An independent controller: ``copy.copy`` is ``copy.deepcopy``
        (no solver, warm start, step buffer or history is shared)."""
        return copy.deepcopy(self)

    def __repr__(self) -> str:
        bounds = ", bounded" if self._bounded else ""
        used = f" ({', '.join(self.solver_names)})" if self.solver_name == "auto" else ""
        return f"OneStepQP({self.plant!r}, formulation={self.formulation!r}, solver={self.solver_name!r}{used}{bounds})"
